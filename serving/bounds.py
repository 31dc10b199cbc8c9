"""What magnitudes a client may send: static bounds (in the OpenAPI schema) and per-model ones.

Why bounds at all: a finite but absurd number is not an error of float arithmetic, it is
an error of the client. A reward of 1e38 used to be accepted and left ``returns_to_go`` at −1e38
for the rest of the episode; an observation value of 1e30 went into the network. Both are now
refused with a 422 that names the value and the bound, and the episode is left as it was.

The bounds, and why these numbers (docs/deployment.md#magnitudes has the table):

- **Static, every model** (:data:`MAX_ABS_INPUT`): every observation value, reward and target
  return is finite with ``|x| <= 1e9``. The models compute in float32 (largest finite value
  3.4e38). The first layers sum obs_dim products of inputs and O(1) weights, LayerNorm squares those
  sums: at 1e9 per input the squares stay near 1e25 even for the 4096-value observations the schema
  allows, far from overflow. 1e9 is also past any reward or return of the environments these bundles
  are trained on by eight orders of magnitude. It is in the schema as ``minimum``/``maximum``.
- **Per model, observations**: the network sees ``(x − state_mean) / state_std``. An entry further
  than :data:`STATE_Z_MAX` = 1e4 of the dataset's standard deviations from its mean is nothing the
  environment produces. The half-width never drops below :data:`OBS_MIN_HALF_WIDTH` = 1e3 (raw units):
  a feature constant in the data has std 1e-6 (the training floor), and 1e4 of those would refuse an
  environment that moves it by 0.01. The range is listed per model in ``GET /v1/models``
  (``observation_low`` / ``observation_high``).
- **Per model, returns-to-go**: the network sees ``R̂ / rtg_scale``, O(1) in the data (a maze return
  of 100 at rtg_scale 100). ``|R̂| <= B = RTG_SCALED_MAX · rtg_scale`` (1e4 scaled units, ±1e6 reward
  units for the maze bundles) after every step (``max_abs_returns_to_go``). So that a client can
  stay inside it from the bounds alone, and the schema can state them: ``|target_return| <= B/2``
  and ``|reward| <= B / (2 · max_episode_steps · reward_scale)`` per step (1,667 for the maze
  bundles, whose rewards are at most 1 a step). Then no episode of up to max_episode_steps steps of
  in-bound values can leave ``±B``; only a longer one can, and that step is refused. One reward can
  therefore no longer poison an episode: a step past any bound is refused and changes nothing.

None of these bounds changes an action for an observation the environment can produce: they sit
thousands of standard deviations outside the data.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from dtpro_core.manifest import Manifest

MAX_ABS_INPUT = 1e9  # any observation value, reward, target return (schema minimum/maximum)
MAX_OBS_LEN = 4096  # observation entries the schema allows (the per-model length is obs_dim)
MAX_OBS_KEYS = 64  # keys of an observation sent as a JSON object (a model with a layout takes its own few)
MAX_OBS_KEY_LEN = 64  # characters of one such key (the manifest's limit, dtpro_core/observation.py)
STATE_Z_MAX = 1e4  # observation entries: at most this many dataset standard deviations from the mean
OBS_MIN_HALF_WIDTH = 1e3  # ... but never a narrower accepted range than mean ± this (raw units)
RTG_SCALED_MAX = 1e4  # |returns-to-go / rtg_scale| the policy may be conditioned on


@dataclass(frozen=True)
class ModelBounds:
    """The accepted ranges of one model's inputs (float64, as the values arrive in JSON)."""

    obs_low: np.ndarray
    obs_high: np.ndarray
    max_abs_rtg: float  # B: |R̂| after any step
    max_abs_target: float  # B / 2
    max_abs_reward: float  # B / (2 · max_episode_steps · reward_scale)

    @classmethod
    def of(cls, m: Manifest) -> ModelBounds:
        mean = np.asarray(m.state_mean, np.float64)
        half = np.maximum(STATE_Z_MAX * np.asarray(m.state_std, np.float64), OBS_MIN_HALF_WIDTH)
        low = np.maximum(mean - half, -MAX_ABS_INPUT)
        high = np.minimum(mean + half, MAX_ABS_INPUT)
        b = float(min(RTG_SCALED_MAX * m.rtg_scale, MAX_ABS_INPUT))
        reward = b / (2 * m.max_episode_steps * abs(m.reward_scale)) if m.reward_scale else MAX_ABS_INPUT
        return cls(low, high, b, b / 2, float(min(reward, MAX_ABS_INPUT)))

    def observation_problem(self, obs: np.ndarray, name: Callable[[int], str] | None = None) -> str | None:
        """None, or what is wrong with the first out-of-range entry (``obs`` finite, float64). ``name``:
        how entry i is called (default ``observation[i]``; ``observation['desired_goal'][1]`` for a JSON object)."""
        bad = np.flatnonzero((obs < self.obs_low) | (obs > self.obs_high))
        if not bad.size:
            return None
        i = int(bad[0])
        shown = name(i) if name is not None else f"observation[{i}]"
        return (f"{shown} = {float(obs[i])!r} is outside [{float(self.obs_low[i]):.6g}, {float(self.obs_high[i]):.6g}], "
                f"the range this model accepts (dataset mean ± {STATE_Z_MAX:g} standard deviations; GET /v1/models lists it)")

    def rtg_ok(self, rtg: float) -> bool:
        return abs(rtg) <= self.max_abs_rtg
