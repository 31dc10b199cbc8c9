"""Train the SAC behaviour policy of a locomotion dataset (D4RL's recipe, on ``*-v5``).

D4RL's ``*-medium`` data comes from a SAC policy stopped at about a third of expert return, and
``*-medium-replay`` is that policy's replay buffer up to the stop. We do the same with
stable-baselines3 SAC (its defaults, plus 10k random warm-up steps as in rl-zoo), evaluating every
``eval_every`` steps with the exported numpy actor (stochastic, as the data will be collected) and
stopping at the first evaluation whose mean return reaches :data:`MEDIUM_LEVEL_RETURN`. With
``replay_steps`` training goes on past that stop until the run has that many transitions (D4RL's
medium-replay is larger than ours would be: its SAC took longer to reach the level); the medium
policy is still the actor at the stop.

Output, in ``out_dir`` (a scratch folder: copy what is to be committed into ``behaviour_policies/``):
- ``policy.npz`` + ``policy.json``: the actor at the stop (small, committed) and how it was made, its
  evaluation history, the stop step. ``<env>-medium`` needs only these (and no torch).
- ``replay_snapshots/``: the actor at ``learning_starts`` and every ``snapshot_every`` steps, plus
  ``index.json`` (:mod:`training.datagen.replay_snapshots`): what ``<env>-medium-replay`` is
  regenerated from, small enough to commit.
- ``replay.npz``: the replay buffer itself, D4RL fields (large; not committed).
- ``checkpoint/``: SB3 model + replay buffer every ``checkpoint_every`` steps; a killed run resumes
  from the last one (training after a resume is not bit-identical to an uninterrupted run: SB3 does
  not checkpoint its RNG state).

Needs the ``train`` extra (torch) plus ``stable-baselines3``, in the ``behaviour`` extra.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from dtpro_core.envs.locomotion import LOCOMOTION_ENVS, MEDIUM_LEVEL_RETURN
from dtpro_core.errors import UserError
from training.datagen import replay_snapshots as rs
from training.datagen.sac_actor import SacActor, sac_episode_returns

LEARNING_STARTS = 10_000


def export_actor(model: Any, meta: dict[str, Any]) -> SacActor:
    """The numpy copy of an SB3 SAC model's actor (no gSDE, plain MLP features)."""
    actor = model.actor
    linears = [m for m in actor.latent_pi if m.__class__.__name__ == "Linear"]
    w = [(m.weight.detach().cpu().numpy(), m.bias.detach().cpu().numpy()) for m in linears]
    mu = (actor.mu.weight.detach().cpu().numpy(), actor.mu.bias.detach().cpu().numpy())
    ls = (actor.log_std.weight.detach().cpu().numpy(), actor.log_std.bias.detach().cpu().numpy())
    return SacActor(w, mu, ls, meta)


def replay_to_arrays(buffer: Any) -> dict[str, np.ndarray]:
    """The filled part of a single-env SB3 ReplayBuffer as D4RL arrays, in insertion order."""
    if buffer.full:
        raise RuntimeError("replay buffer wrapped around; raise buffer_size so medium-replay keeps every step")
    n = buffer.pos
    dones = buffer.dones[:n, 0].astype(bool)
    timeouts = buffer.timeouts[:n, 0].astype(bool)
    terminals = dones & ~timeouts
    timeouts = timeouts.copy()
    if n and not dones[-1]:
        timeouts[-1] = True  # the episode running at the stop is cut there
    return {
        "observations": buffer.observations[:n, 0].astype(np.float32),
        "next_observations": buffer.next_observations[:n, 0].astype(np.float32),
        "actions": buffer.actions[:n, 0].astype(np.float32),
        "rewards": buffer.rewards[:n, 0].astype(np.float32),
        "terminals": terminals,
        "timeouts": timeouts,
    }


class BehaviourRunError(UserError, ValueError):
    """A behaviour run that cannot start as asked (the message names the flag or the file)."""


def _clear_stale_snapshots(snap_dir: Path, keep_up_to: int) -> None:
    """Remove snapshots after ``keep_up_to`` (a resumed run redoes them) and the index (rewritten at the end)."""
    (snap_dir / rs.INDEX_NAME).unlink(missing_ok=True)
    for p in snap_dir.glob("step_*.npz"):
        step = rs.snapshot_step(p.name)
        if step is not None and step > keep_up_to:
            p.unlink()


def train_behaviour_policy(
    env_name: str,
    out_dir: str | Path,
    seed: int = 0,
    target_return: float | None = None,
    max_steps: int = 1_000_000,
    eval_every: int = 5_000,
    eval_episodes: int = 10,
    checkpoint_every: int = 25_000,
    buffer_size: int | None = None,
    replay_steps: int | None = None,
    snapshot_every: int = 25_000,
    learning_starts: int = LEARNING_STARTS,
) -> Path:
    """Train until the stochastic evaluation return reaches ``target_return``; return ``out_dir``.

    ``policy.npz`` is the actor at that first evaluation (or the last actor if ``max_steps`` comes
    first). With ``replay_steps`` the run keeps training (and collecting) until at least that many
    transitions, so ``medium-replay`` can reach D4RL's size; the actor is saved every
    ``snapshot_every`` steps into ``replay_snapshots/`` for that (module docstring of
    :mod:`training.datagen.replay_snapshots`).

    ``buffer_size`` (default ``max_steps + 1``) must exceed every step the run will take (``replay.npz``
    keeps them all; its sampling does not depend on the size while it is not full); a rerun
    with a larger ``max_steps`` or ``replay_steps`` continues from the last checkpoint. ``out_dir``
    must not hold a finished ``policy.npz`` without a ``checkpoint/`` to resume: that is a committed
    or finished policy, and a fresh run would overwrite it.
    """
    if replay_steps is not None and not 1 <= replay_steps <= max_steps:
        raise BehaviourRunError(f"replay_steps must be between 1 and max_steps={max_steps}, got {replay_steps}")
    buffer_size = max_steps + 1 if buffer_size is None else buffer_size
    if max_steps >= buffer_size:
        raise BehaviourRunError(f"buffer_size={buffer_size} must exceed max_steps={max_steps}: "
                                "replay.npz keeps every step")
    if snapshot_every < 1 or learning_starts < 1:
        raise BehaviourRunError(f"snapshot_every and learning_starts must be >= 1, got {snapshot_every}, "
                                f"{learning_starts}")
    out = Path(out_dir)
    ckpt = out / "checkpoint"
    if (out / "policy.npz").exists() and not (ckpt / "model.zip").exists():
        raise BehaviourRunError(f"{out / 'policy.npz'} exists and {ckpt / 'model.zip'} does not: a finished "
                                "(committed?) behaviour policy that a fresh run would overwrite; train into "
                                "another directory (--out-dir)")

    import gymnasium as gym
    import torch
    from stable_baselines3 import SAC
    from stable_baselines3.common.callbacks import BaseCallback

    torch.set_num_threads(1)  # one core per behaviour run; several can train side by side
    gym_id = LOCOMOTION_ENVS[env_name]
    target = float(MEDIUM_LEVEL_RETURN[env_name] if target_return is None else target_return)
    ckpt.mkdir(parents=True, exist_ok=True)
    snap_dir = out / rs.SNAPSHOT_DIR
    snap_dir.mkdir(exist_ok=True)
    progress_path = out / "progress.jsonl"
    medium_path = ckpt / "medium_policy.npz"  # the actor at the stop, kept here until the run ends

    env = gym.make(gym_id)
    lo, hi = env.action_space.low, env.action_space.high
    if not (np.allclose(lo, -1) and np.allclose(hi, 1)):
        raise RuntimeError(f"{gym_id}: action space is not [-1, 1]; buffer actions would be rescaled")
    if (ckpt / "model.zip").exists():
        model = SAC.load(ckpt / "model.zip", env=env, device="cpu")
        if model.learning_starts != learning_starts:
            raise BehaviourRunError(f"{ckpt / 'model.zip'} was trained with learning_starts={model.learning_starts}, "
                                    f"not {learning_starts}; resume with the same value or use another directory")
        model.load_replay_buffer(ckpt / "replay_buffer.pkl")
        if model.replay_buffer.buffer_size <= max_steps:
            raise BehaviourRunError(f"{ckpt / 'replay_buffer.pkl'} holds {model.replay_buffer.buffer_size} steps, "
                                    f"fewer than max_steps={max_steps}: it would wrap; lower --max-steps")
        # SB3 resets the env when learning resumes, so the episode running at the checkpoint is cut:
        # flag its last stored step as a timeout (a truncation: SAC still bootstraps through it).
        buf = model.replay_buffer
        if buf.pos and not buf.dones[buf.pos - 1, 0]:
            buf.dones[buf.pos - 1, 0] = 1.0
            buf.timeouts[buf.pos - 1, 0] = 1.0
        history = [json.loads(x) for x in progress_path.read_text().splitlines() if x.strip()]
        history = [h for h in history if h["step"] <= model.num_timesteps]
        # evaluations after the checkpoint are redone: drop them from the log too
        progress_path.write_text("".join(json.dumps(h) + "\n" for h in history))
        print(f"[{env_name}-sac] resuming at step {model.num_timesteps} from {ckpt}", flush=True)
    else:
        model = SAC("MlpPolicy", env, seed=seed, learning_starts=learning_starts, buffer_size=buffer_size,
                    device="cpu", verbose=0)
        history = []
        progress_path.write_text("")
    _clear_stale_snapshots(snap_dir, model.num_timesteps)
    first_multiple = (learning_starts // snapshot_every + 1) * snapshot_every
    expected = ([learning_starts] if model.num_timesteps >= learning_starts else []) + \
        list(range(first_multiple, model.num_timesteps + 1, snapshot_every))
    missing = [rs.snapshot_name(n) for n in expected if not (snap_dir / rs.snapshot_name(n)).is_file()]
    if missing:  # the index would give their steps to other snapshots without saying so
        raise BehaviourRunError(f"{snap_dir / missing[0]} is missing ({len(missing)} of {len(expected)} snapshots up to "
                                f"the checkpoint at step {model.num_timesteps}): the checkpoint predates replay "
                                "snapshots or used another --snapshot-every; train into another directory")
    reached_at = [next((h["step"] for h in history if h["eval_mean"] >= target), None)]
    if reached_at[0] is None:
        medium_path.unlink(missing_ok=True)  # from a stop after the checkpoint, which is redone
    elif not medium_path.is_file():
        raise BehaviourRunError(f"{medium_path} is missing but {progress_path} records the stop at step "
                                f"{reached_at[0]}; the checkpoint is incomplete: train into another directory")
    meta_base = {"env_name": env_name, "gym_id": gym_id, "seed": seed, "target_return": target,
                 "algorithm": f"stable-baselines3 SAC (defaults, learning_starts={learning_starts})"}
    t_start = time.perf_counter()
    step0 = model.num_timesteps

    class _EvalStop(BaseCallback):
        def __init__(self, stop_at_target: bool, end: int) -> None:
            super().__init__()
            self.stop_at_target, self.end = stop_at_target, end

        def _on_rollout_end(self) -> None:
            # after the step's transition is stored (on_step runs before), so the buffer is complete
            if self.num_timesteps % checkpoint_every == 0:
                self.model.save(ckpt / "model.zip")
                self.model.save_replay_buffer(ckpt / "replay_buffer.pkl")

        def _on_step(self) -> bool:
            n = self.num_timesteps
            # on_step(n) sees the actor that takes transition n (SB3 trains after the rollout ends)
            if n == learning_starts or (n > learning_starts and n % snapshot_every == 0):
                export_actor(self.model, {**meta_base, "snapshot_step": n}).save(snap_dir / rs.snapshot_name(n))
            if n % eval_every:
                return True
            actor = export_actor(self.model, meta_base)
            rets = sac_episode_returns(actor, gym_id, eval_episodes, seed=10_000 + seed, stochastic=True)
            el = time.perf_counter() - t_start
            rate = (n - step0) / max(el, 1e-9)
            rec = {"step": n, "eval_mean": float(rets.mean()), "eval_std": float(rets.std()),
                   "elapsed_s": round(el, 1), "steps_per_s": round(rate, 1)}
            history.append(rec)
            with progress_path.open("a") as f:
                f.write(json.dumps(rec) + "\n")
            if reached_at[0] is None and rets.mean() >= target:
                reached_at[0] = n
                actor.save(medium_path)
            eta = (self.end - n) / max(rate, 1e-9)
            print(f"[{env_name}-sac] step {n:>7}/{self.end}  {rate:6.1f} steps/s  eval {rets.mean():8.1f} "
                  f"± {rets.std():6.1f}  (target {target:.1f})  elapsed {el / 60:5.1f} min  "
                  f"ETA at step {self.end} {eta / 60:5.1f} min", flush=True)
            return not (self.stop_at_target and reached_at[0] is not None)

    # 1) collect up to replay_steps whatever the evaluations say; learn() ending by its budget stores
    # every transition (a callback stop drops the one being stepped)
    if replay_steps is not None and model.num_timesteps < replay_steps:
        model.learn(total_timesteps=replay_steps - model.num_timesteps,
                    callback=_EvalStop(False, replay_steps), reset_num_timesteps=False)
    # 2) then, or by default, train until the medium level (or max_steps)
    if reached_at[0] is None and model.num_timesteps < max_steps:
        model.learn(total_timesteps=max_steps - model.num_timesteps, callback=_EvalStop(True, max_steps),
                    reset_num_timesteps=False)
    reached = reached_at[0] is not None
    total = int(model.replay_buffer.pos)  # transitions stored (the buffer never wraps: buffer_size check)
    stop_step = int(reached_at[0]) if reached else int(model.num_timesteps)
    stop_eval = next((h for h in history if h["step"] == stop_step), history[-1] if history else None)
    meta = {**meta_base, "stop_step": stop_step, "reached_target": reached, "final_eval": stop_eval,
            "eval_episodes": eval_episodes, "eval_every": eval_every,
            "train_wall_s": round(time.perf_counter() - t_start, 1)}
    actor = SacActor.load(medium_path) if reached else export_actor(model, meta)
    actor.meta = meta
    actor.save(out / "policy.npz")
    arrays = replay_to_arrays(model.replay_buffer)
    tmp = out / "replay.tmp.npz"
    np.savez_compressed(tmp, **arrays)
    tmp.replace(out / "replay.npz")
    index = rs.write_index(snap_dir, {"env_name": env_name, "gym_id": gym_id, "sac_seed": seed,
                                   "algorithm": meta_base["algorithm"], "medium_stop_step": stop_step,
                                   "reached_target": reached}, learning_starts, total, snapshot_every)
    (out / "policy.json").write_text(json.dumps(
        {**meta, "replay_steps": replay_steps, "total_steps": total, "learning_starts": learning_starts,
         "snapshot_every": snapshot_every, "last_eval": history[-1] if history else None, "history": history},
        indent=2) + "\n")
    print(f"[{env_name}-sac] medium stop at step {stop_step} (target reached: {reached}), {total} transitions; "
          f"wrote {out} (snapshots: {index})", flush=True)
    return out
