"""Local maze2d datasets with D4RL's recipe on gymnasium-robotics (docs/design.md, "Data and the normalized score").

D4RL's ``scripts/generation/generate_maze2d_datasets.py``, re-done on today's env:

- one continuous stream: the waypoint controller drives to a random goal cell (any free cell, the
  evaluation goal included, as D4RL's ``set_target``); when it arrives a new goal is drawn and the
  ball carries on from where it is — no env reset. As in D4RL, a goal not reached within
  ``max_episode_steps`` steps is also replaced (never happens in practice, but it keeps a stuck
  ball from stalling the stream);
- action = clip(controller + N(0, 0.5²), −1, 1): D4RL adds the noise to the already clipped
  controller action and clips again, so saturated actions stay saturated;
- the stream is cut into episodes of ``max_episode_steps`` (``timeouts`` true at each cut and at the
  very end, where the last episode may be shorter; ``terminals`` all false);
- rewards are relabelled against the FIXED evaluation goal with
  :func:`dtpro_core.envs.maze2d.maze2d_reward`, evaluated at the position *after* the step — exactly
  the reward :func:`dtpro_core.envs.maze2d.make_eval_env` pays for the same transition. (D4RL's
  relabelling used the position before the step; we prefer dataset and evaluation returns to
  measure the same thing.) The ``s = ns`` skip of D4RL's script on goal changes, which repeats a
  state, is not reproduced: ``observations[t+1]`` always follows from ``actions[t]``.

Determinism and resuming: the stream is made of independent chunks of about 100k steps (a whole
number of episodes, so no episode straddles two chunks). Chunk k has its own env reset and random
streams, all derived from ``SeedSequence(seed, spawn_key=(k,))``, so chunks can be produced in any
order, saved as ``.npz`` as they finish, and a killed run resumes by skipping finished chunks with
a bit-identical result. The stream depends on the maze and the seed only: ``-dense`` and
``-sparse`` datasets of a maze share observations and actions and differ in rewards only.
"""

from __future__ import annotations

import json
import math
import time
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from dtpro_core.envs.maze2d import (
    GOAL_RADIUS,
    Maze2dSpec,
    WaypointController,
    free_cells,
    get_spec,
    goal_xy,
    make_base_env,
    make_eval_env,
    maze2d_reward,
)
from training.data.d4rl_io import write_d4rl_hdf5
from training.data.dataset import OfflineDataset
from training.datagen.chunks import save_chunk

GENERATOR = "dtpro.maze2d D4RL recipe"
# Bump whenever the recipe changes what a chunk contains: stale checkpoints are then regenerated.
GENERATOR_VERSION = 1
ACTION_NOISE_STD = 0.5
CHUNK_TARGET_STEPS = 100_000
GOAL_ARRIVED, GOAL_GIVEN_UP = 1, 2
REFERENCE_SEED = 2024  # the fixed evaluation seeds of the reference scores: episode i uses seed+i
REFERENCE_EPISODES = 100


def chunk_steps(spec: Maze2dSpec) -> int:
    """Steps per generation chunk: a whole number of episodes, about ``CHUNK_TARGET_STEPS``."""
    episodes = max(1, CHUNK_TARGET_STEPS // spec.max_episode_steps)
    return episodes * spec.max_episode_steps


def _chunk_seeds(seed: int, k: int) -> tuple[int, np.random.Generator, np.random.Generator]:
    """Independent randomness of chunk k: (env reset seed, goal-cell rng, action-noise rng)."""
    env_ss, goal_ss, noise_ss = np.random.SeedSequence(entropy=seed, spawn_key=(k,)).spawn(3)
    env_seed = int(env_ss.generate_state(1)[0])
    return env_seed, np.random.default_rng(goal_ss), np.random.default_rng(noise_ss)


def _generate_chunk(
    spec: Maze2dSpec, seed: int, k: int, length: int, tick: Callable[[int], None]
) -> dict[str, np.ndarray]:
    """Run chunk k of the stream for ``length`` steps (a prefix of any longer run of it)."""
    env_seed, goal_rng, noise_rng = _chunk_seeds(seed, k)
    # The unwrapped env: the stream must not be cut by TimeLimit, and the flat observation and our
    # reward are computed below. Same MuJoCo model and step as make_eval_env.
    env = make_base_env(spec).unwrapped
    controller = WaypointController(spec.maze)
    cells = free_cells(spec.maze)
    # Noise for the whole chunk at once: cheaper than per-step draws, and drawn from its own
    # stream so it cannot shift the goal draws.
    noise = noise_rng.normal(0.0, ACTION_NOISE_STD, size=(length, 2))

    obs_out = np.empty((length, 4), dtype=np.float32)
    act_out = np.empty((length, 2), dtype=np.float32)
    next_xy = np.empty((length, 2), dtype=np.float32)
    # per step: GOAL_ARRIVED / GOAL_GIVEN_UP when the goal was replaced after that step, else 0
    goal_event = np.zeros(length, dtype=np.int8)
    try:
        obs = env.reset(seed=env_seed)[0]["observation"]
        goal = cells[int(goal_rng.integers(len(cells)))]
        since_goal = 0
        for t in range(length):
            action, solved = controller.get_action(obs[:2], obs[2:], goal)
            action = np.clip(action + noise[t], -1.0, 1.0)
            obs_out[t] = obs
            act_out[t] = action
            obs = env.step(act_out[t])[0]["observation"]
            next_xy[t] = obs[:2]
            since_goal += 1
            if solved or since_goal >= spec.max_episode_steps:
                goal_event[t] = GOAL_ARRIVED if solved else GOAL_GIVEN_UP
                goal = cells[int(goal_rng.integers(len(cells)))]
                since_goal = 0
            if (t + 1) % 1000 == 0:
                tick(1000)
        tick(length % 1000)
    finally:
        env.close()
    return {
        "observations": obs_out,
        "actions": act_out,
        "next_xy": next_xy,
        "goal_event": goal_event,
    }


def _chunk_key(spec: Maze2dSpec, seed: int, k: int) -> dict[str, Any]:
    return {
        "generator_version": GENERATOR_VERSION,
        "maze": spec.maze,
        "seed": seed,
        "chunk": k,
        "chunk_steps": chunk_steps(spec),
        "action_noise_std": ACTION_NOISE_STD,
    }


_CHUNK_ARRAYS = ("observations", "actions", "next_xy", "goal_event")


def _chunk_path(checkpoint_dir: Path, spec: Maze2dSpec, seed: int, k: int) -> Path:
    return checkpoint_dir / f"maze2d-{spec.maze}-seed{seed}-chunk{k:05d}.npz"


def _load_chunk(path: Path, key: dict[str, Any], length: int) -> dict[str, np.ndarray] | None:
    """A finished chunk from disk, or None if missing, unreadable, stale or too short."""
    if not path.is_file():
        return None
    try:
        with np.load(path) as z:
            if json.loads(str(z["key"])) != key or z["observations"].shape[0] < length:
                return None
            # A longer chunk of the same key is the same stream: keep its prefix.
            return {name: z[name][:length] for name in _CHUNK_ARRAYS}
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile):
        return None  # a damaged or incomplete file is simply regenerated


def generate_maze2d(
    dataset_id: str,
    n_steps: int | None = None,
    seed: int = 0,
    progress: bool = True,
    checkpoint_dir: str | Path | None = None,
) -> OfflineDataset:
    """Generate a local maze2d dataset with D4RL's recipe (module docstring), deterministically.

    ``n_steps`` defaults to the spec's D4RL size. With ``checkpoint_dir`` every finished chunk is
    saved there and reused by later calls (any maze2d id of the same maze and seed, any
    ``n_steps`` up to what was generated), so an interrupted run resumes where it stopped.
    """
    spec = get_spec(dataset_id)
    n = spec.default_n_steps if n_steps is None else int(n_steps)
    if n < 1:
        raise ValueError(f"n_steps must be at least 1, got {n}")
    if seed < 0:
        raise ValueError(f"seed must be non-negative, got {seed}")
    size = chunk_steps(spec)
    n_chunks = math.ceil(n / size)
    ckpt = Path(checkpoint_dir) if checkpoint_dir is not None else None

    chunks: list[dict[str, np.ndarray] | None] = [None] * n_chunks
    lengths = [min(size, n - k * size) for k in range(n_chunks)]
    if ckpt is not None:
        for k in range(n_chunks):
            chunks[k] = _load_chunk(
                _chunk_path(ckpt, spec, seed, k), _chunk_key(spec, seed, k), lengths[k]
            )
    resumed = sum(c is not None for c in chunks)
    done_steps = sum(lengths[k] for k in range(n_chunks) if chunks[k] is not None)

    with tqdm(
        total=n,
        initial=done_steps,
        unit="step",
        unit_scale=True,
        desc=dataset_id,
        disable=not progress,
        dynamic_ncols=True,
    ) as bar:
        for k in range(n_chunks):
            if chunks[k] is not None:
                continue
            chunk = _generate_chunk(spec, seed, k, lengths[k], bar.update)
            if ckpt is not None:
                save_chunk(_chunk_path(ckpt, spec, seed, k), _chunk_key(spec, seed, k), chunk)
            chunks[k] = chunk

    parts = [c for c in chunks if c is not None]
    observations = np.concatenate([c["observations"] for c in parts])
    actions = np.concatenate([c["actions"] for c in parts])
    next_xy = np.concatenate([c["next_xy"] for c in parts])
    goal = goal_xy(dataset_id)
    rewards = np.asarray(maze2d_reward(next_xy, goal, spec.reward_type), dtype=np.float32)
    timeouts = np.zeros(n, dtype=bool)
    timeouts[spec.max_episode_steps - 1 :: spec.max_episode_steps] = True
    timeouts[-1] = True  # the end of the stream is a cut too (a shorter last episode)
    metadata = {
        "dataset_id": dataset_id,
        "env_id": spec.env_id,
        "generator": GENERATOR,
        "generator_version": GENERATOR_VERSION,
        "seed": seed,
        "n_steps": n,
        "max_episode_steps": spec.max_episode_steps,
        "reward_type": spec.reward_type,
        "goal_cell": list(spec.goal_cell),
        "goal_xy": goal.tolist(),
        "goal_radius": GOAL_RADIUS,
        "action_noise_std": ACTION_NOISE_STD,
        "chunk_steps": size,
        "chunks_resumed": resumed,
        "goal_arrivals": int(sum(int((c["goal_event"] == GOAL_ARRIVED).sum()) for c in parts)),
        "goal_giveups": int(sum(int((c["goal_event"] == GOAL_GIVEN_UP).sum()) for c in parts)),
    }
    return OfflineDataset(
        observations=observations,
        actions=actions,
        rewards=rewards,
        terminals=np.zeros(n, dtype=bool),
        timeouts=timeouts,
        metadata=metadata,
        source=f"<generated {dataset_id} seed={seed}>",
    )


def _summary(returns: list[float], seed: int) -> dict[str, Any]:
    r = np.asarray(returns, dtype=np.float64)
    return {
        "mean": float(r.mean()),
        "std": float(r.std()),
        "min": float(r.min()),
        "max": float(r.max()),
        "n_episodes": int(r.size),
        "seed": seed,
    }


def compute_reference_scores(
    dataset_id: str, n_episodes: int = REFERENCE_EPISODES, seed: int = REFERENCE_SEED
) -> dict[str, Any]:
    """ref_min (uniform-random policy) and ref_max (noise-free controller) on :func:`make_eval_env`.

    Both policies face the same start states: episode i is ``reset(seed=seed + i)``. The random
    policy samples ``action_space`` seeded with ``seed``. Returns the two means as
    ``ref_min_score`` / ``ref_max_score`` plus mean/std/min/max, episode count and seed of each.
    """
    spec = get_spec(dataset_id)
    env = make_eval_env(dataset_id)
    controller = WaypointController(spec.maze)
    try:
        env.action_space.seed(seed)
        random_returns, ctrl_returns, successes, steps_to_goal = [], [], [], []
        for i in range(n_episodes):
            env.reset(seed=seed + i)
            total, truncated = 0.0, False
            while not truncated:
                _, r, _, truncated, _ = env.step(env.action_space.sample())
                total += r
            random_returns.append(total)

            obs, _ = env.reset(seed=seed + i)
            controller.reset()
            total, truncated, t, first_hit = 0.0, False, 0, None
            while not truncated:
                action, _ = controller.get_action(obs[:2], obs[2:], spec.goal_cell)
                obs, r, _, truncated, info = env.step(action)
                total += r
                t += 1
                if first_hit is None and info["success"]:
                    first_hit = t
            ctrl_returns.append(total)
            successes.append(bool(info["success"]))
            steps_to_goal.append(first_hit if first_hit is not None else spec.max_episode_steps)
    finally:
        env.close()
    rand, ctrl = _summary(random_returns, seed), _summary(ctrl_returns, seed)
    ctrl["success_rate"] = float(np.mean(successes))  # within 0.5 of the goal at the last step
    ctrl["steps_to_goal_mean"] = float(np.mean(steps_to_goal))
    ctrl["steps_to_goal_max"] = int(np.max(steps_to_goal))
    return {
        "ref_min_score": rand["mean"],
        "ref_max_score": ctrl["mean"],
        "random": rand,
        "controller": ctrl,
        "env": "dtpro_core.envs.maze2d.make_eval_env",
        "protocol": "episode i: reset(seed=seed+i), full horizon; ref_min uniform-random policy, "
        "ref_max noise-free WaypointController to the fixed goal",
    }


def _dtpro_version() -> str:
    try:
        from importlib.metadata import version

        return version("dtpro")
    except Exception:  # not installed as a distribution (a plain checkout)
        import training

        return str(getattr(training, "__version__", "0+unknown"))


def make_dataset(
    dataset_id: str,
    out_dir: str | Path,
    n_steps: int | None = None,
    seed: int = 0,
    progress: bool = True,
    keep_chunks: bool = True,
    reference_episodes: int = REFERENCE_EPISODES,
) -> Path:
    """Generate ``<out_dir>/<dataset_id>.hdf5`` (+ JSON sidecar) with reference scores; return it.

    What ``dtpro data make <id>`` runs. Chunk checkpoints go to
    ``<out_dir>/.chunks/maze2d-<maze>-seed<seed>/``, shared by the dense and sparse ids of a maze;
    they are kept (``keep_chunks``) so that making the other reward type, or rerunning, is fast.
    """
    spec = get_spec(dataset_id)
    out = Path(out_dir)
    ckpt = out / ".chunks" / f"maze2d-{spec.maze}-seed{seed}"
    t0 = time.perf_counter()
    ds = generate_maze2d(
        dataset_id, n_steps=n_steps, seed=seed, progress=progress, checkpoint_dir=ckpt
    )
    generation_wall_s = time.perf_counter() - t0
    t1 = time.perf_counter()
    ref = compute_reference_scores(dataset_id, n_episodes=reference_episodes)
    reference_wall_s = time.perf_counter() - t1

    sidecar = {
        **ds.metadata,
        "ref_min_score": ref["ref_min_score"],
        "ref_max_score": ref["ref_max_score"],
        "reference_scores": ref,
        "generation_wall_s": round(generation_wall_s, 3),
        "reference_wall_s": round(reference_wall_s, 3),
        "dataset_stats": ds.stats().to_dict(),
        "dtpro_version": _dtpro_version(),
    }
    path = out / f"{dataset_id}.hdf5"
    write_d4rl_hdf5(path, ds, sidecar=sidecar)
    if not keep_chunks:
        for k in range(math.ceil(ds.n_steps / chunk_steps(spec))):
            _chunk_path(ckpt, spec, seed, k).unlink(missing_ok=True)
    r, c = ref["random"], ref["controller"]
    print(
        f"{dataset_id}: wrote {path} ({ds.n_steps} steps, {ds.n_episodes} episodes, "
        f"generation {generation_wall_s:.1f} s)"
    )
    print(
        f"  ref_min_score (uniform random) = {r['mean']:.3f} ± {r['std']:.3f}  "
        f"over {r['n_episodes']} episodes, seeds {r['seed']}.."
    )
    print(
        f"  ref_max_score (controller)     = {c['mean']:.3f} ± {c['std']:.3f}  "
        f"success {100 * c['success_rate']:.0f}%"
    )
    return path
