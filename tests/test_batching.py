"""Cross-episode micro-batching (serving/batching.py): same inputs, same results, order kept, bounded queue.

No timing assertions: a batch window is only used to make steps meet in one batch.
"""

from __future__ import annotations

import asyncio
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import numpy as np
import pytest

from serving.batching import BatchBuffers, BatcherOverloaded, MicroBatcher, batchable, fill_row
from serving.client import AsyncDTProClient
from serving.episode_store import ContextRing
from serving.model_registry import LoadedModel

# a batched row may differ from its batch-1 result in the last float32 bits (other GEMM blockings);
# on the development machine it is bit-identical (docs/serving-performance.md)
ATOL = 1e-6


@pytest.fixture(scope="module")
def dtpro_model(smoke_bundle_dir: Path) -> LoadedModel:
    return LoadedModel.load(smoke_bundle_dir)


@pytest.fixture(scope="module")
def dt_model(dt_bundle_dir: Path) -> LoadedModel:
    return LoadedModel.load(dt_bundle_dir)


@pytest.fixture(scope="module")
def executor():
    with ThreadPoolExecutor(2) as ex:
        yield ex


def _ring(model: LoadedModel, steps: int, rng: np.random.Generator) -> ContextRing:
    m = model.manifest
    ring = model.new_ring()
    for t in range(steps):
        ring.push(float(rng.normal()), rng.normal(size=m.obs_dim).astype(np.float32),
                  rng.normal(size=model.plan_width).astype(np.float32), t)
        ring.set_last_action(rng.uniform(-1, 1, m.act_dim).astype(np.float32))
    return ring


def _cases(model: LoadedModel, n: int, seed: int = 0) -> list[tuple[ContextRing, np.ndarray, np.float32, int]]:
    """Rings at every kind of fill level: empty, partial, exactly K-1, full, wrapped several times."""
    rng = np.random.default_rng(seed)
    k = model.manifest.context_length
    levels = [0, 1, k - 2, k - 1, k, k + 1, 2 * k + 3, 5 * k - 1]
    out = []
    for i in range(n):
        steps = levels[i % len(levels)]
        out.append((_ring(model, steps, rng), rng.normal(size=model.manifest.obs_dim).astype(np.float32),
                    np.float32(rng.normal()), min(steps, model.manifest.max_timestep - 1)))
    return out


@pytest.mark.parametrize("which", ["dtpro", "dt"])
def test_a_batch_row_is_exactly_the_window_the_unbatched_path_builds(which, dtpro_model, dt_model):
    model = dtpro_model if which == "dtpro" else dt_model
    m = model.manifest
    cases = _cases(model, 16)
    bufs = BatchBuffers(16, m.context_length, m.obs_dim, m.act_dim, model.plan_width)
    # dirty buffers first: rows are reused, so every padded slot must be rewritten
    for arr in (bufs.rtg, bufs.states, bufs.plans, bufs.actions, bufs.mask):
        arr.fill(7.0)
    bufs.timesteps.fill(7)
    for r, (ring, s, rtg, t) in enumerate(cases):
        before = [a.copy() for a in ring.arrays()]
        fill_row(bufs, r, ring, float(rtg), s, t)
        w = ring.window_with(float(rtg), s, np.zeros(model.plan_width, np.float32), t)
        for name, arr in (("rtg", bufs.rtg), ("states", bufs.states), ("plans", bufs.plans), ("actions", bufs.actions),
                          ("timesteps", bufs.timesteps), ("attention_mask", bufs.mask)):
            np.testing.assert_array_equal(arr[r], w[name][0], err_msg=f"row {r} {name}")
        np.testing.assert_array_equal(bufs.s_now[r], s)
        assert bufs.r_now[r, 0] == rtg
        assert all(np.array_equal(a, b) for a, b in zip(before, ring.arrays()))  # the ring is only read


@pytest.mark.parametrize("which", ["dtpro", "dt"])
@pytest.mark.parametrize("batch", [1, 3, 8])
def test_batched_results_equal_unbatched(which, batch, dtpro_model, dt_model, executor):
    model = dtpro_model if which == "dtpro" else dt_model
    cases = _cases(model, batch, seed=batch)
    ref = [model.infer(*c) for c in cases]

    async def run() -> tuple[list, MicroBatcher]:
        # a long window so that all `batch` steps meet in one batch (it runs once full)
        mb = MicroBatcher(model, executor, max_size=batch, window_s=5.0)
        return await asyncio.gather(*(mb.infer(*c) for c in cases)), mb

    got, mb = asyncio.run(run())
    assert mb.stats.batches == 1 and mb.stats.max_batch == batch
    for (z, a), (z_ref, a_ref) in zip(got, ref):
        np.testing.assert_allclose(z, z_ref, rtol=0, atol=ATOL)
        np.testing.assert_allclose(a, a_ref, rtol=0, atol=ATOL)
        assert a.dtype == np.float32 and a.shape == a_ref.shape
    assert all(np.all(a >= model.action_low) and np.all(a <= model.action_high) for _, a in got)


def test_a_lone_step_runs_at_once_and_steps_arriving_meanwhile_share_the_next_batch(dtpro_model, executor):
    cases = _cases(dtpro_model, 9)

    async def run() -> MicroBatcher:
        mb = MicroBatcher(dtpro_model, executor, max_size=64, window_s=0.0, max_inflight=1)
        await asyncio.gather(*(mb.infer(*c) for c in cases))
        return mb

    mb = asyncio.run(run())
    # the first step found the executor idle and went alone; the other 8 arrived while it ran
    assert mb.stats.rows == 9 and mb.stats.batches == 2 and mb.stats.max_batch == 8


def test_the_queue_bound_refuses_steps_beyond_it_and_recovers(dtpro_model, executor):
    cases = _cases(dtpro_model, 5)

    async def run_bounded() -> tuple[list, MicroBatcher]:
        mb = MicroBatcher(dtpro_model, executor, max_size=3, window_s=5.0, max_queued=3)
        out = await asyncio.gather(*(mb.infer(*c) for c in cases[:4]), return_exceptions=True)
        out.append(await mb.infer(*cases[4]))  # the queue drained: accepted again
        return out, mb

    out, mb = asyncio.run(run_bounded())
    assert [isinstance(o, BatcherOverloaded) for o in out] == [False, False, False, True, False]
    assert mb.stats.overloaded == 1 and mb.queued == 0


def test_a_failing_batch_fails_each_of_its_steps_and_the_next_batch_works(dtpro_model, executor, monkeypatch):
    cases = _cases(dtpro_model, 3)
    calls = {"n": 0}
    real_act = dtpro_model.bundle.act

    def flaky_act(*a, **kw):
        calls["n"] += 1
        if calls["n"] == 1:
            raise RuntimeError("onnxruntime failed")
        return real_act(*a, **kw)

    monkeypatch.setattr(dtpro_model.bundle, "act", flaky_act)

    async def run() -> tuple[list, tuple]:
        mb = MicroBatcher(dtpro_model, executor, max_size=2, window_s=5.0)
        failed = await asyncio.gather(*(mb.infer(*c) for c in cases[:2]), return_exceptions=True)
        ok = await asyncio.wait_for(asyncio.gather(mb.infer(*cases[2])), 60)
        return failed, ok[0]

    failed, ok = asyncio.run(run())
    assert all(isinstance(f, RuntimeError) for f in failed)
    monkeypatch.setattr(dtpro_model.bundle, "act", real_act)
    np.testing.assert_allclose(ok[1], dtpro_model.infer(*cases[2])[1], atol=ATOL, rtol=0)


def test_fp32_and_static_int8_models_are_batched_dynamic_int8_is_not(dtpro_model):
    assert batchable(dtpro_model) == (True, "")
    m = dtpro_model.manifest

    def labelled(quantization: str) -> LoadedModel:
        q = m.model_copy(update={"policy": m.policy.model_copy(update={"quantization": quantization})})
        bundle = dtpro_model.bundle.__class__(dtpro_model.bundle.path, q, dtpro_model.bundle.policy,
                                              dtpro_model.bundle.encoder, None)
        return LoadedModel(dtpro_model.name, bundle, dtpro_model.action_low, dtpro_model.action_high)

    ok, why = batchable(labelled("int8-dynamic"))
    assert not ok and "policy.onnx" in why
    # static int8 is batch-invariant (tests/test_quantize.py checks it bit for bit), so it is batched
    assert batchable(labelled("int8-static")) == (True, "")


# ------------------------------------------------------------------------- through the server
@pytest.fixture(scope="module")
def batched_server(live_server_factory, models_dir):
    # a 20 ms window makes concurrent steps of different episodes meet in batches; one worker thread
    # (one batch in flight) lets a test hold the model so that steps queue behind it (_hold_first_call)
    return live_server_factory(models_dir=models_dir, default_model="dtpro-smoke", batch_max_size=16, batch_window_ms=20.0,
                               worker_threads=1)


def _hold_first_call(batcher: MicroBatcher, until_queued: int, guard_s: float = 30.0) -> tuple[object, object]:
    """Make the model's first call wait until ``until_queued`` steps are queued behind it (or ``guard_s``).

    With one batch in flight, the steps that arrive meanwhile go out together in the next batch, so
    batching is certain whatever the OS scheduler and the machine's load do. Returns (bundle, act) to
    restore.
    """
    bundle, act = batcher.model.bundle, batcher.model.bundle.act
    first = threading.Event()

    def held_act(*args, **kwargs):
        if not first.is_set():
            first.set()
            deadline = time.monotonic() + guard_s  # a hang guard only: the wait ends on the queue count
            while batcher.queued < until_queued and time.monotonic() < deadline:
                time.sleep(0.002)
        return act(*args, **kwargs)

    bundle.act = held_act
    return bundle, act


def _expected_actions(model: LoadedModel, observations: np.ndarray, rewards: np.ndarray, target: float) -> np.ndarray:
    """What the server must answer, step by step, computed unbatched (the service's own semantics)."""
    m = model.manifest
    ring, rtg, out = model.new_ring(), target, []
    for t, (o, r) in enumerate(zip(observations, rewards)):
        rtg = rtg - float(r) * m.reward_scale if t else rtg
        s = model.bundle.normalize_states(np.asarray(o, np.float32))
        rs = np.float32(model.bundle.scale_rtg(rtg))
        ts = model.clamp_timestep(t)
        z, a = model.infer(ring, s, rs, ts)
        ring.push(float(rs), s, z, ts)
        ring.set_last_action(a)
        out.append(a)
    return np.asarray(out)


def test_concurrent_episodes_through_the_batcher_each_keep_their_own_order(batched_server, dtpro_model, dt_model):
    n_eps, n_steps = 6, 30
    rng = np.random.default_rng(3)
    names = ["dtpro-smoke" if i % 3 else "dt-smoke" for i in range(n_eps)]  # two models: never in one batch
    obs = rng.normal(0.0, 1.0, (n_eps, n_steps, 4))
    rew = rng.uniform(0, 1, (n_eps, n_steps))

    async def drive(c: AsyncDTProClient, i: int) -> tuple[np.ndarray, float]:
        ep = await c.create_episode(names[i])
        got = []
        for t in range(n_steps):
            got.append((await c.step(ep.episode_id, obs[i, t], float(rew[i, t]), t)).action)
            if t % 7 == 3:  # an idempotent resend mid-episode gets the same answer, changes nothing
                again = await c.step(ep.episode_id, obs[i, t], float(rew[i, t]), t)
                assert again.action == got[-1]
        await c.end_episode(ep.episode_id)
        return np.asarray(got, np.float32), ep.target_return

    async def main() -> list:
        async with AsyncDTProClient(batched_server.url, timeout=60) as c:
            return await asyncio.gather(*(drive(c, i) for i in range(n_eps)))

    dtpro_batcher = batched_server.app.state.runtime.service.batchers["dtpro-smoke"]
    bundle, act = _hold_first_call(dtpro_batcher, until_queued=names.count("dtpro-smoke"))
    try:
        results = asyncio.run(main())
    finally:
        bundle.act = act
    for i, (got, target) in enumerate(results):
        model = dtpro_model if names[i] == "dtpro-smoke" else dt_model
        np.testing.assert_allclose(got, _expected_actions(model, obs[i], rew[i], target), rtol=0, atol=ATOL,
                                   err_msg=f"episode {i} ({names[i]})")
    stats = {name: b.stats for name, b in batched_server.app.state.runtime.service.batchers.items()}
    assert stats["dtpro-smoke"].max_batch > 1, stats  # steps of different episodes did share calls (held first call)
    assert stats["dtpro-smoke"].rows >= 4 * n_steps


def test_past_the_queue_bound_the_server_answers_503_and_the_step_can_be_resent(live_server_factory, models_dir):
    srv = live_server_factory(models_dir=models_dir, default_model="dtpro-smoke", batch_max_size=8,
                              batch_window_ms=100.0, batch_max_queued=2)
    body = {"observation": [0.5, -0.25, 0.0, 0.1], "reward": 0.0, "step": 0}
    bundle = srv.app.state.runtime.registry.get(None).bundle
    release, act = threading.Event(), bundle.act

    def held_act(*args, **kwargs):  # the two accepted steps wait until every other one was refused
        release.wait(30)
        return act(*args, **kwargs)

    async def main() -> tuple[list[httpx.Response], list[str]]:
        async with httpx.AsyncClient(base_url=srv.url, timeout=60) as h:
            eids = [(await h.post("/v1/episodes", json={})).json()["episode_id"] for _ in range(6)]
            tasks = [asyncio.create_task(h.post(f"/v1/episodes/{e}/step", json=body)) for e in eids]
            try:
                # while the model is held the queue stays at its bound of 2: the other 4 must be answered 503
                for _ in range(3000):
                    if sum(t.done() for t in tasks) >= 4:
                        break
                    await asyncio.sleep(0.01)
            finally:
                release.set()
            answers = [await t for t in tasks]
            # every refused step left its episode untouched: resending the same step 0 works
            for e, r in zip(eids, answers):
                if r.status_code == 503:
                    assert (await h.post(f"/v1/episodes/{e}/step", json=body)).status_code == 200
            return list(answers), eids

    bundle.act = held_act
    try:
        answers, _ = asyncio.run(main())
    finally:
        bundle.act = act
    codes = sorted(r.status_code for r in answers)
    assert codes.count(200) >= 2 and codes.count(503) >= 1 and set(codes) <= {200, 503}, codes
    for r in answers:
        if r.status_code == 503:
            assert r.json()["error"]["code"] == "capacity_exhausted"
            assert r.headers["retry-after"] == "1"


def test_a_full_server_sheds_steps_before_parsing_their_body(live_server_factory, smoke_bundle_dir, tmp_path):
    """With one model and its queue full, a step is refused with 503 before its body is read: even a
    malformed body gets the 503, and once the queue drains the same body gets its 422."""
    import shutil
    import threading

    shutil.copytree(smoke_bundle_dir, tmp_path / smoke_bundle_dir.name)
    srv = live_server_factory(models_dir=tmp_path, batch_max_size=1, batch_max_queued=2, worker_threads=1)
    bundle = srv.app.state.runtime.registry.get(None).bundle
    release, act = threading.Event(), bundle.act

    def held_act(*args, **kwargs):
        release.wait(30)
        return act(*args, **kwargs)

    bundle.act = held_act
    body = {"observation": [0.5, -0.25, 0.0, 0.1], "reward": 0.0, "step": 0}
    batcher = next(iter(srv.app.state.runtime.service.batchers.values()))

    async def main() -> tuple[list[int], httpx.Response, httpx.Response]:
        async with httpx.AsyncClient(base_url=srv.url, timeout=60) as h:
            eids = [(await h.post("/v1/episodes", json={})).json()["episode_id"] for _ in range(3)]
            try:
                pending = [asyncio.create_task(h.post(f"/v1/episodes/{e}/step", json=body)) for e in eids[:2]]
                for _ in range(3000):  # one step runs (held), one waits: the queue bound is reached
                    if batcher.queued == 2:
                        break
                    await asyncio.sleep(0.01)
                assert batcher.queued == 2
                shed = await h.post(f"/v1/episodes/{eids[2]}/step", content=b"{not json", headers={"content-type": "application/json"})
            finally:
                release.set()
            codes = [(await t).status_code for t in pending]
            after = await h.post(f"/v1/episodes/{eids[2]}/step", content=b"{not json", headers={"content-type": "application/json"})
            return codes, shed, after

    try:
        codes, shed, after = asyncio.run(main())
    finally:
        bundle.act = act
    assert codes == [200, 200]
    assert shed.status_code == 503 and shed.json()["error"]["code"] == "capacity_exhausted", shed.text
    assert shed.headers["retry-after"] == "1"
    assert batcher.stats.overloaded == 0  # refused at the door, not by the batcher
    assert after.status_code == 422 and after.json()["error"]["code"] == "validation_error"


def test_the_step_route_refuses_a_dependency_its_handler_would_skip():
    from fastapi import APIRouter, Depends

    from serving.routes import step_episode
    from serving.step_route import StepRoute

    async def audit() -> None:
        return None

    router = APIRouter(dependencies=[Depends(audit)])
    with pytest.raises(TypeError, match="audit"):
        router.add_api_route("/x/{episode_id}/step", step_episode, methods=["POST"], route_class_override=StepRoute)
