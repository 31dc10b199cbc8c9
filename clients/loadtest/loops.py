"""The closed loop (N env episodes) and the open loop (a constant arrival rate), see :mod:`clients.loadtest`."""

from __future__ import annotations

import asyncio
import contextlib
import math
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import asdict
from typing import Any

import numpy as np

from clients.loadtest.api import ApiCallError, ClientKind, EpisodeApi, Protocol, episode_apis
from clients.loadtest.stats import CpuWindow, RunResult, latency_summary


def _obs_list(obs: Any) -> list[float]:
    return np.asarray(obs, np.float64).ravel().tolist()


def _new_loop() -> asyncio.AbstractEventLoop:
    """uvloop when installed (the generator's own overhead is what we minimise), else asyncio's."""
    try:
        import uvloop

        return uvloop.new_event_loop()
    except ImportError:  # pragma: no cover - uvloop is in the serve extra
        return asyncio.new_event_loop()


def run_sync(coro: Any) -> Any:
    """Run a coroutine on a fresh (uv)loop; the CLI and the benchmark call the loops this way."""
    loop = _new_loop()
    try:
        return loop.run_until_complete(coro)
    finally:
        loop.close()


# ----------------------------------------------------------------------------------- closed loop
async def closed_loop(
    url: str,
    concurrency: int,
    duration_s: float,
    warmup_s: float,
    env_factory: Callable[[], Any] | None = None,
    model: str | None = None,
    target_return: float | None = None,
    api_key: str | None = None,
    seed: int = 0,
    timeout_s: float = 10.0,
    client: ClientKind = "lean",
    server_pid: int | None = None,
    max_steps: int = 2_000_000,
    envs: Sequence[Any] | None = None,
    protocol: Protocol = "v1",
) -> RunResult:
    """N episodes, each a real env stepping through the API; stops issuing at warm-up + duration.

    ``max_steps`` bounds the whole run's step requests whatever the clock says. A step answered
    503 is resent after its Retry-After (capped at 1 s; counted as an error); any other failed step
    abandons that episode and starts a new one (counted). ``envs`` (at least ``concurrency``, reused
    across runs and left open) saves building them again; otherwise ``env_factory`` makes one each.
    ``protocol="v2"``: the steps go over the Open Inference Protocol (``model`` needed), see
    :mod:`clients.loadtest.api`.
    """
    own_envs = envs is None
    if envs is None:
        assert env_factory is not None, "give env_factory or envs"
        envs = [env_factory() for _ in range(concurrency)]
    elif len(envs) < concurrency:
        raise ValueError(f"{len(envs)} envs for {concurrency} episodes")
    res = RunResult("closed", url, client, concurrency, None, warmup_s, duration_s, protocol=protocol)
    errors: Counter[str] = Counter()
    lat: list[float] = []
    state = {"issued": 0, "started": 0, "finished": 0}
    t0 = time.perf_counter()
    t_measure, t_end = t0 + warmup_s, t0 + warmup_s + duration_s
    cpu = CpuWindow(server_pid)

    def note_error(exc: ApiCallError, t_start: float) -> None:
        if t_measure <= t_start < t_end:
            errors[f"{exc.kind} {exc.code}".strip()] += 1

    async def one(i: int, api: EpisodeApi) -> None:
        env = envs[i]
        ep_seed = seed + i * 100_000
        while time.perf_counter() < t_end and state["issued"] < max_steps:
            t_req = time.perf_counter()
            try:
                created = await api.create(model, target_return)
            except ApiCallError as exc:
                note_error(exc, t_req)
                await asyncio.sleep(min(exc.retry_after_s, 1.0) if exc.kind == "503" else 0.05)
                continue
            state["started"] += 1
            eid = created["episode_id"]
            obs, _ = env.reset(seed=ep_seed)
            ep_seed += 1
            reward, t, alive = 0.0, 0, True
            while alive and time.perf_counter() < t_end and state["issued"] < max_steps:
                state["issued"] += 1
                t_req = time.perf_counter()
                try:
                    out = await api.step(eid, _obs_list(obs), float(reward), t)
                except ApiCallError as exc:
                    note_error(exc, t_req)
                    if exc.kind == "503":
                        await asyncio.sleep(min(exc.retry_after_s, 1.0))
                        continue  # resend the same step
                    alive = False  # 404/409/…: this episode is lost; start another
                    continue
                t_done = time.perf_counter()
                if t_req >= t_measure and t_done <= t_end:
                    lat.append(t_done - t_req)
                obs, reward, term, trunc, _ = env.step(np.asarray(out["action"], np.float32))
                t += 1
                if term or trunc:
                    alive = False
                    state["finished"] += 1
            with contextlib.suppress(ApiCallError):
                await api.end(eid)

    async def start_cpu_at_measure() -> None:
        await asyncio.sleep(max(0.0, t_measure - time.perf_counter()))
        cpu.start()

    async with episode_apis(url, concurrency, api_key, timeout_s, client, protocol) as (apis, counters):
        cpu_task = asyncio.create_task(start_cpu_at_measure())
        await asyncio.gather(*(one(i, a) for i, a in enumerate(apis)))
        await cpu_task
        res.cpu = cpu.stop(len(lat))
        res.transport = asdict(counters)
    for env in envs if own_envs else ():
        with contextlib.suppress(Exception):
            env.close()
    res.steps_ok = len(lat)
    res.achieved_rate = len(lat) / duration_s
    res.latency = latency_summary(lat)
    res.errors = dict(errors)
    res.error_count = sum(errors.values())
    res.episodes_started, res.episodes_finished = state["started"], state["finished"]
    if state["issued"] >= max_steps:
        res.notes.append(f"stopped at max_steps={max_steps}")
    return res


# ------------------------------------------------------------------------------------- open loop
def intended_send_times(t0: float, rate: float, n: int) -> np.ndarray:
    """The open-loop schedule: request i is due at ``t0 + i / rate`` (independent of any response)."""
    return t0 + np.arange(n, dtype=np.float64) / rate


def slot_schedule(n_requests: int, slots: int) -> list[np.ndarray]:
    """Request indices per episode slot, round-robin: slot s sends requests s, s + P, s + 2P, …"""
    return [np.arange(s, n_requests, slots) for s in range(slots)]


async def open_loop(
    url: str,
    rate: float,
    duration_s: float,
    warmup_s: float,
    trajectories: Sequence[tuple[np.ndarray, np.ndarray]],
    slots: int = 256,
    model: str | None = None,
    api_key: str | None = None,
    timeout_s: float = 10.0,
    client: ClientKind = "lean",
    server_pid: int | None = None,
    start_delay_s: float = 0.0,
    keep_samples: bool = False,
    protocol: Protocol = "v1",
) -> RunResult:
    """Send step requests at ``rate``/s for warm-up + duration over ``slots`` episodes.

    ``trajectories`` are (observations (T, obs_dim), rewards (T,)) pairs, e.g. recorded from the env;
    slot s replays trajectory ``s % len(trajectories)`` in a loop (the server does not check that
    observations follow from its actions; open loop measures the server, not the policy). A request
    whose episode is still waiting on its previous step starts late; its latency still counts from
    its intended time. The total count is fixed by the schedule: ``rate * (warmup + duration)``.
    """
    n_total = int(math.ceil(rate * (warmup_s + duration_s)))
    res = RunResult("open", url, client, slots, rate, warmup_s, duration_s, protocol=protocol)
    errors: Counter[str] = Counter()
    measured_lat: list[float] = []
    done_times: list[float] = []
    state = {"started": 0}
    samples: list[tuple[int, float, float, float, bool]] = []

    async with episode_apis(url, slots, api_key, timeout_s, client, protocol) as (apis, counters):
        # episodes first (not part of the schedule): one per slot
        eids: list[str | None] = [None] * slots

        async def create(s: int) -> None:
            for _ in range(5):
                try:
                    eids[s] = (await apis[s].create(model, None))["episode_id"]
                    state["started"] += 1
                    return
                except ApiCallError as exc:
                    await asyncio.sleep(min(exc.retry_after_s, 1.0) if exc.kind == "503" else 0.05)

        await asyncio.gather(*(create(s) for s in range(slots)))
        t0 = time.perf_counter() + start_delay_s + 0.05
        due = intended_send_times(t0, rate, n_total)
        t_measure, t_end = t0 + warmup_s, t0 + warmup_s + duration_s
        cpu = CpuWindow(server_pid)

        async def slot(s: int, idx: np.ndarray) -> None:
            api, eid = apis[s], eids[s]
            obs_seq, rew_seq = trajectories[s % len(trajectories)]
            step = 0
            for i in idx:
                intended = float(due[i])
                # asyncio runs a timer up to its clock resolution early (and on another clock than
                # perf_counter), so sleep until the intended time has really passed: never send early
                while (wait := intended - time.perf_counter()) > 0:
                    await asyncio.sleep(wait)
                measured = t_measure <= intended < t_end
                if eid is None:
                    if measured:
                        errors["no_episode"] += 1
                    continue
                j = step % len(obs_seq)
                t_sent = time.perf_counter()
                try:
                    await api.step(eid, obs_seq[j].tolist(), float(rew_seq[j]) if step else 0.0, step)
                    step += 1
                    t_done = time.perf_counter()
                    if measured:
                        # from the intended time: the wait for a late slot (t_sent > intended) counts
                        measured_lat.append(t_done - intended)
                        done_times.append(t_done)
                        if keep_samples:
                            samples.append((int(i), intended, t_sent, t_done, True))
                except ApiCallError as exc:
                    if measured:
                        errors[f"{exc.kind} {exc.code}".strip()] += 1
                        if keep_samples:
                            samples.append((int(i), intended, t_sent, time.perf_counter(), False))
                    if exc.kind not in ("503", "timeout", "reset"):
                        eid = None  # 404/409: this slot's episode is gone
                    # 503: this step is shed; the next scheduled request resends the same index

        async def start_cpu() -> None:
            await asyncio.sleep(max(0.0, t_measure - time.perf_counter()))
            cpu.start()

        cpu_task = asyncio.create_task(start_cpu())
        await asyncio.gather(*(slot(s, idx) for s, idx in enumerate(slot_schedule(n_total, slots))))
        await cpu_task
        res.cpu = cpu.stop(len(measured_lat))
        for s, eid in enumerate(eids):
            if eid is not None:
                with contextlib.suppress(ApiCallError):
                    await apis[s].end(eid)
        res.transport = asdict(counters)

    # achieved: answered requests of the window over the time it took to answer them (a server
    # that falls behind stretches the denominator past the window's end)
    span = max(duration_s, (max(done_times) - t_measure) if done_times else duration_s)
    res.steps_ok = len(measured_lat)
    res.achieved_rate = len(measured_lat) / span
    res.latency = latency_summary(measured_lat)
    res.errors = dict(errors)
    res.error_count = sum(errors.values())
    res.episodes_started = state["started"]
    if keep_samples:
        res.samples = sorted(samples)
    return res


def record_trajectories(env_factory: Callable[[], Any], n: int, steps: int, seed: int = 0) -> list[tuple[np.ndarray, np.ndarray]]:
    """Observation/reward sequences from the real env under random actions, for open-loop replay."""
    out = []
    env = env_factory()
    rng = np.random.default_rng(seed)
    for k in range(n):
        obs, _ = env.reset(seed=seed + k)
        os_, rs = [], [0.0]
        for _ in range(steps):
            os_.append(np.asarray(obs, np.float64))
            obs, r, term, trunc, _ = env.step(rng.uniform(env.action_space.low, env.action_space.high).astype(np.float32))
            rs.append(float(r))
            if term or trunc:
                obs, _ = env.reset()
        out.append((np.stack(os_), np.asarray(rs[:-1])))
    env.close()
    return out
