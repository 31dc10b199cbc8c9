"""The images and the compose stack, built and run for real (``docker/build.sh``, then the engine).

- the serving image: no torch and no training code inside it, a non-root user; it refuses to start
  open to the network without API keys (one line naming the fix) and warns when told to run open;
  with a key it turns ready (its own HEALTHCHECK) and an episode through the published port equals
  the in-process rollout of the bundle baked into it, action for action;
- the compose stack (Redis, two replicas on it, nginx in front, from docker/compose.yaml): an episode
  stepped through nginx, one replica killed mid-episode, the episode finished with the same actions,
  the replica started again and answering through nginx;
- the training image: CPU torch 2.13.0, ``dtpro data make`` + ``dtpro train --preset smoke`` +
  ``dtpro export`` inside it, and the bundle it wrote served by the serving image, equal to the
  in-process rollout of that bundle.

The images are built once per session (a few minutes on a fresh machine; layers are cached after).
No engine (neither a working Docker nor podman): skipped, saying why; under CI=true that fails
instead (tests/services.py), because .ci/run installs podman. ``-m 'not containers'`` leaves them out.
"""

from __future__ import annotations

import json
import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest
from containers import ROOT, Engine, build_images, free_port, wait_http_ready
from reference_episode import Trace, reference

pytestmark = pytest.mark.containers

DEFAULT_BUNDLE = ROOT / "exported_models" / "maze2d-umaze-dense"
KEY = "container-test-" + uuid.uuid4().hex
AUTH = {"Authorization": f"Bearer {KEY}"}


@pytest.fixture(scope="session")
def engine(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Engine]:
    # redis and nginx are built only where no registry is reachable (compose uses the public images otherwise)
    eng = build_images(tmp_path_factory.mktemp("containers") / "build.env", ["serve", "train", "redis", "nginx"])
    print(eng.build_log[-1500:])
    yield eng
    eng.cleanup()


def _body(ref: Trace, t: int) -> dict:
    return {"observation": ref.observations[t].tolist(), "reward": float(ref.rewards[t]), "step": t}


def _episode(h: httpx.Client, ref: Trace, steps: range, eid: str, got: list) -> None:
    for t in steps:
        r = h.post(f"/v1/episodes/{eid}/step", json=_body(ref, t), headers=AUTH, timeout=30)
        assert r.status_code == 200, f"step {t}: {r.status_code} {r.text}"
        got.append(r.json()["action"])


# ----------------------------------------------------------------------------- the serving image
def test_the_serving_image_has_no_torch_no_training_code_and_a_non_root_user(engine: Engine):
    probe = (
        "import importlib.util as u, json, os, pathlib, sysconfig\n"
        "site = pathlib.Path(sysconfig.get_paths()['purelib'])\n"
        "print(json.dumps({'uid': os.getuid(), 'torch': u.find_spec('torch') is not None,\n"
        "  'training': u.find_spec('training') is not None, 'clients': u.find_spec('clients') is not None,\n"
        "  'serving': u.find_spec('serving').origin, 'site': sorted(p.name for p in site.iterdir()),\n"
        "  'training_files': [str(p) for p in pathlib.Path('/').glob('opt/**/training/*.py')]}))\n"
    )
    out = engine.cmd("run", "--rm", "--entrypoint", "python", engine.image("serve"), "-c", probe)
    info = json.loads(out.stdout.strip().splitlines()[-1])
    assert info["uid"] != 0
    assert info["torch"] is False and not any(n.startswith("torch") for n in info["site"]), info["site"]
    assert info["training"] is False and info["clients"] is False and info["training_files"] == []
    assert info["serving"].startswith("/opt/venv/"), info["serving"]
    assert "onnxruntime" in info["site"] and "fastapi" in info["site"]


def test_the_serving_image_refuses_to_run_open_and_warns_when_told_to(engine: Engine):
    # the image binds 0.0.0.0 (DTPRO_HOST): without keys it must not start
    out = engine.cmd("run", "--rm", engine.image("serve"), check=False, timeout=120)
    assert out.returncode == 2, out.stdout + out.stderr
    errors = [ln for ln in (out.stdout + out.stderr).splitlines() if ln.startswith("error:")]
    assert len(errors) == 1, out.stdout + out.stderr
    assert "refusing to serve on 0.0.0.0:8000 without API keys" in errors[0]
    assert "DTPRO_API_KEYS" in errors[0] and "DTPRO_ALLOW_OPEN=true" in errors[0]
    assert "Traceback" not in out.stderr

    port = free_port()
    name = engine.run_detached(engine.image("serve"), name=f"dtpro-test-open-{uuid.uuid4().hex[:8]}",
                               env={"DTPRO_ALLOW_OPEN": "true"}, publish=port)
    wait_http_ready(f"http://127.0.0.1:{port}/readyz")
    warnings = [ln for ln in engine.logs(name).splitlines() if ln.startswith("WARNING: serving on 0.0.0.0:8000 with NO API KEYS")]
    assert len(warnings) == 1, engine.logs(name)
    # open really means open: no key needed
    assert httpx.post(f"http://127.0.0.1:{port}/v1/episodes", json={}, timeout=10).status_code == 201
    engine.cmd("rm", "-f", name)


def test_the_serving_image_serves_the_in_process_rollout_through_its_port(engine: Engine):
    ref = reference(DEFAULT_BUNDLE, 11)
    port = free_port()
    t0 = time.monotonic()
    name = engine.run_detached(engine.image("serve"), name=f"dtpro-test-serve-{uuid.uuid4().hex[:8]}",
                               env={"DTPRO_API_KEYS": KEY}, publish=port)
    ready_s = wait_http_ready(f"http://127.0.0.1:{port}/readyz")
    engine.wait_healthy(name)  # the image's own HEALTHCHECK agrees
    print(f"serving container: run -> /readyz 200 in {time.monotonic() - t0:.1f} s (polling {ready_s:.1f} s)")
    with httpx.Client(base_url=f"http://127.0.0.1:{port}") as h:
        assert h.post("/v1/episodes", json={}).status_code == 401  # keys are required
        ep = h.post("/v1/episodes", json={}, headers=AUTH)
        assert ep.status_code == 201, ep.text
        assert ep.json()["model"] == "maze2d-umaze-dense"
        # the docs page's scripts come from the image's own install (the serve extra), not from a CDN
        assert 'src="/docs/static/swagger-ui-bundle.js"' in h.get("/docs").text
        assert h.get("/docs/static/swagger-ui-bundle.js").status_code == 200
        got: list = []
        _episode(h, ref, range(len(ref.actions)), ep.json()["episode_id"], got)
        summary = h.delete(f"/v1/episodes/{ep.json()['episode_id']}", headers=AUTH).json()
    np.testing.assert_array_equal(np.asarray(got, np.float32), ref.actions)  # exact, every step
    assert summary["steps"] == len(ref.actions)
    engine.cmd("rm", "-f", name)


# ----------------------------------------------------------------------------- the compose stack
@pytest.fixture(scope="module")
def stack(engine: Engine) -> Iterator[tuple[str, str, dict[str, str]]]:
    project = f"dtpro-test-{uuid.uuid4().hex[:8]}"
    port = free_port()
    env = {"DTPRO_API_KEYS": KEY, "DTPRO_CLIENT_API_KEY": KEY, "DTPRO_REPLICAS": "2", "DTPRO_LB_BIND": "127.0.0.1",
           "DTPRO_LB_PORT": str(port)}
    try:
        engine.compose(project, "up", "-d", env=env)
        for c in engine.project_containers(project, "server"):
            engine.wait_healthy(c)
        wait_http_ready(f"http://127.0.0.1:{port}/readyz")
        yield project, f"http://127.0.0.1:{port}", env
    finally:
        engine.compose(project, "--profile", "loadtest", "down", "-v", env=env, check=False)


def _steps_answered(engine: Engine, container: str) -> float:
    """The replica's own count of answered steps (dtpro_steps_total), read inside its container."""
    code = ("import urllib.request as u; t = u.urlopen('http://127.0.0.1:8000/metrics', timeout=5).read().decode(); "
            "print(sum(float(l.split()[-1]) for l in t.splitlines() if l.startswith('dtpro_steps_total')))")
    return float(engine.cmd("exec", container, "python", "-c", code).stdout.strip().splitlines()[-1])


def _reload_nginx(engine: Engine, lb: str) -> None:
    """``nginx -s reload`` in the lb container, retried for up to 120 s. nginx resolves ``server``
    through the network's DNS at the gateway; under netavark < 1.9 a restarted replica could change
    the bridge's (the gateway's) MAC, and the lb's stale ARP entry then lost every DNS packet for up
    to about a minute: the reload stalled ~40 s and failed ("host not found in upstream"). compose.sh
    pins the bridge MAC on `up` (asserted in the test), so this normally succeeds at once; the long
    deadline keeps a slow DNS answer from failing the test."""
    deadline = time.monotonic() + 120
    while True:
        t0 = time.monotonic()
        out = engine.cmd("exec", lb, "nginx", "-s", "reload", check=False)
        if out.returncode == 0:
            return
        print(f"nginx -s reload failed after {time.monotonic() - t0:.1f} s: {out.stderr.strip()[-200:]}")
        assert time.monotonic() < deadline, f"nginx -s reload: {out.stdout}{out.stderr}"
        time.sleep(1)


def test_compose_without_api_keys_refuses_to_start(engine: Engine):
    out = engine.compose(f"dtpro-test-{uuid.uuid4().hex[:8]}", "config", env={"DTPRO_API_KEYS": ""}, check=False)
    assert out.returncode != 0
    assert "set DTPRO_API_KEYS" in out.stdout + out.stderr, out.stdout + out.stderr


def test_the_compose_stack_finishes_an_episode_through_nginx_with_a_replica_killed(engine: Engine, stack):
    project, url, env = stack
    servers = engine.project_containers(project, "server")
    assert len(servers) == 2, servers
    bridges = engine.project_bridges(project)
    assert bridges is None or (bridges and all(pinned for _, pinned in bridges.values())), \
        f"compose.sh up did not pin the bridge MAC: {bridges}"
    ref = reference(DEFAULT_BUNDLE, 5)
    n = len(ref.actions)
    got: list = []
    with httpx.Client(base_url=url) as h:
        t0 = time.perf_counter()
        ep = h.post("/v1/episodes", json={}, headers=AUTH)
        assert ep.status_code == 201, ep.text
        eid = ep.json()["episode_id"]
        _episode(h, ref, range(100), eid, got)
        print(f"compose: 100 steps through nginx in {time.perf_counter() - t0:.2f} s")
        both = [_steps_answered(engine, c) for c in servers]
        assert all(s > 0 for s in both), f"round-robin: each replica answered some of the steps {both}"

        # step 100 is sent while one replica is SIGKILLed (`kill`, no graceful stop): nginx resends a
        # request that died with its replica to the other one (proxy_next_upstream); the Redis state
        # makes the other replica answer the same action (as a retry if the dead one saved it)
        answered: list = []
        sender = threading.Thread(target=lambda: answered.append(
            h.post(f"/v1/episodes/{eid}/step", json=_body(ref, 100), headers=AUTH, timeout=60)))
        sender.start()
        time.sleep(0.005)
        engine.cmd("kill", servers[0])
        sender.join(timeout=90)
        assert answered and answered[0].status_code == 200, answered and answered[0].text
        got.append(answered[0].json()["action"])
        assert engine.cmd("inspect", "--format", "{{.State.Running}}", servers[0]).stdout.strip() == "false"
        assert engine.cmd("inspect", "--format", "{{.State.ExitCode}}", servers[0]).stdout.strip() == "137"  # SIGKILL
        _episode(h, ref, range(101, 200), eid, got)  # one replica left

        # the killed replica started again: its new address reaches nginx when nginx resolves the
        # service name again (nginx resolves upstream names at start; docs/deployment.md)
        engine.cmd("start", servers[0])
        engine.wait_healthy(servers[0])
        lb = engine.project_containers(project, "lb")[0]
        _reload_nginx(engine, lb)
        before = _steps_answered(engine, servers[0])
        _episode(h, ref, range(200, n), eid, got)
        assert _steps_answered(engine, servers[0]) > before, "the restarted replica answered no step through nginx"
        summary = h.delete(f"/v1/episodes/{eid}", headers=AUTH).json()
    np.testing.assert_array_equal(np.asarray(got, np.float32), ref.actions)  # exact, every step
    assert summary["steps"] == n and summary["total_reward"] == pytest.approx(ref.rewards.sum())


def test_the_loadtest_service_drives_gymnasium_episodes_through_nginx(engine: Engine, stack):
    # the compose file's client: the training image running `dtpro drive` against http://lb:8000 with
    # DTPRO_CLIENT_API_KEY; its episode on seed 0 is the in-process rollout's, so the return is too
    project, _, env = stack
    out = engine.compose(project, "--profile", "loadtest", "run", "--rm", "loadtest", "drive", "--url", "http://lb:8000",
                         "--episodes", "1", "--seed", "0", env=env, timeout=600)
    text = out.stdout
    summary = json.loads(text[text.index("{"):text.rindex("}") + 1])
    ref = reference(DEFAULT_BUNDLE, 0)
    assert summary["length_mean"] == len(ref.actions)
    assert summary["return_mean"] == pytest.approx(ref.episode_return, rel=1e-9)


# ----------------------------------------------------------------------------- the training image
def test_the_training_image_trains_a_bundle_that_the_serving_image_serves(engine: Engine, tmp_path: Path):
    image = engine.image("train")
    torch = engine.cmd("run", "--rm", "--entrypoint", "python", image, "-c",
                       "import torch, json; print(json.dumps([torch.__version__, torch.version.cuda]))")
    version, cuda = json.loads(torch.stdout.strip().splitlines()[-1])
    assert version.split("+")[0] == "2.13.0" and cuda is None, (version, cuda)

    work = tmp_path / "work"
    work.mkdir()
    work.chmod(0o777)  # the image's user (uid 10001) writes datasets, runs and the bundle here
    vol = [f"{work}:/work"]
    t0 = time.monotonic()
    for args in (["data", "make", "maze2d-umaze-dense", "--steps", "1200", "--seed", "3", "--no-progress"],
                 ["train", "--dataset", "maze2d-umaze-dense", "--preset", "smoke", "--seed", "0", "--set", "eval_episodes=1"],
                 ["export", "runs/maze2d-umaze-dense/dtpro-s0", "--name", "container-smoke", "--episodes", "1"]):
        out = engine.cmd("run", "--rm", "-v", vol[0], image, *args, timeout=900)
        assert "Traceback" not in out.stderr, out.stderr[-3000:]
    print(f"training image: data make + train --preset smoke + export in {time.monotonic() - t0:.0f} s")
    bundle = work / "exported_models" / "container-smoke"
    assert (bundle / "manifest.json").is_file() and (bundle / "policy.onnx").is_file()

    port = free_port()
    name = engine.run_detached(engine.image("serve"), name=f"dtpro-test-trained-{uuid.uuid4().hex[:8]}",
                               env={"DTPRO_API_KEYS": KEY, "DTPRO_DEFAULT_MODEL": "container-smoke"}, publish=port,
                               volumes=[f"{bundle.parent}:/opt/dtpro/models:ro"])
    wait_http_ready(f"http://127.0.0.1:{port}/readyz")
    ref = reference(bundle, 2)
    with httpx.Client(base_url=f"http://127.0.0.1:{port}") as h:
        ep = h.post("/v1/episodes", json={}, headers=AUTH).json()
        assert ep["model"] == "container-smoke"
        got: list = []
        _episode(h, ref, range(len(ref.actions)), ep["episode_id"], got)
    np.testing.assert_array_equal(np.asarray(got, np.float32), ref.actions)
    engine.cmd("rm", "-f", name)
