"""Load generator for the policy server (``dtpro loadtest``): closed loop and open loop over real HTTP.

**Closed loop** (:func:`closed_loop`): N concurrent episodes, each a real gymnasium env stepping
through the API exactly as a simulation client does: send S_t (and r_{t-1}), wait for a_t, step the
env, repeat; an episode that ends is DELETEd and a new one started. The load is what N clients
produce, so it measures the throughput and latency N simulations actually get.

**Open loop** (:func:`open_loop`): a constant arrival rate of step requests, each with an *intended
send time* fixed in advance by the schedule (``t0 + i / rate``). Latency is measured from that
intended time, not from when the request actually left, so a slow server cannot hide its queueing
by slowing the generator down (no coordinated omission). Requests go round-robin over P episodes;
an episode's next step can only be sent after its previous one is answered (the API is sequential
per episode), and if the server is that slow the wait counts in the latency too.

Both exclude a warm-up, report p50/p90/p99/p99.9/max, achieved (vs offered) rate, every error by
kind, the connection resets that were retried (steps are idempotent: same index and body, same
action) and the generator's own CPU time (``os.times()``), so a reader can tell the client was not
the bottleneck. With ``server_pid`` the server process's CPU (``/proc/<pid>/stat``) is reported too.

The HTTP client here is a lean HTTP/1.1 keep-alive client on asyncio protocols (one connection per
episode, as one simulation process per episode would have): a general client such as httpx costs
several times more CPU per request, which on a 2-core machine would be taken from the server it is
measuring. ``client="httpx"`` runs the same loop through :class:`serving.client.AsyncDTProClient`
to show that cost.

``protocol="v2"`` (``dtpro loadtest --protocol v2``, or ``v1,v2`` for both, point by point) sends
the steps over the Open Inference Protocol instead, as tritonclient lays them out by default
(binary tensors), on the same lean client.

Modules: :mod:`~clients.loadtest.lean_http` (the HTTP/1.1 client), :mod:`~clients.loadtest.api`
(create/step/end over lean HTTP, httpx or a WebSocket, /v1 or /v2), :mod:`~clients.loadtest.v2_wire`
(one step as a v2 request and its answer), :mod:`~clients.loadtest.loops` (closed and
open loop), :mod:`~clients.loadtest.stats` (percentiles, CPU, the run record),
:mod:`~clients.loadtest.plot`, :mod:`~clients.loadtest.spawn` (a server in a subprocess) and
:mod:`~clients.loadtest.cli` (``dtpro loadtest``). The names below are the public API, importable
from here.
"""

from clients.loadtest.api import ApiCallError, ClientKind, EpisodeApi, Protocol, episode_apis
from clients.loadtest.cli import run_cli
from clients.loadtest.lean_http import (
    ClientCounters,
    ConnectionLost,
    LeanHttp,
    PlainHttpOnly,
    Response,
    require_plain_http,
)
from clients.loadtest.loops import (
    closed_loop,
    intended_send_times,
    open_loop,
    record_trajectories,
    run_sync,
    slot_schedule,
)
from clients.loadtest.plot import plot_sweep
from clients.loadtest.spawn import SpawnedServer, free_port, maybe_spawn
from clients.loadtest.stats import (
    PERCENTILES,
    CpuWindow,
    RunResult,
    format_run,
    latency_summary,
    own_cpu_s,
    proc_cpu_s,
)

__all__ = [
    "PERCENTILES", "ApiCallError", "ClientCounters", "ClientKind", "ConnectionLost", "CpuWindow", "EpisodeApi", "LeanHttp",
    "PlainHttpOnly", "Protocol", "Response", "RunResult", "SpawnedServer", "closed_loop", "episode_apis", "format_run", "free_port",
    "intended_send_times", "latency_summary", "maybe_spawn", "open_loop", "own_cpu_s", "plot_sweep", "proc_cpu_s",
    "record_trajectories", "require_plain_http", "run_cli", "run_sync", "slot_schedule",
]
