"""int8 bundles (training.export.quantize): a verified, honestly labelled copy whose actions stay close to fp32,
and (static, the default) do not depend on which episodes share a batch.

Tolerances come from measurement (docs/onnx.md, ``benchmarks/bench_model_latency.py --quant``): on the
trained maze2d-umaze-dense policy the recommended recipe's largest action error was 0.051 over 1,024
random windows (0.055 with per-tensor scales) and 0.037 on on-policy windows, with a mean of 0.005
(actions are tanh-bounded to [-1, 1]); its score did not move beyond episode noise (19.55 → 19.85). The smoke bundle here is barely trained, so
its errors are far smaller; the bounds below are the trained model's, so they hold for both. Static
int8 (activation scales fixed at export, the default) measured 0.049 max / 0.0031 mean on random
windows of the trained bundle.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import onnx
import pytest

from dtpro_core.bundle import Bundle, BundleError, load_bundle
from dtpro_core.features import Normalizer
from dtpro_core.rollout import run_episodes
from training.export.quantize import (
    CalibrationDataMissing,
    action_error,
    batch_invariance,
    bundle_windows,
    dataset_windows,
    quantize_bundle,
    weight_matmuls,
)

MAX_ABS = 0.08  # worst case over random windows: measured 0.051-0.055 dynamic, 0.049 static, plus margin
MEAN_ABS = 0.01  # measured 0.003-0.005


@pytest.fixture(scope="module")
def int8_dir(smoke_bundle_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The default: static int8, calibrated on the smoke bundle's own (tiny) dataset."""
    return quantize_bundle(smoke_bundle_dir, tmp_path_factory.mktemp("int8") / "dtpro-smoke-int8")


@pytest.fixture(scope="module")
def dynamic_dir(smoke_bundle_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return quantize_bundle(smoke_bundle_dir, tmp_path_factory.mktemp("int8dyn") / "dtpro-smoke-int8-dynamic", method="dynamic")


def test_int8_bundle_loads_verified_and_says_int8(smoke_bundle_dir: Path, int8_dir: Path) -> None:
    fp32, int8 = load_bundle(smoke_bundle_dir), load_bundle(int8_dir)  # load_bundle checks every sha256
    m, src = int8.manifest, fp32.manifest
    assert m.policy.quantization == "int8-static"
    q = m.evaluation["quantization"]
    assert q["method"].endswith("quantize_static") and q["calibrate_method"] == "MinMax" and src.dataset_id in q["calibration"]
    assert q["batch_invariance_checked"]["batch_invariant"] is True  # checked before it was published
    assert m.plan_encoder is not None and m.plan_encoder.quantization == "none"  # left fp32 on purpose
    assert m.policy.sha256 != src.policy.sha256 and m.plan_encoder.sha256 == src.plan_encoder.sha256
    assert (m.name, m.version) == (src.name + "-int8", src.version + "-int8")
    # the fp32 score must not pass for the int8 model's
    assert "normalized_score_mean" not in m.evaluation
    assert m.evaluation["quantized_from"]["name"] == src.name
    # everything acting depends on is unchanged
    for key in ("obs_dim", "act_dim", "context_length", "state_mean", "state_std", "rtg_scale", "max_timestep",
                "action_low", "action_high", "default_target_return", "token_layout"):
        assert getattr(m, key) == getattr(src, key), key


def test_int8_graph_quantizes_the_blocks_but_not_the_thin_layers(smoke_bundle_dir: Path, int8_dir: Path, dynamic_dir: Path) -> None:
    dims = weight_matmuls(smoke_bundle_dir / "policy.onnx")
    big = {n for n, d in dims.items() if min(d) >= 32 and not n.endswith("_MatMul")}
    g = onnx.load(str(int8_dir / "policy.onnx")).graph
    static_ops = [n.op_type for n in g.node]
    assert big and static_ops.count("MatMulIntegerToFloat") == len(big)  # each block Linear, nothing else
    # static: no per-call scale anywhere, every activation scale a constant of the file
    inits = {i.name for i in g.initializer}
    assert "DynamicQuantizeLinear" not in static_ops
    assert all(n.input[1] in inits for n in g.node if n.op_type == "QuantizeLinear")
    ops = [n.op_type for n in onnx.load(str(dynamic_dir / "policy.onnx")).graph.node]
    assert ops.count("MatMulInteger") == len(big)


@pytest.mark.parametrize("which", ["static", "dynamic"])
def test_int8_actions_close_to_fp32(smoke_bundle_dir: Path, int8_dir: Path, dynamic_dir: Path, which: str) -> None:
    fp32, int8 = load_bundle(smoke_bundle_dir), load_bundle(int8_dir if which == "static" else dynamic_dir)
    err = action_error(fp32, int8, n_windows=512)
    assert err["max_abs"] <= MAX_ABS and err["mean_abs"] <= MEAN_ABS, err
    assert err["max_abs"] > 0  # it really is a different (quantized) model
    # masking is untouched: garbage in the padding still cannot change the action
    w = bundle_windows(int8, 4, seed=3)
    w["attention_mask"][:] = 0.0
    w["attention_mask"][:, -3:] = 1.0
    other = {k: v.copy() for k, v in w.items()}
    other["states"][:, :-3] = 1e3
    other["rtg"][:, :-3] = -7.0
    np.testing.assert_array_equal(int8.act(**w), int8.act(**other))


def test_edited_int8_file_is_refused(int8_dir: Path, tmp_path: Path) -> None:
    b = tmp_path / int8_dir.name
    shutil.copytree(int8_dir, b)
    data = bytearray((b / "policy.onnx").read_bytes())
    data[-10] ^= 0xFF
    (b / "policy.onnx").write_bytes(bytes(data))
    with pytest.raises(BundleError, match=r"policy.onnx sha256 .* does not match"):
        load_bundle(b)
    # the label itself is schema-checked: only "none", "int8-static" and "int8-dynamic" exist
    m = json.loads((int8_dir / "manifest.json").read_text())
    m["policy"]["quantization"] = "int4"
    (b / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(BundleError, match=r"manifest.json is invalid: policy.quantization"):
        load_bundle(b)


def test_quantize_refuses_in_place_and_double_quantization(smoke_bundle_dir: Path, int8_dir: Path, tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="must differ"):
        quantize_bundle(smoke_bundle_dir, smoke_bundle_dir)
    with pytest.raises(ValueError, match="already int8-static"):
        quantize_bundle(int8_dir, tmp_path / "twice")
    assert not (tmp_path / "twice").exists() and not (tmp_path / "twice.partial").exists()


def _episode_actions(bundle: Bundle, seeds: list[int]) -> dict[int, np.ndarray]:
    """Each seed's actions from one lockstep rollout of these episodes (one batched call per step)."""
    from dtpro_core.envs.maze2d import make_eval_env

    m = bundle.manifest
    envs = [make_eval_env(m.env_id) for _ in seeds]
    try:
        res = run_episodes(bundle, Normalizer.from_dict(m.model_dump()), envs, seeds, m.default_target_return,
                           np.asarray(m.action_low, np.float32), np.asarray(m.action_high, np.float32), record_actions=True)
    finally:
        for e in envs:
            e.close()
    return dict(zip(seeds, res.actions))


def test_static_int8_episode_acts_the_same_alone_and_in_any_batch(int8_dir: Path) -> None:
    """An episode's static-int8 actions are bit-identical whether it runs alone or batched with any
    other episodes (real onnxruntime, real env): every step of the rollout, not just one window."""
    int8 = load_bundle(int8_dir)
    alone = {s: _episode_actions(int8, [s])[s] for s in (0, 1, 2)}
    for mix in ([0, 1, 2], [2, 7, 0, 9, 11], [1, 5]):
        together = _episode_actions(int8, mix)
        for s in set(mix) & set(alone):
            np.testing.assert_array_equal(together[s], alone[s], err_msg=f"seed {s} in batch {mix}")


def test_static_int8_window_is_batch_invariant_on_dataset_and_random_windows(smoke_bundle_dir: Path, int8_dir: Path,
                                                                               dynamic_dir: Path) -> None:
    int8, dyn = load_bundle(int8_dir), load_bundle(dynamic_dir)
    feeds = dataset_windows(load_bundle(smoke_bundle_dir), n_windows=48, batch=24) + [bundle_windows(int8, 33, seed=5)]
    for group in (1, 2, 5, 16):
        assert batch_invariance(int8, feeds, group=group)["max_abs_diff"] == 0.0, group
    # a shuffled batch: each row's action follows the row, bit for bit
    w = feeds[-1]
    perm = np.random.default_rng(0).permutation(33)
    np.testing.assert_array_equal(int8.act(**{k: v[perm] for k, v in w.items()}), int8.act(**w)[perm])
    # the dynamic copy is the contrast the static method exists for (its bound: see the next test)
    assert batch_invariance(dyn, feeds)["max_abs_diff"] <= MAX_ABS


def test_static_int8_without_its_dataset_is_refused_in_one_line(smoke_bundle_dir: Path, tmp_path: Path) -> None:
    with pytest.raises(CalibrationDataMissing, match=r"calibrates on the bundle's dataset .*--calibration-data"):
        quantize_bundle(smoke_bundle_dir, tmp_path / "q", data_dir=tmp_path / "nowhere")
    assert not (tmp_path / "q").exists() and not (tmp_path / "q.partial").exists()


def test_dtpro_export_int8_takes_its_calibration_data_from_the_flag(smoke_bundle_dir: Path, tiny_dataset_dir: Path,
                                                                    tmp_path: Path, capsys) -> None:
    """The one int8 command line: `dtpro export RUN --int8 [--calibration-data DIR]` writes NAME and NAME-int8, both scored."""
    from dtpro_cli.main import main

    run = smoke_bundle_dir.parent / "run-dtpro"  # the smoke bundle's training run (tests/conftest.py)
    base = ["export", str(run), "--name", "q-smoke", "--episodes", "1", "--int8"]
    assert main([*base, "--out", str(tmp_path / "a" / "q-smoke"), "--calibration-data", str(tmp_path / "nowhere")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: static int8 calibrates on the bundle's dataset") and len(err.splitlines()) == 1, err
    assert not (tmp_path / "a" / "q-smoke-int8").exists()
    assert main([*base, "--out", str(tmp_path / "b" / "q-smoke"), "--calibration-data", str(tiny_dataset_dir)]) == 0
    int8 = load_bundle(tmp_path / "b" / "q-smoke-int8")
    assert int8.manifest.name == "q-smoke-int8" and "normalized_score_mean" in int8.manifest.evaluation
    assert int8.manifest.evaluation["quantization"]["method"].endswith("quantize_static")


def test_int8_action_depends_on_the_batch_but_within_tolerance(smoke_bundle_dir: Path, dynamic_dir: Path) -> None:
    """Dynamic quantization scales each activation tensor by its own range, and that tensor spans the
    batch: an episode's int8 action changes (slightly) with the episodes batched beside it, while
    fp32's does not. Documented in docs/onnx.md; here it is kept within the same bound."""
    fp32, int8 = load_bundle(smoke_bundle_dir), load_bundle(dynamic_dir)
    w = bundle_windows(int8, 32, seed=7)
    def one_by_one(b: Bundle) -> np.ndarray:
        return np.concatenate([b.act(**{k: v[i : i + 1] for k, v in w.items()}) for i in range(32)])

    np.testing.assert_array_equal(fp32.act(**w), one_by_one(fp32))
    assert np.abs(int8.act(**w) - one_by_one(int8)).max() <= MAX_ABS


def test_matmul_attention_export_keeps_parity(smoke_bundle_dir: Path, tmp_path: Path) -> None:
    """The recommended export change (attention written out as matmul + softmax in policy.onnx,
    measured 8-13% faster in onnxruntime than the SDPA decomposition) computes the same actions as
    torch's default SDPA path: ≤ 1e-4 on full, first-step, short and mixed padded windows."""
    import onnxruntime as ort
    import torch

    from training.export.export import POLICY_INPUTS, export_onnx
    from training.method.models.decision_transformer import LastActionPolicy
    from training.method.torch_actor import TorchActor
    from training.method.trainer import load_run

    art = load_run(smoke_bundle_dir.parent / "run-dtpro")
    policy, k = art.policy.eval(), art.cfg.context_length
    obs, act, plan = art.dataset.obs_dim, art.dataset.act_dim, int(policy.plan_dim or 1)
    window = (torch.zeros(2, k, 1), torch.zeros(2, k, obs), torch.zeros(2, k, plan), torch.zeros(2, k, act),
              torch.zeros(2, k, dtype=torch.int64), torch.ones(2, k))
    policy.set_attn_impl("matmul")
    try:
        export_onnx(LastActionPolicy(policy, True), window, POLICY_INPUTS, ["action"], tmp_path / "policy.onnx")
    finally:
        policy.set_attn_impl("sdpa")
    sess = ort.InferenceSession(str(tmp_path / "policy.onnx"), providers=["CPUExecutionProvider"])
    ref = TorchActor(policy, None)  # act() only: the SDPA path, as trained and evaluated
    fp32 = load_bundle(smoke_bundle_dir)
    for seed, b in enumerate([1, 5, 64]):
        w = bundle_windows(fp32, b, seed)
        w["attention_mask"][0] = 0.0
        w["attention_mask"][0, -1] = 1.0  # the first step of an episode: one real step
        np.testing.assert_allclose(sess.run(None, w)[0], ref.act(**w), atol=1e-4, rtol=0)
        np.testing.assert_allclose(sess.run(None, w)[0], fp32.act(**w), atol=1e-5, rtol=0)
