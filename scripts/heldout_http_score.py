"""Score committed bundles over HTTP on start states they were never scored on, and keep the record.

Starts one ``dtpro serve`` on the models folder (loopback, a free port), drives ``--episodes``
gymnasium episodes per bundle through it with ``dtpro drive`` from ``--seed`` on (the ledger scores
runs on seeds 1000-1049 and a bundle's own onnxruntime evaluation on 1000-1099, so the default 7000..
is held out from both), and writes one JSON record with the command, date, machine, commit and, per
bundle, its training run, the seeds and the mean ± std of the normalized score over the episodes.

    python scripts/heldout_http_score.py maze2d-umaze-dense maze2d-umaze-dense-dt [--episodes 100]
        [--seed 7000] [--models-dir exported_models] [--out benchmarks/results/heldout_http.json]
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import platform
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from dtpro_core.revision import git_rev

ROOT = Path(__file__).resolve().parent.parent


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _wait_ready(url: str, proc: subprocess.Popen, timeout_s: float = 120.0) -> None:
    import httpx

    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        if proc.poll() is not None:
            raise SystemExit(f"dtpro serve exited {proc.returncode} before it was ready")
        try:
            if httpx.get(f"{url}/readyz", timeout=2.0).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.5)
    raise SystemExit(f"dtpro serve not ready after {timeout_s:.0f} s")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("models", nargs="+", help="bundle names in --models-dir")
    p.add_argument("--models-dir", default=str(ROOT / "exported_models"))
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--seed", type=int, default=7000, help="first reset seed (held out: the ledger uses 1000..)")
    p.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "heldout_http.json"))
    args = p.parse_args(argv)
    dtpro = [sys.executable, "-m", "dtpro_cli"]
    port = _free_port()
    url = f"http://127.0.0.1:{port}"
    server = subprocess.Popen([*dtpro, "serve", "--host", "127.0.0.1", "--port", str(port), "--models-dir",
                               args.models_dir, "--log-level", "warning"], cwd=ROOT)
    record: dict = {
        "benchmark": "heldout_http_score",
        "command": "python " + " ".join([sys.argv[0], *(argv if argv is not None else sys.argv[1:])]),
        "date": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version()},
        # -dirty only for changed bundles: the scores are the bundles', whatever else the tree holds
        "git_rev": git_rev(ROOT, only=("exported_models",)), "episodes": args.episodes,
        "seeds": f"{args.seed}..{args.seed + args.episodes - 1}", "transport": "http", "models": {},
    }
    try:
        _wait_ready(url, server)
        for name in args.models:
            manifest = json.loads((Path(args.models_dir) / name / "manifest.json").read_text())
            with tempfile.TemporaryDirectory() as tmp:
                out = Path(tmp) / "drive.json"
                subprocess.run([*dtpro, "drive", "--url", url, "--model", name, "--episodes", str(args.episodes),
                                "--seed", str(args.seed), "--json-out", str(out)], cwd=ROOT, check=True)
                report = json.loads(out.read_text())
            scores = np.array([e["normalized_score"] for e in report["episodes"]], dtype=float)
            returns = np.array([e["return_"] for e in report["episodes"]], dtype=float)
            ev = manifest.get("evaluation", {})
            record["models"][name] = {
                "method": manifest.get("method"), "training_config_hash": manifest.get("training_config_hash"),
                "train_command": ev.get("train_command"), "bundle_git_rev": manifest.get("git_rev"),
                "normalized_score_mean": float(scores.mean()), "normalized_score_std_episodes": float(scores.std(ddof=1)),
                "return_mean": float(returns.mean()),
                "onnx_evaluation": {k: ev.get(k) for k in ("seeds", "n_episodes", "normalized_score_mean")},
            }
            print(f"{name}: normalized {scores.mean():.1f} ± {scores.std(ddof=1):.1f} (std over {len(scores)} "
                  f"episodes, seeds {record['seeds']}, over HTTP)", flush=True)
    finally:
        server.terminate()
        server.wait(timeout=30)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(record, indent=2) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
