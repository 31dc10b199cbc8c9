"""The two studies of the plan's worth, their rules applied to the ledger as their study files write them.

- ``studies/plan_query.yaml``: the run-time plan query (paper / value / min_value), paired per seed.
- ``studies/peer_dt.yaml``: our DT against the transformers library's DT.
- ``studies/medium_replay.yaml``: DT against DT-Pro where the paper claims most, with the plan ablations.

``dtpro results`` puts both sections in docs/results.md;
``python -m training.lab.query_study [--json out.json]`` prints them (and writes the numbers).

Per dataset: the three query modes' scores over the study's seeds (each row was evaluated with all
three on the same evaluation seeds: a paired design), the paired differences against the paper's
query with a one-sided paired t-test, P(improvement), the two-sided 95% t interval, the win / lose
calls of the rule, DT's rows on the same dataset beside them, and the coverage of each query.
A dataset with fewer than the study's seeds is listed as incomplete and decides nothing.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np
import scipy.stats

from training.config import build_config
from training.lab import ledger, results
from training.lab import statistics as st
from training.lab.sweep import Study, load_study

ROOT = Path(__file__).resolve().parents[2]
STUDY = ROOT / "studies" / "plan_query.yaml"
PEER_STUDY = ROOT / "studies" / "peer_dt.yaml"
REPLAY_STUDY = ROOT / "studies" / "medium_replay.yaml"
REPLAY_QUERY_STUDY = ROOT / "studies" / "medium_replay_query.yaml"
# The paper's Table 1 (DT, DT-Pro), reported beside the medium-replay calls, never part of a rule.
PAPER_TABLE1 = {"hopper-medium-replay": (43.3, 92.9), "walker2d-medium-replay": (58.9, 76.0)}
CANDIDATES = ("value", "min_value")
ALPHA, MIN_P_IMPROVEMENT = 0.05, 0.7


def study_cells(study: Study, method: str = "dtpro") -> list[tuple[str, list[int]]]:
    return [(d, list(b.seeds)) for b in study.grid for d in b.datasets if method in b.methods]


def study_variant(study: Study, dataset: str, method: str = "dtpro") -> str:
    sets = [f"{k}={str(v).lower() if isinstance(v, bool) else v}" for k, v in study.set.items()]
    cfg = build_config(dataset=dataset, preset=study.preset, method=method, overrides=sets)
    return cfg.hash(include_seed=False)


def dataset_verdict(rows: list[dict[str, Any]], dt_rows: list[dict[str, Any]], seeds: list[int]) -> dict[str, Any]:
    by_seed = {r["seed"]: r for r in rows}  # the newest row of each seed (ledger order)
    have = [s for s in seeds if s in by_seed]
    out: dict[str, Any] = {"seeds_planned": seeds, "seeds_done": have, "complete": len(have) == len(seeds)}
    if len(have) < 2:
        return out
    pq = [by_seed[s]["diagnostics"]["plan_query"] for s in have]
    score = {m: np.array([p["scores"][m]["normalized_score"] for p in pq]) for m in ("paper", *CANDIDATES)}
    out["scores"] = {m: v.round(3).tolist() for m, v in score.items()}
    out["zeroed_z"] = [by_seed[s]["normalized_score_zeroed_z"] for s in have]
    out["shuffled_z"] = [by_seed[s]["normalized_score_shuffled_z"] for s in have]
    dt = np.array([r["normalized_score"] for r in dt_rows])
    out["dt"] = {"n": int(dt.size), "mean": float(dt.mean()) if dt.size else None,
                 "std": st.sample_std(dt) if dt.size > 1 else None}
    for m in ("paper", *CANDIDATES):
        x = score[m]
        entry: dict[str, Any] = {"mean": float(x.mean()), "std": st.sample_std(x)}
        if m != "paper":
            d = x - score["paper"]
            p_one = float(scipy.stats.ttest_rel(x, score["paper"], alternative="greater").pvalue) if d.std(ddof=1) > 0 else float("nan")
            pi = st.probability_of_improvement(x, score["paper"])
            ci = st.paired_t_interval(d)
            entry |= {"delta_mean": float(d.mean()), "delta_ci95": ci, "paired_p_one_sided": p_one,
                      "p_improvement": pi, "wins": bool(p_one < ALPHA and pi > MIN_P_IMPROVEMENT),
                      "loses": bool(ci[1] < 0)}
        if dt.size > 1:
            c = st.compare(x, dt)
            entry["vs_dt"] = {"difference": c.difference, "difference_ci": c.difference_ci, "welch_p": c.welch_p,
                              "p_improvement": c.p_improvement}
        cov = [p["coverage"].get(m) for p in pq if p["coverage"].get(m)]
        if cov:
            entry["coverage"] = {
                "pct_global_p50": float(np.median([c["pct_global"]["p50"] for c in cov])),
                "pct_near_state_p50": float(np.median([c["pct_near_state"]["p50"] for c in cov])),
                "pct_near_state_time_p50": float(np.median([c["pct_near_state_time"]["p50"] for c in cov])),
                "share_above_near_state_time_max": float(np.median([c["share_above_near_state_time_max"] for c in cov])),
                "share_above_data_max": float(np.median([c["share_above_data_max"] for c in cov])),
                "query_p50_reward_units": float(np.median([c["query_reward_units"]["p50"] for c in cov])),
            }
        out[m] = entry
    return out


def verdict(all_rows: list[dict[str, Any]], study: Study) -> dict[str, Any]:
    clean = results.split_clean(all_rows)[0]
    per: dict[str, Any] = {}
    for dataset, seeds in study_cells(study):
        variant = study_variant(study, dataset)
        rows = [r for r in clean if r["dataset"] == dataset and r.get("variant") == variant]
        dt_variant = results.default_variant(dataset, "dt")
        dt_rows = [r for r in clean if r["dataset"] == dataset and r["method"] == "dt" and r.get("variant") == dt_variant]
        per[dataset] = dataset_verdict(rows, dt_rows, seeds) | {"variant": variant, "dt_variant": dt_variant}
    complete = all(v["complete"] for v in per.values())
    qualified = [c for c in CANDIDATES if complete and any(v[c]["wins"] for v in per.values())
                 and not any(v[c]["loses"] for v in per.values())]
    best = max(qualified, key=lambda c: sum(v[c]["delta_mean"] for v in per.values())) if qualified else None
    # "loses on none" is final once a candidate loses on a dataset with all its seeds: when every
    # candidate has, the rule's answer is the paper's query whatever the datasets still running show
    lost = {c: [d for d, v in per.items() if v["complete"] and v.get(c, {}).get("loses")] for c in CANDIDATES}
    settled = complete or all(lost.values())
    return {"datasets": per, "complete": complete, "qualified": qualified, "lost_on": lost,
            "default": (best or "paper") if settled else None, "settled_early": settled and not complete}


def _f(x: float | None, signed: bool = False) -> str:
    return "–" if x is None else (f"{x:+.1f}" if signed else f"{x:.1f}")


def render(v: dict[str, Any], decides_default: bool = True) -> str:
    lines = ["| dataset | seeds | DT | paper query | value | min_value | value − paper [95% CI], p, P(impr.) | "
             "min_value − paper [95% CI], p, P(impr.) | zeroed z | shuffled z |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for d, x in v["datasets"].items():
        if "paper" not in x:
            lines.append(f"| {d} | {len(x['seeds_done'])}/{len(x['seeds_planned'])} | | | | | | | | |")
            continue
        cells = [f"{_f(x[m]['mean'])} ± {_f(x[m]['std'])}" for m in ("paper", *CANDIDATES)]
        diffs = [f"{_f(x[c]['delta_mean'], True)} [{_f(x[c]['delta_ci95'][0], True)}, {_f(x[c]['delta_ci95'][1], True)}], "
                 f"{x[c]['paired_p_one_sided']:.3f}, {x[c]['p_improvement']:.2f}"
                 f"{' **wins**' if x[c]['wins'] and x['complete'] else ''}"
                 f"{' **loses**' if x[c]['loses'] and x['complete'] else ''}" for c in CANDIDATES]  # the rule needs every seed
        dt = f"{_f(x['dt']['mean'])} ± {_f(x['dt']['std'])} (n={x['dt']['n']})" if x["dt"]["n"] else "–"
        lines.append(f"| {d} | {len(x['seeds_done'])}/{len(x['seeds_planned'])} | {dt} | " + " | ".join(cells + diffs)
                     + f" | {_f(float(np.mean(x['zeroed_z'])))} | {_f(float(np.mean(x['shuffled_z'])))} |")
    lines += ["", "Coverage (median over seeds of each run's figure; percentiles of the query among the data's "
              "returns-to-go; training/method/plan_coverage.py):", "",
              "| dataset | query | query p50 (reward units) | pct among all data | pct near S_t | pct near (S_t, t) | "
              "above the local (S_t, t) max | above the data max |", "|---|---|---|---|---|---|---|---|"]
    for d, x in v["datasets"].items():
        for m in ("paper", *CANDIDATES):
            c = x.get(m, {}).get("coverage")
            if c:
                lines.append(f"| {d} | {m} | {c['query_p50_reward_units']:.1f} | {c['pct_global_p50']:.1f} | "
                             f"{c['pct_near_state_p50']:.1f} | {c['pct_near_state_time_p50']:.1f} | "
                             f"{c['share_above_near_state_time_max']:.0%} | {c['share_above_data_max']:.0%} |")
    if not decides_default:
        wins = [f"{c} {'wins' if x[c]['wins'] else 'loses' if x[c]['loses'] else 'neither wins nor loses'} on {d}"
                for d, x in v["datasets"].items() if x["complete"] for c in CANDIDATES]
        verdict_line = ("**The study's rule:** " + ("; ".join(wins) if wins else "not applied yet: the study is incomplete")
                        + ". It changes no default by itself (its study file).")
        # the study file: a winner is reported against DT's rows, named as what it is
        against_dt = [f"DT-Pro with the {c} query {x[c]['mean']:.1f} ± {x[c]['std']:.1f} against DT "
                      f"{x['dt']['mean']:.1f} ± {x['dt']['std']:.1f} on {d}: {x[c]['vs_dt']['difference']:+.1f} "
                      f"[{x[c]['vs_dt']['difference_ci'][0]:+.1f}, {x[c]['vs_dt']['difference_ci'][1]:+.1f}], Welch p "
                      f"{x[c]['vs_dt']['welch_p']:.3f}, P(DT-Pro > DT) {x[c]['vs_dt']['p_improvement']:.2f}"
                      for d, x in v["datasets"].items() if x["complete"] for c in CANDIDATES
                      if x[c]["wins"] and "vs_dt" in x[c]]
        if against_dt:
            verdict_line += (" Against DT (a query chosen after seeing that the default's queries are off the "
                             "data's support here, so not a held-out choice): " + "; ".join(against_dt) + ".")
    elif v["default"] is None:
        verdict_line = "**Verdict:** not yet: the study is incomplete (the rule needs every seed of every dataset)."
    elif v["settled_early"]:
        verdict_line = ("**Verdict (the study's rule):** default plan query = `paper`, settled before the study's last "
                        "dataset: every candidate already loses on a dataset with all its seeds ("
                        + "; ".join(f"{c} on {', '.join(ds)}" for c, ds in v["lost_on"].items())
                        + "), so none can lose on none.")
    else:
        verdict_line = ("**Verdict (the study's rule):** default plan query = `" + v["default"] + "`"
                        + (f" (qualified: {', '.join(v['qualified'])})" if v["qualified"] else " (no candidate qualified)"))
    lines += ["", verdict_line]
    return "\n".join(lines)


def peer_verdict(all_rows: list[dict[str, Any]], study: Study) -> dict[str, Any]:
    """studies/peer_dt.yaml's rule per dataset: our DT's default rows against the peer's."""
    clean = ledger.latest_per_seed(results.split_clean(all_rows)[0])
    out: dict[str, Any] = {}
    for dataset, seeds in study_cells(study, "dt-transformers"):
        peer_v = study_variant(study, dataset, "dt-transformers")
        ours_v = results.default_variant(dataset, "dt")
        peer = [r["normalized_score"] for r in clean if r["dataset"] == dataset and r.get("variant") == peer_v]
        ours = [r["normalized_score"] for r in clean if r["dataset"] == dataset and r.get("variant") == ours_v]
        entry: dict[str, Any] = {"peer_variant": peer_v, "dt_variant": ours_v, "seeds_planned": len(seeds),
                                 "n_peer": len(peer), "n_dt": len(ours)}
        if len(peer) >= 2 and len(ours) >= 2:
            c = st.compare(peer, ours)
            lo, hi = c.difference_ci
            entry |= {"peer_mean": c.mean_x, "peer_std": c.std_x, "dt_mean": c.mean_y, "dt_std": c.std_y,
                      "difference": c.difference, "difference_ci": c.difference_ci, "welch_p": c.welch_p,
                      "p_improvement": c.p_improvement,
                      "call": ("our DT is weak" if lo > 0 else "ours is stronger" if hi < 0 else "ours matches the peer")
                      + ("" if len(peer) >= len(seeds) else " (so far: the study is incomplete)")}
        out[dataset] = entry
    return out


def render_peer(v: dict[str, Any]) -> str:
    lines = ["| dataset | n (peer / ours) | peer DT (transformers) | our DT | peer − ours [95% CI] | Welch p | "
             "P(peer > ours) | the rule's call |", "|---|---|---|---|---|---|---|---|"]
    for d, x in v.items():
        if "difference" not in x:
            lines.append(f"| {d} | {x['n_peer']}/{x['seeds_planned']} / {x['n_dt']} | | | | | | not yet |")
            continue
        lo, hi = x["difference_ci"]
        lines.append(f"| {d} | {x['n_peer']} / {x['n_dt']} | {x['peer_mean']:.1f} ± {x['peer_std']:.1f} | "
                     f"{x['dt_mean']:.1f} ± {x['dt_std']:.1f} | {x['difference']:+.1f} [{lo:+.1f}, {hi:+.1f}] | "
                     f"{results.fmt_p(x['welch_p'])} | {x['p_improvement']:.2f} | {x['call']} |")
    return "\n".join(lines)


def replay_verdict(all_rows: list[dict[str, Any]], study: Study) -> dict[str, Any]:
    """studies/medium_replay.yaml's rule per dataset: DT-Pro against DT (both the study's design, which
    is today's default), and whether the plan does the work (real z against zeroed and shuffled z)."""
    clean = ledger.latest_per_seed(results.split_clean(all_rows)[0])
    out: dict[str, Any] = {}
    for block in study.grid:
        for d in block.datasets:
            seeds = list(block.seeds)
            rows = {m: {r["seed"]: r for r in clean if r["dataset"] == d and r.get("variant") == study_variant(study, d, m)
                        and r["seed"] in seeds} for m in ("dt", "dtpro")}
            e: dict[str, Any] = {"seeds_planned": len(seeds), "n_dt": len(rows["dt"]), "n_dtpro": len(rows["dtpro"]),
                                 "paper": PAPER_TABLE1.get(d)}
            complete = all(len(rows[m]) == len(seeds) for m in rows)
            dt = [r["normalized_score"] for r in rows["dt"].values()]
            pro_rows = list(rows["dtpro"].values())
            pro = [r["normalized_score"] for r in pro_rows]
            if len(dt) >= 2 and len(pro) >= 2:
                c = st.compare(pro, dt)
                lo, hi = c.difference_ci
                real = np.array(pro)
                abl = {k: real - np.array([r[f"normalized_score_{k}_z"] for r in pro_rows]) for k in ("zeroed", "shuffled")}
                ci = {k: st.paired_t_interval(v) for k, v in abl.items()}
                plan_works = all(ci[k][0] > 0 for k in ci)
                call = ("HELPS" if lo > 0 and c.welch_p < ALPHA else "HURTS" if hi < 0 and c.welch_p < ALPHA else "TIE")
                e |= {"dt_mean": c.mean_y, "dt_std": c.std_y, "dtpro_mean": c.mean_x, "dtpro_std": c.std_x,
                      "difference": c.difference, "difference_ci": c.difference_ci, "welch_p": c.welch_p,
                      "p_improvement": c.p_improvement,
                      "real_minus": {k: {"mean": float(v.mean()), "ci": ci[k]} for k, v in abl.items()},
                      "plan_does_the_work": plan_works, "complete": complete,
                      "call": (None if not complete else
                               "DT-Pro helps, but its plan is not shown to be the reason" if call == "HELPS" and not plan_works
                               else {"HELPS": "DT-Pro helps", "HURTS": "DT-Pro hurts",
                                     "TIE": "tie: no difference resolved at n = 10"}[call])}
            out[d] = e
    return out


def render_replay(v: dict[str, Any]) -> str:
    lines = ["| dataset | n (DT / DT-Pro) | DT | DT-Pro | DT-Pro − DT [95% CI] | Welch p | P(DT-Pro > DT) | "
             "real − zeroed z [95% CI] | real − shuffled z [95% CI] | paper (DT → DT-Pro) | the rule's call |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for d, x in v.items():
        paper = f"{x['paper'][0]:.1f} → {x['paper'][1]:.1f} ({x['paper'][1] - x['paper'][0]:+.1f})" if x["paper"] else "–"
        n = f"{x['n_dt']}/{x['seeds_planned']} / {x['n_dtpro']}/{x['seeds_planned']}"
        if "difference" not in x:
            lines.append(f"| {d} | {n} | | | | | | | | {paper} | not run yet |")
            continue
        lo, hi = x["difference_ci"]
        rm = [f"{x['real_minus'][k]['mean']:+.1f} [{x['real_minus'][k]['ci'][0]:+.1f}, {x['real_minus'][k]['ci'][1]:+.1f}]"
              for k in ("zeroed", "shuffled")]
        lines.append(f"| {d} | {n} | {x['dt_mean']:.1f} ± {x['dt_std']:.1f} | {x['dtpro_mean']:.1f} ± {x['dtpro_std']:.1f} | "
                     f"{x['difference']:+.1f} [{lo:+.1f}, {hi:+.1f}] | {results.fmt_p(x['welch_p'])} | "
                     f"{x['p_improvement']:.2f} | {rm[0]} | {rm[1]} | {paper} | "
                     f"{x['call'] or 'not called: the study is incomplete'} |")
    return "\n".join(lines)


def render_probes(root: Path = ROOT / "results") -> str:
    """The query probes' records (training/lab/query_probe.py), one row per dataset, their rule's call."""
    lines = ["| dataset | runs (DT-Pro / DT) | DT-Pro, query 0.5·R̂ / R̂ / 1.5·R̂ | S(1.5) − S(0.5) [95% CI] | "
             "S(1.5) − S(1) [95% CI] | DT, target 0.5·G / G / 1.5·G | the rule's call | record |",
             "|---|---|---|---|---|---|---|---|"]
    for path in sorted(root.glob("query_probe_*.json")):
        rec = json.loads(path.read_text())
        v, d = rec["verdict"], rec["probes"][0]["dataset"]
        means = " / ".join(f"{v['dtpro_mean'][c]:.1f}" for c in ("0.5", "1.0", "1.5")) if "dtpro_mean" in v else "–"
        dt = " / ".join(f"{v['dt_mean'][c]:.1f}" for c in ("0.5", "1.0", "1.5")) if "dt_mean" in v else "–"
        ci = [f"{v[k + '_mean']:+.1f} [{v[k + '_ci'][0]:+.1f}, {v[k + '_ci'][1]:+.1f}]" if k + "_ci" in v else "–"
              for k in ("range", "bolder")]
        lines.append(f"| {d} | {v['n_dtpro']} / {v['n_dt']} | {means} | {ci[0]} | {ci[1]} | {dt} | {v['call']} | "
                     f"`{path.relative_to(ROOT)}` ({rec['git_rev']}) |")
    return "\n".join(lines) if len(lines) > 2 else "No probe has run yet."


# The regimes the README speaks of, each its datasets and the overrides of the CPU preset's default
# design that make it (fp32 everywhere: results.DEFAULT_OVERRIDES).
REGIMES: tuple[tuple[str, tuple[str, ...], tuple[str, ...]], ...] = (
    ("maze, dense rewards", ("maze2d-umaze-dense", "maze2d-medium-dense"), ()),
    ("maze at 4x the policy budget", ("maze2d-medium-dense",), ("stage2_steps=16000",)),
    ("locomotion, medium", ("hopper-medium", "walker2d-medium"), ()),
    ("locomotion, medium-replay", ("hopper-medium-replay", "walker2d-medium-replay"), ()),
    ("sparse (delayed) rewards", ("hopper-medium-delayed",), ()),
)


def _rows_of(rows: list[dict[str, Any]], dataset: str, method: str, overrides: tuple[str, ...]) -> list[dict[str, Any]]:
    v = results.default_variant(dataset, method, overrides)
    return [r for r in rows if r["dataset"] == dataset and r.get("variant") == v]


def _cell(scores: list[float]) -> str:
    return f"{np.mean(scores):.1f} ± {st.sample_std(scores):.1f} (n={len(scores)})" if len(scores) > 1 else (
        f"{scores[0]:.1f} (n=1)" if scores else "–")


def regimes(all_rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per regime and dataset: DT, the peer DT, DT-Pro (today's default, the paper's query) and DT-Pro
    with the plan-query study's in-support queries (paired rows), with DT-Pro − DT and the call."""
    clean = ledger.latest_per_seed(results.split_clean(all_rows)[0])
    study = load_study(STUDY)
    out = []
    for regime, datasets, overrides in REGIMES:
        for d in datasets:
            dt, peer, dtpro = (_rows_of(clean, d, m, overrides) for m in ("dt", "dt-transformers", "dtpro"))
            sv = study_variant(study, d) if not overrides and d in {x for x, _ in study_cells(study)} else None
            q = [r for r in clean if sv and r["dataset"] == d and r.get("variant") == sv]
            e: dict[str, Any] = {"regime": regime, "dataset": d,
                                 "dt": [r["normalized_score"] for r in dt], "peer": [r["normalized_score"] for r in peer],
                                 "dtpro": [r["normalized_score"] for r in dtpro],
                                 "z_used": [r["normalized_score"] > max(r["normalized_score_zeroed_z"], r["normalized_score_shuffled_z"])
                                            for r in dtpro if r.get("normalized_score_zeroed_z") is not None],
                                 "min_value": [r["diagnostics"]["plan_query"]["scores"]["min_value"]["normalized_score"] for r in q],
                                 "paired_paper": [r["diagnostics"]["plan_query"]["scores"]["paper"]["normalized_score"] for r in q]}
            if len(e["dtpro"]) < 2 and len(e["paired_paper"]) > 1:
                # No rows of the default variant: the plan-query study's rows are that training (V_tau is
                # fitted after plan coding on its own RNG, HASH_NEUTRAL), so their paper-query scores are
                # DT-Pro as shipped, evaluated on the same seeds; the table marks the column so.
                e["dtpro"], e["dtpro_source"] = list(e["paired_paper"]), "plan_query study, paper-query scores"
                e["z_used"] = [r["diagnostics"]["plan_query"]["scores"]["paper"]["normalized_score"]
                               > max(r["normalized_score_zeroed_z"], r["normalized_score_shuffled_z"]) for r in q]
            if len(e["dt"]) > 1 and len(e["dtpro"]) > 1:
                c = st.compare(e["dtpro"], e["dt"])
                lo, hi = c.difference_ci
                e |= {"difference": c.difference, "difference_ci": c.difference_ci, "p_improvement": c.p_improvement,
                      "welch_p": c.welch_p,
                      "call": ("DT-Pro helps" if lo > 0 and c.welch_p < 0.05 else
                               "DT-Pro hurts" if hi < 0 and c.welch_p < 0.05 else
                               f"ties: no difference resolved at n = {c.n_y} / {c.n_x}")}
            out.append(e)
    return out


def render_regimes(v: list[dict[str, Any]]) -> str:
    lines = ["| regime | dataset | DT | peer DT (transformers) | DT-Pro (paper's query) | DT-Pro, min(R̂, V) query "
             "[its paired paper-query score] | DT-Pro − DT [95% CI] | P(DT-Pro > DT) | z used (seeds) | here |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for e in v:
        diff = (f"{e['difference']:+.1f} [{e['difference_ci'][0]:+.1f}, {e['difference_ci'][1]:+.1f}]"
                if "difference" in e else "–")
        pi = f"{e['p_improvement']:.2f}" if "difference" in e else "–"
        mv = f"{_cell(e['min_value'])} [{np.mean(e['paired_paper']):.1f}]" if e["min_value"] else "–"
        z = f"{sum(e['z_used'])}/{len(e['z_used'])}" if e["z_used"] else "–"
        lines.append(f"| {e['regime']} | {e['dataset']} | {_cell(e['dt'])} | {_cell(e['peer'])} | "
                     f"{_cell(e['dtpro'])}{' †' if e.get('dtpro_source') else ''} | "
                     f"{mv} | {diff} | {pi} | {z} | {e.get('call', 'not measured yet')} |")
    return "\n".join(lines) + (
        "\n\nScores: the normalized score of the last checkpoint, mean ± sample std over seeds (one row per seed, "
        "clean commits, CPU preset, fp32). **here** is DT-Pro (today's default) against DT: *helps* / *hurts* "
        "where both the 95% bootstrap interval of the difference excludes 0 and Welch's two-sided p < 0.05, "
        "else *ties* (no difference resolved at that n). The min(R̂, V) column "
        "is the plan-query study's rows (studies/plan_query.yaml), each also scored with the paper's query "
        "on the same episodes (in brackets). † No row of the default variant exists there: the DT-Pro "
        "column is those study rows' paper-query scores (the same training as the default, since V is fitted "
        "after plan coding on its own random streams).")


def render_sections(rows: list[dict[str, Any]]) -> list[str]:
    """The two sections of docs/results.md (headings included), from the ledger's rows."""
    return [
        "## Where DT-Pro helps, per regime",
        render_regimes(regimes(rows)),
        "## The run-time plan query (studies/plan_query.yaml)",
        "Each row of this study is one DT-Pro training evaluated with three plan queries on the same "
        "evaluation seeds: the paper's R̂_t, V_τ(S_t, t) and min(R̂_t, V_τ) (docs/decisions.md, \"The plan "
        "query\"). Differences are paired per seed: one-sided paired t-test p, P(improvement) over the seed "
        "scores, and a two-sided 95% t interval; **wins** and **loses** are the study file's rule, applied as written.",
        render(verdict(rows, load_study(STUDY))),
        "## The peer DT (studies/peer_dt.yaml)",
        "Hugging Face's `DecisionTransformerModel` trained in our loop with our sizes, data and budget, "
        "scored by our evaluator on the same seeds (training/method/models/peer_dt.py), against our DT's rows of "
        "today's default; the call is the study file's rule.",
        render_peer(peer_verdict(rows, load_study(PEER_STUDY))),
        "## medium-replay (studies/medium_replay.yaml)",
        "Where the paper claims most: DT and DT-Pro as shipped, ten seeds each, on a medium-replay made with "
        "D4RL's recipe on our own SAC (random warm-up to the medium level; docs/datasets.md). The call is the "
        "study file's rule: *helps* / *hurts* needs the 95% bootstrap interval of the difference to exclude 0 "
        "and Welch's p < 0.05; the plan does the work only if real z beats zeroed and shuffled z (paired 95% t "
        "intervals above 0). The paper's own numbers are beside it, not part of the rule.",
        render_replay(replay_verdict(rows, load_study(REPLAY_STUDY))),
        "## The plan query on medium-replay (studies/medium_replay_query.yaml)",
        "The paper's query is off the data's support on every step of hopper-medium-replay (its best episode "
        "returns 1,290; the target is 3,600). The plan-query study's paired design on that dataset: one training "
        "per seed scored with the three queries on the same episodes.",
        render(verdict(rows, load_study(REPLAY_QUERY_STUDY)), decides_default=False),
        "## Does z carry the return request? (training/lab/query_probe.py)",
        "Trained runs re-evaluated on the validation seeds 5000–5049 (never the ledger's or the held-out "
        "seeds) with the plan encoder asked for c·R̂_t and the policy's own tokens unchanged; DT, beside it, "
        "given the target c·G. If the plan carries the return request the score moves with c; if z acts as a "
        "state feature it does not. The call is the rule in the probe's docstring, written before it ran.",
        render_probes(),
    ]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--ledger", default=str(ROOT / ledger.LEDGER))
    ap.add_argument("--json", default=None, help="also write the numbers here")
    args = ap.parse_args()
    rows = ledger.load(Path(args.ledger))
    v = verdict(rows, load_study(STUDY))
    peer = peer_verdict(rows, load_study(PEER_STUDY))
    replay = replay_verdict(rows, load_study(REPLAY_STUDY))
    print("\n\n".join(render_sections(rows)))
    if args.json:
        Path(args.json).write_text(json.dumps({"plan_query": v, "peer_dt": peer, "medium_replay": replay}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
