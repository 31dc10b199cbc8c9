"""The load-test figure: latency and throughput against load, closed and open loop."""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any


# ------------------------------------------------------------------------------------------ plot
def plot_sweep(records: Sequence[dict[str, Any]], out: str | Path, title: str = "dtpro load test",
               floor: dict[int, float] | None = None) -> Path:
    """Closed-loop latency (p50 solid, p99 dashed) and throughput against concurrency; open-loop latency
    and achieved rate against the offered rate: one row of two panels per mode that was run (a
    closed-loop-only run draws one row, not two empty open-loop panels).

    ``records`` are :meth:`RunResult.to_dict` outputs with an extra ``"label"`` (the server variant);
    ``floor`` maps concurrency to the model-only steps/s, drawn as a reference line.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    closed = [r for r in records if r["mode"] == "closed"]
    opened = [r for r in records if r["mode"] == "open"]
    if not closed and not opened:
        raise ValueError("plot_sweep: no runs to plot")
    rows = int(bool(closed)) + int(bool(opened))
    # a third closed-loop panel, server CPU per step, where the runs measured the server's CPU
    with_cpu = any(math.isfinite(r.get("cpu", {}).get("server_cpu_us_per_step", math.nan)) for r in closed)
    cols = 3 if with_cpu else 2
    fig, axes = plt.subplots(rows, cols, figsize=(6.75 * cols, 5.0 * rows + 0.4), constrained_layout=True, squeeze=False)
    panel = iter(axes)
    if closed:
        row = next(panel)
        _closed_panels(row[0], row[1], closed, labels_of(records), floor)
        if with_cpu:
            _cpu_panel(row[2], closed, labels_of(records))
    if opened:
        row = next(panel)
        _open_panels(row[0], row[1], opened, labels_of(records))
        for ax in row[2:]:
            ax.set_visible(False)
    fig.suptitle(title)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out


def labels_of(records: Sequence[dict[str, Any]]) -> dict[str, str]:
    """``{label: colour}`` in first-seen order, the same colour for a server in every panel."""
    return {lab: f"C{i}" for i, lab in enumerate(dict.fromkeys(r["label"] for r in records))}


def _closed_panels(ax_lat: Any, ax_thr: Any, closed: list[dict[str, Any]], colors: dict[str, str], floor: dict[int, float] | None) -> None:
    from matplotlib.ticker import FixedLocator, NullLocator, ScalarFormatter

    labels = list(colors)
    conc = sorted({r["concurrency"] for r in closed})
    for lab in labels:
        rs = sorted((r for r in closed if r["label"] == lab), key=lambda r: r["concurrency"])
        if not rs:
            continue
        x = [r["concurrency"] for r in rs]
        ax_lat.plot(x, [r["latency"].get("p50_ms", math.nan) for r in rs], "-", marker="o", color=colors[lab], label=f"{lab}: p50")
        ax_lat.plot(x, [r["latency"].get("p99_ms", math.nan) for r in rs], "--", marker="o", color=colors[lab], label=f"{lab}: p99")
        ax_thr.plot(x, [r["achieved_rate"] for r in rs], "-", marker="o", color=colors[lab], label=lab)
        for r in rs:
            ax_thr.annotate(f"{r['achieved_rate']:.0f}", (r["concurrency"], r["achieved_rate"]), textcoords="offset points",
                            xytext=(4, 4), fontsize=8, color=colors[lab])
            if r["error_count"]:
                ax_thr.annotate(f"{r['error_count']} errors", (r["concurrency"], r["achieved_rate"]), textcoords="offset points",
                                xytext=(4, -12), fontsize=8, color="red")
    if floor:
        xs = [c for c in sorted(floor) if not conc or c in conc]
        ax_thr.plot(xs, [floor[c] for c in xs], ":", marker="s", color="black", label="model-only floor (onnxruntime, no HTTP, best of 1 or 2 call streams)")
    for ax in (ax_lat, ax_thr):
        ax.set_xscale("log", base=2)
        if conc:
            ax.xaxis.set_major_locator(FixedLocator(conc))
            ax.xaxis.set_minor_locator(NullLocator())
            ax.xaxis.set_major_formatter(ScalarFormatter())
        ax.set_xlabel("concurrent episodes (closed loop: real envs stepping through HTTP)")
        ax.grid(True, which="both", alpha=0.3)
    ax_lat.set_yscale("log")
    ax_lat.set_ylabel("step latency, ms (log scale)")
    ax_lat.set_title("Closed loop: step latency (solid p50, dashed p99)")
    ax_lat.legend(fontsize=8)
    ax_thr.set_ylim(bottom=0)
    ax_thr.set_ylabel("successful steps/s")
    ax_thr.set_title("Closed loop: throughput")
    ax_thr.legend(fontsize=8, loc="best", framealpha=0.9)


def _cpu_panel(ax: Any, closed: list[dict[str, Any]], colors: dict[str, str]) -> None:
    """Server CPU per answered step (the server's whole process tree) against concurrency."""
    from matplotlib.ticker import FixedLocator, NullLocator, ScalarFormatter

    conc = sorted({r["concurrency"] for r in closed})
    for lab, color in colors.items():
        rs = sorted((r for r in closed if r["label"] == lab), key=lambda r: r["concurrency"])
        ys = [r.get("cpu", {}).get("server_cpu_us_per_step", math.nan) for r in rs]
        if rs and any(math.isfinite(y) for y in ys):
            ax.plot([r["concurrency"] for r in rs], ys, "-", marker="o", color=color, label=lab)
    ax.set_xscale("log", base=2)
    ax.xaxis.set_major_locator(FixedLocator(conc))
    ax.xaxis.set_minor_locator(NullLocator())
    ax.xaxis.set_major_formatter(ScalarFormatter())
    ax.set_yscale("log")
    ax.set_xlabel("concurrent episodes")
    ax.set_ylabel("server CPU per step, µs (all its processes; log scale)")
    ax.set_title("Closed loop: server CPU per answered step")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)


def _open_panels(ax_olat: Any, ax_orate: Any, opened: list[dict[str, Any]], colors: dict[str, str]) -> None:
    labels = list(colors)
    top = 1.0
    for lab in labels:
        rs = sorted((r for r in opened if r["label"] == lab), key=lambda r: r["offered_rate"])
        if not rs:
            continue
        x = [r["offered_rate"] for r in rs]
        top = max(top, *x)
        ax_olat.plot(x, [r["latency"].get("p50_ms", math.nan) for r in rs], "-", marker="o", color=colors[lab], label=f"{lab}: p50")
        ax_olat.plot(x, [r["latency"].get("p99_ms", math.nan) for r in rs], "--", marker="o", color=colors[lab], label=f"{lab}: p99")
        ax_orate.plot(x, [r["achieved_rate"] for r in rs], "-", marker="o", color=colors[lab], label=lab)
        for r in rs:
            n = r["steps_ok"] + r["error_count"]
            if r["error_count"]:
                kinds = ", ".join(f"{v} × {k}" for k, v in r["errors"].items())
                ax_orate.annotate(f"{100 * r['error_count'] / max(n, 1):.0f}% not answered 200 ({kinds})", (r["offered_rate"], r["achieved_rate"]),
                                  textcoords="offset points", xytext=(-270, 8), fontsize=7, color="red")
    ax_orate.plot([0, top], [0, top], ":", color="grey", label="achieved = offered")
    ax_olat.set_yscale("log")
    ax_olat.set_ylabel("latency from the intended send time, ms (log scale)")
    ax_olat.set_title("Open loop: latency vs offered rate (solid p50, dashed p99)")
    ax_orate.set_ylabel("successful steps/s")
    ax_orate.set_title("Open loop: achieved vs offered rate")
    for ax in (ax_olat, ax_orate):
        ax.set_xlabel("offered step requests/s (constant arrival rate)")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
