"""``dtpro serve`` (dispatches to :mod:`serving`, no torch), ``drive`` and ``loadtest`` (to :mod:`clients`)."""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from dtpro_cli.common import add_command


# -------------------------------------------------------------------------------------- serving
def _cmd_serve(args: argparse.Namespace) -> int:
    """Loads every bundle in --models-dir, warms it, and serves the episode API (docs/design.md#episodes).
    Each flag overrides its DTPRO_* environment variable. OpenAPI docs at /docs.
    """
    from pydantic import ValidationError

    from serving.settings import ServerSettings

    overrides = {k: v for k, v in vars(args).items() if k in ServerSettings.model_fields}
    try:
        settings = ServerSettings(**overrides)  # flags over DTPRO_* env over defaults
    except ValidationError as exc:
        print(f"error: invalid server settings:\n{exc}", file=sys.stderr)
        return 2
    problem = settings.open_bind_problem() or settings.workers_problem()  # before importing the server (onnxruntime): one line
    if problem is not None:
        print(f"error: {problem}", file=sys.stderr)
        return 2
    from serving.server import serve

    return serve(settings)


def _cmd_drive(args: argparse.Namespace) -> int:
    """Gets the model's env_id from GET /v1/models, runs episodes seed, seed+1, … on its
    evaluation env, one step request per env step.
    """
    import httpx

    from clients.driver import drive
    from serving.client import DTProError

    try:
        report = drive(args.url, args.episodes, args.seed, args.model, args.target_return,
                       api_key=args.api_key or os.environ.get("DTPRO_API_KEY") or None, timeout=args.timeout,
                       stream=args.stream, protocol=args.protocol, flat_observations=args.flat_observations)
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

    sv = add_command(sub, "serve", _cmd_serve, "serve policy bundles over HTTP (FastAPI + uvicorn, onnxruntime only)")
    for name, f in ServerSettings.model_fields.items():
        default = f.get_default(call_default_factory=True)
        shown = ",".join(default) if isinstance(default, list) else default
        shown = "none" if shown in (None, "") else shown
        description = f.description or ""
        if default is None and "; unset: " in description:
            # the description says what unset resolves to: that is the default to show, once
            description, shown = description.split("; unset: ", 1)
        choices = typing.get_args(f.annotation) if typing.get_origin(f.annotation) is typing.Literal else None
        # a bool flag alone means true (--allow-open); it also takes a value (--access-log false)
        flag = {"nargs": "?", "const": "true"} if f.annotation is bool else {}
        sv.add_argument(
            "--" + name.replace("_", "-"), dest=name, default=argparse.SUPPRESS, choices=choices,
            metavar=None if choices else name.upper(),
            help=f"{description} (default: {shown}; env DTPRO_{name.upper()})", **flag,
        )

    dr = add_command(sub, "drive", _cmd_drive, "run gymnasium evaluation episodes against a running server; print return and normalized score")
    dr.add_argument("--url", default="http://127.0.0.1:8000", help="server base URL")
    dr.add_argument("--episodes", type=int, default=1, help="number of episodes")
    dr.add_argument("--seed", type=int, default=0, help="seed of the first episode's reset")
    dr.add_argument("--model", default=None, help="model name (default: the server's default model)")
    dr.add_argument("--target-return", type=float, default=None, help="target return (default: the model's)")
    dr.add_argument("--api-key", default=None, help="API key (default: env DTPRO_API_KEY)")
    dr.add_argument("--timeout", type=float, default=10.0, help="per-request timeout in seconds")
    dr.add_argument("--stream", action="store_true", help="step each episode over one WebSocket (/v1/episodes/{id}/stream)")
    dr.add_argument("--protocol", choices=("v1", "v2"), default="v1",
                    help="v2: step each episode as a Triton sequence through tritonclient.http over the Open Inference "
                         "Protocol (/v2/models/{name}/infer; needs the v2client extra)")
    dr.add_argument("--flat-observations", action="store_true",
                    help="for a model with an observation layout (dict observations): send each observation flattened "
                         "by the layout instead of as a JSON object of its keys (v2 always sends it flat)")
    dr.add_argument("--json-out", default=None, help="also write the full report (every episode) to this JSON file")


# ------------------------------------------------------------------------------------- loadtest
def _protocols(text: str) -> list[str]:
    names = [x.strip() for x in text.split(",") if x.strip()]
    if not names or any(n not in ("v1", "v2") for n in names):
        raise argparse.ArgumentTypeError(f"expected v1, v2 or v1,v2, got {text!r}")
    return names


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
        """closed: N concurrent episodes, each a real gymnasium env stepping through the HTTP API.
        open: a constant arrival rate of step requests over --slots episodes, latency measured from each
        request's intended send time (no coordinated omission). Warm-up excluded; p50/p90/p99/p99.9/max,
        achieved vs offered rate, errors, and the CPU the load generator itself used. Exit 1 on any error.
        """
        from clients.loadtest import run_cli  # httpx, numpy, gymnasium only when the command runs

        return run_cli(args)

    lt = add_command(sub, "loadtest", run, "load-test a policy server: closed loop (N env episodes) or open loop (constant request rate)")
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
    lt.add_argument("--protocol", type=_protocols, default=["v1"], metavar="v1|v2|v1,v2",
                    help="the API the steps go over: /v1, the Open Inference Protocol /v2 (binary tensors, as tritonclient "
                         "sends them; lean client only), or both, each load point run once per protocol, back to back")
    lt.add_argument("--timeout", type=float, default=10.0, help="per-request timeout in seconds")
    lt.add_argument("--seed", type=int, default=0, help="env reset seeds start here")
    lt.add_argument("--api-key", default=None, help="API key (default: env DTPRO_API_KEY)")
    lt.add_argument("--label", default="server", help="name of this server in the JSON and the plot")
    lt.add_argument("--json-out", default=None, help="write every run's record to this JSON file")
    lt.add_argument("--plot", default=None, help="draw latency percentiles and throughput against load to this PNG")




def add_parsers(sub: argparse._SubParsersAction) -> None:
    """``dtpro serve|drive|loadtest``."""
    _add_serving(sub)
    _add_loadtest(sub)
