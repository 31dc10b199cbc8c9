"""The run config (training/config.py): one pydantic dataclass gives the types, bounds, ``--set``
parsing and error messages; saved configs (config.json, ledger rows) read back with their hash."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest

from dtpro_cli.main import main
from training.config import ConfigError, TrainConfig, build_config
from training.config_hash import config_hash
from training.lab import ledger

LEDGER = Path(__file__).resolve().parents[1] / "results" / "ledger.jsonl"
DATASET = "maze2d-umaze-dense"


def test_a_ledger_rows_config_round_trips_with_its_hash(tmp_path):
    rows = [r for r in ledger.load(LEDGER) if "standardize_plans" in r["config"]]
    assert len(rows) >= 80
    for r in rows:
        cfg = TrainConfig.from_saved(r["config"])
        # the saved keys come back as they were written (the model adds only the keys the row lacks)
        assert {k: cfg.to_dict()[k] for k in r["config"]} == r["config"], r["run_dir"]
        cfg.save(tmp_path / "config.json")
        again = TrainConfig.load(tmp_path / "config.json")
        assert again == cfg and again.hash() == r["config_hash"] and again.hash(include_seed=False) == r["variant"]


def test_every_ledger_rows_hash_is_recomputed_from_its_stored_config():
    """The hash rule (training/config_hash.py) on each committed row's stored ``config`` gives that row's
    ``config_hash`` and ``variant``: every row, also the first session's, from before the design
    switches (TrainConfig cannot read those back as they trained: results.py reads them with
    ledger.LEGACY_DESIGN). Through TrainConfig too (what `dtpro train` and the sweep compare), for every
    row it reads back."""
    rows = ledger.load(LEDGER)
    assert len(rows) >= 190
    for r in rows:
        assert (config_hash(r["config"]), config_hash(r["config"], include_seed=False)) == (
            r["config_hash"], r["variant"]), r["run_dir"]
    readable = [r for r in rows if "standardize_plans" in r["config"]]
    assert len(readable) >= len(rows) - 20  # the pre-design rows of the first session
    for r in readable:
        cfg = TrainConfig.from_saved(r["config"])
        assert (cfg.hash(), cfg.hash(include_seed=False)) == (r["config_hash"], r["variant"]), r["run_dir"]


@pytest.mark.parametrize(
    ("item", "message"),
    [
        ("n_subgoals=0", "--set n_subgoals=0: Input should be greater than or equal to 1"),
        ("plan_token_mode=fuse", "--set plan_token_mode=fuse: Input should be 'fused', 'before_state' or 'separate'"),
        ("n_layers=3.5", "--set n_layers=3.5: Input should be a valid integer"),
        ("attn_dropout=1.5", "--set attn_dropout=1.5: must be in [0, 1), or -1 (= dropout)"),
        ("bf16=maybe", "--set bf16=maybe: Input should be a valid boolean, unable to interpret input; or Input should be 'auto'"),
        ("lr=fast", "--set lr=fast: Input should be a valid number"),
        ("extra=[1", "--set extra=[1: Invalid JSON"),
        ("n_heads=3", "config (as a whole): embed_dim=32 must be divisible by n_heads=3"),
    ],
)
def test_a_bad_set_names_key_value_and_what_is_allowed(item, message, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(["train", "--preset", "smoke", "--set", item, "--print-config"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and message in err and len(err.splitlines()) == 1 and "Traceback" not in err, err


def test_set_strings_become_the_fields_types():
    cfg = build_config(dataset=DATASET, overrides=["n_layers=3", "lr=3e-4", "bf16=true", "standardize_plans=false",
                                                    "target_return=3600", 'extra={"note": [1, 2]}', "run_dir="])
    assert (cfg.n_layers, cfg.lr, cfg.bf16, cfg.standardize_plans) == (3, 3e-4, True, False)
    assert cfg.target_return == 3600.0 and isinstance(cfg.target_return, float)
    assert cfg.extra == {"note": [1, 2]} and cfg.run_dir == ""
    assert build_config(dataset=DATASET, overrides=["bf16=auto"]).bf16 == "auto"


def test_a_config_file_is_strict_and_names_the_field(tmp_path):
    # a JSON file has real types: "3" is not an int there (only --set text is parsed)
    f = tmp_path / "c.json"
    f.write_text(json.dumps({"n_layers": "3"}))
    with pytest.raises(ConfigError, match=r"^config n_layers='3': Input should be a valid integer$"):
        build_config(dataset=DATASET, config_file=f)
    f.write_text(json.dumps({"lr": True}))
    with pytest.raises(ConfigError, match=r"^config lr=True: Input should be a valid number$"):
        build_config(dataset=DATASET, config_file=f)
    with pytest.raises(ConfigError, match=r"unknown config keys: \['n_layer'\]"):
        TrainConfig.from_dict({"n_layer": 3})


def test_replace_and_validate_check_the_same_bounds():
    cfg = build_config(dataset=DATASET, preset="smoke")
    with pytest.raises(ValueError, match="dropout"):
        dataclasses.replace(cfg, dropout=1.0)
    cfg.plan_drop_prob = 1.0  # an assignment is not checked until validate() (the trainer calls it)
    with pytest.raises(ConfigError, match=r"config plan_drop_prob=1.0: Input should be less than 1"):
        cfg.validate()
