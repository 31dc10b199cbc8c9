"""The return-predicting DT of the sparse-reward path (paper §4.4; docs/design.md): relabel RTG before plan search.

With delayed rewards every step of an episode has the same return-to-go (the episode return G),
so Alg. 1 has nothing to search. The paper pretrains a DT as a critic and replaces the RTG with its
predictions. What a critic can learn from such data is how the *one* number G per episode is made
up of steps, so ours is a return-decomposition DT:

- a causal GPT over one token per step, ``embed(normalised s_t, a_t) + timestep embedding``, the
  same blocks as the policy (:mod:`training.method.models.decision_transformer`), in windows of K steps;
- its head predicts each step's share r̂_t of the return (in ``rtg_scale`` units);
- it is trained so that an episode's shares add up to its return: loss
  ``mean_episodes((Σ_t r̂_t − G)² / T)`` over whole episodes (least-squares return decomposition,
  as in RUDDER / IRCR / RRD; only G is observed);
- predicted returns-to-go are the suffix sums ``R̃_t = Σ_{i≥t} r̂_i``, corrected so that
  ``R̃_0 = G`` exactly (the episode's residual ``G − Σ r̂`` is spread uniformly over its steps).

By default only plan search (and the decoder's subgoal-RTG targets) use R̃. The policy and the plan
encoder keep the dataset's own RTG tokens, which are what an agent sees at run time in the delayed env
(a constant target until the last step), so evaluation and serving need no critic. With
``rtg_tokens="critic"`` (Alg. 2 in full) the tokens and the encoder's input are R̃ too, and acting
needs the critic: :class:`CriticRewardEstimate` gives R̂_t = target − Σ_{i<t} r̂_i.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn

from training.method.loop import Logger, Settings, optimize
from training.method.models.config_copy import FromTrainConfig
from training.method.models.decision_transformer import Block, BlockConfig


@dataclass
class CriticConfig(FromTrainConfig):
    """The critic's shape and its training, in TrainConfig's names (a run's is a plain copy,
    :meth:`~training.method.models.config_copy.FromTrainConfig.from_train_config`). Its window and timestep
    table are the policy's (``context_length``, ``max_timestep``); every other field is the critic's
    own, so each is named ``critic_*``: a bare ``embed_dim`` or ``n_heads`` would copy the policy's."""

    context_length: int = 20  # K: steps a window sees (windows tile each episode)
    max_timestep: int = 1000
    critic_embed: int = 64
    critic_layers: int = 2
    critic_heads: int = 4  # not a run key: fixed
    critic_dropout: float = 0.1  # not a run key: fixed
    critic_steps: int = 2_000  # optimiser steps
    critic_batch_episodes: int = 16  # whole episodes per step
    critic_lr: float = 3e-4
    critic_weight_decay: float = 1e-4  # not a run key: fixed

    def block(self) -> BlockConfig:
        """Its blocks: one dropout rate throughout, and matmul attention whatever the run's ``attn_impl``."""
        return BlockConfig(self.critic_embed, self.critic_heads, self.critic_dropout, self.critic_dropout,
                           "relu", "matmul")


class ReturnDecompositionDT(nn.Module):
    def __init__(self, obs_dim: int, act_dim: int, cfg: CriticConfig):
        super().__init__()
        self.cfg = cfg
        e = cfg.critic_embed
        self.embed_step = nn.Linear(obs_dim + act_dim, e)
        self.embed_timestep = nn.Embedding(cfg.max_timestep, e)
        self.drop = nn.Dropout(cfg.critic_dropout)
        self.blocks = nn.ModuleList(Block(cfg.block()) for _ in range(cfg.critic_layers))
        self.ln_f = nn.LayerNorm(e)
        self.head = nn.Linear(e, 1)
        # zero-init: the untrained critic predicts no shares, so R̃ starts as the uniform spread of G
        nn.init.zeros_(self.head.weight)
        nn.init.zeros_(self.head.bias)
        k = cfg.context_length
        self.register_buffer("causal", torch.tril(torch.ones(k, k, dtype=torch.bool))[None, None], persistent=False)

    def forward(self, states: torch.Tensor, actions: torch.Tensor, timesteps: torch.Tensor) -> torch.Tensor:
        """(W, K, obs) (W, K, act) (W, K) → per-step shares r̂ (W, K); windows are causal, independent."""
        x = self.embed_step(torch.cat([states, actions], dim=-1)) + self.embed_timestep(timesteps)
        x = self.drop(x)
        allowed = self.causal[:, :, : x.shape[1], : x.shape[1]]
        for blk in self.blocks:
            x = blk(x, allowed)
        return self.head(self.ln_f(x)).squeeze(-1)


def _windows(n: int, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Tile ``n`` steps with windows of ``k``: (W, k) row offsets and a (W, k) validity mask."""
    w = math.ceil(n / k)
    idx = np.arange(w * k).reshape(w, k)
    return np.minimum(idx, n - 1), idx < n


class _EpisodeTiles:
    """Every episode tiled into K-step windows once, so a batch of episodes is a gather."""

    def __init__(self, states: np.ndarray, actions: np.ndarray, starts: np.ndarray, ends: np.ndarray, k: int,
                 max_timestep: int):
        self.states, self.actions, self.k = states, actions, k
        self.rows, self.masks, self.tsteps = [], [], []
        for s, e in zip(starts.tolist(), ends.tolist()):
            local, m = _windows(e - s, k)
            self.rows.append(local + s)
            self.masks.append(m)
            self.tsteps.append(np.minimum(local, max_timestep - 1))

    def batch(self, episodes: np.ndarray) -> tuple[torch.Tensor, ...]:
        rows = np.concatenate([self.rows[i] for i in episodes])
        masks = np.concatenate([self.masks[i] for i in episodes])
        ts = np.concatenate([self.tsteps[i] for i in episodes])
        owner = np.concatenate([np.full(len(self.rows[i]), j) for j, i in enumerate(episodes)])
        return (torch.from_numpy(self.states[rows]), torch.from_numpy(self.actions[rows]),
                torch.from_numpy(ts), torch.from_numpy(masks), torch.from_numpy(owner))


def _episode_sums(shares: torch.Tensor, mask: torch.Tensor, owner: torch.Tensor, n_eps: int) -> torch.Tensor:
    per_window = (shares * mask).sum(dim=1)
    return torch.zeros(n_eps, dtype=per_window.dtype, device=per_window.device).index_add_(0, owner, per_window)


def train_critic(states: np.ndarray, actions: np.ndarray, starts: np.ndarray, ends: np.ndarray,
                 returns: np.ndarray, rtg_scale: float, cfg: CriticConfig, seed: int,
                 log: Logger | Callable[[str], None] = print, log_every: int = 200,
                 device: torch.device | None = None, bf16: bool = True, ckpt_path: Path | None = None,
                 checkpoint_every: int = 0) -> ReturnDecompositionDT:
    """Fit the critic on normalised ``states``, ``actions`` and the episodes' ``returns`` (reward units).

    On ``device`` (default CPU); under bf16 autocast when ``bf16`` (the run's ``critic_numerics`` decides:
    before that key the critic was trained in bf16 on every device), in fp32 otherwise. The stages' own
    loop (:func:`training.method.loop.optimize`): AdamW, a linear warm-up over the first 10% of the
    steps, gradients clipped at 1.0; with a ``ckpt_path`` it checkpoints every ``checkpoint_every`` steps
    (and at the end) and resumes from there."""
    device = device or torch.device("cpu")
    torch.manual_seed(seed)
    rng = np.random.default_rng([seed, 3])
    model = ReturnDecompositionDT(states.shape[1], actions.shape[1], cfg).to(device)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.critic_lr, weight_decay=cfg.critic_weight_decay)
    tiles = _EpisodeTiles(states.astype(np.float32), actions.astype(np.float32), starts, ends,
                          cfg.context_length, cfg.max_timestep)
    g = torch.from_numpy((returns / rtg_scale).astype(np.float32)).to(device)
    lengths = torch.from_numpy((ends - starts).astype(np.float32)).to(device)
    n_eps = len(starts)

    def step(rng: np.random.Generator) -> dict[str, torch.Tensor]:
        eps = rng.integers(0, n_eps, size=min(cfg.critic_batch_episodes, n_eps))
        s, a, ts, m, owner = (x.to(device) for x in tiles.batch(eps))
        shares = model(s, a, ts)  # the loop's autocast covers the network; the sums below are fp32
        sums = _episode_sums(shares.float(), m.float(), owner, len(eps))
        e = torch.from_numpy(eps).to(device)
        return {"loss": ((sums - g[e]) ** 2 / lengths[e]).mean()}

    logger = log if isinstance(log, Logger) else Logger(None, write=log)
    optimize("critic", model, opt, cfg.critic_steps, cfg.critic_steps // 10, 1.0, step, ckpt_path, rng, logger,
             Settings(bf16=bf16, log_every=log_every, checkpoint_every=checkpoint_every))
    return model


@torch.no_grad()
def predict_shares(model: ReturnDecompositionDT, states: np.ndarray, actions: np.ndarray, starts: np.ndarray,
                   ends: np.ndarray, rtg_scale: float, chunk_episodes: int = 64) -> np.ndarray:
    """The critic's share r̂_t of every step (reward units, float64), each episode tiled from its start."""
    model.eval()
    tiles = _EpisodeTiles(states.astype(np.float32), actions.astype(np.float32), starts, ends,
                          model.cfg.context_length, model.cfg.max_timestep)
    out = np.empty(states.shape[0], dtype=np.float64)
    dev = next(model.parameters()).device
    for c in range(0, len(starts), chunk_episodes):
        eps = np.arange(c, min(c + chunk_episodes, len(starts)))
        s, a, ts, m, owner = (x.to(dev) for x in tiles.batch(eps))
        shares = (model(s, a, ts) * m).cpu().numpy().astype(np.float64) * rtg_scale
        w0 = 0
        for i in eps.tolist():
            nw = len(tiles.rows[i])
            out[starts[i] : ends[i]] = shares[w0 : w0 + nw].reshape(-1)[: int(ends[i] - starts[i])]
            w0 += nw
    return out


def predict_rtg(model: ReturnDecompositionDT, states: np.ndarray, actions: np.ndarray, starts: np.ndarray,
                ends: np.ndarray, returns: np.ndarray, rtg_scale: float, chunk_episodes: int = 64) -> np.ndarray:
    """R̃ for every step (reward units, float64), with R̃ at each episode start equal to its return:
    the suffix sums of :func:`predict_shares`, the residual ``G − Σ r̂`` spread uniformly."""
    shares = predict_shares(model, states, actions, starts, ends, rtg_scale, chunk_episodes)
    out = np.empty_like(shares)
    for i in range(len(starts)):
        s, e = int(starts[i]), int(ends[i])
        t = e - s
        rtg = np.cumsum(shares[s:e][::-1])[::-1]
        resid = float(returns[i]) - float(rtg[0])
        out[s:e] = rtg + resid * (t - np.arange(t)) / t  # spread the residual: R̃_0 = G exactly
    return out


class CriticRewardEstimate:
    """The critic's share r̂_t of each step, online: the reward estimate of ``rtg_tokens="critic"``.

    A :class:`dtpro_core.rollout.RewardModel`: the episode loop calls it once per step with the step's
    normalised state and the action taken; it keeps the current K-step tile of every episode (tiles
    start at t = 0, K, 2K, … as in training), so by causality r̂_t is the share training computed for
    the same (s, a) history, up to float rounding (tests/test_rtg_tokens.py). What it cannot know is
    the residual ``G − Σ r̂`` that training spreads over an episode (it needs G)."""

    def __init__(self, model: ReturnDecompositionDT, rtg_scale: float) -> None:
        self.model, self.rtg_scale = model.eval(), rtg_scale
        self.k, self.max_timestep = model.cfg.context_length, model.cfg.max_timestep
        self.device = next(model.parameters()).device
        self._s: np.ndarray | None = None
        self._a: np.ndarray | None = None

    @torch.no_grad()
    def __call__(self, t: int, states_norm: np.ndarray, actions: np.ndarray) -> np.ndarray:
        b = states_norm.shape[0]
        pos = t % self.k
        if t == 0 or self._s is None or self._s.shape[0] != b:
            if t != 0:
                raise ValueError(f"the critic's reward estimate starts at step 0 (got step {t} first)")
            self._s = np.zeros((b, self.k, states_norm.shape[1]), np.float32)
            self._a = np.zeros((b, self.k, actions.shape[1]), np.float32)
        assert self._a is not None
        self._s[:, pos], self._a[:, pos] = states_norm, actions
        ts = np.minimum(np.arange(t - pos, t + 1), self.max_timestep - 1)
        shares = self.model(torch.from_numpy(self._s[:, : pos + 1]).to(self.device),
                            torch.from_numpy(self._a[:, : pos + 1]).to(self.device),
                            torch.from_numpy(np.broadcast_to(ts, (b, pos + 1)).copy()).to(self.device))
        return shares[:, pos].float().cpu().numpy().astype(np.float64) * self.rtg_scale


def uniform_rtg(starts: np.ndarray, ends: np.ndarray, returns: np.ndarray) -> np.ndarray:
    """The critic-free baseline: G spread evenly over the episode, R̃_t = G·(T − t)/T."""
    out = np.empty(int(ends[-1]) if len(ends) else 0, dtype=np.float64)
    for s, e, g in zip(starts.tolist(), ends.tolist(), returns.tolist()):
        t = e - s
        out[s:e] = g * (t - np.arange(t)) / t
    return out
