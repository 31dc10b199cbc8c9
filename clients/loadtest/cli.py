"""``dtpro loadtest`` (its flags are in :mod:`dtpro_cli.serve`)."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path
from typing import Any

from clients.loadtest.lean_http import require_plain_http
from clients.loadtest.loops import closed_loop, open_loop, record_trajectories, run_sync
from clients.loadtest.plot import plot_sweep
from clients.loadtest.spawn import maybe_spawn
from clients.loadtest.stats import format_run


# ------------------------------------------------------------------------------ dtpro loadtest
def run_cli(args: Any) -> int:
    """``dtpro loadtest`` (flags in :mod:`dtpro_cli.serve`); exit 1 when any request failed."""
    import httpx

    from clients.driver import make_env

    if not args.spawn_server and not args.url:
        print("error: give --url of a running server, or --spawn-server", file=sys.stderr)
        return 2
    protocols = list(dict.fromkeys(getattr(args, "protocol", None) or ["v1"]))
    if "v2" in protocols and args.client != "lean":
        print(f"error: --protocol v2 runs with the lean client only, not --client {args.client}", file=sys.stderr)
        return 2
    if args.url and args.client in ("lean", "ws"):
        require_plain_http(args.url)  # a UserError: one line, exit 2
    env: dict[str, str] = {}
    if args.models_dir:
        env["DTPRO_MODELS_DIR"] = str(Path(args.models_dir).resolve())
    for kv in args.server_setting:
        key, sep, value = kv.partition("=")
        if not sep:
            print(f"error: --server-setting wants KEY=VALUE, got {kv!r}", file=sys.stderr)
            return 2
        env["DTPRO_" + key.upper().replace("-", "_")] = value
    api_key = args.api_key or os.environ.get("DTPRO_API_KEY") or None
    runs: list[dict[str, Any]] = []
    try:
        with maybe_spawn(args.url, args.spawn_server, env) as (url, pid):
            headers = {"Authorization": f"Bearer {api_key}"} if api_key else {}
            listing = httpx.get(f"{url}/v1/models", headers=headers, timeout=args.timeout).json()
            name = args.model or listing["default_model"]
            info = next((m for m in listing["models"] if m["name"] == name), None)
            if info is None:
                print(f"error: no model {name!r} on {url}", file=sys.stderr)
                return 2
            env_id = info["env_id"]

            def env_factory() -> Any:
                return make_env(env_id)

            def label(protocol: str) -> str:
                # one protocol of /v1 keeps the plain label (older records); otherwise each protocol is its own line in the plot
                return args.label if protocols == ["v1"] else f"{args.label} {protocol}"

            # the protocols of one load point run back to back, so that each pair meets the same outside load
            if args.mode == "closed":
                for c in args.concurrency:
                    for proto in protocols:
                        r = run_sync(closed_loop(url, c, args.duration, args.warmup, env_factory, model=name, api_key=api_key,
                                                 seed=args.seed, timeout_s=args.timeout, client=args.client, server_pid=pid,
                                                 protocol=proto))
                        runs.append({"label": label(proto), **r.to_dict()})
                        print(format_run(runs[-1]), flush=True)
            else:
                trajs = record_trajectories(env_factory, 8, int(info["max_episode_steps"]), seed=args.seed)
                for rate in args.rate:
                    for proto in protocols:
                        r = run_sync(open_loop(url, rate, args.duration, args.warmup, trajs, slots=args.slots, model=name,
                                               api_key=api_key, timeout_s=args.timeout, client=args.client, server_pid=pid,
                                               protocol=proto))
                        runs.append({"label": label(proto), **r.to_dict()})
                        print(format_run(runs[-1]), flush=True)
    except (httpx.TransportError, RuntimeError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.json_out:
        out = Path(args.json_out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps({"command": " ".join(["dtpro", *sys.argv[1:]]), "runs": runs}, indent=2) + "\n")
        print(f"wrote {out}")
    if args.plot:
        print(f"wrote {plot_sweep(runs, args.plot, title=f'dtpro loadtest ({args.mode} loop, {args.label})')}")
    return 0 if all(r["error_count"] == 0 for r in runs) else 1
