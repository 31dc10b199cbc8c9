"""The loaded policy bundles: discovery in a folder, the default model, warm-up, one step's inference.

A model is named by its bundle folder (``exported_models/<name>/``), which is unique by construction.
:meth:`LoadedModel.infer` is the only place the server touches onnxruntime; it is synchronous and
thread-safe (onnxruntime sessions allow concurrent ``run`` calls), so the app runs it in a thread
pool and the event loop stays free.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dtpro_core.bundle import MANIFEST, Bundle, BundleError, load_bundle, verify_bundle
from dtpro_core.context_window import ContextRing
from dtpro_core.errors import UserError
from dtpro_core.manifest import Manifest
from dtpro_core.observation import ObservationLayout
from serving.bounds import ModelBounds
from serving.errors import ApiError, ErrorCode
from serving.schemas import ModelInfo


class RegistryError(UserError, RuntimeError):
    """The models folder cannot be served (missing, empty, a bad bundle, unknown default): the user's to fix,
    so ``dtpro serve`` prints it as its one ``error:`` line and exits 2 (dtpro_cli/main.py)."""


# A models folder may name its own default in this file (one bundle name, one line; ``#`` comments and blank
# lines ignored), so that adding a bundle never silently changes which model a request without a name gets.
DEFAULT_MODEL_FILE = "default_model.txt"


def _default_from_file(root: Path) -> str | None:
    """The bundle name written in ``root/default_model.txt``; None if there is no such file."""
    path = root / DEFAULT_MODEL_FILE
    if not path.is_file():
        return None
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise RegistryError(f"{path}: cannot be read as UTF-8 text ({exc})") from None
    lines = [ln.strip() for ln in text.splitlines() if ln.strip() and not ln.strip().startswith("#")]
    if len(lines) != 1:
        raise RegistryError(f"{path}: must hold exactly one bundle name (found {len(lines)} non-comment lines)")
    return lines[0]


def _float_or_none(v: object) -> float | None:
    if isinstance(v, bool) or not isinstance(v, int | float):
        return None
    return float(v) if math.isfinite(v) else None


@dataclass
class LoadedModel:
    name: str
    bundle: Bundle
    action_low: np.ndarray  # float32, as the env's action space holds them
    action_high: np.ndarray
    bounds: ModelBounds = field(init=False)  # what a step or create may send (serving/bounds.py)
    # the keys a step may send its observation as (an object), None: a list only (dtpro_core/observation.py)
    layout: ObservationLayout | None = field(init=False)

    def __post_init__(self) -> None:
        self.bounds = ModelBounds.of(self.bundle.manifest)
        self.layout = self.bundle.manifest.layout()

    @classmethod
    def load(cls, folder: Path, intra_op_threads: int = 1) -> LoadedModel:
        b = load_bundle(folder, intra_op_threads=intra_op_threads)
        m = b.manifest
        return cls(folder.name, b, np.asarray(m.action_low, np.float32), np.asarray(m.action_high, np.float32))

    @property
    def manifest(self) -> Manifest:
        return self.bundle.manifest

    @property
    def plan_width(self) -> int:
        """Width of the window's plan slot: plain-DT bundles keep a 1-wide, always-zero slot."""
        return max(self.manifest.plan_dim, 1)

    def new_ring(self) -> ContextRing:
        m = self.manifest
        return ContextRing(m.context_length, m.obs_dim, m.act_dim, self.plan_width)

    def clamp_timestep(self, t: int) -> int:
        return min(t, self.manifest.max_timestep - 1)

    def infer(self, ring: ContextRing, state_norm: np.ndarray, rtg_scaled: np.float32, timestep: int) -> tuple[np.ndarray, np.ndarray]:
        """One step as :func:`dtpro_core.rollout.run_episodes` takes it, at batch 1, without changing ``ring``.

        Returns ``(z_t, a_t)``: the fresh latent plan (zeros for plain DT) and the clipped action.
        """
        if self.manifest.plan_dim:
            z = self.bundle.plan(state_norm[None, :], np.full((1, 1), rtg_scaled, np.float32),
                                 np.full(1, timestep, np.int64))[0]
        else:
            z = np.zeros(self.plan_width, np.float32)
        window = ring.window_with(float(rtg_scaled), state_norm, z, timestep)
        action = self.bundle.act(**window)[0]
        return z, np.clip(action, self.action_low, self.action_high).astype(np.float32)

    def warm_up(self, runs: int) -> None:
        """Run the graphs a few times (onnxruntime allocates and picks kernels on the first calls)."""
        m = self.manifest
        ring = self.new_ring()
        state = np.zeros(m.obs_dim, np.float32)
        rtg = np.float32(self.bundle.scale_rtg(m.default_target_return))
        for t in range(runs):
            z, a = self.infer(ring, state, rtg, t)
            ring.push(float(rtg), state, z, t)
            ring.set_last_action(a)

    def info(self, is_default: bool) -> ModelInfo:
        m = self.manifest
        ev = m.evaluation or {}
        return ModelInfo(
            name=self.name, version=m.version, method=m.method, env_id=m.env_id, dataset_id=m.dataset_id,
            obs_dim=m.obs_dim, observation_layout=m.observation_layout, act_dim=m.act_dim, plan_dim=m.plan_dim,
            context_length=m.context_length,
            max_episode_steps=m.max_episode_steps, max_timestep=m.max_timestep,
            default_target_return=m.default_target_return, reward_scale=m.reward_scale, rtg_scale=m.rtg_scale,
            action_low=list(m.action_low), action_high=list(m.action_high),
            observation_low=self.bounds.obs_low.tolist(), observation_high=self.bounds.obs_high.tolist(),
            max_abs_target_return=self.bounds.max_abs_target, max_abs_reward=self.bounds.max_abs_reward,
            max_abs_returns_to_go=self.bounds.max_abs_rtg,
            ref_min_score=_float_or_none(ev.get("ref_min_score")), ref_max_score=_float_or_none(ev.get("ref_max_score")),
            normalized_score_mean=_float_or_none(ev.get("normalized_score_mean")), is_default=is_default,
        )


class ModelRegistry:
    def __init__(self, models: dict[str, LoadedModel], default: str) -> None:
        if default not in models:
            raise RegistryError(f"default model {default!r} is not among the loaded models {sorted(models)}")
        self.models, self.default = models, default

    @staticmethod
    def discover(models_dir: Path, default: str | None = None) -> tuple[list[Path], str]:
        """The bundle folders of ``models_dir`` (sorted) and the default's name; cheap (no ONNX loaded).

        The default is, first found: ``default`` (the ``default_model`` setting), the name in the folder's
        ``default_model.txt``, the first bundle by name (the only one, in a folder of one).
        :class:`RegistryError` if the folder is missing or has no bundle, or the default is not among them.
        """
        root = Path(models_dir)
        if not root.is_dir():
            raise RegistryError(f"models dir {root} does not exist (set --models-dir or DTPRO_MODELS_DIR)")
        folders = sorted(p for p in root.iterdir() if p.is_dir() and (p / MANIFEST).is_file())
        if not folders:
            raise RegistryError(f"no policy bundles (subfolders with {MANIFEST}) in {root}")
        names = [p.name for p in folders]
        if default is not None and default not in names:
            raise RegistryError(f"default model {default!r} is not among the bundles in {root}: {names}")
        if default is None:
            default = _default_from_file(root)
            if default is not None and default not in names:
                raise RegistryError(f"{root / DEFAULT_MODEL_FILE} names {default!r}, which is not among the bundles "
                                    f"in {root}: {names}")
        return folders, default if default is not None else names[0]

    @classmethod
    def verify_dir(cls, models_dir: Path, default: str | None = None) -> None:
        """:meth:`discover`, then every bundle's manifest and file hashes (no ONNX loaded); :class:`RegistryError`."""
        folders, _ = cls.discover(models_dir, default)
        for folder in folders:
            try:
                verify_bundle(folder)
            except BundleError as exc:
                raise RegistryError(str(exc)) from exc

    @classmethod
    def load_dir(cls, models_dir: Path, default: str | None = None, intra_op_threads: int = 1) -> ModelRegistry:
        """Load every subfolder of ``models_dir`` that has a manifest.json; any bad bundle refuses the lot.

        Refusing (rather than skipping the bad one) is deliberate: a server that silently serves fewer
        models than its operator deployed fails later and further from the cause.
        """
        folders, default_name = cls.discover(models_dir, default)
        models: dict[str, LoadedModel] = {}
        for folder in folders:
            try:
                models[folder.name] = LoadedModel.load(folder, intra_op_threads)
            except BundleError as exc:
                raise RegistryError(str(exc)) from exc
        return cls(models, default_name)

    def get(self, name: str | None) -> LoadedModel:
        key = self.default if name is None else name
        model = self.models.get(key)
        if model is None:
            raise ApiError(ErrorCode.model_not_found, f"no model named {key!r}; loaded: {', '.join(sorted(self.models))}")
        return model

    def warm_up(self, runs: int) -> None:
        for m in self.models.values():
            m.warm_up(runs)

    def infos(self) -> list[ModelInfo]:
        return [m.info(name == self.default) for name, m in sorted(self.models.items())]
