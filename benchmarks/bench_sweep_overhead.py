"""What `dtpro sweep` costs before any training: Ray's start-up, its memory, and Tune's time per trial.

Starts Ray exactly as a local sweep does (``training.lab.sweep.start_ray``), then runs a grid of no-op
trials through Tune with the sweep's settings (one CPU each) and compares their wall time with the
same number of no-op subprocesses started directly (the baseline: what the old bash lanes paid).
Memory is the resident set (RSS) of every process Ray started, summed by kind: once idle after the
start, and at its peak while the trials run; and the driver's own growth from importing Ray and Tune. Writes ``benchmarks/results/sweep_overhead.json``.

    python benchmarks/bench_sweep_overhead.py [--trials 4]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import threading
import time
from collections import defaultdict
from pathlib import Path

from record import header, write  # benchmarks/record.py: a script's folder is on sys.path

ROOT = Path(__file__).resolve().parents[1]


def _rss_kib(pid: int) -> int:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        pass
    return 0


def _descendants(root: int) -> dict[int, str]:
    """pid → command line of every live process below ``root``."""
    children: dict[int, list[int]] = defaultdict(list)
    cmd: dict[int, str] = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat = (d / "stat").read_text()
            cmd[int(d.name)] = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace").strip()
        except OSError:
            continue
        children[int(stat.rsplit(")", 1)[1].split()[1])].append(int(d.name))
    out, todo = {}, list(children[root])
    while todo:
        pid = todo.pop()
        out[pid] = cmd.get(pid, "")
        todo += children[pid]
    return out


def _kind(cmdline: str) -> str:
    for key, name in (("gcs_server", "gcs_server"), ("raylet", "raylet"), ("DashboardAgent", "dashboard agent"),
                      ("dashboard", "dashboard"),
                      ("log_monitor", "log_monitor"), ("monitor.py", "autoscaler monitor"),
                      ("RuntimeEnv", "runtime_env agent"), ("ImplicitFunc", "trial workers"), ("ray::", "idle workers")):
        if key in cmdline:
            return name
    return "other"


def _ray_memory() -> dict[str, float]:
    by_kind: dict[str, int] = defaultdict(int)
    for pid, cmdline in _descendants(os.getpid()).items():
        if "-c import time" in cmdline:  # the no-op trials' own subprocesses: not Ray's
            continue
        by_kind[_kind(cmdline)] += _rss_kib(pid)
    return {k: round(v / 1024, 1) for k, v in sorted(by_kind.items())}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=4, help="no-op trials (each holds one CPU for --hold seconds)")
    ap.add_argument("--hold", type=float, default=3.0, help="seconds each no-op trial's subprocess sleeps")
    args = ap.parse_args()
    noop = [sys.executable, "-c", f"import time; time.sleep({args.hold})"]
    head = header("sweep_overhead")

    # baseline: the same subprocesses, as many at once as there are cores, no Ray
    t = time.perf_counter()
    for i in range(0, args.trials, os.cpu_count() or 1):
        procs = [subprocess.Popen(noop) for _ in range(min(os.cpu_count() or 1, args.trials - i))]
        for p in procs:
            p.wait()
    direct_s = time.perf_counter() - t

    rss0 = _rss_kib(os.getpid())
    t = time.perf_counter()
    from training.lab.sweep import start_ray

    start_ray()
    import ray
    from ray import tune

    startup_s = time.perf_counter() - t
    time.sleep(2.0)  # let the processes Ray starts lazily come up
    idle = _ray_memory()
    os.environ.setdefault("RAY_AIR_NEW_OUTPUT", "0")

    def trial(config: dict) -> None:
        subprocess.run(noop, check=True)
        tune.report({"ok": 1})

    busy: dict[str, float] = {}
    done = threading.Event()

    def sample() -> None:  # every 0.5 s while Tune runs; the sample with the most memory is kept
        while not done.wait(0.5):
            now = _ray_memory()
            if sum(now.values()) > sum(busy.values()):
                busy.clear()
                busy.update(now)

    sampler = threading.Thread(target=sample)
    t = time.perf_counter()
    sampler.start()
    tuner = tune.Tuner(tune.with_resources(trial, {"cpu": 1}), param_space={"i": tune.grid_search(list(range(args.trials)))},
                       run_config=tune.RunConfig(storage_path=str(ROOT / "runs" / "tune"), name="bench_sweep_overhead",
                                                 verbose=0))
    grid = tuner.fit()
    tune_s = time.perf_counter() - t
    done.set()
    sampler.join()
    assert not grid.errors, grid.errors
    driver_mib = (_rss_kib(os.getpid()) - rss0) / 1024
    t = time.perf_counter()
    ray.shutdown()
    shutdown_s = time.perf_counter() - t

    rec = {
        **head,
        # this record's "machine" has always been one line of text; the header's facts are in "machine_info"
        "machine": f"{platform.machine()} cpus={os.cpu_count()}", "machine_info": head["machine"],
        "ray": ray.__version__, "trials": args.trials,
        "hold_s": args.hold, "ray_startup_s": round(startup_s, 2), "ray_shutdown_s": round(shutdown_s, 2),
        "direct_subprocesses_s": round(direct_s, 2), "tune_trials_s": round(tune_s, 2),
        "tune_overhead_per_trial_s": round((tune_s - direct_s) / args.trials, 2),
        "ratio_tune_vs_direct": round(tune_s / direct_s, 2),
        "rss_mib_idle": idle, "rss_mib_idle_total": round(sum(idle.values()), 1),
        "rss_mib_with_trials": busy, "rss_mib_with_trials_total": round(sum(busy.values()), 1),
        "driver_rss_growth_mib": round(driver_mib, 1),
        "load_average_1min": round(os.getloadavg()[0], 2),
    }
    print(json.dumps(rec, indent=2))
    out = ROOT / "benchmarks" / "results" / "sweep_overhead.json"
    write(out, rec)
    print(f"Ray start-up {startup_s:.1f} s; Ray's processes {rec['rss_mib_with_trials_total']:.0f} MiB RSS with "
          f"{min(args.trials, os.cpu_count() or 1)} trials running; Tune / direct wall time {rec['ratio_tune_vs_direct']:.2f}x "
          f"(+{rec['tune_overhead_per_trial_s']:.2f} s per trial); wrote {out}", file=sys.stderr)


if __name__ == "__main__":
    main()
