"""Train the SAC behaviour policy of a locomotion dataset (D4RL's recipe, on ``*-v5``).

D4RL's ``*-medium`` data comes from a SAC policy stopped at about a third of expert return, and
``*-medium-replay`` is that policy's replay buffer up to the stop. We do the same with
stable-baselines3 SAC (its defaults, plus 10k random warm-up steps as in rl-zoo), evaluating every
``eval_every`` steps with the exported numpy actor (stochastic, as the data will be collected) and
stopping at the first evaluation whose mean return reaches :data:`MEDIUM_LEVEL_RETURN`.

Output, in ``out_dir``:
- ``policy.npz`` + ``policy.json``: the actor (small, committed) and how it was made, its evaluation
  history, and the stop step. Dataset generation needs only these (and no torch).
- ``replay.npz``: the replay buffer up to the stop (``medium-replay``), D4RL fields.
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


def train_behaviour_policy(
    env_name: str,
    out_dir: str | Path,
    seed: int = 0,
    target_return: float | None = None,
    max_steps: int = 1_000_000,
    eval_every: int = 5_000,
    eval_episodes: int = 10,
    checkpoint_every: int = 25_000,
    buffer_size: int = 1_000_001,
) -> Path:
    """Train until the stochastic evaluation return reaches ``target_return``; return ``out_dir``.

    ``buffer_size`` must exceed every step the run will take (medium-replay keeps them all); a rerun
    with a larger ``max_steps`` continues from the last checkpoint.
    """
    import gymnasium as gym
    import torch
    from stable_baselines3 import SAC
    from stable_baselines3.common.callbacks import BaseCallback

    torch.set_num_threads(1)  # one core per behaviour run; several can train side by side
    gym_id = LOCOMOTION_ENVS[env_name]
    target = float(MEDIUM_LEVEL_RETURN[env_name] if target_return is None else target_return)
    out = Path(out_dir)
    ckpt = out / "checkpoint"
    ckpt.mkdir(parents=True, exist_ok=True)
    progress_path = out / "progress.jsonl"

    env = gym.make(gym_id)
    lo, hi = env.action_space.low, env.action_space.high
    if not (np.allclose(lo, -1) and np.allclose(hi, 1)):
        raise RuntimeError(f"{gym_id}: action space is not [-1, 1]; buffer actions would be rescaled")
    if (ckpt / "model.zip").exists():
        model = SAC.load(ckpt / "model.zip", env=env, device="cpu")
        model.load_replay_buffer(ckpt / "replay_buffer.pkl")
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
        model = SAC("MlpPolicy", env, seed=seed, learning_starts=LEARNING_STARTS, buffer_size=buffer_size,
                    device="cpu", verbose=0)
        history = []
        progress_path.write_text("")
    meta_base = {"env_name": env_name, "gym_id": gym_id, "seed": seed, "target_return": target,
                 "algorithm": "stable-baselines3 SAC (defaults, learning_starts=10000)"}
    t_start = time.perf_counter()
    step0 = model.num_timesteps

    class _EvalStop(BaseCallback):
        def _on_rollout_end(self) -> None:
            # after the step's transition is stored (on_step runs before), so the buffer is complete
            if self.num_timesteps % checkpoint_every == 0:
                self.model.save(ckpt / "model.zip")
                self.model.save_replay_buffer(ckpt / "replay_buffer.pkl")

        def _on_step(self) -> bool:
            n = self.num_timesteps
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
            eta = (max_steps - n) / max(rate, 1e-9)
            print(f"[{env_name}-sac] step {n:>7}/{max_steps}  {rate:6.1f} steps/s  eval {rets.mean():8.1f} "
                  f"± {rets.std():6.1f}  (target {target:.1f})  elapsed {el / 60:5.1f} min  "
                  f"ETA at max_steps {eta / 60:5.1f} min", flush=True)
            return bool(rets.mean() < target)

    remaining = max_steps - model.num_timesteps
    if remaining > 0 and not (history and history[-1]["eval_mean"] >= target):
        model.learn(total_timesteps=remaining, callback=_EvalStop(), reset_num_timesteps=False)
    reached = bool(history and history[-1]["eval_mean"] >= target)
    stop_step = int(model.num_timesteps)
    meta = {**meta_base, "stop_step": stop_step, "reached_target": reached,
            "final_eval": history[-1] if history else None, "eval_episodes": eval_episodes,
            "eval_every": eval_every, "train_wall_s": round(time.perf_counter() - t_start, 1)}
    actor = export_actor(model, meta)
    actor.save(out / "policy.npz")
    arrays = replay_to_arrays(model.replay_buffer)
    tmp = out / "replay.tmp.npz"
    np.savez_compressed(tmp, **arrays)
    tmp.replace(out / "replay.npz")
    (out / "policy.json").write_text(json.dumps({**meta, "history": history}, indent=2) + "\n")
    print(f"[{env_name}-sac] stopped at step {stop_step} (target reached: {reached}); wrote {out}", flush=True)
    return out
