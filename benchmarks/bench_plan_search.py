"""Speed of plan search (docs/design.md, "Plan search"): the fast exact search against the naive O(n·T²) oracle.

For each dataset variant it times, in the same process:

- ``naive``: :func:`training.method.plan_search.subgoal_indices_naive` episode by episode (Algorithm 1
  transcribed literally: a Python loop over t and over the n targets, numpy argmin over j);
- ``naive_vec_i``: a stronger reference that is still O(T²): loop over t, one numpy argmin over all
  (j, i) pairs at once (reported for context, so the speed-up is not only Python overhead);
- ``fast``: the dataset-level search that :func:`build_subgoal_dataset` runs (all episodes batched);
- ``fast_per_episode``: the public :func:`subgoal_indices` called once per episode;
- ``build``: the whole :func:`build_subgoal_dataset` (search + subgoal RTG/state gathers),

checks that every fast result equals the naive one on the episodes both ran, and prints the
ratios (reference time over the best fast time; the fast functions are timed in rounds before
and after the references, because the machine is shared and noisy; process CPU times, which a
busy machine disturbs less than wall time, are recorded too). A reference whose full run would take longer than ``--naive-budget`` seconds (120 by
default) is run on a seeded random subset of episodes and extrapolated linearly per episode; the
output and the JSON say so. Fast timings are the best of ``--repeats`` runs.

Without ``--dataset`` two synthetic datasets of ``--steps`` steps are generated in-process (seeded):
a Maze2d-like point wandering around a goal with dense rewards exp(-distance) (positive, so RTG
never increases), and the same with a penalty of -1 at 5% of the steps (so nearly every episode's
RTG goes up somewhere: the general, non-monotone search).

    .venv/bin/python benchmarks/bench_plan_search.py                  # -> benchmarks/results/plan_search.json
    .venv/bin/python benchmarks/bench_plan_search.py --dataset maze2d-umaze-dense.hdf5
    .venv/bin/python benchmarks/bench_plan_search.py --steps 100000   # quick
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
from record import finish, header, write  # benchmarks/record.py: a script's folder is on sys.path

from training.data.dataset import OfflineDataset
from training.method.exact_plan_search import episode_shapes, rtg_search
from training.method.plan_search import (
    build_subgoal_dataset,
    decay_factors,
    subgoal_indices,
    subgoal_indices_naive,
)

SHAPE_NAMES = ("non_increasing", "non_decreasing", "general")


# --------------------------------------------------------------------------- data
def synthetic_dataset(
    steps: int, episode_length: int, seed: int, penalty_prob: float
) -> OfflineDataset:
    """A point doing a smooth random walk near a goal; reward exp(-distance), minus a penalty of
    1 at a random ``penalty_prob`` fraction of the steps (like a collision cost).

    Episodes are ``episode_length`` steps (the last one shorter if ``steps`` is not a multiple).
    """
    rng = np.random.default_rng(seed)
    n_eps = -(-steps // episode_length)
    start = rng.uniform(-2.0, 2.0, size=(n_eps, 2))
    vel = rng.normal(0.0, 0.05, size=(n_eps, episode_length, 2))
    vel = np.cumsum(vel, axis=1) * 0.9 ** np.arange(episode_length)[None, :, None]  # damped
    pos = start[:, None, :] + np.cumsum(vel, axis=1)
    goal = np.array([1.0, 1.0])
    dist = np.linalg.norm(pos - goal, axis=-1)
    obs = np.concatenate([pos, vel], axis=-1).reshape(-1, 4)[:steps]
    penalty = (rng.random(dist.shape) < penalty_prob).astype(np.float64)
    rewards = (np.exp(-dist) - penalty).reshape(-1)[:steps]
    timeouts = np.zeros(steps, dtype=bool)
    timeouts[episode_length - 1 :: episode_length] = True
    timeouts[-1] = True
    return OfflineDataset(
        observations=obs,
        actions=np.diff(vel, axis=1, prepend=0.0).reshape(-1, 2)[:steps],
        rewards=rewards,
        terminals=np.zeros(steps, dtype=bool),
        timeouts=timeouts,
        source=f"<synthetic penalty_prob={penalty_prob} seed={seed}>",
    )


def load_dataset(path: str, max_episode_steps: int | None) -> OfflineDataset:
    from training.data.d4rl_io import read_d4rl_hdf5

    return read_d4rl_hdf5(path, max_episode_steps=max_episode_steps)


# --------------------------------------------------------------------------- references
def naive_vec_i(rtg: np.ndarray, n: int) -> np.ndarray:
    """O(T²) like the oracle, but one argmin over all (j, i) per t: a stronger baseline."""
    a = np.asarray(rtg, dtype=np.float64)
    lam = decay_factors(n)
    T = a.size
    out = np.full((T, n), T - 1, dtype=np.int64)
    for t in range(T - 1):
        future = a[t + 1 :]
        out[t] = t + 1 + np.argmin(np.abs(future[:, None] - lam[None, :] * a[t]), axis=0)
    return out


def time_reference(
    fn: Callable[[np.ndarray, int], np.ndarray],
    rtg: np.ndarray,
    starts: np.ndarray,
    ends: np.ndarray,
    n: int,
    budget_s: float,
    seed: int,
) -> dict:
    """Run ``fn`` per episode; on a subset (extrapolated per episode) if the full run > budget."""
    n_eps = starts.size
    order = np.random.default_rng(seed).permutation(n_eps)
    results: dict[int, np.ndarray] = {}
    t0, c0 = time.perf_counter(), time.process_time()
    # calibrate on a few random episodes (they count towards the run)
    for k in order[: min(n_eps, 5)].tolist():
        results[k] = fn(rtg[starts[k] : ends[k]], n) + starts[k]
    per_ep = (time.perf_counter() - t0) / len(results)
    extrapolated = per_ep * n_eps > budget_s
    limit = n_eps if not extrapolated else max(len(results), int(0.5 * budget_s / per_ep))
    for k in order[len(results) : limit].tolist():
        results[k] = fn(rtg[starts[k] : ends[k]], n) + starts[k]
    elapsed, cpu = time.perf_counter() - t0, time.process_time() - c0
    scale = n_eps / len(results) if extrapolated else 1.0
    return {
        "seconds": elapsed * scale,
        "cpu_seconds": cpu * scale,
        "measured_seconds": elapsed,
        "episodes_run": len(results),
        "extrapolated": bool(extrapolated),
        "results": results,
    }


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


class Timings:
    """Wall times of one function, collected in several rounds (before and after the slow
    references, so that a burst of load on the shared machine does not decide the result)."""

    def __init__(self, fn: Callable[[], np.ndarray]) -> None:
        self.fn, self.times, self.cpu_times, self.result = fn, [], [], None

    def run(self, repeats: int) -> None:
        for _ in range(repeats):
            t0, c0 = time.perf_counter(), time.process_time()
            self.result = self.fn()
            self.times.append(time.perf_counter() - t0)
            self.cpu_times.append(time.process_time() - c0)

    @property
    def best(self) -> float:
        return min(self.times)

    @property
    def median(self) -> float:
        return statistics.median(self.times)

    @property
    def best_cpu(self) -> float:
        return min(self.cpu_times)


# --------------------------------------------------------------------------- one variant
def bench_variant(name: str, ds: OfflineDataset, args: argparse.Namespace) -> dict:
    n = args.n_subgoals
    starts, ends = ds.episode_bounds()
    rtg = ds.returns_to_go()
    shapes = np.bincount(episode_shapes(rtg, starts, ends), minlength=3)
    print(
        f"\n== {name}: {ds.n_steps} steps, {starts.size} episodes, n={n}; episode RTG shapes: "
        + ", ".join(f"{s} {c}" for s, c in zip(SHAPE_NAMES, shapes.tolist())),
        flush=True,
    )

    def per_episode() -> np.ndarray:
        out = np.empty((rtg.size, n), dtype=np.int64)
        for s, e in zip(starts.tolist(), ends.tolist()):
            out[s:e] = subgoal_indices(rtg[s:e], n) + s
        return out

    fast = Timings(lambda: rtg_search(rtg, starts, ends, n))
    per_ep = Timings(per_episode)
    build = Timings(lambda: build_subgoal_dataset(ds, n).subgoal_index)
    first_half = (args.repeats + 1) // 2
    for timing in (fast, per_ep, build):
        timing.run(first_half)
    fast_out = fast.result
    assert np.array_equal(per_ep.result, fast_out) and np.array_equal(build.result, fast_out)

    refs = [("naive", subgoal_indices_naive)]
    if not args.skip_vec_baseline:
        refs.append(("naive_vec_i", naive_vec_i))
    measured = {}
    for ref_name, fn in refs:
        measured[ref_name] = time_reference(fn, rtg, starts, ends, n, args.naive_budget, args.seed)
    for timing in (fast, per_ep, build):
        timing.run(max(1, args.repeats - first_half))

    record: dict = {
        "name": name,
        "source": ds.source,
        "steps": ds.n_steps,
        "episodes": int(starts.size),
        "episode_length_mean": float((ends - starts).mean()),
        "n_subgoals": n,
        "episode_rtg_shapes": dict(zip(SHAPE_NAMES, shapes.tolist())),
        "fast_s": fast.best,
        "fast_median_s": fast.median,
        "fast_all_s": fast.times,
        "fast_cpu_s": fast.best_cpu,
        "fast_per_episode_s": per_ep.best,
        "fast_per_episode_median_s": per_ep.median,
        "build_subgoal_dataset_s": build.best,
        "fast_steps_per_s": ds.n_steps / fast.best,
    }
    print(
        f"fast (batched, as build_subgoal_dataset): {fast.best:8.3f} s  (median {fast.median:.3f})"
    )
    print(
        f"fast (subgoal_indices per episode):       {per_ep.best:8.3f} s  (median {per_ep.median:.3f})"
    )
    print(
        f"build_subgoal_dataset (incl. gathers):    {build.best:8.3f} s  (median {build.median:.3f})"
    )

    all_agree = True
    for ref_name, ref in measured.items():
        mismatched = [
            k
            for k, v in ref["results"].items()
            if not np.array_equal(v, fast_out[starts[k] : ends[k]])
        ]
        agree = not mismatched
        all_agree &= agree
        note = (
            f" (EXTRAPOLATED linearly per episode from {ref['episodes_run']} of {starts.size}"
            f" episodes, {ref['measured_seconds']:.1f} s measured)"
            if ref["extrapolated"]
            else ""
        )
        print(
            f"{ref_name + ':':42s}{ref['seconds']:8.3f} s{note}\n"
            f"  -> ratio {ref_name}/fast = {ref['seconds'] / fast.best:.1f}x "
            f"(on medians {ref['seconds'] / fast.median:.1f}x), "
            f"{ref_name}/fast_per_episode = {ref['seconds'] / per_ep.best:.1f}x, "
            f"on CPU time {ref['cpu_seconds'] / fast.best_cpu:.1f}x; "
            f"agree on {ref['episodes_run']} episodes: {agree}"
            + (f" (MISMATCH in episodes {mismatched[:10]})" if mismatched else "")
        )
        record[f"{ref_name}_s"] = ref["seconds"]
        record[f"{ref_name}_cpu_s"] = ref["cpu_seconds"]
        record[f"ratio_{ref_name}_over_fast_cpu"] = ref["cpu_seconds"] / fast.best_cpu
        record[f"{ref_name}_measured_s"] = ref["measured_seconds"]
        record[f"{ref_name}_episodes_run"] = ref["episodes_run"]
        record[f"{ref_name}_extrapolated"] = ref["extrapolated"]
        record[f"{ref_name}_agree"] = agree
        record[f"ratio_{ref_name}_over_fast"] = ref["seconds"] / fast.best
        record[f"ratio_{ref_name}_over_fast_median"] = ref["seconds"] / fast.median
        record[f"ratio_{ref_name}_over_fast_per_episode"] = ref["seconds"] / per_ep.best
    record["agree"] = all_agree
    return record


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    parser.add_argument("--dataset", help="a D4RL-layout HDF5 file (default: synthetic datasets)")
    parser.add_argument(
        "--max-episode-steps", type=int, default=None, help="for HDF5 files without timeouts"
    )
    parser.add_argument("--steps", type=int, default=1_000_000, help="synthetic dataset size")
    parser.add_argument("--episode-length", type=int, default=300, help="synthetic episode length")
    parser.add_argument("--n-subgoals", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--repeats",
        type=int,
        default=3,
        help="fast timings: best of this many (half before, half after the references)",
    )
    parser.add_argument(
        "--naive-budget", type=float, default=120.0, help="seconds before extrapolating"
    )
    parser.add_argument(
        "--skip-vec-baseline", action="store_true", help="skip the naive_vec_i reference"
    )
    parser.add_argument("--out", default="benchmarks/results/plan_search.json")
    args = parser.parse_args(argv)

    head = header("plan_search")  # at the start: its load average is the one the runs start under
    if args.dataset:
        variants = [(Path(args.dataset).name, load_dataset(args.dataset, args.max_episode_steps))]
    else:
        variants = [
            (
                "synthetic-dense-positive",
                synthetic_dataset(args.steps, args.episode_length, args.seed, 0.0),
            ),
            (
                "synthetic-non-monotone",
                synthetic_dataset(args.steps, args.episode_length, args.seed, 0.05),
            ),
        ]
    records = [bench_variant(name, ds, args) for name, ds in variants]

    result = {
        **head,
        "machine": {
            **head["machine"],
            "cpu_count": os.cpu_count(),
            "affinity_cpus": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
            "cpu_model": cpu_model(),
            "load_average_at_start": head["machine"]["load_average_start"],
            "numpy": np.__version__,
        },
        "config": {k: v for k, v in vars(args).items() if k != "out"},
        "target": "fast >= 100x naive on 1M steps",
        "variants": records,
    }
    write(args.out, finish(result))
    return 0 if all(r["agree"] for r in records) else 1


if __name__ == "__main__":
    raise SystemExit(main())
