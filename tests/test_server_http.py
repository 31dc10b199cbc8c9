"""The served policy over real HTTP (uvicorn on loopback) acts exactly as ``run_episodes`` does.

Also: the ``dtpro drive`` command, the async client, idempotent retries (explicit, and by the client
after a lost response) and concurrent requests on one episode and on many.
"""

from __future__ import annotations

import asyncio
import json
import threading
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import numpy as np
import pytest
from reference_episode import reference

from clients.driver import make_env, run_episode
from dtpro_core.scoring import normalized_score
from serving.client import AsyncDTProClient, DTProClient


def _bundle(models_dir: Path, name: str) -> Path:
    return models_dir / name


@pytest.mark.parametrize("model", ["dtpro-smoke", "dt-smoke"])
def test_a_full_episode_over_http_equals_run_episodes(live_server, models_dir, model):
    seed = 7
    with DTProClient(live_server.url) as c:
        info = next(m for m in c.models().models if m.name == model)
        env = make_env(info.env_id)
        rep = run_episode(c, env, info, seed, target_return=None, record_actions=True)
    ref = reference(_bundle(models_dir, model), seed)
    assert rep.length == len(ref.actions) == 300
    np.testing.assert_array_equal(np.asarray(rep.actions, np.float32), ref.actions)  # exact, every step
    assert rep.return_ == ref.episode_return
    assert rep.normalized_score == pytest.approx(normalized_score(ref.episode_return, info.ref_min_score, info.ref_max_score))


def test_dtpro_drive_reports_return_and_normalized_score(live_server, models_dir, capsys):
    from dtpro_cli.main import main

    assert main(["drive", "--url", live_server.url, "--episodes", "1", "--seed", "3"]) == 0
    out = json.loads(capsys.readouterr().out)
    ref = reference(_bundle(models_dir, "dtpro-smoke"), 3)
    assert out["model"] == "dtpro-smoke" and out["env_id"] == "maze2d-umaze-dense" and out["seeds"] == [3]
    assert out["return_mean"] == ref.episode_return
    models = DTProClient(live_server.url).models()
    info = next(m for m in models.models if m.name == "dtpro-smoke")
    assert out["normalized_score_mean"] == pytest.approx(normalized_score(ref.episode_return, info.ref_min_score, info.ref_max_score))


def test_the_async_client_gets_the_same_actions(live_server, models_dir):
    ref = reference(_bundle(models_dir, "dt-smoke"), 11)

    async def main() -> list[list[float]]:
        async with AsyncDTProClient(live_server.url) as c:
            assert await c.health()
            ep = await c.create_episode("dt-smoke")
            got = [(await c.step(ep.episode_id, ref.observations[t], ref.rewards[t], t)).action for t in range(25)]
            summary = await c.end_episode(ep.episode_id)
            assert summary.steps == 25 and summary.total_reward == pytest.approx(ref.rewards[:25].sum())
            return got

    np.testing.assert_array_equal(np.asarray(asyncio.run(main()), np.float32), ref.actions[:25])


def test_a_retried_step_returns_the_identical_action(live_server):
    with DTProClient(live_server.url) as c:
        ep = c.create_episode()
        body = {"observation": [0.5, -0.25, 0.0, 0.1], "reward": 0.0, "step": 0}
        first = httpx.post(f"{live_server.url}/v1/episodes/{ep.episode_id}/step", json=body)
        again = httpx.post(f"{live_server.url}/v1/episodes/{ep.episode_id}/step", json=body)
        assert first.status_code == again.status_code == 200
        assert first.json() == again.json()
        assert c.get_episode(ep.episode_id).steps == 1  # the retry did not append a second step
        c.step(ep.episode_id, [0.4, -0.2, 0.0, 0.1], 0.3, 1)
        summary = c.end_episode(ep.episode_id)
        assert summary.steps == 2 and summary.total_reward == pytest.approx(0.3)


class LoseFirstStepResponse(httpx.HTTPTransport):
    """The server handles the step, then the response is lost (as when a connection drops)."""

    def __init__(self) -> None:
        super().__init__()
        self.lost = 0

    def handle_request(self, request: httpx.Request) -> httpx.Response:
        resp = super().handle_request(request)
        if request.url.path.endswith("/step") and self.lost == 0:
            resp.read()
            resp.close()
            self.lost += 1
            raise httpx.ReadError("simulated lost response", request=request)
        return resp


def test_the_client_resends_a_step_whose_response_was_lost(live_server, models_dir):
    ref = reference(_bundle(models_dir, "dtpro-smoke"), 7)
    transport = LoseFirstStepResponse()
    with DTProClient(live_server.url, transport=transport) as c:
        ep = c.episode()
        actions = [ep.step(ref.observations[t], ref.rewards[t]) for t in range(3)]
        assert transport.lost == 1
        assert c.get_episode(ep.id).steps == 3  # applied once, answered twice
        ep.end()
    np.testing.assert_array_equal(np.asarray(actions), ref.actions[:3])


def test_the_same_step_sent_at_once_never_corrupts_the_episode(live_server, models_dir):
    ref = reference(_bundle(models_dir, "dtpro-smoke"), 7)
    url = live_server.url
    eid = httpx.post(f"{url}/v1/episodes", json={}).json()["episode_id"]
    body = {"observation": ref.observations[0].tolist(), "reward": 0.0, "step": 0}
    barrier = threading.Barrier(8)

    def send(_: int) -> httpx.Response:
        with httpx.Client() as h:
            barrier.wait()
            return h.post(f"{url}/v1/episodes/{eid}/step", json=body)

    with ThreadPoolExecutor(8) as pool:
        answers = list(pool.map(send, range(8)))
    assert {r.status_code for r in answers} == {200}
    assert len({json.dumps(r.json()) for r in answers}) == 1
    # same index, different bodies at once: exactly one wins, the rest are conflicts, nothing half-applied
    bodies = [{"observation": ref.observations[1].tolist(), "reward": float(ref.rewards[1]) + (i > 0) * i, "step": 1} for i in range(6)]
    barrier6 = threading.Barrier(6)

    def send_body(b: dict) -> httpx.Response:
        with httpx.Client() as h:
            barrier6.wait()
            return h.post(f"{url}/v1/episodes/{eid}/step", json=b)

    with ThreadPoolExecutor(6) as pool:
        answers = list(pool.map(send_body, bodies))
    codes = sorted(r.status_code for r in answers)
    assert codes == [200] + [409] * 5
    assert all(r.json()["error"]["code"] == "step_conflict" for r in answers if r.status_code == 409)
    with DTProClient(url) as c:
        assert c.get_episode(eid).steps == 2
        if answers[0].status_code == 200:  # the reference body won: the episode continues exactly as the reference
            for t in range(2, 6):
                assert np.array_equal(np.float32(c.step(eid, ref.observations[t], ref.rewards[t], t).action), ref.actions[t])
        c.end_episode(eid)


def test_many_episodes_at_once_each_act_as_if_alone(live_server, models_dir):
    seeds = [21, 22, 23, 24]
    refs = {s: reference(_bundle(models_dir, "dtpro-smoke" if s % 2 else "dt-smoke"), s) for s in seeds}
    n = 40

    def drive(seed: int) -> np.ndarray:
        ref = refs[seed]
        with DTProClient(live_server.url) as c:
            ep = c.episode("dtpro-smoke" if seed % 2 else "dt-smoke")
            out = [ep.step(ref.observations[t], ref.rewards[t]) for t in range(n)]
            ep.end()
        return np.asarray(out)

    with ThreadPoolExecutor(len(seeds)) as pool:
        results = dict(zip(seeds, pool.map(drive, seeds)))
    for s in seeds:
        np.testing.assert_array_equal(results[s], refs[s].actions[:n], err_msg=f"seed {s}")
