"""Local Gym-MuJoCo datasets with D4RL's recipe on ``*-v5`` (docs/design.md, "Data and the normalized score"), made from a saved behaviour policy.

- ``<env>-medium``: stochastic rollouts of the medium SAC actor (``behaviour_policies/<env>/policy.npz``,
  trained by :mod:`training.datagen.behaviour_sac`), 1M steps as in D4RL. ``terminals`` marks a real
  termination (the hopper or walker fell), ``timeouts`` the 1000-step limit and the final cut; they
  are never both true.
- ``<env>-medium-replay``: the SAC replay buffer up to the stop (``replay.npz`` beside the policy),
  random warm-up steps included, as D4RL's.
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


def load_replay(spec: LocomotionSpec, replay_path: Path) -> OfflineDataset:
    with np.load(replay_path) as z:
        arrays = {a: z[a] for a in _ARRAYS}
    return OfflineDataset(**arrays, metadata={"replay_file_sha256_16": _file_hash(replay_path)},
                          source=f"<replay buffer {replay_path}>")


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
                 reference_episodes: int = REFERENCE_EPISODES) -> Path:
    """Write ``<out_dir>/<dataset_id>.hdf5`` + sidecar; what ``dtpro data make <locomotion id>`` runs."""
    spec = get_spec(dataset_id)
    out = Path(out_dir)
    bdir = Path(behaviour_dir) / spec.env_name
    policy_path, replay_path = bdir / "policy.npz", bdir / "replay.npz"
    t0 = time.perf_counter()
    if spec.kind == "medium":
        if not policy_path.is_file():
            raise FileNotFoundError(f"{policy_path}: no behaviour policy; train it with "
                                    f"`dtpro data behaviour {spec.env_name}`")
        ckpt = out / ".chunks" / f"{spec.base_id}-seed{seed}"
        ds = generate_medium(spec, policy_path, n_steps or DEFAULT_N_STEPS, seed, progress, ckpt)
    else:  # medium-replay
        if not replay_path.is_file():
            raise FileNotFoundError(f"{replay_path}: no replay buffer; it is written when "
                                    f"`dtpro data behaviour {spec.env_name}` finishes")
        ds = load_replay(spec, replay_path)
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
