"""int8 bundles (training.quantize): a verified, honestly labelled copy whose actions stay close to fp32.

Tolerances come from measurement (docs/onnx.md, ``benchmarks/bench_model_latency.py --quant``): on the
trained maze2d-umaze-dense policy the recommended recipe's largest action error was 0.051 over 1,024
random windows (0.055 with per-tensor scales) and 0.037 on on-policy windows, with a mean of 0.005
(actions are tanh-bounded to [-1, 1]); its score did not move beyond episode noise (19.55 → 19.85). The smoke bundle here is barely trained, so
its errors are far smaller; the bounds below are the trained model's, so they hold for both.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import onnx
import pytest

from dtpro_core.bundle import Bundle, BundleError, load_bundle
from training.quantize import action_error, bundle_windows, quantize_bundle, weight_matmuls

MAX_ABS = 0.08  # worst case over random windows: measured 0.051-0.055, plus margin
MEAN_ABS = 0.01  # measured 0.005


@pytest.fixture(scope="module")
def int8_dir(smoke_bundle_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return quantize_bundle(smoke_bundle_dir, tmp_path_factory.mktemp("int8") / "dtpro-smoke-int8")


def test_int8_bundle_loads_verified_and_says_int8(smoke_bundle_dir: Path, int8_dir: Path) -> None:
    fp32, int8 = load_bundle(smoke_bundle_dir), load_bundle(int8_dir)  # load_bundle checks every sha256
    m, src = int8.manifest, fp32.manifest
    assert m.policy.quantization == "int8-dynamic"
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


def test_int8_graph_quantizes_the_blocks_but_not_the_thin_layers(smoke_bundle_dir: Path, int8_dir: Path) -> None:
    ops = [n.op_type for n in onnx.load(str(int8_dir / "policy.onnx")).graph.node]
    dims = weight_matmuls(smoke_bundle_dir / "policy.onnx")
    big = {n for n, d in dims.items() if min(d) >= 32 and not n.endswith("_MatMul")}
    assert big and ops.count("MatMulInteger") == len(big)  # each block Linear, nothing else


def test_int8_actions_close_to_fp32(smoke_bundle_dir: Path, int8_dir: Path) -> None:
    fp32, int8 = load_bundle(smoke_bundle_dir), load_bundle(int8_dir)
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
    # the label itself is schema-checked: only "none" and "int8-dynamic" exist
    m = json.loads((int8_dir / "manifest.json").read_text())
    m["policy"]["quantization"] = "int4"
    (b / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(BundleError, match=r"manifest.json is invalid: policy.quantization"):
        load_bundle(b)


def test_quantize_refuses_in_place_and_double_quantization(smoke_bundle_dir: Path, int8_dir: Path, tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="must differ"):
        quantize_bundle(smoke_bundle_dir, smoke_bundle_dir)
    with pytest.raises(ValueError, match="already int8-dynamic"):
        quantize_bundle(int8_dir, tmp_path / "twice")
    assert not (tmp_path / "twice").exists() and not (tmp_path / "twice.partial").exists()


def test_int8_action_depends_on_the_batch_but_within_tolerance(smoke_bundle_dir: Path, int8_dir: Path) -> None:
    """Dynamic quantization scales each activation tensor by its own range, and that tensor spans the
    batch: an episode's int8 action changes (slightly) with the episodes batched beside it, while
    fp32's does not. Documented in docs/onnx.md; here it is kept within the same bound."""
    fp32, int8 = load_bundle(smoke_bundle_dir), load_bundle(int8_dir)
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

    from training.export import POLICY_INPUTS, export_onnx
    from training.models.decision_transformer import LastActionPolicy
    from training.torch_actor import TorchActor
    from training.trainer import load_run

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
