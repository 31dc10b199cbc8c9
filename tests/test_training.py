"""Both training stages on a tiny generated Maze2d dataset, evaluation, resume and the ledger."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from training import ledger
from training.config import TrainConfig, build_config
from training.pipeline import train_and_record
from training.sequence_data import PreparedData, sample_policy_batch
from training.trainer import encode_all, load_run, train

DATASET = "maze2d-umaze-dense"


@pytest.fixture(scope="module")
def tiny_dataset(tiny_dataset_dir):
    """1,200 steps (4 episodes of 300) by the real generator (tests/conftest.py)."""
    return tiny_dataset_dir


def smoke_cfg(data_dir, run_dir, **kw) -> TrainConfig:
    return build_config(
        dataset=DATASET,
        preset="smoke",
        data_dir=str(data_dir),
        run_dir=str(run_dir),
        eval_episodes=1,
        **kw,
    )


def test_dtpro_and_dt_train_evaluate_and_reach_the_ledger(tiny_dataset, tmp_path):
    led = tmp_path / "ledger.jsonl"
    for method in ("dtpro", "dt"):
        cfg = smoke_cfg(tiny_dataset, tmp_path / method, method=method)
        res = train_and_record(cfg, ledger_path=led, quiet=True)
        assert np.isfinite(res["normalized_score"])
        assert res["train_steps"]["stage2"] == cfg.stage2_steps
        assert (tmp_path / method / "result.json").is_file()
        assert TrainConfig.load(tmp_path / method / "config.json") == cfg
    rows = ledger.load(led)
    assert [r["method"] for r in rows] == ["dtpro", "dt"]
    assert rows[0]["wall_s"]["stage1_s"] > 0 and "stage1_s" not in rows[1]["wall_s"]
    table = ledger.render_table(rows)
    assert "| maze2d-umaze-dense | dtpro | 1 |" in table
    # stage-1 losses are logged separately
    lines = [json.loads(x) for x in (tmp_path / "dtpro" / "metrics.jsonl").read_text().splitlines()]
    assert {"l_pre", "l_reg"} <= set(next(r for r in lines if r["stage"] == "plan coding"))


def test_stage2_leaves_the_frozen_encoder_untouched(tiny_dataset, tmp_path):
    cfg = smoke_cfg(tiny_dataset, tmp_path / "run", stage2_steps=8)
    art = train(cfg, quiet=True)
    saved = torch.load(tmp_path / "run" / "stage1.pt", weights_only=False)["model"]
    for k, v in art.coder.state_dict().items():
        torch.testing.assert_close(v, saved[k], rtol=0, atol=0, msg=k)
    assert not art.coder.training and not art.coder.encoder.training
    assert all(not p.requires_grad for p in art.coder.parameters())
    # the plans the policy trained on are the eval-mode (dropout off) encoder's, deterministic
    data = PreparedData.build(art.dataset, art.normalizer, art.dataset.returns_to_go(), cfg.max_timestep)
    plans = np.load(tmp_path / "run" / "plans.npy")
    np.testing.assert_array_equal(plans, encode_all(art.coder, data))
    np.testing.assert_array_equal(plans, encode_all(art.coder, data))


def test_killed_run_resumes_to_identical_weights(tiny_dataset, tmp_path, monkeypatch):
    import training.trainer as trainer_mod

    ref = train(smoke_cfg(tiny_dataset, tmp_path / "a", stage2_steps=7), quiet=True)

    real_save = trainer_mod._save_checkpoint
    calls = {"n": 0}

    def save_then_die(path, model, optimizer, rng, step, done):
        real_save(path, model, optimizer, rng, step, done)
        if path.name == "stage2.pt" and step == 3:
            raise KeyboardInterrupt  # as if killed right after a checkpoint
        calls["n"] += 1

    monkeypatch.setattr(trainer_mod, "_save_checkpoint", save_then_die)
    cfg_b = smoke_cfg(tiny_dataset, tmp_path / "b", stage2_steps=7)
    with pytest.raises(KeyboardInterrupt):
        train(cfg_b, quiet=True)
    monkeypatch.setattr(trainer_mod, "_save_checkpoint", real_save)
    resumed = train(cfg_b, quiet=True)
    for k, v in ref.policy.state_dict().items():
        torch.testing.assert_close(resumed.policy.state_dict()[k], v, rtol=0, atol=0, msg=k)
    # and the saved run loads back to the same weights
    loaded = load_run(tmp_path / "b")
    for k, v in ref.policy.state_dict().items():
        torch.testing.assert_close(loaded.policy.state_dict()[k], v, rtol=0, atol=0, msg=k)


def test_run_dir_refuses_a_different_config(tiny_dataset, tmp_path):
    train(smoke_cfg(tiny_dataset, tmp_path / "r"), quiet=True)
    with pytest.raises(ValueError, match="different config"):
        train(smoke_cfg(tiny_dataset, tmp_path / "r", n_subgoals=3), quiet=True)


def test_policy_windows_are_left_padded_within_one_episode(tiny_dataset):
    from training.data.loading import load_dataset
    from training.features import Normalizer

    ds = load_dataset(DATASET, tiny_dataset)
    st = ds.stats()
    data = PreparedData.build(ds, Normalizer(st.state_mean, st.state_std, 100.0), ds.returns_to_go(), 1000)
    b = sample_policy_batch(data, None, 256, 20, np.random.default_rng(0))
    m = b["attention_mask"]
    # padding only on the left, and real timesteps consecutive inside a window
    assert np.all(np.diff(m, axis=1) >= 0)
    t = np.where(m > 0, b["timesteps"], -1)
    for row, mrow in zip(t, m):
        real = row[mrow > 0]
        assert np.all(np.diff(real) == 1)
    assert (m.sum(1) < 20).any(), "episode starts must appear as short, left-padded windows"


def test_config_layers_and_validation(tmp_path):
    cfg = build_config(dataset=DATASET, preset="cpu", overrides=["n_subgoals=7", "bf16=true"])
    assert cfg.n_subgoals == 7 and cfg.bf16 is True and cfg.stage2_steps == 4_000
    assert cfg.plan_dim == 4, "maze2d's per-dataset file sets plan_dim 4 (App. C.4)"
    with pytest.raises(ValueError, match="unknown config key"):
        build_config(dataset=DATASET, overrides=["n_subgoal=7"])
    with pytest.raises(ValueError, match="subgoal_method"):
        build_config(dataset=DATASET, overrides=["subgoal_method=best"])
    assert cfg.hash(include_seed=False) == build_config(dataset=DATASET, preset="cpu", seed=9,
                                                        overrides=["n_subgoals=7", "bf16=true"]).hash(include_seed=False)


def test_results_command_regenerates_the_readme_table(tmp_path, capsys):
    from training.cli import main as cli_main

    led = tmp_path / "ledger.jsonl"
    base = {"dataset": "d", "train_steps": {"stage1": 1, "stage2": 2}, "config": {}, "return_mean": 1.0}
    for seed, score in ((0, 10.0), (1, 20.0)):
        ledger.append({**base, "method": "dtpro", "seed": seed, "normalized_score": score, "variant": "v",
                       "wall_s": {"stage1_s": 60.0, "stage2_s": 120.0}}, led)
    readme = tmp_path / "README.md"
    readme.write_text(f"# x\n{ledger.README_START}\nold\n{ledger.README_END}\ntail\n")
    assert cli_main(["results", "--ledger", str(led), "--readme", str(readme)]) == 0
    text = readme.read_text()
    assert "| d | dtpro | 2 | 15.0 ± 7.1 |" in text  # sample std (n - 1) and "old" not in text and text.endswith("tail\n")
    with pytest.raises(ValueError, match="ledger entry lacks"):
        ledger.append({"dataset": "d"}, led)
