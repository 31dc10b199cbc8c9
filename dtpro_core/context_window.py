"""The policy's context window, in one place: every path that feeds ``policy.onnx`` builds it here.

Evaluation (:func:`dtpro_core.rollout.run_episodes`), the server (both episode stores, the unbatched
and the micro-batched step) and int8 calibration (``training/export/quantize.py``) hold the last K steps of
an episode in a :class:`ContextRing` and get the model's inputs from :meth:`PolicyInputs.write`,
so "the served action equals the evaluated action" rests on one implementation of the padding, the
slot order and the new step's placement, not on several kept in step by tests.

A window, as the policy reads it (docs/design.md, "The policy and its token layout"): K slots,
oldest step first, the newest step last with its action slot 0 (not chosen yet); before the
episode's first step the slots are zeros with attention mask 0 (left padding). The six inputs and
their dtypes are :data:`POLICY_INPUTS` / :data:`INPUT_DTYPES`, the names ``policy.onnx`` is
exported with (``training/export/export.py``).
"""

from __future__ import annotations

import numpy as np

# The policy graph's inputs, in its signature's order: (B, K, 1) (B, K, obs) (B, K, plan_width)
# (B, K, act) (B, K) (B, K). Plain-DT bundles keep a 1-wide, always-zero plans input.
POLICY_INPUTS: tuple[str, ...] = ("rtg", "states", "plans", "actions", "timesteps", "attention_mask")
INPUT_DTYPES: dict[str, type[np.generic]] = {
    "rtg": np.float32, "states": np.float32, "plans": np.float32, "actions": np.float32,
    "timesteps": np.int64, "attention_mask": np.float32,
}
# What a ring keeps per step: the inputs above minus the mask, which follows from the step count.
RING_FIELDS: tuple[str, ...] = POLICY_INPUTS[:-1]


class ContextRing:
    """The last K steps of E episodes that step in lockstep, in preallocated ring buffers.

    Arrays are (E, K, …) like the policy's inputs (E = 1 for one server episode, E = the batch for
    evaluation), and ``by_slot`` holds the same memory slot-major ((K, …) for one episode, else
    (K, E, …)) so that one set of slices serves both; slot ``head`` is written next and ``count``
    (≤ K) slots hold steps. A step is committed with :meth:`push` (its action 0) then
    :meth:`set_last_action`, only once the model has produced a valid action, so a failed step
    leaves the ring untouched. The ring is never shifted: :meth:`PolicyInputs.write` reads it out
    oldest step first.
    """

    __slots__ = ("k", "rtg", "states", "plans", "actions", "timesteps", "head", "count", "by_slot")

    def __init__(self, k: int, obs_dim: int, act_dim: int, plan_width: int, episodes: int = 1) -> None:
        e = episodes
        self.k = k
        self.rtg = np.zeros((e, k, 1), np.float32)
        self.states = np.zeros((e, k, obs_dim), np.float32)
        self.plans = np.zeros((e, k, plan_width), np.float32)
        self.actions = np.zeros((e, k, act_dim), np.float32)
        self.timesteps = np.zeros((e, k), np.int64)
        self.head = 0
        self.count = 0
        self.by_slot = _slot_major(self.arrays(), 0, e)

    @classmethod
    def of_slots(cls, rtg: np.ndarray, states: np.ndarray, plans: np.ndarray, actions: np.ndarray, timesteps: np.ndarray,
                 head: int, count: int) -> ContextRing:
        """A ring over slot arrays read back from storage (one episode: (K, 1), (K, obs), (K, plan_width), (K, act), (K,)).

        The arrays are copied (the ring is written to); ``head`` and ``count`` as :meth:`push` keeps them.
        """
        k = int(timesteps.shape[0])
        if not 0 <= count <= k or not 0 <= head < k:
            raise ValueError(f"a ring of {k} slots cannot have head {head} and {count} steps")
        ring = cls(k, states.shape[-1], actions.shape[-1], plans.shape[-1])
        for name, src in zip(RING_FIELDS, (rtg, states, plans, actions, timesteps)):
            dst = getattr(ring, name)
            dst[0] = np.asarray(src).reshape(dst.shape[1:])
        ring.head, ring.count = int(head), int(count)
        return ring

    @property
    def episodes(self) -> int:
        return self.timesteps.shape[0]

    @property
    def obs_dim(self) -> int:
        return self.states.shape[-1]

    @property
    def act_dim(self) -> int:
        return self.actions.shape[-1]

    @property
    def plan_width(self) -> int:
        return self.plans.shape[-1]

    def push(self, rtg_scaled: float | np.ndarray, state_norm: np.ndarray, plan: np.ndarray | None,
             timestep: int | np.ndarray) -> None:
        """Append one step per episode (action 0), overwriting the oldest once K are held.

        One episode: a float, (obs,), (plan_width,) or None (zeros), an int; E episodes: (E,) or (E, 1),
        (E, obs), (E, plan_width) or None, (E,).
        """
        i = self.head
        for slots, x in zip(self.by_slot, (_column(rtg_scaled), state_norm, 0.0 if plan is None else plan, 0.0, timestep)):
            slots[i : i + 1] = x  # a length-1 slice: takes one episode's value or E episodes' alike
        self.head = (i + 1) % self.k
        self.count = min(self.count + 1, self.k)

    def set_last_action(self, action: np.ndarray) -> None:
        i = self.slot_of_newest()
        self.by_slot[3][i : i + 1] = action

    def arrays(self) -> tuple[np.ndarray, ...]:
        """The slot arrays in :data:`RING_FIELDS` order (what the episode state serializes)."""
        return (self.rtg, self.states, self.plans, self.actions, self.timesteps)

    def slot_of_newest(self) -> int:
        """The slot the last :meth:`push` wrote."""
        return (self.head - 1) % self.k

    def window_with(self, rtg_scaled: float, state_norm: np.ndarray, plan: np.ndarray | None, timestep: int) -> dict[str, np.ndarray]:
        """The (E, K, …) window after appending a new step (action 0), as policy feeds; the ring is not modified."""
        out = PolicyInputs(self.episodes, self.k, self.obs_dim, self.act_dim, self.plan_width)
        out.write(0, self, rtg_scaled, state_norm, plan, timestep)
        return out.feeds()


def _slot_major(arrays: tuple[np.ndarray, ...], row: int, e: int) -> tuple[np.ndarray, ...]:
    """Views of rows ``row`` … ``row + e − 1`` of (B, K, …) arrays with the slot axis first."""
    if e == 1:  # the server's case: plain (K, …) rows, the cheapest indexing on the hot path
        return tuple(a[row] for a in arrays)
    return tuple(a[row : row + e].swapaxes(0, 1) for a in arrays)


def _column(rtg_scaled: float | np.ndarray) -> float | np.ndarray:
    """R̂ as a slot of the (…, 1) rtg input takes it: a scalar as is, E values as (E, 1)."""
    return np.reshape(rtg_scaled, (-1, 1)) if isinstance(rtg_scaled, np.ndarray) else rtg_scaled


class PolicyInputs:
    """The six inputs of ``policy.onnx`` for B rows (:data:`POLICY_INPUTS`), preallocated and reusable.

    Rows are written only by :meth:`write`, the one place the window is laid out.
    """

    __slots__ = POLICY_INPUTS

    def __init__(self, batch: int, k: int, obs_dim: int, act_dim: int, plan_width: int) -> None:
        widths = {"rtg": (1,), "states": (obs_dim,), "plans": (plan_width,), "actions": (act_dim,), "timesteps": (),
                  "attention_mask": ()}
        for name in POLICY_INPUTS:
            setattr(self, name, np.zeros((batch, k, *widths[name]), INPUT_DTYPES[name]))

    def feeds(self, n: int | None = None) -> dict[str, np.ndarray]:
        """The first ``n`` rows (all by default) by input name: ``bundle.act(**inputs.feeds())``."""
        if n is None:
            return {name: getattr(self, name) for name in POLICY_INPUTS}
        return {name: getattr(self, name)[:n] for name in POLICY_INPUTS}

    def write(self, row: int, ring: ContextRing, rtg_scaled: float | np.ndarray, state_norm: np.ndarray,
              plan: np.ndarray | None, timestep: int | np.ndarray) -> None:
        """Rows ``row`` … ``row + E − 1``: the ring's E episodes' windows after appending a new step.

        The new step takes the last slot (action 0; plan 0 if ``plan`` is None, for a caller that
        computes z later and writes ``plans[:, -1]``), preceded by the ring's newest ≤ K−1 steps,
        oldest first, then zeros with mask 0. The ring's steps are at most two contiguous slices of
        its arrays (it wraps), copied without index arrays; every other slot is written too, so a
        reused buffer carries nothing over. Arguments of the new step as :meth:`ContextRing.push`.
        """
        k = ring.k
        n = min(ring.count, k - 1)  # steps kept from the ring; the new one takes the last slot
        lo = k - 1 - n
        start = (ring.head - n) % k
        first = min(n, k - start)  # slots start .. start+first-1, then 0 .. n-first-1
        *dst, mask = _slot_major((self.rtg, self.states, self.plans, self.actions, self.timesteps, self.attention_mask),
                                 row, ring.episodes)
        new = (_column(rtg_scaled), state_norm, 0.0 if plan is None else plan, 0.0, timestep)
        for d, src, x in zip(dst, ring.by_slot, new):
            d[:lo] = 0
            d[lo : lo + first] = src[start : start + first]
            d[lo + first : k - 1] = src[: n - first]
            d[k - 1 :] = x
        mask[:lo] = 0.0
        mask[lo:] = 1.0


class ContextWindow:
    """E episodes' windows for an episode loop that commits each step before acting (evaluation).

    :meth:`push` writes the new step's window (into :meth:`arrays`) and commits the step to the ring;
    :meth:`set_last_action` fills in the action the policy chose on it.
    """

    def __init__(self, batch: int, context_length: int, obs_dim: int, act_dim: int, plan_dim: int) -> None:
        width = max(plan_dim, 1)
        self.ring = ContextRing(context_length, obs_dim, act_dim, width, episodes=batch)
        self.inputs = PolicyInputs(batch, context_length, obs_dim, act_dim, width)

    def push(self, rtg_scaled: np.ndarray, states_norm: np.ndarray, plans: np.ndarray | None, timesteps: np.ndarray) -> None:
        self.inputs.write(0, self.ring, rtg_scaled, states_norm, plans, timesteps)
        self.ring.push(rtg_scaled, states_norm, plans, timesteps)

    def set_last_action(self, actions: np.ndarray) -> None:
        self.ring.set_last_action(actions)
        self.inputs.actions[:, -1] = actions

    def arrays(self) -> dict[str, np.ndarray]:
        return self.inputs.feeds()
