"""What a load-test run measured: latency percentiles, CPU of the generator and the server, the record."""

from __future__ import annotations

import math
import os
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

PERCENTILES = (50.0, 90.0, 99.0, 99.9)


# ------------------------------------------------------------------------------------ statistics
def latency_summary(latencies_s: Sequence[float] | np.ndarray) -> dict[str, float | int]:
    """p50/p90/p99/p99.9/max/mean in milliseconds and the count (NaNs when there is nothing)."""
    a = np.asarray(latencies_s, np.float64) * 1e3
    out: dict[str, float | int] = {"n": int(a.size)}
    for p in PERCENTILES:
        out[f"p{p:g}_ms"] = float(np.percentile(a, p)) if a.size else math.nan
    out["max_ms"] = float(a.max()) if a.size else math.nan
    out["mean_ms"] = float(a.mean()) if a.size else math.nan
    return out


# --------------------------------------------------------------------------------- CPU accounting
def own_cpu_s() -> float:
    """User + system CPU seconds of this process (all its threads) so far."""
    t = os.times()
    return t.user + t.system


def proc_cpu_s(pid: int) -> float | None:
    """User + system CPU seconds of another process (all threads), from /proc; None where unavailable."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None
    # fields after the ")" of comm: state is [0], utime [11], stime [12] (man 5 proc: fields 14, 15)
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _ppid_map() -> dict[int, int]:
    """``{pid: parent pid}`` of every process /proc lets us read."""
    out: dict[int, int] = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                out[int(d.name)] = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
    return out


def proc_tree_cpu_s(pid: int) -> tuple[float, int] | None:
    """User + system CPU seconds of a process and all its live descendants, and how many processes that is.

    A server that runs in several processes (LitServe's API server and inference worker, Ray's GCS,
    raylet, proxy and replica, a multi-worker uvicorn) is charged for all of them. A descendant that
    exited during a window takes its CPU with it (it is no longer in /proc), so a window that long
    outlives process churn is the fair one; the servers here keep their processes.
    """
    own = proc_cpu_s(pid)
    if own is None:
        return None
    children: dict[int, list[int]] = {}
    for child, parent in _ppid_map().items():
        children.setdefault(parent, []).append(child)
    total, n, todo = own, 1, list(children.get(pid, []))
    while todo:
        p = todo.pop()
        used = proc_cpu_s(p)
        if used is not None:
            total, n = total + used, n + 1
        todo.extend(children.get(p, []))
    return total, n


@dataclass
class CpuWindow:
    """CPU used by this process (and optionally a server's whole process tree) over a wall-clock window."""

    server_pid: int | None = None
    wall0: float = 0.0
    own0: float = 0.0
    server0: float | None = None

    def start(self) -> CpuWindow:
        self.wall0, self.own0 = time.perf_counter(), own_cpu_s()
        tree = proc_tree_cpu_s(self.server_pid) if self.server_pid else None
        self.server0 = tree[0] if tree else None
        return self

    def stop(self, steps: int) -> dict[str, Any]:
        wall = max(time.perf_counter() - self.wall0, 1e-9)
        own = own_cpu_s() - self.own0
        ncpu = os.cpu_count() or 1
        out: dict[str, Any] = {
            "wall_s": wall, "ncpu": ncpu,
            "client_cpu_s": own, "client_cores": own / wall, "client_share_of_machine": own / wall / ncpu,
            "client_cpu_us_per_step": 1e6 * own / steps if steps else math.nan,
        }
        if self.server_pid and self.server0 is not None:
            tree = proc_tree_cpu_s(self.server_pid)
            if tree is not None:
                used = tree[0] - self.server0
                out.update({"server_processes": tree[1], "server_cpu_s": used, "server_cores": used / wall, "server_share_of_machine": used / wall / ncpu,
                            "server_cpu_us_per_step": 1e6 * used / steps if steps else math.nan})
        return out


# --------------------------------------------------------------------------------------- results
@dataclass
class RunResult:
    mode: Literal["closed", "open"]
    url: str
    client: str
    concurrency: int  # episodes (closed) or episode slots (open)
    offered_rate: float | None  # open loop: the schedule's requests/s
    warmup_s: float
    duration_s: float  # the measured window
    steps_ok: int = 0
    achieved_rate: float = 0.0  # successful steps/s in the measured window
    latency: dict[str, float | int] = field(default_factory=dict)
    errors: dict[str, int] = field(default_factory=dict)  # by kind: HTTP status + code, reset, timeout
    error_count: int = 0
    episodes_started: int = 0
    episodes_finished: int = 0
    transport: dict[str, int] = field(default_factory=dict)  # ClientCounters
    cpu: dict[str, Any] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    # open loop with keep_samples: (request index, intended, sent, done, ok) of every measured request
    samples: list[tuple[int, float, float, float, bool]] | None = None
    protocol: str = "v1"  # "v1" (/v1 steps) or "v2" (the Open Inference Protocol's infer)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        if d["samples"] is None:
            del d["samples"]
        return d


def format_run(r: dict[str, Any]) -> str:
    """One line per run: load, rate, percentiles, errors, retried resets, CPU shares."""
    lat, cpu = r["latency"], r["cpu"]
    load = f"{r['concurrency']:>4} episodes" if r["mode"] == "closed" else f"{r['offered_rate']:>6.0f}/s offered"
    line = (f"{r.get('label', ''):>10} {r.get('protocol', 'v1')} {r['mode']:>6} {load}: {r['achieved_rate']:7.1f} steps/s  p50 {lat['p50_ms']:6.2f}  "
            f"p90 {lat['p90_ms']:6.2f}  p99 {lat['p99_ms']:7.2f}  p99.9 {lat['p99.9_ms']:7.2f}  max {lat['max_ms']:7.2f} ms  "
            f"errors {r['error_count']} (resets retried {r['transport'].get('resets_retried', 0)})  "
            f"client CPU {100 * cpu.get('client_share_of_machine', 0):.0f}%")
    if "server_share_of_machine" in cpu:
        line += f", server {100 * cpu['server_share_of_machine']:.0f}% of the machine ({cpu['server_cpu_us_per_step']:.0f} us/step)"
    return line
