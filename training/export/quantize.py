"""int8 copies of policy bundles: writing, checking and scoring them, and measuring their error.

:func:`quantize_bundle` writes a copy of a bundle (docs/design.md, the policy bundle) whose ``policy.onnx`` is int8. Two
methods, both onnxruntime's own quantizer:

- ``"static"`` (the default, ``quantization: "int8-static"``): ``quantize_static`` in QDQ format,
  weights QInt8 with per-channel scales, activations QUInt8 with **scales fixed at export**,
  calibrated (MinMax) on windows of the bundle's own dataset (:func:`dataset_windows`), MatMul
  outputs left float; then each quantized MatMul and its bias become one onnxruntime
  ``MatMulIntegerToFloat`` (:func:`training.export.quantize_graph.fuse_int8_matmuls`). Every quantize step is a fixed elementwise
  map and the int8 products accumulate exactly in int32, so a row's result cannot depend on the
  other rows of its batch: an episode's int8 action is **bit-identical** alone and in any batch mix
  (checked at export by :func:`batch_invariance`, and in ``tests/test_quantize.py``). A server may
  batch such a bundle like an fp32 one.
- ``"dynamic"`` (``quantization: "int8-dynamic"``): ``quantize_dynamic``; no calibration, but
  ``DynamicQuantizeLinear`` scales each activation tensor by its own range, and that tensor spans
  the batch, so an episode's int8 action depends (by up to ~0.05 on the trained policy) on which
  episodes are batched with it. Kept for comparison (``benchmarks/bench_model_latency.py --int8``).

The copy is a complete bundle of its own: new sha256s, the ``quantization`` label on the quantized
files, a new name and version, and an ``evaluation`` that says it was *not* scored yet (the fp32 score
does not carry over; :func:`record_bundle_score` measures and writes the int8 one).

Which nodes are quantized, and how, is the graph passes' choice (:mod:`training.export.quantize_graph`,
measured there). The bundle's choice, measured too (``docs/onnx.md``):

- only ``policy.onnx``: the plan encoder is a 5→128→128→4 MLP whose cost is dominated by per-call
  overhead, so quantizing it adds error (in z, which every later token sees) and saves nothing;
  the plan decoder is not on the acting path.

Torch is not imported here: quantizing and scoring a bundle need only onnxruntime (and the env;
static calibration also reads the dataset).
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from dtpro_core.bundle import MANIFEST, Bundle, load_bundle, sha256_file
from dtpro_core.context_window import ContextRing, PolicyInputs
from dtpro_core.errors import UserError
from dtpro_core.manifest import Manifest
from training.export.quantize_graph import (  # noqa: F401 (re-exported: callers take every int8 name from here)
    MIN_WEIGHT_DIM,
    QUANT_LABEL,
    QUANT_OP_TYPES,
    QuantMethod,
    fuse_int8_matmuls,
    quantize_onnx,
    weight_matmuls,
)

INT8_SUFFIX = "-int8"
CALIBRATION_WINDOWS = 512  # dataset windows whose activation ranges fix the static scales
CALIBRATION_BATCH = 64


class CalibrationDataMissing(UserError, FileNotFoundError):
    """Static int8 needs the bundle's dataset (its windows fix the activation scales) and it is not there."""


def dataset_windows(bundle: Bundle, data_dir: str | Path | None = None, n_windows: int = CALIBRATION_WINDOWS,
                    batch: int = CALIBRATION_BATCH, seed: int = 0) -> list[dict[str, np.ndarray]]:
    """Policy feeds from the bundle's own dataset: ``n_windows`` left-padded K-step windows, in batches.

    Each window is what the server holds at some step t of a dataset episode: the normalized states,
    scaled returns-to-go and (DT-Pro) the bundle's own plans z of steps t-K+1..t, the actions before
    t (the action slot of step t is 0, not yet chosen), zeros and mask 0 before the episode start.
    Built as the server builds it (the earlier steps pushed into a :mod:`dtpro_core.context_window`
    ring, the window written by ``PolicyInputs.write``) with the bundle's features (``Bundle.normalizer``,
    ``Bundle.plan``), so the calibrated ranges are those the served model sees. ``data_dir`` defaults
    to the training config's; the dataset is found by the manifest's ``dataset_id``.
    """
    from training.data.errors import DatasetError
    from training.data.loading import load_dataset

    m = bundle.manifest
    where = Path(data_dir) if data_dir is not None else Path(str(m.training_config.get("data_dir", "datasets")))
    try:
        layout = m.layout()  # a dict-observation bundle calibrates on the keys it was trained on
        ds = load_dataset(m.dataset_id, where, obs_keys=list(layout.keys) if layout is not None else None)
    except DatasetError as exc:
        raise CalibrationDataMissing(f"static int8 calibrates on the bundle's dataset {m.dataset_id!r}: {exc} "
                                     "(pass its folder: dtpro export --int8 --calibration-data DIR, or quantize dynamically: "
                                     "dtpro export --int8 --int8-method dynamic)") from None
    norm = bundle.normalizer
    states = norm.states(ds.observations)
    rtg = norm.rtg(ds.returns_to_go())
    starts, ends = ds.episode_bounds()
    ep_start = np.repeat(starts, ends - starts)
    t_in_ep = np.minimum(np.arange(ds.n_steps) - ep_start, m.max_timestep - 1)
    width = max(m.plan_dim, 1)
    plans = np.zeros((ds.n_steps, width), np.float32)
    if m.plan_dim:
        for i in range(0, ds.n_steps, 4096):
            plans[i : i + 4096] = bundle.plan(states[i : i + 4096], rtg[i : i + 4096, None], t_in_ep[i : i + 4096])
    actions = ds.actions.astype(np.float32)
    rng = np.random.default_rng(seed)
    k = m.context_length
    feeds = []
    for lo in range(0, n_windows, batch):
        end = rng.integers(0, ds.n_steps, size=min(batch, n_windows - lo))
        inputs = PolicyInputs(len(end), k, m.obs_dim, m.act_dim, width)
        for r, t in enumerate(end):
            # the episode's steps before t, replayed into a ring as the server commits them
            ring = ContextRing(k, m.obs_dim, m.act_dim, width)
            for j in range(max(ep_start[t], t - (k - 1)), t):
                ring.push(rtg[j], states[j], plans[j], t_in_ep[j])
                ring.set_last_action(actions[j])
            inputs.write(r, ring, rtg[t], states[t], plans[t], t_in_ep[t])
        feeds.append(inputs.feeds())
    return feeds


def batch_invariance(bundle: Bundle, feeds: Sequence[dict[str, np.ndarray]], group: int = 7) -> dict[str, Any]:
    """Whether each row's action is bit-identical alone, in its full batch and in batches of ``group``.

    Returns the worst |Δ| found and the row count; 0.0 means batch-invariant on this CPU and these
    windows (static int8 and fp32: yes; dynamic int8: no).
    """
    worst, rows = 0.0, 0
    for w in feeds:
        n = next(iter(w.values())).shape[0]
        full = bundle.act(**w)
        alone = np.concatenate([bundle.act(**{k: v[i : i + 1] for k, v in w.items()}) for i in range(n)])
        mixed = np.concatenate([bundle.act(**{k: v[i : i + group] for k, v in w.items()}) for i in range(0, n, group)])
        worst = max(worst, float(np.abs(full - alone).max()), float(np.abs(full - mixed).max()))
        rows += n
    return {"max_abs_diff": worst, "rows": rows, "batch_invariant": worst == 0.0, "group": group}


def quantize_bundle(
    src_dir: str | Path,
    dst_dir: str | Path,
    name: str | None = None,
    *,
    method: QuantMethod = "static",
    data_dir: str | Path | None = None,
    calibration_windows: int = CALIBRATION_WINDOWS,
    files: Sequence[str] = ("policy",),
    op_types: Sequence[str] | None = QUANT_OP_TYPES,
    min_weight_dim: int = MIN_WEIGHT_DIM,
    per_channel: bool = True,
    preprocess: bool = False,
) -> Path:
    """Write ``dst_dir`` (replacing it): a verified int8 copy of the bundle at ``src_dir``.

    ``method``: ``"static"`` (batch-invariant, calibrated on ``calibration_windows`` windows of the
    bundle's dataset found in ``data_dir``, default the training config's) or ``"dynamic"``.
    ``files`` names the manifest entries to quantize (``policy``, ``plan_encoder``, ``plan_decoder``);
    the others are copied unchanged and stay ``quantization: "none"``. ``name`` defaults to the
    source's name + ``-int8``; the version becomes ``<source version>-int8`` so a client that caches
    by (name, version) never confuses the two. The copy is checked with :func:`load_bundle` before it
    replaces ``dst_dir``, so a half-written bundle is never left where a server would find it; a
    static copy is also checked to be batch-invariant (bit-exact) on its calibration windows.
    """
    src, dst = Path(src_dir), Path(dst_dir)
    if src.resolve() == dst.resolve():
        raise ValueError("quantize_bundle: dst_dir must differ from src_dir (the fp32 bundle is kept)")
    if method not in QUANT_LABEL:
        raise ValueError(f"quantize_bundle: method must be static|dynamic, got {method!r}")
    fp32 = load_bundle(src)  # refuse to derive anything from a bundle that does not verify
    raw = json.loads((src / MANIFEST).read_text())
    for key in files:
        spec = raw.get(key)
        if spec is None:
            raise ValueError(f"quantize_bundle: {src} has no {key!r} file to quantize")
        if spec.get("quantization", "none") != "none":
            raise ValueError(f"quantize_bundle: {src}/{spec['file']} is already {spec['quantization']}")
    # the policy's feeds; a quantized plan encoder (not the default) is calibrated on the dataset states
    feeds = dataset_windows(fp32, data_dir, calibration_windows) if method == "static" else None
    tmp = dst.with_name(dst.name + ".partial")
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(src, tmp)
    try:
        for key in files:
            spec = raw[key]
            path = tmp / spec["file"]
            quantize_onnx(src / spec["file"], path, method=method, calibration=_calibration_for(key, fp32, feeds),
                          op_types=op_types, min_weight_dim=min_weight_dim, per_channel=per_channel, preprocess=preprocess)
            spec["sha256"] = sha256_file(path)
            spec["quantization"] = QUANT_LABEL[method]
        source = {"name": raw["name"], "version": raw["version"], "evaluation": raw.get("evaluation", {})}
        raw["name"] = name or raw["name"] + INT8_SUFFIX
        raw["version"] = raw["version"] + INT8_SUFFIX
        quant: dict[str, Any] = {
            "method": f"onnxruntime.quantization.quantize_{method}",
            "weight_type": "QInt8",
            "files": list(files),
            "op_types": list(op_types) if op_types is not None else "default",
            "min_weight_dim": min_weight_dim,
            "per_channel": per_channel,
            "preprocess": preprocess,
        }
        if method == "static":
            quant |= {"format": "QDQ, MatMul outputs float, MatMul+bias fused to com.microsoft.MatMulIntegerToFloat",
                      "activation_type": "QUInt8", "calibrate_method": "MinMax",
                      "calibration": f"{calibration_windows} windows of dataset {fp32.manifest.dataset_id!r}, seed 0"}
        raw["evaluation"] = {
            "status": "not evaluated (int8 copy; see quantized_from for the fp32 score)",
            "quantized_from": source,
            "quantization": quant,
        }
        Manifest.model_validate(raw)
        (tmp / MANIFEST).write_text(json.dumps(raw, indent=2) + "\n")
        int8 = load_bundle(tmp)  # hashes, names and shapes check out
        if feeds is not None:
            # the property the label promises, checked on this CPU before the bundle is published
            inv = batch_invariance(int8, feeds[:2])
            if not inv["batch_invariant"]:
                raise RuntimeError(f"quantize_bundle: static int8 {tmp.name} is not batch-invariant on this CPU "
                                   f"(max |Δ| {inv['max_abs_diff']:.3g} over {inv['rows']} rows); not published")
            raw["evaluation"]["quantization"]["batch_invariance_checked"] = inv
            (tmp / MANIFEST).write_text(json.dumps(raw, indent=2) + "\n")
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)  # never leave a half-made bundle behind
        raise
    shutil.rmtree(dst, ignore_errors=True)
    tmp.replace(dst)
    return dst


def _calibration_for(key: str, fp32: Bundle, feeds: list[dict[str, np.ndarray]] | None) -> list[dict[str, np.ndarray]] | None:
    """The calibration feeds of one bundle file: the policy's windows, or the plan encoder's inputs."""
    if feeds is None or key == "policy":
        return feeds
    if key == "plan_encoder":
        with_t = fp32.manifest.plan_query != "paper"  # a value-based query's encoder takes the timestep too
        return [{"states": w["states"][:, -1], "rtg": w["rtg"][:, -1], **({"timesteps": w["timesteps"][:, -1]} if with_t else {})}
                for w in feeds]
    raise ValueError(f"quantize_bundle: static int8 of {key!r} is not supported (only policy, plan_encoder)")


# ---------------------------------------------------------------------------- measuring an int8 copy


def random_windows(
    batch: int, context_length: int, obs_dim: int, act_dim: int, plan_dim: int, max_timestep: int, seed: int = 0
) -> dict[str, np.ndarray]:
    """Left-padded random windows: row i has a random number (1..K) of real steps, garbage before.

    States, RTG and plans are standard normal (the scale of normalized inputs), actions uniform in
    [-1, 1]; padding is filled too, so a difference in masking would show.
    """
    rng = np.random.default_rng(seed)
    b, k = batch, context_length
    w = {
        "rtg": rng.normal(size=(b, k, 1)).astype(np.float32),
        "states": rng.normal(size=(b, k, obs_dim)).astype(np.float32),
        "plans": rng.normal(size=(b, k, max(plan_dim, 1))).astype(np.float32),
        "actions": rng.uniform(-1, 1, size=(b, k, act_dim)).astype(np.float32),
        "timesteps": rng.integers(0, max_timestep, size=(b, k)).astype(np.int64),
        "attention_mask": np.zeros((b, k), np.float32),
    }
    for i, v in enumerate(rng.integers(1, k + 1, size=b)):
        w["attention_mask"][i, k - v :] = 1.0
    return w


def bundle_windows(bundle: Bundle, batch: int, seed: int = 0) -> dict[str, np.ndarray]:
    """:func:`random_windows` of the bundle's shapes."""
    m = bundle.manifest
    return random_windows(batch, m.context_length, m.obs_dim, m.act_dim, m.plan_dim, m.max_timestep, seed)


def action_error(a: Bundle, b: Bundle, n_windows: int = 1024, batch: int = 64, seed: int = 0) -> dict[str, float]:
    """Max and mean |a.act − b.act| over ``n_windows`` random windows (see :func:`random_windows`)."""
    diffs = []
    for i in range(0, n_windows, batch):
        w = bundle_windows(a, min(batch, n_windows - i), seed + i)
        diffs.append(np.abs(a.act(**w) - b.act(**w)).ravel())
    d = np.concatenate(diffs)
    return {"max_abs": float(d.max()), "mean_abs": float(d.mean()), "p99_abs": float(np.quantile(d, 0.99)), "n_windows": n_windows}


def bundle_score(actor: Any, bundle: Bundle, n_episodes: int, eval_seed: int | None = None) -> dict[str, Any]:
    """Normalized score of ``actor`` on the bundle's evaluation env with the bundle's seeds and target.

    Reference scores come from the bundle's (or its fp32 source's) recorded evaluation, so no
    dataset is needed; the seeds default to the training config's ``eval_seed`` (as ``dtpro export``).
    """
    from training.method.evaluate import evaluate_actor

    m = bundle.manifest
    ev = m.evaluation.get("quantized_from", {}).get("evaluation", m.evaluation)
    refs = (float(ev["ref_min_score"]), float(ev["ref_max_score"])) if "ref_min_score" in ev else None
    seed = int(m.training_config.get("eval_seed", 1000)) if eval_seed is None else eval_seed
    out, _ = evaluate_actor(
        actor, bundle.normalizer, m.eval_env_id(), n_episodes, seed, m.default_target_return, refs,
        progress_label="scoring the int8 bundle (onnxruntime)",
    )
    out.pop("returns", None)
    return out


def record_bundle_score(bundle_dir: str | Path, n_episodes: int = 100, command: str = "") -> dict[str, Any]:
    """Score the bundle with onnxruntime and write the result into its manifest's ``evaluation``.

    The manifest changes but no ONNX file does, so the hashes stay valid; the quantization details
    recorded by :func:`quantize_bundle` are kept next to the score.
    """
    root = Path(bundle_dir)
    bundle = load_bundle(root)
    ev = bundle_score(bundle, bundle, n_episodes)
    ev["runtime"] = "onnxruntime"
    ev["command"] = command
    raw = json.loads((root / MANIFEST).read_text())
    old = raw.get("evaluation", {})
    ev.update({k: old[k] for k in ("quantized_from", "quantization") if k in old})
    raw["evaluation"] = ev
    Manifest.model_validate(raw)
    (root / MANIFEST).write_text(json.dumps(raw, indent=2) + "\n")
    return ev
