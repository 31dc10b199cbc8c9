"""Cross-episode micro-batching: concurrent steps of different episodes share one onnxruntime run.

At batch 1 a step's time is mostly fixed per-call cost (the session's dispatch, kernel launches,
small GEMMs that use a fraction of the vector units); a (B, K, …) call costs far less than B calls.
So when several episodes step at once, their windows are stacked and run as ONE
:meth:`Bundle.plan` (the B fresh latent plans) plus ONE :meth:`Bundle.act` (the B actions), and
each result is handed back to its request.

How a step goes through :class:`MicroBatcher`:

1. :meth:`MicroBatcher.infer` is awaited by the step while it holds its episode's lock (the
   service's ``store.acquire``), so no other step of that episode can run or commit meanwhile: each
   episode's steps stay in order, while different episodes share batches.
2. The step's window row is written straight into the batch's preallocated arrays *at once*, on the
   event loop, under that lock: the ring is never read later from a worker thread, so even a request
   cancelled mid-batch (lock released) cannot race a retry that commits to the same ring.
3. Dispatch: a batch runs as soon as the executor has a free slot (``max_inflight`` batches at a
   time) — so a lone episode is never delayed — or, with ``window_s > 0``, once its first row has
   waited that long or it is full (``max_size``). While a batch runs, arriving steps collect in the
   next one; under load the batch size grows by itself to what arrives during one model call.
4. The result rows are scattered back to the waiting steps (on the event loop); the service then
   checks, commits and answers each exactly as for an unbatched step.

Equality with the unbatched path: a row is written by the same function as
:meth:`ContextRing.window_with`'s window (:meth:`dtpro_core.context_window.PolicyInputs.write`;
bit-identical, tested), and a batch of one is exactly the unbatched call. In a batch of B > 1
onnxruntime may pick other kernels / blockings for the larger GEMMs, so a row can differ from its
batch-1 result in the last float32 bits (measured: see docs/serving-performance.md; the tests bound
it at 1e-6).

Only fp32 models are batched (:func:`batchable`): in a dynamically quantized graph a row's result
depends on the other rows of its batch.

Back-pressure: at most ``max_queued`` steps wait or run in the batcher; beyond that
:class:`BatcherOverloaded` is raised and the service answers 503 + Retry-After rather than letting
latency grow without bound.
"""

from __future__ import annotations

import asyncio
from collections import deque
from concurrent.futures import Executor
from dataclasses import dataclass, field

import numpy as np

from dtpro_core.context_window import ContextRing, PolicyInputs
from serving.model_registry import LoadedModel


def batchable(model: LoadedModel) -> tuple[bool, str]:
    """Whether this model's steps may share calls, and why not.

    fp32 graphs compute every row independently (a row is bit-identical to its batch-1 result here),
    and so do statically quantized ones (``int8-static``: activation scales fixed at export; export
    checks every row bit for bit alone and in batches before it writes the bundle). Dynamically
    quantized graphs do not: ``DynamicQuantizeLinear`` scales an activation tensor by its range
    *across the batch*, so an episode's action would depend on which other episodes it was batched
    with (``training/export/quantize.py``). Such models run each step alone.
    """
    dynamic = [f.file for f in model.manifest.files() if f.quantization == "int8-dynamic"]
    if dynamic:
        return False, f"{', '.join(dynamic)} dynamically quantized: batched results would depend on the batch"
    return True, ""


class BatcherOverloaded(RuntimeError):
    """More steps are waiting for the model than the batcher accepts (``max_queued``)."""

    def __init__(self, limit: int) -> None:
        super().__init__(f"{limit} steps are already waiting for the model")
        self.limit = limit


class BatchBuffers(PolicyInputs):
    """Preallocated (max_size, …) inputs of one batch; reused once the batch has been answered.

    The policy's six inputs (:class:`dtpro_core.context_window.PolicyInputs`) plus the plan encoder's:
    norm(S_t) and R̂_t of each row's new step.
    """

    __slots__ = ("s_now", "r_now")

    def __init__(self, size: int, k: int, obs_dim: int, act_dim: int, plan_width: int) -> None:
        super().__init__(size, k, obs_dim, act_dim, plan_width)
        self.s_now = np.zeros((size, obs_dim), np.float32)
        self.r_now = np.zeros((size, 1), np.float32)

    @property
    def mask(self) -> np.ndarray:
        """``attention_mask``, by the short name the benchmarks and tests read."""
        return self.attention_mask


def fill_row(bufs: BatchBuffers, r: int, ring: ContextRing, rtg_scaled: float, state_norm: np.ndarray, timestep: int) -> None:
    """Write row ``r``: the window :meth:`ContextRing.window_with` would build, plan slot left 0
    (z is computed with the batch, in :meth:`MicroBatcher._compute`), and the plan encoder's inputs."""
    bufs.write(r, ring, rtg_scaled, state_norm, None, timestep)
    bufs.s_now[r] = state_norm
    bufs.r_now[r, 0] = rtg_scaled


@dataclass
class _Batch:
    bufs: BatchBuffers
    t_first: float  # loop time of the first row (window_s counts from it)
    futures: list[asyncio.Future] = field(default_factory=list)

    @property
    def n(self) -> int:
        return len(self.futures)


@dataclass
class BatcherStats:
    batches: int = 0
    rows: int = 0
    max_batch: int = 0
    overloaded: int = 0

    @property
    def mean_batch(self) -> float:
        return self.rows / self.batches if self.batches else 0.0


class MicroBatcher:
    """Collects concurrent steps of one model into batched onnxruntime calls (see the module doc).

    One per model (different models cannot share a call). Used from one event loop; the model runs
    in ``executor``. ``infer`` has the signature and result of :meth:`LoadedModel.infer` minus the
    ring mutation contract: it never changes the ring.
    """

    def __init__(self, model: LoadedModel, executor: Executor, max_size: int = 64, window_s: float = 0.0,
                 max_inflight: int = 1, max_queued: int = 1024) -> None:
        if max_size < 1 or max_inflight < 1 or max_queued < 1:
            raise ValueError("max_size, max_inflight and max_queued must be >= 1")
        self.model, self.executor = model, executor
        self.max_size, self.window_s, self.max_inflight, self.max_queued = max_size, window_s, max_inflight, max_queued
        m = model.manifest
        self._shape = (max_size, m.context_length, m.obs_dim, m.act_dim, model.plan_width)
        self._free: list[BatchBuffers] = []
        self._filling: _Batch | None = None
        self._ready: deque[_Batch] = deque()  # full batches waiting for an executor slot
        self._inflight = 0
        self._queued = 0  # rows accepted and not yet answered
        self._timer: asyncio.TimerHandle | None = None
        self.stats = BatcherStats()

    @property
    def queued(self) -> int:
        return self._queued

    @property
    def full(self) -> bool:
        """True when :meth:`infer` would refuse a step (``max_queued`` steps wait or run)."""
        return self._queued >= self.max_queued

    # ------------------------------------------------------------------------------ the entry point
    async def infer(self, ring: ContextRing, state_norm: np.ndarray, rtg_scaled: np.float32, timestep: int) -> tuple[np.ndarray, np.ndarray]:
        """``(z_t, a_t)`` for one step, computed in a batch with whatever else is stepping now."""
        if self.full:
            self.stats.overloaded += 1
            raise BatcherOverloaded(self.max_queued)
        loop = asyncio.get_running_loop()
        batch = self._filling
        if batch is None:
            batch = self._filling = _Batch(self._free.pop() if self._free else BatchBuffers(*self._shape), loop.time())
        fill_row(batch.bufs, batch.n, ring, float(rtg_scaled), state_norm, timestep)
        fut: asyncio.Future[tuple[np.ndarray, np.ndarray]] = loop.create_future()
        batch.futures.append(fut)
        self._queued += 1
        if batch.n >= self.max_size:
            self._ready.append(batch)
            self._filling = None
        self._dispatch(loop)
        # a cancelled waiter (shutdown) leaves its row in the batch: it is computed and dropped,
        # and nothing of the episode is read after this point, so releasing its lock is safe
        return await fut

    # ---------------------------------------------------------------------------------- scheduling
    def _dispatch(self, loop: asyncio.AbstractEventLoop) -> None:
        while self._inflight < self.max_inflight:
            if self._ready:
                batch = self._ready.popleft()
            elif self._filling is not None and (self.window_s <= 0 or loop.time() - self._filling.t_first >= self.window_s):
                batch, self._filling = self._filling, None
            else:
                if self._filling is not None and self._timer is None:
                    self._timer = loop.call_at(self._filling.t_first + self.window_s, self._on_timer, loop)
                return
            self._launch(loop, batch)
        # every slot busy: whatever is filling goes as soon as one frees (see _done)

    def _on_timer(self, loop: asyncio.AbstractEventLoop) -> None:
        self._timer = None
        self._dispatch(loop)

    def _launch(self, loop: asyncio.AbstractEventLoop, batch: _Batch) -> None:
        if self._timer is not None and self._filling is None:
            self._timer.cancel()
            self._timer = None
        self._inflight += 1
        st = self.stats
        st.batches += 1
        st.rows += batch.n
        st.max_batch = max(st.max_batch, batch.n)
        fut = loop.run_in_executor(self.executor, self._compute, batch.bufs, batch.n)
        fut.add_done_callback(lambda f: self._done(loop, batch, f))

    def _compute(self, bufs: BatchBuffers, n: int) -> tuple[np.ndarray, np.ndarray]:
        """In a worker thread: one plan-encoder run and one policy run for ``n`` rows, then the clip."""
        model = self.model
        b = model.bundle
        if model.manifest.plan_dim:
            z = b.plan(bufs.s_now[:n], bufs.r_now[:n], bufs.timesteps[:n, -1])
            bufs.plans[:n, -1] = z
        else:
            z = np.zeros((n, model.plan_width), np.float32)
        a = b.act(**bufs.feeds(n))
        return z, np.clip(a, model.action_low, model.action_high).astype(np.float32)

    def _done(self, loop: asyncio.AbstractEventLoop, batch: _Batch, f: asyncio.Future) -> None:
        self._inflight -= 1
        self._queued -= batch.n
        if f.cancelled():
            exc: BaseException | None = RuntimeError("the model executor was shut down")
        else:
            exc = f.exception()
        if exc is None:
            z, a = f.result()
            for i, fut in enumerate(batch.futures):
                if not fut.done():
                    fut.set_result((z[i], a[i]))
        else:
            for fut in batch.futures:
                if not fut.done():
                    fut.set_exception(exc)
        batch.futures.clear()
        self._free.append(batch.bufs)
        self._dispatch(loop)

    def close(self) -> None:
        """Stop the window timer; steps still waiting fail (the app is shutting down)."""
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None
        pending = ([self._filling] if self._filling else []) + list(self._ready)
        for batch in pending:
            for fut in batch.futures:
                if not fut.done():
                    fut.set_exception(RuntimeError("the server is shutting down"))
        self._filling = None
        self._ready.clear()
