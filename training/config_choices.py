"""The names of the models' switches, defined once: the run config (training/config.py) validates
against these types and the models (decision_transformer.py, plan_coder.py, attention.py) use them.

Torch-free on purpose: training/config.py imports it, and the config is read where torch is not
installed (``dtpro sweep`` on a driver, ``--print-config``).
"""

from __future__ import annotations

from typing import Literal, get_args

AttnImpl = Literal["matmul", "sdpa"]
# One default for every model and the run config: every recorded run trained with "matmul" (the
# config's default), and it is the faster path under bf16 (benchmarks/bench_attention.py).
DEFAULT_ATTN_IMPL: AttnImpl = "matmul"

# DT-Pro's token layouts (the run config's ``plan_token_mode``); the policy adds "off" (plain DT).
PlanTokenLayout = Literal["fused", "before_state", "separate"]
PlanTokenMode = Literal["fused", "before_state", "separate", "off"]
PlanEmbed = Literal["mlp", "linear"]
DecoderQueries = Literal["rtg", "teacher"]
Activation = Literal["relu", "gelu"]

ATTN_IMPLS: tuple[str, ...] = get_args(AttnImpl)
PLAN_TOKEN_MODES: tuple[str, ...] = get_args(PlanTokenMode)
PLAN_EMBEDS: tuple[str, ...] = get_args(PlanEmbed)
DECODER_QUERIES: tuple[str, ...] = get_args(DecoderQueries)
ACTIVATIONS: tuple[str, ...] = get_args(Activation)
