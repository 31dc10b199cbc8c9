"""The run-time plan query: which return-to-go the plan encoder is asked with when acting.

The encoder f_θ(S_t, R) is trained on the data's own R_t, so its z is the plan the trajectory went on
to follow (hindsight), and stage 2 trains the policy on those z. At run time the paper (§4.3) asks
with R̂_t = target − Σr, the same number DT's return token gets. That number can be a return the
data never shows from S_t (the maze target is the single best episode's return), and the encoder
then maps an impossible request to some z. The modes (``TrainConfig.plan_query``):

- ``"paper"``: R̂_t, as the paper does. No value net.
- ``"value"``: V_τ(S_t, t), the τ-expectile of the data's return-to-go from this state at this
  in-episode time (IQL's value loss, τ = 0.9 by default): the best return the data shows from here.
- ``"min_value"``: min(R̂_t, V_τ(S_t, t)): in support, and a lower target still steers.

The policy's own return token stays R̂_t in every mode; only the encoder's input changes. V_τ gets the
timestep because a return-to-go depends on the time left as much as on the state.
:class:`QueriedPlanEncoder` is what acts (torch evaluation) and what ``plan_encoder.onnx`` holds, so
the torch evaluation, the bundle and the server compute the same z. docs/decisions.md, "The plan
query", says why these modes.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
import torch.nn as nn

from dtpro_core.manifest import PlanQuery
from training.method.models.plan_coder import PlanEncoder

PLAN_QUERIES: tuple[str, ...] = ("paper", "value", "min_value")


class ReturnValue(nn.Module):
    """V_τ(s, t): an MLP on (normalized state, t / max_timestep) -> scaled return-to-go (..., 1)."""

    def __init__(self, obs_dim: int, max_timestep: int, hidden: int = 256, n_layers: int = 2):
        super().__init__()
        layers: list[nn.Module] = []
        d_in = obs_dim + 1
        for _ in range(n_layers):
            layers += [nn.Linear(d_in, hidden), nn.ReLU()]
            d_in = hidden
        layers.append(nn.Linear(d_in, 1))
        self.net = nn.Sequential(*layers)
        self.max_timestep = int(max_timestep)

    def forward(self, states_norm: torch.Tensor, timesteps: torch.Tensor) -> torch.Tensor:
        t = timesteps.to(states_norm.dtype).unsqueeze(-1) / self.max_timestep
        return self.net(torch.cat([states_norm, t], dim=-1))


def expectile_loss(pred: torch.Tensor, target: torch.Tensor, tau: float) -> torch.Tensor:
    """IQL's asymmetric L2: |τ − 1(target < pred)| · (target − pred)²; τ > 0.5 fits an upper expectile."""
    diff = target - pred
    weight = torch.where(diff < 0, 1.0 - tau, tau)
    return (weight * diff.square()).mean()


class QueriedPlanEncoder(nn.Module):
    """(states_norm, rtg_scaled, timesteps) -> raw z: the query of ``mode``, then the frozen encoder."""

    def __init__(self, encoder: PlanEncoder, mode: PlanQuery = "paper", value: ReturnValue | None = None):
        super().__init__()
        if mode not in PLAN_QUERIES:
            raise ValueError(f"plan query must be one of {PLAN_QUERIES}, got {mode!r}")
        if mode != "paper" and value is None:
            raise ValueError(f"plan query {mode!r} needs a fitted value net (the run has no value.pt)")
        self.encoder, self.mode, self.value = encoder, mode, value

    def query(self, states_norm: torch.Tensor, rtg_scaled: torch.Tensor, timesteps: torch.Tensor | None) -> torch.Tensor:
        """The scaled return-to-go the encoder is asked with, (..., 1)."""
        if self.mode == "paper":
            return rtg_scaled
        assert self.value is not None
        if timesteps is None:
            raise ValueError(f"plan query {self.mode!r} needs the step's timestep")
        v = self.value(states_norm, timesteps)
        return v if self.mode == "value" else torch.minimum(rtg_scaled, v)

    def forward(self, states_norm: torch.Tensor, rtg_scaled: torch.Tensor,
                timesteps: torch.Tensor | None = None) -> torch.Tensor:
        return self.encoder(states_norm, self.query(states_norm, rtg_scaled, timesteps))


def fit_value(
    states_norm: np.ndarray,
    rtg_scaled: np.ndarray,
    timesteps: np.ndarray,
    max_timestep: int,
    *,
    expectile: float,
    steps: int,
    hidden: int,
    lr: float,
    batch_size: int,
    seed: int,
    device: torch.device | str = "cpu",
    log: Callable[[str], None] | None = None,
    log_every: int = 500,
) -> ReturnValue:
    """Fit V_τ on every dataset step (uniform minibatches, Adam). Its own RNG streams (torch and numpy,
    from ``seed``): the global torch RNG is left as it was, so a run's other stages do not change."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        value = ReturnValue(states_norm.shape[1], max_timestep, hidden).to(device)
    rng = np.random.default_rng([seed, 4])
    s_all = torch.from_numpy(np.ascontiguousarray(states_norm, np.float32)).to(device)
    r_all = torch.from_numpy(np.ascontiguousarray(rtg_scaled, np.float32).reshape(-1, 1)).to(device)
    t_all = torch.from_numpy(np.ascontiguousarray(timesteps, np.int64)).to(device)
    opt = torch.optim.Adam(value.parameters(), lr=lr)
    n = s_all.shape[0]
    value.train()
    for step in range(steps):
        idx = torch.from_numpy(rng.integers(0, n, size=batch_size)).to(device)
        loss = expectile_loss(value(s_all[idx], t_all[idx]), r_all[idx], expectile)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if log is not None and ((step + 1) % log_every == 0 or step + 1 == steps):
            log(f"[value] step {step + 1}/{steps} expectile loss {float(loss.detach()):.5f}")
    value.eval()
    for p in value.parameters():
        p.requires_grad_(False)
    return value
