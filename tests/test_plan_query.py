"""The run-time plan query (training/method/models/plan_query.py): each mode computes the same z in the torch
evaluation, the ONNX bundle and the server; V_τ fits an upper expectile; the coverage figures say
where queries fall; a bundle with a mode the server does not know is refused; and the critic takes
stage 1's seed."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from reference_episode import reference

from clients.driver import make_env, run_episode
from dtpro_core.bundle import BundleError, load_bundle
from dtpro_core.envs.maze2d import make_eval_env
from dtpro_core.features import Normalizer
from dtpro_core.rollout import run_episodes
from serving.client import DTProClient
from training.config import ConfigError, build_config
from training.method.trainer import load_run, train

DATASET = "maze2d-umaze-dense"
HORIZON = 300


@pytest.fixture(scope="module")
def value_bundle(tiny_dataset_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """A smoke DT-Pro run with the min(R̂, V) query and its bundle: (run dir, bundle dir)."""
    from training.export.export import export_bundle

    root = tmp_path_factory.mktemp("value-query")
    cfg = build_config(dataset=DATASET, preset="smoke", data_dir=str(tiny_dataset_dir), run_dir=str(root / "run"),
                       eval_episodes=1, overrides=["plan_query=min_value", "value_steps=200"])
    art = train(cfg, quiet=True)
    refs = json.loads((tiny_dataset_dir / f"{DATASET}.json").read_text())
    env = make_eval_env(DATASET)
    out = export_bundle(art, root / "models" / "dtpro-value", "dtpro-value",
                        {"ref_min_score": refs["ref_min_score"], "ref_max_score": refs["ref_max_score"]},
                        HORIZON, env.action_space.low, env.action_space.high)
    return root / "run", out


def _inputs(n: int = 9, seed: int = 1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return (rng.normal(size=(n, 4)).astype(np.float32), rng.uniform(0, 2, size=(n, 1)).astype(np.float32),
            rng.integers(0, HORIZON, size=n).astype(np.int64))


def test_the_bundle_records_its_query_and_computes_the_torch_z(value_bundle):
    run, out = value_bundle
    bundle, art = load_bundle(out), load_run(run)
    assert bundle.manifest.plan_query == "min_value"
    assert [t.name for t in bundle.manifest.plan_encoder.inputs] == ["states", "rtg", "timesteps"]
    s, r, t = _inputs()
    np.testing.assert_allclose(bundle.plan(s, r, t), art.actor().plan(s, r, t), atol=1e-5, rtol=0)
    with pytest.raises(ValueError, match="needs the timesteps"):
        bundle.plan(s, r)


def test_min_value_caps_the_query_at_v_and_the_paper_query_does_not(value_bundle):
    run, out = value_bundle
    art, bundle = load_run(run), load_bundle(out)
    s, _, t = _inputs()
    with torch.no_grad():
        v = art.value(torch.from_numpy(s), torch.from_numpy(t)).numpy()
    far = v + 5.0  # asks for far more than the data shows from there
    # min(R̂, V): any request above V is V, so z does not move; below V it is the request itself
    np.testing.assert_allclose(bundle.plan(s, far, t), bundle.plan(s, far + 10.0, t), atol=1e-6, rtol=0)
    np.testing.assert_allclose(bundle.plan(s, far, t), art.actor("value").plan(s, far, t), atol=1e-5, rtol=0)
    low = v - 0.5
    np.testing.assert_allclose(bundle.plan(s, low, t), art.actor("paper").plan(s, low, t), atol=1e-5, rtol=0)
    assert not np.allclose(art.actor("paper").plan(s, far, t), art.actor("paper").plan(s, far + 10.0, t))


def test_a_bundle_episode_acts_as_the_torch_evaluation(value_bundle):
    run, out = value_bundle
    art, bundle = load_run(run), load_bundle(out)
    env = make_eval_env(DATASET)
    lo, hi = env.action_space.low, env.action_space.high
    a = run_episodes(bundle, Normalizer.from_dict(bundle.manifest.model_dump()), [make_eval_env(DATASET)], [11],
                     art.target_return, lo, hi, record_actions=True)
    b = run_episodes(art.actor(), art.normalizer, [make_eval_env(DATASET)], [11], art.target_return, lo, hi,
                     record_actions=True)
    np.testing.assert_allclose(a.actions[0], b.actions[0], atol=1e-5, rtol=0)


@pytest.mark.parametrize("batch_max_size", [16, 0], ids=["batched", "one-call-per-step"])
def test_a_served_episode_equals_run_episodes_with_the_value_query(value_bundle, own_server_factory, batch_max_size):
    _, out = value_bundle
    srv = own_server_factory(models_dir=out.parent, default_model="dtpro-value", batch_max_size=batch_max_size)
    seed = 7
    with DTProClient(srv.url) as c:
        info = next(m for m in c.models().models if m.name == "dtpro-value")
        rep = run_episode(c, make_env(info.env_id), info, seed, target_return=None, record_actions=True)
    ref = reference(out, seed)
    np.testing.assert_array_equal(np.asarray(rep.actions, np.float32), ref.actions)  # exact, every step
    assert rep.return_ == ref.episode_return


def test_a_bundle_with_an_unknown_or_inconsistent_query_is_refused(value_bundle, tmp_path):
    _, out = value_bundle
    for name, edit, needle in (
        ("unknown", lambda m: m.update(plan_query="nearest_states"), "plan_query"),
        ("two-inputs", lambda m: m["plan_encoder"].update(inputs=m["plan_encoder"]["inputs"][:2]), "needs plan_encoder inputs"),
    ):
        bad = tmp_path / name
        shutil.copytree(out, bad)
        m = json.loads((bad / "manifest.json").read_text())
        edit(m)
        (bad / "manifest.json").write_text(json.dumps(m))
        with pytest.raises(BundleError, match=needle):
            load_bundle(bad)


def test_a_dt_run_cannot_ask_for_a_plan_query():
    with pytest.raises(ConfigError, match="plan_query"):
        build_config(dataset=DATASET, preset="smoke", method="dt", overrides=["plan_query=value"])


def test_the_paper_query_keeps_the_hash_it_had():
    base = build_config(dataset=DATASET, preset="cpu")
    assert build_config(dataset=DATASET, preset="cpu", overrides=["plan_query=paper"]).hash() == base.hash()
    assert build_config(dataset=DATASET, preset="cpu", overrides=["plan_query=value"]).hash() != base.hash()
    # a value net's settings name another variant only where a value net is trained
    assert (build_config(dataset=DATASET, preset="cpu", overrides=["plan_query=value", "value_expectile=0.7"]).hash()
            != build_config(dataset=DATASET, preset="cpu", overrides=["plan_query=value"]).hash())


def test_v_fits_the_upper_expectile_of_the_return_from_each_state():
    from training.method.models.plan_query import fit_value

    # two kinds of state: returns-to-go U(0, 1) from one, U(2, 3) from the other
    rng = np.random.default_rng(0)
    n = 20_000
    kind = rng.integers(0, 2, n)
    states = np.stack([kind * 2.0 - 1.0, np.zeros(n)], 1).astype(np.float32)
    rtg = (rng.uniform(0, 1, n) + 2.0 * kind).astype(np.float32)
    v = fit_value(states, rtg, np.zeros(n, np.int64), 100, expectile=0.9, steps=1500, hidden=32, lr=3e-3,
                  batch_size=512, seed=0)
    # the 0.9-expectile m of U(0, 1) solves 0.9·(1 − m)² = 0.1·m²: m = 0.75
    with torch.no_grad():
        got = v(torch.tensor([[-1.0, 0.0], [1.0, 0.0]]), torch.zeros(2, dtype=torch.int64)).numpy()[:, 0]
    np.testing.assert_allclose(got, [0.75, 2.75], atol=0.05)


def test_coverage_places_queries_against_the_data():
    from training.method.plan_coverage import CoverageIndex, coverage
    from training.method.sequence_data import PreparedData

    n = 2000
    rng = np.random.default_rng(0)
    states = rng.normal(size=(n, 2)).astype(np.float32)
    rtg = rng.uniform(0, 1, n).astype(np.float32)
    zeros = np.zeros(n, np.int64)
    data = PreparedData(states=states, rtg=rtg, actions=np.zeros((n, 1), np.float32), timesteps=zeros,
                        episode_start=zeros, episode_end=zeros + n, episode_id=zeros)
    index = CoverageIndex(data, plans=rng.normal(size=(n, 3)).astype(np.float32))
    steps = {"states": states[:200], "rtg": rtg[:200], "timesteps": zeros[:200], "plans": np.zeros((200, 3), np.float32)}
    above = coverage(index, steps, np.full(200, 5.0, np.float32), rtg_scale=100.0)
    assert above["share_above_data_max"] == 1.0 and above["share_above_near_state_time_max"] == 1.0
    assert above["pct_global"]["p50"] == 100.0 and above["query_reward_units"]["p50"] == pytest.approx(500.0)
    middle = coverage(index, steps, np.full(200, 0.5, np.float32), rtg_scale=100.0)
    assert middle["share_above_data_max"] == 0.0
    assert middle["pct_global"]["p50"] == pytest.approx(50.0, abs=4.0)
    assert middle["z_norm"]["run_p50"] == 0.0 and middle["z_norm"]["data_p50"] > 1.0


def test_a_run_with_stage1_seed_trains_the_critic_of_the_run_with_that_seed(tiny_dataset_dir, tmp_path):
    def critic(seed: int, stage1_seed: int) -> dict[str, torch.Tensor]:
        run = tmp_path / f"s{seed}-{stage1_seed}"
        cfg = build_config(dataset=DATASET, preset="smoke", data_dir=str(tiny_dataset_dir), run_dir=str(run), seed=seed,
                           overrides=["rtg_source=critic", "critic_steps=3", f"stage1_seed={stage1_seed}"])
        train(cfg, quiet=True)
        return torch.load(run / "critic.pt", weights_only=False)["model"]

    same, other, own = critic(3, -1), critic(5, 3), critic(5, -1)
    assert same.keys() == other.keys()
    assert all(torch.equal(same[k], other[k]) for k in same)
    assert not all(torch.equal(same[k], own[k]) for k in same)


def test_the_peer_dt_of_transformers_trains_in_our_loop_and_acts_through_our_evaluator(tiny_dataset_dir, tmp_path):
    from transformers import DecisionTransformerModel

    from training.method.evaluate import evaluate_run

    cfg = build_config(dataset=DATASET, preset="smoke", method="dt-transformers", data_dir=str(tiny_dataset_dir),
                       run_dir=str(tmp_path / "peer"), eval_episodes=1,
                       overrides=["stage2_steps=60", "lr=0.001", "warmup_steps=5", "log_every=1", "checkpoint_every=30"])
    art = train(cfg, quiet=True)
    assert isinstance(art.policy.model, DecisionTransformerModel)  # their network, not ours
    losses = art.losses["stage2"]
    assert np.mean(losses[-10:]) < 0.8 * np.mean(losses[:10])  # it learns the data's actions
    again = load_run(tmp_path / "peer")  # the checkpoint restores the same network
    s, r, _ = _inputs(3)
    window = {"rtg": np.repeat(r[:, None], 20, 1), "states": np.repeat(s[:, None], 20, 1),
              "plans": np.zeros((3, 20, 1), np.float32), "actions": np.zeros((3, 20, 2), np.float32),
              "timesteps": np.tile(np.arange(20), (3, 1)), "attention_mask": np.ones((3, 20), np.float32)}
    np.testing.assert_allclose(art.actor().act(**window), again.actor().act(**window), atol=1e-6)
    ev = evaluate_run(art.policy, None, art.normalizer, art.dataset, cfg, art.target_return)
    assert ev["n_episodes"] == 1 and ev["length_mean"] == HORIZON and np.isfinite(ev["return_mean"])


def test_a_row_trained_with_eval_every_carries_its_learning_curve_ending_at_its_score(tiny_dataset_dir, tmp_path):
    from training.lab.pipeline import train_and_record

    cfg = build_config(dataset=DATASET, preset="smoke", method="dt", data_dir=str(tiny_dataset_dir),
                       run_dir=str(tmp_path / "curve"), eval_episodes=1,
                       overrides=["stage2_steps=6", "checkpoint_every=2", "eval_every=2"])
    row = train_and_record(cfg, write_ledger=False, quiet=True)
    curve = row["learning_curve"]
    assert [p["step"] for p in curve] == [2, 4, 6]
    assert curve[-1]["normalized_score"] == row["normalized_score"]  # the reported score is the last checkpoint's
    assert len({p["return_mean"] for p in curve}) > 1  # the policy changed between evaluations


def _study_rows(delta_value: dict[str, float], seeds=range(10), drop: tuple[str, int] | None = None) -> list[dict]:
    """Ledger rows of studies/plan_query.yaml: paper ~ N(40, 5) per seed; value = paper + delta (+ noise);
    min_value = paper exactly."""
    from training.lab.query_study import STUDY, study_cells, study_variant
    from training.lab.sweep import load_study

    study = load_study(STUDY)
    rng = np.random.default_rng(0)
    rows = []
    for dataset, _ in study_cells(study):
        variant = study_variant(study, dataset)
        for s in seeds:
            if drop == (dataset, s):
                continue
            paper = 40 + 5 * rng.normal()
            value = paper + delta_value[dataset] + rng.normal()
            scores = {"paper": {"normalized_score": paper}, "value": {"normalized_score": value},
                      "min_value": {"normalized_score": paper}}
            rows.append({"dataset": dataset, "method": "dtpro-min-value-query", "seed": s, "variant": variant,
                         "git_rev": "abc1234", "normalized_score": paper, "normalized_score_zeroed_z": 10.0,
                         "normalized_score_shuffled_z": 9.0,
                         "diagnostics": {"plan_query": {"mode": "min_value", "scores": scores, "coverage": {}}}})
    return rows


def test_the_plan_query_rule_is_applied_as_the_study_file_writes_it():
    from training.lab.query_study import STUDY, study_cells, verdict
    from training.lab.sweep import load_study

    study = load_study(STUDY)
    datasets = [d for d, _ in study_cells(study)]
    everywhere = verdict(_study_rows(dict.fromkeys(datasets, 4.0)), study)
    assert everywhere["default"] == "value" and everywhere["qualified"] == ["value"]
    # wins on one dataset but loses on another: the paper's query stays
    mixed = {d: 4.0 for d in datasets} | {datasets[-1]: -4.0}
    v = verdict(_study_rows(mixed), study)
    assert v["datasets"][datasets[0]]["value"]["wins"] and v["datasets"][datasets[-1]]["value"]["loses"]
    assert v["default"] == "paper"
    # a single seed missing anywhere: no verdict at all
    assert verdict(_study_rows(dict.fromkeys(datasets, 4.0), drop=(datasets[1], 3)), study)["default"] is None
    # ... unless every candidate already loses on a complete dataset: then nothing can make it qualify
    both_lose = _study_rows(dict.fromkeys(datasets, -4.0), drop=(datasets[-1], 3))
    for r in both_lose:
        pq = r["diagnostics"]["plan_query"]["scores"]
        pq["min_value"] = dict(pq["value"])
    early = verdict(both_lose, study)
    assert early["default"] == "paper" and early["settled_early"] and not early["complete"]


def _replay_rows(dtpro_gain: float, zeroed_drop: float, seeds: range = range(10)) -> list[dict]:
    """Ledger rows of studies/medium_replay.yaml's first dataset: DT ~ N(50, 5); DT-Pro = DT's seed + gain
    (+ noise); zeroed z scores `zeroed_drop` below real z, shuffled z 10 below."""
    from training.lab.query_study import REPLAY_STUDY, study_variant
    from training.lab.sweep import load_study

    study = load_study(REPLAY_STUDY)
    d = study.grid[0].datasets[0]
    rng = np.random.default_rng(1)
    rows = []
    for s in seeds:
        dt = 50 + 5 * rng.normal()
        pro = dt + dtpro_gain + rng.normal()
        rows.append({"dataset": d, "method": "dt", "seed": s, "variant": study_variant(study, d, "dt"),
                     "git_rev": "abc1234", "normalized_score": dt})
        rows.append({"dataset": d, "method": "dtpro", "seed": s, "variant": study_variant(study, d, "dtpro"),
                     "git_rev": "abc1234", "normalized_score": pro,
                     "normalized_score_zeroed_z": pro - zeroed_drop + rng.normal(),
                     "normalized_score_shuffled_z": pro - 10 + rng.normal()})
    return rows


def test_the_medium_replay_rule_calls_help_only_with_the_plan_doing_the_work():
    from training.lab.query_study import REPLAY_STUDY, replay_verdict
    from training.lab.sweep import load_study

    study = load_study(REPLAY_STUDY)
    d = study.grid[0].datasets[0]
    helps = replay_verdict(_replay_rows(20.0, 10.0), study)[d]
    assert helps["call"] == "DT-Pro helps" and helps["plan_does_the_work"]
    # the same gain with zeroed z as good as real z: DT-Pro helps, the plan is not shown to be why
    no_plan = replay_verdict(_replay_rows(20.0, 0.0), study)[d]
    assert no_plan["call"] == "DT-Pro helps, but its plan is not shown to be the reason"
    assert replay_verdict(_replay_rows(-20.0, 10.0), study)[d]["call"] == "DT-Pro hurts"
    assert replay_verdict(_replay_rows(0.5, 10.0), study)[d]["call"].startswith("tie")
    # nine seeds: the numbers are shown, the rule is not applied
    partial = replay_verdict(_replay_rows(20.0, 10.0, range(9)), study)[d]
    assert partial["call"] is None and partial["difference"] > 10
