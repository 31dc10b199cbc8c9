"""The ``dtpro`` console script.

Every subcommand imports its heavy dependencies (torch, gymnasium, h5py, onnxruntime) inside its
handler, never at module level, so ``dtpro serve`` works in a serving-only install that has no torch
and ``dtpro --help`` is instant.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

DEFAULT_DATA_DIR = os.environ.get("DTPRO_DATA_DIR", "datasets")


class _Formatter(argparse.ArgumentDefaultsHelpFormatter, argparse.RawDescriptionHelpFormatter):
    """Show defaults in every --help and keep hand-wrapped descriptions as written."""


# --------------------------------------------------------------------------------------- data
def _cmd_data_make(args: argparse.Namespace) -> int:
    from dtpro_core.envs.locomotion import LOCOMOTION_DATASETS
    from dtpro_core.envs.maze2d import MAZE2D_DATASETS

    if args.dataset_id in LOCOMOTION_DATASETS:
        from training.datagen.locomotion import make_dataset as make_locomotion

        try:
            path = make_locomotion(args.dataset_id, args.out_dir, behaviour_dir=args.behaviour_dir,
                                   n_steps=args.steps, seed=args.seed, progress=not args.no_progress)
        except FileNotFoundError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        print(f"wrote {path}")
        return 0
    if args.dataset_id not in MAZE2D_DATASETS:
        known = ", ".join(sorted(MAZE2D_DATASETS) + sorted(LOCOMOTION_DATASETS))
        print(f"error: unknown dataset id {args.dataset_id!r}; known: {known}", file=sys.stderr)
        return 2
    from training.datagen.maze2d import make_dataset

    path = make_dataset(
        args.dataset_id,
        args.out_dir,
        n_steps=args.steps,
        seed=args.seed,
        progress=not args.no_progress,
    )
    print(f"wrote {path}")
    return 0


def _cmd_data_behaviour(args: argparse.Namespace) -> int:
    from dtpro_core.envs.locomotion import LOCOMOTION_ENVS

    if args.env not in LOCOMOTION_ENVS:
        print(f"error: unknown env {args.env!r}; known: {', '.join(LOCOMOTION_ENVS)}", file=sys.stderr)
        return 2
    try:
        from training.datagen.behaviour_sac import train_behaviour_policy
    except ImportError as e:  # stable-baselines3 is its own extra
        print(f"error: {e}; install with: pip install 'dtpro[behaviour]'", file=sys.stderr)
        return 2
    out = train_behaviour_policy(args.env, Path(args.behaviour_dir) / args.env, seed=args.seed,
                                 target_return=args.target_return, max_steps=args.max_steps,
                                 eval_every=args.eval_every, eval_episodes=args.eval_episodes)
    print(f"wrote {out}")
    return 0


def _cmd_data_card(args: argparse.Namespace) -> int:
    from training.dataset_card import write_card

    for did in args.dataset_ids:
        print(f"wrote {write_card(did, args.data_dir, args.out_dir, args.behaviour_dir)}")
    return 0


def _cmd_data_info(args: argparse.Namespace) -> int:
    from training.data.loading import load_dataset

    ds = load_dataset(args.path, data_dir=args.data_dir)
    info = {"source": ds.source, **ds.stats().to_dict(), "trailing_steps": ds.trailing_steps}
    for key in ("dataset_id", "env_id", "seed", "ref_min_score", "ref_max_score"):
        if key in ds.metadata:
            info[key] = ds.metadata[key]
    print(json.dumps(info, indent=2))
    return 0


def _add_data(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("data", help="generate, inspect and validate offline datasets", formatter_class=_Formatter)
    dsub = p.add_subparsers(dest="data_cmd", required=True, metavar="{make,behaviour,card,info}")

    mk = dsub.add_parser(
        "make",
        help="generate a local dataset by its D4RL recipe (e.g. maze2d-umaze-dense)",
        formatter_class=_Formatter,
        description="Generate a dataset deterministically from a seed and compute its reference scores.\n"
        "Writes <out-dir>/<dataset-id>.hdf5 (D4RL layout) and a .json sidecar. Interrupted runs resume\n"
        "from the finished chunks in <out-dir>/.chunks/ (shared by the dense and sparse variants).",
    )
    mk.add_argument("dataset_id", help="dataset id, e.g. maze2d-umaze-dense, hopper-medium, hopper-medium-delayed")
    mk.add_argument("--steps", type=int, default=None, help="number of transitions (default: the dataset's own, 1M for umaze)")
    mk.add_argument("--seed", type=int, default=0, help="generation seed")
    mk.add_argument("--out-dir", default=DEFAULT_DATA_DIR, help="output folder (env DTPRO_DATA_DIR)")
    mk.add_argument("--no-progress", action="store_true", help="no progress bar")
    mk.add_argument("--behaviour-dir", default="behaviour_policies",
                    help="where locomotion behaviour policies live (<dir>/<env>/policy.npz, replay.npz)")
    mk.set_defaults(func=_cmd_data_make)

    bh = dsub.add_parser(
        "behaviour",
        help="train the SAC behaviour policy of a locomotion env up to the D4RL medium level",
        formatter_class=_Formatter,
        description="stable-baselines3 SAC on <env>-v5, evaluated every --eval-every steps (stochastic), stopped\n"
        "when the mean evaluation return reaches the D4RL medium level. Writes <behaviour-dir>/<env>/policy.npz\n"
        "(the actor, numpy), policy.json and replay.npz (medium-replay); checkpoints let a killed run resume.",
    )
    bh.add_argument("env", help="hopper, walker2d or halfcheetah")
    bh.add_argument("--seed", type=int, default=0, help="SAC seed")
    bh.add_argument("--target-return", type=float, default=None, help="stop return (default: the D4RL medium level)")
    bh.add_argument("--max-steps", type=int, default=1_000_000, help="give up after this many env steps")
    bh.add_argument("--eval-every", type=int, default=5_000, help="env steps between evaluations")
    bh.add_argument("--eval-episodes", type=int, default=10, help="episodes per evaluation")
    bh.add_argument("--behaviour-dir", default="behaviour_policies", help="output root")
    bh.set_defaults(func=_cmd_data_behaviour)

    cd = dsub.add_parser("card", help="write the dataset card (Markdown + return/length plot) of generated datasets",
                         formatter_class=_Formatter)
    cd.add_argument("dataset_ids", nargs="+", help="dataset ids in --data-dir")
    cd.add_argument("--data-dir", default=DEFAULT_DATA_DIR, help="where dataset ids are looked up")
    cd.add_argument("--out-dir", default="docs/datasets", help="where cards and the index go")
    cd.add_argument("--behaviour-dir", default="behaviour_policies", help="behaviour policies (for locomotion cards)")
    cd.set_defaults(func=_cmd_data_card)

    info = dsub.add_parser(
        "info",
        help="validate a dataset file or folder and print its statistics",
        formatter_class=_Formatter,
    )
    info.add_argument("path", help="D4RL .hdf5 file, Minari dataset folder, or a dataset id in --data-dir")
    info.add_argument("--data-dir", default=DEFAULT_DATA_DIR, help="where dataset ids are looked up")
    info.set_defaults(func=_cmd_data_info)


# ------------------------------------------------------------------------------------- training
def _add_config_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--dataset", default="maze2d-umaze-dense", help="dataset id in --data-dir, or a path")
    p.add_argument("--data-dir", default=DEFAULT_DATA_DIR, help="where dataset ids are looked up")
    p.add_argument("--method", choices=("dtpro", "dt"), default="dtpro", help="DT-Pro or the plain-DT baseline")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--preset", default=None, help="budget preset: cpu, paper, smoke (training/config.py)")
    p.add_argument("--config", default=None, help="a JSON file of config overrides")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override any TrainConfig field, e.g. --set n_subgoals=8 (repeatable)")
    p.add_argument("--run-dir", default="", help="run folder (default runs/<dataset>/<method>-s<seed>)")


def _resolve_config(args: argparse.Namespace):
    from training.config import build_config

    return build_config(
        dataset=args.dataset,
        preset=args.preset,
        config_file=args.config,
        overrides=args.overrides,
        data_dir=args.data_dir,
        method=args.method,
        seed=args.seed,
        run_dir=args.run_dir or None,
    )


def _cmd_train(args: argparse.Namespace) -> int:
    from training.ledger import LEDGER, SCRATCH_LEDGER

    cfg = _resolve_config(args)
    if args.print_config:
        print(json.dumps(cfg.to_dict(), indent=2))
        return 0
    from training.pipeline import train_and_record

    if sys.argv[1:2] == ["train"]:
        cfg.extra.setdefault("command", " ".join(["dtpro", *sys.argv[1:]]))
    ledger_path = Path(args.ledger) if args.ledger else (LEDGER if args.record else SCRATCH_LEDGER)
    if args.skip_if_recorded:
        from training.ledger import load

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


def _cmd_eval(args: argparse.Namespace) -> int:
    from training.evaluate import env_id_of, evaluate_actor, reference_scores
    from training.torch_actor import TorchActor
    from training.trainer import load_run

    art = load_run(args.run_dir)
    actor = TorchActor(art.policy, art.coder.encoder if art.coder is not None else None, plan_stats=art.plan_stats)
    target = args.target_return if args.target_return is not None else art.target_return
    out, _ = evaluate_actor(
        actor, art.normalizer, env_id_of(art.dataset, art.cfg), args.episodes or art.cfg.eval_episodes,
        args.seed if args.seed is not None else art.cfg.eval_seed, target, reference_scores(art.dataset),
        progress_label="eval",
    )
    print(json.dumps(out, indent=2))
    return 0


def _cmd_results(args: argparse.Namespace) -> int:
    from training import ledger

    rows = ledger.load(Path(args.ledger))
    if args.ablations:
        from training.ablations import draw_figures, render_ablations

        text = render_ablations(rows, args.datasets)
        print(text)
        if args.doc:
            Path(args.doc).parent.mkdir(parents=True, exist_ok=True)
            Path(args.doc).write_text("# Ablations and robustness (generated)\n\n" + text)
            print(f"wrote {args.doc}", file=sys.stderr)
        if args.figures:
            for path in draw_figures(rows, args.datasets, args.figures):
                print(f"wrote {path}", file=sys.stderr)
        return 0
    table = ledger.render_table(rows)
    print(table)
    if args.readme:
        changed = ledger.update_readme(Path(args.readme), table)
        print(f"{args.readme}: {'updated' if changed else 'already up to date'}", file=sys.stderr)
    return 0


def _cmd_plans(args: argparse.Namespace) -> int:
    from training.plan_figure import PlanFigureError, draw_plans

    if not (Path(args.run_dir) / "config.json").is_file():
        print(f"error: {args.run_dir} is not a run folder (no config.json); train one with dtpro train", file=sys.stderr)
        return 2
    try:
        out = draw_plans(args.run_dir, args.out, n_starts=args.starts, seed=args.seed)
    except PlanFigureError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {out}")
    return 0


def _add_training(sub: argparse._SubParsersAction) -> None:
    tr = sub.add_parser(
        "train",
        help="train DT-Pro (plan search, plan coding, policy) or plain DT; evaluate; append to the ledger",
        formatter_class=_Formatter,
        description="Resolves a TrainConfig (defaults < training/configs/<dataset>.json < --preset < --config < --set),\n"
        "trains with resumable checkpoints in --run-dir, evaluates the last checkpoint on the shared\n"
        "evaluation env (DT-Pro also with zeroed and shuffled z) and appends the result to a ledger:\n"
        "runs/ledger.jsonl (scratch) by default, the committed benchmarks/ledger.jsonl with --record\n"
        "(refused from a tree with uncommitted changes unless --allow-dirty).",
    )
    _add_config_args(tr)
    tr.add_argument("--record", action="store_true",
                    help="append to the committed ledger benchmarks/ledger.jsonl (needs a clean tree)")
    tr.add_argument("--ledger", default=None, help="append to this ledger file instead (default: runs/ledger.jsonl)")
    tr.add_argument("--allow-dirty", action="store_true",
                    help="allow a committed-ledger row from a tree with uncommitted changes (git_rev ends in -dirty)")
    tr.add_argument("--no-ledger", action="store_true", help="do not append the result to any ledger")
    tr.add_argument("--skip-if-recorded", action="store_true",
                    help="do nothing if the ledger already has a row with this exact config (seed included)")
    tr.add_argument("--print-config", action="store_true", help="print the resolved config and exit")
    tr.set_defaults(func=_cmd_train)

    ev = sub.add_parser("eval", help="evaluate a trained run directory on the evaluation env", formatter_class=_Formatter)
    ev.add_argument("run_dir", help="a run folder written by dtpro train")
    ev.add_argument("--episodes", type=int, default=None, help="episodes (default: the run's eval_episodes)")
    ev.add_argument("--seed", type=int, default=None, help="first evaluation seed (default: the run's eval_seed)")
    ev.add_argument("--target-return", type=float, default=None, help="target return in reward units (default: the run's)")
    ev.set_defaults(func=_cmd_eval)

    pl = sub.add_parser("plans", help="draw decoded plans vs plan-search subgoals on the maze (PNG)",
                        formatter_class=_Formatter,
                        description="For a few start states of a DT-Pro Maze2d run: the subgoals plan search found in\n"
                        "the data next to the subgoals the plan decoder produces from z alone (paper D.4).")
    pl.add_argument("run_dir", help="a DT-Pro run folder on a maze2d dataset")
    pl.add_argument("--out", default=None, help="PNG path (default docs/plans/<dataset>.png)")
    pl.add_argument("--starts", type=int, default=4, help="number of start states (distinct cells)")
    pl.add_argument("--seed", type=int, default=0, help="which start states are picked")
    pl.set_defaults(func=_cmd_plans)

    rs = sub.add_parser("results", help="rebuild the results table from the ledger", formatter_class=_Formatter)
    rs.add_argument("--ledger", default="benchmarks/ledger.jsonl", help="ledger file")
    rs.add_argument("--readme", default=None, help="also rewrite the table between the markers in this file (e.g. README.md)")
    rs.add_argument("--ablations", action="store_true",
                    help="the ablation / robustness tables (one per study) instead of the results table")
    rs.add_argument("--datasets", nargs="+", default=["maze2d-umaze-dense", "maze2d-medium-dense"],
                    help="with --ablations: datasets whose studies to render")
    rs.add_argument("--doc", default=None, help="with --ablations: also write the tables to this Markdown file")
    rs.add_argument("--figures", default=None, help="with --ablations: write score-vs-setting PNGs to this folder")
    rs.set_defaults(func=_cmd_results)


# --------------------------------------------------------------------------------------- export
def _cmd_export(args: argparse.Namespace) -> int:
    import shlex

    from training.export import export_and_evaluate

    command = "dtpro export " + " ".join(shlex.quote(a) for a in sys.argv[2:]) if sys.argv[1:2] == ["export"] else ""
    out = Path(args.out) if args.out else Path("exported_models") / args.name
    manifest = export_and_evaluate(
        args.run_dir, out, args.name, eval_episodes=args.episodes, include_decoder=args.decoder,
        command=command or f"dtpro export {args.run_dir} --name {args.name}",
    )
    ev = manifest["evaluation"]
    print(f"wrote {out}: normalized score (onnxruntime) {ev.get('normalized_score_mean', float('nan')):.1f} "
          f"± {ev.get('normalized_score_std', float('nan')):.1f} over {ev['n_episodes']} episodes")
    if args.int8:
        from training.quantize import quantize_bundle, record_bundle_score

        q = quantize_bundle(out, out.with_name(out.name + "-int8"))
        qev = record_bundle_score(q, args.episodes, command=command)
        print(f"wrote {q}: normalized score (int8) {qev.get('normalized_score_mean', float('nan')):.1f} "
              f"± {qev.get('normalized_score_std', float('nan')):.1f}")
    return 0


def _add_export(sub: argparse._SubParsersAction) -> None:
    ex = sub.add_parser(
        "export",
        help="export a trained run to an ONNX policy bundle (evaluated with onnxruntime)",
        formatter_class=_Formatter,
        description="Writes plan_encoder.onnx, policy.onnx (optionally plan_decoder.onnx) and manifest.json,\n"
        "verifies the bundle loads, evaluates it with onnxruntime on the evaluation env and stores that\n"
        "score and the command in the manifest.",
    )
    ex.add_argument("run_dir", help="a run folder written by dtpro train")
    ex.add_argument("--name", required=True, help="bundle name (folder under exported_models/)")
    ex.add_argument("--out", default=None, help="output folder (default exported_models/<name>)")
    ex.add_argument("--episodes", type=int, default=100, help="evaluation episodes for the manifest's score")
    ex.add_argument("--decoder", action="store_true", help="also export the plan decoder (plan visualisation)")
    ex.add_argument("--int8", action="store_true",
                    help="also write <out>-int8: dynamic int8 quantization of the policy, scored the same way")
    ex.set_defaults(func=_cmd_export)


# -------------------------------------------------------------------------------------- serving
def _cmd_serve(args: argparse.Namespace) -> int:
    from pydantic import ValidationError

    from serving.settings import ServerSettings

    overrides = {k: v for k, v in vars(args).items() if k in ServerSettings.model_fields}
    try:
        settings = ServerSettings(**overrides)  # flags over DTPRO_* env over defaults
    except ValidationError as exc:
        print(f"error: invalid server settings:\n{exc}", file=sys.stderr)
        return 2
    from serving.server import serve

    return serve(settings)


def _cmd_drive(args: argparse.Namespace) -> int:
    import httpx

    from serving.client import DTProError
    from serving.driver import drive

    try:
        report = drive(args.url, args.episodes, args.seed, args.model, args.target_return,
                       api_key=args.api_key or os.environ.get("DTPRO_API_KEY") or None, timeout=args.timeout,
                       stream=args.stream)
    except (DTProError, httpx.TransportError, OSError) as exc:
        print(f"error: {args.url}: {exc}", file=sys.stderr)
        return 2
    summary = report.summary()
    if args.json_out:
        Path(args.json_out).write_text(json.dumps(report.to_dict(), indent=2) + "\n")
    print(json.dumps(summary, indent=2))
    return 0


def _add_serving(sub: argparse._SubParsersAction) -> None:
    import typing

    # pydantic-settings only (no torch, no onnxruntime): the flags are generated from the settings
    # model so that every setting is a flag, with its default and env var in --help
    from serving.settings import ServerSettings

    sv = sub.add_parser(
        "serve",
        help="serve policy bundles over HTTP (FastAPI + uvicorn, onnxruntime only)",
        formatter_class=_Formatter,
        description="Loads every bundle in --models-dir, warms it, and serves the episode API (SPEC §5).\n"
        "Each flag overrides its DTPRO_* environment variable. OpenAPI docs at /docs.",
    )
    for name, f in ServerSettings.model_fields.items():
        default = f.get_default(call_default_factory=True)
        shown = ",".join(default) if isinstance(default, list) else default
        shown = "none" if shown in (None, "") else shown
        choices = typing.get_args(f.annotation) if typing.get_origin(f.annotation) is typing.Literal else None
        sv.add_argument(
            "--" + name.replace("_", "-"), dest=name, default=argparse.SUPPRESS, choices=choices,
            metavar=None if choices else name.upper(),
            help=f"{f.description} (default: {shown}; env DTPRO_{name.upper()})",
        )
    sv.set_defaults(func=_cmd_serve)

    dr = sub.add_parser(
        "drive",
        help="run gymnasium evaluation episodes against a running server; print return and normalized score",
        formatter_class=_Formatter,
        description="Gets the model's env_id from GET /v1/models, runs episodes seed, seed+1, … on its\n"
        "evaluation env, one step request per env step.",
    )
    dr.add_argument("--url", default="http://127.0.0.1:8000", help="server base URL")
    dr.add_argument("--episodes", type=int, default=1, help="number of episodes")
    dr.add_argument("--seed", type=int, default=0, help="seed of the first episode's reset")
    dr.add_argument("--model", default=None, help="model name (default: the server's default model)")
    dr.add_argument("--target-return", type=float, default=None, help="target return (default: the model's)")
    dr.add_argument("--api-key", default=None, help="API key (default: env DTPRO_API_KEY)")
    dr.add_argument("--timeout", type=float, default=10.0, help="per-request timeout in seconds")
    dr.add_argument("--stream", action="store_true", help="step each episode over one WebSocket (/v1/episodes/{id}/stream)")
    dr.add_argument("--json-out", default=None, help="also write the full report (every episode) to this JSON file")
    dr.set_defaults(func=_cmd_drive)


# ------------------------------------------------------------------------------------- loadtest
def _add_loadtest(sub: argparse._SubParsersAction) -> None:
    def numbers(kind: type) -> object:
        def parse(text: str) -> list:
            try:
                vals = [kind(x) for x in text.split(",") if x.strip()]
            except ValueError:
                raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from None
            if not vals or any(v <= 0 for v in vals):
                raise argparse.ArgumentTypeError(f"expected positive numbers, got {text!r}")
            return vals

        return parse

    def run(args: argparse.Namespace) -> int:
        from serving.loadtest import run_cli  # httpx, numpy, gymnasium only when the command runs

        return run_cli(args)

    lt = sub.add_parser(
        "loadtest",
        help="load-test a policy server: closed loop (N env episodes) or open loop (constant request rate)",
        formatter_class=_Formatter,
        description="closed: N concurrent episodes, each a real gymnasium env stepping through the HTTP API.\n"
        "open: a constant arrival rate of step requests over --slots episodes, latency measured from each\n"
        "request's intended send time (no coordinated omission). Warm-up excluded; p50/p90/p99/p99.9/max,\n"
        "achieved vs offered rate, errors, and the CPU the load generator itself used. Exit 1 on any error.",
    )
    lt.add_argument("--mode", choices=("closed", "open"), default="closed", help="closed loop or open loop")
    lt.add_argument("--url", default=None, help="base URL of a running server")
    lt.add_argument("--spawn-server", action="store_true", help="start our server in a subprocess on a free loopback port")
    lt.add_argument("--models-dir", default=None, help="with --spawn-server: its models folder (default: the server's default)")
    lt.add_argument("--server-setting", action="append", default=[], metavar="KEY=VALUE",
                    help="with --spawn-server: a server setting, e.g. batch_max_size=64 (repeatable)")
    lt.add_argument("--model", default=None, help="model name (default: the server's default model)")
    lt.add_argument("--concurrency", type=numbers(int), default=[1, 4, 16, 64], help="closed loop: episodes, comma-separated sweep")
    lt.add_argument("--rate", type=numbers(float), default=[250.0, 500.0, 1000.0], help="open loop: requests/s, comma-separated sweep")
    lt.add_argument("--slots", type=int, default=256, help="open loop: episodes the requests go round-robin over")
    lt.add_argument("--duration", type=float, default=10.0, help="measured seconds per point")
    lt.add_argument("--warmup", type=float, default=2.0, help="seconds excluded before each measurement")
    lt.add_argument("--client", choices=("lean", "httpx", "ws"), default="lean",
                    help="client of the generator: lean HTTP/1.1, httpx (serving.client), or ws (steps over each episode's WebSocket stream)")
    lt.add_argument("--timeout", type=float, default=10.0, help="per-request timeout in seconds")
    lt.add_argument("--seed", type=int, default=0, help="env reset seeds start here")
    lt.add_argument("--api-key", default=None, help="API key (default: env DTPRO_API_KEY)")
    lt.add_argument("--label", default="server", help="name of this server in the JSON and the plot")
    lt.add_argument("--json-out", default=None, help="write every run's record to this JSON file")
    lt.add_argument("--plot", default=None, help="draw latency percentiles and throughput against load to this PNG")
    lt.set_defaults(func=run)


# --------------------------------------------------------------------------------------- main
def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="dtpro",
        description="DT-Pro: train Decision Transformers that plan in a latent space, export them to ONNX,\n"
        "and serve them over HTTP.",
        formatter_class=_Formatter,
    )
    sub = parser.add_subparsers(dest="cmd", required=True)
    _add_data(sub)
    _add_training(sub)
    _add_export(sub)
    _add_serving(sub)
    _add_loadtest(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    from training.config import ConfigError, RunNotFoundError
    from training.data.errors import DatasetError
    from training.ledger import DirtyTreeError

    try:
        return int(args.func(args) or 0)
    except (DatasetError, DirtyTreeError, ConfigError, RunNotFoundError) as exc:
        # a bad file, flag or folder is the user's to fix: say what is wrong, no traceback
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except ModuleNotFoundError as exc:
        if exc.name not in ("torch", "gymnasium", "mujoco", "h5py", "matplotlib"):
            raise
        print(f"error: `dtpro {args.cmd}` needs {exc.name}, which this install lacks (a serving-only "
              "install?); install the training extra: pip install -e '.[train]'", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())

