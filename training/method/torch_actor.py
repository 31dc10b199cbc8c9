"""The torch implementation of :class:`dtpro_core.rollout.Actor` (eval mode, no grad).

``plan`` returns the z the policy consumes: the encoder's output for the run's plan query
(:class:`training.method.models.plan_query.QueriedPlanEncoder`; a bare encoder is the paper's query),
standardized with the run's dataset z statistics when it has them.
"""

from __future__ import annotations

import numpy as np
import torch

from dtpro_core.features import PlanStandardizer
from training.method.models.decision_transformer import DecisionTransformer
from training.method.models.plan_coder import PlanEncoder
from training.method.models.plan_query import QueriedPlanEncoder


class TorchActor:
    def __init__(
        self,
        policy: DecisionTransformer,
        encoder: PlanEncoder | QueriedPlanEncoder | None,
        skip_final_layer: bool = True,
        plan_stats: PlanStandardizer | None = None,
    ):
        self.policy = policy.eval()
        self.plan_stats = plan_stats
        if isinstance(encoder, PlanEncoder):
            encoder = QueriedPlanEncoder(encoder, "paper")
        self.encoder = encoder.eval() if encoder is not None else None
        self.context_length = policy.context_length
        self.max_timestep = policy.max_timestep
        self.plan_dim = int(policy.plan_dim or 0)
        self.skip_final_layer = skip_final_layer
        # the policy's device (the GPU a run trained on, or the CPU): inputs go there, actions come back
        self.device = next(policy.parameters()).device

    def _t(self, a: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(a).to(self.device)

    @torch.no_grad()
    def plan(self, states_norm: np.ndarray, rtg_scaled: np.ndarray, timesteps: np.ndarray | None = None) -> np.ndarray:
        assert self.encoder is not None
        t = None if timesteps is None else self._t(np.ascontiguousarray(timesteps, np.int64))
        z = self.encoder(self._t(states_norm), self._t(rtg_scaled), t).cpu().numpy()
        return z if self.plan_stats is None else self.plan_stats(z)

    @torch.no_grad()
    def act(self, rtg, states, plans, actions, timesteps, attention_mask) -> np.ndarray:
        t = self._t
        out = self.policy.predict_last_action(
            t(rtg),
            t(states),
            t(plans) if self.plan_dim else None,
            t(actions),
            t(timesteps),
            t(attention_mask),
            skip_final_layer=self.skip_final_layer,
        )
        return out.cpu().numpy()
