"""The ablation and robustness studies (paper §5.3, App. D.2–D.3) as tables and figures from the ledger.

A study varies one config key of the *reference* DT-Pro: the dataset's config with the CPU preset
(what ``scripts/plan_study.sh main`` and ``scripts/ablation_study.sh`` train). A ledger row belongs
to a study when its config differs from the reference only in that study's key; its setting is the
row's value of the key. Rows equal to the reference are the default DT-Pro (they are also the default
point of every study), DT rows whose shared settings equal the reference are the DT reference. Rows
at other budgets or with other changes belong to no study, so a table never averages unlike runs.

``dtpro results --readme README.md`` puts the tables (Markdown) into docs/results.md and draws score
vs setting with sample-std error bars for the studies that have a numeric axis (``--ablations``
prints the tables alone).
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from training.config import build_config
from training.config_hash import HASH_NEUTRAL, critic_numerics_matter
from training.lab.ledger import LEGACY_DESIGN, latest_per_seed, mean_pm

# Keys that say where, how fast or how verbosely a run ran, not what it learned (device and compile
# are not in the hash either; rows from before they existed do not hold them).
IGNORED = {"seed", "run_dir", "extra", "num_threads", "data_dir", "eval_every", "log_every", "checkpoint_every",
           "device", "compile"}
# Keys DT does not read: a DT row is the reference DT whatever they hold.
DTPRO_ONLY = {
    "subgoal_method", "n_subgoals", "fixed_interval", "subgoal_noise_share", "subgoal_noise_std", "rtg_source",
    "critic_steps", "critic_batch_episodes", "critic_embed", "critic_layers", "critic_lr", "plan_dim",
    "encoder_hidden", "encoder_layers", "decoder_embed", "decoder_layers", "decoder_heads", "plan_dropout",
    "decoder_queries", "contrastive_weight", "temperature", "stage1_steps", "stage1_batch_size", "stage1_lr",
    "stage1_weight_decay", "stage1_warmup_steps", "plan_token_mode", "plan_embed", "standardize_plans",
    "plan_drop_prob", "critic_numerics", "method",
}


@dataclass(frozen=True)
class Study:
    name: str  # table heading
    key: str  # the one config key it varies
    label: str  # axis / column label
    numeric: bool  # draw a figure (score vs setting)
    paper: str  # what the paper claims, for the reader of the table


STUDIES: tuple[Study, ...] = (
    Study("Subgoal selection (§5.3.1)", "subgoal_method", "subgoal selection", False,
          "RTG-decay plan search beats random and fixed-interval subgoals"),
    Study("Contrastive regularizer (§5.3.2)", "contrastive_weight", "η (weight of L_Reg)", False,
          "removing the regularizer (η = 0) lowers the score"),
    Study("Number of subgoals (§5.3.3, Fig. 6)", "n_subgoals", "subgoals n", True,
          "the score rises with n up to a moderate n, then falls"),
    Study("Noisy subgoals (App. D.3, Fig. 7)", "subgoal_noise_share", "share of noisy subgoal labels", True,
          "the score degrades gracefully: little change at 20%, still near ADT at 60%"),
)


# How the arithmetic was done, not what was learned: a row compares only with reference rows computed
# the same way (bf16 autocast is ~8x slower than fp32 on a CPU without native bf16, e.g. AVX2-only,
# so such a machine trains the whole study, references included, with bf16=false; docs/training.md).
NUMERICS = ("bf16", "attn_impl")


def reference_config(dataset: str, preset: str = "cpu", numerics: dict[str, Any] | None = None) -> dict[str, Any]:
    ref = build_config(dataset=dataset, preset=preset, method="dtpro").to_dict()
    if ref.get("bf16") == "auto":
        # "auto" is resolved per machine when a run starts, and a row records the bool. A table must not
        # depend on the machine that renders it: the reference numerics stay bf16, the default of
        # every row recorded before "auto" (fp32 rows form their own groups, labelled "fp32").
        ref["bf16"] = True
    return {**ref, **(numerics or {})}


def numerics_of(cfg: dict[str, Any], reference: dict[str, Any]) -> dict[str, Any]:
    """The row's NUMERICS keys (the reference's value where the row predates a key)."""
    return {k: cfg.get(k, reference[k]) for k in NUMERICS}


def numerics_label(numerics: dict[str, Any], reference: dict[str, Any]) -> str:
    """"" for the preset's own numerics, else e.g. "fp32" or "fp32, sdpa attention"."""
    parts = []
    if numerics.get("bf16", reference["bf16"]) != reference["bf16"]:
        parts.append("bf16" if numerics["bf16"] else "fp32")
    if numerics.get("attn_impl", reference["attn_impl"]) != reference["attn_impl"]:
        parts.append(f"{numerics['attn_impl']} attention")
    return ", ".join(parts)


def _full(cfg: dict[str, Any]) -> dict[str, Any]:
    """A row's config with the keys it predates filled in as they behaved then."""
    full = {**HASH_NEUTRAL, **LEGACY_DESIGN, **cfg}
    # the critic's numerics matter only for an fp32 DT-Pro that trains the critic (TrainConfig.hash);
    # elsewhere both values train the same model, so they compare as the default
    if critic_numerics_matter(full.get("method", ""), full.get("rtg_source", ""), full.get("bf16")):
        full["critic_numerics"] = cfg.get("critic_numerics", "bf16")  # a row from before the key: bf16
    else:
        full["critic_numerics"] = "run"
    return full


def config_diff(cfg: dict[str, Any], reference: dict[str, Any], ignore: set[str] = IGNORED) -> set[str]:
    full = _full(cfg)
    return {k for k in reference if k not in ignore and full.get(k) != reference[k]}


@dataclass
class StudyRows:
    study: Study
    dataset: str
    settings: dict[Any, list[dict[str, Any]]]  # setting -> DT-Pro rows (the default setting included)
    default: Any  # the reference's setting
    dt_rows: list[dict[str, Any]]
    numerics: str = ""  # numerics_label of the group ("" = the preset's own)


def numerics_groups(rows: list[dict[str, Any]], dataset: str, preset: str = "cpu") -> list[dict[str, Any]]:
    """The distinct NUMERICS of the dataset's rows, the preset's own first (always present)."""
    base = reference_config(dataset, preset)
    own = numerics_of(base, base)
    seen = [own]
    for r in rows:
        if r.get("dataset") == dataset and isinstance(r.get("config"), dict):
            n = numerics_of(r["config"], base)
            if n not in seen:
                seen.append(n)
    return seen


def collect(rows: list[dict[str, Any]], dataset: str, preset: str = "cpu",
            numerics: dict[str, Any] | None = None) -> list[StudyRows]:
    """Every study's rows on ``dataset`` among rows computed with ``numerics`` (default: the preset's)."""
    base = reference_config(dataset, preset)
    ref = reference_config(dataset, preset, numerics)
    label = numerics_label(numerics_of(ref, base), base)
    mine = [r for r in latest_per_seed(rows) if r.get("dataset") == dataset and r.get("normalized_score") is not None]
    dt_rows = [r for r in mine if r.get("config", {}).get("method") == "dt"
               and not config_diff(r["config"], ref, IGNORED | DTPRO_ONLY)]
    dtpro = [(r, config_diff(r["config"], ref)) for r in mine if r.get("config", {}).get("method") == "dtpro"]
    out = []
    for study in STUDIES:
        settings: dict[Any, list[dict[str, Any]]] = defaultdict(list)
        for r, diff in dtpro:
            if diff <= {study.key}:
                settings[_full(r["config"])[study.key]].append(r)
        out.append(StudyRows(study, dataset, dict(settings), ref[study.key], dt_rows, label))
    return out


def collect_all(rows: list[dict[str, Any]], dataset: str, preset: str = "cpu") -> list[StudyRows]:
    """collect() for every numerics group of the dataset; groups without a single DT-Pro row are dropped
    (except the preset's own, so an empty ledger still shows its tables)."""
    out: list[StudyRows] = []
    for i, n in enumerate(numerics_groups(rows, dataset, preset)):
        group = collect(rows, dataset, preset, n)
        if i == 0 or any(sr.settings for sr in group):
            out.extend(group)
    return out


def study_of(row: dict[str, Any], preset: str = "cpu") -> str | None:
    """The study key a DT-Pro row is a non-default point of, or None (main results, DT, others)."""
    cfg = row.get("config", {})
    if cfg.get("method") != "dtpro" or "dataset" not in cfg:
        return None
    try:
        base = reference_config(cfg["dataset"], preset)
    except ValueError:
        return None
    ref = {**base, **numerics_of(cfg, base)}
    diff = config_diff(cfg, ref)
    keys = {s.key for s in STUDIES}
    return next(iter(diff)) if len(diff) == 1 and diff <= keys else None


def _col(rows: list[dict[str, Any]], key: str) -> str:
    vals = [r[key] for r in rows if r.get(key) is not None]
    return mean_pm(vals) if vals and len(vals) == len(rows) else "—"


def _per_seed(rows: list[dict[str, Any]]) -> str:
    """Each seed's score, by seed ("s0 44.8, s1 36.3"): with two seeds the spread alone says little."""
    return ", ".join(f"s{r.get('seed', '?')} {r['normalized_score']:.1f}" for r in sorted(rows, key=lambda r: r.get("seed", 0)))


def _z_used(rows: list[dict[str, Any]]) -> str:
    """How many seeds' real-z score beats both their zeroed- and shuffled-z scores (the z check)."""
    checked = [r for r in rows if r.get("normalized_score_zeroed_z") is not None and r.get("normalized_score_shuffled_z") is not None]
    if not checked:
        return "—"
    ok = sum(r["normalized_score"] > max(r["normalized_score_zeroed_z"], r["normalized_score_shuffled_z"]) for r in checked)
    return f"{ok}/{len(checked)}"


def _commits(rows: list[dict[str, Any]]) -> str:
    return ", ".join(sorted({str(r.get("git_rev", "?")) for r in rows}))


def _fmt_setting(study: Study, value: Any) -> str:
    if study.key == "subgoal_noise_share":
        return f"{float(value):.0%}"
    if study.key == "subgoal_method":
        return {"rtg": "RTG decay (plan search)", "random": "random", "fixed": "fixed interval"}.get(value, str(value))
    return f"{value:g}" if isinstance(value, float) else str(value)


def _sort_key(value: Any) -> tuple[int, Any]:
    return (0, float(value)) if isinstance(value, (int, float)) else (1, str(value))


def render_study(sr: StudyRows) -> str:
    s = sr.study
    where = f"{sr.dataset}, {sr.numerics}" if sr.numerics else sr.dataset
    lines = [f"### {where}: {s.name}", "",
             f"Paper: {s.paper}. Setting: `{s.key}` (default {_fmt_setting(s, sr.default)}).", "",
             f"| {s.label} | method | seeds | normalized score | per seed | zeroed z | shuffled z | z used | commit |",
             "|---|---|---|---|---|---|---|---|---|"]
    if sr.dt_rows:
        lines.append(f"| — | DT (reference) | {len(sr.dt_rows)} | {mean_pm([r['normalized_score'] for r in sr.dt_rows])} "
                     f"| {_per_seed(sr.dt_rows)} | — | — | — | {_commits(sr.dt_rows)} |")
    for value in sorted(sr.settings, key=_sort_key):
        rs = sr.settings[value]
        tag = " (default)" if value == sr.default else ""
        lines.append(
            f"| {_fmt_setting(s, value)}{tag} | DT-Pro | {len(rs)} | {mean_pm([r['normalized_score'] for r in rs])} | "
            f"{_per_seed(rs)} | {_col(rs, 'normalized_score_zeroed_z')} | {_col(rs, 'normalized_score_shuffled_z')} | "
            f"{_z_used(rs)} | {_commits(rs)} |"
        )
    if not sr.settings:
        lines.append("| (no runs yet) | | | | | | | | |")
    return "\n".join(lines)


def render_ablations(rows: list[dict[str, Any]], datasets: list[str], preset: str = "cpu") -> str:
    parts = ["Mean ± sample std (n − 1) over seeds, CPU preset, last checkpoint, 50 evaluation episodes per run. "
             "Zeroed / shuffled z: the same policy evaluated with z = 0 or z of random dataset steps; "
             "z used: the seeds whose real-z score beats both (a DT-Pro that fails it is not using its plan)."]
    for ds in datasets:
        not_run: dict[str, list[str]] = {}  # heading -> studies with no point besides the default
        for sr in collect_all(rows, ds, preset):
            if any(value != sr.default for value in sr.settings):
                parts.append(render_study(sr))
            else:
                where = f"{sr.dataset}, {sr.numerics}" if sr.numerics else sr.dataset
                not_run.setdefault(where, []).append(sr.study.name)
        for where, names in not_run.items():
            parts.append(f"Not run yet on {where} (only the references): {'; '.join(names)}.")
    return "\n\n".join(parts) + "\n"


def draw_figures(rows: list[dict[str, Any]], datasets: list[str], out_dir: str | Path, preset: str = "cpu") -> list[Path]:
    """One PNG per numeric study that has at least two settings: score vs setting, ± sample std."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir = Path(out_dir)
    written = []
    for ds in datasets:
        for sr in collect_all(rows, ds, preset):
            if not sr.study.numeric or len(sr.settings) < 2:
                continue
            xs = sorted(sr.settings, key=_sort_key)
            fig, ax = plt.subplots(figsize=(5, 3.4))
            for key, name, marker in (("normalized_score", "real z", "o"), ("normalized_score_shuffled_z", "shuffled z", "s")):
                pts = [(float(x), [r[key] for r in sr.settings[x] if r.get(key) is not None]) for x in xs]
                pts = [(x, v) for x, v in pts if v]
                if not pts:
                    continue
                m = [np.mean(v) for _, v in pts]
                e = [np.std(v, ddof=1) if len(v) > 1 else 0.0 for _, v in pts]
                ax.errorbar([x for x, _ in pts], m, yerr=e, marker=marker, capsize=3, label=f"DT-Pro, {name}")
            if sr.dt_rows:
                dt = [r["normalized_score"] for r in sr.dt_rows]
                ax.axhline(np.mean(dt), color="gray", ls="--", label=f"DT ({len(dt)} seeds)")
            ax.set_xlabel(sr.study.label)
            ax.set_ylabel("normalized score")
            ax.set_title(f"{ds}{', ' + sr.numerics if sr.numerics else ''}: {sr.study.name}", fontsize=9)
            if sr.study.key == "subgoal_noise_share":
                ax.xaxis.set_major_formatter(matplotlib.ticker.PercentFormatter(1.0))
            ax.legend(fontsize=7)
            fig.tight_layout()
            out_dir.mkdir(parents=True, exist_ok=True)
            suffix = "-" + sr.numerics.replace(", ", "-").replace(" ", "-") if sr.numerics else ""
            path = out_dir / f"{ds}{suffix}-{sr.study.key}.png"
            fig.savefig(path, dpi=120)
            plt.close(fig)
            written.append(path)
    return written
