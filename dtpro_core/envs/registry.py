"""One lookup from an evaluation-env id to its env, for every env family dtpro knows.

Evaluation, reference scores, export and ``dtpro drive`` all go through :func:`make_eval_env`, so a
policy is scored and served against the very env its dataset was made on. An env id is a dtpro
dataset id (``maze2d-umaze-dense``, ``hopper-medium``, ...) or a locomotion env name (``hopper``,
``walker2d``, ``halfcheetah``: the plain ``*-v5`` env, for data that is not one of our datasets).

An id may name observation keys, ``maze2d-umaze-dense[observation,desired_goal]``: the env then
observes gymnasium-robotics' dict and shows the policy those keys' values laid end to end
(:class:`FlatKeysObservation`, by :func:`dtpro_core.observation.flatten_observation`, the function the
driver and the server use), for policies trained on dict data with ``--obs-keys``. Only the maze2d
envs observe a dict.

Also here, because the driver and the server need them without training: the observation *frame*
of each env (:func:`env_frame`, written into the bundle manifest), and the mapping from the names
other producers give their data to our env ids: a Minari ``env_spec`` (:func:`env_from_gym_spec`),
a D4RL dataset name or a Minari dataset id (:func:`env_from_suite_name`). Torch-free.
"""

from __future__ import annotations

import re
from typing import Any

import gymnasium as gym
import numpy as np

from dtpro_core.errors import UserError
from dtpro_core.observation import ObservationLayout, flatten_observation, split_env_id

# The observation frame of each env family: what a coordinate in an observation means. A policy may
# only be served on an env of the frame it was trained in (the manifest's ``env_frame``).
FRAME_POINTMAZE = "gymnasium-robotics-pointmaze"  # maze centred on the origin, x = column, y = up
FRAME_MUJOCO_V5 = "gymnasium-mujoco-v5"  # D4RL's locomotion layout: positions (without x), then velocities
FRAME_D4RL_MAZE2D = "d4rl-maze2d-mujoco-py"  # D4RL's maze2d files: cell (i, j) at qpos (i, j)

LOCOMOTION_ENV_IDS = ("hopper", "walker2d", "halfcheetah")


class UnknownEnvError(UserError, KeyError):
    """An env id, env_spec or dataset name that dtpro has no evaluation env for."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0])


def _split(env_id: str) -> tuple[str, tuple[str, ...] | None]:
    try:
        return split_env_id(env_id)
    except ValueError as exc:
        raise UnknownEnvError(str(exc)) from None


def is_known(env_id: str) -> bool:
    """Whether dtpro has this evaluation env; an id with observation keys counts when its env observes a dict."""
    from dtpro_core.envs.locomotion import LOCOMOTION_DATASETS
    from dtpro_core.envs.maze2d import MAZE2D_DATASETS

    try:
        base, keys = split_env_id(env_id)
    except ValueError:
        return False
    if keys is not None:
        return base in MAZE2D_DATASETS
    return base in MAZE2D_DATASETS or base in LOCOMOTION_DATASETS or base in LOCOMOTION_ENV_IDS


def observes_dict(env_id: str) -> bool:
    """Whether the env behind ``env_id`` observes a dict (gymnasium-robotics' PointMaze: the maze2d envs)."""
    from dtpro_core.envs.maze2d import MAZE2D_DATASETS

    return _split(env_id)[0] in MAZE2D_DATASETS


def known_ids() -> list[str]:
    from dtpro_core.envs.locomotion import LOCOMOTION_DATASETS
    from dtpro_core.envs.maze2d import MAZE2D_DATASETS

    return sorted(MAZE2D_DATASETS) + list(LOCOMOTION_ENV_IDS) + sorted(LOCOMOTION_DATASETS)


def _unknown(env_id: str) -> UnknownEnvError:
    return UnknownEnvError(f"no evaluation env for dataset id {env_id!r}; known: {', '.join(known_ids())}")


class FlatKeysObservation(gym.ObservationWrapper):
    """A dict-observing env shown to the policy as the flat vector of ``layout``'s keys
    (:func:`dtpro_core.observation.flatten_observation`); the widths are the env's own."""

    def __init__(self, env: gym.Env, keys: tuple[str, ...], where: str) -> None:
        super().__init__(env)
        space = env.observation_space
        if not isinstance(space, gym.spaces.Dict):
            raise UnknownEnvError(f"{where}: this env observes a flat {type(space).__name__}, not a dict; observation keys apply "
                                  "only to dict-observation envs (maze2d-*)")
        missing = [k for k in keys if k not in space.spaces]
        if missing:
            raise UnknownEnvError(f"{where}: the env's dict observation has no key {missing[0]!r} (it has "
                                  f"{', '.join(space.spaces)})")
        self.layout = ObservationLayout.of((k, int(np.prod(space[k].shape))) for k in keys)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(self.layout.obs_dim,), dtype=np.float32)

    def observation(self, observation: dict[str, np.ndarray]) -> np.ndarray:
        return flatten_observation(observation, self.layout)


def make_eval_env(env_id: str, dict_observation: bool = False) -> gym.Env:
    """The evaluation env of ``env_id``; with observation keys (``maze2d-umaze-dense[observation,desired_goal]``)
    it observes those keys of the env's dict, flat. ``dict_observation``: the dict itself (maze2d only),
    for a client that flattens it, or sends it as it is, by a bundle's layout (``dtpro drive``)."""
    base, keys = _split(env_id)
    if keys is not None or dict_observation:
        if not observes_dict(base):
            what = f"observation keys {list(keys)}" if keys is not None else "a dict observation"
            if not is_known(base):
                raise _unknown(base)
            raise UnknownEnvError(f"env {base} observes a flat vector, so {what} cannot apply; observation keys "
                                  "(--obs-keys) apply only to dict-observation envs (maze2d-*)")
        from dtpro_core.envs.maze2d import make_eval_env as make_maze

        env = make_maze(base, dict_observation=True)
        if keys is None:
            return env
        try:
            return FlatKeysObservation(env, keys, f"env {env_id}")
        except UnknownEnvError:
            env.close()
            raise
    return _make_flat(env_id)


def _make_flat(env_id: str) -> gym.Env:
    from dtpro_core.envs.locomotion import LOCOMOTION_DATASETS, LOCOMOTION_ENVS, MAX_EPISODE_STEPS

    if env_id in LOCOMOTION_DATASETS:
        from dtpro_core.envs.locomotion import make_eval_env as make_locomotion

        return make_locomotion(env_id)
    if env_id in LOCOMOTION_ENV_IDS:
        return gym.make(LOCOMOTION_ENVS[env_id], max_episode_steps=MAX_EPISODE_STEPS)
    from dtpro_core.envs.maze2d import MAZE2D_DATASETS
    from dtpro_core.envs.maze2d import make_eval_env as make_maze

    if env_id in MAZE2D_DATASETS:
        return make_maze(env_id)
    raise _unknown(env_id)


def max_episode_steps(env_id: str) -> int:
    from dtpro_core.envs.locomotion import LOCOMOTION_DATASETS, MAX_EPISODE_STEPS

    env_id = _split(env_id)[0]  # the keys change what is observed, not the horizon
    if env_id in LOCOMOTION_DATASETS:
        return LOCOMOTION_DATASETS[env_id].max_episode_steps
    if env_id in LOCOMOTION_ENV_IDS:
        return MAX_EPISODE_STEPS
    from dtpro_core.envs.maze2d import MAZE2D_DATASETS

    if env_id in MAZE2D_DATASETS:
        return MAZE2D_DATASETS[env_id].max_episode_steps
    raise _unknown(env_id)


def env_frame(env_id: str) -> str:
    """The observation frame of an evaluation env (see the FRAME_* constants; observation keys keep the env's)."""
    if not is_known(env_id):
        raise _unknown(env_id)
    return FRAME_POINTMAZE if _split(env_id)[0].startswith("maze2d-") else FRAME_MUJOCO_V5


# --------------------------------------------------------------------------- names of other producers
_POINTMAZE_ID = re.compile(r"^PointMaze_(UMaze|Medium|Large)(Dense)?-v3$")
_POINTMAZE_NAMES = {"UMaze": "umaze", "Medium": "medium", "Large": "large"}
_MUJOCO_ID = re.compile(r"^(Hopper|Walker2d|HalfCheetah)-v[2-5]$")


def _maze_walls(maze_map: list[list[Any]]) -> list[list[bool]]:
    return [[cell == 1 or cell == "1" for cell in row] for row in maze_map]


def env_from_gym_spec(spec: dict[str, Any], where: str = "env_spec") -> tuple[str, list[str]]:
    """The dtpro env id for a gymnasium ``EnvSpec`` as Minari stores it (a dict: id, kwargs, ...),
    and notes on what of the spec our env does not reproduce. Raises :class:`UnknownEnvError`.

    PointMaze ``*-v3`` with a D4RL layout → ``maze2d-<maze>-<reward>``: the walls must be the layout's,
    and a goal cell, if the map fixes one ("g"), must be D4RL's (our evaluation goal). Gym-MuJoCo
    ``Hopper/Walker2d/HalfCheetah-v2..v5`` → ``hopper`` etc. (our ``*-v5``), only with default kwargs:
    any other kwarg would change the env's reward or observation.
    """
    from dtpro_core.envs.maze2d import MAZE2D_DATASETS

    gym_id = str(spec.get("id") or "")
    kwargs = dict(spec.get("kwargs") or {})
    if not gym_id:
        raise UnknownEnvError(f"{where} has no env id")
    m = _POINTMAZE_ID.match(gym_id)
    if m:
        maze = _POINTMAZE_NAMES[m[1]]
        reward = str(kwargs.get("reward_type") or ("dense" if m[2] else "sparse"))
        env_id = f"maze2d-{maze}-{reward}"
        if env_id not in MAZE2D_DATASETS:
            raise UnknownEnvError(f"{where} {gym_id}: reward_type {reward!r} is neither 'dense' nor 'sparse'")
        mspec = MAZE2D_DATASETS[env_id]
        notes: list[str] = []
        maze_map = kwargs.get("maze_map")
        if maze_map is not None:
            if _maze_walls(maze_map) != _maze_walls(mspec.maze_map()):
                raise UnknownEnvError(f"{where} {gym_id}: its maze_map is not D4RL's {maze} layout, "
                                      "and dtpro evaluates maze2d only on D4RL's layouts")
            goals = [(i, j) for i, row in enumerate(maze_map) for j, c in enumerate(row) if c in ("g", "c")]
            if len(goals) == 1 and goals[0] != mspec.goal_cell:
                raise UnknownEnvError(f"{where} {gym_id}: its goal cell is {goals[0]}, but dtpro's {env_id} "
                                      f"evaluates at D4RL's fixed goal {mspec.goal_cell}; pass --env {env_id} to "
                                      "evaluate there anyway")
            if len(goals) != 1:
                notes.append(f"{where} samples goals at random; evaluated at D4RL's fixed goal cell {mspec.goal_cell}")
        else:
            notes.append(f"{where} has no maze_map (a random goal per reset); evaluated at D4RL's fixed goal cell "
                         f"{mspec.goal_cell}")
        return env_id, notes
    m = _MUJOCO_ID.match(gym_id)
    if m:
        if kwargs:
            raise UnknownEnvError(f"{where} {gym_id} has kwargs {sorted(kwargs)}, which change its reward or "
                                  "observation; dtpro evaluates only the default env (pass --env to force one)")
        env_id = m[1].lower()
        notes = [] if gym_id.endswith("-v5") else [f"{where} names {gym_id}; evaluated on {m[1]}-v5 (same observation layout)"]
        return env_id, notes
    if gym_id not in gym.registry:
        raise UnknownEnvError(f"{where} names env {gym_id!r}, which gymnasium does not know (is its package "
                              "installed?), and dtpro has no evaluation env for it; name one with --env")
    raise UnknownEnvError(f"{where} names env {gym_id!r}; dtpro has no evaluation env for it (it evaluates PointMaze "
                          "UMaze/Medium/Large and Hopper/Walker2d/HalfCheetah); name one with --env")


_D4RL_MAZE = re.compile(r"^maze2d-(umaze|medium|large)(?:-(dense|sparse))?-v1$")
_D4RL_LOCO = re.compile(r"^(hopper|walker2d|halfcheetah)[-_](random|medium|expert|medium[-_]replay|full[-_]replay|medium[-_]expert)-v[012]$")
_MINARI_MAZE = re.compile(r"^(?:D4RL/)?pointmaze/(umaze|medium|large)(-dense)?-v\d+$")
_MINARI_LOCO = re.compile(r"^mujoco/(hopper|walker2d|halfcheetah)/([a-z-]+)-v\d+$")


def is_d4rl_maze2d_name(name: str) -> bool:
    return bool(_D4RL_MAZE.match(name))


def env_from_suite_name(name: str) -> str | None:
    """Our env id for a D4RL dataset name (``maze2d-umaze-dense-v1``, ``hopper-medium-v2``,
    ``hopper_medium_replay-v2``) or a Minari dataset id (``D4RL/pointmaze/umaze-dense-v2``,
    ``mujoco/hopper/medium-v0``); None for any other name."""
    m = _D4RL_MAZE.match(name)
    if m:
        return f"maze2d-{m[1]}-{m[2] or 'sparse'}"  # D4RL's maze2d-<maze>-v1 is the sparse one
    m = _D4RL_LOCO.match(name)
    if m:
        return m[1]
    m = _MINARI_MAZE.match(name)
    if m:
        return f"maze2d-{m[1]}-{'dense' if m[2] else 'sparse'}"
    m = _MINARI_LOCO.match(name)
    if m:
        return m[1]
    return None


def dataset_id_from_suite_name(name: str) -> tuple[str, str] | None:
    """Our dataset id for a D4RL dataset name or a Minari dataset id (the same names
    :func:`env_from_suite_name` knows), with the suite that names it: ``hopper-medium-v2`` and
    ``hopper_medium-v2`` → ("hopper-medium", "D4RL"), ``maze2d-umaze-v1`` → ("maze2d-umaze-sparse",
    "D4RL"), ``mujoco/hopper/medium-v0`` → ("hopper-medium", "Minari"), ``D4RL/pointmaze/umaze-dense-v2``
    → ("maze2d-umaze-dense", "Minari"); None for any other name. The version is dropped: one id per kind."""
    m = _D4RL_MAZE.match(name)
    if m:
        return f"maze2d-{m[1]}-{m[2] or 'sparse'}", "D4RL"
    m = _D4RL_LOCO.match(name)
    if m:
        return f"{m[1]}-{m[2].replace('_', '-')}", "D4RL"
    m = _MINARI_MAZE.match(name)
    if m:
        return f"maze2d-{m[1]}-{'dense' if m[2] else 'sparse'}", "Minari"
    m = _MINARI_LOCO.match(name)
    if m:
        return f"{m[1]}-{m[2]}", "Minari"
    return None
