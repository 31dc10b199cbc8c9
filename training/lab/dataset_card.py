"""Dataset cards: how a generated dataset was made, its size and its return distribution, as Markdown + PNG.

``dtpro data card <id> ...`` reads ``<data-dir>/<id>.hdf5`` and its sidecar (and the behaviour
policy's ``policy.json`` for locomotion) and writes ``docs/datasets/<id>.md`` and ``<id>.png``, then
rebuilds the index ``docs/datasets/README.md`` from every card's JSON summary. Nothing in a card is
typed by hand.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from dtpro_core.errors import UserError
from dtpro_core.scoring import normalized_score
from training.data.loading import load_dataset


def card_summary(dataset_id: str, data_dir: str | Path, behaviour_dir: str | Path = "behaviour_policies") -> dict[str, Any]:
    ds = load_dataset(dataset_id, data_dir)
    meta = ds.metadata
    ret = ds.episode_returns()
    stats = ds.stats().to_dict()
    lo, hi = meta.get("ref_min_score"), meta.get("ref_max_score")
    out: dict[str, Any] = {
        "dataset_id": dataset_id,
        "env_id": meta.get("env_id"),
        "generator": meta.get("generator"),
        "seed": meta.get("seed"),
        "reward_type": meta.get("reward_type"),
        **{k: v for k, v in stats.items() if k not in ("state_mean", "state_std")},
        "terminals": int(ds.terminals.sum()),
        "timeouts": int(ds.timeouts.sum()),
        "ref_min_score": lo,
        "ref_max_score": hi,
        "generation_wall_s": meta.get("generation_wall_s"),
    }
    try:  # where the data is evaluated, and in which frame; a card of odd data still gets written
        from training.data.env_resolution import resolve_eval_env

        ev = resolve_eval_env(ds)
        out.update(eval_env=ev.env_id, frame=ev.frame, eval_env_from=ev.how)
    except UserError as exc:
        out["eval_env_error"] = str(exc)
    if "frame_conversion" in meta:
        out["frame_conversion"] = meta["frame_conversion"]
    if lo is not None and hi is not None:
        norm = np.asarray(normalized_score(ret, lo, hi))
        out.update(normalized_mean=float(norm.mean()), normalized_std=float(norm.std()),
                   normalized_max=float(norm.max()))
    env_name = str(dataset_id).split("-")[0]
    pj = Path(behaviour_dir) / env_name / "policy.json"
    snaps = meta.get("replay_snapshots") if meta.get("replay_source") == "snapshots" else None
    if isinstance(snaps, dict):
        # rebuilt from a SAC run's snapshots: that run, not the committed medium actor, acted the data
        out["replay_run"] = {k: snaps.get(k) for k in ("dir", "files", "sac_seed", "medium_stop_step",
                                                       "run_total_steps", "snapshot_every", "learning_starts")}
    elif meta.get("generator", "").startswith("dtpro.locomotion") and pj.is_file():
        p = json.loads(pj.read_text())
        out["behaviour"] = {k: p.get(k) for k in ("algorithm", "gym_id", "seed", "target_return", "stop_step",
                                                  "reached_target", "final_eval", "train_wall_s")}
    return out


def _plot(ds_id: str, returns: np.ndarray, lengths: np.ndarray, refs: tuple[float, float] | None, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 3.6))
    if refs is not None:
        vals = np.asarray(normalized_score(returns, *refs))
        a.set_xlabel("episode return, normalised (100 = ref_max)")
    else:
        vals = returns
        a.set_xlabel("episode return")
    a.hist(vals, bins=50, color="tab:blue")
    a.axvline(vals.mean(), color="k", ls="--", lw=1, label=f"mean {vals.mean():.1f}")
    a.set_ylabel("episodes")
    a.legend()
    b.hist(lengths, bins=50, color="tab:orange")
    b.set_xlabel("episode length (steps)")
    fig.suptitle(f"{ds_id}: {returns.size} episodes, {int(lengths.sum())} steps")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def write_card(dataset_id: str, data_dir: str | Path, out_dir: str | Path = "docs/datasets",
               behaviour_dir: str | Path = "behaviour_policies") -> Path:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    s = card_summary(dataset_id, data_dir, behaviour_dir)
    ds = load_dataset(dataset_id, data_dir)
    starts, ends = ds.episode_bounds()
    refs = (s["ref_min_score"], s["ref_max_score"]) if s["ref_min_score"] is not None else None
    _plot(dataset_id, ds.episode_returns(), ends - starts, refs, out / f"{dataset_id}.png")
    (out / f"{dataset_id}.json").write_text(json.dumps(s, indent=2) + "\n")
    lines = [f"# Dataset card: `{dataset_id}`", "",
             (f"Generated with `dtpro data make {dataset_id}` (seed {s['seed']}); {s['generator']}; env `{s['env_id']}`; "
              f"rewards: {s['reward_type']}." if s["generator"] else
              f"Not made here: read from `{ds.source}` ({ds.metadata.get('format')})."), ""]
    if "behaviour" in s:
        b = s["behaviour"]
        fe = b.get("final_eval") or {}
        lines += [f"Behaviour policy: {b['algorithm']} on `{b['gym_id']}`, seed {b['seed']}, stopped at step "
                  f"{b['stop_step']} when its stochastic evaluation return was {fe.get('eval_mean', float('nan')):.1f} "
                  f"± {fe.get('eval_std', float('nan')):.1f} (target {b['target_return']:.1f}, the D4RL medium level; "
                  f"reached: {b['reached_target']}); SAC training took {b['train_wall_s']:.0f} s. "
                  f"Saved as `behaviour_policies/{b['gym_id'].split('-')[0].lower()}/policy.npz`.", ""]
    if "replay_run" in s:
        r = s["replay_run"]
        lines += [f"Acted by a stable-baselines3 SAC run (seed {r['sac_seed']}) from scratch to its medium stop at step "
                  f"{r['medium_stop_step']:,}: uniform-random actions for the first {r['learning_starts']:,} steps, then "
                  f"each step by the nearest of its {len(r['files'] or [])} actor snapshots (every {r['snapshot_every']:,} steps) in "
                  f"`{r['dir']}/`, rolled out with seeded stochastic actions (docs/datasets.md).", ""]
    lines += ["| | |", "|---|---|",
              f"| steps | {s['n_steps']:,} |", f"| episodes | {s['n_episodes']:,} |",
              f"| obs / act dims | {s['obs_dim']} / {s['act_dim']} |",
              f"| terminals / timeouts | {s['terminals']:,} / {s['timeouts']:,} |",
              f"| episode return | {s['return_mean']:.1f} ± {s['return_std']:.1f} (min {s['return_min']:.1f}, max {s['return_max']:.1f}) |",
              f"| episode length | {s['length_mean']:.1f} (min {s['length_min']}, max {s['length_max']}) |"]
    if refs is not None:
        lines += [f"| reference scores | ref_min {s['ref_min_score']:.2f}, ref_max {s['ref_max_score']:.2f} |",
                  f"| normalised return | {s['normalized_mean']:.1f} ± {s['normalized_std']:.1f} (max {s['normalized_max']:.1f}) |"]
    if s.get("generation_wall_s") is not None:
        lines.append(f"| generation time | {s['generation_wall_s']:.1f} s |")
    if s.get("eval_env"):
        lines.append(f"| evaluation env | `{s['eval_env']}` ({s['eval_env_from']}), frame `{s['frame']}` |")
    if s.get("frame_conversion"):
        c = s["frame_conversion"]
        lines.append(f"| frame conversion | {', '.join(c['converted'])} from `{c['from']}` to `{c['to']}`: {c['formula']}; "
                     f"D4RL's goal {c['d4rl_goal']} → {c['goal_after_conversion']}; not converted: {c['not_converted']} |")
    lines += ["", f"![returns and lengths]({dataset_id}.png)", ""]
    (out / f"{dataset_id}.md").write_text("\n".join(lines))
    write_index(out)
    return out / f"{dataset_id}.md"


def write_index(out_dir: str | Path) -> Path:
    out = Path(out_dir)
    rows = []
    for j in sorted(out.glob("*.json")):
        s = json.loads(j.read_text())
        norm = f"{s['normalized_mean']:.1f}" if "normalized_mean" in s else "—"
        rows.append(f"| [{s['dataset_id']}]({s['dataset_id']}.md) | {s['n_steps']:,} | {s['n_episodes']:,} | "
                    f"{s['return_mean']:.1f} | {norm} | {s['reward_type']} |")
    text = ["# Dataset cards", "",
            "Generated by `dtpro data card <id>` from the datasets made here (`docs/datasets.md` says how they "
            "are made). Regenerate after remaking a dataset.", "",
            "| dataset | steps | episodes | return mean | normalised | rewards |", "|---|---|---|---|---|---|",
            *rows, ""]
    (out / "README.md").write_text("\n".join(text))
    return out / "README.md"
