"""The prepared GPU check, run on the CPU with a tiny budget: it probes, cuts the budget to fit, trains
both methods and writes ledger rows naming the device, plus its record of timings and environment."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SMALL = ["embed_dim=16", "n_layers=1", "n_heads=2", "decoder_embed=16", "decoder_heads=2", "decoder_layers=1",
         "encoder_hidden=16", "num_threads=1"]


def test_gpu_check_cuts_the_budget_to_fit_and_records_rows_with_the_device(tiny_dataset_dir, tmp_path):
    # 40 s: enough for the probes (and the two evaluations they project) on a loaded 2-core machine
    # (20 s was not, with two training lanes beside the suite), small against the full smoke-size budget
    out = tmp_path / "out"
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}:{os.environ['PATH']}", "DTPRO_GIT_REV": "abc1234"}
    sets = [a for kv in SMALL for a in ("--set", kv)]
    proc = subprocess.run(
        ["bash", str(ROOT / "scripts" / "gpu_check.sh"), "run", str(out), "--dataset", "maze2d-umaze-dense",
         "--data-dir", str(tiny_dataset_dir), "--preset", "cpu", "--device", "cpu", "--probe-steps", "20",
         "--eval-episodes", "1", "--budget-s", "40", *sets],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=600,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "would take" in proc.stdout and "cutting every stage's steps" in proc.stdout
    rec = json.loads((out / "gpu_check.json").read_text())
    assert set(rec["probes"]) == {"dt", "dtpro"}
    assert 0 < rec["budget"]["scale"] < 1
    rows = [json.loads(line) for line in (out / "ledger.jsonl").read_text().splitlines()]
    assert [r["method"] for r in rows] == ["dt", "dtpro"]
    for r in rows:
        assert r["device"]["device"] == "cpu" and r["git_rev"] == "abc1234"
        # the cpu preset's 4,000 policy steps, cut by the recorded scale (rounded down to tens)
        assert r["train_steps"]["stage2"] == max(20, int(4000 * rec["budget"]["scale"]) // 10 * 10) < 4000
        assert r["config"]["extra"]["gpu_check"]["scale_of_preset"] == round(rec["budget"]["scale"], 4)
    assert rows[1]["normalized_score_zeroed_z"] is not None
    assert (out / "gpu_check.log").is_file()
