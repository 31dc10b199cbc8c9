"""Reference returns for normalized scores: D4RL's published ones and this project's measured ones.

Two kinds, always reported side by side and labelled (docs/datasets.md, "Scores"):

- **suite** references, so a score compares with papers: D4RL's ``REF_MIN_SCORE`` / ``REF_MAX_SCORE``
  (Farama-Foundation/D4RL, ``d4rl/infos.py``; the maze2d values also sit in the env registrations of
  ``d4rl/pointmaze/__init__.py``), or a Minari dataset's own ``ref_min_score`` / ``ref_max_score``
  from its metadata. D4RL's were measured on D4RL's envs (mujoco-py, ``*-v2`` / maze2d ``-v1``), not
  on ours, so a suite score is comparable with published numbers only as far as the envs agree.
- **dtpro's own** references for an evaluation env (docs/design.md, "Data and the normalized score"): measured here by a command on our env
  and stored with the generated dataset's sidecar; copied below for envs whose dataset a user may
  not have generated (a test checks the copy against the committed dataset cards).

Torch-free and gymnasium-free: the serving install and the driver may import it.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

# d4rl/infos.py, REF_MIN_SCORE / REF_MAX_SCORE. Maze2d: the -v1 datasets (the sparse ones are
# registered as maze2d-<maze>-v1 and shipped as maze2d-<maze>-sparse-v1.hdf5). Locomotion: every
# -v2 (and -v1) dataset of an env uses the env's '-random-v0' pair (the loop at the end of infos.py).
_D4RL_MAZE2D: dict[str, tuple[float, float]] = {
    "maze2d-umaze-v1": (23.85, 161.86),
    "maze2d-medium-v1": (13.13, 277.39),
    "maze2d-large-v1": (6.7, 273.99),
    "maze2d-umaze-dense-v1": (68.537689, 193.66285642381482),
    "maze2d-medium-dense-v1": (44.264742, 297.4552547777125),
    "maze2d-large-dense-v1": (30.569041, 303.4857382709002),
}
_D4RL_LOCOMOTION_RANDOM_V0: dict[str, tuple[float, float]] = {
    "hopper": (-20.272305, 3234.3),
    "walker2d": (1.629008, 4592.3),
    "halfcheetah": (-280.178953, 12135.0),
}
D4RL_LOCOMOTION_KINDS = ("random", "medium", "expert", "medium-replay", "full-replay", "medium-expert")

# dtpro's own references per evaluation env (docs/design.md), from the sidecars written by `dtpro data make`
# (maze: uniform-random policy / noise-free controller, 100 episodes, seed 2024; locomotion: a measured
# uniform-random policy on *-v5 / D4RL's REF_MAX). Envs missing here fall back to a generated dataset's
# sidecar in the data folder (training/data/env_resolution.py).
DTPRO_REF_SCORES: dict[str, tuple[float, float]] = {
    "maze2d-umaze-dense": (54.02504593111648, 223.67112686738867),
    "maze2d-medium-dense": (35.78478359769973, 430.9804577618158),
    "hopper": (16.288842666116462, 3234.3),
    "walker2d": (1.0157923268692708, 4592.3),
    "halfcheetah": (-280.2863859580172, 12135.0),
}


@dataclass(frozen=True)
class SuiteReference:
    """A reference pair as some suite published it, with where it came from."""

    suite: str  # "D4RL" or "Minari"
    name: str  # the suite's dataset name, e.g. "maze2d-umaze-dense-v1" or "D4RL/pointmaze/umaze-dense-v2"
    ref_min: float
    ref_max: float
    source: str  # e.g. "d4rl/infos.py" or "<folder>/data/metadata.json"

    def to_dict(self) -> dict[str, object]:
        return {"suite": self.suite, "name": self.name, "ref_min_score": self.ref_min,
                "ref_max_score": self.ref_max, "source": self.source}


_LOCO = re.compile(r"^(hopper|walker2d|halfcheetah)[-_](random|medium|expert|medium[-_]replay|full[-_]replay|medium[-_]expert)-v([012])$")


def d4rl_reference(name: str) -> SuiteReference | None:
    """D4RL's references for a D4RL dataset name (``maze2d-umaze-dense-v1``, ``hopper-medium-v2``,
    or the download's file stem ``hopper_medium_replay-v2``); None for a name D4RL does not list."""
    if name in _D4RL_MAZE2D:
        lo, hi = _D4RL_MAZE2D[name]
        return SuiteReference("D4RL", name, lo, hi, "d4rl/infos.py")
    m = re.fullmatch(r"maze2d-(umaze|medium|large)-sparse-v1", name)
    if m:  # the sparse files' names; D4RL's registered id has no "-sparse"
        canon = f"maze2d-{m[1]}-v1"
        lo, hi = _D4RL_MAZE2D[canon]
        return SuiteReference("D4RL", canon, lo, hi, "d4rl/infos.py")
    m = _LOCO.fullmatch(name)
    if m:
        env, kind, version = m[1], m[2].replace("_", "-"), m[3]
        lo, hi = _D4RL_LOCOMOTION_RANDOM_V0[env]
        return SuiteReference("D4RL", f"{env}-{kind}-v{version}", lo, hi, "d4rl/infos.py")
    return None


def dtpro_reference(env_id: str) -> tuple[float, float] | None:
    """This project's committed references for an evaluation env id, or None."""
    return DTPRO_REF_SCORES.get(env_id)
