"""Local Gym-MuJoCo datasets with D4RL's recipe on ``*-v5`` (docs/design.md, "Data and the normalized score"), made from a saved behaviour policy.

- ``<env>-medium``: stochastic rollouts of the medium SAC actor (``behaviour_policies/<env>/policy.npz``,
  trained by :mod:`training.datagen.behaviour_sac`), 1M steps as in D4RL. ``terminals`` marks a real
  termination (the hopper or walker fell), ``timeouts`` the 1000-step limit and the final cut; they
  are never both true.
- ``<env>-medium-replay``: D4RL's is the SAC replay buffer up to the stop, random warm-up included.
  Ours is regenerated from the actor snapshots the trainer saved during that run
  (``replay_snapshots/`` beside the policy, :mod:`training.datagen.replay_snapshots`): each window of
  the run's steps is replayed with seeded rollouts of the snapshot nearest in time (uniform random
  actions for the warm-up), so it needs only committed files. The trainer's own buffer
  (``replay.npz``, not committed) still works when no snapshots are there.
- ``*-delayed``: the same data with DT's delayed-return relabelling
  (:func:`dtpro_core.envs.locomotion.delay_rewards`); evaluated on the :class:`DelayedReward` env.

Determinism and resuming (as for maze2d): rollouts are made in chunks of whole episodes, about 100k
steps each; chunk k runs ``N_ENVS`` lockstep envs whose resets and action noise all derive from
``SeedSequence(seed, spawn_key=(k,))``. Finished chunks are saved as ``.npz`` and reused, keyed by
the policy file's hash, so a killed run resumes with a bit-identical result.
"""

from __future__ import annotations

import hashlib
import json
import math
import time
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from tqdm.auto import tqdm

from dtpro_core.envs.locomotion import D4RL_REF_MIN, LocomotionSpec, delay_rewards, get_spec
from training.data.d4rl_io import write_d4rl_hdf5
from training.data.dataset import OfflineDataset
from training.datagen import replay_snapshots as rs
from training.datagen.chunks import save_chunk
from training.datagen.sac_actor import SacActor

GENERATOR = "dtpro.locomotion D4RL recipe"
GENERATOR_VERSION = 1  # bump when a chunk's content would change: stale checkpoints regenerate
DEFAULT_N_STEPS = 1_000_000
CHUNK_STEPS = 100_000
N_ENVS = 8
REFERENCE_EPISODES = 100
REFERENCE_SEED = 1_000_000
_ARRAYS = ("observations", "actions", "rewards", "terminals", "timeouts")
REPLAY_SPAWN = 0x5245504C  # "REPL": medium-replay windows draw from streams apart from medium's chunks
REPLAY_SOURCES = ("auto", "snapshots", "buffer")


def _file_hash(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()[:16]


def _rollout_chunk(actor: SacActor, gym_id: str, seed: int, k: int, min_steps: int,
                   on_steps: Callable[[int], None]) -> dict[str, np.ndarray]:
    """Whole episodes of ``actor`` (stochastic), at least ``min_steps`` steps, in completion order."""
    ss = np.random.SeedSequence(seed, spawn_key=(k,))
    reset_rng = np.random.default_rng(ss.spawn(1)[0])
    noise_rng = np.random.default_rng(ss.spawn(2)[1])
    envs = [gym.make(gym_id) for _ in range(N_ENVS)]
    bufs: list[dict[str, list]] = [{a: [] for a in _ARRAYS} for _ in envs]
    episodes: list[dict[str, np.ndarray]] = []
    obs = np.stack([e.reset(seed=int(reset_rng.integers(2**31)))[0] for e in envs])
    active = [True] * N_ENVS
    finished = 0
    try:
        while any(active):
            act = actor.act(obs, noise_rng)
            for i, env in enumerate(envs):
                if not active[i]:
                    continue
                nobs, r, term, trunc, _ = env.step(act[i])
                b = bufs[i]
                b["observations"].append(obs[i].astype(np.float32))
                b["actions"].append(act[i])
                b["rewards"].append(np.float32(r))
                b["terminals"].append(bool(term))
                b["timeouts"].append(bool(trunc and not term))
                obs[i] = nobs
                if term or trunc:
                    ep = {a: np.asarray(v) for a, v in b.items()}
                    episodes.append(ep)
                    finished += len(ep["rewards"])
                    on_steps(len(ep["rewards"]))
                    bufs[i] = {a: [] for a in _ARRAYS}
                    if finished >= min_steps:
                        active[i] = False  # let the others finish their episodes; start no new one
                    else:
                        obs[i] = env.reset(seed=int(reset_rng.integers(2**31)))[0]
    finally:
        for env in envs:
            env.close()
    out = {a: np.concatenate([ep[a] for ep in episodes]) for a in _ARRAYS}
    out["observations"] = out["observations"].astype(np.float32)
    out["actions"] = out["actions"].astype(np.float32)
    return out


def _chunk_key(policy_hash: str, gym_id: str, seed: int, k: int, length: int) -> dict[str, Any]:
    return {"generator_version": GENERATOR_VERSION, "policy": policy_hash, "gym_id": gym_id, "seed": seed,
            "chunk": k, "min_steps": length, "n_envs": N_ENVS}


def _load_chunk(path: Path, key: dict[str, Any]) -> dict[str, np.ndarray] | None:
    if not path.is_file():
        return None
    try:
        with np.load(path) as z:
            if json.loads(str(z["key"])) != key:
                return None
            return {a: z[a] for a in _ARRAYS}
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile):
        return None  # damaged or incomplete: regenerate


def generate_medium(spec: LocomotionSpec, policy_path: Path, n_steps: int = DEFAULT_N_STEPS, seed: int = 0,
                    progress: bool = True, checkpoint_dir: Path | None = None) -> OfflineDataset:
    """``n_steps`` of stochastic rollouts of the behaviour actor; the last episode is cut (timeout)."""
    if n_steps < 1:
        raise ValueError(f"n_steps must be at least 1, got {n_steps}")
    actor = SacActor.load(policy_path)
    phash = _file_hash(policy_path)
    n_chunks = math.ceil(n_steps / CHUNK_STEPS)
    # every chunk but a short last one has CHUNK_STEPS (a smaller n_steps makes a smaller, other chunk)
    lengths = [min(CHUNK_STEPS, n_steps - k * CHUNK_STEPS) for k in range(n_chunks)]
    keys = [_chunk_key(phash, spec.gym_id, seed, k, lengths[k]) for k in range(n_chunks)]
    chunks: list[dict[str, np.ndarray] | None] = [None] * n_chunks
    if checkpoint_dir is not None:
        for k in range(n_chunks):
            chunks[k] = _load_chunk(checkpoint_dir / f"chunk{k:05d}-{lengths[k]}.npz", keys[k])
    done = sum(lengths[k] for k in range(n_chunks) if chunks[k] is not None)
    with tqdm(total=n_steps, initial=done, unit="step", unit_scale=True, desc=spec.base_id,
              disable=not progress, dynamic_ncols=True) as bar:
        for k in range(n_chunks):
            if chunks[k] is not None:
                continue
            budget = [lengths[k]]

            def on_steps(m: int, budget=budget) -> None:  # the bar counts up to each chunk's nominal size
                take = min(m, budget[0])
                budget[0] -= take
                bar.update(take)

            chunk = _rollout_chunk(actor, spec.gym_id, seed, k, lengths[k], on_steps)
            if checkpoint_dir is not None:
                save_chunk(checkpoint_dir / f"chunk{k:05d}-{lengths[k]}.npz", keys[k], chunk)
            chunks[k] = chunk
    arrays = {a: np.concatenate([c[a] for c in chunks if c is not None])[:n_steps] for a in _ARRAYS}
    if not (arrays["terminals"][-1] or arrays["timeouts"][-1]):
        arrays["timeouts"][-1] = True  # the episode running at the cut ends there
    meta = {"policy_sha256_16": phash, "behaviour_policy": actor.meta, "n_envs": N_ENVS,
            "chunk_steps": CHUNK_STEPS, "action_sampling": "stochastic (squashed Gaussian)"}
    return OfflineDataset(**arrays, metadata=meta, source=f"<generated {spec.base_id} seed={seed}>")


class UniformRandomPolicy:
    """SB3's warm-up actions (its ``action_space.sample()``: uniform in the action box), from our seeded rng."""

    def __init__(self, low: np.ndarray, high: np.ndarray) -> None:
        self.low, self.high = np.asarray(low, np.float64), np.asarray(high, np.float64)

    def act(self, obs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        return rng.uniform(self.low, self.high, size=(len(obs), self.low.size)).astype(np.float32)


def _rollout_window(policy: SacActor | UniformRandomPolicy, gym_id: str, ss: np.random.SeedSequence,
                    n_steps: int, on_steps: Callable[[int], None]) -> dict[str, np.ndarray]:
    """Exactly ``n_steps`` transitions of one env, episodes back to back as SAC collects them; the
    episode running at the end is cut (timeout). One env, not lockstep ones: cutting a lockstep batch
    at a fixed size drops the episodes still running, which are the long ones."""
    reset_ss, noise_ss = ss.spawn(2)
    reset_rng, noise_rng = np.random.default_rng(reset_ss), np.random.default_rng(noise_ss)
    env = gym.make(gym_id)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    out = {"observations": np.empty((n_steps, obs_dim), np.float32), "actions": np.empty((n_steps, act_dim), np.float32),
           "rewards": np.empty(n_steps, np.float32), "terminals": np.zeros(n_steps, bool),
           "timeouts": np.zeros(n_steps, bool)}
    try:
        obs = env.reset(seed=int(reset_rng.integers(2**31)))[0]
        for i in range(n_steps):
            act = policy.act(obs[None], noise_rng)[0]
            nobs, r, term, trunc, _ = env.step(act)
            out["observations"][i], out["actions"][i], out["rewards"][i] = obs, act, r
            out["terminals"][i], out["timeouts"][i] = bool(term), bool(trunc and not term)
            if (term or trunc) and i + 1 < n_steps:
                obs = env.reset(seed=int(reset_rng.integers(2**31)))[0]
            else:
                obs = nobs
            if (i + 1) % 1000 == 0 or i + 1 == n_steps:
                on_steps((i % 1000) + 1)
    finally:
        env.close()
    if n_steps and not (out["terminals"][-1] or out["timeouts"][-1]):
        out["timeouts"][-1] = True  # the window ends mid-episode: a cut
    return out


def _check_snapshots(snapshot_dir: Path, windows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Every snapshot the windows need, present and unchanged (sha256 as in the index), else an error naming it."""
    files = []
    for w in windows:
        if w["actor"] == rs.RANDOM_ACTIONS:
            continue
        path = snapshot_dir / w["actor"]
        where = f"listed in {snapshot_dir / rs.INDEX_NAME} for steps {w['start']}-{w['end']}"
        if not path.is_file():
            raise FileNotFoundError(f"{path}: replay snapshot missing ({where})")
        sha = rs.sha256_file(path)
        if sha != w.get("sha256"):
            raise rs.SnapshotIndexError(f"{path}: sha256 {sha[:16]}... differs from the index's "
                                        f"{str(w.get('sha256'))[:16]}... ({where}); not the file the trainer wrote")
        files.append({"file": w["actor"], "sha256": sha, "start": w["start"], "end": w["end"]})
    return files


def generate_medium_replay(spec: LocomotionSpec, snapshot_dir: Path, n_steps: int | None = None, seed: int = 0,
                           progress: bool = True, checkpoint_dir: Path | None = None) -> OfflineDataset:
    """``medium-replay`` from committed replay snapshots (:mod:`training.datagen.replay_snapshots`).

    Window k of the index is ``end - start`` transitions of its actor (stochastic), or of uniform
    random actions for the warm-up, on one env seeded by ``SeedSequence(seed, spawn_key=(REPLAY_SPAWN, k))``;
    windows are independent, so each is a resumable chunk. ``n_steps`` keeps the first ``n_steps``
    transitions of the run (default: all of them).
    """
    snapshot_dir = Path(snapshot_dir)
    index = rs.load_index(snapshot_dir, spec.env_name)
    total = int(index["total_steps"])
    n = total if n_steps is None else int(n_steps)
    if not 1 <= n <= total:
        raise rs.SnapshotIndexError(f"--steps {n}: the snapshots in {snapshot_dir} cover steps 1 to {total}")
    windows = [{**w, "end": min(w["end"], n)} for w in index["windows"] if w["start"] < n]
    files = _check_snapshots(snapshot_dir, windows)  # before any work: a missing file fails at once
    probe = gym.make(spec.gym_id)
    low, high = probe.action_space.low, probe.action_space.high
    probe.close()
    chunks: list[dict[str, np.ndarray]] = []
    with tqdm(total=n, unit="step", unit_scale=True, desc=spec.base_id, disable=not progress,
              dynamic_ncols=True) as bar:
        for k, w in enumerate(windows):
            length = w["end"] - w["start"]
            random_actions = w["actor"] == rs.RANDOM_ACTIONS
            actor_id = rs.RANDOM_ACTIONS if random_actions else next(f["sha256"] for f in files if f["start"] == w["start"])
            key = {"generator_version": GENERATOR_VERSION, "kind": "medium-replay window", "actor": actor_id,
                   "gym_id": spec.gym_id, "seed": seed, "window": k, "start": w["start"], "length": length}
            path = None if checkpoint_dir is None else checkpoint_dir / f"window{k:04d}-{w['start']}-{length}.npz"
            chunk = None if path is None else _load_chunk(path, key)
            if chunk is not None:
                bar.update(length)
            else:
                policy = (UniformRandomPolicy(low, high) if random_actions
                          else SacActor.load(snapshot_dir / w["actor"]))
                chunk = _rollout_window(policy, spec.gym_id, np.random.SeedSequence(seed, spawn_key=(REPLAY_SPAWN, k)),
                                        length, bar.update)
                if path is not None:
                    save_chunk(path, key, chunk)
            chunks.append(chunk)
    arrays = {a: np.concatenate([c[a] for c in chunks]) for a in _ARRAYS}
    index_path = snapshot_dir / rs.INDEX_NAME
    meta = {"replay_source": "snapshots",
            "replay_snapshots": {"dir": str(snapshot_dir), "index_sha256": rs.sha256_file(index_path),
                                 "sac_seed": index.get("sac_seed"), "learning_starts": index.get("learning_starts"),
                                 "snapshot_every": index.get("snapshot_every"), "run_total_steps": total,
                                 "medium_stop_step": index.get("medium_stop_step"), "window_rule": index.get("window_rule"),
                                 "files": files},
            "action_sampling": "stochastic (squashed Gaussian); uniform random in the warm-up window",
            "rollouts": "one env per window, episodes back to back, the episode running at a window's end cut (timeout)"}
    return OfflineDataset(**arrays, metadata=meta, source=f"<generated {spec.base_id} from {snapshot_dir} seed={seed}>")


def load_replay(spec: LocomotionSpec, replay_path: Path, n_steps: int | None = None) -> OfflineDataset:
    """The SAC replay buffer as written by the trainer (``replay.npz``), its first ``n_steps`` if given."""
    with np.load(replay_path) as z:
        arrays = {a: z[a] for a in _ARRAYS}
    total = len(arrays["rewards"])
    if n_steps is not None:
        if not 1 <= n_steps <= total:
            raise rs.SnapshotIndexError(f"--steps {n_steps}: {replay_path} holds steps 1 to {total}")
        arrays = {a: v[:n_steps].copy() for a, v in arrays.items()}
        if not (arrays["terminals"][-1] or arrays["timeouts"][-1]):
            arrays["timeouts"][-1] = True  # cut mid-episode
    return OfflineDataset(**arrays, metadata={"replay_source": "buffer", "replay_file_sha256_16": _file_hash(replay_path)},
                          source=f"<replay buffer {replay_path}>")


def _medium_replay(spec: LocomotionSpec, bdir: Path, out: Path, n_steps: int | None, seed: int, progress: bool,
                   replay_source: str) -> OfflineDataset:
    """Pick the medium-replay input: the snapshots (preferred by ``auto``) or the trainer's replay buffer."""
    if replay_source not in REPLAY_SOURCES:
        raise ValueError(f"replay_source must be one of {REPLAY_SOURCES}, got {replay_source!r}")
    snap_dir, replay_path = bdir / rs.SNAPSHOT_DIR, bdir / "replay.npz"
    source = replay_source
    if source == "auto":
        if (snap_dir / rs.INDEX_NAME).is_file():
            source = "snapshots"
        elif replay_path.is_file():
            source = "buffer"
        else:
            raise FileNotFoundError(f"{bdir}: neither {rs.SNAPSHOT_DIR}/{rs.INDEX_NAME} nor replay.npz for medium-replay; "
                                    f"make them with `dtpro data behaviour {spec.env_name} --out-dir DIR`, then copy "
                                    f"DIR/{rs.SNAPSHOT_DIR}/ to {bdir}/")
    if source == "snapshots":
        return generate_medium_replay(spec, snap_dir, n_steps, seed, progress,
                                      out / ".chunks" / f"{spec.base_id}-seed{seed}")
    if not replay_path.is_file():
        raise FileNotFoundError(f"{replay_path}: no replay buffer; `dtpro data behaviour {spec.env_name}` writes it "
                                "(not committed)")
    return load_replay(spec, replay_path, n_steps)


def compute_reference_scores(spec: LocomotionSpec, n_episodes: int = REFERENCE_EPISODES,
                             seed: int = REFERENCE_SEED) -> dict[str, Any]:
    """ref_min: a uniform-random policy on our v5 env (measured); ref_max: D4RL's REF_MAX (docs/design.md)."""
    env = gym.make(spec.gym_id, max_episode_steps=spec.max_episode_steps)
    env.action_space.seed(seed)
    returns = []
    try:
        for i in range(n_episodes):
            env.reset(seed=seed + i)
            total, done = 0.0, False
            while not done:
                _, r, term, trunc, _ = env.step(env.action_space.sample())
                total += float(r)
                done = term or trunc
            returns.append(total)
    finally:
        env.close()
    r = np.asarray(returns)
    return {
        "ref_min_score": float(r.mean()),
        "ref_max_score": spec.ref_max_score,
        "random": {"mean": float(r.mean()), "std": float(r.std()), "min": float(r.min()), "max": float(r.max()),
                   "n_episodes": n_episodes, "seed": seed},
        "d4rl_ref_min_score": D4RL_REF_MIN[spec.env_name],
        "protocol": f"ref_min: uniform-random policy on {spec.gym_id}, episode i reset(seed=seed+i); "
        "ref_max: D4RL REF_MAX (expert SAC on v2), not re-measured",
    }


def make_dataset(dataset_id: str, out_dir: str | Path, behaviour_dir: str | Path = "behaviour_policies",
                 n_steps: int | None = None, seed: int = 0, progress: bool = True,
                 reference_episodes: int = REFERENCE_EPISODES, replay_source: str = "auto") -> Path:
    """Write ``<out_dir>/<dataset_id>.hdf5`` + sidecar; what ``dtpro data make <locomotion id>`` runs.

    ``replay_source`` (medium-replay only): ``snapshots`` (``<behaviour_dir>/<env>/replay_snapshots/``),
    ``buffer`` (``replay.npz``), or ``auto``, the snapshots when they exist, else the buffer.
    """
    spec = get_spec(dataset_id)
    out = Path(out_dir)
    bdir = Path(behaviour_dir) / spec.env_name
    policy_path = bdir / "policy.npz"
    t0 = time.perf_counter()
    if spec.kind == "medium":
        if not policy_path.is_file():
            raise FileNotFoundError(f"{policy_path}: no behaviour policy; train one with "
                                    f"`dtpro data behaviour {spec.env_name} --out-dir DIR`, then copy "
                                    f"DIR/policy.npz and DIR/policy.json to {bdir}/")
        ckpt = out / ".chunks" / f"{spec.base_id}-seed{seed}"
        ds = generate_medium(spec, policy_path, n_steps or DEFAULT_N_STEPS, seed, progress, ckpt)
    else:
        ds = _medium_replay(spec, bdir, out, n_steps, seed, progress, replay_source)
    reward_kind = "dense"
    if spec.delayed:
        ds = OfflineDataset(observations=ds.observations, actions=ds.actions,
                            rewards=delay_rewards(ds.rewards, *ds.episode_bounds()), terminals=ds.terminals,
                            timeouts=ds.timeouts, metadata=ds.metadata, source=ds.source)
        reward_kind = "delayed (each episode's return at its last step)"
        ds.metadata = {**ds.metadata, "base_dataset_id": spec.base_id}
    gen_s = time.perf_counter() - t0
    t1 = time.perf_counter()
    ref = compute_reference_scores(spec, n_episodes=reference_episodes)
    ref_s = time.perf_counter() - t1
    sidecar = {
        **ds.metadata,
        "dataset_id": dataset_id,
        "env_id": spec.gym_id,
        "generator": GENERATOR,
        "generator_version": GENERATOR_VERSION,
        "seed": seed,
        "n_steps": ds.n_steps,
        "max_episode_steps": spec.max_episode_steps,
        "reward_type": reward_kind,
        "target_return": spec.target_return,
        "ref_min_score": ref["ref_min_score"],
        "ref_max_score": ref["ref_max_score"],
        "reference_scores": ref,
        "generation_wall_s": round(gen_s, 3),
        "reference_wall_s": round(ref_s, 3),
        "dataset_stats": ds.stats().to_dict(),
    }
    path = out / f"{dataset_id}.hdf5"
    write_d4rl_hdf5(path, ds, sidecar=sidecar)
    st = sidecar["dataset_stats"]
    print(f"{dataset_id}: wrote {path} ({ds.n_steps} steps, {ds.n_episodes} episodes, {gen_s:.1f} s); "
          f"return mean {st['return_mean']:.1f}, ref_min {ref['ref_min_score']:.1f}, ref_max {ref['ref_max_score']:.1f}")
    return path
