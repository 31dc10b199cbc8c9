"""Which evaluation env scores a dataset, decided from the data itself, and refused early if none.

Order (the first that applies wins; docs/datasets.md has the table):

1. ``--env`` (``TrainConfig.env``): an env id of :mod:`dtpro_core.envs.registry`;
2. dtpro's own sidecar: its ``dataset_id``;
3. a Minari folder: ``eval_env_spec`` if present, else ``env_spec`` (:func:`env_from_gym_spec`); a
   folder with neither falls back to its ``dataset_id`` as a Minari name;
4. the file's name as D4RL names its datasets (``maze2d-umaze-dense-v1``, ``hopper-medium-v2``,
   ``hopper_medium_replay-v2``) or a Minari id (``D4RL/pointmaze/umaze-dense-v2``);
5. the file's name as one of our dataset ids (``maze2d-umaze-dense.hdf5`` without its sidecar).

Anything else is a :class:`~dtpro_core.envs.registry.UnknownEnvError`: one line naming what was
found and how to name the env. :func:`check_against_env` then compares the data with the env
(observation/action widths; for locomotion files with ``infos/qpos``/``infos/qvel``, a replayed state).

Data read with ``--obs-keys`` (a dict observation's keys, concatenated: its metadata's
``observation_layout``) is evaluated on the same env observing those keys, flat: the env id becomes
``<env id>[<key>,...]`` (dtpro_core/observation.py), which :func:`~dtpro_core.envs.registry.make_eval_env`
builds, so evaluation (training/method/evaluate.py, which is handed only the id) shows the policy what the
data showed it. The references stay the env's own: the keys change what is observed, not the task.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dtpro_core.envs.registry import (
    UnknownEnvError,
    env_frame,
    env_from_gym_spec,
    env_from_suite_name,
    is_known,
    known_ids,
    observes_dict,
)
from dtpro_core.observation import ObservationLayout, env_id_with_keys, split_env_id
from dtpro_core.reference_scores import SuiteReference, d4rl_reference, dtpro_reference
from training.data.dataset import OfflineDataset
from training.data.errors import DatasetError


@dataclass(frozen=True)
class EvalEnv:
    """The evaluation env of a dataset and where that answer came from."""

    env_id: str
    frame: str
    how: str  # one line, e.g. "Minari env_spec PointMaze_UMazeDense-v3"
    data_name: str  # what the data calls itself: our id, D4RL's name, Minari's dataset_id, or the file stem
    suite: SuiteReference | None = None
    notes: tuple[str, ...] = field(default_factory=tuple)
    # the data's dict-observation keys (--obs-keys); env_id then names them: maze2d-umaze-dense[observation,desired_goal]
    layout: ObservationLayout | None = None

    @property
    def base_env_id(self) -> str:
        """The env id without observation keys (what the bundle manifest's ``env_id`` holds)."""
        return split_env_id(self.env_id)[0]

    def to_dict(self) -> dict[str, Any]:
        return {"env_id": self.env_id, "frame": self.frame, "how": self.how, "data_name": self.data_name,
                "notes": list(self.notes), **({"suite_reference": self.suite.to_dict()} if self.suite else {}),
                **({"observation_layout": self.layout.to_json()} if self.layout is not None else {})}


def _spec(meta: dict[str, Any], key: str) -> dict[str, Any] | None:
    raw = meta.get(key)
    if raw is None:
        return None
    if isinstance(raw, str):
        try:
            raw = json.loads(raw)
        except json.JSONDecodeError as exc:
            raise DatasetError(str(meta.get("metadata_file", "metadata.json")), key, f"not valid JSON ({exc})") from None
    if not isinstance(raw, dict):
        raise DatasetError(str(meta.get("metadata_file", "metadata.json")), key, "expected a gymnasium EnvSpec object")
    return raw


def _minari_suite(ds: OfflineDataset, name: str) -> SuiteReference | None:
    lo, hi = ds.metadata.get("ref_min_score"), ds.metadata.get("ref_max_score")
    if lo is None or hi is None:
        return None
    return SuiteReference("Minari", name, float(lo), float(hi), str(ds.metadata.get("metadata_file", ds.source)))


def _stem(source: str) -> str:
    p = Path(source)
    return p.stem if p.suffix in (".hdf5", ".h5") else p.name


def resolve_eval_env(ds: OfflineDataset, override: str | None = None) -> EvalEnv:
    """The evaluation env of ``ds`` (see the module's docstring). Raises :class:`UnknownEnvError`."""
    if override and ("[" in override or "]" in override):
        raise UnknownEnvError(f"--env {override}: give the env id alone (e.g. {override.split('[')[0]}); the observation "
                              "keys come from --obs-keys")
    ev = _resolve(ds, override)
    raw = ds.metadata.get("observation_layout")
    if raw is None:
        return ev
    layout = ObservationLayout.from_json(raw)
    if not observes_dict(ev.env_id):
        raise UnknownEnvError(f"{ds.source}: --obs-keys {','.join(layout.keys)}: the evaluation env {ev.env_id} ({ev.how}) "
                              "observes a flat vector, not a dict; --obs-keys applies to dict-observation envs (maze2d-*)")
    return EvalEnv(env_id_with_keys(ev.env_id, layout.keys), ev.frame, ev.how, ev.data_name, ev.suite,
                   (*ev.notes, f"the policy observes {layout.describe()} of the env's dict observation (--obs-keys)"), layout)


def _resolve(ds: OfflineDataset, override: str | None) -> EvalEnv:
    meta, src = ds.metadata, ds.source
    fmt = meta.get("format")
    stem = _stem(src)
    data_name = str(meta.get("dataset_id") or stem)
    suite = _minari_suite(ds, data_name) if fmt == "minari" else d4rl_reference(stem)
    if override:
        if not is_known(override):
            raise UnknownEnvError(f"--env {override}: no such evaluation env; known: {', '.join(known_ids())}")
        return EvalEnv(override, env_frame(override), "--env", data_name, suite)
    if fmt != "minari" and is_known(str(meta.get("dataset_id", ""))):
        did = str(meta["dataset_id"])
        return EvalEnv(did, env_frame(did), f"sidecar dataset_id {did}", data_name, suite)
    if fmt == "minari":
        if "metadata_file" not in meta:
            raise UnknownEnvError(f"{src}: Minari folder without metadata.json (looked for data/metadata.json and "
                                  "metadata.json), so the env it was recorded on is unknown; name one with --env")
        for key in ("eval_env_spec", "env_spec"):
            spec = _spec(meta, key)
            if spec is not None:
                env_id, notes = env_from_gym_spec(spec, f"{src}: {key}")
                return EvalEnv(env_id, env_frame(env_id), f"Minari {key} {spec.get('id')}", data_name, suite, tuple(notes))
        env_id = env_from_suite_name(data_name)
        if env_id is None:
            raise UnknownEnvError(f"{src}: Minari metadata has no env_spec and its dataset_id {data_name!r} is not a "
                                  "Minari id dtpro knows; name the env with --env")
        return EvalEnv(env_id, env_frame(env_id), f"Minari dataset_id {data_name}", data_name, suite)
    env_id = env_from_suite_name(stem)
    if env_id is not None:
        return EvalEnv(env_id, env_frame(env_id), f"D4RL dataset name {stem}", data_name, suite)
    if is_known(stem):
        return EvalEnv(stem, env_frame(stem), f"file name {stem}", data_name, suite)
    raise UnknownEnvError(
        f"{src}: cannot tell which env it was recorded on (no dtpro sidecar, no Minari env_spec, and {stem!r} is "
        "neither a D4RL dataset name such as maze2d-umaze-dense-v1 / hopper-medium-v2 nor a dtpro dataset id); "
        f"name the env with --env, one of: {', '.join(known_ids())}"
    )


def check_against_env(ds: OfflineDataset, ev: EvalEnv) -> dict[str, Any]:
    """Refuse data that the env cannot have produced: widths, and a replayed state where the file
    keeps one. Returns what was checked (for the run's record)."""
    from dtpro_core.envs.registry import make_eval_env

    env = make_eval_env(ev.env_id)
    try:
        obs_dim = int(np.prod(env.observation_space.shape))
        act_dim = int(np.prod(env.action_space.shape))
        env_layout = getattr(env, "layout", None)  # FlatKeysObservation: the widths of the env's own keys
        if ev.layout is not None and env_layout is not None:
            for key, have, want in zip(ev.layout.keys, ev.layout.dims, env_layout.dims):
                if have != want:
                    raise DatasetError(ds.source, f"observations/{key}", f"wrong dims for env {ev.env_id} ({ev.how}): the data's "
                                       f"{key!r} has {have} values, the env's {want}")
        if ds.obs_dim != obs_dim or ds.act_dim != act_dim:
            raise DatasetError(ds.source, "observations", f"wrong dims for env {ev.env_id} ({ev.how}): the data has obs "
                               f"{ds.obs_dim} / act {ds.act_dim}, the env {obs_dim} / {act_dim}; name the right env with --env")
        checked: dict[str, Any] = {"obs_dim": obs_dim, "act_dim": act_dim}
        if ev.layout is not None:
            checked["observation_layout"] = ev.layout.to_json()
        if not ev.env_id.startswith("maze2d-") and Path(ds.source).is_file():
            replay = _replay_states(ds, env)
            if replay is not None:
                checked["replayed_states"] = replay
        return checked
    finally:
        env.close()


def _replay_states(ds: OfflineDataset, env: Any, n: int = 8) -> int | None:
    """Set the env to the file's ``infos/qpos``/``infos/qvel`` at ``n`` rows and compare its
    observation with the file's (D4RL's locomotion files keep both). None when the file has no state."""
    import h5py

    with h5py.File(ds.source, "r") as f:
        if "infos/qpos" not in f or "infos/qvel" not in f:
            return None
        rows = np.linspace(0, ds.n_steps - 1, num=min(n, ds.n_steps)).astype(int)
        qpos, qvel = f["infos/qpos"][rows.tolist()], f["infos/qvel"][rows.tolist()]
    base = env.unwrapped
    env.reset(seed=0)
    if qpos.shape[1] != base.model.nq or qvel.shape[1] != base.model.nv:
        raise DatasetError(ds.source, "infos/qpos", f"wrong dims: qpos {qpos.shape[1]} / qvel {qvel.shape[1]}, "
                           f"the env's model has {base.model.nq} / {base.model.nv}")
    for row, qp, qv in zip(rows, qpos, qvel):
        base.set_state(qp.astype(np.float64), qv.astype(np.float64))
        obs = np.asarray(base._get_obs(), dtype=np.float64)
        err = float(np.abs(obs - ds.observations[row]).max())
        if err > 1e-3:
            raise DatasetError(ds.source, "observations", f"row {row} is not the env's observation of its infos/qpos, "
                               f"infos/qvel (max difference {err:.4g}): not this env's observation layout")
    return int(rows.size)


def dtpro_refs(env_id: str, data_dir: str | Path = "datasets", compute: bool = False) -> tuple[float, float] | None:
    """This project's own references for an env: committed (dtpro_core/reference_scores.py), else the
    sidecar of a dataset generated for that env in ``data_dir``, else (maze2d, ``compute``) measured
    now with the command's protocol (``training.datagen.maze2d.compute_reference_scores``, 100
    episodes, seconds) and cached in ``<data_dir>/.reference_scores/<env_id>.json``. Observation keys
    (``env[key,...]``) share the env's references: same task, same rewards, only what the policy sees differs."""
    env_id = split_env_id(env_id)[0]
    refs = dtpro_reference(env_id)
    if refs is not None:
        return refs
    cache = Path(data_dir) / ".reference_scores" / f"{env_id}.json"
    for side in (Path(data_dir) / f"{env_id}.json", cache):
        if side.is_file():
            meta = json.loads(side.read_text())
            if meta.get("ref_min_score") is not None and meta.get("ref_max_score") is not None:
                return float(meta["ref_min_score"]), float(meta["ref_max_score"])
    if compute and env_id.startswith("maze2d-"):
        from training.datagen.maze2d import compute_reference_scores

        ref = compute_reference_scores(env_id)
        cache.parent.mkdir(parents=True, exist_ok=True)
        cache.write_text(json.dumps(ref, indent=2, sort_keys=True) + "\n")
        return float(ref["ref_min_score"]), float(ref["ref_max_score"])
    return None
