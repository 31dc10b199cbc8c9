"""The SAC behaviour-policy trainer (stable-baselines3, real Hopper-v5), on a budget of a few thousand steps."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

from training.datagen.behaviour_sac import BehaviourRunError, train_behaviour_policy  # noqa: E402
from training.datagen.sac_actor import SacActor  # noqa: E402


def test_short_run_exports_the_actor_and_replay_and_resumes(tmp_path):
    from stable_baselines3 import SAC

    out = tmp_path / "hopper"
    # an unreachable target: runs to max_steps, evaluating twice
    kw = {"eval_every": 750, "eval_episodes": 2, "checkpoint_every": 750, "buffer_size": 5000}
    train_behaviour_policy("hopper", out, seed=0, target_return=1e9, max_steps=1500, **kw)
    meta = json.loads((out / "policy.json").read_text())
    assert meta["stop_step"] == 1500 and meta["reached_target"] is False
    assert [h["step"] for h in meta["history"]] == [750, 1500]

    # the numpy actor is the SB3 actor: same deterministic action
    actor = SacActor.load(out / "policy.npz")
    model = SAC.load(out / "checkpoint" / "model.zip", device="cpu")
    obs = np.random.default_rng(0).normal(size=(8, 11)).astype(np.float32)
    sb3_action, _ = model.predict(obs, deterministic=True)
    np.testing.assert_allclose(actor.act(obs), sb3_action, atol=1e-5)

    # the replay buffer is every step so far, with D4RL's fields and episode flags
    with np.load(out / "replay.npz") as z:
        assert z["observations"].shape == (1500, 11) and z["actions"].shape == (1500, 3)
        term, tout = z["terminals"], z["timeouts"]
        assert term.any() and not np.any(term & tout)
        assert term[-1] or tout[-1]
        # the next observation of a non-final step is the next row's observation
        inner = np.flatnonzero(~(term | tout))[:-1]
        np.testing.assert_allclose(z["next_observations"][inner], z["observations"][inner + 1], atol=1e-6)

    # a rerun with a larger budget resumes from the checkpoint and keeps the earlier history
    train_behaviour_policy("hopper", out, seed=0, target_return=1e9, max_steps=2250, **kw)
    meta = json.loads((out / "policy.json").read_text())
    assert [h["step"] for h in meta["history"]] == [750, 1500, 2250]
    logged = [json.loads(x)["step"] for x in (out / "progress.jsonl").read_text().splitlines()]
    assert logged == [750, 1500, 2250]
    with np.load(out / "replay.npz") as z:
        assert z["observations"].shape == (2250, 11)
        assert z["timeouts"][1499] or z["terminals"][1499]  # the episode cut by the resume ends there

    # a reachable target stops at the first evaluation that meets it
    train_behaviour_policy("hopper", tmp_path / "other", seed=0, target_return=-1e9, max_steps=3000, **kw)
    meta = json.loads((tmp_path / "other" / "policy.json").read_text())
    assert meta["reached_target"] is True and meta["stop_step"] == 750


def test_resume_from_an_older_checkpoint_redoes_later_evaluations_once(tmp_path):
    out = tmp_path / "hopper"
    kw = {"eval_every": 750, "eval_episodes": 1, "checkpoint_every": 1500, "buffer_size": 5000, "target_return": 1e9}
    train_behaviour_policy("hopper", out, seed=1, max_steps=2250, **kw)  # last checkpoint at 1500, evals to 2250
    train_behaviour_policy("hopper", out, seed=1, max_steps=3000, **kw)  # resumes at 1500: 2250 is redone
    logged = [json.loads(x)["step"] for x in (out / "progress.jsonl").read_text().splitlines()]
    assert logged == [750, 1500, 2250, 3000]
    assert [h["step"] for h in json.loads((out / "policy.json").read_text())["history"]] == logged


def test_replay_snapshots_of_a_short_run_regenerate_medium_replay(tmp_path, capsys):
    """A real (tiny) SAC run past its stop writes snapshots; `dtpro data make` rebuilds medium-replay from them."""
    from dtpro_cli.main import main
    from training.data.loading import load_dataset
    from training.datagen import replay_snapshots as rs

    root = tmp_path / "behaviour"
    out = root / "hopper"
    # the reachable target stops the medium policy at the first evaluation (step 100); --replay-steps
    # keeps SAC collecting to 300; 100 warm-up steps keep the gradient steps (the slow part) to 200
    train_behaviour_policy("hopper", out, seed=0, target_return=-1e9, max_steps=400, eval_every=100,
                           eval_episodes=1, checkpoint_every=100, replay_steps=300, snapshot_every=100,
                           learning_starts=100)
    meta = json.loads((out / "policy.json").read_text())
    assert meta["stop_step"] == 100 and meta["reached_target"] and meta["total_steps"] == 300
    assert [h["step"] for h in meta["history"]] == [100, 200, 300]  # evaluated on past the stop
    with np.load(out / "replay.npz") as z:
        assert z["observations"].shape == (300, 11)  # collection ended by its budget: no step dropped
    assert meta["history"][0]["eval_mean"] < 100  # the "medium" policy here is the untrained actor
    snaps = out / "replay_snapshots"
    index = json.loads((snaps / "index.json").read_text())
    assert [(w["start"], w["end"], w["actor"]) for w in index["windows"]] == [
        (0, 100, "uniform-random"), (100, 150, "step_0000100.npz"), (150, 300, "step_0000200.npz")]
    assert index["unused_snapshots"] == ["step_0000300.npz"]  # it would act from step 300 on

    # a longer rerun resumes from the checkpoint at 300 and keeps the snapshots up to it
    train_behaviour_policy("hopper", out, seed=0, target_return=-1e9, max_steps=400, eval_every=100,
                           eval_episodes=1, checkpoint_every=100, replay_steps=400, snapshot_every=100,
                           learning_starts=100)
    meta = json.loads((out / "policy.json").read_text())
    assert meta["stop_step"] == 100 and meta["total_steps"] == 400
    index = json.loads((snaps / "index.json").read_text())
    assert [(w["start"], w["end"], w["actor"]) for w in index["windows"]] == [
        (0, 100, "uniform-random"), (100, 150, "step_0000100.npz"), (150, 250, "step_0000200.npz"),
        (250, 400, "step_0000300.npz")]
    # the medium policy is the actor at the stop, the same weights as that step's snapshot
    stop, snap = SacActor.load(out / "policy.npz"), SacActor.load(snaps / "step_0000100.npz")
    assert all(np.array_equal(a, b) for (a, _), (b, _) in zip(stop.weights, snap.weights))

    def make(data: Path, *extra: str) -> int:
        return main(["data", "make", "hopper-medium-replay", "--out-dir", str(data), "--behaviour-dir", str(root),
                     "--no-progress", *extra])

    assert make(tmp_path / "d1") == 0  # replay.npz is there too: the snapshots are preferred
    ds = load_dataset("hopper-medium-replay", tmp_path / "d1")
    done = ds.terminals | ds.timeouts
    assert ds.n_steps == 400 and ds.terminals.any() and not np.any(ds.terminals & ds.timeouts)
    assert done[[99, 149, 249, 399]].all()  # each window ends its last episode (a fall or a cut)
    side = json.loads((tmp_path / "d1" / "hopper-medium-replay.json").read_text())
    assert side["replay_source"] == "snapshots"
    names = ("step_0000100.npz", "step_0000200.npz", "step_0000300.npz")
    assert [(f["file"], f["sha256"]) for f in side["replay_snapshots"]["files"]] == [
        (n, rs.sha256_file(snaps / n)) for n in names]

    # its card names the SAC run that acted it, not the committed medium actor
    from training.lab.dataset_card import write_card

    card = write_card("hopper-medium-replay", tmp_path / "d1", tmp_path / "cards", behaviour_dir=root)
    text = Path(card).read_text()
    assert "from scratch to its medium stop at step 100" in text and "3 actor snapshots" in text
    assert "Saved as `behaviour_policies" not in text

    # the same seed gives the same file, without the first run's chunks; another seed other data
    assert make(tmp_path / "d2") == 0
    assert (tmp_path / "d1" / "hopper-medium-replay.hdf5").read_bytes() == \
        (tmp_path / "d2" / "hopper-medium-replay.hdf5").read_bytes()
    assert make(tmp_path / "d3", "--seed", "1") == 0
    assert not np.array_equal(load_dataset("hopper-medium-replay", tmp_path / "d3").observations, ds.observations)
    # --steps keeps the start of the run; the buffer path still works and is the real buffer
    assert make(tmp_path / "d4", "--steps", "120") == 0
    short = load_dataset("hopper-medium-replay", tmp_path / "d4")
    assert short.n_steps == 120 and (short.terminals[-1] or short.timeouts[-1])
    assert make(tmp_path / "d5", "--replay-source", "buffer") == 0
    with np.load(out / "replay.npz") as z:
        assert np.array_equal(load_dataset("hopper-medium-replay", tmp_path / "d5").observations, z["observations"])

    # a missing or altered snapshot is named, in one line, before any rollout
    capsys.readouterr()
    (snaps / "step_0000200.npz").rename(tmp_path / "moved.npz")
    assert make(tmp_path / "d1") == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "replay_snapshots/step_0000200.npz: replay snapshot missing" in err
    snap.save(snaps / "step_0000200.npz")  # another file under the listed name
    assert make(tmp_path / "d1") == 2
    err = capsys.readouterr().err
    assert "step_0000200.npz: sha256" in err and "differs from the index" in err

    # resuming a run whose snapshots are not all there is refused before any training
    (snaps / "step_0000100.npz").unlink()
    with pytest.raises(BehaviourRunError, match="step_0000100.npz is missing"):
        train_behaviour_policy("hopper", out, seed=0, target_return=-1e9, max_steps=400, replay_steps=400,
                               snapshot_every=100, learning_starts=100)


def test_a_committed_policy_is_never_overwritten(tmp_path, capsys):
    """A folder with policy.npz and no checkpoint to resume (as behaviour_policies/<env>/) is refused."""
    from dtpro_cli.main import main

    d = tmp_path / "hopper"
    d.mkdir()
    (d / "policy.npz").write_bytes(b"committed")
    assert main(["data", "behaviour", "hopper", "--out-dir", str(d)]) == 2
    assert "policy.npz exists" in capsys.readouterr().err
    assert (d / "policy.npz").read_bytes() == b"committed" and sorted(p.name for p in d.iterdir()) == ["policy.npz"]
    assert main(["data", "behaviour", "hopper", "--out-dir", str(tmp_path / "x"), "--replay-steps", "2000000"]) == 2
    assert "replay_steps must be between 1 and max_steps=1000000" in capsys.readouterr().err
