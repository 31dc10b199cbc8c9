"""One context window (dtpro_core/context_window.py) feeds the policy on every path that acts.

One sequence of steps (a dataset episode's observations, dyadic rewards so that every path's R̂ is
exact) goes through evaluation (``run_episodes`` on a scripted env), the server over HTTP (the
in-process store unbatched and micro-batched; the Redis store, two replicas taking turns, so each
step's ring was read back from Redis) and int8 calibration (``dataset_windows`` on that episode).
Every window the policy is fed, and every calibration window, must be

- identical across the paths, bit for bit, step by step: while the window is left-padded (t < K−1),
  exactly full, and after the ring has wrapped (t ≥ K);
- made of arrays that :meth:`PolicyInputs.write` wrote, so a path that lays out its own window
  fails here even where its numbers happen to agree.
"""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import httpx
import numpy as np
import pytest
from services import redis_test_prefix

from dtpro_core.bundle import Bundle, load_bundle
from dtpro_core.context_window import INPUT_DTYPES, POLICY_INPUTS, ContextRing, PolicyInputs
from dtpro_core.rollout import run_episodes

DATASET = "maze2d-umaze-dense"
MODEL = "dtpro-smoke"
REDIS_URL = "redis://127.0.0.1:6379/0"


class Recorder:
    """Spies on the one window writer and on the policy call: what was fed, and whether the writer wrote it."""

    def __init__(self, monkeypatch: pytest.MonkeyPatch) -> None:
        self.written: list[PolicyInputs] = []  # kept alive, so that the ids below stay theirs
        self.written_ids: set[int] = set()
        self.fed: list[dict[str, np.ndarray]] = []
        self.foreign: list[str] = []
        write, act = PolicyInputs.write, Bundle.act

        def spy_write(inputs: PolicyInputs, *args, **kwargs) -> None:
            if id(inputs) not in self.written_ids:
                self.written.append(inputs)
                self.written_ids.update(id(getattr(inputs, n)) for n in POLICY_INPUTS)
            write(inputs, *args, **kwargs)

        def spy_act(bundle: Bundle, *args: np.ndarray) -> np.ndarray:
            feeds = dict(zip(POLICY_INPUTS, args))
            self.check(feeds, "the policy call")
            self.fed.append({n: a.copy() for n, a in feeds.items()})
            return act(bundle, *args)

        monkeypatch.setattr(PolicyInputs, "write", spy_write)
        monkeypatch.setattr(Bundle, "act", lambda bundle, rtg, states, plans, actions, timesteps, attention_mask:
                            spy_act(bundle, rtg, states, plans, actions, timesteps, attention_mask))

    def check(self, feeds: dict[str, np.ndarray], where: str) -> None:
        for name, arr in feeds.items():
            base = arr if arr.base is None else arr.base
            if id(base) not in self.written_ids:
                self.foreign.append(f"{where}: {name} {arr.shape} was not written by PolicyInputs.write")

    def take(self) -> list[dict[str, np.ndarray]]:
        out, self.fed = self.fed, []
        return out


class ScriptedEnv:
    """Plays back fixed observations and rewards whatever the actions (for run_episodes)."""

    def __init__(self, observations: np.ndarray, rewards: np.ndarray, act_dim: int) -> None:
        self.obs, self.rewards, self.t = observations, rewards, 0
        self.action_space = SimpleNamespace(shape=(act_dim,))

    def reset(self, seed: int | None = None) -> tuple[np.ndarray, dict]:
        self.t = 0
        return self.obs[0].copy(), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        r = float(self.rewards[self.t])
        self.t += 1
        done = self.t == len(self.obs)
        return self.obs[min(self.t, len(self.obs) - 1)].copy(), r, done, False, {}


@pytest.fixture(scope="module")
def sequence(tiny_dataset_dir: Path, smoke_bundle_dir: Path) -> SimpleNamespace:
    from training.data.loading import load_dataset

    k = load_bundle(smoke_bundle_dir).manifest.context_length
    n = 2 * k + 5  # padded, exactly full, wrapped twice
    ds = load_dataset(DATASET, tiny_dataset_dir)
    start, end = (int(x[0]) for x in ds.episode_bounds())
    assert end - start >= n
    rewards = np.random.default_rng(0).integers(0, 4, size=n) / 4  # sums of quarters: exact in every order
    return SimpleNamespace(k=k, observations=ds.observations[start : start + n].astype(np.float32), rewards=rewards,
                           target=float(rewards.sum()))


def _serve(urls: list[str], seq: SimpleNamespace, rec: Recorder) -> tuple[list[dict[str, np.ndarray]], np.ndarray]:
    """The sequence over HTTP, step t sent to ``urls[t % len(urls)]``: the window of each step's answer and the actions."""
    clients = [httpx.Client(base_url=u, timeout=30) for u in urls]
    try:
        eid = clients[0].post("/v1/episodes", json={"model": MODEL, "target_return": seq.target}).json()["episode_id"]
        windows, actions = [], []
        for t, obs in enumerate(seq.observations):
            rec.take()
            body = {"observation": [float(x) for x in obs], "reward": float(seq.rewards[t - 1]) if t else 0.0, "step": t}
            r = clients[t % len(clients)].post(f"/v1/episodes/{eid}/step", json=body)
            assert r.status_code == 200, r.text
            fed = rec.take()
            assert fed, f"step {t}: the policy was not called"
            windows.append({n: a[:1] for n, a in fed[-1].items()})  # the call that produced the committed action
            actions.append(r.json()["action"])
        return windows, np.asarray(actions, np.float32)
    finally:
        for c in clients:
            c.close()


def _assert_same(got: dict[str, np.ndarray], want: dict[str, np.ndarray], what: str) -> None:
    for name in POLICY_INPUTS:
        assert got[name].dtype == INPUT_DTYPES[name], f"{what}: {name} is {got[name].dtype}"
        assert got[name].shape == want[name].shape, f"{what}: {name} {got[name].shape} vs {want[name].shape}"
        assert got[name].tobytes() == want[name].tobytes(), f"{what}: {name} differs"


def _features(bundle: Bundle, seq: SimpleNamespace) -> tuple[np.ndarray, np.ndarray]:
    """norm(S_t) and R̂_t / rtg_scale of every step, R̂_t = target − Σ_{i<t} r_i."""
    rtg = seq.target - np.concatenate([[0.0], np.cumsum(seq.rewards)[:-1]])
    return bundle.normalize_states(seq.observations), bundle.scale_rtg(rtg)


def _expected(k: int, t: int, states: np.ndarray, rtg_scaled: np.ndarray, plans: np.ndarray, actions: np.ndarray) -> dict[str, np.ndarray]:
    """The window of step t written out from the design (docs/design.md), independently of the ring: steps
    max(0, t−K+1) … t right-aligned, the newest action 0, zeros and mask 0 in front."""
    lo = max(0, t - k + 1)
    pad = k - (t + 1 - lo)

    def slots(x: np.ndarray) -> np.ndarray:
        w = np.zeros((1, k, *x.shape[1:]), x.dtype)
        w[0, pad:] = x[lo : t + 1]
        return w

    acts = slots(actions)
    acts[0, -1] = 0.0
    mask = np.zeros((1, k), np.float32)
    mask[0, pad:] = 1.0
    return {"rtg": slots(rtg_scaled.reshape(-1, 1)), "states": slots(states), "plans": slots(plans), "actions": acts,
            "timesteps": slots(np.arange(len(states), dtype=np.int64)), "attention_mask": mask}


def test_every_acting_path_feeds_the_policy_the_one_window(sequence, smoke_bundle_dir: Path, own_server_factory, monkeypatch):
    seq, k = sequence, sequence.k
    n = len(seq.observations)
    models = smoke_bundle_dir.parent
    bundle = load_bundle(smoke_bundle_dir)
    states, rtg_scaled = _features(bundle, seq)
    # z_t as every path computes it: one encoder call per step (the micro-batched server's batches hold one step here)
    plans = np.concatenate([bundle.plan(states[t : t + 1], rtg_scaled[t : t + 1, None], np.array([t])) for t in range(n)])
    with redis_test_prefix(REDIS_URL) as prefix:
        servers = {
            "in-process store": [own_server_factory(models_dir=models, batch_max_size=0)],
            "in-process store, micro-batched": [own_server_factory(models_dir=models)],
            "Redis store, two replicas": [own_server_factory(models_dir=models, store="redis", redis_prefix=prefix),
                                          own_server_factory(models_dir=models, store="redis", redis_prefix=prefix, batch_max_size=0)],
        }
        rec = Recorder(monkeypatch)  # after the servers' warm-up calls
        read_back = []
        of_slots = ContextRing.of_slots.__func__
        monkeypatch.setattr(ContextRing, "of_slots", classmethod(lambda cls, *a, **kw: read_back.append(1) or of_slots(cls, *a, **kw)))
        served = {name: _serve([s.url for s in srvs], seq, rec) for name, srvs in servers.items()}
    assert len(read_back) >= n  # every step of the Redis path acted on a ring unpacked from what Redis stored

    actions = served["in-process store"][1]
    for name, (windows, acts) in served.items():
        assert acts.tobytes() == actions.tobytes(), name
        assert len(windows) == n
        for t, w in enumerate(windows):
            _assert_same(w, _expected(k, t, states, rtg_scaled, plans, actions), f"{name}, step {t}")

    env = ScriptedEnv(seq.observations, seq.rewards, actions.shape[1])
    m = bundle.manifest
    res = run_episodes(bundle, bundle.normalizer, [env], [0], seq.target, np.asarray(m.action_low, np.float32),
                       np.asarray(m.action_high, np.float32), record_actions=True)
    evaluated = rec.take()
    assert res.actions[0].tobytes() == actions.tobytes()
    assert len(evaluated) == n
    for t, w in enumerate(evaluated):
        _assert_same(w, _expected(k, t, states, rtg_scaled, plans, actions), f"run_episodes, step {t}")
    assert not rec.foreign, "\n".join(rec.foreign)


def test_calibration_windows_are_the_windows_the_server_acts_on(sequence, smoke_bundle_dir: Path, monkeypatch):
    from training.data.dataset import OfflineDataset
    from training.export.quantize import dataset_windows

    seq, k = sequence, sequence.k
    n = len(seq.observations)
    bundle = load_bundle(smoke_bundle_dir)
    states, rtg_scaled = _features(bundle, seq)
    plans = bundle.plan(states, rtg_scaled[:, None], np.arange(n))  # one call over the episode, as calibration makes it
    actions = np.random.default_rng(1).uniform(-1, 1, size=(n, bundle.manifest.act_dim)).astype(np.float32)
    episode = OfflineDataset(seq.observations, actions, seq.rewards, np.arange(n) == n - 1, np.zeros(n, bool))
    monkeypatch.setattr("training.data.loading.load_dataset", lambda *a, **kw: episode)
    rec = Recorder(monkeypatch)
    feeds = dataset_windows(bundle, Path("unused"), n_windows=4 * n, batch=n)
    seen = set()
    for f in feeds:
        rec.check(f, "dataset_windows")
        for r in range(f["timesteps"].shape[0]):
            t = int(f["timesteps"][r, -1])
            seen.add(t)
            _assert_same({name: f[name][r : r + 1] for name in POLICY_INPUTS}, _expected(k, t, states, rtg_scaled, plans, actions),
                         f"calibration window at step {t}")
    assert min(seen) < k - 1 and max(seen) >= k, sorted(seen)  # padded and wrapped windows were both drawn
    assert not rec.foreign, "\n".join(rec.foreign)
