"""The ONNX graph passes of int8 (:mod:`training.export.quantize` applies them to a bundle's files).

:func:`quantize_onnx` quantizes one ONNX file with onnxruntime's own quantizer, ``"static"`` (QDQ,
activation scales calibrated and fixed in the file, then :func:`fuse_int8_matmuls`) or ``"dynamic"``
(scales per call); :func:`weight_matmuls` picks the nodes it quantizes.

Choices, each measured (numbers and commands in ``docs/onnx.md``; ``benchmarks/bench_model_latency.py
--quant`` / ``--int8`` rerun them):

- only the transformer blocks' Linear layers (MatMul with a weight of at least 32×32, see
  :func:`weight_matmuls`): that is where the time goes. The thin layers (token embeddings with 1–4
  inputs, the 2-output action head) cost nothing, and quantizing them multiplied the worst-case
  action error by 2.5–3.5 (random windows 0.18 vs 0.051); ORT's default op set also takes the
  timestep ``Gather``.
- per-channel weight scales (``per_channel=True``): the same graph and speed as per-tensor, and a
  smaller error on the trained policy.
- no ``quant_pre_process``: its symbolic shape inference and folding produced the same quantized
  graph (same ops, same actions to the bit) for these exports, which already carry full shapes.

Torch-free: onnx and onnxruntime only, imported inside the functions.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np

QUANT_OP_TYPES: tuple[str, ...] = ("MatMul",)
MIN_WEIGHT_DIM = 32  # thinner weights (token embeddings, action head) stay fp32: error, no speed
QuantMethod = Literal["static", "dynamic"]
QUANT_LABEL: dict[str, str] = {"static": "int8-static", "dynamic": "int8-dynamic"}


def weight_matmuls(path: str | Path) -> dict[str, tuple[int, int]]:
    """``{node name: (inner, outer) weight dims}`` of the MatMul/Gemm nodes with a constant weight.

    The dims tell the transformer's Linear layers (embed_dim × 3·/1·/4·embed_dim) from the token
    embeddings (inner dim 1, obs_dim, act_dim or plan_dim) and the action head (outer dim act_dim).
    Those thin ones cost next to nothing, so int8 saves nothing there, while on the trained maze2d
    policy the embeddings' int8 error was as large as all the blocks' together.
    Activation×activation MatMuls (attention scores and values) are not listed: dynamic
    quantization leaves them fp32 anyway.

    A Gemm is listed twice, also as ``<name>_MatMul``: ``quantize_dynamic`` first rewrites every
    Gemm into MatMul + Add under that name, and selects nodes by the rewritten name.
    """
    import onnx

    model = onnx.load(str(path))
    shapes = {i.name: list(i.dims) for i in model.graph.initializer}
    out: dict[str, tuple[int, int]] = {}
    for node in model.graph.node:
        if node.op_type not in ("MatMul", "Gemm") or len(node.input) < 2 or node.input[1] not in shapes:
            continue
        dims = shapes[node.input[1]]
        if len(dims) != 2:
            continue
        trans_b = node.op_type == "Gemm" and any(a.name == "transB" and a.i == 1 for a in node.attribute)
        inner, outer = (dims[1], dims[0]) if trans_b else (dims[0], dims[1])
        out[node.name] = (int(inner), int(outer))
        if node.op_type == "Gemm":
            out[node.name + "_MatMul"] = (int(inner), int(outer))
    return out


def quantize_onnx(
    src: str | Path,
    dst: str | Path,
    *,
    method: QuantMethod = "static",
    calibration: Iterable[dict[str, np.ndarray]] | None = None,
    op_types: Sequence[str] | None = QUANT_OP_TYPES,
    min_weight_dim: int = MIN_WEIGHT_DIM,
    per_channel: bool = True,
    preprocess: bool = False,
) -> Path:
    """int8 quantization of one ONNX file (weights QInt8); ``op_types=None`` = ORT's default set.

    ``method="static"``: QDQ ``quantize_static``, activation scales calibrated (MinMax) on the
    ``calibration`` feeds (required) and fixed in the file, so results do not depend on the batch.
    ``method="dynamic"``: ``quantize_dynamic``, activation scales computed per call over the batch.
    Only MatMul/Gemm nodes whose constant weight is at least ``min_weight_dim`` wide in both dims
    are quantized (0 = every node of ``op_types``): see :func:`weight_matmuls`.
    ``preprocess`` runs ``quant_pre_process`` (shape inference + ORT basic optimizations) first,
    as onnxruntime recommends; it is kept optional because for our exports it changes nothing.
    """
    from onnxruntime.quantization import QuantType

    if method not in QUANT_LABEL:
        raise ValueError(f"quantize_onnx: method must be static|dynamic, got {method!r}")
    src, dst = Path(src), Path(dst)
    model_in = src
    if preprocess:
        from onnxruntime.quantization.shape_inference import quant_pre_process

        model_in = dst.with_suffix(".pre.onnx")
        quant_pre_process(str(src), str(model_in))
    nodes = None
    if min_weight_dim > 0:  # chosen on the graph that is quantized: pre-processing may rename nodes
        nodes = [n for n, dims in weight_matmuls(model_in).items() if min(dims) >= min_weight_dim]
        if not nodes:
            raise ValueError(f"quantize_onnx: {src.name} has no weight of at least {min_weight_dim}x{min_weight_dim}")
    common = {"op_types_to_quantize": list(op_types) if op_types is not None else None, "nodes_to_quantize": nodes,
              "per_channel": per_channel, "weight_type": QuantType.QInt8}
    if method == "dynamic":
        from onnxruntime.quantization import quantize_dynamic

        quantize_dynamic(str(model_in), str(dst), **common)
    else:
        from onnxruntime.quantization import CalibrationMethod, QuantFormat, quantize_static

        if calibration is None:
            raise ValueError("quantize_onnx: static quantization needs calibration feeds")
        # MatMul outputs stay float (no requantization after each Linear: less error, and no Q/DQ pass)
        quantize_static(str(model_in), str(dst), _FeedReader(calibration), quant_format=QuantFormat.QDQ,
                        activation_type=QuantType.QUInt8, calibrate_method=CalibrationMethod.MinMax,
                        extra_options={"OpTypesToExcludeOutputQuantization": ["MatMul"]}, **common)
        fuse_int8_matmuls(dst)
    if preprocess:
        model_in.unlink(missing_ok=True)
    return dst


def fuse_int8_matmuls(path: str | Path) -> int:
    """Rewrite each ``DequantizeLinear(x_q) · DequantizeLinear(W_q) [+ bias]`` of a static QDQ graph into one
    onnxruntime ``com.microsoft.MatMulIntegerToFloat(x_q, W_q, scales, zero points, bias)``; returns the count.

    onnxruntime fuses the MatMul itself at load, but leaves the bias ``Add`` as a separate pass over the
    activations; folded in, the static graph runs as fast as the dynamic one (measured: 0.81–0.86× fp32
    on the trained bundle vs 0.90–0.95× unfused, docs/onnx.md). The arithmetic is the same
    (bit-identical outputs); the file then needs onnxruntime, which every bundle does anyway.
    """
    import onnx
    from onnx import helper

    model = onnx.load(str(path))
    g = model.graph
    inits = {i.name for i in g.initializer}
    producer = {o: n for n in g.node for o in n.output}
    consumers: dict[str, list[Any]] = {}
    for n in g.node:
        for i in n.input:
            consumers.setdefault(i, []).append(n)
    drop: set[int] = set()
    fused: dict[int, Any] = {}
    for n in g.node:
        if n.op_type != "MatMul":
            continue
        a, w = producer.get(n.input[0]), producer.get(n.input[1])
        if a is None or w is None or a.op_type != "DequantizeLinear" or w.op_type != "DequantizeLinear" or w.input[0] not in inits:
            continue
        inputs, out = [a.input[0], w.input[0], a.input[1], w.input[1], a.input[2], w.input[2]], n.output[0]
        after = consumers.get(out, [])
        if len(after) == 1 and after[0].op_type == "Add":
            bias = [i for i in after[0].input if i != out]
            if len(bias) == 1 and bias[0] in inits:
                inputs.append(bias[0])
                out = after[0].output[0]
                drop.add(id(after[0]))
        fused[id(n)] = helper.make_node("MatMulIntegerToFloat", inputs, [out], name=n.name + "_int8", domain="com.microsoft")
        drop.add(id(w))
    for n in g.node:  # an activation DequantizeLinear goes once no un-fused node reads it
        if n.op_type == "DequantizeLinear" and id(n) not in drop:
            readers = consumers.get(n.output[0], [])
            if readers and all(id(r) in fused for r in readers):
                drop.add(id(n))
    nodes = [fused.get(id(n), n) for n in g.node if id(n) not in drop]
    del g.node[:]
    g.node.extend(nodes)
    if not any(o.domain == "com.microsoft" for o in model.opset_import):
        model.opset_import.append(helper.make_opsetid("com.microsoft", 1))
    onnx.save(model, str(path))
    return len(fused)


class _FeedReader:
    """onnxruntime's ``CalibrationDataReader`` protocol (``get_next`` → a feed dict, or None at the end)."""

    def __init__(self, feeds: Iterable[dict[str, np.ndarray]]) -> None:
        self._it = iter(feeds)

    def get_next(self) -> dict[str, np.ndarray] | None:
        return next(self._it, None)
