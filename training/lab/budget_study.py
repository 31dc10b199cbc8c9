"""Score against policy budget: does DT-Pro's margin over DT grow with the samples the policy sees?

A budget point is a group of rows of today's default design that differs from it in ``stage2_steps``
alone (``studies/budget_medium.yaml``; the 1x point is the default itself, e.g. the main_mazes rows).
The x axis is the policy's window samples, ``stage2_steps x batch_size``, so 4,000 x 64 = 256k is the
CPU preset (about 1% of the paper's 100k x 256). Rows are grouped by numerics (bf16 / fp32) as in the
ablation tables: a bf16 row and an fp32 row are not points of one curve.

Drawn by ``dtpro results`` into docs/figures/budget-<dataset>[-fp32].png: per method, the mean over
seeds with its 95% percentile-bootstrap interval (training/lab/statistics.py), every seed as a dot, and
the number of seeds at each point. A point with one seed has no interval, and the figure says so.
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from training.lab import statistics as st
from training.lab.ablations import (
    DTPRO_ONLY,
    IGNORED,
    config_diff,
    numerics_groups,
    numerics_label,
    numerics_of,
    reference_config,
)

Row = dict[str, Any]
KEY = "stage2_steps"


def budget_points(rows: list[Row], dataset: str, preset: str = "cpu") -> dict[str, dict[str, dict[int, list[Row]]]]:
    """{numerics label: {method: {policy samples: rows}}} for the clean latest-per-seed ``rows``."""
    from training.lab.ledger import latest_per_seed

    base = reference_config(dataset, preset)
    out: dict[str, dict[str, dict[int, list[Row]]]] = {}
    mine = [r for r in latest_per_seed(rows) if r.get("dataset") == dataset and r.get("normalized_score") is not None
            and isinstance(r.get("config"), dict)]
    for numerics in numerics_groups(rows, dataset, preset):
        ref = reference_config(dataset, preset, numerics)
        label = numerics_label(numerics_of(ref, base), base)
        by_method: dict[str, dict[int, list[Row]]] = defaultdict(lambda: defaultdict(list))
        for r in mine:
            cfg, method = r["config"], r["config"].get("method")
            ignore = IGNORED | DTPRO_ONLY if method == "dt" else IGNORED
            if method not in ("dt", "dtpro") or not config_diff(cfg, ref, ignore) <= {KEY}:
                continue
            samples = int(cfg.get(KEY, ref[KEY])) * int(cfg.get("batch_size", ref["batch_size"]))
            by_method[method][samples].append(r)
        if any(len(points) >= 2 for points in by_method.values()):
            out[label] = {m: dict(p) for m, p in by_method.items()}
    return out


def draw_budget_figures(rows: list[Row], datasets: list[str], out_dir: str | Path, preset: str = "cpu") -> list[Path]:
    """One PNG per dataset and numerics with at least two budgets for one method; the paths written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir = Path(out_dir)
    written = []
    for ds in datasets:
        for label, methods in budget_points(rows, ds, preset).items():
            fig, ax = plt.subplots(figsize=(5.4, 3.6))
            single = False
            for method, name, color, dx in (("dt", "DT", "tab:gray", 0.97), ("dtpro", "DT-Pro", "tab:blue", 1.03)):
                points = methods.get(method, {})
                if not points:
                    continue
                xs = sorted(points)
                means, lo, hi = [], [], []
                for x in xs:
                    s = np.array([r["normalized_score"] for r in points[x]], dtype=float)
                    means.append(float(s.mean()))
                    if len(s) >= 2:
                        a, b = st.mean_ci(s)
                    else:
                        a = b = float(s.mean())
                        single = True
                    lo.append(means[-1] - a)
                    hi.append(b - means[-1])
                    ax.scatter([x * dx] * len(s), s, color=color, alpha=0.35, s=12)
                    ax.annotate(f"n={len(s)}", (x * dx, means[-1]), textcoords="offset points", xytext=(4, 4),
                                fontsize=7, color=color)
                ax.errorbar([x * dx for x in xs], means, yerr=[lo, hi], color=color, marker="o", capsize=3,
                            label=f"{name}: mean, 95% bootstrap CI")
            ax.set_xscale("log", base=2)
            ax.set_xlabel("policy window samples (stage-2 steps x batch)")
            ax.set_ylabel("normalized score")
            note = " (n=1: no interval)" if single else ""
            # "" is the ablation tables' reference numerics (bf16 autocast), named here for the reader
            ax.set_title(f"{ds}, {label or 'bf16'}: score vs policy budget{note}", fontsize=9)
            ax.legend(fontsize=7)
            fig.tight_layout()
            out_dir.mkdir(parents=True, exist_ok=True)
            path = out_dir / f"budget-{ds}{'-' + label.replace(', ', '-').replace(' ', '-') if label else ''}.png"
            fig.savefig(path, dpi=120)
            plt.close(fig)
            written.append(path)
    return written
