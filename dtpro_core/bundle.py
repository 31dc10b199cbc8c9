"""Load a policy bundle with onnxruntime only (no torch), refusing anything inconsistent.

Checks, in order, each failure a :class:`BundleError` naming the bundle and what is wrong:
the folder and ``manifest.json`` exist and parse; the manifest has every field with the right type
(pydantic); every listed file exists and its sha256 matches; onnxruntime can open it; the graph's
input and output names and static dims match the manifest.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import onnxruntime as ort
from pydantic import ValidationError

from dtpro_core.errors import UserError
from dtpro_core.features import Normalizer, PlanStandardizer
from dtpro_core.manifest import Manifest, OnnxFile

MANIFEST = "manifest.json"


class BundleError(UserError, RuntimeError):
    """A bundle that cannot be served as it is (missing, edited, inconsistent): the message says which file."""

    def __init__(self, bundle: str | Path, problem: str) -> None:
        self.bundle, self.problem = str(bundle), problem
        super().__init__(f"bundle {bundle}: {problem}")


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def read_manifest(folder: str | Path) -> Manifest:
    root = Path(folder)
    if not root.is_dir():
        raise BundleError(root, "no such folder")
    mpath = root / MANIFEST
    if not mpath.is_file():
        raise BundleError(root, f"{MANIFEST} is missing")
    try:
        raw = json.loads(mpath.read_text())
    except json.JSONDecodeError as exc:
        raise BundleError(root, f"{MANIFEST} is not valid JSON ({exc})") from exc
    try:
        return Manifest.model_validate(raw)
    except ValidationError as exc:
        issues = "; ".join(
            f"{'.'.join(str(p) for p in e['loc']) or '<root>'}: {e['msg']}" for e in exc.errors()
        )
        raise BundleError(root, f"{MANIFEST} is invalid: {issues}") from exc


def session_options(intra_op_threads: int = 1, inter_op_threads: int = 1) -> ort.SessionOptions:
    so = ort.SessionOptions()
    so.intra_op_num_threads = intra_op_threads
    so.inter_op_num_threads = inter_op_threads
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    return so


def _check_file(root: Path, spec: OnnxFile) -> Path:
    path = root / spec.file
    if not path.is_file():
        raise BundleError(root, f"{spec.file} is listed in the manifest but missing")
    digest = sha256_file(path)
    if digest != spec.sha256:
        raise BundleError(root, f"{spec.file} sha256 {digest[:12]}… does not match the manifest's {spec.sha256[:12]}… (edited or corrupt)")
    return path


def verify_bundle(folder: str | Path, include_decoder: bool = False) -> Manifest:
    """The manifest parses and each file :func:`load_bundle` would open is there with its sha256.

    Cheap (hashes, no onnxruntime session): ``dtpro serve`` runs it before starting the server, so a
    tampered bundle is one line and exit 2 instead of a failed startup logged from inside uvicorn.
    """
    root = Path(folder)
    m = read_manifest(root)
    for spec in (m.policy, m.plan_encoder, m.plan_decoder if include_decoder else None):
        if spec is not None:
            _check_file(root, spec)
    return m


def _open(root: Path, spec: OnnxFile, so: ort.SessionOptions) -> ort.InferenceSession:
    path = _check_file(root, spec)
    try:
        sess = ort.InferenceSession(str(path), sess_options=so, providers=["CPUExecutionProvider"])
    except Exception as exc:  # onnxruntime raises several private exception types
        raise BundleError(root, f"{spec.file} cannot be loaded by onnxruntime ({exc})") from exc
    got_in = [(i.name, i.shape) for i in sess.get_inputs()]
    want_in = [t.name for t in spec.inputs]
    if [n for n, _ in got_in] != want_in:
        raise BundleError(root, f"{spec.file} inputs {[n for n, _ in got_in]} differ from the manifest's {want_in}")
    for (name, shape), t in zip(got_in, spec.inputs):
        static = [d for d in t.shape if isinstance(d, int)]
        got_static = [d for d in shape if isinstance(d, int)]
        if static != got_static:
            raise BundleError(root, f"{spec.file} input {name} has shape {shape}, manifest says {t.shape}")
    got_out = [o.name for o in sess.get_outputs()]
    if got_out != [t.name for t in spec.outputs]:
        raise BundleError(root, f"{spec.file} outputs {got_out} differ from the manifest's {[t.name for t in spec.outputs]}")
    return sess


@dataclass
class Bundle:
    """A loaded, verified bundle; ``plan``/``act`` make it an Actor for :mod:`dtpro_core.rollout`."""

    path: Path
    manifest: Manifest
    policy: ort.InferenceSession
    encoder: ort.InferenceSession | None
    decoder: ort.InferenceSession | None
    # the manifest's unit conversions, built once here rather than from its lists on every step
    normalizer: Normalizer = field(init=False, repr=False)
    # z standardization (None: a bundle from before it, whose policy was trained on the raw z)
    plan_standardizer: PlanStandardizer | None = field(init=False, default=None, repr=False)

    def __post_init__(self) -> None:
        m = self.manifest
        self.normalizer = Normalizer(np.asarray(m.state_mean, np.float32), np.asarray(m.state_std, np.float32), float(m.rtg_scale))
        if m.plan_mean is not None and m.plan_std is not None:
            self.plan_standardizer = PlanStandardizer(np.asarray(m.plan_mean, np.float32), np.asarray(m.plan_std, np.float32))

    # ---- the Actor interface (same contract as training.method.torch_actor.TorchActor)
    @property
    def context_length(self) -> int:
        return self.manifest.context_length

    @property
    def max_timestep(self) -> int:
        return self.manifest.max_timestep

    @property
    def plan_dim(self) -> int:
        return self.manifest.plan_dim

    def plan(self, states_norm: np.ndarray, rtg_scaled: np.ndarray, timesteps: np.ndarray | None = None) -> np.ndarray:
        """The fresh latent plans z_t, standardized with the manifest's plan_mean/plan_std: what the
        policy was trained on. (B, obs_dim), (B, 1), (B,) -> (B, plan_dim). ``timesteps`` (clamped, as
        in the window) feed a bundle whose plan query is value-based; the paper's query ignores them."""
        assert self.encoder is not None, "plain-DT bundles have no plan encoder"
        feeds = {"states": states_norm.astype(np.float32, copy=False), "rtg": rtg_scaled.astype(np.float32, copy=False)}
        if self.manifest.plan_query != "paper":
            if timesteps is None:
                raise ValueError(f"bundle {self.path.name}: plan query {self.manifest.plan_query!r} needs the timesteps")
            feeds["timesteps"] = np.asarray(timesteps, np.int64).reshape(-1)
        z = self.encoder.run(None, feeds)[0]
        return z if self.plan_standardizer is None else self.plan_standardizer(z)

    def act(self, rtg, states, plans, actions, timesteps, attention_mask) -> np.ndarray:
        feeds = {
            "rtg": rtg.astype(np.float32, copy=False),
            "states": states.astype(np.float32, copy=False),
            "plans": plans.astype(np.float32, copy=False),
            "actions": actions.astype(np.float32, copy=False),
            "timesteps": timesteps.astype(np.int64, copy=False),
            "attention_mask": attention_mask.astype(np.float32, copy=False),
        }
        return self.policy.run(None, feeds)[0]

    # ---- unit conversions: the manifest's Normalizer (dtpro_core/features.py)
    def normalize_states(self, obs: np.ndarray) -> np.ndarray:
        return self.normalizer.states(obs)

    def scale_rtg(self, rtg: np.ndarray | float) -> np.ndarray:
        return self.normalizer.rtg(rtg)


def load_bundle(folder: str | Path, intra_op_threads: int = 1, load_decoder: bool = False) -> Bundle:
    root = Path(folder)
    m = read_manifest(root)
    so = session_options(intra_op_threads)
    policy = _open(root, m.policy, so)
    encoder = _open(root, m.plan_encoder, so) if m.plan_encoder is not None else None
    decoder = _open(root, m.plan_decoder, so) if (load_decoder and m.plan_decoder is not None) else None
    return Bundle(root, m, policy, encoder, decoder)
