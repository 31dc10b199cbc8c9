"""The attention core shared by the policy (decision_transformer.py) and the plan decoder.

Each model keeps its own projections (the policy's fused ``qkv``, the decoder's ``q`` + ``kv`` for
cross-attention), so checkpoints are unchanged; what they share is the part that must behave
identically everywhere: splitting heads, the mask convention (bool, True = may attend) and the
switch between written-out matmul attention and ``F.scaled_dot_product_attention``.
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

from training.config_choices import ATTN_IMPLS, AttnImpl


def split_heads(x: torch.Tensor, n_heads: int) -> torch.Tensor:
    """(B, n, E) -> (B, H, n, E/H)."""
    b, n, e = x.shape
    return x.view(b, n, n_heads, e // n_heads).transpose(1, 2)


def merge_heads(y: torch.Tensor) -> torch.Tensor:
    """(B, H, n, hd) -> (B, n, H*hd)."""
    b, h, n, hd = y.shape
    return y.transpose(1, 2).reshape(b, n, h * hd)


def attend(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    allowed: torch.Tensor | None,
    attn_impl: AttnImpl,
    attn_dropout: nn.Dropout,
) -> torch.Tensor:
    """softmax(QKᵀ/√d, masked) V over heads: q (B, H, nq, hd), k/v (B, H, nk, hd) -> (B, H, nq, hd).

    ``allowed`` is a bool mask broadcastable to (B, H, nq, nk), True = may attend, or None.
    ``attn_dropout`` is the module's own dropout on the attention weights: its ``p`` and its
    train/eval mode drive both paths, so ``model.eval()`` turns it off for SDPA too.
    """
    if attn_impl == "sdpa":
        p = attn_dropout.p if attn_dropout.training else 0.0
        return F.scaled_dot_product_attention(q, k, v, attn_mask=allowed, dropout_p=p)
    if attn_impl != "matmul":
        raise ValueError(f"attn_impl must be one of {ATTN_IMPLS}, got {attn_impl!r}")
    att = (q @ k.transpose(-2, -1)) * (1.0 / math.sqrt(q.shape[-1]))
    if allowed is not None:
        # -inf is safe: every caller allows the diagonal (or has no mask), so no row is all -inf.
        att = att.masked_fill(~allowed, float("-inf"))
    return attn_dropout(torch.softmax(att, dim=-1)) @ v
