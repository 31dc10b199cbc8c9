"""The exact vectorised plan search behind :func:`training.method.plan_search.subgoal_indices`.

How the fast search works. Episodes are classified by the shape of their RTG and searched in
batches (chunks of consecutive episodes of one shape, each episode followed by a "gap" slot that
keeps every lookup inside its own episode), all n·T queries of a chunk at once with numpy:

* Non-increasing RTG (non-negative rewards, the common case; ``_search_non_increasing``): the
  values below a target x form a tail of the episode, so one ``np.searchsorted`` per episode gives
  p = the first step with R̂_p < x. The closest future value below x is at q = max(p, t + 1); the
  closest from above is R̂_{q-1} when q − 1 > t, taken at the start of its run of equal values
  (zero rewards make plateaus), clipped to t + 1. It comes first in time, so it wins distance ties.
* Non-decreasing RTG (non-positive rewards) is the same search on −R̂, which yields bit-identical
  distances and targets, hence the same indices.
* Anything else (``_search_general``): sort the episode's values stably, so equal values keep time
  order. The closest future value from above is the smallest value ≥ x that occurs after t; from
  below, the largest value < x that occurs after t. "The first position at or after P in sorted
  order whose time is > t" is usually P itself or a few positions on, else found by binary
  lifting over a sparse table of running maxima of the times (O(log T)). Because equal values sit
  in time order, that position is also the earliest future occurrence of its value; the below
  side uses the order (value descending, time ascending) for the same reason. The smaller
  distance wins, the earlier step on an exact tie.

Why two candidates suffice: rounding is monotone, so the float64 ``abs(v - x)`` is non-decreasing
in v above x and non-increasing below it. The one way the result could still differ from the
oracle is a rounding collision: two DIFFERENT values at the same float64 distance from x (e.g.
``1e-20 - (-1)`` and ``2e-20 - (-1)`` both round to 1.0), where the oracle picks the earlier of the
two and the exact-nearest logic might not. An episode whose distinct values are all further apart
than 2^-49·max|R̂| cannot have one (``_collision_possible``); in the others every query is checked
against the next distinct value beyond its candidates and the few colliding queries are answered by
the naive scan. So the result equals the oracle in every case, float ties included.

Cost: O(n·T·log T) per episode in the worst case (plus O(T) per colliding query). In practice,
with n = 10 on one core: about 0.3 s of CPU per million steps of non-increasing RTG and 0.5 s for
non-monotone RTG, against about 25-30 s for the naive search (benchmarks/bench_plan_search.py).
Many very short episodes cost more (per-episode numpy calls: ~1.5 s per million steps of episodes
of 1-19 steps). Memory: O(n·T) per chunk plus O(T·log T) for the tables of a general episode.
"""

from __future__ import annotations

import numpy as np

# About this many (step, subgoal) queries are resolved per vectorised pass: big enough to amortise
# numpy's per-call overhead, small enough that the temporaries (~10 arrays of this length) stay in cache.
_CHUNK_QUERIES = 1 << 16


# --------------------------------------------------------------------------- validation helpers
def check_n_subgoals(n_subgoals: object) -> int:
    return positive_int(n_subgoals, "n_subgoals")


def check_rtg(rtg: np.ndarray, name: str = "rtg") -> np.ndarray:
    """Return ``rtg`` as a 1-D float64 array, raising ValueError for anything unusable."""
    arr = np.asarray(rtg)
    if arr.ndim != 1:
        raise ValueError(f"{name} must be a 1-D array of returns-to-go, got shape {arr.shape}")
    if arr.size == 0:
        raise ValueError(f"{name} is empty: an episode has at least one step")
    if arr.dtype.kind not in "biuf":
        raise ValueError(f"{name} must be real numbers, got dtype {arr.dtype}")
    arr = arr.astype(np.float64, copy=False)  # float32 -> float64 is exact
    bad = ~np.isfinite(arr)
    if bad.any():
        raise ValueError(
            f"{name} contains {int(bad.sum())} NaN/inf values (first at index {int(np.argmax(bad))})"
        )
    return arr


def positive_int(value: object, name: str) -> int:
    """``value`` as an int >= 1 (Python or numpy integer, not bool), else ValueError naming it."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
    if value < 1:
        raise ValueError(f"{name} must be an integer >= 1, got {value}")
    return int(value)


def check_episode_length(length: object) -> int:
    return positive_int(length, "episode length")


def decay_factors(n_subgoals: int) -> np.ndarray:
    """λ_i = (n − i)/n for i = 1..n as float64, shape (n,). λ_n = 0: the last subgoal targets R̂ = 0."""
    n = check_n_subgoals(n_subgoals)
    return (n - np.arange(1, n + 1, dtype=np.float64)) / n


# Episode shapes, each with its own search (see the module docstring).
_NON_INCREASING, _NON_DECREASING, _GENERAL = 0, 1, 2


def episode_shapes(values: np.ndarray, starts: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """Per episode: _NON_INCREASING, _NON_DECREASING (checked second) or _GENERAL."""
    inside = np.ones(max(values.size - 1, 0), dtype=bool)
    inside[ends[:-1] - 1] = False  # the step across a boundary belongs to no episode
    # compare, don't subtract: huge values would overflow
    ups = np.concatenate([[0], np.cumsum(inside & (values[1:] > values[:-1]))])
    downs = np.concatenate([[0], np.cumsum(inside & (values[1:] < values[:-1]))])
    # episode [s, e) owns the differences s .. e-2
    n_up = ups[ends - 1] - ups[starts]
    n_down = downs[ends - 1] - downs[starts]
    return np.where(n_up == 0, _NON_INCREASING, np.where(n_down == 0, _NON_DECREASING, _GENERAL))


def rtg_search(values: np.ndarray, starts: np.ndarray, ends: np.ndarray, n: int) -> np.ndarray:
    """Plan search over the episodes ``[starts[k], ends[k])`` of a flat float64 array.

    Returns GLOBAL indices (N, n) into ``values``. Episodes of one shape are grouped into chunks of
    about ``_CHUNK_QUERIES / n`` steps; a chunk lays its episodes out with one gap slot after each
    (see the chunk searches), which keeps every lookup inside the right episode.
    """
    lam = decay_factors(n)
    out = np.empty((values.size, n), dtype=np.int64)
    if values.size == 0:
        return out
    shapes = episode_shapes(values, starts, ends)
    per_chunk = max(1, _CHUNK_QUERIES // n)
    # Distances between values near ±1.8e308 overflow to inf, exactly as in the oracle; the
    # collision check then hands those queries to the naive scan, so the warning is just noise.
    with np.errstate(over="ignore"):
        for shape in (_NON_INCREASING, _NON_DECREASING, _GENERAL):
            _search_shape(values, starts, ends, shapes, shape, per_chunk, lam, out)
    return out


def _search_shape(
    values: np.ndarray,
    starts: np.ndarray,
    ends: np.ndarray,
    shapes: np.ndarray,
    shape: int,
    per_chunk: int,
    lam: np.ndarray,
    out: np.ndarray,
) -> None:
    """Search all episodes of one shape, in chunks of at most ``per_chunk`` steps (or one episode)."""
    episodes = np.flatnonzero(shapes == shape)
    lengths = (ends - starts)[episodes].tolist()
    k = 0
    while k < episodes.size:
        k_end, steps = k + 1, lengths[k]
        while k_end < episodes.size and steps + lengths[k_end] <= per_chunk:
            steps += lengths[k_end]
            k_end += 1
        chunk = episodes[k:k_end]
        _run_chunk(values, starts[chunk], ends[chunk], shape, lam, out)
        k = k_end


def _run_chunk(
    values: np.ndarray,
    starts: np.ndarray,
    ends: np.ndarray,
    shape: int,
    lam: np.ndarray,
    out: np.ndarray,
) -> None:
    """Copy some episodes into a gap-padded buffer, search it, write global indices into ``out``."""
    length = ends - starts
    first = np.concatenate([[0], np.cumsum(length + 1)[:-1]])  # padded start of each episode
    gap = first + length
    size = int(gap[-1]) + 1
    buf = np.zeros(size)
    for s, e, lo in zip(starts.tolist(), ends.tolist(), first.tolist()):
        buf[lo : lo + e - s] = values[s:e]
    if shape == _NON_DECREASING:
        # Mirror: -R̂ is non-increasing, and -(λ·R̂_t) and |(-R̂_j) - (-x)| are exactly the negated /
        # identical floats, so the chosen indices (ties included) are the same.
        buf = -buf
        buf[gap] = 0.0
    search = _search_general if shape == _GENERAL else _search_non_increasing
    res = search(buf, first, length, lam)  # (n, size) in padded positions
    res[:, gap - 1] = gap - 1  # the last step of an episode is its own subgoal
    by_row = res.T
    # Per-episode strided copies beat one fancy-indexed gather of the whole chunk by ~4x.
    for s, e, lo in zip(starts.tolist(), ends.tolist(), first.tolist()):
        np.add(by_row[lo : lo + e - s], s - lo, out=out[s:e])


def _collision_possible(values: np.ndarray, first: np.ndarray, length: np.ndarray) -> np.ndarray:
    """Per episode: could two DIFFERENT values be at the same float64 distance from some target?

    ``values`` is each episode's values in ascending or descending order, with a gap slot (+inf or
    -inf placeholder ignored) after each. If fl(v1 - x) == fl(v2 - x) for v1 != v2 on the same side
    of x, then |v1 - v2| <= 2^-53 (|v1 - x| + |v2 - x|) + 2^-1074 <= 2^-51 M + 2^-1074 where
    M = max |value| (|x| <= M since 0 <= λ < 1). So if the smallest gap between distinct values
    is well above that (factor 4 margin, which also covers the rounding of the gaps themselves),
    no collision exists and the per-query check can be skipped. Huge values (overflowing
    distances) are always checked.
    """
    gaps = np.abs(np.diff(values))
    inner = np.ones(values.size - 1, dtype=bool)
    inner[np.maximum(first + length - 1, 0)] = False  # last value -> gap slot
    inner[(first + length)[: first.size - 1]] = False  # gap slot -> next episode
    gaps = np.where(inner & (gaps > 0), gaps, np.inf)
    smallest = np.minimum.reduceat(np.append(gaps, np.inf), first)
    magnitude = np.maximum.reduceat(np.abs(np.where(np.isfinite(values), values, 0.0)), first)
    return (magnitude >= 2.0**1020) | (smallest <= magnitude * 2.0**-49 + 2.0**-1070)


def _naive_one(a: np.ndarray, t: int, end: int, x: float) -> int:
    """The oracle's answer for one query (used for the rare rounding collisions)."""
    return t + 1 + int(np.argmin(np.abs(a[t + 1 : end] - x)))


def _with_gaps(a: np.ndarray, gap: np.ndarray, fill: float) -> np.ndarray:
    """``a`` plus one trailing slot, with ``fill`` at the gap slots and the trailing slot."""
    out = np.append(a, fill)
    out[gap] = fill
    return out


def _search_non_increasing(
    a: np.ndarray, first: np.ndarray, length: np.ndarray, lam: np.ndarray
) -> np.ndarray:
    """Answers (n, size) for gap-padded episodes whose values never increase.

    For a target x the values < x form a tail of the episode: p = first index with R̂_p < x. The
    closest future value below x is at q = max(p, t+1) (the largest one, and the earliest of its
    run); the closest from above is R̂_{q-1} when q-1 > t, whose EARLIEST future occurrence is the
    start of its run of equal values (clipped to t+1). The above candidate comes first in time, so
    it wins distance ties. Only a rounding collision with an earlier, larger value can change that.
    """
    size, n = a.size, lam.size
    gap = first + length
    n_below = np.zeros((n, size), dtype=np.int64)
    for lo, hi in zip(first.tolist(), gap.tolist()):
        seg = a[lo:hi]
        # Rows of keys λ_i·R̂_t in time order are descending, the order numpy's searchsorted
        # handles fastest (it narrows its upper bound from the previous key).
        ascending = seg[::-1].copy()
        n_below[:-1, lo:hi] = np.searchsorted(ascending, lam[:-1, None] * seg)
        n_below[-1, lo:hi] = np.searchsorted(ascending, 0.0)  # λ_n = 0: every target is ±0
    # Distances are taken with their known sign (R̂_{q-1} >= x > R̂_q), which equals the oracle's
    # abs() exactly; a gap slot reads -inf, so "no value below x" gives the distance +inf.
    a_gap = _with_gaps(a, gap, -np.inf)
    pos = np.arange(size + 1, dtype=np.int64)
    plateaus = bool(np.any(a[1:] == a[:-1]))  # gap slots hold 0.0 here: at worst a wasted lookup
    if plateaus:
        new_run = np.ones(size + 1, dtype=bool)
        new_run[1:] = a_gap[1:] != a_gap[:-1]
        run_start = np.maximum.accumulate(np.where(new_run, pos, 0))
    gap_of = np.repeat(gap, length + 1)
    check = _collision_possible(a_gap[:size], first, length)
    check_pos = np.repeat(check, length + 1) if check.any() else None

    res = np.empty((n, size), dtype=np.int64)
    cols = max(1, _CHUNK_QUERIES // n)
    for c0 in range(0, size, cols):
        c1 = min(size, c0 + cols)
        t1 = pos[c0 + 1 : c1 + 1]  # t + 1
        x = lam[:, None] * a[None, c0:c1]  # the very products searchsorted saw
        p = gap_of[c0:c1] - n_below[:, c0:c1]
        q = np.maximum(p, t1)
        above = q - 1
        d_above = a_gap[above] - x
        d_below = x - a_gap[q]
        take = d_above <= d_below
        take &= p > t1  # an above candidate exists only if q - 1 > t
        if plateaus:
            j_above = run_start[above]
            np.maximum(j_above, t1, out=j_above)
        else:
            j_above = above
        j = q - (q - j_above) * take
        if check_pos is not None:
            before = j_above - 1
            clash = take & (before >= t1) & (a_gap[before] - x <= d_above)
            clash &= check_pos[None, c0:c1]
            for i, c in zip(*np.nonzero(clash)):
                t = c0 + int(c)
                j[i, c] = _naive_one(a, t, int(gap_of[t]), float(x[i, c]))
        res[:, c0:c1] = j
    return res


def _lifting_tables(order: np.ndarray, levels: int, sentinel: int) -> np.ndarray:
    """tables[k, p] = max(order[p : p + 2**k]), padded with ``sentinel`` (> every query's t).

    One (levels + 1, len + pad) array: O(T log T), the biggest structure of a long episode, so
    int32 for chunks of a million positions or more (int64 below: lookups need no cast).
    """
    dtype = np.int64 if sentinel < (1 << 20) else np.int32
    width = order.size + (1 << levels) + 1
    tables = np.full((levels + 1, width), sentinel, dtype=dtype)
    tables[0, : order.size] = order
    for k in range(1, levels + 1):
        half = 1 << (k - 1)
        np.maximum(tables[k - 1, :-half], tables[k - 1, half:], out=tables[k, :-half])
    return tables


def _first_after(
    tables: np.ndarray, pos: np.ndarray, t: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """For queries (n, cols) starting at sorted positions ``pos`` with times ``t`` (cols,): the first
    position >= pos whose time index tables[0][.] is > t, and that time index.

    Most queries are answered by their start; of the rest, most by one of the next few positions
    (probed one at a time); the remainder uses binary lifting: skip 2**k positions while all of
    them are at or before t, for k from high to low. A gap slot, whose time is larger than every t
    of its episode, bounds every search.
    """
    j = tables[0][pos]
    todo = np.flatnonzero(j <= t)
    if todo.size == 0:
        return pos, j
    flat_pos, flat_j = pos.reshape(-1), j.reshape(-1)
    p, tt = flat_pos[todo], t[todo % t.size]
    for _ in range(3):
        p += tables[0][p] <= tt  # one step further while still at or before t
    far = np.flatnonzero(tables[0][p] <= tt)
    if far.size:
        q, q_t = p[far], tt[far]
        for k in range(tables.shape[0] - 1, -1, -1):
            q += (tables[k][q] <= q_t).astype(np.int64) << k
        p[far] = q
    flat_pos[todo] = p
    flat_j[todo] = tables[0][p]
    return pos, j


def _search_general(
    a: np.ndarray, first: np.ndarray, length: np.ndarray, lam: np.ndarray
) -> np.ndarray:
    """Answers (n, size) for gap-padded episodes of any shape.

    Queries are laid out by sorted position p (time t = asc[p], target x = λ_i·R̂_t). The closest
    future value from above is the first position at or after "first value >= x" in the order
    (value ascending, time ascending) whose time is > t; from below, the same in the order
    (value descending, time ascending) from "first value < x". Both are the earliest future
    occurrences of their values. The smaller distance wins, the earlier step on a tie.
    """
    size, n = a.size, lam.size
    gap = first + length
    asc = np.arange(size, dtype=np.int64)  # gap slots map to themselves
    n_below = np.zeros((n, size), dtype=np.int64)
    for lo, hi in zip(first.tolist(), gap.tolist()):
        seg = a[lo:hi]
        order = np.argsort(seg, kind="stable")
        ordered = seg[order]
        asc[lo:hi] = order + lo
        # descending key rows are searchsorted's fastest order (see _search_non_increasing)
        n_below[:-1, lo:hi] = np.searchsorted(ordered, lam[:-1, None] * ordered[::-1])[:, ::-1]
        n_below[-1, lo:hi] = np.searchsorted(ordered, 0.0)  # λ_n = 0: every target is ±0
    sv = a[asc]  # sorted values, 0.0 at the gap slots (finite targets there)
    # Distances with their known sign (R̂ above >= x > R̂ below), equal to the oracle's abs();
    # a gap slot reads +inf above and -inf below, so a missing candidate has distance +inf.
    a_up = _with_gaps(a, gap, np.inf)
    a_down = _with_gaps(a, gap, -np.inf)
    sv_inf = a_up[asc]

    pos = np.arange(size, dtype=np.int64)
    new_run = np.ones(size, dtype=bool)
    new_run[1:] = sv_inf[1:] != sv_inf[:-1]
    run_lo = np.maximum.accumulate(np.where(new_run, pos, 0))
    run_last = np.ones(size, dtype=bool)
    run_last[:-1] = new_run[1:]
    run_hi = np.minimum.accumulate(np.where(run_last, pos + 1, size)[::-1])[::-1]
    first_of = np.repeat(first, length + 1)
    gap_of = np.repeat(gap, length + 1)

    # (value descending, time ascending): reverse the runs of an episode [lo, hi) as blocks, keep
    # each run in time order: run [r0, r1) moves to [lo + hi - r1, lo + hi - r0).
    desc_pos = first_of + gap_of - run_hi + (pos - run_lo)
    desc_pos[gap] = gap
    desc = np.empty(size, dtype=np.int64)
    desc[desc_pos] = asc

    # 2**(levels+1) > longest episode + 1: a search never goes further (the gap slots stop it)
    levels = max(0, int(length.max() + 1).bit_length() - 1)
    up = _lifting_tables(asc, levels, sentinel=size)
    down = _lifting_tables(desc, levels, sentinel=size)

    check = _collision_possible(sv_inf, first, length)
    next_up = next_down = check_pos = None
    if check.any():
        # the next distinct value beyond each position (above / below), +-inf if none, NaN at gaps
        next_up = np.append(sv_inf[np.minimum(run_hi, size - 1)], np.nan)
        next_up[gap] = np.nan
        next_down = np.full(size + 1, -np.inf)
        has = run_lo > first_of
        next_down[desc_pos[has]] = sv_inf[run_lo[has] - 1]
        next_down[gap] = np.nan
        next_down[size] = np.nan
        check_pos = np.repeat(check, length + 1)
        check_pos[gap] = False

    res = np.empty((n, size), dtype=np.int64)
    cols = max(1, _CHUNK_QUERIES // n)
    for c0 in range(0, size, cols):
        c1 = min(size, c0 + cols)
        t = asc[c0:c1]
        x = lam[:, None] * sv[None, c0:c1]  # the very products searchsorted saw
        cnt = n_below[:, c0:c1]
        p_up, j_up = _first_after(up, first_of[c0:c1] + cnt, t)
        p_down, j_down = _first_after(down, gap_of[c0:c1] - cnt, t)
        d_up = a_up[j_up] - x
        d_down = x - a_down[j_down]
        take_up = d_up < d_down
        tie = d_up == d_down  # exact float ties between the two sides: the earlier step wins
        if tie.any():
            take_up |= tie & (j_up < j_down)
        j = j_down - (j_down - j_up) * take_up
        if check_pos is not None:
            d = np.minimum(d_up, d_down)
            with np.errstate(invalid="ignore"):
                clash = (np.abs(next_up[p_up] - x) <= d) | (np.abs(next_down[p_down] - x) <= d)
            clash &= check_pos[None, c0:c1]
            for i, c in zip(*np.nonzero(clash)):
                tt = int(t[c])
                j[i, c] = _naive_one(a, tt, int(gap_of[tt]), float(x[i, c]))
        res[:, t] = j
    return res
