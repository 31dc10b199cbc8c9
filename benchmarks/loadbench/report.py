"""What ``benchmarks/bench_loadtest.py`` reports from its runs: the targets met or missed, and the closed-loop table."""

from __future__ import annotations

from typing import Any


def peer_targets(runs: list[dict], ours: str, peers: list[str], concurrency: int = 64) -> dict[str, Any]:
    """The peer target, measured: ours ≥ 2× the best peer's steps/s at ``concurrency`` episodes."""
    def rate(label: str) -> float | None:
        r = next((r for r in runs if r["label"] == label and r["mode"] == "closed" and r["concurrency"] == concurrency), None)
        return r["achieved_rate"] if r else None

    o = rate(ours)
    got = {p: rate(p) for p in peers if rate(p) is not None}
    if o is None or not got:
        return {}
    best = max(got, key=lambda p: got[p] or 0.0)
    ratio = o / max(got[best] or 0.0, 1e-9)
    return {f"{concurrency} episodes >= 2x the best peer": {"value": ratio, "ours": o, "best_peer": best, "best_peer_steps_per_s": got[best],
                                                          "met": ratio >= 2}}


def closed_table(runs: list[dict]) -> str:
    """The closed-loop runs as a Markdown table: one row per server, per concurrency steps/s, p50/p99, server CPU per step."""
    closed = [r for r in runs if r["mode"] == "closed"]
    conc = sorted({r["concurrency"] for r in closed})
    head = "| server | " + " | ".join(f"{c} ep: steps/s, p50 / p99 ms, server CPU µs/step" for c in conc) + " |"
    lines = [head, "|---|" + "---|" * len(conc)]
    for lab in dict.fromkeys(r["label"] for r in closed):
        cells = []
        for c in conc:
            r = next((r for r in closed if r["label"] == lab and r["concurrency"] == c), None)
            if r is None:
                cells.append("—")
                continue
            lat, cpu = r["latency"], r["cpu"].get("server_cpu_us_per_step", float("nan"))
            err = f", {r['error_count']} errors" if r["error_count"] else ""
            cells.append(f"{r['achieved_rate']:.0f}, {lat['p50_ms']:.1f} / {lat['p99_ms']:.1f}, {cpu:.0f}{err}")
        lines.append(f"| {lab} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def evaluate_targets(runs: list[dict], floor: dict[int, float], ours: str, naive: str) -> dict[str, Any]:
    """The serving targets, measured on ``ours``: latency at 1 and 64 episodes, throughput, errors, vs naive and the model floor."""
    def get(label: str, c: int) -> dict | None:
        return next((r for r in runs if r["label"] == label and r["mode"] == "closed" and r["concurrency"] == c), None)

    o1, o64, n64 = get(ours, 1), get(ours, 64), get(naive, 64)
    t: dict[str, Any] = {}
    if o1:
        t["1 episode p99 <= 5 ms"] = {"value_ms": o1["latency"]["p99_ms"], "met": o1["latency"]["p99_ms"] <= 5.0}
    if o64:
        t["64 episodes >= 1000 steps/s"] = {"value": o64["achieved_rate"], "met": o64["achieved_rate"] >= 1000}
        t["64 episodes p99 <= 100 ms"] = {"value_ms": o64["latency"]["p99_ms"], "met": o64["latency"]["p99_ms"] <= 100}
        t["64 episodes 0 errors"] = {"value": o64["error_count"], "met": o64["error_count"] == 0}
        if n64:
            ratio = o64["achieved_rate"] / max(n64["achieved_rate"], 1e-9)
            t["64 episodes >= 3x naive"] = {"value": ratio, "met": ratio >= 3}
        if 64 in floor:
            share = o64["achieved_rate"] / floor[64]
            t["64 episodes >= 80% of model floor"] = {"value": share, "floor_steps_per_s": floor[64], "met": share >= 0.8}
    return t
