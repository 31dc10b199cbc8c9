"""The ledger's name for a config: its hash and variant, and what a saved config means by keys it lacks.

The ledger (training/lab/ledger.py) groups runs by ``config_hash`` and, without the seed, by ``variant``,
and a committed row never changes. So every key added to :class:`training.config.TrainConfig` after
rows were recorded needs a rule here that leaves those rows' hashes as they were; tests/test_config.py
recomputes the hash of every committed row from its stored ``config`` with :func:`config_hash`.
(What a DT-Pro row meant by a *design* switch it lacks is :data:`training.lab.ledger.LEGACY_DESIGN`.)
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from typing import Any

# Keys that say where, how fast or how verbosely a run ran, not what it learned: never hashed.
NOT_HASHED = ("run_dir", "data_dir", "num_threads", "device", "compile", "log_every", "checkpoint_every",
              "eval_every", "extra")

# Switches added after rows were recorded: at these values they change nothing, and they are left out
# of the hash there, so a config that does not use them keeps the hash (the variant) it had before.
HASH_NEUTRAL: dict[str, Any] = {
    "plan_drop_prob": 0.0, "subgoal_noise_share": 0.0, "subgoal_noise_std": 1.0, "stage1_seed": -1,
    "attn_dropout": -1.0, "resid_dropout": -1.0,
    "env": None,  # the evaluation env taken from the data: rows before it keep their hash
    "obs_keys": None,  # a Minari dict observation read as its "observation" key alone, as before the key
    # the run-time plan query (training/method/models/plan_query.py): "paper" trains no value net
    "plan_query": "paper", "value_expectile": 0.9, "value_steps": 3_000, "value_hidden": 256, "value_lr": 1e-3,
    "value_batch_size": 1_024,
    "rtg_tokens": "data",  # the dataset's RTG in the tokens, as every run before the key (Alg. 2 in part)
}

# What a saved config (config.json, a ledger row) meant by a key it does not hold: the default of the
# time before the key existed (bf16 was on by default before it became "auto").
LEGACY_DEFAULTS: dict[str, Any] = {"bf16": True, "attn_dropout": -1.0, "resid_dropout": -1.0,
                                   "critic_numerics": "bf16"}


def critic_numerics_matter(method: Any, rtg_source: Any, bf16: Any) -> bool:
    """Whether ``critic_numerics`` can change what a run trains: only a DT-Pro that trains the critic
    in fp32 (elsewhere both values give a bf16 critic, or no critic at all). ``Any``: a row from
    before the critic keys holds none of them."""
    return method == "dtpro" and rtg_source == "critic" and bf16 is False


def config_hash(config: Mapping[str, Any], include_seed: bool = True) -> str:
    """Short hash of everything in ``config`` (plain values, ``bf16`` already a bool) that changes the
    trained model; ``include_seed=False`` gives the *variant*, shared by runs that differ only by seed.

    ``config`` may be a whole config or a stored row's, which lacks the keys added since: a key it does
    not hold is simply not hashed, which is the hash that row was recorded with."""
    d = {k: v for k, v in config.items() if k not in NOT_HASHED}
    # same numerics either way (every case but an fp32 critic under "run"): the hash it had before the key
    if not (critic_numerics_matter(d.get("method"), d.get("rtg_source"), d.get("bf16"))
            and d.get("critic_numerics") == "run"):
        d.pop("critic_numerics", None)
    for k, neutral in HASH_NEUTRAL.items():
        if k in d and d[k] == neutral:
            d.pop(k)
    if not include_seed:
        d.pop("seed")
    return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:12]


def with_legacy_defaults(saved: Mapping[str, Any]) -> dict[str, Any]:
    """A saved config's values, with :data:`LEGACY_DEFAULTS` for the keys it lacks."""
    return {**{k: v for k, v in LEGACY_DEFAULTS.items() if k not in saved}, **saved}
