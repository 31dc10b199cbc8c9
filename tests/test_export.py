"""Policy bundles: torch vs onnxruntime parity, and refusal of edited or incomplete bundles."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch

from dtpro_core.bundle import BundleError, load_bundle
from dtpro_core.envs.maze2d import make_eval_env
from dtpro_core.features import Normalizer
from dtpro_core.rollout import run_episodes
from training.method.torch_actor import TorchActor
from training.method.trainer import load_run

DATASET = "maze2d-umaze-dense"


@pytest.fixture(scope="module")
def pair(smoke_bundle_dir):
    bundle = load_bundle(smoke_bundle_dir)
    art = load_run(smoke_bundle_dir.parent / "run-dtpro")
    return bundle, TorchActor(art.policy, art.coder.encoder, plan_stats=art.plan_stats), art


def _window(b, k, valid, obs_dim=4, act_dim=2, plan_dim=4, seed=0):
    """Left-padded windows: the last ``valid[i]`` positions of row i are real, the rest garbage."""
    rng = np.random.default_rng(seed)
    w = {
        "rtg": rng.normal(size=(b, k, 1)).astype(np.float32),
        "states": rng.normal(size=(b, k, obs_dim)).astype(np.float32),
        "plans": rng.normal(size=(b, k, plan_dim)).astype(np.float32),
        "actions": rng.uniform(-1, 1, size=(b, k, act_dim)).astype(np.float32),
        "timesteps": rng.integers(0, 300, size=(b, k)).astype(np.int64),
        "attention_mask": np.zeros((b, k), np.float32),
    }
    for i, v in enumerate(valid):
        w["attention_mask"][i, k - v :] = 1.0
    return w


@pytest.mark.parametrize("valid", [[20], [1], [7], [20, 1, 7, 13, 20]], ids=["full", "first-step", "short", "batch5-mixed"])
def test_policy_parity_on_full_short_and_padded_windows(pair, valid):
    bundle, torch_actor, _ = pair
    w = _window(len(valid), 20, valid)
    np.testing.assert_allclose(bundle.act(**w), torch_actor.act(**w), atol=1e-5, rtol=0)


def test_padding_content_cannot_change_the_action(pair):
    bundle, _, _ = pair
    w = _window(3, 20, [4, 4, 4])
    other = {k: v.copy() for k, v in w.items()}
    other["states"][:, :16] = 1e3  # garbage in padded slots only
    other["rtg"][:, :16] = -7.0
    np.testing.assert_allclose(bundle.act(**w), bundle.act(**other), atol=1e-6, rtol=0)


def test_encoder_parity_batch(pair):
    bundle, torch_actor, _ = pair
    rng = np.random.default_rng(1)
    s = rng.normal(size=(9, 4)).astype(np.float32)
    r = rng.normal(size=(9, 1)).astype(np.float32)
    np.testing.assert_allclose(bundle.plan(s, r), torch_actor.plan(s, r), atol=1e-5, rtol=0)


def test_bundle_without_torch_scores_the_same_as_torch(pair):
    bundle, torch_actor, art = pair
    norm = Normalizer.from_dict(bundle.manifest.model_dump())
    env = make_eval_env(DATASET)
    lo, hi = env.action_space.low, env.action_space.high
    envs = [make_eval_env(DATASET) for _ in range(2)]
    a = run_episodes(bundle, norm, envs, [11, 12], art.target_return, lo, hi, record_actions=True)
    b = run_episodes(torch_actor, art.normalizer, envs, [11, 12], art.target_return, lo, hi, record_actions=True)
    assert a.lengths.tolist() == [300, 300]
    for x, y in zip(a.actions, b.actions):
        np.testing.assert_allclose(x, y, atol=1e-5, rtol=0)
    np.testing.assert_allclose(a.returns, b.returns, rtol=1e-4)


def test_manifest_carries_what_acting_needs(smoke_bundle_dir, pair):
    _, _, art = pair
    m = json.loads((smoke_bundle_dir / "manifest.json").read_text())
    assert m["state_mean"] == pytest.approx(art.normalizer.state_mean.tolist())
    assert m["rtg_scale"] == art.cfg.rtg_scale and m["context_length"] == art.cfg.context_length
    assert m["token_layout"] == ["rtg", "state+plan", "action"] and m["action_read_token"] == "state+plan"
    assert m["training_config_hash"] == art.cfg.hash()
    assert set(m["policy"]) >= {"file", "sha256", "inputs", "outputs"}


def test_plan_statistics_round_trip_and_change_the_served_action_as_in_torch(smoke_bundle_dir, pair, tmp_path):
    """z mean/std go from the run into the manifest; the bundle standardizes z exactly as torch does,
    and the statistics matter: without them (an old bundle) the plans and the actions differ."""
    bundle, torch_actor, art = pair
    m = json.loads((smoke_bundle_dir / "manifest.json").read_text())
    assert m["plan_mean"] == pytest.approx(art.plan_stats.plan_mean.tolist())
    assert m["plan_std"] == pytest.approx(art.plan_stats.plan_std.tolist())
    assert not np.allclose(m["plan_std"], 1.0)  # a trained encoder's raw z is far from unit scale
    rng = np.random.default_rng(2)
    s = rng.normal(size=(5, 4)).astype(np.float32)
    r = rng.normal(size=(5, 1)).astype(np.float32)
    with torch.no_grad():
        raw = art.coder.encoder(torch.from_numpy(s), torch.from_numpy(r)).numpy()
    np.testing.assert_allclose(bundle.plan(s, r), (raw - art.plan_stats.plan_mean) / art.plan_stats.plan_std,
                               atol=1e-4, rtol=1e-5)
    # An old bundle without the fields still loads and uses z as it comes (identity).
    old = _copy(smoke_bundle_dir, tmp_path)
    mo = json.loads((old / "manifest.json").read_text())
    del mo["plan_mean"], mo["plan_std"]
    (old / "manifest.json").write_text(json.dumps(mo))
    legacy = load_bundle(old)
    np.testing.assert_allclose(legacy.plan(s, r), raw, atol=1e-5, rtol=0)
    # Served actions over an episode: bundle == torch, and != the same policy fed raw z.
    norm = Normalizer.from_dict(bundle.manifest.model_dump())
    env = make_eval_env(DATASET)
    lo, hi = env.action_space.low, env.action_space.high
    envs = [make_eval_env(DATASET)]
    a = run_episodes(bundle, norm, envs, [21], art.target_return, lo, hi, record_actions=True)
    b = run_episodes(torch_actor, art.normalizer, envs, [21], art.target_return, lo, hi, record_actions=True)
    c = run_episodes(legacy, norm, envs, [21], art.target_return, lo, hi, record_actions=True)
    np.testing.assert_allclose(a.actions[0], b.actions[0], atol=1e-5, rtol=0)
    assert not np.allclose(a.actions[0], c.actions[0], atol=1e-4)
    # Inconsistent statistics are refused at load, naming the field.
    mo["plan_mean"], mo["plan_std"] = m["plan_mean"], [0.0] * len(m["plan_std"])
    (old / "manifest.json").write_text(json.dumps(mo))
    with pytest.raises(BundleError, match="plan_std"):
        load_bundle(old)


def _copy(src, tmp_path):
    dst = tmp_path / src.name
    shutil.copytree(src, dst)
    return dst


def test_edited_file_is_refused_naming_it(smoke_bundle_dir, tmp_path):
    b = _copy(smoke_bundle_dir, tmp_path)
    data = bytearray((b / "plan_encoder.onnx").read_bytes())
    data[-10] ^= 0xFF
    (b / "plan_encoder.onnx").write_bytes(bytes(data))
    with pytest.raises(BundleError, match=r"plan_encoder.onnx sha256 .* does not match"):
        load_bundle(b)


def test_missing_field_and_missing_file_are_refused(smoke_bundle_dir, tmp_path):
    b = _copy(smoke_bundle_dir, tmp_path)
    m = json.loads((b / "manifest.json").read_text())
    del m["rtg_scale"]
    (b / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(BundleError, match=r"manifest.json is invalid: rtg_scale: Field required"):
        load_bundle(b)
    b2 = _copy(smoke_bundle_dir, tmp_path / "x")
    (b2 / "policy.onnx").unlink()
    with pytest.raises(BundleError, match=r"policy.onnx is listed in the manifest but missing"):
        load_bundle(b2)
    m = json.loads((smoke_bundle_dir / "manifest.json").read_text())
    m["state_std"] = m["state_std"][:2]
    b3 = _copy(smoke_bundle_dir, tmp_path / "y")
    (b3 / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(BundleError, match=r"state_mean/state_std must have obs_dim=4 entries"):
        load_bundle(b3)


def test_importing_the_loader_does_not_import_torch():
    import subprocess
    import sys

    code = "import sys, dtpro_core.bundle; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_torch_predict_skip_final_layer_matches_full(pair):
    _, torch_actor, _ = pair
    w = {k: torch.from_numpy(v) for k, v in _window(4, 20, [20, 3, 9, 1]).items()}
    p = torch_actor.policy
    full = p.forward(w["rtg"], w["states"], w["plans"], w["actions"], w["timesteps"], w["attention_mask"])[:, -1]
    fast = p.predict_last_action(w["rtg"], w["states"], w["plans"], w["actions"], w["timesteps"], w["attention_mask"])
    torch.testing.assert_close(fast, full, atol=1e-5, rtol=0)
