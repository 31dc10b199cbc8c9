"""Episode lifecycle and step semantics (docs/design.md#episodes), independent of HTTP.

A step, under the episode's lock (the in-process store) or committed by a compare-and-set that,
when another request committed first, has the step decided again on its result (Redis):

1. idempotency: the index of the last answered step with the same body returns the stored response;
   with a different body it is a ``step_conflict``; any index but the next is ``step_out_of_order``;
2. validation against the model: obs_dim finite values within the model's bounds, a finite reward that
   keeps R̂ within them (serving/bounds.py);
3. R̂_t = R̂_{t−1} − reward_scale·r_{t−1} (step 0 starts at the target return and ignores its reward);
4. in the thread pool: z_t = plan(norm(S_t), R̂_t/rtg_scale), the window with the new step, the
   policy, the clip — exactly :func:`dtpro_core.rollout.run_episodes` at batch 1;
5. commit: the ring, the RTG, the counters and the idempotency record change only now, after the
   model answered, so a failed or cancelled step leaves the episode as it was (and a retry recomputes
   the very same action: inference is deterministic).

One service under every protocol: the /v1 routes, the step stream and the Open Inference Protocol
(/v2, serving/v2_protocol.py) all call these methods, so an episode is the same thing whichever way
it is stepped. Every call takes the caller's ``owner`` (its API key's id): another key's episode is
the same 404 as an unknown id (the stores check it, serving/episode_store.py).
"""

from __future__ import annotations

import asyncio
import hashlib
import json
import math
import secrets
import time
from collections.abc import Callable, Mapping
from concurrent.futures import Executor

import numpy as np

from dtpro_core.observation import ObservationError, flatten_observation
from serving.batching import BatcherOverloaded, MicroBatcher
from serving.bounds import RTG_SCALED_MAX
from serving.episode_store import (
    Clock,
    EpisodeExists,
    EpisodeNotFound,
    EpisodeState,
    EpisodeStore,
    StateChanged,
    StoreFull,
)
from serving.errors import ApiError, ErrorCode, StoreUnavailable
from serving.metrics import Metrics
from serving.model_registry import LoadedModel, ModelRegistry
from serving.schemas import (
    CreateEpisodeRequest,
    EpisodeCreated,
    EpisodeStatus,
    EpisodeSummary,
    StepRequest,
    StepResponse,
)

# how often one step is decided again after a lock-free store found it raced (serving/redis_store.py);
# each time means another request committed a step of this episode meanwhile
_MAX_RACES = 8


def request_hash(req: StepRequest) -> str:
    """A digest of the step body as parsed (so ``1`` and ``1.0`` are the same body). An observation sent
    as an object is digested as one, its keys sorted (JSON's order carries no meaning): a resend must
    repeat the body, so the same values sent once as an object and once as a list are different bodies.
    A list's digest is the one it always had (episodes in a shared store keep theirs across an upgrade)."""
    obs = req.observation
    shown = ({str(k): [float(x) for x in obs[k]] for k in sorted(obs)} if isinstance(obs, dict)
             else [float(x) for x in obs])
    canon = json.dumps([req.step, shown, float(req.reward)], allow_nan=True)
    return hashlib.sha256(canon.encode()).hexdigest()


def _not_found(episode_id: str) -> ApiError:
    shown = episode_id if len(episode_id) <= 64 else episode_id[:64] + "…"
    return ApiError(ErrorCode.episode_not_found, f"no live episode {shown!r} (never created, ended, or expired)")


def _flat_values(model: LoadedModel, values: list[float] | dict[str, list[float]]) -> tuple[np.ndarray, Callable[[int], str]]:
    """The observation as float64 values in the model's order, and how entry i is named in a message:
    ``observation[i]`` for a list, ``observation['desired_goal'][1]`` for an object (flattened by the
    manifest's layout, with the function evaluation and the driver use: dtpro_core/observation.py)."""
    m = model.manifest
    if not isinstance(values, dict):
        if len(values) != m.obs_dim:
            raise ApiError(ErrorCode.invalid_observation, f"observation has {len(values)} values; model {model.name!r} expects obs_dim={m.obs_dim}")
        return np.asarray(values, np.float64), lambda i: f"observation[{i}]"
    layout = model.layout
    if layout is None:
        raise ApiError(ErrorCode.invalid_observation, f"observation is an object, but model {model.name!r} takes a list of "
                       f"obs_dim={m.obs_dim} numbers (its bundle records no observation_layout)")
    try:
        flat = flatten_observation(values, layout, dtype=np.float64, extra_keys=False)
    except ObservationError as exc:
        raise ApiError(ErrorCode.invalid_observation, f"{exc}; model {model.name!r} (GET /v1/models: observation_layout)") from None

    def name(i: int) -> str:
        key, j = layout.locate(i)
        return f"observation[{key!r}][{j}]"

    return flat, name


def check_observation(model: LoadedModel, values: list[float] | dict[str, list[float]]) -> np.ndarray:
    """The observation (a list, or an object by the model's layout) as float32 normalized state, or a 422
    saying what is wrong with it."""
    obs64, name = _flat_values(model, values)
    bad = np.flatnonzero(~np.isfinite(obs64))
    if bad.size:
        raise ApiError(ErrorCode.invalid_observation, f"{name(int(bad[0]))} is {float(obs64[bad[0]])!r}; every value must be finite")
    problem = model.bounds.observation_problem(obs64, name)
    if problem is not None:
        raise ApiError(ErrorCode.invalid_observation, f"{problem}; model {model.name!r}")
    with np.errstate(over="ignore"):
        obs32 = obs64.astype(np.float32)
        state = model.bundle.normalize_states(obs32)
    bad = np.flatnonzero(~np.isfinite(state))
    if bad.size:
        raise ApiError(ErrorCode.invalid_observation, f"{name(int(bad[0]))} = {float(obs64[bad[0]])!r} is outside the float32 range the model computes in")
    return state


def check_step_input(model: LoadedModel, req: StepRequest) -> np.ndarray:
    """What a step's values must be whatever the episode: the observation (:func:`check_observation`) and a
    finite reward within the model's per-step bound; the normalized state, or a 422."""
    state_norm = check_observation(model, req.observation)
    if not math.isfinite(req.reward):
        raise ApiError(ErrorCode.invalid_reward, f"reward is {req.reward!r}; it must be finite")
    if abs(req.reward) > model.bounds.max_abs_reward:  # at every step (step 0's reward is ignored, not unchecked)
        raise ApiError(ErrorCode.invalid_reward, f"reward {req.reward!r} is outside ±{model.bounds.max_abs_reward:g}, the range "
                       f"model {model.name!r} accepts per step (GET /v1/models, serving/bounds.py); nothing was changed")
    return state_norm


class EpisodeService:
    def __init__(
        self,
        registry: ModelRegistry,
        store: EpisodeStore,
        metrics: Metrics,
        executor: Executor,
        ttl_s: float,
        clock: Clock = time.time,  # the store's clock, injectable for tests
        batchers: Mapping[str, MicroBatcher] | None = None,  # by model name; a model without one runs each step alone
    ) -> None:
        self.registry, self.store, self.metrics, self.executor = registry, store, metrics, executor
        self.ttl_s, self.clock = ttl_s, clock
        self.batchers = dict(batchers or {})

    # ------------------------------------------------------------------------------- lifecycle
    async def create(self, req: CreateEpisodeRequest, owner: str | None = None) -> EpisodeCreated:
        """A new episode; ``owner`` (an API key's id) owns it and is counted against the per-key cap of the store."""
        return await self._insert(self._new_state(req, owner, secrets.token_urlsafe(16)), derived=False)

    async def restart(self, episode_id: str, req: CreateEpisodeRequest, owner: str | None = None) -> EpisodeCreated:
        """Create episode ``episode_id`` (a v2 sequence's derived id), ending a live one of that id first.

        What a v2 ``sequence_start`` does: Triton's sequence batcher, given a START for a sequence
        that is still in progress, terminates the old one early and starts the new one. The request
        is checked first, so a refused start leaves the old episode as it was; the old one is ended
        after any step in flight on it.
        """
        state = self._new_state(req, owner, episode_id)
        try:
            old = await self.store.delete(episode_id, owner)
        except EpisodeNotFound:
            pass
        else:
            self.metrics.episodes_ended.labels(model=old.model).inc()
        return await self._insert(state, derived=True)

    def _new_state(self, req: CreateEpisodeRequest, owner: str | None, episode_id: str) -> EpisodeState:
        model = self.registry.get(req.model)
        m = model.manifest
        target = float(m.default_target_return if req.target_return is None else req.target_return)
        if abs(target) > model.bounds.max_abs_target:
            raise ApiError(ErrorCode.validation_error, f"target_return {target!r} is outside ±{model.bounds.max_abs_target:g}, the range "
                           f"model {model.name!r} accepts (half of {RTG_SCALED_MAX:g} × its rtg_scale {m.rtg_scale:g}; "
                           "GET /v1/models, serving/bounds.py)")
        now = self.clock()
        return EpisodeState(
            episode_id=episode_id, model=model.name, target_return=target, rtg=target,
            ring=model.new_ring(), created_at=now, last_seen=now, extra={"owner": owner} if owner is not None else {},
        )

    async def _insert(self, state: EpisodeState, derived: bool) -> EpisodeCreated:
        created = True
        try:
            await self.store.create(state)
        except EpisodeExists:
            if not derived:  # 128 random bits: a bug, not a client's doing
                raise
            # the same sequence started twice at once and the other start got there first; the Redis
            # store says nothing then (it cannot tell it from its own retried create): both go on alike
            created = False
        except StoreFull as exc:
            if exc.per_owner:
                raise ApiError(
                    ErrorCode.episode_quota_exceeded,
                    f"this API key holds its maximum of {exc.limit} live episodes; end finished episodes with DELETE, or retry later",
                    headers={"Retry-After": str(exc.retry_after_s)},
                ) from exc
            raise ApiError(
                ErrorCode.capacity_exhausted,
                f"the server holds its maximum of {exc.limit} live episodes; end finished episodes with DELETE, or retry later",
                headers={"Retry-After": str(exc.retry_after_s)},
            ) from exc
        if created:
            self.metrics.episodes_started.labels(model=state.model).inc()
        m = self.registry.get(state.model).manifest
        return EpisodeCreated(
            episode_id=state.episode_id, model=state.model, model_version=m.version, obs_dim=m.obs_dim, act_dim=m.act_dim,
            context_length=m.context_length, target_return=state.target_return, max_episode_steps=m.max_episode_steps, ttl_s=self.ttl_s,
        )

    async def status(self, episode_id: str, owner: str | None = None) -> EpisodeStatus:
        try:
            st = await self.store.peek(episode_id, owner)
        except EpisodeNotFound:
            raise _not_found(episode_id) from None
        now = self.clock()
        idle = max(0.0, now - st.last_seen)
        return EpisodeStatus(
            episode_id=st.episode_id, model=st.model, steps=st.next_step, total_reward=st.total_reward,
            target_return=st.target_return, returns_to_go=st.rtg, age_s=max(0.0, now - st.created_at),
            idle_s=idle, expires_in_s=max(0.0, self.ttl_s - idle),
        )

    async def end(self, episode_id: str, owner: str | None = None) -> EpisodeSummary:
        try:
            st = await self.store.delete(episode_id, owner)
        except EpisodeNotFound:
            raise _not_found(episode_id) from None
        self.metrics.episodes_ended.labels(model=st.model).inc()
        return EpisodeSummary(
            episode_id=st.episode_id, model=st.model, steps=st.next_step, total_reward=st.total_reward,
            target_return=st.target_return, duration_s=max(0.0, self.clock() - st.created_at),
        )

    # ------------------------------------------------------------------------------------ step
    def check_admission(self) -> None:
        """503 ``capacity_exhausted`` when no model's batcher could queue one more step.

        Called before the body is parsed, so that past capacity a refusal costs little CPU. With
        several models a step is refused here only if every batched model is full (the step's own
        model, known after the store lookup, is checked exactly by its batcher later); unbatched
        models have no queue bound, so a server with one never sheds here.
        """
        if self.batchers and len(self.batchers) == len(self.registry.models) and all(b.full for b in self.batchers.values()):
            raise ApiError(ErrorCode.capacity_exhausted, "the server is at capacity (every model has its maximum of steps waiting); "
                           "retry the same step later", headers={"Retry-After": "1"})

    async def step(self, episode_id: str, req: StepRequest, owner: str | None = None, *, model: str | None = None,
                   next_index: bool = False) -> StepResponse:
        """Step ``episode_id`` (of ``owner``'s) with ``req``.

        ``model``: the episode must run this model, else it is not found (a v2 sequence is addressed
        through its model's URL). ``next_index``: ``req.step`` is ignored and the episode's next
        index taken, under the lock (a v2 request without a step index): such a step is always new,
        so a resend after a lost answer is applied again.
        """
        t0 = time.perf_counter()
        try:
            for attempt in range(_MAX_RACES + 1):
                try:
                    async with self.store.acquire(episode_id, owner) as st:
                        if model is not None and st.model != model:
                            raise EpisodeNotFound(episode_id)
                        this = req.model_copy(update={"step": st.next_step}) if next_index else req
                        resp = await self._step_locked(st, this, request_hash(this))
                    break
                except StateChanged:
                    # a lock-free store (Redis): another request committed first, or this answer came from a copy
                    # that was stale; decided again on the episode as it is now (a retry, a 409, or computed anew)
                    if attempt == _MAX_RACES:
                        raise StoreUnavailable(f"episode {episode_id[:64]!r} kept changing under this step (steps sent for it "
                                               "at once elsewhere); nothing was changed; resend it") from None
        except EpisodeNotFound:
            raise _not_found(episode_id) from None
        self.metrics.of_model(st.model).step_latency.observe(time.perf_counter() - t0)
        return resp

    async def _step_locked(self, st: EpisodeState, req: StepRequest, digest: str) -> StepResponse:
        if st.last_response is not None and req.step == st.next_step - 1:
            if digest == st.last_request_hash:
                self.metrics.of_model(st.model).step_retries.inc()
                return StepResponse.model_validate(st.last_response)
            raise ApiError(ErrorCode.step_conflict, f"step {req.step} was already answered for a different request body; the next step is {st.next_step}")
        if req.step != st.next_step:
            raise ApiError(ErrorCode.step_out_of_order, f"expected step {st.next_step}, got {req.step}")

        model = self.registry.get(st.model)
        state_norm = check_step_input(model, req)
        # step 0 carries no reward (nothing has been done yet); later ones the previous action's
        reward = float(req.reward) if req.step > 0 else 0.0
        rtg = st.rtg - reward * model.manifest.reward_scale if req.step > 0 else st.rtg
        if not model.bounds.rtg_ok(rtg):
            # refused before anything changes: one absurd reward must not leave R̂ there for the rest of the episode
            raise ApiError(ErrorCode.invalid_reward, f"reward {req.reward!r} would take returns_to_go from {st.rtg:g} to {rtg:g}, outside "
                           f"±{model.bounds.max_abs_rtg:g}, the range model {model.name!r} accepts ({RTG_SCALED_MAX:g} × its rtg_scale "
                           f"{model.manifest.rtg_scale:g}; serving/bounds.py); nothing was changed")
        rtg_scaled = np.float32(model.bundle.scale_rtg(rtg))
        t = model.clamp_timestep(req.step)

        t_model = time.perf_counter()
        batcher = self.batchers.get(model.name)
        if batcher is None:
            z, action = await asyncio.get_running_loop().run_in_executor(self.executor, model.infer, st.ring, state_norm, rtg_scaled, t)
        else:
            # batched with the other episodes stepping now; we keep this episode's lock meanwhile
            try:
                z, action = await batcher.infer(st.ring, state_norm, rtg_scaled, t)
            except BatcherOverloaded as exc:  # past capacity: shed with 503 (nothing was changed; retry is safe)
                raise ApiError(ErrorCode.capacity_exhausted, f"the server is at capacity ({exc}); retry the same step later",
                               headers={"Retry-After": "1"}) from exc
        self.metrics.of_model(model.name).model_latency.observe(time.perf_counter() - t_model)
        if not np.isfinite(action).all():
            # finite but extreme inputs can overflow inside the network; the episode stays as it was
            raise ApiError(ErrorCode.invalid_observation, "the policy produced a non-finite action for this observation; are its values in the range the model was trained on?")

        # commit (no await before save: nothing can interleave on this episode, and nothing partial is kept)
        st.ring.push(float(rtg_scaled), state_norm, z, t)
        st.ring.set_last_action(action)
        st.rtg = rtg
        st.total_reward += reward
        st.next_step = req.step + 1
        resp = StepResponse(action=[float(a) for a in action], step=req.step, returns_to_go=rtg)
        st.last_request_hash, st.last_response = digest, resp.model_dump()
        await self.store.save(st)
        self.metrics.of_model(model.name).steps.inc()
        return resp
