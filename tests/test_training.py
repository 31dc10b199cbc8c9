"""Both training stages on a tiny generated Maze2d dataset, evaluation, resume and the ledger."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch

from training.config import TrainConfig, build_config
from training.device import native_bf16
from training.lab import ledger, results
from training.lab.pipeline import train_and_record
from training.method.sequence_data import PreparedData, sample_policy_batch
from training.method.trainer import encode_all, load_run, train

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
        # the saved config is the one asked for, with bf16 "auto" resolved for this machine
        saved = TrainConfig.load(tmp_path / method / "config.json")
        assert cfg.bf16 == "auto" and saved.bf16 is native_bf16("cpu")
        assert saved == dataclasses.replace(cfg, bf16=saved.bf16)
        assert res["config_hash"] == saved.hash() == cfg.hash()
        assert res["device"]["device"] == "cpu"
    rows = ledger.load(led)
    assert [r["method"] for r in rows] == ["dtpro", "dt"]
    # every DT-Pro row proves (or disproves) that it uses z: the same policy with zeroed and shuffled z
    assert np.isfinite(rows[0]["normalized_score_zeroed_z"]) and np.isfinite(rows[0]["normalized_score_shuffled_z"])
    assert "normalized_score_zeroed_z" not in rows[1]
    # Maze2d rows say how many episodes ended at the goal (DT-Pro: with each plan source)
    assert all(0.0 <= r["success_rate"] <= 1.0 for r in rows)
    assert 0.0 <= rows[0]["success_rate_zeroed_z"] <= 1.0 and "success_rate_zeroed_z" not in rows[1]
    decode = rows[0]["diagnostics"]["plan"]["decode_mse"]
    assert len(decode["from_z_real"]) == len(decode["from_z_shuffled"]) == rows[0]["config"]["n_subgoals"]
    stats = json.loads((tmp_path / "dtpro" / "plan_stats.json").read_text())
    assert len(stats["plan_mean"]) == len(stats["plan_std"]) == rows[0]["config"]["plan_dim"]
    assert rows[0]["wall_s"]["stage1_s"] > 0 and "stage1_s" not in rows[1]["wall_s"]
    table = results.render_table(rows)
    # bf16 "auto" resolved to fp32 on a CPU without native bf16, and the table labels fp32 rows so
    fp32 = "" if native_bf16("cpu") else ", fp32"
    assert f"| maze2d-umaze-dense | dtpro | fused, mlp z, std z, rtg dec{fp32} | 1 |" in table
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
    import training.method.loop as loop_mod

    ref = train(smoke_cfg(tiny_dataset, tmp_path / "a", stage2_steps=7), quiet=True)

    real_save = loop_mod.save_checkpoint
    calls = {"n": 0}

    def save_then_die(path, model, optimizer, rng, step, done):
        real_save(path, model, optimizer, rng, step, done)
        if path.name == "stage2.pt" and step == 3:
            raise KeyboardInterrupt  # as if killed right after a checkpoint
        calls["n"] += 1

    monkeypatch.setattr(loop_mod, "save_checkpoint", save_then_die)
    cfg_b = smoke_cfg(tiny_dataset, tmp_path / "b", stage2_steps=7)
    with pytest.raises(KeyboardInterrupt):
        train(cfg_b, quiet=True)
    monkeypatch.setattr(loop_mod, "save_checkpoint", real_save)
    resumed = train(cfg_b, quiet=True)
    for k, v in ref.policy.state_dict().items():
        torch.testing.assert_close(resumed.policy.state_dict()[k], v, rtol=0, atol=0, msg=k)
    # and the saved run loads back to the same weights
    loaded = load_run(tmp_path / "b")
    for k, v in ref.policy.state_dict().items():
        torch.testing.assert_close(loaded.policy.state_dict()[k], v, rtol=0, atol=0, msg=k)


def test_run_dir_refuses_a_different_config(tiny_dataset, tmp_path):
    train(smoke_cfg(tiny_dataset, tmp_path / "r"), quiet=True)
    with pytest.raises(ValueError, match="another config"):
        train(smoke_cfg(tiny_dataset, tmp_path / "r", n_subgoals=3), quiet=True)


def test_stage1_seed_takes_plan_coding_from_another_seed(tiny_dataset, tmp_path):
    """stage1_seed=k: plan search and plan coding exactly as in seed k's run, stage 2 as in this seed's."""
    def weights(path):
        return torch.load(path, weights_only=False)["model"]

    a = train(smoke_cfg(tiny_dataset, tmp_path / "s1", seed=1, stage2_steps=4), quiet=True)
    b = train(smoke_cfg(tiny_dataset, tmp_path / "s0", seed=0, stage2_steps=4), quiet=True)
    mix = train(smoke_cfg(tiny_dataset, tmp_path / "mix", seed=0, stage1_seed=1, stage2_steps=4), quiet=True)
    for k, v in weights(tmp_path / "s1" / "stage1.pt").items():
        torch.testing.assert_close(weights(tmp_path / "mix" / "stage1.pt")[k], v, rtol=0, atol=0, msg=k)
    assert any(not torch.equal(v, weights(tmp_path / "s0" / "stage1.pt")[k])
               for k, v in weights(tmp_path / "mix" / "stage1.pt").items())
    np.testing.assert_array_equal(np.load(tmp_path / "mix" / "plans.npy"), np.load(tmp_path / "s1" / "plans.npy"))
    # stage 2 starts from seed 0's initial policy, so it ends elsewhere than seed 1's policy
    assert any(not torch.equal(v, a.policy.state_dict()[k]) for k, v in mix.policy.state_dict().items())
    assert b.cfg.hash() == smoke_cfg(tiny_dataset, tmp_path / "x", seed=0, stage1_seed=-1, stage2_steps=4).hash()
    assert mix.cfg.hash() != b.cfg.hash()


def test_policy_windows_are_left_padded_within_one_episode(tiny_dataset):
    from dtpro_core.features import Normalizer
    from training.data.loading import load_dataset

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


def test_results_table_shows_setup_plan_ablation_and_commit(tmp_path):
    led = tmp_path / "ledger.jsonl"
    base = {"dataset": "d", "train_steps": {"stage1": 1, "stage2": 2}, "return_mean": 1.0,
            "wall_s": {"stage2_s": 60.0}, "variant": "v"}
    cfg = {"plan_token_mode": "fused", "plan_embed": "mlp", "standardize_plans": True, "decoder_queries": "rtg"}
    for seed, (a, b, c) in enumerate(((30.0, 10.0, 12.0), (40.0, 14.0, 16.0))):
        ledger.append({**base, "method": "dtpro", "seed": seed, "normalized_score": a, "config": cfg,
                       "normalized_score_zeroed_z": b, "normalized_score_shuffled_z": c}, led, rev="abc1234")
    ledger.append({**base, "method": "dtpro", "seed": 0, "normalized_score": 5.0, "config": {}, "variant": "old"}, led,
                  rev="0ld")
    table = results.render_table(ledger.load(led))
    assert "| d | dtpro | fused, mlp z, std z, rtg dec | 2 | 35.0 ± 7.1 | 12.0 ± 2.8 | 14.0 ± 2.8 |" in table
    assert "| abc1234 |" in table
    # rows from before the switches: the first layout, and no ablation scores
    assert "| d | dtpro | separate, linear z, raw z, teacher dec | 1 | 5.0 | — | — |" in table


def test_results_command_regenerates_the_readme_table(tmp_path, capsys):
    from dtpro_cli.main import main as cli_main

    led = tmp_path / "ledger.jsonl"
    base = {"dataset": "d", "train_steps": {"stage1": 1, "stage2": 2}, "config": {}, "return_mean": 1.0}
    for seed, score in ((0, 10.0), (1, 20.0)):  # a clean commit: rows from dirty trees are in no table
        ledger.append({**base, "method": "dtpro", "seed": seed, "normalized_score": score, "variant": "v",
                       "wall_s": {"stage1_s": 60.0, "stage2_s": 120.0}}, led, rev="abc1234")
    readme = tmp_path / "README.md"
    readme.write_text(f"# x\n{ledger.README_START}\nold\n{ledger.README_END}\ntail\n")
    assert cli_main(["results", "--ledger", str(led), "--readme", str(readme)]) == 0
    text = readme.read_text()
    assert "old" not in text and text.endswith("tail\n") and "[docs/results.md](docs/results.md)" in text
    # the README has the headline only; every variant (mean ± sample std, n - 1) is in the doc beside it
    doc = (tmp_path / "docs" / "results.md").read_text()
    assert "| d | dtpro | separate, linear z, raw z, teacher dec | 2 | 15.0 ± 7.1 |" in doc
    with pytest.raises(ValueError, match="ledger entry lacks"):
        ledger.append({"dataset": "d"}, led)


def test_policy_trains_on_standardized_plans(tiny_dataset, tmp_path):
    """Stage 2 sees z standardized with the dataset's z mean/std; the raw encoder output is tiny."""
    from dtpro_core.features import PlanStandardizer

    art = train(smoke_cfg(tiny_dataset, tmp_path / "s"), quiet=True)
    raw = np.load(tmp_path / "s" / "plans.npy")
    np.testing.assert_allclose(art.plans.mean(axis=0), 0.0, atol=1e-3)
    np.testing.assert_allclose(art.plans.std(axis=0), 1.0, atol=1e-3)
    np.testing.assert_allclose(art.plans, art.plan_stats(raw), atol=1e-6)
    loaded = load_run(tmp_path / "s").plan_stats  # plan_stats.json round trip, exact in float32
    np.testing.assert_array_equal(loaded.plan_mean, art.plan_stats.plan_mean)
    np.testing.assert_array_equal(loaded.plan_std, art.plan_stats.plan_std)
    off = train(smoke_cfg(tiny_dataset, tmp_path / "raw", standardize_plans=False), quiet=True)
    ident = PlanStandardizer.identity(off.cfg.plan_dim)
    np.testing.assert_array_equal(off.plan_stats.plan_std, ident.plan_std)
    np.testing.assert_array_equal(off.plans, np.load(tmp_path / "raw" / "plans.npy"))


def test_replaced_plans_zero_or_shuffle_z_and_nothing_else():
    from dtpro_core.rollout import ReplacedPlans

    class Fixed:
        context_length, max_timestep, plan_dim = 4, 10, 3

        def plan(self, states_norm, rtg_scaled):
            return np.full((states_norm.shape[0], 3), 7.0, np.float32)

        def act(self, rtg, states, plans, actions, timesteps, attention_mask):
            return plans[:, -1, :2]

    pool = np.arange(30, dtype=np.float32).reshape(10, 3)
    s, r = np.zeros((5, 2), np.float32), np.zeros((5, 1), np.float32)
    zero = ReplacedPlans(Fixed(), "zeroed")
    np.testing.assert_array_equal(zero.plan(s, r), np.zeros((5, 3)))
    shuf = ReplacedPlans(Fixed(), "shuffled", pool, seed=0)
    z = shuf.plan(s, r)
    assert all(any(np.array_equal(row, p) for p in pool) for row in z)  # rows of the pool, not the encoder's 7s
    assert not np.array_equal(z, ReplacedPlans(Fixed(), "shuffled", pool, seed=1).plan(s, r))
    w = np.ones((1, 4, 3), np.float32)
    np.testing.assert_array_equal(shuf.act(w, w, w * 2, w, w, w), np.full((1, 2), 2.0))  # act is the actor's
    with pytest.raises(ValueError, match="pool"):
        ReplacedPlans(Fixed(), "shuffled")


def _git_repo(path):
    import subprocess

    def git(*a):
        subprocess.run(["git", *a], cwd=path, check=True, capture_output=True)

    (path / "results").mkdir(parents=True)
    (path / "results" / "ledger.jsonl").write_text("")
    (path / "code.py").write_text("x = 1\n")
    git("init", "-q")
    git("-c", "user.email=t@t", "-c", "user.name=t", "add", ".")
    git("-c", "user.email=t@t", "-c", "user.name=t", "commit", "-qm", "init")
    return path


def test_committed_ledger_refuses_a_dirty_tree_and_names_the_commit(tiny_dataset, tmp_path, monkeypatch, capsys):
    from pathlib import Path

    from dtpro_cli.main import main as cli_main

    repo = _git_repo(tmp_path / "repo")
    monkeypatch.chdir(repo)
    rev = ledger.git_rev()
    assert rev and not rev.endswith("-dirty")
    (repo / "results" / "ledger.jsonl").write_text("{}\n")  # rows appended by a study do not count
    assert ledger.git_rev() == rev
    (repo / "results" / "ledger.jsonl").write_text("")
    (repo / "code.py").write_text("x = 2\n")  # an uncommitted change to tracked code
    assert ledger.git_rev() == rev + "-dirty"
    cfg = smoke_cfg(tiny_dataset, repo / "runs" / "d")
    with pytest.raises(ledger.DirtyTreeError, match="uncommitted changes"):
        train_and_record(cfg, ledger_path=Path("results/ledger.jsonl"), quiet=True)
    assert not (repo / "runs" / "d").exists(), "refused before any training"
    args = ["train", "--dataset", DATASET, "--data-dir", str(tiny_dataset), "--preset", "smoke", "--record",
            "--run-dir", str(repo / "runs" / "c")]
    assert cli_main(args) == 2
    assert "--allow-dirty" in capsys.readouterr().err
    # A scratch ledger (the default) takes the run; the row names the dirty start commit.
    train_and_record(cfg, ledger_path=Path("runs/ledger.jsonl"), quiet=True)
    assert ledger.load(Path("runs/ledger.jsonl"))[0]["git_rev"] == rev + "-dirty"
    assert (repo / "results" / "ledger.jsonl").read_text() == ""
    # From a clean tree the committed ledger takes it, naming the commit.
    (repo / "code.py").write_text("x = 1\n")
    train_and_record(smoke_cfg(tiny_dataset, repo / "runs" / "e"), ledger_path=Path("results/ledger.jsonl"), quiet=True)
    assert ledger.load(Path("results/ledger.jsonl"))[0]["git_rev"] == rev


def test_plans_command_draws_a_tiny_run(tiny_dataset, tmp_path, capsys):
    from dtpro_cli.main import main as cli_main

    train(smoke_cfg(tiny_dataset, tmp_path / "p"), quiet=True)
    out = tmp_path / "plans.png"
    assert cli_main(["plans", str(tmp_path / "p"), "--out", str(out), "--starts", "2"]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 10_000
    train(smoke_cfg(tiny_dataset, tmp_path / "q", method="dt"), quiet=True)
    assert cli_main(["plans", str(tmp_path / "q"), "--out", str(out)]) == 2
    assert "plain DT" in capsys.readouterr().err
    assert cli_main(["plans", str(tmp_path / "nope")]) == 2


def test_skip_if_recorded_does_not_train_a_config_twice(tiny_dataset, tmp_path, capsys):
    from dtpro_cli.main import main as cli_main

    led = tmp_path / "ledger.jsonl"
    args = ["train", "--dataset", DATASET, "--data-dir", str(tiny_dataset), "--preset", "smoke", "--ledger", str(led),
            "--set", "eval_episodes=1", "--skip-if-recorded"]
    assert cli_main([*args, "--run-dir", str(tmp_path / "a")]) == 0
    assert len(ledger.load(led)) == 1
    # bf16 "auto" (the presets' default) never asks for emulated bf16, so it never warns
    from training.method.trainer import native_bf16
    assert "[warn] bf16 autocast is on" not in capsys.readouterr().err
    # same config (another run dir does not change it): skipped, nothing trained
    assert cli_main([*args, "--run-dir", str(tmp_path / "b")]) == 0
    assert "already recorded" in capsys.readouterr().out
    assert len(ledger.load(led)) == 1 and not (tmp_path / "b").exists()
    assert cli_main([*args, "--run-dir", str(tmp_path / "c"), "--seed", "1", "--set", "bf16=true"]) == 0  # another runs
    assert len(ledger.load(led)) == 2
    # bf16 asked for explicitly is emulated, ~8x slower, on a CPU without native bf16: said so
    assert ("[warn] bf16 autocast is on" in capsys.readouterr().err) == (not native_bf16())


def test_plan_drop_zeroes_that_share_of_z_and_keeps_old_hashes(tiny_dataset):
    from dtpro_core.features import Normalizer
    from training.data.loading import load_dataset

    base = build_config(dataset=DATASET, preset="cpu")
    assert build_config(dataset=DATASET, preset="cpu", overrides=["plan_drop_prob=0.25"]).hash() != base.hash()
    with pytest.raises(ValueError, match="plan_drop_prob"):
        build_config(dataset=DATASET, overrides=["plan_drop_prob=1.0"])
    ds = load_dataset(DATASET, tiny_dataset)
    st = ds.stats()
    data = PreparedData.build(ds, Normalizer(st.state_mean, st.state_std, 100.0), ds.returns_to_go(), 1000)
    plans = np.ones((data.n_steps, 4), np.float32)
    kept = sample_policy_batch(data, plans, 512, 20, np.random.default_rng(0))
    dropped = sample_policy_batch(data, plans, 512, 20, np.random.default_rng(0), plan_drop_prob=0.25)
    real = kept["attention_mask"] > 0
    np.testing.assert_array_equal(kept["plans"][real], 1.0)
    share = 1.0 - dropped["plans"][real][:, 0].mean()
    assert 0.22 < share < 0.28
    np.testing.assert_array_equal(dropped["states"], kept["states"])  # only z is touched


def test_target_sweep_reevaluates_on_other_seeds(tiny_dataset, tmp_path):
    """scripts/target_sweep.py without --targets scores each run at its own target, on the seeds asked for."""
    import subprocess
    import sys
    from pathlib import Path

    train(smoke_cfg(tiny_dataset, tmp_path / "r"), quiet=True)
    out = tmp_path / "sweep.json"
    root = Path(__file__).resolve().parents[1]
    cmd = [sys.executable, str(root / "scripts" / "target_sweep.py"), str(tmp_path / "r"), "--episodes", "2",
           "--out", str(out)]
    same = subprocess.run(cmd, cwd=root, capture_output=True, text=True, env={"PYTHONPATH": str(root), "PATH": ""})
    assert same.returncode == 0, same.stderr
    first = json.loads(out.read_text())["runs"][0]
    other = subprocess.run([*cmd, "--eval-seed", "5000"], cwd=root, capture_output=True, text=True,
                           env={"PYTHONPATH": str(root), "PATH": ""})
    assert other.returncode == 0, other.stderr
    moved = json.loads(out.read_text())["runs"][0]
    art = load_run(tmp_path / "r")
    assert first["eval_seed"] == art.cfg.eval_seed and moved["eval_seed"] == 5000
    assert first["target_return"] == moved["target_return"] == art.target_return
    assert first["n_episodes"] == moved["n_episodes"] == 2
    assert first["return_mean"] != moved["return_mean"]  # other start states, another score


def test_rollout_figure_draws_one_panel_per_run_with_its_own_score(tiny_dataset, tmp_path):
    """scripts/rollout_figure.py: one panel per run, the score it prints is the run's own evaluation."""
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    art = train(smoke_cfg(tiny_dataset, tmp_path / "p"), quiet=True)
    train(smoke_cfg(tiny_dataset, tmp_path / "d", method="dt"), quiet=True)
    out = tmp_path / "fig.png"
    env = {"PYTHONPATH": str(root), "PATH": "", "MPLBACKEND": "Agg"}
    done = subprocess.run([sys.executable, str(root / "scripts" / "rollout_figure.py"), str(tmp_path / "p"),
                           str(tmp_path / "d"), "--episodes", "2", "--out", str(out)],
                          cwd=root, capture_output=True, text=True, env=env)
    assert done.returncode == 0, done.stderr
    assert out.stat().st_size > 10_000 and out.read_bytes()[:4] == b"\x89PNG"
    from training.method.evaluate import evaluate_run

    ev = evaluate_run(art.policy, art.coder, art.normalizer, art.dataset, art.cfg.__class__(
        **{**art.cfg.to_dict(), "eval_episodes": 2}), art.target_return, art.plan_stats)
    assert f"normalized {ev['normalized_score_mean']:.1f}" in done.stdout


def test_attention_and_residual_dropout_have_their_own_keys_and_old_configs_keep_their_hash():
    from training.method.trainer import build_policy

    base = build_config(dataset=DATASET, preset="cpu")
    off = build_config(dataset=DATASET, preset="cpu", overrides=["attn_dropout=0", "resid_dropout=0.0"])
    assert off.hash() != base.hash()
    # -1 (the default) means "same as dropout": the model is the one from before the keys existed
    same = build_config(dataset=DATASET, preset="cpu", overrides=["attn_dropout=-1", "resid_dropout=-1"])
    assert same.hash() == base.hash()
    rates = lambda m: sorted({(n.rsplit(".", 1)[-1], x.p) for n, x in m.named_modules()  # noqa: E731
                              if isinstance(x, torch.nn.Dropout)})
    assert rates(build_policy(base, 4, 2)) == [("attn_dropout", 0.1), ("drop", 0.1), ("dropout", 0.1),
                                               ("resid_dropout", 0.1)]
    assert rates(build_policy(off, 4, 2)) == [("attn_dropout", 0.0), ("drop", 0.1), ("dropout", 0.0),
                                              ("resid_dropout", 0.0)]
    with pytest.raises(ValueError, match="attn_dropout=1.5"):
        build_config(dataset=DATASET, overrides=["attn_dropout=1.5"])


def test_every_recorded_row_keeps_its_hash():
    """Keys added later (z dropout, subgoal noise, stage-1 seed, attention/residual dropout, device,
    compile, bf16 "auto") leave the hash of every committed row as it was recorded."""
    from pathlib import Path

    rows = [r for r in ledger.load(Path(__file__).parent.parent / "results" / "ledger.jsonl")
            if "standardize_plans" in r["config"]]  # rows from before the design keys hash without them
    assert len(rows) >= 80
    for r in rows:
        cfg = TrainConfig.from_saved(r["config"])
        assert (cfg.hash(), cfg.hash(include_seed=False)) == (r["config_hash"], r["variant"]), r["run_dir"]
