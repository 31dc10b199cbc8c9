"""A peer Decision Transformer: the ``DecisionTransformerModel`` of Hugging Face ``transformers``.

So that "DT" in the results means what the field means, ``method="dt-transformers"`` trains that
independent implementation (its GPT-2 blocks, embeddings and heads, none of this project's model
code) on exactly our data, windows, sizes, budget, optimiser settings and evaluation. It exposes the
few methods the trainer and the evaluator call on a policy (``loss``, ``predict_last_action``,
``configure_optimizers`` and the window attributes), so the run goes through the same
``training.method.trainer.train`` loop and ``training.method.evaluate.evaluate_run`` as our DT: only the network
differs. What is theirs, kept as they ship it: GELU-free GPT-2 blocks with ReLU (the DT config's
default activation), GPT-2's position embedding held at position 0 (as the original DT: order comes
from the timestep embedding and the causal mask), LayerNorm on the embeddings, the action read at
the state token with tanh. What is ours: sizes from the run config (``embed_dim``,
``n_layers``, ``n_heads``, ``dropout``, ``context_length``, ``max_timestep``), the masked MSE on
every real step, and AdamW with weight decay on every matrix (nanoGPT's rule: GPT-2's ``Conv1D``
weights are not ``nn.Linear``).

Needs the optional extra ``.[peerdt]`` (``transformers``, pinned); never imported by serving.
"""

from __future__ import annotations

import torch
import torch.nn as nn

from training.method.models.decision_transformer import masked_action_mse


class PeerDecisionTransformer(nn.Module):
    """``transformers.DecisionTransformerModel`` behind this project's policy interface."""

    plan_dim = None  # no plan token: an Actor with plan_dim 0
    token_layout = ("rtg", "state", "action")

    def __init__(self, obs_dim: int, act_dim: int, context_length: int, max_timestep: int, embed_dim: int,
                 n_layers: int, n_heads: int, dropout: float):
        super().__init__()
        try:
            from transformers import DecisionTransformerConfig, DecisionTransformerModel
        except ImportError as exc:  # the optional extra
            raise ImportError("method dt-transformers needs the `transformers` package: pip install -e '.[peerdt]'") from exc
        config = DecisionTransformerConfig(
            state_dim=obs_dim, act_dim=act_dim, hidden_size=embed_dim, n_layer=n_layers, n_head=n_heads,
            max_ep_len=max_timestep, action_tanh=True, resid_pdrop=dropout, embd_pdrop=dropout, attn_pdrop=dropout,
            n_positions=max(1024, 3 * context_length), bos_token_id=None, eos_token_id=None,
        )
        self.model = DecisionTransformerModel(config)
        self.context_length, self.max_timestep = context_length, max_timestep

    def forward(self, rtg: torch.Tensor, states: torch.Tensor, plans: torch.Tensor | None, actions: torch.Tensor,
                timesteps: torch.Tensor, attention_mask: torch.Tensor | None = None) -> torch.Tensor:
        """(B, K, ·) windows -> the predicted action at every step (B, K, act_dim)."""
        mask = None if attention_mask is None else (attention_mask > 0).long()
        out = self.model(states=states, actions=actions, rewards=None, returns_to_go=rtg, timesteps=timesteps,
                         attention_mask=mask, return_dict=True)
        return out.action_preds

    def loss(self, rtg, states, plans, actions, timesteps, attention_mask=None) -> torch.Tensor:
        """The same masked MSE over real steps as ``DecisionTransformer.loss``."""
        return masked_action_mse(self.forward(rtg, states, plans, actions, timesteps, attention_mask), actions, attention_mask)

    @torch.no_grad()
    def predict_last_action(self, rtg, states, plans, actions, timesteps, attention_mask=None,
                            skip_final_layer: bool = True) -> torch.Tensor:
        return self.forward(rtg, states, plans, actions, timesteps, attention_mask)[:, -1]

    def configure_optimizers(self, weight_decay: float, lr: float, betas: tuple[float, float] = (0.9, 0.999)):
        decay = [p for p in self.parameters() if p.dim() >= 2]
        no_decay = [p for p in self.parameters() if p.dim() < 2]
        return torch.optim.AdamW([{"params": decay, "weight_decay": weight_decay},
                                  {"params": no_decay, "weight_decay": 0.0}], lr=lr, betas=betas)
