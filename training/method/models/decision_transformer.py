"""The DT-Pro policy: a Decision Transformer that conditions each action on a latent plan z_t.

One file, plain PyTorch, in the spirit of nanoGPT's ``model.py``. Paper: §4.3, Algorithm 4,
Table 4 (4 layers, embed 128, 4 heads, dropout 0.1, ReLU, context K = 20).

Token layout (``plan_token_mode``), per environment step t, in this order:

- ``"fused"`` (DT-Pro default):  (R̂_t, S_t + z_t, a_t) -> 3 tokens/step, a_t read at the S_t token;
  z_t's embedding is *added* to the state embedding, so the sequence is as long as plain DT's.
- ``"before_state"`` (ablation): (R̂_t, z_t, S_t, a_t)  -> 4 tokens/step, a_t read at the S_t token.
- ``"separate"`` (ablation, this project's first layout): (R̂_t, S_t, z_t, a_t) -> 4 tokens/step, a_t
  read at the z_t token. Measured worse (docs/training.md): the token the action is read from
  holds no state of its own.
- ``"off"`` (plain DT):          (R̂_t, S_t, a_t)       -> 3 tokens/step, a_t read at the S_t token.

z_t is embedded by ``plan_embed``: ``"mlp"`` (Linear-ReLU-Linear, paper D.1's "additional MLP to
encode the plan") or ``"linear"``. z is expected *standardized* (dataset mean 0, std 1 per
dimension, dtpro_core.features.PlanStandardizer): the raw encoder output is ~0.01 in scale.

"off" is literally this module without ``embed_plan``: every other parameter, the blocks, the heads
and the masking are shared code, so the DT baseline cannot differ by accident. With the same seed
the shared parameters are even initialised identically (``embed_plan`` is created after them).

Each token gets the same learned timestep embedding as its step (DT style; there is no separate
positional embedding), then LayerNorm + dropout, then pre-LN GPT blocks with causal self-attention
over the interleaved sequence. Since a_t's token comes after the token a_t is read from, the action
at step t sees R̂_≤t, S_≤t, z_≤t and a_<t only.

Masking: a boolean ``allowed`` (B, 1, L, L) = causal & key-is-real, OR-ed with the diagonal so that
every row (also a padding query's row) has at least one allowed key and softmax never sees an
all -inf row (no NaN). Padded steps' raw inputs are replaced by zeros before embedding, so arbitrary
garbage (even NaN/inf) in padding cannot leak into real positions through 0 * inf.

Attention: ``attn_impl="matmul"`` (default) or ``"sdpa"``, same weights, same outputs (to 1e-5).
benchmarks/bench_attention.py on the 2-core dev CPU: in fp32 SDPA is 5-10% faster than matmul;
the fastest training step is matmul under bf16 autocast (~0.64x the fp32 matmul step, loss curve
within 2e-4 relative over 100 steps); torch.compile was slower than eager there.

Export notes (ONNX, opset 17+, dynamic batch): no data-dependent Python control flow in
``forward``; every branch is on constructor flags or static shapes. Timesteps are clamped to
[0, max_timestep - 1] so an out-of-range step cannot make the ONNX Gather fail at serving time.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn as nn

from training.config_choices import (
    ACTIVATIONS,
    ATTN_IMPLS,
    DEFAULT_ATTN_IMPL,
    PLAN_EMBEDS,
    PLAN_TOKEN_MODES,
    Activation,
    AttnImpl,
    PlanEmbed,
    PlanTokenMode,
)
from training.method.models.attention import attend, merge_heads, split_heads
from training.method.models.config_copy import FromTrainConfig

# Per layout: the token names of one step, in order, and the one whose output predicts a_t.
TOKEN_LAYOUTS: dict[str, tuple[tuple[str, ...], str]] = {
    "fused": (("rtg", "state+plan", "action"), "state+plan"),
    "before_state": (("rtg", "plan", "state", "action"), "state"),
    "separate": (("rtg", "state", "plan", "action"), "plan"),
    "off": (("rtg", "state", "action"), "state"),
}


@dataclass(frozen=True)
class BlockConfig:
    """What one pre-LN :class:`Block` is made of. nanoGPT hands its ``GPTConfig`` to ``Block``; here two
    models share the block (the policy and the return critic, training/method/models/return_critic.py) and
    name their widths differently, so each makes one of these (:meth:`PolicyConfig.block`)."""

    embed_dim: int
    n_heads: int
    attn_dropout: float  # on the attention weights
    resid_dropout: float  # on each branch's (attention, MLP) output before the residual add
    activation: Activation = "relu"
    attn_impl: AttnImpl = DEFAULT_ATTN_IMPL


@dataclass(frozen=True)
class PolicyConfig(FromTrainConfig):
    """Everything that shapes a :class:`DecisionTransformer` (nanoGPT's ``GPTConfig``); defaults are
    the paper's Table 4. Field names are TrainConfig's, so a run's is a plain copy
    (:meth:`~training.method.models.config_copy.FromTrainConfig.from_train_config`)."""

    obs_dim: int
    act_dim: int
    plan_dim: int | None = None  # z width; ignored (None) when plan_token_mode is "off"
    context_length: int = 20  # K, steps in the window
    max_timestep: int = 1000  # size of the timestep embedding
    embed_dim: int = 128
    n_layers: int = 4
    n_heads: int = 4
    dropout: float = 0.1  # embedding dropout; also attention-weight and residual dropout unless set below
    attn_dropout: float = -1.0  # -1: same as ``dropout``
    resid_dropout: float = -1.0  # -1: same as the attention-weight rate (see :meth:`block`)
    activation: Activation = "relu"
    plan_token_mode: PlanTokenMode = "fused"
    plan_embed: PlanEmbed = "mlp"
    attn_impl: AttnImpl = DEFAULT_ATTN_IMPL

    def __post_init__(self) -> None:
        for name, allowed in (("plan_token_mode", PLAN_TOKEN_MODES), ("plan_embed", PLAN_EMBEDS),
                              ("activation", ACTIVATIONS), ("attn_impl", ATTN_IMPLS)):
            if getattr(self, name) not in allowed:
                raise ValueError(f"{name} must be one of {allowed}, got {getattr(self, name)!r}")
        if self.plan_token_mode != "off" and not self.plan_dim:
            raise ValueError(f"plan_token_mode={self.plan_token_mode!r} needs a positive plan_dim")
        if self.embed_dim % self.n_heads:
            raise ValueError(f"n_heads={self.n_heads} must divide embed_dim={self.embed_dim}")
        for name in ("attn_dropout", "resid_dropout"):
            if not (0.0 <= getattr(self, name) < 1.0 or getattr(self, name) == -1.0):
                raise ValueError(f"{name} must be in [0, 1) or -1, got {getattr(self, name)!r}")

    def block(self) -> BlockConfig:
        """The blocks' part, with the -1 rates resolved. A -1 ``resid_dropout`` takes the *attention*
        rate, which is ``dropout`` unless ``attn_dropout`` alone is set; resolving it to ``dropout``
        instead would change what such a config trains (none is recorded in the ledger)."""
        attn = self.dropout if self.attn_dropout < 0 else self.attn_dropout
        resid = attn if self.resid_dropout < 0 else self.resid_dropout
        return BlockConfig(self.embed_dim, self.n_heads, attn, resid, self.activation, self.attn_impl)


class CausalSelfAttention(nn.Module):
    """Multi-head self-attention with an explicit boolean mask (True = may attend).

    Two interchangeable paths over the *same* parameters (``attention.attend``): ``"matmul"``
    (softmax(QKᵀ/√d + mask) V, written out) and ``"sdpa"`` (``F.scaled_dot_product_attention``).
    The implementation is an attribute, so one set of weights can be benchmarked or exported either
    way.
    """

    def __init__(self, config: BlockConfig):
        super().__init__()
        c = config
        assert c.embed_dim % c.n_heads == 0, "n_heads must divide embed_dim"
        self.n_heads = c.n_heads
        self.qkv = nn.Linear(c.embed_dim, 3 * c.embed_dim)
        self.proj = nn.Linear(c.embed_dim, c.embed_dim)
        self.attn_dropout = nn.Dropout(c.attn_dropout)
        self.resid_dropout = nn.Dropout(c.resid_dropout)
        self.attn_impl: AttnImpl = c.attn_impl

    def forward(
        self, x: torch.Tensor, allowed: torch.Tensor, queries: slice | None = None
    ) -> torch.Tensor:
        """x (B, L, E), allowed (B, 1, L, L) bool -> (B, Lq, E).

        ``queries`` (a static Python slice, fine under export) computes only those query
        positions: ``slice(i, i + 1)`` for one position, whose keys/values are then just positions
        0..i by causality; a strided slice (every step's read token) keeps all keys/values.
        """
        q, k, v = self.qkv(x).split(x.size(-1), dim=-1)
        if queries is not None:
            q = q[:, queries]
            if queries.step in (None, 1) and queries.stop is not None:
                k, v = k[:, : queries.stop], v[:, : queries.stop]
            allowed = allowed[:, :, queries, : k.shape[1]]
        q, k, v = (split_heads(t, self.n_heads) for t in (q, k, v))
        y = attend(q, k, v, allowed, self.attn_impl, self.attn_dropout)
        return self.resid_dropout(self.proj(merge_heads(y)))


class MLP(nn.Module):
    def __init__(self, config: BlockConfig):
        super().__init__()
        e = config.embed_dim
        self.fc = nn.Linear(e, 4 * e)
        self.act = {"relu": nn.ReLU(), "gelu": nn.GELU()}[config.activation]
        self.proj = nn.Linear(4 * e, e)
        self.dropout = nn.Dropout(config.resid_dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.dropout(self.proj(self.act(self.fc(x))))


class Block(nn.Module):
    """Pre-LN transformer block (GPT-2 / nanoGPT)."""

    def __init__(self, config: BlockConfig):
        super().__init__()
        self.ln_1 = nn.LayerNorm(config.embed_dim)
        self.attn = CausalSelfAttention(config)
        self.ln_2 = nn.LayerNorm(config.embed_dim)
        self.mlp = MLP(config)

    def forward(
        self, x: torch.Tensor, allowed: torch.Tensor, queries: slice | None = None
    ) -> torch.Tensor:
        # With ``queries`` only those positions are carried through the residual stream; their
        # keys/values still come from the (layer-normed) full prefix.
        resid = x if queries is None else x[:, queries]
        x = resid + self.attn(self.ln_1(x), allowed, queries)
        return x + self.mlp(self.ln_2(x))


def masked_action_mse(pred: torch.Tensor, actions: torch.Tensor, attention_mask: torch.Tensor | None) -> torch.Tensor:
    """The policy loss (Eq. 5): squared action error averaged over the real (unpadded) steps of the
    windows; shared with the peer DT (training/method/models/peer_dt.py) so the two optimise the same thing."""
    err = ((pred - actions) ** 2).mean(dim=-1)
    if attention_mask is None:
        return err.mean()
    w = (attention_mask > 0).to(err.dtype)
    return (err * w).sum() / w.sum().clamp_min(1.0)


class DecisionTransformer(nn.Module):
    """DT-Pro policy (``plan_token_mode`` fused / before_state / separate) or plain DT (``"off"``).

    Inputs of :meth:`forward` (K ≤ ``context_length``; steps are left-padded to K):
      rtg (B, K, 1) scaled returns-to-go; states (B, K, obs_dim) normalized; plans (B, K, plan_dim)
      latent plans z from the frozen plan encoder (ignored / may be None when "off");
      actions (B, K, act_dim); timesteps (B, K) int64 episode steps;
      attention_mask (B, K), 1 = real step, 0 = padding (None = all real).
    Output: action_preds (B, K, act_dim). The action head is Linear + tanh, so predictions lie in
    (-1, 1): actions of all our environments are bounded to [-1, 1] (the caller rescales otherwise).
    """

    def __init__(self, config: PolicyConfig):
        super().__init__()
        c = self.config = config
        e = c.embed_dim
        self.obs_dim, self.act_dim = c.obs_dim, c.act_dim
        self.plan_dim = c.plan_dim if c.plan_token_mode != "off" else None
        self.context_length, self.max_timestep = c.context_length, c.max_timestep
        self.plan_token_mode: PlanTokenMode = c.plan_token_mode
        self.plan_embed_kind: PlanEmbed = c.plan_embed
        self.token_layout, self.action_read_token = TOKEN_LAYOUTS[c.plan_token_mode]
        self.tokens_per_step = len(self.token_layout)
        # Index (within a step) of the token whose output predicts a_t.
        self.action_read_offset = self.token_layout.index(self.action_read_token)

        self.embed_timestep = nn.Embedding(c.max_timestep, e)
        self.embed_return = nn.Linear(1, e)
        self.embed_state = nn.Linear(c.obs_dim, e)
        self.embed_action = nn.Linear(c.act_dim, e)
        self.embed_ln = nn.LayerNorm(e)
        self.drop = nn.Dropout(c.dropout)
        self.blocks = nn.ModuleList(Block(c.block()) for _ in range(c.n_layers))
        self.ln_f = nn.LayerNorm(e)
        self.action_head = nn.Linear(e, c.act_dim)

        n_tokens = c.context_length * self.tokens_per_step
        # Not persistent: derived from shapes, and the state_dict of "off" must equal that of
        # "separate" minus the plan embedding.
        ones = torch.ones(n_tokens, n_tokens, dtype=torch.bool)
        self.register_buffer("causal", torch.tril(ones), persistent=False)
        # A constant rather than torch.eye in forward: onnxruntime has no bool EyeLike kernel.
        self.register_buffer("diag", torch.eye(n_tokens, dtype=torch.bool), persistent=False)
        self.apply(self._init_weights)
        # Created (and its RNG draws taken) after everything shared, so that for a given seed DT
        # and DT-Pro start from identical shared weights.
        self.embed_plan: nn.Module | None = None
        if self.plan_dim is not None:
            if c.plan_embed == "mlp":
                self.embed_plan = nn.Sequential(nn.Linear(self.plan_dim, e), nn.ReLU(), nn.Linear(e, e))
            else:
                self.embed_plan = nn.Linear(self.plan_dim, e)
            self.embed_plan.apply(self._init_weights)

    @staticmethod
    def _init_weights(module: nn.Module) -> None:
        # GPT-2 / minGPT init, as used by the original DT code.
        if isinstance(module, (nn.Linear, nn.Embedding)):
            nn.init.normal_(module.weight, mean=0.0, std=0.02)
            if isinstance(module, nn.Linear) and module.bias is not None:
                nn.init.zeros_(module.bias)
        elif isinstance(module, nn.LayerNorm):
            nn.init.ones_(module.weight)
            nn.init.zeros_(module.bias)

    def set_attn_impl(self, attn_impl: AttnImpl) -> None:
        """Switch every block between the plain-matmul and the SDPA attention path."""
        if attn_impl not in ATTN_IMPLS:
            raise ValueError(f"attn_impl must be one of {ATTN_IMPLS}, got {attn_impl!r}")
        for block in self.blocks:
            block.attn.attn_impl = attn_impl

    # -- the shared trunk -------------------------------------------------------------------

    def _embed(
        self,
        rtg: torch.Tensor,
        states: torch.Tensor,
        plans: torch.Tensor | None,
        actions: torch.Tensor,
        timesteps: torch.Tensor,
        attention_mask: torch.Tensor | None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Token sequence (B, K*T, E) and attention mask ``allowed`` (B, 1, K*T, K*T)."""
        b, k = states.shape[0], states.shape[1]
        t_per = self.tokens_per_step
        if k > self.context_length:  # a static shape check, fine under export
            raise ValueError(f"window of {k} steps > context_length={self.context_length}")
        if attention_mask is None:
            real = torch.ones(b, k, dtype=torch.bool, device=states.device)
        else:
            real = attention_mask > 0
        r3 = real.unsqueeze(-1)

        # Zero the padding's raw values: garbage there must not produce inf/NaN that would
        # survive a zero attention weight (0 * inf = NaN).
        def clean(x: torch.Tensor) -> torch.Tensor:
            return torch.where(r3, x, torch.zeros_like(x))

        t = torch.where(real, timesteps, torch.zeros_like(timesteps))
        time = self.embed_timestep(t.clamp(0, self.max_timestep - 1))
        tok_r = self.embed_return(clean(rtg)) + time
        tok_s = self.embed_state(clean(states)) + time
        tok_a = self.embed_action(clean(actions)) + time
        if self.embed_plan is not None:
            assert plans is not None, f"plan_token_mode={self.plan_token_mode!r} needs plans"
            tok_z = self.embed_plan(clean(plans))
            if self.plan_token_mode == "separate":
                tokens = (tok_r, tok_s, tok_z + time, tok_a)
            elif self.plan_token_mode == "before_state":
                tokens = (tok_r, tok_z + time, tok_s, tok_a)
            else:  # fused: z rides on the state token
                tokens = (tok_r, tok_s + tok_z, tok_a)
        else:
            tokens = (tok_r, tok_s, tok_a)
        # (B, K, T, E) -> (B, K*T, E): step-major interleaving, e.g. r_0 s_0 a_0 r_1 ...
        x = torch.stack(tokens, dim=2).reshape(b, k * t_per, -1)
        x = self.drop(self.embed_ln(x))

        n = k * t_per
        key_real = r3.expand(b, k, t_per).reshape(b, 1, n)
        allowed = self.causal[:n, :n] & (key_real | self.diag[:n, :n])  # (B, n, n)
        return x, allowed.unsqueeze(1)

    def _actions_at(
        self,
        queries: slice,
        rtg: torch.Tensor,
        states: torch.Tensor,
        plans: torch.Tensor | None,
        actions: torch.Tensor,
        timesteps: torch.Tensor,
        attention_mask: torch.Tensor | None,
    ) -> torch.Tensor:
        """The one forward path: all blocks, the last computing only the ``queries`` positions.

        The outputs at the other tokens of the final layer feed nothing, so skipping them changes
        no number and saves most of the last layer's work (benchmarks/bench_policy_throughput.py).
        -> tanh(action head) at those positions, (B, n_queries, act_dim).
        """
        x, allowed = self._embed(rtg, states, plans, actions, timesteps, attention_mask)
        for block in self.blocks[:-1]:
            x = block(x, allowed)
        x = self.blocks[-1](x, allowed, queries=queries)
        return torch.tanh(self.action_head(self.ln_f(x)))

    def forward(
        self,
        rtg: torch.Tensor,
        states: torch.Tensor,
        plans: torch.Tensor | None,
        actions: torch.Tensor,
        timesteps: torch.Tensor,
        attention_mask: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """-> action_preds (B, K, act_dim), read at each step's read token (z token in
        "separate", S token otherwise); see the class docstring for shapes."""
        every_step = slice(self.action_read_offset, None, self.tokens_per_step)
        return self._actions_at(every_step, rtg, states, plans, actions, timesteps, attention_mask)

    @torch.no_grad()
    def predict_last_action(
        self,
        rtg: torch.Tensor,
        states: torch.Tensor,
        plans: torch.Tensor | None,
        actions: torch.Tensor,
        timesteps: torch.Tensor,
        attention_mask: torch.Tensor | None = None,
        skip_final_layer: bool = True,
    ) -> torch.Tensor:
        """Action for the window's last step -> (B, act_dim). a_{K-1} itself may be anything.

        With ``skip_final_layer`` the last block computes only the one position that is read (the
        last step's read token), whose keys/values are the prefix up to it. Outputs equal
        ``forward(...)[:, -1]`` up to float rounding.
        """
        if not skip_final_layer:
            return self.forward(rtg, states, plans, actions, timesteps, attention_mask)[:, -1]
        read = (states.shape[1] - 1) * self.tokens_per_step + self.action_read_offset
        return self._actions_at(
            slice(read, read + 1), rtg, states, plans, actions, timesteps, attention_mask
        )[:, 0]

    # -- training helpers ---------------------------------------------------------------------

    def loss(
        self,
        rtg: torch.Tensor,
        states: torch.Tensor,
        plans: torch.Tensor | None,
        actions: torch.Tensor,
        timesteps: torch.Tensor,
        attention_mask: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Eq. 5: mean squared action error over real (unpadded) steps."""
        return masked_action_mse(self.forward(rtg, states, plans, actions, timesteps, attention_mask), actions, attention_mask)

    def configure_optimizers(
        self, weight_decay: float, lr: float, betas: tuple[float, float] = (0.9, 0.999)
    ) -> torch.optim.AdamW:
        """AdamW with decay on Linear weights only (not biases, LayerNorm or embeddings)."""
        decay, no_decay = [], []
        for module in self.modules():
            for name, p in module.named_parameters(recurse=False):
                if isinstance(module, nn.Linear) and name == "weight":
                    decay.append(p)
                else:
                    no_decay.append(p)
        groups = [
            {"params": decay, "weight_decay": weight_decay},
            {"params": no_decay, "weight_decay": 0.0},
        ]
        return torch.optim.AdamW(groups, lr=lr, betas=betas)


class LastActionPolicy(nn.Module):
    """Export wrapper: ``forward`` = ``predict_last_action`` (what ``policy.onnx`` serves).

    Always takes ``plans`` so that every mode has the same input signature; "off" ignores it.
    """

    def __init__(self, model: DecisionTransformer, skip_final_layer: bool = True):
        super().__init__()
        self.model = model
        self.skip_final_layer = skip_final_layer
        # Mirror the model's mode: torch.onnx.export restores the *wrapper's* mode recursively
        # afterwards, which would otherwise flip an eval-mode model back into training mode.
        self.train(model.training)

    def forward(
        self,
        rtg: torch.Tensor,
        states: torch.Tensor,
        plans: torch.Tensor,
        actions: torch.Tensor,
        timesteps: torch.Tensor,
        attention_mask: torch.Tensor,
    ) -> torch.Tensor:
        return self.model.predict_last_action(
            rtg, states, plans, actions, timesteps, attention_mask, self.skip_final_layer
        )
