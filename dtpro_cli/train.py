"""``dtpro train``, ``eval``, ``plans``, ``results`` and ``export`` (dispatch to :mod:`training`, which needs torch)."""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from dtpro_cli.common import DEFAULT_DATA_DIR, add_command

if TYPE_CHECKING:  # annotations only: training is imported inside the handlers
    from training.config import TrainConfig


# ------------------------------------------------------------------------------------- training
def _keys(text: str) -> list[str]:
    # split only: the config field checks the names (one line naming the bad one)
    return [k.strip() for k in text.split(",")] if text.strip() else []


def _add_config_args(p: argparse.ArgumentParser) -> None:
    # Defaults are None ("not given") so that a --config file's values are not overridden by flags the
    # user never typed; the effective defaults (maze2d-umaze-dense, dtpro, seed 0) are TrainConfig's.
    p.add_argument("--dataset", default=None, help="dataset id in --data-dir, a path, or a Minari id (default: maze2d-umaze-dense)")
    p.add_argument("--data-dir", default=None, help=f"where dataset ids are looked up (default: {DEFAULT_DATA_DIR}; env DTPRO_DATA_DIR)")
    p.add_argument("--env", default=None,
                   help="evaluation env id, e.g. maze2d-umaze-dense or hopper (default: the one the data names: "
                        "its sidecar, Minari env_spec, or D4RL/Minari name; docs/datasets.md)")
    p.add_argument("--obs-keys", default=None, type=_keys, metavar="KEY,KEY,...",
                   help="keys of a Minari dict observation to concatenate, in this order, into the flat observation, "
                        "e.g. observation,desired_goal (PointMaze/AntMaze: the goal); default: its 'observation' "
                        "key alone (docs/datasets.md)")
    p.add_argument("--method", choices=("dtpro", "dt", "dt-transformers"), default=None,
                   help="DT-Pro or the plain-DT baseline (default: dtpro)")
    p.add_argument("--seed", type=int, default=None, help="the run's seed (default: 0)")
    p.add_argument("--device", default=None,
                   help="auto (CUDA when available, else CPU; the default), cpu, cuda or cuda:N")
    p.add_argument("--preset", default=None, help="budget preset: cpu, paper, smoke (training/config.py; default: none, the paper's budgets)")
    p.add_argument("--config", default=None, help="a JSON file of config overrides")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override any TrainConfig field, e.g. --set n_subgoals=8 (repeatable)")
    p.add_argument("--run-dir", default="", help="run folder (default: runs/<dataset>/<method>-s<seed>, a Minari id's / made -)")


def _resolve_config(args: argparse.Namespace, announce: bool = False):
    """The run's TrainConfig from the flags; ``announce``: print which per-dataset config it used, with
    the run's other progress lines on stdout (on stderr with --print-config, whose stdout is the JSON)."""
    from training.config import TrainConfig, build_config

    data_dir = args.data_dir
    if data_dir is None and TrainConfig.data_dir != DEFAULT_DATA_DIR:  # DTPRO_DATA_DIR set
        data_dir = DEFAULT_DATA_DIR
    return build_config(
        dataset=args.dataset,
        preset=args.preset,
        config_file=args.config,
        overrides=args.overrides,
        data_dir=data_dir,
        env=getattr(args, "env", None),
        obs_keys=getattr(args, "obs_keys", None),
        method=args.method,
        seed=args.seed,
        device=getattr(args, "device", None),
        run_dir=args.run_dir or None,
        announce=(lambda line: print(line, file=sys.stderr if getattr(args, "print_config", False) else sys.stdout,
                                      flush=True)) if announce else None,
    )


def _cmd_train(args: argparse.Namespace) -> int:
    """Resolves a TrainConfig (defaults < training/configs/<dataset>.json < --preset < --config < --set),
    trains with resumable checkpoints in --run-dir, evaluates the last checkpoint on the shared
    evaluation env (DT-Pro also with zeroed and shuffled z) and appends the result to a ledger:
    runs/ledger.jsonl (scratch) by default, the committed results/ledger.jsonl with --record
    (refused from a tree with uncommitted changes unless --allow-dirty).
    """
    from training.config import resolve_numerics
    from training.device import resolve_device
    from training.lab.ledger import LEDGER, SCRATCH_LEDGER

    cfg = _resolve_config(args, announce=True)
    resolve_device(cfg.device)  # a device this torch cannot use is refused before anything runs
    cfg = resolve_numerics(cfg)  # bf16 "auto" -> this device's bool, before any hash
    if args.print_config:
        print(json.dumps(cfg.to_dict(), indent=2))
        return 0
    from training.lab.pipeline import train_and_record

    _check_observation_keys(cfg)
    if sys.argv[1:2] == ["train"]:
        cfg.extra.setdefault("command", " ".join(["dtpro", *sys.argv[1:]]))
    ledger_path = Path(args.ledger) if args.ledger else (LEDGER if args.record else SCRATCH_LEDGER)
    if args.skip_if_recorded:
        from training.lab.ledger import load

        same = [r for r in load(ledger_path) if r.get("config_hash") == cfg.hash()]
        if same:
            print(f"already recorded in {ledger_path} ({same[-1].get('git_rev')}, {same[-1].get('date')}): "
                  f"{cfg.dataset} {cfg.method} seed {cfg.seed}, config {cfg.hash()}; skipped")
            return 0
    result = train_and_record(cfg, write_ledger=not args.no_ledger, ledger_path=ledger_path, allow_dirty=args.allow_dirty)
    if not args.no_ledger and result.get("normalized_score") is not None:
        print(f"[ledger] appended to {ledger_path}", file=sys.stderr)
    print(json.dumps({k: result[k] for k in ("dataset", "method", "seed", "normalized_score", "return_mean", "wall_s", "run_dir")}))
    return 0


def _check_observation_keys(cfg: TrainConfig) -> None:
    """The data read as the run will read it, before anything trains: with ``--obs-keys``, the keys in the
    data and the evaluation env observing them, each problem one line; without it, a note when the data's
    dict observations hold keys the policy will not see (the goal). (training/lab/pipeline.py's preflight
    reads the data without the keys; this check covers them.)"""
    from training.data.env_resolution import check_against_env, resolve_eval_env
    from training.data.errors import DatasetError
    from training.data.loading import load_dataset, resolve_dataset_path
    from training.data.minari_io import dict_observation_keys

    if cfg.obs_keys is None:
        try:
            keys = dict_observation_keys(resolve_dataset_path(cfg.dataset, cfg.data_dir))
        except DatasetError:  # no such data: the preflight says so, in its place among the run's checks
            return
        if keys and set(keys) - {"observation"}:
            print(f"[data] note: the observations are dicts ({', '.join(keys)}); the policy observes 'observation' only, "
                  f"so not {', '.join(k for k in keys if k != 'observation')}; --obs-keys chooses the keys, e.g. "
                  "--obs-keys observation,desired_goal", flush=True)
        return
    ds = load_dataset(cfg.dataset, cfg.data_dir, obs_keys=cfg.obs_keys)
    ev = resolve_eval_env(ds, cfg.env)
    check_against_env(ds, ev)
    assert ev.layout is not None  # read with obs_keys: the reader recorded the layout
    print(f"[data] observation: {ev.layout.describe()} = {ev.layout.obs_dim} values of the dict observation "
          f"(--obs-keys); evaluation env {ev.env_id}", flush=True)


def _cmd_eval(args: argparse.Namespace) -> int:
    from training.method.evaluate import env_id_of, evaluate_actor, reference_scores, suite_reference
    from training.method.trainer import load_run

    art = load_run(args.run_dir)
    actor = art.actor()
    target = args.target_return if args.target_return is not None else art.target_return
    out, _ = evaluate_actor(
        actor, art.normalizer, env_id_of(art.dataset, art.cfg), args.episodes or art.cfg.eval_episodes,
        args.seed if args.seed is not None else art.cfg.eval_seed, target, reference_scores(art.dataset, art.cfg),
        progress_label="eval", suite=suite_reference(art.dataset, art.cfg), reward_model=art.reward_model(),
    )
    print(json.dumps(out, indent=2))
    return 0


def _cmd_results(args: argparse.Namespace) -> int:
    """Prints the headline table (or, with --ablations, the ablation tables). --readme rewrites the
    README's results block and writes docs/results.md beside it with its figures, so that the README's
    table and the doc it points to always come from the same ledger."""
    from training.lab import ledger, results
    from training.lab.ablations import render_ablations

    rows = ledger.load(Path(args.ledger))
    doc = Path(args.doc) if args.doc else (Path(args.readme).parent / "docs" / "results.md" if args.readme else None)
    if args.ablations:
        clean = results.split_clean(rows)[0]
        print(render_ablations(clean, args.datasets or results.study_datasets(clean)))
    if args.readme:
        link = os.path.relpath(doc, Path(args.readme).parent).replace(os.sep, "/")
        from training.lab.query_study import regimes, render_regimes

        changed = ledger.update_readme(Path(args.readme), results.readme_block(rows, link, render_regimes(regimes(rows))))
        print(f"{args.readme}: {'updated' if changed else 'already up to date'}", file=sys.stderr)
    if doc is not None:
        figures = Path(args.figures) if args.figures else doc.parent / "figures"
        from training.lab.query_study import render_sections

        for path in results.write_all(rows, doc, figures, args.datasets, source=args.ledger,
                                      extra_sections=render_sections(rows)):
            print(f"wrote {path}", file=sys.stderr)
    elif args.figures:
        for path in results.draw_all_figures(rows, args.figures, args.datasets):
            print(f"wrote {path}", file=sys.stderr)
    if not args.ablations:
        print(results.render_headline(rows))
    return 0


def _cmd_plans(args: argparse.Namespace) -> int:
    """For a few start states of a DT-Pro Maze2d run: the subgoals plan search found in
    the data next to the subgoals the plan decoder produces from z alone (paper D.4).
    """
    from training.lab.plan_figure import draw_plans

    if not (Path(args.run_dir) / "config.json").is_file():
        print(f"error: {args.run_dir} is not a run folder (no config.json); train one with dtpro train", file=sys.stderr)
        return 2
    out = draw_plans(args.run_dir, args.out, n_starts=args.starts, seed=args.seed)  # PlanFigureError: main's one error line
    print(f"wrote {out}")
    return 0


def _add_training(sub: argparse._SubParsersAction) -> None:
    tr = add_command(sub, "train", _cmd_train, "train DT-Pro (plan search, plan coding, policy) or plain DT; evaluate; append to the ledger")
    _add_config_args(tr)
    tr.add_argument("--record", action="store_true",
                    help="append to the committed ledger results/ledger.jsonl (needs a clean tree)")
    tr.add_argument("--ledger", default=None, help="append to this ledger file instead (default: runs/ledger.jsonl)")
    tr.add_argument("--allow-dirty", action="store_true",
                    help="allow a committed-ledger row from a tree with uncommitted changes (git_rev ends in -dirty)")
    tr.add_argument("--no-ledger", action="store_true", help="do not append the result to any ledger")
    tr.add_argument("--skip-if-recorded", action="store_true",
                    help="do nothing if the ledger already has a row with this exact config (seed included)")
    tr.add_argument("--print-config", action="store_true", help="print the resolved config and exit")

    ev = add_command(sub, "eval", _cmd_eval, "evaluate a trained run directory on the evaluation env")
    ev.add_argument("run_dir", help="a run folder written by dtpro train")
    ev.add_argument("--episodes", type=int, default=None, help="episodes (default: the run's eval_episodes)")
    ev.add_argument("--seed", type=int, default=None, help="first evaluation seed (default: the run's eval_seed)")
    ev.add_argument("--target-return", type=float, default=None, help="target return in reward units (default: the run's)")

    pl = add_command(sub, "plans", _cmd_plans, "draw decoded plans vs plan-search subgoals on the maze (PNG)")
    pl.add_argument("run_dir", help="a DT-Pro run folder on a maze2d dataset")
    pl.add_argument("--out", default=None, help="PNG path (default: docs/plans/<dataset>.png)")
    pl.add_argument("--starts", type=int, default=4, help="number of start states (distinct cells)")
    pl.add_argument("--seed", type=int, default=0, help="which start states are picked")

    rs = add_command(sub, "results", _cmd_results,
                     "the results tables from the ledger: headline (README), every variant and the studies (docs/results.md)")
    rs.add_argument("--ledger", default="results/ledger.jsonl", help="ledger file")
    rs.add_argument("--readme", default=None,
                    help="rewrite the headline table between the markers in this file (e.g. README.md), and write "
                         "--doc with its figures")
    rs.add_argument("--doc", default=None,
                    help="write every variant, the ablation studies and the figures to this Markdown file (default: "
                         "docs/results.md beside --readme when that is given, else none)")
    rs.add_argument("--figures", default=None,
                    help="folder for the per-seed dot plots and the ablation figures (default: figures/ beside --doc)")
    rs.add_argument("--ablations", action="store_true", help="print the ablation / robustness tables instead of the headline")
    rs.add_argument("--datasets", nargs="+", default=None,
                    help="datasets whose ablation studies to render (default: every dataset with a study row)")


# --------------------------------------------------------------------------------------- export
def _cmd_export(args: argparse.Namespace) -> int:
    """Writes plan_encoder.onnx, policy.onnx (optionally plan_decoder.onnx) and manifest.json,
    verifies the bundle loads, evaluates it with onnxruntime on the evaluation env and stores that
    score and the command in the manifest.
    """
    import shlex

    from training.export.export import check_bundle_name, default_bundle_name, export_and_evaluate

    command = "dtpro export " + " ".join(shlex.quote(a) for a in sys.argv[2:]) if sys.argv[1:2] == ["export"] else ""
    name = args.name or default_bundle_name(args.run_dir)
    check_bundle_name(name)  # before the folder below is named by it
    out = Path(args.out) if args.out else Path("exported_models") / name
    manifest = export_and_evaluate(
        args.run_dir, out, name, eval_episodes=args.episodes, include_decoder=args.decoder,
        command=command or f"dtpro export {args.run_dir} --name {name}",
    )
    ev = manifest["evaluation"]
    print(f"wrote {out}: normalized score (onnxruntime) {ev.get('normalized_score_mean', float('nan')):.1f} "
          f"± {ev.get('normalized_score_std', float('nan')):.1f} over {ev['n_episodes']} episodes")
    if args.int8:
        from training.export.quantize import quantize_bundle, record_bundle_score

        q = quantize_bundle(out, out.with_name(out.name + "-int8"), method=args.int8_method,
                            data_dir=args.calibration_data)
        qev = record_bundle_score(q, args.episodes, command=command)
        print(f"wrote {q}: normalized score (int8) {qev.get('normalized_score_mean', float('nan')):.1f} "
              f"± {qev.get('normalized_score_std', float('nan')):.1f}")
    return 0


def _add_export(sub: argparse._SubParsersAction) -> None:
    ex = add_command(sub, "export", _cmd_export, "export a trained run to an ONNX policy bundle (evaluated with onnxruntime)")
    ex.add_argument("run_dir", help="a run folder written by dtpro train")
    ex.add_argument("--name", default=None,
                    help="bundle name: its folder under exported_models/ and the model's name in the API "
                         "(default: the run's dataset as its run folder names it, e.g. mujoco-hopper-medium-v0, "
                         "with -<method> for the baselines, e.g. maze2d-umaze-dense-dt)")
    ex.add_argument("--out", default=None, help="output folder (default: exported_models/<name>)")
    ex.add_argument("--episodes", type=int, default=100, help="evaluation episodes for the manifest's score")
    ex.add_argument("--decoder", action="store_true", help="also export the plan decoder (plan visualisation)")
    ex.add_argument("--int8", action="store_true",
                    help="also write <out>-int8: an int8 copy of the policy (see --int8-method), scored the same way")
    ex.add_argument("--int8-method", choices=("static", "dynamic"), default="static",
                    help="static (default): activation scales calibrated on the dataset and fixed at export, so an "
                         "episode's action does not depend on its batch; dynamic: per-call scales (batch-dependent)")
    ex.add_argument("--calibration-data", default=None, metavar="DIR",
                    help="--int8 static: the folder holding the run's dataset, whose windows fix the activation "
                         "scales (default: the data_dir of the run's training config)")




def add_parsers(sub: argparse._SubParsersAction) -> None:
    """``dtpro train|eval|plans|results|export``."""
    _add_training(sub)
    _add_export(sub)
