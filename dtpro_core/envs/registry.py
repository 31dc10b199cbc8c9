"""One lookup from a dataset id to its evaluation env, for every env family dtpro knows.

Evaluation, reference scores, export and ``dtpro drive`` all go through :func:`make_eval_env`, so a
policy is scored and served against the very env its dataset was made on. Torch-free.
"""

from __future__ import annotations

import gymnasium as gym


def is_known(dataset_id: str) -> bool:
    from dtpro_core.envs.locomotion import LOCOMOTION_DATASETS
    from dtpro_core.envs.maze2d import MAZE2D_DATASETS

    return dataset_id in MAZE2D_DATASETS or dataset_id in LOCOMOTION_DATASETS


def known_ids() -> list[str]:
    from dtpro_core.envs.locomotion import LOCOMOTION_DATASETS
    from dtpro_core.envs.maze2d import MAZE2D_DATASETS

    return sorted(MAZE2D_DATASETS) + sorted(LOCOMOTION_DATASETS)


def make_eval_env(dataset_id: str) -> gym.Env:
    from dtpro_core.envs.locomotion import LOCOMOTION_DATASETS

    if dataset_id in LOCOMOTION_DATASETS:
        from dtpro_core.envs.locomotion import make_eval_env as make_locomotion

        return make_locomotion(dataset_id)
    from dtpro_core.envs.maze2d import MAZE2D_DATASETS
    from dtpro_core.envs.maze2d import make_eval_env as make_maze

    if dataset_id in MAZE2D_DATASETS:
        return make_maze(dataset_id)
    raise KeyError(f"no evaluation env for dataset id {dataset_id!r}; known: {', '.join(known_ids())}")


def max_episode_steps(dataset_id: str) -> int:
    from dtpro_core.envs.locomotion import LOCOMOTION_DATASETS

    if dataset_id in LOCOMOTION_DATASETS:
        return LOCOMOTION_DATASETS[dataset_id].max_episode_steps
    from dtpro_core.envs.maze2d import get_spec

    return get_spec(dataset_id).max_episode_steps
