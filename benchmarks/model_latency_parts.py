"""The measuring parts of ``benchmarks/bench_model_latency.py`` that no other code uses.

:class:`ShadowActor` measures the int8 error on the on-policy windows an fp32 rollout sees;
:func:`optimize_policy_onnx` runs the offline transformer fusions that docs/onnx.md found not worth
using on our exports, kept here so that the claim can be re-checked on a new model or runtime.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dtpro_core.bundle import Bundle


class ShadowActor:
    """Acts with ``primary`` and records how far ``shadow`` is from it on the very same windows.

    Comparing two rollouts' actions is meaningless once the trajectories diverge; this measures the
    error on the on-policy windows the served model actually sees.
    """

    def __init__(self, primary: Bundle, shadow: Bundle) -> None:
        self.primary, self.shadow = primary, shadow
        self.context_length = primary.context_length
        self.max_timestep = primary.max_timestep
        self.plan_dim = primary.plan_dim
        self.diffs: list[np.ndarray] = []

    def plan(self, states_norm: np.ndarray, rtg_scaled: np.ndarray, timesteps: np.ndarray | None = None) -> np.ndarray:
        return self.primary.plan(states_norm, rtg_scaled, timesteps)

    def act(self, rtg, states, plans, actions, timesteps, attention_mask) -> np.ndarray:
        args = (rtg, states, plans, actions, timesteps, attention_mask)
        out = self.primary.act(*args)
        self.diffs.append(np.abs(out - self.shadow.act(*args)).ravel())
        return out

    def summary(self) -> dict[str, float]:
        d = np.concatenate(self.diffs)
        return {"max_abs": float(d.max()), "mean_abs": float(d.mean()), "p99_abs": float(np.quantile(d, 0.99)), "n_actions": int(d.size)}


def optimize_policy_onnx(src: str | Path, dst: str | Path, *, embed_dim: int = 0, n_heads: int = 0, method: str = "onnxscript") -> Path:
    """Offline transformer fusions for ``policy.onnx`` (onnxruntime-specific ``com.microsoft`` ops).

    ``method="onnxscript"``: ``onnxscript.rewriter.ort_fusions.optimize_for_ort``, the fusion pass
    written for torch's dynamo exports. On ours it turns each attention (the SDPA decomposition)
    into ``MultiHeadAttention`` and residual Add + LayerNormalization into
    ``SkipLayerNormalization``.
    ``method="ort-transformers"``: ``onnxruntime.transformers.optimizer.optimize_model`` (model type
    "bert", ``n_heads``/``embed_dim`` given): on our export it only finds the SkipLayerNormalizations;
    its attention patterns are those of the older TorchScript exporter.
    Measured in ``benchmarks/bench_model_latency.py --graph``: neither is worth using on our exports
    (see ``docs/onnx.md``).
    """
    src, dst = Path(src), Path(dst)
    if method == "onnxscript":
        import onnx_ir as ir
        from onnxscript.rewriter.ort_fusions import optimize_for_ort

        model, _counts = optimize_for_ort(ir.load(str(src)))
        ir.save(model, str(dst))
    elif method == "ort-transformers":
        from onnxruntime.transformers.optimizer import optimize_model

        # opt_level=0: leave the runtime fusions to the session, so the file stays portable
        model = optimize_model(str(src), model_type="bert", num_heads=n_heads, hidden_size=embed_dim, opt_level=0)
        model.save_model_to_file(str(dst))
    else:
        raise ValueError(f"optimize_policy_onnx: method must be onnxscript|ort-transformers, got {method!r}")
    return dst
