"""The step hot path against the old path, in one process: CPU per step of the ASGI app itself.

Two apps of the same bundle, ``hot_path=true`` (serving/hot_path.py) and ``hot_path=false`` (the
step through FastAPI's middleware stack and router, as before), called directly (no sockets, no
uvicorn), with the model stubbed out so that only the serving code is left. Rounds alternate between
the two, so a noisy spell on this shared machine hits both; the record keeps every round, the best
of each and the ratio. Process CPU (``time.process_time``: the event loop and the worker threads).

Two workloads: one episode stepping alone (``sequential``), and ``--episodes`` stepping at once
(``concurrent``: each step awaits the batcher with the others, as under load).

    .venv/bin/python benchmarks/bench_hot_path.py                   # exported_models/ default bundle
    .venv/bin/python benchmarks/bench_hot_path.py --rounds 7 --steps 3000 --out benchmarks/results/hot_path.json
"""

from __future__ import annotations

import argparse
import asyncio
import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import record  # benchmarks/record.py: the header every record carries
from loadbench.asgi_call import asgi_call

from serving.app import create_app
from serving.settings import ServerSettings

ROOT = Path(__file__).resolve().parents[1]


def _cpu_s() -> float:
    return time.process_time()  # CPU of all the process's threads, in ns steps (os.times counts 10 ms ticks)


class _Episodes:
    """``n`` episodes of one app, each with its next step index."""

    def __init__(self, app: Any, obs_dim: int) -> None:
        self.app, self.obs = app, [0.1] * obs_dim
        self.ids: list[str] = []
        self.next: dict[str, int] = {}

    async def create(self, n: int) -> None:
        for _ in range(n):
            status, body = await asgi_call(self.app, "POST", "/v1/episodes", b"{}")
            assert status == 201, body
            eid = json.loads(body)["episode_id"]
            self.ids.append(eid)
            self.next[eid] = 0

    async def step(self, eid: str) -> None:
        t = self.next[eid]
        status, body = await asgi_call(self.app, "POST", f"/v1/episodes/{eid}/step",
                                   json.dumps({"observation": self.obs, "reward": 0.0, "step": t}).encode())
        assert status == 200, body
        self.next[eid] = t + 1

    async def sequential(self, k: int) -> float:
        eid = self.ids[0]
        c0 = _cpu_s()
        for _ in range(k):
            await self.step(eid)
        return 1e6 * (_cpu_s() - c0) / k

    async def concurrent(self, k: int) -> float:
        per = max(1, k // len(self.ids))

        async def run(eid: str) -> None:
            for _ in range(per):
                await self.step(eid)

        c0 = _cpu_s()
        await asyncio.gather(*(run(e) for e in self.ids))
        return 1e6 * (_cpu_s() - c0) / (per * len(self.ids))

    async def refused(self, k: int) -> float:
        """A 422 (a string for the step index): the error path, hot or not."""
        eid = self.ids[0]
        body = json.dumps({"observation": self.obs, "reward": 0.0, "step": "0"}).encode()
        c0 = _cpu_s()
        for _ in range(k):
            status, _ = await asgi_call(self.app, "POST", f"/v1/episodes/{eid}/step", body)
            assert status == 422
        return 1e6 * (_cpu_s() - c0) / k


def _stub(app: Any) -> int:
    rt = app.state.runtime
    model = rt.registry.get(None)
    m = model.manifest
    bundle = model.bundle
    bundle.plan = lambda s, r: np.zeros((len(s), m.plan_dim), np.float32)  # the serving code only
    bundle.act = lambda rtg, *a, **kw: np.zeros((len(rtg), m.act_dim), np.float32)
    return m.obs_dim


async def _main(args: argparse.Namespace) -> dict[str, Any]:
    apps = {name: create_app(ServerSettings(models_dir=args.models_dir, log_level="warning", warmup_runs=1, hot_path=hot))
            for name, hot in (("hot", True), ("old", False))}
    async with apps["hot"].router.lifespan_context(apps["hot"]), apps["old"].router.lifespan_context(apps["old"]):
        eps = {}
        for name, app in apps.items():
            e = _Episodes(app, _stub(app))
            await e.create(args.episodes)
            await e.sequential(200)  # warm both
            await e.concurrent(200)
            eps[name] = e
        rounds: dict[str, dict[str, list[float]]] = {w: {"hot": [], "old": []} for w in ("sequential", "concurrent", "refused_422")}
        for r in range(args.rounds):
            order = ("hot", "old") if r % 2 == 0 else ("old", "hot")
            for name in order:
                rounds["sequential"][name].append(await eps[name].sequential(args.steps))
                rounds["concurrent"][name].append(await eps[name].concurrent(args.steps))
                rounds["refused_422"][name].append(await eps[name].refused(args.steps // 2))
    out: dict[str, Any] = {}
    for w, by in rounds.items():
        hot, old = min(by["hot"]), min(by["old"])
        out[w] = {"hot_cpu_us": round(hot, 1), "old_cpu_us": round(old, 1), "old_over_hot": round(old / hot, 3),
                  "hot_rounds_us": [round(x, 1) for x in by["hot"]], "old_rounds_us": [round(x, 1) for x in by["old"]]}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--models-dir", type=Path, default=ROOT / "exported_models")
    ap.add_argument("--episodes", type=int, default=64, help="episodes stepping at once in the concurrent workload")
    ap.add_argument("--steps", type=int, default=2000, help="steps per round and workload")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "hot_path.json")
    args = ap.parse_args()
    rec = record.header("bench_hot_path")
    results = asyncio.run(_main(args))
    for w, r in results.items():
        print(f"{w:>11}: hot {r['hot_cpu_us']:7.1f} µs/step   old {r['old_cpu_us']:7.1f} µs/step   old/hot {r['old_over_hot']:.2f}"
              f"   (rounds hot {r['hot_rounds_us']}, old {r['old_rounds_us']})")
    rec.update({"settings": {"episodes": args.episodes, "steps": args.steps, "rounds": args.rounds,
                             "models_dir": str(args.models_dir), "model": "stubbed (serving code only)"},
                "results": results})
    record.write(args.out, record.finish(rec))
    print(f"load average {rec['machine']['load_average_start']} -> {rec['machine']['load_average_end']}")


if __name__ == "__main__":
    main()
