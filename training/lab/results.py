"""What ``dtpro results`` generates from the ledger: the README's headline table and docs/results.md.

The headline is the *default design* per dataset: today's default config at the CPU preset in fp32
(``bf16=false``), DT against DT-Pro, with the statistics of :mod:`training.lab.statistics`. It follows
the config code: when a default changes, the variant hash changes, and rows of the old default move
out of the headline into docs/results.md (every variant, the ablation studies, the figures).

Rows from uncommitted trees (``git_rev`` ending in ``-dirty``) are in no generated table's
statistics; every table says how many it left out.
"""

from __future__ import annotations

import functools
import os
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from training.config import ConfigError, build_config
from training.lab import statistics as st
from training.lab.ablations import DTPRO_ONLY, IGNORED, _full, draw_figures, render_ablations, study_of
from training.lab.ledger import LEGACY_DESIGN, latest_per_seed, mean_pm

Row = dict[str, Any]

PRESET = "cpu"
# fp32: the numerics every machine trains the same way, without emulation (bf16 "auto" resolves per
# machine). The bf16 seeds of the same design are another variant and are in docs/results.md.
DEFAULT_OVERRIDES = ("bf16=false",)
METHODS = ("dt", "dtpro")
MIN_SEEDS = 2  # per method, for a headline row (an interval needs a spread)


# ----------------------------------------------------------------------------- which rows
def is_dirty(row: Row) -> bool:
    return str(row.get("git_rev", "")).endswith("-dirty")


def split_clean(rows: Sequence[Row]) -> tuple[list[Row], list[Row]]:
    """(rows from committed trees, rows from uncommitted ones)."""
    return [r for r in rows if not is_dirty(r)], [r for r in rows if is_dirty(r)]


def default_variant(dataset: str, method: str, extra: Sequence[str] = ()) -> str | None:
    """The variant (config hash without the seed) of today's default design for this dataset, with
    ``extra`` ``key=value`` overrides on top (e.g. a budget); None where no such config resolves."""
    try:
        cfg = build_config(dataset=dataset, preset=PRESET, method=method, overrides=[*DEFAULT_OVERRIDES, *extra])
    except (ConfigError, ValueError):
        return None
    return cfg.hash(include_seed=False)


@functools.lru_cache(maxsize=256)
def _compare(x: tuple[float, ...], y: tuple[float, ...]) -> st.Comparison:
    return st.compare(x, y)


def compare(x: Sequence[float], y: Sequence[float]) -> st.Comparison:
    """st.compare, remembered: one ``dtpro results`` shows the same comparison in several tables and a
    figure, and each costs ~1 s of bootstrap (deterministic, so the cache changes no digit)."""
    return _compare(tuple(map(float, x)), tuple(map(float, y)))


def _scores(rows: Sequence[Row]) -> np.ndarray:
    return np.array([r["normalized_score"] for r in rows], dtype=float)


def _by_seed(rows: Sequence[Row]) -> list[Row]:
    return sorted(rows, key=lambda r: r.get("seed", 0))


@dataclass
class HeadlineRow:
    dataset: str
    variants: dict[str, str]  # method -> variant
    dt: list[Row]
    dtpro: list[Row]
    comparison: st.Comparison  # DT-Pro (x) vs DT (y)


def headline(clean: Sequence[Row]) -> list[HeadlineRow]:
    """One row per dataset whose default DT and DT-Pro both have >= MIN_SEEDS clean seeds."""
    rows = [r for r in latest_per_seed(list(clean)) if r.get("normalized_score") is not None]
    out = []
    for ds in sorted({str(r.get("dataset")) for r in rows}):
        variants = {m: default_variant(ds, m) for m in METHODS}
        if None in variants.values():
            continue
        picked = {m: _by_seed([r for r in rows if r.get("dataset") == ds and r.get("variant") == v])
                  for m, v in variants.items()}
        if all(len(p) >= MIN_SEEDS for p in picked.values()):
            out.append(HeadlineRow(ds, variants, picked["dt"], picked["dtpro"],
                                   compare(_scores(picked["dtpro"]), _scores(picked["dt"]))))
    return out


def study_datasets(clean: Sequence[Row]) -> list[str]:
    """The datasets with at least one ablation-study row (whose study tables docs/results.md shows)."""

    return sorted({str(r["dataset"]) for r in clean if study_of(r)})


# ------------------------------------------------------------------------ DT counterparts
def _shared(cfg: dict[str, Any]) -> dict[str, Any]:
    """The settings DT and DT-Pro share (their budgets, data, numerics), keys a row predates filled in."""
    return {k: v for k, v in _full(cfg).items() if k not in IGNORED | DTPRO_ONLY}


def dt_counterpart(dtpro_rows: Sequence[Row], groups: dict[tuple[str, str, str], list[Row]]) -> tuple[str, str, str] | None:
    """The DT group trained like this DT-Pro group in every setting DT reads, or None.

    Where several match (DT rows whose DT-Pro-only keys differ, which DT never reads), the one with the
    fewest differing keys overall, then the one with more seeds.
    """
    ref = dtpro_rows[-1]
    mine, full = _shared(ref.get("config", {})), _full(ref.get("config", {}))
    best: tuple[tuple[int, int, str], tuple[str, str, str]] | None = None
    for key, rs in groups.items():
        if key[0] != ref.get("dataset") or key[1] != "dt":
            continue
        theirs = rs[-1].get("config", {})
        if _shared(theirs) != mine:
            continue
        other = _full(theirs)
        n_diff = sum(full.get(k) != other.get(k) for k in set(full) | set(other) if k not in IGNORED)
        rank = (n_diff, -len(rs), key[2])
        if best is None or rank < best[0]:
            best = (rank, key)
    return best[1] if best else None


# ------------------------------------------------------------------------------ formatting
def _num(v: float, signed: bool = False) -> str:
    return f"{v:+.1f}" if signed else f"{v:.1f}"


def _ci(lo: float, hi: float, signed: bool = False, digits: int = 1) -> str:
    f = f"{{:{'+' if signed else ''}.{digits}f}}"
    return f"[{f.format(lo)}, {f.format(hi)}]"


def fmt_p(p: float) -> str:
    if not np.isfinite(p):
        return "—"
    return "< 0.001" if p < 0.001 else f"{p:.3f}"


def _z_check(rows: Sequence[Row]) -> str:
    """Zeroed / shuffled-z means and how many seeds score above both with their real z."""
    checked = [r for r in rows if r.get("normalized_score_zeroed_z") is not None
               and r.get("normalized_score_shuffled_z") is not None]
    if not checked:
        return "—"
    used = sum(r["normalized_score"] > max(r["normalized_score_zeroed_z"], r["normalized_score_shuffled_z"]) for r in checked)
    zeroed = mean_pm([r["normalized_score_zeroed_z"] for r in checked])
    shuffled = mean_pm([r["normalized_score_shuffled_z"] for r in checked])
    return f"{zeroed} / {shuffled} ({used}/{len(checked)})"


def _commits(rows: Sequence[Row]) -> str:
    return ", ".join(sorted({str(r.get("git_rev", "?")) for r in rows}))


def comparison_cells(c: st.Comparison) -> list[str]:
    """DT-Pro − DT [95% CI], Welch p, P(DT-Pro > DT) [95% CI]."""
    return [f"{_num(c.difference, True)} {_ci(*c.difference_ci, signed=True)}", fmt_p(c.welch_p),
            f"{c.p_improvement:.2f} {_ci(*c.p_improvement_ci, digits=2)}"]


# What the statistics columns are, shared by the headline's note and the every-variant table's.
STATISTICS_NOTE = (
    f"- **Intervals**: 95% percentile bootstrap intervals over seeds (rliable, {st.BOOTSTRAP_REPS} resamples, "
    f"fixed seed {st.BOOTSTRAP_SEED}, so a regenerated table has the same digits). With 2–5 seeds per method "
    "they are wide, and a bootstrap over so few seeds understates the uncertainty: read them as the least "
    "the data allow.\n"
    "- **DT-Pro − DT**: the difference of the two means; its interval resamples each method's seeds "
    "independently (stratified by method: rliable's StratifiedIndependentBootstrap).\n"
    "- **Welch p**: two-sided Welch's t-test (unequal variances; scipy.stats.ttest_ind, equal_var=False) of "
    "the two sets of seed scores, unpaired.\n"
    "- **P(DT-Pro > DT)**: the chance that a random DT-Pro seed scores above a random DT seed, ties counting "
    "half (rliable's probability of improvement: for one dataset the Mann–Whitney U statistic / "
    "(n_DT-Pro · n_DT)); its interval from the same per-method bootstrap ([1.00, 1.00]: every resample "
    "kept every DT-Pro seed above every DT seed, which with a handful of seeds is not certainty)."
)


def render_headline(rows: Sequence[Row]) -> str:
    """The README's table: the default design per dataset, DT vs DT-Pro, with the statistics."""
    clean, dirty = split_clean(rows)
    hs = headline(clean)
    lines = ["| dataset | n (DT / DT-Pro) | DT | DT-Pro | DT-Pro IQM [95% CI] | DT-Pro − DT [95% CI] | Welch p "
             "| P(DT-Pro > DT) [95% CI] | DT-Pro zeroed / shuffled z (seeds using the plan) | commits |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for h in hs:
        c = h.comparison
        lines.append(
            f"| {h.dataset} | {c.n_y} / {c.n_x} | {mean_pm(list(_scores(h.dt)))} | {mean_pm(list(_scores(h.dtpro)))} | "
            f"{_num(c.iqm_x)} {_ci(*c.iqm_x_ci)} | " + " | ".join(comparison_cells(c)) +
            f" | {_z_check(h.dtpro)} | {_commits(h.dt + h.dtpro)} |")
    if not hs:
        lines.append(f"| (no dataset has ≥ {MIN_SEEDS} clean seeds of both default variants yet) | | | | | | | | | |")
    variants = "; ".join(f"{h.dataset} DT `{h.variants['dt']}`, DT-Pro `{h.variants['dtpro']}`" for h in hs)
    in_headline = {v for h in hs for v in h.variants.values()}
    n_dirty_here = sum(r.get("variant") in in_headline for r in dirty)
    others = sorted({str(r.get("dataset")) for r in clean} - {h.dataset for h in hs})
    lines += [
        "",
        "- **Rows**: the default design, i.e. today's default config (`training/config.py` + the dataset's file) "
        f"at the CPU preset in fp32 (`--preset cpu --set {' --set '.join(DEFAULT_OVERRIDES)}`): the same budget, "
        "data and evaluation episodes for DT and DT-Pro. A dataset is listed when both have at least "
        f"{MIN_SEEDS} seeds from clean commits. Variants (config hash without the seed): {variants or '—'}.",
        "- **Scores**: the normalized score (100·(return − ref_min)/(ref_max − ref_min)) of the last "
        "checkpoint, each seed's mean over its evaluation episodes; one value per seed (a seed trained twice "
        "counts once: its latest run from a clean commit).",
        "- **n**: seeds (DT / DT-Pro). **DT**, **DT-Pro**: mean ± sample std (n − 1) of the seed scores. "
        "**IQM**: the interquartile mean of DT-Pro's seed scores (the mean of the middle 50%: rliable's "
        "25%-trimmed mean).",
        STATISTICS_NOTE,
        "- **Zeroed / shuffled z**: the same DT-Pro policies evaluated on the same episodes with z = 0 (the "
        "standardized dataset mean) or z of random dataset steps, mean ± sample std; in brackets, the seeds "
        "whose real-z score is above both (a DT-Pro that uses its plan).",
        f"- **Left out**: {len(dirty)} of the ledger's {len(rows)} rows come from uncommitted trees (`git_rev` "
        f"ending in `-dirty`) and are in no generated table; {n_dirty_here} of them are of the variants above.",
    ]
    if others:
        lines.append(f"- **Not listed** (fewer than {MIN_SEEDS} clean seeds of today's default for DT or DT-Pro): "
                     f"{', '.join(others)}.")
    return "\n".join(lines)


# ----------------------------------------------------------------------- every group, one table
def setup_label(row: dict[str, Any]) -> str:
    """The DT-Pro design a row was trained with (layout, z embedding, z scaling, decoder queries)."""
    # fp32: trained without bf16 autocast (on a CPU without native bf16, where bf16 is ~6x slower)
    fp32 = row.get("config", {}).get("bf16", True) is False
    drop = _dropout_label(row.get("config", {}))
    if not str(row.get("method", "")).startswith("dtpro"):
        tags = ", ".join(t for t in (drop, "fp32" if fp32 else "") if t)
        return f"— ({tags})" if tags else "—"
    cfg = {**LEGACY_DESIGN, **row.get("config", {})}
    label = (f"{cfg['plan_token_mode']}, {cfg['plan_embed']} z, {'std' if cfg['standardize_plans'] else 'raw'} z, "
             f"{cfg['decoder_queries']} dec")
    if cfg.get("plan_drop_prob"):
        label += f", z drop {cfg['plan_drop_prob']:g}"
    if drop:
        label += f", {drop}"
    return label + (", fp32" if fp32 else "")


def _dropout_label(cfg: dict[str, Any]) -> str:
    """'attn/resid drop 0/0' where a row set its own attention / residual dropout (-1 or absent: = dropout)."""
    attn, resid = cfg.get("attn_dropout", -1.0), cfg.get("resid_dropout", -1.0)
    if attn < 0 and resid < 0:
        return ""
    base = cfg.get("dropout", 0.1)
    return f"attn/resid drop {attn if attn >= 0 else base:g}/{resid if resid >= 0 else base:g}"


def _mean_or_dash(rows: list[dict[str, Any]], key: str) -> str:
    vals = [r[key] for r in rows if r.get(key) is not None]
    return mean_pm(vals) if len(vals) == len(rows) else "—"


def render_table(rows: list[dict[str, Any]], comparisons: bool = False) -> str:
    """One line per (dataset, method, variant). ``comparisons``: also each DT-Pro group against the DT
    group trained like it (n, DT-Pro − DT with its 95% CI, Welch p, P(DT-Pro > DT); docs/md),
    and "(default)" on the variants of today's default design. The caller picks the rows: ``dtpro
    results`` passes those from clean commits only."""
    rows = latest_per_seed(rows)

    groups: dict[tuple[str, str, str], list[dict[str, Any]]] = defaultdict(list)
    n_ablation = 0
    for r in rows:
        if study_of(r):  # a non-default point of an ablation study: its study table shows it
            n_ablation += 1
            continue
        groups[(r["dataset"], r["method"], r.get("variant", "?"))].append(r)
    head = ("| dataset | method | DT-Pro setup | seeds | normalized score | zeroed z | shuffled z | return "
            "| stage-1 / stage-2 steps | wall per stage (min) | variant | commit |")
    extra: dict[tuple[str, str, str], list[str]] = {}
    if comparisons:
        extra = _comparison_columns(groups)
        head += " DT variant (seeds) | DT-Pro − DT [95% CI] | Welch p | P(DT-Pro > DT) [95% CI] |"
    lines = [head, "|---" * head.count(" | ") + "|---|"]
    for (dataset, method, variant), rs in sorted(groups.items()):
        steps = rs[-1]["train_steps"]
        walls = defaultdict(list)
        for r in rs:
            for k, v in r["wall_s"].items():
                walls[k].append(v)
        wall_txt = ", ".join(
            f"{k.removesuffix('_s')} {np.mean(walls[k]) / 60:.1f}" for k in ("critic_s", "stage1_s", "stage2_s", "eval_s") if k in walls
        )
        lines.append(
            f"| {dataset} | {method} | {setup_label(rs[-1])} | {len(rs)} | {mean_pm([r['normalized_score'] for r in rs])} | "
            f"{_mean_or_dash(rs, 'normalized_score_zeroed_z')} | {_mean_or_dash(rs, 'normalized_score_shuffled_z')} | "
            f"{mean_pm([r['return_mean'] for r in rs])} | {steps.get('stage1', 0)} / {steps.get('stage2', 0)} | "
            f"{wall_txt} | `{variant}`{extra.get((dataset, method, variant), [''])[0]} | "
            f"{', '.join(sorted({str(r.get('git_rev', '?')) for r in rs}))} |"
            + "".join(f" {c} |" for c in extra.get((dataset, method, variant), [""])[1:])
        )
    lines.append("")
    lines.append(
        "Normalized score: mean ± sample std (n − 1) over seeds of each run's mean over its evaluation "
        "episodes (100·(return − ref_min)/(ref_max − ref_min)). Last checkpoint, not the best. "
        "One row per seed: a seed trained twice shows its latest run from a clean commit. "
        "Zeroed / shuffled z: the same DT-Pro policy evaluated on the same seeds with z = 0 (the standardized "
        "dataset mean) or z of random dataset steps; a DT-Pro that uses its plan scores above both. "
        "Setup: token layout, z embedding, z standardized or raw, plan-decoder queries, and fp32 where bf16 "
        "autocast was off (docs/training.md)."
    )
    if comparisons:
        lines.append(
            "\nDT variant: the DT group trained with every setting DT reads equal to the DT-Pro row's (budget, data, "
            "numerics); the comparison columns are DT-Pro against it, \"—\" where either has fewer than two seeds. "
            "(default): today's default design (the README's table). Intervals and tests as in the table above.")
    if n_ablation:
        where = "the study tables below" if comparisons else "docs/md"
        lines.append(f"\n{n_ablation} ablation-study rows are tabulated in {where}.")
    return "\n".join(lines)


def _comparison_columns(groups: dict[tuple[str, str, str], list[dict[str, Any]]]) -> dict[tuple[str, str, str], list[str]]:
    """Per group: [suffix of the variant cell, DT variant (seeds), DT-Pro − DT, Welch p, P(improvement)]."""
    out: dict[tuple[str, str, str], list[str]] = {}
    for key, rs in groups.items():
        dataset, method, variant = key
        is_default = variant in {default_variant(dataset, m) for m in METHODS}
        cells = [" (default)" if is_default else "", "—", "—", "—", "—"]
        dt_key = dt_counterpart(rs, groups) if method.startswith("dtpro") else None
        if dt_key is not None:
            dt = groups[dt_key]
            cells[1] = f"`{dt_key[2]}` ({len(dt)})"
            if len(rs) >= 2 and len(dt) >= 2:
                score = [r["normalized_score"] for r in rs], [r["normalized_score"] for r in dt]
                cells[2:] = comparison_cells(compare(*score))
        out[key] = cells
    return out


# ------------------------------------------------------------------------------- the doc
def render_doc(rows: Sequence[Row], datasets: Sequence[str], figures: Sequence[Path] = (),
               doc_dir: Path = Path("docs"), source: str = "results/ledger.jsonl",
               extra_sections: Sequence[str] = ()) -> str:
    """docs/results.md: the headline, the studies' own sections (``extra_sections``: the plan query
    and the peer DT, training/lab/query_study.py), every variant (with DT-Pro − DT where a DT counterpart
    exists), the ablation and robustness studies, and the figures."""
    clean, dirty = split_clean(rows)
    rel = [Path(os.path.relpath(p, doc_dir)).as_posix() for p in figures]
    seed_figs = [p for p in rel if Path(p).name.startswith("results-")]
    study_figs = [p for p in rel if p not in seed_figs]
    parts = [
        "# Results (generated)",
        f"Generated from `{source}` by `dtpro results --readme README.md` (which writes the README's table, "
        "this file and its figures together); do not edit by hand. Rows from uncommitted trees (`git_rev` "
        f"ending in `-dirty`, {len(dirty)} of {len(rows)}) are left out of every table here.",
        "## The default design: DT vs DT-Pro",
        render_headline(rows),
        *[f"![{Path(p).stem}]({p})" for p in seed_figs],
        "Each dot is one seed's score; the diamond and its bar are the mean and its 95% bootstrap interval.",
        *extra_sections,
        "## Every variant",
        render_table(clean, comparisons=True),
        "## Ablation and robustness studies (paper §5.3, App. D.2–D.3)",
        render_ablations(clean, list(datasets)).rstrip() if datasets else "No ablation-study rows in the ledger yet.",
        *[f"![{Path(p).stem}]({p})" for p in study_figs],
    ]
    return "\n\n".join(parts) + "\n"


# ------------------------------------------------------------------------------ figures
def draw_seed_plots(rows: Sequence[Row], out_dir: str | Path) -> list[Path]:
    """One PNG per headline dataset: every seed a dot, per method, with the mean and its 95% interval."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir = Path(out_dir)
    written = []
    for h in headline(split_clean(rows)[0]):
        fig, ax = plt.subplots(figsize=(4.8, 3.8))
        for i, (rs, color) in enumerate(((h.dt, "tab:gray"), (h.dtpro, "tab:blue"))):
            s = _scores(rs)
            xs = i - 0.1 + np.linspace(-0.1, 0.1, len(s)) if len(s) > 1 else np.array([i - 0.1])
            ax.scatter(xs, s, s=28, color=color, alpha=0.85, zorder=3, label="one seed" if i == 0 else None)
            for x, y, r in zip(xs, s, rs):
                ax.annotate(f"s{r.get('seed', '?')}", (x, y), xytext=(-11, -2), textcoords="offset points", fontsize=6,
                            color="0.35")
            lo, hi = st.mean_ci(s)
            ax.errorbar([i + 0.18], [s.mean()], yerr=[[s.mean() - lo], [hi - s.mean()]], fmt="D", color=color,
                        ms=6, capsize=4, lw=1.5, zorder=4, label="mean, 95% CI" if i == 0 else None)
        c = h.comparison
        ax.set_xticks([0, 1], [f"DT (n = {c.n_y})", f"DT-Pro (n = {c.n_x})"])
        ax.set_xlim(-0.6, 1.6)
        ax.set_ylabel("normalized score")
        ax.set_title(f"{h.dataset}, default design (CPU preset, fp32)\n"
                     f"DT-Pro − DT {c.difference:+.1f} {_ci(*c.difference_ci, signed=True)}, "
                     f"P(DT-Pro > DT) = {c.p_improvement:.2f}, Welch p = {fmt_p(c.welch_p)}", fontsize=8)
        ax.grid(axis="y", alpha=0.3)
        ax.legend(fontsize=7, loc="best")
        fig.tight_layout()
        out_dir.mkdir(parents=True, exist_ok=True)
        path = out_dir / f"results-{h.dataset}.png"
        fig.savefig(path, dpi=130)
        plt.close(fig)
        written.append(path)
    return written


# --------------------------------------------------------------------------- everything
def write_all(rows: Sequence[Row], doc: Path, figures_dir: Path, datasets: Sequence[str] | None = None,
              source: str = "results/ledger.jsonl", extra_sections: Sequence[str] = ()) -> list[Path]:
    """docs/results.md and its figures (the seed dot plots and the ablation figures); the paths written.
    ``datasets``: whose ablation studies to show (default: every dataset with a study row)."""
    clean = split_clean(rows)[0]
    datasets = study_datasets(clean) if datasets is None else datasets
    figs = draw_all_figures(rows, figures_dir, datasets)
    doc.parent.mkdir(parents=True, exist_ok=True)
    doc.write_text(render_doc(rows, datasets, figs, doc_dir=doc.parent, source=source, extra_sections=extra_sections))
    return [doc, *figs]


def draw_all_figures(rows: Sequence[Row], figures_dir: str | Path, datasets: Sequence[str] | None = None) -> list[Path]:
    """The per-seed dot plots of the headline, the ablation figures and the budget figures, from clean rows."""
    from training.lab.budget_study import draw_budget_figures

    clean = split_clean(rows)[0]
    datasets = study_datasets(clean) if datasets is None else datasets
    written = (draw_seed_plots(rows, figures_dir) + draw_figures(clean, list(datasets), figures_dir)
               + draw_budget_figures(clean, list(datasets), figures_dir))
    # a dataset that left the headline (its default changed) must not keep a dot plot that looks current
    for old in Path(figures_dir).glob("results-*.png"):
        if old not in written:
            old.unlink()
    return written


def readme_block(rows: Sequence[Row], details_link: str, regimes: str = "") -> str:
    """What goes between the README's results markers: ``regimes`` (where DT-Pro helps, per regime:
    training/lab/query_study.py), the headline and one line to the rest."""
    lead = f"**Where DT-Pro helps, per regime**\n\n{regimes}\n\n**The default design, DT vs DT-Pro**\n\n" if regimes else ""
    return (lead + render_headline(rows) + "\n\nEvery other dataset and variant, DT-Pro − DT for each, the plan-query "
            f"and peer-DT studies, the ablation studies and the per-seed figures: [{details_link}]({details_link}).")

