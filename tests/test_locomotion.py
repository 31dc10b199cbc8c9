"""Locomotion datasets: envs, the delayed-reward protocol, behaviour-actor rollouts and `dtpro data make`.

Everything runs the real MuJoCo envs; the behaviour actor is a randomly initialised numpy SAC actor
(tests/test_behaviour_sac.py trains a real one with stable-baselines3), which is all the generator
needs to be tested for determinism, resuming and bookkeeping.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from dtpro_core.envs.locomotion import DelayedReward, delay_rewards, get_spec, make_eval_env
from dtpro_core.envs.registry import make_eval_env as registry_env
from dtpro_core.envs.registry import max_episode_steps
from training.data.loading import load_dataset
from training.datagen import locomotion as gen
from training.datagen.sac_actor import SacActor


def _random_actor(obs_dim: int, act_dim: int, seed: int = 0, hidden: int = 32) -> SacActor:
    rng = np.random.default_rng(seed)
    w = [(rng.normal(0, 0.3, (hidden, obs_dim)), rng.normal(0, 0.1, hidden)),
         (rng.normal(0, 0.3, (hidden, hidden)), rng.normal(0, 0.1, hidden))]
    mu = (rng.normal(0, 0.3, (act_dim, hidden)), np.zeros(act_dim))
    ls = (rng.normal(0, 0.1, (act_dim, hidden)), np.full(act_dim, -1.0))
    return SacActor(w, mu, ls, {"note": "random test actor"})


@pytest.fixture()
def behaviour_dir(tmp_path: Path) -> Path:
    d = tmp_path / "behaviour" / "hopper"
    d.mkdir(parents=True)
    _random_actor(11, 3).save(d / "policy.npz")
    return tmp_path / "behaviour"


def test_delay_rewards_moves_each_episode_return_to_its_last_step():
    r = np.array([1.0, 2.0, 3.0, -1.0, 5.0, 0.5], np.float32)
    starts, ends = np.array([0, 3, 5]), np.array([3, 5, 6])
    out = delay_rewards(r, starts, ends)
    np.testing.assert_allclose(out, [0, 0, 6, 0, 4, 0.5])


def test_delayed_env_pays_the_same_return_at_the_end_only():
    dense, delayed = make_eval_env("hopper-medium"), make_eval_env("hopper-medium-delayed")
    assert isinstance(delayed, DelayedReward)
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, (1000, 3)).astype(np.float32)
    totals = []
    for env in (dense, delayed):
        env.reset(seed=7)
        rewards, done, t = [], False, 0
        while not done:
            _, r, term, trunc, _ = env.step(actions[t])
            rewards.append(r)
            done, t = term or trunc, t + 1
        totals.append(rewards)
    d, late = np.array(totals[0]), np.array(totals[1])
    assert len(d) == len(late) and len(d) < 1000  # random actions make the hopper fall: a terminal
    assert np.all(late[:-1] == 0.0) and late[-1] == pytest.approx(d.sum())


def test_registry_covers_both_families():
    assert registry_env("hopper-medium").observation_space.shape == (11,)
    assert registry_env("walker2d-medium-replay").observation_space.shape == (17,)
    assert registry_env("maze2d-umaze-dense").observation_space.shape == (4,)
    assert max_episode_steps("halfcheetah-medium") == 1000
    with pytest.raises(KeyError, match="no evaluation env for dataset id 'hopper-expert'"):
        registry_env("hopper-expert")


def test_sac_actor_roundtrip_and_sampling(tmp_path: Path):
    a = _random_actor(11, 3, seed=1)
    a.save(tmp_path / "p.npz")
    b = SacActor.load(tmp_path / "p.npz")
    obs = np.random.default_rng(0).normal(size=(5, 11))
    np.testing.assert_allclose(a.act(obs), b.act(obs), atol=1e-6)
    s1 = b.act(obs, np.random.default_rng(3))
    s2 = b.act(obs, np.random.default_rng(3))
    assert np.array_equal(s1, s2) and np.all(np.abs(s1) <= 1.0)
    assert not np.allclose(s1, b.act(obs))  # stochastic differs from the mean action
    assert b.meta["note"] == "random test actor"


def test_medium_generation_is_deterministic_and_resumes_bit_identically(tmp_path, monkeypatch, behaviour_dir):
    monkeypatch.setattr(gen, "CHUNK_STEPS", 600)  # 3 chunks of whole episodes
    spec = get_spec("hopper-medium")
    policy = behaviour_dir / "hopper" / "policy.npz"
    full = gen.generate_medium(spec, policy, n_steps=1500, seed=4, progress=False, checkpoint_dir=tmp_path / "c1")
    assert full.n_steps == 1500
    assert not np.any(full.terminals & full.timeouts)
    assert full.terminals.any()  # the random actor falls over: real terminations are kept
    assert full.terminals[-1] or full.timeouts[-1]
    # kill after the first chunk: keep only it, regenerate the rest
    chunks = sorted((tmp_path / "c1").glob("chunk*.npz"))
    assert len(chunks) == 3
    for c in chunks[1:]:
        c.unlink()
    resumed = gen.generate_medium(spec, policy, n_steps=1500, seed=4, progress=False, checkpoint_dir=tmp_path / "c1")
    fresh = gen.generate_medium(spec, policy, n_steps=1500, seed=4, progress=False, checkpoint_dir=None)
    for name in ("observations", "actions", "rewards", "terminals", "timeouts"):
        assert np.array_equal(getattr(full, name), getattr(resumed, name)), name
        assert np.array_equal(getattr(full, name), getattr(fresh, name)), name
    other = gen.generate_medium(spec, policy, n_steps=1500, seed=5, progress=False)
    assert not np.array_equal(other.observations, full.observations)


def test_data_make_writes_medium_and_delayed_with_reference_scores(tmp_path, behaviour_dir, capsys):
    from dtpro_cli.main import main

    out = tmp_path / "data"
    for did in ("hopper-medium", "hopper-medium-delayed"):
        rc = main(["data", "make", did, "--steps", "800", "--out-dir", str(out), "--behaviour-dir",
                   str(behaviour_dir), "--no-progress"])
        assert rc == 0
    dense = load_dataset("hopper-medium", out)
    delayed = load_dataset("hopper-medium-delayed", out)
    side = json.loads((out / "hopper-medium-delayed.json").read_text())
    assert side["ref_max_score"] == 3234.3 and side["reference_scores"]["random"]["n_episodes"] == 100
    assert side["base_dataset_id"] == "hopper-medium" and side["target_return"] == 3600.0
    assert np.array_equal(dense.observations, delayed.observations)
    np.testing.assert_allclose(dense.episode_returns(), delayed.episode_returns(), rtol=1e-5)
    starts, ends = delayed.episode_bounds()
    inner = np.ones(delayed.n_steps, bool)
    inner[ends - 1] = False
    assert np.all(delayed.rewards[inner] == 0.0)


def test_data_make_without_a_behaviour_policy_says_what_to_run(tmp_path, capsys):
    from dtpro_cli.main import main

    rc = main(["data", "make", "walker2d-medium", "--out-dir", str(tmp_path), "--behaviour-dir", str(tmp_path)])
    assert rc == 2
    err = capsys.readouterr().err
    assert "walker2d/policy.npz" in err and "dtpro data behaviour walker2d" in err
    rc = main(["data", "make", "walker2d-expert", "--out-dir", str(tmp_path)])
    assert rc == 2 and "unknown dataset id 'walker2d-expert'" in capsys.readouterr().err


def test_replay_snapshot_windows_go_to_the_nearest_snapshot():
    from training.datagen.replay_snapshots import snapshot_windows

    def spans(*args):
        return [(w["start"], w["end"], w["actor"]) for w in snapshot_windows(*args)]

    # SB3's warm-up is random; then each step takes the nearest snapshot, a tie (17,500) the later one
    assert spans([10_000, 25_000, 50_000, 75_000], 10_000, 60_000) == [
        (0, 10_000, "uniform-random"), (10_000, 17_500, "step_0010000.npz"), (17_500, 37_500, "step_0025000.npz"),
        (37_500, 60_000, "step_0050000.npz")]  # 75,000 is past the run: it acts on nothing
    assert spans([], 10_000, 750) == [(0, 750, "uniform-random")]  # stopped in the warm-up
    with pytest.raises(ValueError, match="no snapshot at learning_starts=10000"):
        snapshot_windows([25_000], 10_000, 60_000)


def test_medium_replay_from_snapshots_resumes_bit_identically(tmp_path):
    """The generator alone (no SB3): snapshots written by hand, windows as chunks, a kill after the first."""
    from training.datagen import replay_snapshots as rs

    snaps = tmp_path / "replay_snapshots"
    snaps.mkdir()
    for step, seed in ((50, 1), (150, 2)):
        _random_actor(11, 3, seed=seed).save(snaps / rs.snapshot_name(step))
    rs.write_index(snaps, {"env_name": "hopper", "sac_seed": 0}, learning_starts=50, total_steps=400,
                   snapshot_every=100)
    spec = get_spec("hopper-medium-replay")
    full = gen.generate_medium_replay(spec, snaps, seed=3, progress=False, checkpoint_dir=tmp_path / "c")
    assert full.n_steps == 400 and not np.any(full.terminals & full.timeouts)
    assert (full.terminals | full.timeouts)[[49, 99, 399]].all()  # window ends: [0,50) [50,100) [100,400)
    chunks = sorted((tmp_path / "c").glob("window*.npz"))
    assert [c.name for c in chunks] == ["window0000-0-50.npz", "window0001-50-50.npz", "window0002-100-300.npz"]
    for c in chunks[1:]:
        c.unlink()
    resumed = gen.generate_medium_replay(spec, snaps, seed=3, progress=False, checkpoint_dir=tmp_path / "c")
    fresh = gen.generate_medium_replay(spec, snaps, seed=3, progress=False)
    for name in ("observations", "actions", "rewards", "terminals", "timeouts"):
        assert np.array_equal(getattr(full, name), getattr(resumed, name)), name
        assert np.array_equal(getattr(full, name), getattr(fresh, name)), name
    assert np.all(np.abs(full.actions[:50]) <= 1.0)  # the warm-up window: uniform random actions


def test_medium_replay_without_snapshots_or_buffer_says_what_is_missing(tmp_path, behaviour_dir, capsys):
    from dtpro_cli.main import main

    def make(*extra: str) -> str:
        assert main(["data", "make", "hopper-medium-replay", "--out-dir", str(tmp_path / "d"), "--behaviour-dir",
                     str(behaviour_dir), *extra]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1, err  # one line
        return err

    err = make()
    assert "neither replay_snapshots/index.json nor replay.npz" in err
    assert "dtpro data behaviour hopper --out-dir DIR" in err
    assert "hopper/replay_snapshots/index.json: no replay snapshot index" in make("--replay-source", "snapshots")
    assert "hopper/replay.npz: no replay buffer" in make("--replay-source", "buffer")


def test_delayed_dtpro_run_relabels_rtg_with_the_critic_and_records_it(tmp_path, behaviour_dir):
    from dtpro_cli.main import main
    from training.config import build_config
    from training.lab.pipeline import train_and_record

    out = tmp_path / "data"
    for did in ("hopper-medium", "hopper-medium-delayed"):
        assert main(["data", "make", did, "--steps", "800", "--out-dir", str(out), "--behaviour-dir",
                     str(behaviour_dir), "--no-progress"]) == 0
    cfg = build_config(dataset="hopper-medium-delayed", preset="smoke", overrides=["critic_steps=3"],
                       data_dir=str(out), run_dir=str(tmp_path / "run"))
    assert cfg.rtg_source == "critic" and cfg.target_return == 3600.0  # from training/configs/
    ledger = tmp_path / "ledger.jsonl"
    res = train_and_record(cfg, ledger_path=ledger, quiet=True)
    assert res["method"] == "dtpro-critic-rtg" and res["train_steps"]["critic"] == 3
    assert (tmp_path / "run" / "critic.pt").is_file()
    diag = res["diagnostics"]
    # the delayed data itself knows nothing of timing: its flat RTG is the worst estimate of the truth
    assert diag["rtg_rmse_delayed"] > diag["rtg_rmse_uniform"]
    assert json.loads(ledger.read_text().splitlines()[0])["dataset"] == "hopper-medium-delayed"


def test_dataset_card_is_generated_from_the_data(tmp_path, behaviour_dir):
    from dtpro_cli.main import main

    out = tmp_path / "data"
    assert main(["data", "make", "hopper-medium", "--steps", "600", "--out-dir", str(out), "--behaviour-dir",
                 str(behaviour_dir), "--no-progress"]) == 0
    cards = tmp_path / "cards"
    assert main(["data", "card", "hopper-medium", "--data-dir", str(out), "--out-dir", str(cards)]) == 0
    ds = load_dataset("hopper-medium", out)
    text = (cards / "hopper-medium.md").read_text()
    assert f"| episodes | {ds.n_episodes:,} |" in text and "| steps | 600 |" in text
    assert (cards / "hopper-medium.png").stat().st_size > 1000
    assert "[hopper-medium](hopper-medium.md)" in (cards / "README.md").read_text()


# random actions score ~16 / ~1 / ~-280 (ref_min on v5); the D4RL medium levels are 1422 / 2852 / 4770:
# a broken export or env would fall far short of these bounds
@pytest.mark.parametrize(("env_name", "gym_id", "bound"), [("hopper", "Hopper-v5", 1000.0), ("walker2d", "Walker2d-v5", 1500.0),
                                                           ("halfcheetah", "HalfCheetah-v5", 3000.0)])
def test_committed_behaviour_policies_are_medium_level(env_name, gym_id, bound):
    """The actors shipped in behaviour_policies/ regenerate the *-medium datasets: each must still move like one."""
    from training.datagen.sac_actor import sac_episode_returns

    path = Path(__file__).resolve().parents[1] / "behaviour_policies" / env_name / "policy.npz"
    actor = SacActor.load(path)
    assert actor.meta["reached_target"] is True and actor.meta["gym_id"] == gym_id
    returns = sac_episode_returns(actor, gym_id, n_episodes=3, seed=123, stochastic=True)
    assert returns.mean() > bound, returns


def test_a_delayed_hopper_bundle_is_served_and_driven_over_http(tmp_path, behaviour_dir, live_server_factory):
    """Locomotion end to end: train (smoke) → ONNX bundle → real uvicorn → `dtpro drive` on the delayed env."""
    from clients.driver import drive
    from dtpro_cli.main import main
    from training.config import build_config
    from training.export.export import export_bundle
    from training.method.trainer import train

    out = tmp_path / "data"
    assert main(["data", "make", "hopper-medium-delayed", "--steps", "600", "--out-dir", str(out),
                 "--behaviour-dir", str(behaviour_dir), "--no-progress"]) == 0
    cfg = build_config(dataset="hopper-medium-delayed", preset="smoke", overrides=["critic_steps=2"],
                       data_dir=str(out), run_dir=str(tmp_path / "run"), eval_episodes=1)
    art = train(cfg, quiet=True)
    side = json.loads((out / "hopper-medium-delayed.json").read_text())
    env = make_eval_env("hopper-medium-delayed")
    models = tmp_path / "models"
    export_bundle(art, models / "hopper-smoke", "hopper-smoke",
                  {"ref_min_score": side["ref_min_score"], "ref_max_score": side["ref_max_score"]},
                  max_episode_steps("hopper-medium-delayed"), env.action_space.low, env.action_space.high)
    server = live_server_factory(models_dir=models)
    report = drive(server.url, episodes=2, seed=5)
    assert report.env_id == "hopper-medium-delayed" and len(report.episodes) == 2
    assert all(0 < e.length <= 1000 and e.normalized_score is not None for e in report.episodes)

    # over HTTP, step by step, the same episodes as the bundle run in process on the same seeds
    from dtpro_core.bundle import load_bundle
    from dtpro_core.features import Normalizer
    from training.method.evaluate import evaluate_actor

    bundle = load_bundle(models / "hopper-smoke")
    norm = Normalizer.from_dict(bundle.manifest.model_dump())
    ev, res = evaluate_actor(bundle, norm, "hopper-medium-delayed", 2, 5, report.target_return, None)
    assert [e.length for e in report.episodes] == res.lengths.tolist()
    np.testing.assert_allclose([e.return_ for e in report.episodes], res.returns, rtol=1e-6)


def test_critic_tokens_train_on_the_critics_rtg_act_with_its_estimate_and_refuse_export(tmp_path, behaviour_dir):
    """Alg. 2 in full on a delayed dataset: tokens and encoder input are R̃, evaluation needs the critic
    (load_run restores it), and a bundle, which cannot carry it yet, is refused by name."""
    from dtpro_cli.main import main
    from training.config import build_config
    from training.errors import UnsupportedExportError
    from training.export.export import export_bundle
    from training.lab.pipeline import train_and_record
    from training.method.evaluate import evaluate_run
    from training.method.models.return_critic import predict_rtg
    from training.method.trainer import load_run, train

    out = tmp_path / "data"
    for did in ("hopper-medium", "hopper-medium-delayed"):
        assert main(["data", "make", did, "--steps", "800", "--out-dir", str(out), "--behaviour-dir",
                     str(behaviour_dir), "--no-progress"]) == 0
    cfg = build_config(dataset="hopper-medium-delayed", preset="smoke", data_dir=str(out),
                       overrides=["critic_steps=20", "critic_lr=3e-3", "rtg_tokens=critic", "bf16=false"],
                       run_dir=str(tmp_path / "run"))
    res = train_and_record(cfg, ledger_path=tmp_path / "ledger.jsonl", quiet=True)
    assert res["method"] == "dtpro-critic-rtg-critic-tokens"
    assert res["normalized_score_zeroed_z"] is not None and res["normalized_score_shuffled_z"] is not None
    art = load_run(tmp_path / "run")
    assert art.critic is not None and art.reward_model() is not None
    ds = art.dataset
    starts, ends = ds.episode_bounds()
    flat = ds.returns_to_go()
    assert np.all(flat[starts] == flat[ends - 1])  # the delayed data's own RTG: G, flat to the last step
    tilde = predict_rtg(art.critic, art.normalizer.states(ds.observations), ds.actions.astype(np.float32), starts,
                        ends, ds.episode_returns(), art.cfg.rtg_scale)
    assert np.abs(tilde - flat).max() > 1.0  # the critic's R̃ differs from the flat RTG
    resumed = train(art.cfg, quiet=True)  # finished: every stage loads; the arrays both stages sampled from
    np.testing.assert_allclose(resumed.data.rtg, art.normalizer.rtg(tilde).astype(np.float32), rtol=1e-6)
    with pytest.raises(ValueError, match="needs critic="):
        evaluate_run(art.policy, art.coder, art.normalizer, ds, art.cfg, art.target_return, art.plan_stats)
    again = evaluate_run(art.policy, art.coder, art.normalizer, ds, art.cfg, art.target_return, art.plan_stats,
                         critic=art.critic)
    assert again["normalized_score_mean"] == pytest.approx(res["normalized_score"], abs=1e-6)
    with pytest.raises(UnsupportedExportError, match="rtg_tokens='critic'"):
        export_bundle(art, tmp_path / "bundle", "b", {}, 1000, np.full(3, -1.0), np.full(3, 1.0))
