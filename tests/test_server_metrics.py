"""``/metrics`` counts steps, retries, errors by code, live episodes and the loaded models."""

from __future__ import annotations

import httpx
from prometheus_client.parser import text_string_to_metric_families

OBS = [0.5, -0.25, 0.0, 0.1]


def samples(url: str) -> dict[tuple[str, tuple[tuple[str, str], ...]], float]:
    r = httpx.get(f"{url}/metrics")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/plain")
    return {(s.name, tuple(sorted(s.labels.items()))): s.value for fam in text_string_to_metric_families(r.text) for s in fam.samples}


def test_metrics_reflect_steps_errors_and_episodes(live_server_factory, models_dir):
    srv = live_server_factory(models_dir=models_dir, default_model="dtpro-smoke", max_body_bytes=1024)
    url = srv.url
    eid = httpx.post(f"{url}/v1/episodes", json={}).json()["episode_id"]
    httpx.post(f"{url}/v1/episodes", json={"model": "dt-smoke"})
    for t in range(3):
        assert httpx.post(f"{url}/v1/episodes/{eid}/step", json={"observation": OBS, "reward": 0.1, "step": t}).status_code == 200
    httpx.post(f"{url}/v1/episodes/{eid}/step", json={"observation": OBS, "reward": 0.1, "step": 2})  # retry
    httpx.post(f"{url}/v1/episodes/{eid}/step", json={"observation": OBS, "reward": 0.1, "step": 9})  # out of order
    httpx.post(f"{url}/v1/episodes/{eid}/step", json={"observation": OBS[:2], "reward": 0.1, "step": 3})  # wrong length
    httpx.post(f"{url}/v1/episodes/{eid}/step", content=b"0" * 2000)  # too large
    httpx.get(f"{url}/v1/episodes/nope")

    m = samples(url)
    assert m[("dtpro_steps_total", (("model", "dtpro-smoke"),))] == 3
    assert m[("dtpro_step_retries_total", (("model", "dtpro-smoke"),))] == 1
    assert m[("dtpro_step_latency_seconds_count", (("model", "dtpro-smoke"),))] == 4  # answered steps, retries included
    assert m[("dtpro_model_latency_seconds_count", (("model", "dtpro-smoke"),))] == 3  # the retry ran no model
    for code in ("step_out_of_order", "invalid_observation", "payload_too_large", "episode_not_found"):
        assert m[("dtpro_errors_total", (("code", code),))] == 1, code
    assert m[("dtpro_episodes_started_total", (("model", "dtpro-smoke"),))] == 1
    assert m[("dtpro_episodes_live", ())] == 2
    assert m[("dtpro_ready", ())] == 1
    info = {dict(labels)["model"]: dict(labels) for (name, labels), _ in m.items() if name == "dtpro_model_info"}
    assert set(info) == {"dtpro-smoke", "dt-smoke"}
    assert info["dtpro-smoke"]["default"] == "true" and info["dtpro-smoke"]["method"] == "dtpro"
    models = {x["name"]: x for x in httpx.get(f"{url}/v1/models").json()["models"]}
    assert info["dt-smoke"]["version"] == models["dt-smoke"]["version"]

    httpx.delete(f"{url}/v1/episodes/{eid}")
    assert samples(url)[("dtpro_episodes_live", ())] == 1
