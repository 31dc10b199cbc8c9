"""``dtpro sweep`` on a real local Ray: trials are ``dtpro train`` runs, resumable, failures contained.

Ray is started once for the module (training.lab.sweep.start_ray, what a sweep calls itself; a sweep
leaves a Ray it did not start running). Every trial is a smoke-preset run on the tiny generated
dataset of tests/conftest.py, into a temporary ledger and runs folder.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from dtpro_cli.main import main as cli_main
from training.lab import ledger

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ROOT / "studies" / "smoke.yaml"
DATASET = "maze2d-umaze-dense"


def sweep(*args: str) -> tuple[int, str]:
    """``dtpro sweep ARGS`` in this process: (exit status, what it printed on stdout and stderr)."""
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf), contextlib.redirect_stderr(buf):
        rc = cli_main(["sweep", *args])
    return rc, buf.getvalue()


@pytest.fixture(scope="module")
def local_ray():
    import ray

    from training.lab.sweep import start_ray

    started = start_ray()
    yield
    if started:
        ray.shutdown()


@pytest.fixture(scope="module")
def first_sweep(local_ray, tiny_dataset_dir, tmp_path_factory):
    """The smoke study (DT and DT-Pro, seed 0) swept once: (folder, ledger, sweep args, exit, output)."""
    root = tmp_path_factory.mktemp("sweep")
    led = root / "ledger.jsonl"
    args = (str(SMOKE), "--ledger", str(led), "--data-dir", str(tiny_dataset_dir), "--runs-dir", str(root / "runs"),
            "--allow-dirty")
    rc, out = sweep(*args)
    return root, led, args, rc, out


def test_a_smoke_sweep_writes_one_ledger_row_per_trial(first_sweep):
    root, led, _, rc, out = first_sweep
    assert rc == 0, out
    rows = ledger.load(led)
    assert sorted(r["method"] for r in rows) == ["dt", "dtpro"]
    assert "sweep: 2 done, 0 skipped, 0 failed" in out
    for r in rows:
        run_dir = Path(r["run_dir"])
        assert run_dir.parent == root / "runs" / DATASET and run_dir.name == f"{r['method']}-bf16-false-eval_episodes-1-s0"
        assert (run_dir / "result.json").is_file()
        log = root / "runs" / "logs" / f"{DATASET}-{run_dir.name}.log"
        assert "[eval]" in log.read_text(), "the run's own output goes to its log"
        assert f"normalized {r['normalized_score']:.1f}" in out
        assert r["config"]["num_threads"] == 1, "one CPU per trial, and one torch thread"
    # the row's command is the dtpro train a person would type to repeat the run
    assert all(r["config"]["extra"]["command"].startswith("dtpro train --dataset") for r in rows)


def test_a_second_sweep_runs_nothing(first_sweep):
    root, led, args, _, _ = first_sweep
    before = led.read_text()
    experiments = sorted((root / "runs" / "tune").iterdir())
    rc, out = sweep(*args)
    assert rc == 0, out
    assert "2 trials, 2 already recorded" in out and "nothing to run" in out
    assert led.read_text() == before
    assert sorted((root / "runs" / "tune").iterdir()) == experiments, "no Tune experiment was started"


def test_sweep_rows_equal_the_same_runs_started_by_dtpro_train(first_sweep, tiny_dataset_dir, tmp_path):
    _, led, _, _, _ = first_sweep
    other = tmp_path / "ledger.jsonl"
    procs = [subprocess.Popen(
        [sys.executable, "-m", "dtpro_cli", "train", "--dataset", DATASET, "--method", method, "--seed", "0",
         "--preset", "smoke", "--data-dir", str(tiny_dataset_dir), "--ledger", str(other), "--run-dir",
         str(tmp_path / method), "--set", "bf16=false", "--set", "eval_episodes=1", "--set", "num_threads=1"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True) for method in ("dt", "dtpro")]
    for p in procs:
        out, _ = p.communicate(timeout=300)
        assert p.returncode == 0, out
    by_method = {r["method"]: r for r in ledger.load(other)}
    for swept in ledger.load(led):
        direct = by_method[swept["method"]]
        for key in ("config_hash", "variant", "normalized_score", "return_mean", "final_loss", "train_steps",
                    "normalized_score_zeroed_z", "normalized_score_shuffled_z"):
            assert swept.get(key) == direct.get(key), key
        strip = ("run_dir", "extra")
        assert {k: v for k, v in swept["config"].items() if k not in strip} == \
               {k: v for k, v in direct["config"].items() if k not in strip}


def test_a_failing_trial_is_reported_and_the_others_still_run(local_ray, tiny_dataset_dir, tmp_path):
    broken = tmp_path / "broken.hdf5"
    broken.write_text("not an HDF5 file\n")  # exists, so the sweep starts it; `dtpro train` cannot read it
    study = tmp_path / "failing.yaml"
    study.write_text(
        "name: failing\npreset: smoke\nset: {bf16: false, eval_episodes: 1}\ngrid:\n"
        f"  - {{datasets: [{DATASET}], methods: [dt], seeds: [1]}}\n"
        f"  - {{datasets: ['{broken}'], methods: [dt], seeds: [0]}}\n")
    led, runs = tmp_path / "ledger.jsonl", tmp_path / "runs"
    args = (str(study), "--ledger", str(led), "--data-dir", str(tiny_dataset_dir), "--runs-dir", str(runs))
    rc, out = sweep(*args)
    assert rc == 1, out
    assert "sweep: 1 done, 0 skipped, 1 failed" in out
    log = runs / "logs" / "broken-dt-bf16-false-eval_episodes-1-s0.log"
    failed = next(line for line in out.splitlines() if line.strip().startswith("failed"))
    assert "broken-dt-bf16-false-eval_episodes-1-s0: dtpro train exited 2" in failed and "not a readable HDF5" in failed
    assert f"log: {log}" in out and "not a readable HDF5 file" in log.read_text()
    assert "1 trial(s) failed" in out
    assert [(r["dataset"], r["seed"]) for r in ledger.load(led)] == [(DATASET, 1)]
    # a second sweep would try only the failed trial again
    rc, out = sweep(*args, "--dry-run")
    assert rc == 0 and "2 trials, 1 already recorded" in out and "1 to run" in out


def test_more_gpus_per_trial_than_the_machine_has_is_refused_not_left_waiting(local_ray, tiny_dataset_dir, tmp_path):
    rc, out = sweep(str(SMOKE), "--gpus-per-trial", "64", "--ledger", str(tmp_path / "l.jsonl"),
                    "--data-dir", str(tiny_dataset_dir), "--runs-dir", str(tmp_path / "runs"))
    assert rc == 2 and "64 GPU per trial but" in out and "lower --cpus-per-trial / --gpus-per-trial" in out, out
    assert not (tmp_path / "l.jsonl").exists()


# ------------------------------------------------------------------- bad input: one line, no Ray
@pytest.mark.parametrize(("text", "message"), [
    ("name: x\npreset: smoke\ngrid: [{datasets: [d], methods: [dt], seeds: [0], seedz: [1]}]\n",
     "grid.0.seedz: unknown key"),
    ("name: x\nset: {n_subgoal: 3}\ngrid: [{datasets: [d], methods: [dt], seeds: [0]}]\n",
     "set.n_subgoal: unknown config key"),
    ("name: x\ngrid: [{datasets: [d], methods: [dtp], seeds: [0]}]\n", "grid.0.methods.0: Input should be"),
    ("name: x\ngrid: [{datasets: [d], methods: [dt], variants: [{seed: 3}], seeds: [0]}]\n",
     "grid.0.variants.0.seed: set by the grid's seeds"),
    ("name: x\ngrid: [{datasets: [d], methods: [dt], seeds: [0]}\n", "not valid YAML"),
    ("name: x\nset: {n_subgoals: 0}\ngrid: [{datasets: [d], methods: [dt], seeds: [0]}]\n",
     "d dt seed 0: --set n_subgoals=0: Input should be greater than or equal to 1"),
])
def test_a_bad_study_file_is_one_line_naming_file_and_key(tmp_path, capsys, text, message):
    study = tmp_path / "bad.yaml"
    study.write_text(text)
    assert cli_main(["sweep", str(study), "--ledger", str(tmp_path / "l.jsonl")]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: {study}: ") and message in err and len(err.strip().splitlines()) == 1, err


def test_missing_study_unknown_dataset_and_bad_only_are_one_line(tmp_path, capsys):
    assert cli_main(["sweep", str(tmp_path / "nope.yaml")]) == 2
    assert "nope.yaml: no such study file" in capsys.readouterr().err
    args = [str(SMOKE), "--ledger", str(tmp_path / "l.jsonl"), "--data-dir", str(tmp_path), "--runs-dir", str(tmp_path)]
    assert cli_main(["sweep", *args]) == 2
    err = capsys.readouterr().err
    assert f"dataset {DATASET}: not found" in err and "dtpro data make" in err and len(err.strip().splitlines()) == 1
    assert cli_main(["sweep", *args, "--only", "hopper-medium"]) == 2
    assert "--only hopper-medium: no dataset or method of" in capsys.readouterr().err


def test_an_address_where_no_cluster_answers_is_one_line(tiny_dataset_dir, tmp_path, capsys):
    args = [str(SMOKE), "--ledger", str(tmp_path / "l.jsonl"), "--data-dir", str(tiny_dataset_dir),
            "--runs-dir", str(tmp_path), "--address", "127.0.0.1:1"]
    assert cli_main(["sweep", *args]) == 2
    err = capsys.readouterr().err
    assert "--address 127.0.0.1:1: nothing answers" in err and len(err.strip().splitlines()) == 1


def test_json_study_is_the_same_study_as_yaml(tmp_path, capsys):
    import yaml

    as_json = tmp_path / "smoke.json"
    as_json.write_text(json.dumps(yaml.safe_load(SMOKE.read_text())))
    outs = []
    for path in (SMOKE, as_json):
        assert cli_main(["sweep", str(path), "--dry-run", "--ledger", str(tmp_path / "l.jsonl")]) == 0
        outs.append(capsys.readouterr().out)
    assert outs[0] == outs[1] and outs[0].count("to run") == 3  # the header line and two trials


def test_an_install_without_ray_says_which_extra_to_install(tmp_path):
    code = ("import sys; sys.modules['ray'] = None; from dtpro_cli.main import main; "
            f"sys.exit(main(['sweep', {str(SMOKE)!r}, '--dry-run']))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert out.returncode == 2, out.stderr
    assert "needs Ray" in out.stderr and ".[sweep]" in out.stderr and "Traceback" not in out.stderr


def test_trials_run_block_by_block_and_seed_by_seed():
    """An interrupted study has each cell of a block at about the same number of seeds."""
    from training.lab.sweep import load_study, plan_trials

    path = Path(__file__).resolve().parent.parent / "studies" / "budget_medium.yaml"
    trials = plan_trials(load_study(path), path)
    order = [(t.run_dir.count("embed_dim"), t.seed, t.method) for t in trials]
    assert order == [(block, s, m) for block in (0, 1) for s in (0, 1, 2) for m in ("dtpro", "dt")]


def test_a_trial_trains_at_the_sweeps_priority_not_at_ray_workers_nice_15():
    from training.lab.trial import _driver_priority

    code = "import os, subprocess, sys; os.nice(15); print(subprocess.run([sys.executable, '-c', " \
           "'import os; print(os.nice(0))'], preexec_fn=PRE, capture_output=True, text=True).stdout.strip())"
    script = ("from training.lab.trial import _driver_priority\nPRE = _driver_priority(0)\n" + code)
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60,
                         cwd=Path(__file__).resolve().parent.parent)
    assert out.returncode == 0, out.stderr
    # as root (this project's machines and CI) the run gets the driver's nice 0 back; without the
    # privilege it keeps the worker's 15, as documented
    expected = "0" if os.geteuid() == 0 else "15"
    assert out.stdout.strip() == expected
    assert _driver_priority(None)() is None  # no priority known: leaves it as it is
