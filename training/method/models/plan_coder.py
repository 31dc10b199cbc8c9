"""Plan coding (paper §4.2, Algorithm 3, Table 5): plan encoder, decoder, contrastive regularizer.

- :class:`PlanEncoder` f_θ: MLP (normalized S_t, scaled R̂_t) -> latent plan z_t.
- :class:`PlanDecoder` g_φ: small Transformer decoder. Its queries are the subgoal sequence
  (teacher-forced), its cross-attention keys/values come from z_t, and it predicts the normalized
  subgoal states S^{g_i}. It trains the encoder and is kept for plan visualisation, never to act.
- :func:`contrastive_plan_loss`: InfoNCE over trajectories (Eq. 3, made exact).
- :class:`PlanCoder`: encoder + decoder with L_PC = L_Pre + η·L_Reg (Eq. 4).
- :class:`PlanCoderConfig`: everything that shapes the three, in TrainConfig's names.

Normalization of states and scaling of returns are done by the caller (dataset statistics); every
tensor here is already normalized/scaled. Plain PyTorch, export-friendly.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F

from training.config_choices import (
    ATTN_IMPLS,
    DECODER_QUERIES,
    DEFAULT_ATTN_IMPL,
    AttnImpl,
    DecoderQueries,
)
from training.method.models.attention import attend, merge_heads, split_heads
from training.method.models.config_copy import FromTrainConfig


@dataclass(frozen=True)
class PlanCoderConfig(FromTrainConfig):
    """Everything that shapes a :class:`PlanCoder` (encoder and decoder), as :class:`PolicyConfig
    <training.method.models.decision_transformer.PolicyConfig>` is the policy's; defaults are the paper's
    Table 5. Field names are TrainConfig's, so a run's is a plain copy
    (:meth:`~training.method.models.config_copy.FromTrainConfig.from_train_config`)."""

    obs_dim: int
    plan_dim: int  # z width: 16 for MuJoCo, 4 for Maze2d (App. C.4)
    n_subgoals: int  # n: subgoals the decoder predicts
    contrastive_weight: float = 0.1  # η in L_PC = L_Pre + η·L_Reg; 0 turns the regularizer off
    temperature: float = 0.1  # τ of the InfoNCE regularizer
    encoder_hidden: int = 128  # plan-encoder MLP width
    encoder_layers: int = 2  # hidden layers of the plan-encoder MLP
    decoder_embed: int = 128  # plan-decoder width
    decoder_layers: int = 2
    decoder_heads: int = 16
    plan_dropout: float = 0.1  # dropout in encoder and decoder
    decoder_queries: DecoderQueries = "rtg"  # see :class:`PlanDecoder`
    n_memory: int = 1  # memory tokens z is projected to (not a run key: training always uses 1)
    attn_impl: AttnImpl = DEFAULT_ATTN_IMPL

    def __post_init__(self) -> None:
        if self.decoder_queries not in DECODER_QUERIES:
            raise ValueError(f"decoder_queries must be one of {DECODER_QUERIES}, got {self.decoder_queries!r}")
        if self.attn_impl not in ATTN_IMPLS:
            raise ValueError(f"attn_impl must be one of {ATTN_IMPLS}, got {self.attn_impl!r}")
        if self.decoder_embed % self.decoder_heads:
            raise ValueError(f"decoder_heads={self.decoder_heads} must divide decoder_embed={self.decoder_embed}")


def _init_weights(module: nn.Module) -> None:
    # Same GPT-2 style init as the policy.
    if isinstance(module, nn.Linear):
        nn.init.normal_(module.weight, mean=0.0, std=0.02)
        if module.bias is not None:
            nn.init.zeros_(module.bias)
    elif isinstance(module, nn.LayerNorm):
        nn.init.ones_(module.weight)
        nn.init.zeros_(module.bias)


def _adamw(model: nn.Module, weight_decay: float, lr: float, betas: tuple[float, float]):
    """AdamW à la nanoGPT: decay Linear weights only (not biases, LayerNorm, embeddings)."""
    decay, no_decay = [], []
    for module in model.modules():
        for name, p in module.named_parameters(recurse=False):
            (decay if isinstance(module, nn.Linear) and name == "weight" else no_decay).append(p)
    groups = [
        {"params": decay, "weight_decay": weight_decay},
        {"params": no_decay, "weight_decay": 0.0},
    ]
    return torch.optim.AdamW(groups, lr=lr, betas=betas)


# -- encoder ---------------------------------------------------------------------------------


class PlanEncoder(nn.Module):
    """f_θ: concat(state_norm (..., obs_dim), rtg_scaled (..., 1)) -> z (..., plan_dim).

    ``encoder_layers`` hidden layers of width ``encoder_hidden`` with ReLU and dropout, then a linear
    output (no activation: z is unconstrained; the contrastive loss uses cosine similarity, so only
    its direction matters there). Works for any leading shape, e.g. (B, K, ·) windows.
    """

    def __init__(self, config: PlanCoderConfig):
        super().__init__()
        c = config
        layers: list[nn.Module] = []
        d_in = c.obs_dim + 1
        for _ in range(c.encoder_layers):
            layers += [nn.Linear(d_in, c.encoder_hidden), nn.ReLU(), nn.Dropout(c.plan_dropout)]
            d_in = c.encoder_hidden
        layers.append(nn.Linear(d_in, c.plan_dim))
        self.net = nn.Sequential(*layers)
        self.obs_dim, self.plan_dim = c.obs_dim, c.plan_dim
        self.apply(_init_weights)

    def forward(self, states_norm: torch.Tensor, rtg_scaled: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([states_norm, rtg_scaled], dim=-1))


# -- decoder ---------------------------------------------------------------------------------


class Attention(nn.Module):
    """Multi-head attention of queries x_q over keys/values x_kv with an optional bool mask.

    ``attn_impl`` selects written-out matmul attention or ``F.scaled_dot_product_attention``
    (``attention.attend``, shared with the policy).
    """

    def __init__(self, config: PlanCoderConfig):
        super().__init__()
        e = config.decoder_embed
        self.n_heads = config.decoder_heads
        self.q = nn.Linear(e, e)
        self.kv = nn.Linear(e, 2 * e)
        self.proj = nn.Linear(e, e)
        self.attn_dropout = nn.Dropout(config.plan_dropout)
        self.resid_dropout = nn.Dropout(config.plan_dropout)
        self.attn_impl: AttnImpl = config.attn_impl

    def forward(
        self, x_q: torch.Tensor, x_kv: torch.Tensor, allowed: torch.Tensor | None = None
    ) -> torch.Tensor:
        q = split_heads(self.q(x_q), self.n_heads)
        k, v = (split_heads(t, self.n_heads) for t in self.kv(x_kv).split(x_q.size(-1), dim=-1))
        y = attend(q, k, v, allowed, self.attn_impl, self.attn_dropout)
        return self.resid_dropout(self.proj(merge_heads(y)))


class DecoderBlock(nn.Module):
    """Pre-LN decoder block: causal self-attention, cross-attention to memory, ReLU MLP."""

    def __init__(self, config: PlanCoderConfig):
        super().__init__()
        e = config.decoder_embed
        self.ln_1 = nn.LayerNorm(e)
        self.self_attn = Attention(config)
        self.ln_2 = nn.LayerNorm(e)
        self.cross_attn = Attention(config)
        self.ln_3 = nn.LayerNorm(e)
        self.mlp = nn.Sequential(
            nn.Linear(e, 4 * e),
            nn.ReLU(),
            nn.Linear(4 * e, e),
            nn.Dropout(config.plan_dropout),
        )

    def forward(self, x: torch.Tensor, memory: torch.Tensor, causal: torch.Tensor) -> torch.Tensor:
        h = self.ln_1(x)
        x = x + self.self_attn(h, h, causal)
        x = x + self.cross_attn(self.ln_2(x), memory)
        return x + self.mlp(self.ln_3(x))


class PlanDecoder(nn.Module):
    """g_φ: predicts subgoal states from z and the subgoal RTGs (Eq. 1).

    Query token i (1-based, i = 1..n), by ``decoder_queries``:

    - ``"rtg"`` (default): q_i = W_r R̂^{g_i} + p_i. No query sees a true subgoal state, so every
      subgoal must be decoded from z: z has to carry the *whole* plan. Causal self-attention over
      the queries still lets query i read R̂^{g_1..i}.
    - ``"teacher"`` (ablation, Eq. 1 read literally): q_i = W_r R̂^{g_i} + prev_i + p_i with
      prev_1 a learned start embedding and prev_i = W_p [R̂^{g_{i-1}}, S^{g_{i-1}}] (i > 1), the
      true previous subgoal (teacher forcing); causal self-attention lets query i see exactly
      (R̂^{g_i}, ζ^{i-1}). Measured: z then only needs to carry the first subgoal (shuffling z
      raises subgoal-1 error ~8x and the later ones by at most 0.03), because each later subgoal is
      predictable from the one before it.

    p_i is a learned subgoal-index embedding.

    Memory (cross-attention keys/values, "K = V = z_t"): z is projected by one Linear to
    ``n_memory`` tokens of width ``decoder_embed``. Default 1 token: z itself is the whole memory, and
    cross-attention reduces to a learned per-layer linear read-out of z added to every query
    (softmax over one key is 1); ``n_memory > 1`` gives the attention something to choose between.

    Table 5: 2 layers, embed 128, 16 heads, dropout 0.1, ReLU.
    """

    def __init__(self, config: PlanCoderConfig):
        super().__init__()
        c = config
        e = c.decoder_embed
        self.query_mode: DecoderQueries = c.decoder_queries
        self.obs_dim, self.plan_dim, self.n_subgoals = c.obs_dim, c.plan_dim, c.n_subgoals
        self.embed_dim, self.n_memory = e, c.n_memory
        self.embed_target_rtg = nn.Linear(1, e)
        self.embed_prev = nn.Linear(1 + c.obs_dim, e)
        self.start = nn.Parameter(torch.zeros(e))
        self.pos = nn.Parameter(torch.zeros(c.n_subgoals, e))
        self.z_to_memory = nn.Linear(c.plan_dim, c.n_memory * e)
        self.drop = nn.Dropout(c.plan_dropout)
        self.blocks = nn.ModuleList(DecoderBlock(c) for _ in range(c.decoder_layers))
        self.ln_f = nn.LayerNorm(e)
        self.head = nn.Linear(e, c.obs_dim)
        self.register_buffer(
            "causal",
            torch.tril(torch.ones(c.n_subgoals, c.n_subgoals, dtype=torch.bool)),
            persistent=False,
        )
        self.apply(_init_weights)
        nn.init.normal_(self.start, std=0.02)
        nn.init.normal_(self.pos, std=0.02)

    def forward(
        self, z: torch.Tensor, subgoal_rtg: torch.Tensor, subgoal_states: torch.Tensor
    ) -> torch.Tensor:
        """z (B, plan_dim), subgoal_rtg (B, n), subgoal_states (B, n, obs_dim) -> (B, n, obs_dim).

        ``subgoal_states`` is read only by the ``"teacher"`` queries (may be None for ``"rtg"``);
        ``subgoal_states[:, n-1]`` is never used (no query comes after the last subgoal).
        """
        b, n = subgoal_rtg.shape
        rtg = subgoal_rtg.unsqueeze(-1)
        x = self.embed_target_rtg(rtg) + self.pos[:n]
        if self.query_mode == "teacher":
            prev = self.embed_prev(torch.cat([rtg, subgoal_states], dim=-1))[:, : n - 1]
            start = self.start.expand(b, 1, self.embed_dim)
            x = x + torch.cat([start, prev], dim=1)
        x = self.drop(x)
        memory = self.z_to_memory(z).view(b, self.n_memory, self.embed_dim)
        causal = self.causal[:n, :n]
        for block in self.blocks:
            x = block(x, memory, causal)
        return self.head(self.ln_f(x))

    def decode_autoregressive(self, z: torch.Tensor, subgoal_rtg: torch.Tensor) -> torch.Tensor:
        """Decode the plan from z (and the subgoal RTGs) alone, without ground-truth subgoals: with
        ``"teacher"`` queries S^{g_i} is predicted from the decoder's own earlier predictions (for
        plan visualisation). -> (B, n, obs_dim).

        n teacher-forced passes; pass i fills slot i. Because query i only reads slots < i, the
        not-yet-filled (zero) slots never matter. n is static, so this unrolls under export.
        """
        b, n = subgoal_rtg.shape
        states = z.new_zeros(b, n, self.obs_dim)
        if self.query_mode == "rtg":  # no query reads a subgoal state: one pass is the whole plan
            return self.forward(z, subgoal_rtg, states)
        for i in range(n):
            pred = self.forward(z, subgoal_rtg, states)
            states = torch.cat([states[:, :i], pred[:, i : i + 1], states[:, i + 1 :]], dim=1)
        return states


# -- contrastive regularizer -------------------------------------------------------------------


def contrastive_plan_loss(
    z_t: torch.Tensor, z_next: torch.Tensor, traj_ids: torch.Tensor, temperature: float
) -> torch.Tensor:
    """InfoNCE over trajectories (the exact form of the paper's garbled Eq. 3).

    For a batch of B samples, anchor k has plan z_t[k] (step t of trajectory traj_ids[k]) and
    positive z_next[k] (the plan at step t+1 of the same trajectory). Negatives are z_next[m] for
    every m with traj_ids[m] != traj_ids[k]; samples of the same trajectory (other steps) are
    neither positives nor negatives. With s(a, b) = cos(a, b) / τ:

        N_k    = {m : traj_ids[m] != traj_ids[k]}
        ℓ_k    = -log( exp(s(z_t[k], z_next[k]))
                       / (exp(s(z_t[k], z_next[k])) + Σ_{m∈N_k} exp(s(z_t[k], z_next[m]))) )
        L_Reg  = mean of ℓ_k over the anchors with N_k non-empty   (0 if there are none)

    Differences from the printed Eq. 3: the temperature divides the similarity (it is printed as a
    factor of the denominator) and the positive is part of the denominator (standard InfoNCE, as
    in Algorithm 3's ``positive / (positive + negative_sum)``). Anchors without negatives (the
    whole batch from one trajectory) are masked out; the result is finite, never NaN.
    """
    a = F.normalize(z_t, dim=-1, eps=1e-8)
    p = F.normalize(z_next, dim=-1, eps=1e-8)
    logits = (a @ p.T) / temperature  # (B, B); row k: anchor k against every z_next[m]
    other = traj_ids.unsqueeze(0) != traj_ids.unsqueeze(1)  # other[k, m]: m is a negative of k
    eye = torch.eye(logits.shape[0], dtype=torch.bool, device=logits.device)
    # The diagonal (the positive) is always kept, so no row is all -inf.
    logits = logits.masked_fill(~(other | eye), float("-inf"))
    per_anchor = torch.logsumexp(logits, dim=1) - logits.diagonal()  # = -log softmax(positive)
    has_neg = other.any(dim=1).to(per_anchor.dtype)
    return (per_anchor * has_neg).sum() / has_neg.sum().clamp_min(1.0)


# -- the whole module ----------------------------------------------------------------------------


class PlanCoder(nn.Module):
    """Encoder + decoder trained jointly with L_PC = L_Pre + η·L_Reg (Eq. 4).

    L_Pre: MSE between predicted and true normalized subgoal states (mean over B, n, obs_dim).
    L_Reg: :func:`contrastive_plan_loss` between z(S_t, R̂_t) and z(S_{t+1}, R̂_{t+1}). For an
    episode's last step the caller passes the step itself as "next". ``contrastive_weight=0`` switches the
    regularizer off (ablation); it is then still reported, computed without gradient.
    The paper gives no η; 0.1 is our default (L_Reg ~ log B is larger than L_Pre at start).
    """

    def __init__(self, config: PlanCoderConfig):
        super().__init__()
        self.config = config
        self.eta, self.temperature = config.contrastive_weight, config.temperature
        self.encoder = PlanEncoder(config)
        self.decoder = PlanDecoder(config)

    def encode(self, states_norm: torch.Tensor, rtg_scaled: torch.Tensor) -> torch.Tensor:
        return self.encoder(states_norm, rtg_scaled)

    def loss(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """batch: states_norm (B, obs_dim), rtg_scaled (B, 1), subgoal_rtg_scaled (B, n),
        subgoal_states_norm (B, n, obs_dim), next_states_norm (B, obs_dim),
        next_rtg_scaled (B, 1), traj_ids (B,) -> {"loss", "l_pre", "l_reg"}."""
        z = self.encoder(batch["states_norm"], batch["rtg_scaled"])
        pred = self.decoder(z, batch["subgoal_rtg_scaled"], batch["subgoal_states_norm"])
        l_pre = F.mse_loss(pred, batch["subgoal_states_norm"])
        with torch.set_grad_enabled(self.eta > 0 and torch.is_grad_enabled()):
            z_next = self.encoder(batch["next_states_norm"], batch["next_rtg_scaled"])
            l_reg = contrastive_plan_loss(z, z_next, batch["traj_ids"], self.temperature)
        loss = l_pre + self.eta * l_reg if self.eta > 0 else l_pre
        return {"loss": loss, "l_pre": l_pre.detach(), "l_reg": l_reg.detach()}

    def configure_optimizers(
        self, weight_decay: float, lr: float, betas: tuple[float, float] = (0.9, 0.999)
    ) -> torch.optim.AdamW:
        return _adamw(self, weight_decay, lr, betas)


@torch.no_grad()
def subgoal_decode_errors(coder: PlanCoder, batch: dict[str, torch.Tensor], seed: int = 0) -> dict[str, list[float]]:
    """Per-subgoal MSE (normalized states) of the decoder with the real z and with z shuffled
    across the batch, teacher-forced (the training loss) and decoded from z alone.

    The gap between real and shuffled z at subgoal i says how much of subgoal i z carries: a
    decoder whose later subgoals come out as well with a shuffled z is not reading them from z.
    """
    coder.eval()
    z = coder.encoder(batch["states_norm"], batch["rtg_scaled"])
    perm = torch.randperm(z.shape[0], generator=torch.Generator().manual_seed(seed)).to(z.device)
    truth, rtg = batch["subgoal_states_norm"], batch["subgoal_rtg_scaled"]
    out: dict[str, list[float]] = {}
    for name, zz in (("real", z), ("shuffled", z[perm])):
        tf = coder.decoder(zz, rtg, truth)
        ar = coder.decoder.decode_autoregressive(zz, rtg)
        out[f"teacher_forced_{name}"] = ((tf - truth) ** 2).mean(dim=(0, 2)).tolist()
        out[f"from_z_{name}"] = ((ar - truth) ** 2).mean(dim=(0, 2)).tolist()
    return out
