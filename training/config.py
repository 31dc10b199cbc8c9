"""Every hyper-parameter of a run in one typed config (CORL style), saved beside each checkpoint.

Defaults are the paper's (Tables 4–5); per-dataset overrides live as small JSON files in
``training/configs/<dataset-id>.json`` and a preset (``--preset cpu``) scales the step budgets so a
meaningful run fits this project's 2-core machines. Precedence, lowest to highest:
defaults < dataset file < preset < ``--config FILE`` < ``--set key=value`` flags.

:class:`TrainConfig` is a strict pydantic dataclass: each field's type, choices and bounds are its
annotation, and pydantic checks them when a config is made (from defaults, a file, a ledger row or
``dataclasses.replace``). Strict: no "3" for an int, no true for a number. ``--set`` strings are the
one place text becomes values, by pydantic's string parsing against the same annotation.
"""

from __future__ import annotations

import dataclasses
import functools
import json
from collections.abc import Callable
from dataclasses import field
from pathlib import Path
from typing import Annotated, Any, Literal, get_origin

from pydantic import AfterValidator, ConfigDict, Field, TypeAdapter, ValidationError, model_validator
from pydantic.dataclasses import dataclass

from dtpro_core.manifest import PlanQuery
from dtpro_core.observation import check_keys
from training.config_choices import (
    DEFAULT_ATTN_IMPL,
    AttnImpl,
    DecoderQueries,
    PlanEmbed,
    PlanTokenLayout,
)
from training.config_hash import (
    NOT_HASHED,  # noqa: F401 (re-exported: training/lab/sweep.py reads it from here)
    config_hash,
    critic_numerics_matter,
    with_legacy_defaults,
)
from training.errors import ConfigError, RunNotFoundError  # noqa: F401 (re-exported: callers import both from here)

CONFIG_DIR = Path(__file__).parent / "configs"

# The run-level choice fields (the model's own choices are training/config_choices.py's).
Method = Literal["dtpro", "dt", "dt-transformers"]  # the last: transformers' DT (training/method/models/peer_dt.py)
SubgoalMethod = Literal["rtg", "random", "fixed"]
RtgSource = Literal["dataset", "critic", "uniform"]
RtgTokens = Literal["data", "critic"]
CriticNumerics = Literal["run", "bf16"]
Bf16Setting = bool | Literal["auto"]


def _rate_or_same(value: float) -> float:
    if not (0.0 <= value < 1.0 or value == -1.0):
        raise ValueError("must be in [0, 1), or -1 (= dropout)")
    return value


def _obs_keys(value: list[str]) -> list[str]:
    check_keys(value, "obs_keys")  # the keys become part of the evaluation env's id: env[key,...]
    return value


# Bounds, named once: a field's annotation says what it allows, and pydantic's message says it back.
Positive = Annotated[int, Field(ge=1)]
ObsKeys = Annotated[list[str], AfterValidator(_obs_keys)]
Rate = Annotated[float, Field(ge=0.0, lt=1.0)]  # a probability that must leave something: [0, 1)
RateOrSame = Annotated[float, AfterValidator(_rate_or_same)]


@dataclass(config=ConfigDict(strict=True, extra="forbid"))
class TrainConfig:
    # ---- run
    dataset: str = "maze2d-umaze-dense"  # dataset id (in data_dir) or a path to a .hdf5 / Minari folder
    data_dir: str = "datasets"  # where dataset ids are looked up (env DTPRO_DATA_DIR)
    env: str | None = None  # evaluation env id (dtpro_core.envs.registry); None = from the data (training/data/env_resolution.py)
    # keys of a Minari dict observation concatenated, in this order, into the flat observation (``--obs-keys
    # observation,desired_goal``: PointMaze/AntMaze's goal); None = its "observation" key alone, the goal left out
    obs_keys: ObsKeys | None = None
    method: Method = "dtpro"  # "dtpro" (plan token) or "dt" (the same policy with the plan token off);
    #                           "dt-transformers": the peer DT of the transformers library, same sizes and loop
    seed: int = 0  # seeds torch, numpy sampling and evaluation resets
    stage1_seed: int = -1  # seed of plan search + plan coding alone; -1 = `seed` (a study of which stage
    #                        decides a seed's score: stage 1 of one seed under stage 2 of another)
    run_dir: str = ""  # empty: runs/<dataset>/<method>-s<seed>
    num_threads: int = 0  # torch intra-op threads; 0 = torch's default (all cores)
    device: str = "auto"  # "auto" (CUDA when torch sees a GPU, else CPU), "cpu", "cuda", "cuda:N"; not in the
    #                      hash (where a run ran, not what it learned); the ledger row records it

    # ---- returns and normalisation
    rtg_scale: Annotated[float, Field(gt=0.0)] = 1000.0  # R̂ is divided by this before it enters a network (DT: 1000 for MuJoCo)
    max_timestep: int = 1000  # size of the timestep embedding; timesteps are clamped below it

    # ---- plan search (stage 0)
    subgoal_method: SubgoalMethod = "rtg"  # "rtg" (Alg. 1 RTG decay), "random" or "fixed" (ablations §5.3.1)
    n_subgoals: Positive = 5  # n in Alg. 1; the paper uses 5–10
    fixed_interval: int = 0  # steps between subgoals for "fixed"; 0 = spread over the rest of the episode
    subgoal_noise_share: Annotated[float, Field(ge=0.0, le=1.0)] = 0.0  # robustness study (App. D.3): share of subgoal labels given noise
    subgoal_noise_std: Annotated[float, Field(ge=0.0)] = 1.0  # that noise's std in dataset state stds (training/method/subgoal_noise.py)

    # ---- sparse rewards (paper §4.4; docs/design.md, "Sparse and delayed rewards"): which returns-to-go plan search runs on
    rtg_source: RtgSource = "dataset"  # "dataset" (the data's own), "critic" (a return-predicting DT relabels
    #                               them: delayed/sparse rewards) or "uniform" (G spread evenly; ablation)
    # which returns-to-go the policy's RTG tokens and the plan encoder's input are: "data" the dataset's own
    # (with delayed rewards a constant G until the last step; no critic at run time), or "critic" the
    # critic's R̃ (Alg. 2 in full, rtg_source "critic" only), and at run time R̂_t = target − Σ_{i<t} r̂_i
    # with r̂ the critic's causal share of each step (docs/decisions.md, "Algorithm 2 in full")
    rtg_tokens: RtgTokens = "data"
    critic_steps: int = 2_000  # optimiser steps of the return-decomposition critic
    critic_batch_episodes: int = 16  # whole episodes per critic step
    critic_embed: int = 64  # critic width (2 layers, 4 heads, K = context_length)
    critic_layers: int = 2
    critic_lr: float = 3e-4
    # the critic's numerics: "run" = the run's resolved bf16 (fp32 when bf16 is off), "bf16" = bf16
    # autocast whatever bf16 says (the behaviour before this key, kept for old rows: on a CPU without
    # native bf16 it made a critic step 6.9x an fp32 one, and an "fp32" row's critic was bf16)
    critic_numerics: CriticNumerics = "run"

    # ---- plan coding (stage 1)
    plan_dim: Positive = 16  # z dimension: 16 for MuJoCo, 4 for Maze2d (App. C.4)
    encoder_hidden: int = 128  # plan-encoder MLP width
    encoder_layers: int = 2  # hidden layers of the plan-encoder MLP
    decoder_embed: int = 128  # plan-decoder width (Table 5)
    decoder_layers: int = 2  # plan-decoder Transformer layers (Table 5)
    decoder_heads: Positive = 16  # plan-decoder heads (Table 5)
    plan_dropout: float = 0.1  # dropout in encoder and decoder (Table 5)
    decoder_queries: DecoderQueries = "rtg"  # "rtg": queries from R̂^{g_i} + index, z carries the whole plan;
    #                                "teacher": the true previous subgoal in each query (ablation)
    contrastive_weight: float = 0.1  # η in L_PC = L_Pre + η·L_Reg; 0 turns the regularizer off
    temperature: float = 0.1  # τ of the InfoNCE regularizer (paper: 0.05 / 0.1 / 0.2)
    stage1_steps: int = 20_000  # optimizer steps of plan coding
    stage1_batch_size: Positive = 128  # Table 5
    stage1_lr: float = 1e-4  # Table 5
    stage1_weight_decay: float = 1e-4
    stage1_warmup_steps: int = 1_000  # linear LR warm-up

    # ---- the run-time plan query (training/method/models/plan_query.py; docs/decisions.md, "The plan query")
    plan_query: PlanQuery = "paper"  # what the encoder is asked with at run time: "paper" R̂_t = target − Σr
    #                    (§4.3), "value" V_τ(S_t, t), "min_value" min(R̂_t, V_τ(S_t, t)); training z is
    #                    always the data's own (hindsight) R_t
    value_expectile: Annotated[float, Field(gt=0.0, lt=1.0)] = 0.9  # τ of V_τ: an upper expectile of the data's RTG (IQL)
    value_steps: Positive = 3_000  # optimiser steps of the V_τ fit (after plan coding; skipped for "paper")
    value_hidden: Positive = 256  # V_τ MLP width (2 hidden layers)
    value_lr: Annotated[float, Field(gt=0.0)] = 1e-3  # Adam
    value_batch_size: Positive = 1_024

    # ---- policy (stage 2)
    context_length: Positive = 20  # K, steps in the window (Table 4)
    embed_dim: int = 128  # Table 4
    n_layers: int = 4  # Table 4
    n_heads: Positive = 4  # Table 4
    dropout: Rate = 0.1  # embedding dropout (Table 4), and attention/residual dropout unless set below
    attn_dropout: RateOrSame = -1.0  # dropout on the attention weights; -1 = `dropout`
    resid_dropout: RateOrSame = -1.0  # dropout on each block's attention and MLP output; -1 = `dropout`
    plan_token_mode: PlanTokenLayout = "fused"  # "fused" (z added to the S token, a read there; 3 tokens/step),
    #                    "before_state" ((R̂, z, S, a), read at S) or "separate" ((R̂, S, z, a), read at z)
    plan_embed: PlanEmbed = "mlp"  # how z is embedded: "mlp" (Linear-ReLU-Linear, paper D.1) or "linear"
    standardize_plans: bool = True  # z -> (z - mean)/std over the dataset before the policy sees it
    plan_drop_prob: Rate = 0.0  # stage 2: each step's z replaced by 0 (the mean) with this probability
    stage2_steps: Positive = 100_000  # optimizer steps of the policy
    batch_size: Positive = 256  # Table 4
    lr: float = 1e-4  # Table 4
    weight_decay: float = 1e-4  # Table 4
    warmup_steps: int = 10_000  # Table 4 prints 1e5, as long as the whole run; DT's own 1e4 is used
    grad_clip: float = 0.25  # Table 4
    # bf16 autocast: "auto" = on where the device computes bf16 natively (CUDA; CPUs with AVX-512-BF16
    # or AMX, where it is 0.64-0.83x the fp32 step), fp32 elsewhere (AVX2 CPUs emulate bf16 at ~6x the
    # fp32 step). Resolved to a bool when a run starts (training/device.py), and that bool is what the
    # config.json, the ledger row and the hash hold: a hash names the numerics.
    bf16: Bf16Setting = "auto"
    compile: bool = False  # torch.compile the policy's training step; off: not measured faster here
    #                        (docs/training.md, "Devices and numerics"); not in the hash
    attn_impl: AttnImpl = DEFAULT_ATTN_IMPL  # "matmul" (fastest under bf16) or "sdpa" (fastest in fp32)

    # ---- evaluation
    target_return: float = 0.0  # in reward units; 0 = the dataset's best episode return (docs/design.md, "Evaluation")
    eval_episodes: int = 20  # episodes per evaluation (run as one vectorised batch)
    eval_seed: int = 1_000  # evaluation env seeds are eval_seed + episode index, fixed across runs
    eval_every: int = 0  # policy steps between evaluations during training; 0 = only at the end
    log_every: int = 200  # steps between progress lines
    checkpoint_every: int = 2_000  # steps between resumable checkpoints

    extra: dict[str, Any] = field(default_factory=dict)  # free-form notes carried into the ledger


    @model_validator(mode="after")
    def _heads_divide_widths(self) -> TrainConfig:
        for width, heads in (("embed_dim", "n_heads"), ("decoder_embed", "decoder_heads")):
            if getattr(self, width) % getattr(self, heads):
                raise ValueError(f"{width}={getattr(self, width)} must be divisible by {heads}={getattr(self, heads)}")
        if self.plan_query != "paper" and self.method != "dtpro":
            raise ValueError(f"plan_query={self.plan_query!r} needs method='dtpro' (plain DT has no plan encoder)")
        if self.rtg_tokens == "critic" and (self.method != "dtpro" or self.rtg_source != "critic"):
            raise ValueError(f"rtg_tokens='critic' needs method='dtpro' and rtg_source='critic' (got method="
                             f"{self.method!r}, rtg_source={self.rtg_source!r}): the tokens are the critic's R̃")
        return self

    # ------------------------------------------------------------------ helpers
    def validate(self) -> None:
        """Check the config as it is now (a field may have been assigned since it was made): raise
        :class:`ConfigError` naming the first wrong field, its value and what it allows."""
        TrainConfig.from_dict(self.to_dict())

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def hash(self, include_seed: bool = True) -> str:
        """Short hash of everything that changes the trained model (not paths or logging).

        ``include_seed=False`` gives the *variant*: runs that differ only by seed share it, which
        is how the results table groups seeds.
        """
        d = self.to_dict()
        if d["bf16"] == "auto":  # resolved for this machine, as the run itself would be
            d["bf16"] = resolve_numerics(self).bf16
        return config_hash(d, include_seed)

    def critic_bf16(self, bf16: bool) -> bool:
        """Whether the critic trains under bf16 autocast, given the run's resolved ``bf16``."""
        return bf16 or self.critic_numerics == "bf16"

    def critic_bf16_differs(self, bf16: bool) -> bool:
        """Whether ``critic_numerics`` changes what this run trains: only a DT-Pro run that trains the
        critic, in fp32, with the new "run" (an fp32 critic where the old code had a bf16 one)."""
        return critic_numerics_matter(self.method, self.rtg_source, bf16) and self.critic_numerics == "run"

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=2, sort_keys=True) + "\n")

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrainConfig:
        """A config from plain values (strict types); :class:`ConfigError` names the first wrong one."""
        unknown = sorted(set(d) - set(cls.__dataclass_fields__))
        if unknown:
            raise ConfigError(f"unknown config keys: {unknown}")
        try:
            return cls(**d)
        except ValidationError as exc:
            raise ConfigError(f"config {describe_error(exc)}") from None

    @classmethod
    def from_saved(cls, d: dict[str, Any]) -> TrainConfig:
        """A config as a run saved it: keys added since then take their
        :data:`training.config_hash.LEGACY_DEFAULTS`."""
        return cls.from_dict(with_legacy_defaults(d))

    @classmethod
    def load(cls, path: str | Path) -> TrainConfig:
        return cls.from_saved(json.loads(Path(path).read_text()))


def resolve_numerics(cfg: TrainConfig) -> TrainConfig:
    """``cfg`` with ``bf16`` resolved to a bool for the device it will train on (idempotent). Here, not
    in training/device.py, so that the config needs the device module and never the other way round."""
    if cfg.bf16 != "auto":
        return cfg
    from training.device import resolve_bf16, resolve_device  # torch: only where "auto" must be resolved

    return dataclasses.replace(cfg, bf16=resolve_bf16("auto", resolve_device(cfg.device)))


def describe_error(exc: ValidationError, field: str | None = None) -> str:
    """pydantic's error as one line: ``key=value: what is allowed``.

    ``field``: the error is of that one field's validator (``--set``), so the value is the caller's to
    name. The errors of one field are joined (a union such as bf16's says both what it takes), other
    fields' are counted; a whole-config check (heads dividing a width) names its keys itself.
    """
    errs = exc.errors()
    key = field if field is not None else (str(errs[0]["loc"][0]) if errs[0]["loc"] else "")
    mine = errs if field is not None else [e for e in errs if e["loc"][:1] == errs[0]["loc"][:1]]
    # our own validators raise ValueError: their text is the message, without pydantic's "Value error, "
    msgs = [str(e["ctx"]["error"]) if e["type"] == "value_error" and "error" in e.get("ctx", {}) else e["msg"]
            for e in mine]
    msg = "; or ".join(dict.fromkeys(msgs))
    more = f" (and {len(errs) - len(mine)} more)" if len(errs) > len(mine) else ""
    if field is not None:
        return f"{msg}{more}"
    return f"{key}={errs[0]['input']!r}: {msg}{more}" if key else f"(as a whole): {msg}{more}"


# Presets scale budgets. "cpu" also halves the widths: the paper's 128-wide, 4-layer policy costs
# ~250 ms per B=64 step on 2 cores (benchmarks/bench_policy_throughput.py), i.e. hours per run;
# a 64-wide, 3-layer policy is ~5x cheaper and ample for 4-dim Maze2d. DT and DT-Pro share it.
PRESETS: dict[str, dict[str, Any]] = {
    "paper": {},
    # A meaningful maze2d-umaze run in well under an hour on 2 cores (see docs/training.md).
    "cpu": {
        # 5k policy steps instead of 100k: the learning rates go up 3x so a short run still learns
        "stage1_steps": 2_000,
        "stage1_lr": 3e-4,
        "stage1_warmup_steps": 200,
        "lr": 3e-4,
        "stage2_steps": 4_000,
        "batch_size": 64,
        "embed_dim": 64,
        "n_layers": 3,
        "n_heads": 4,
        "decoder_embed": 64,
        "decoder_heads": 8,
        "warmup_steps": 500,
        "eval_episodes": 50,
        "checkpoint_every": 500,
        "log_every": 100,
    },
    # For tests: a few steps on tiny data.
    "smoke": {
        "stage1_steps": 5,
        "stage1_warmup_steps": 1,
        "stage1_batch_size": 16,
        "stage2_steps": 5,
        "batch_size": 8,
        "warmup_steps": 1,
        "eval_episodes": 2,
        "log_every": 1,
        "checkpoint_every": 3,
        "embed_dim": 32,
        "n_layers": 1,
        "n_heads": 2,
        "decoder_embed": 32,
        "decoder_layers": 1,
        "decoder_heads": 2,
        "encoder_hidden": 32,
    },
}


@functools.cache
def _field_adapter(key: str) -> TypeAdapter:
    """One field's annotation (type, choices, bounds) as a validator of its own, for ``--set`` text."""
    info = TrainConfig.__pydantic_fields__[key]
    return TypeAdapter(Annotated[(info.annotation, *info.metadata)] if info.metadata else info.annotation)


def parse_set(item: str) -> tuple[str, Any]:
    """A ``--set key=value`` flag as (key, value of the field's type), by pydantic's string parsing
    ("3" for an int, "true" for a bool, JSON for ``extra``). Raises :class:`ConfigError`."""
    if "=" not in item:
        raise ConfigError(f"--set expects key=value, got {item!r}")
    key, text = item.split("=", 1)
    if key not in TrainConfig.__dataclass_fields__:
        raise ConfigError(f"--set {key}: unknown config key (see `dtpro train --help` or training/config.py)")
    annotation = TrainConfig.__pydantic_fields__[key].annotation
    try:
        if get_origin(annotation) is dict:  # a mapping has no string form but JSON
            return key, _field_adapter(key).validate_json(text)
        if key == "obs_keys":  # a list: comma-separated, as --obs-keys takes it (or a JSON list)
            return key, _field_adapter(key).validate_python(parse_obs_keys(text))
        return key, _field_adapter(key).validate_strings(text)
    except ValidationError as exc:
        raise ConfigError(f"--set {key}={text}: {describe_error(exc, key)}") from None


def parse_obs_keys(text: str) -> list[str]:
    """``observation,desired_goal`` (or the JSON list ``["observation", "desired_goal"]``) as a list of keys;
    the keys are checked by the config field."""
    text = text.strip()
    if text.startswith("["):
        try:
            value = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ConfigError(f"obs_keys {text!r}: not a JSON list ({exc})") from None
        if not isinstance(value, list):
            raise ConfigError(f"obs_keys {text!r}: expected a list of keys")
        return value
    return [k.strip() for k in text.split(",")] if text else []


@dataclasses.dataclass(frozen=True)
class DatasetConfig:
    """The per-dataset config file a dataset resolves to (``path`` None: there is none) and the one
    line ``dtpro train`` prints about it."""

    path: Path | None
    line: str


def _shown(path: Path) -> str:
    # as the repository names it (training/configs/x.json), also from an installed copy
    return path.relative_to(CONFIG_DIR.parents[1]).as_posix() if path.is_relative_to(CONFIG_DIR.parents[1]) else str(path)


def dataset_config(dataset: str) -> DatasetConfig:
    """Which ``training/configs/<id>.json`` a ``--dataset`` argument takes its per-dataset values from.

    First the rule of every existing row: the argument's own stem (``maze2d-umaze-dense``,
    ``datasets/hopper-medium.hdf5``), so the configs, and so the hashes, of existing names resolve as
    before. Else the D4RL name or Minari id it carries (training/data/names.py: the id itself, a
    Minari folder's ``dataset_id``, a file's stem) mapped to our id as the evaluation env is
    (``hopper-medium-v2``, ``hopper_medium-v2``, ``mujoco/hopper/medium-v0`` → ``hopper-medium``;
    ``maze2d-umaze-v1`` → ``maze2d-umaze-sparse``; docs/datasets.md). Else none: TrainConfig's defaults."""
    stem = Path(str(dataset)).stem
    own = CONFIG_DIR / f"{stem}.json"
    if own.is_file():
        return DatasetConfig(own, f"[config] {_shown(own)} (from the dataset name {stem})")
    # only here: the registry brings gymnasium, which an existing name's lookup (a sweep's plan) never needs
    from dtpro_core.envs.registry import dataset_id_from_suite_name
    from training.data.names import suite_names

    for name in suite_names(str(dataset)):
        hit = dataset_id_from_suite_name(name)
        if hit is None:
            continue
        our, suite = hit
        what = "D4RL name" if suite == "D4RL" else "Minari id"
        path = CONFIG_DIR / f"{our}.json"
        if path.is_file():
            return DatasetConfig(path, f"[config] {_shown(path)} (from the {what} {name})")
        return DatasetConfig(None, f"[config] no per-dataset config: the {what} {name} maps to {our}, which "
                                   f"has no {_shown(path)}; TrainConfig's defaults")
    return DatasetConfig(None, f"[config] no per-dataset config for {dataset}: no {_shown(own)}, and it carries no "
                               "D4RL name or Minari id dtpro maps; TrainConfig's defaults")


def build_config(
    dataset: str | None = None,
    preset: str | None = None,
    config_file: str | Path | None = None,
    overrides: list[str] | None = None,
    announce: Callable[[str], None] | None = None,
    **kwargs: Any,
) -> TrainConfig:
    """Resolve a config from defaults, the dataset's file, a preset, a file and ``key=value`` flags.

    ``announce``: called, once the config is valid, with one line naming the per-dataset config used or
    saying none was (:func:`dataset_config`); ``dtpro train`` prints it."""
    d = TrainConfig().to_dict()
    file_values = json.loads(Path(config_file).read_text()) if config_file else {}
    if not isinstance(file_values, dict):
        raise ConfigError(f"--config {config_file}: expected a JSON object of config keys")
    ds = dataset or kwargs.get("dataset") or file_values.get("dataset") or d["dataset"]
    found = dataset_config(str(ds))
    if found.path is not None:
        d.update(json.loads(found.path.read_text()))
    d["dataset"] = ds
    if preset:
        if preset not in PRESETS:
            raise ConfigError(f"unknown preset {preset!r}; known: {sorted(PRESETS)}")
        d.update(PRESETS[preset])
    d.update(file_values)
    # keyword values (the CLI's flags) override the file only where given: None = not given
    d.update({k: v for k, v in kwargs.items() if v is not None})
    for item in overrides or []:
        key, value = parse_set(item)
        d[key] = value
    cfg = TrainConfig.from_dict(d)
    if announce is not None:  # once the config holds: a refused flag stays the one line its error is
        announce(found.line)
    return cfg
