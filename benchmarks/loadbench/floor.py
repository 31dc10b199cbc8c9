"""The model-only floor: the bundle through onnxruntime at batch B, no HTTP (the most steps/s the model allows)."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from clients import loadtest as lt


def _windows(model: Any, batch: int, seed: int = 0) -> dict[str, np.ndarray]:
    """B realistic full windows (every slot filled, as mid-episode)."""
    from serving.batching import BatchBuffers, fill_row

    m = model.manifest
    rng = np.random.default_rng(seed)
    bufs = BatchBuffers(batch, m.context_length, m.obs_dim, m.act_dim, model.plan_width)
    for r in range(batch):
        ring = model.new_ring()
        for t in range(m.context_length + 3):
            ring.push(float(rng.normal()), rng.normal(size=m.obs_dim).astype(np.float32),
                      rng.normal(size=model.plan_width).astype(np.float32), t)
            ring.set_last_action(rng.uniform(-1, 1, m.act_dim).astype(np.float32))
        fill_row(bufs, r, ring, float(rng.normal()), rng.normal(size=m.obs_dim).astype(np.float32), 30)
    return {"bufs": bufs}


def model_floor(bundle_dir: Path, batches: list[int], seconds: float) -> dict[str, Any]:
    """Model-only steps/s with C windows ready (C = each concurrency), three ways of using the cores:
    one call stream at batch C with 1 or 2 intra-op threads, or two streams (threads) of batch C/2
    with 1 intra-op thread each (what the batched server does with two workers).

    Per point: wall steps/s from the median call, and the process CPU per step (``os.times``; this
    process runs nothing else meanwhile), which the other processes of a shared machine do not skew.
    """
    import threading

    from serving.model_registry import LoadedModel

    configs = (("1 stream, intra_op=1", 1, 1), ("1 stream, intra_op=2", 1, 2), ("2 streams, intra_op=1", 2, 1))
    out: dict[str, Any] = {}
    for name, streams, intra in configs:
        model = LoadedModel.load(bundle_dir, intra_op_threads=intra)
        per: dict[str, Any] = {}
        for c in batches:
            bsz = max(1, -(-c // streams))
            if streams > 1 and c < streams:
                continue
            bufs = [_windows(model, bsz, seed=i)["bufs"] for i in range(streams)]
            times: list[list[float]] = [[] for _ in range(streams)]

            def work(i: int, stop: float, bufs: list = bufs, times: list = times, bsz: int = bsz, model: Any = model) -> None:
                b, w = model.bundle, bufs[i]
                while time.perf_counter() < stop or len(times[i]) < 5:
                    t0 = time.perf_counter()
                    if model.manifest.plan_dim:
                        w.plans[:bsz, -1] = b.plan(w.s_now[:bsz], w.r_now[:bsz])
                    b.act(w.rtg[:bsz], w.states[:bsz], w.plans[:bsz], w.actions[:bsz], w.timesteps[:bsz], w.mask[:bsz])
                    times[i].append(time.perf_counter() - t0)

            work(0, 0.0)  # warm-up (kernels, allocations)
            times[0].clear()
            cpu0, wall0 = lt.own_cpu_s(), time.perf_counter()
            stop = wall0 + seconds
            threads = [threading.Thread(target=work, args=(i, stop)) for i in range(streams)]
            for th in threads:
                th.start()
            for th in threads:
                th.join()
            cpu, wall = lt.own_cpu_s() - cpu0, time.perf_counter() - wall0
            calls = sum(len(t) for t in times)
            med = float(np.median(np.concatenate([np.asarray(t) for t in times])))
            per[str(c)] = {"steps_per_s": streams * bsz / med, "call_batch": bsz, "call_p50_ms": 1e3 * med,
                           "cpu_us_per_step": 1e6 * cpu / (calls * bsz), "calls": calls,
                           "cores_used": cpu / wall}
        out[name] = per
    return out


def best_floor(*floors: dict[str, Any]) -> dict[int, float]:
    best: dict[int, float] = {}
    for f in floors:
        for per in f.values():
            for bsz, rec in per.items():
                best[int(bsz)] = max(best.get(int(bsz), 0.0), rec["steps_per_s"])
    return best
