"""Dict observations made flat: the one rule that evaluation, ``dtpro drive`` and the server share.

Goal-conditioned envs (gymnasium-robotics' PointMaze and AntMaze, and Minari's datasets recorded on
them) observe a dict, ``{"observation", "achieved_goal", "desired_goal"}``. A policy takes one flat
vector, so a run that reads such data names the keys it keeps, in order (``dtpro train --obs-keys
observation,desired_goal``), and the flat observation is those keys' values laid end to end. That
:class:`ObservationLayout` (keys and widths) is written into the bundle manifest
(``observation_layout``), and every place that turns a dict into the policy's vector calls
:func:`flatten_observation` with it, so training's data, its evaluation env, the driver and the
server cannot disagree on the order or the widths.

Evaluation envs are named by an id string only (``dtpro_core.envs.registry.make_eval_env``), so an
env that observes through a layout is named ``<env id>[<key>,<key>,...]``, e.g.
``maze2d-umaze-dense[observation,desired_goal]`` (:func:`env_id_with_keys`, :func:`split_env_id`).

numpy only: the serving install imports this (no torch, no gymnasium).
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

# A key becomes part of an env id (``env[a,b]``) and of messages: no separators, no brackets, no spaces.
_KEY = re.compile(r"^[A-Za-z0-9_.:-]{1,64}$")
_ENV_WITH_KEYS = re.compile(r"^(?P<base>[^\[\]]+)\[(?P<keys>[^\[\]]*)\]$")


class ObservationError(ValueError):
    """A dict observation that does not fit a layout; ``key`` names the culprit (None: the whole value)."""

    def __init__(self, message: str, key: str | None = None) -> None:
        super().__init__(message)
        self.key = key


def check_keys(keys: Sequence[str], where: str = "observation keys") -> tuple[str, ...]:
    """``keys`` as a tuple, or a :class:`ValueError` naming the first bad one (empty, repeated, or
    with characters other than letters, digits, ``_ . : -``)."""
    out = tuple(keys)
    if not out:
        raise ValueError(f"{where}: at least one key is needed")
    for key in out:
        if not isinstance(key, str) or not _KEY.match(key):
            raise ValueError(f"{where}: {key!r} is not a key name (1-64 letters, digits, '_', '.', ':', '-')")
    repeated = sorted({k for k in out if out.count(k) > 1})
    if repeated:
        raise ValueError(f"{where}: {', '.join(map(repr, repeated))} given more than once")
    return out


@dataclass(frozen=True)
class ObservationLayout:
    """The flat observation as the keys of a dict observation, in order, each ``dim`` values wide."""

    keys: tuple[str, ...]
    dims: tuple[int, ...]

    def __post_init__(self) -> None:
        check_keys(self.keys)
        if len(self.dims) != len(self.keys) or any(int(d) <= 0 for d in self.dims):
            raise ValueError(f"observation layout {list(self.keys)}: needs one width > 0 per key, got {list(self.dims)}")

    @classmethod
    def of(cls, parts: Iterable[tuple[str, int]]) -> ObservationLayout:
        pairs = [(str(k), int(d)) for k, d in parts]
        return cls(tuple(k for k, _ in pairs), tuple(d for _, d in pairs))

    @classmethod
    def from_json(cls, parts: Iterable[Mapping[str, Any]]) -> ObservationLayout:
        """From the manifest's / dataset metadata's form, ``[{"key": ..., "dim": ...}, ...]``."""
        return cls.of((p["key"], p["dim"]) for p in parts)

    def to_json(self) -> list[dict[str, Any]]:
        return [{"key": k, "dim": d} for k, d in zip(self.keys, self.dims)]

    @property
    def obs_dim(self) -> int:
        return int(sum(self.dims))

    def slices(self) -> dict[str, slice]:
        """Where each key's values sit in the flat vector."""
        out, start = {}, 0
        for k, d in zip(self.keys, self.dims):
            out[k] = slice(start, start + d)
            start += d
        return out

    def locate(self, index: int) -> tuple[str, int]:
        """The key and the position within it of flat entry ``index``."""
        for k, s in self.slices().items():
            if s.start <= index < s.stop:
                return k, index - s.start
        raise IndexError(f"flat index {index} is outside the layout's {self.obs_dim} values")

    def describe(self) -> str:
        """``observation (4) + desired_goal (2)``: for messages."""
        return " + ".join(f"{k} ({d})" for k, d in zip(self.keys, self.dims))


def _shown_key(key: object) -> str:
    text = repr(key)
    return text if len(text) <= 70 else text[:70] + "…"


def flatten_observation(obs: Any, layout: ObservationLayout, *, dtype: Any = np.float32, extra_keys: bool = True,
                        where: str = "observation") -> np.ndarray:
    """``obs[keys[0]], obs[keys[1]], ...`` laid end to end, as a 1-D array of ``dtype``.

    ``obs`` must be a mapping holding every key of ``layout``, each value ``dim`` numbers (any shape of
    that size: gymnasium's Box values are 1-D). ``extra_keys=False`` also refuses keys the layout does
    not name (the server: a typo must not pass as an ignored key); an env's dict has keys a policy may
    leave out (``achieved_goal``), so evaluation and the driver allow them. Raises
    :class:`ObservationError` naming the key (``where`` prefixes it: ``observation['desired_goal']``).
    """
    if not isinstance(obs, Mapping):
        raise ObservationError(f"{where} must be a dict with the keys {layout.describe()}, got {type(obs).__name__}")
    missing = [k for k in layout.keys if k not in obs]
    if missing:
        have = ", ".join(_shown_key(k) for k in list(obs)[:16]) or "none"
        raise ObservationError(f"{where} lacks the key {missing[0]!r} (it has {have}); the layout is {layout.describe()}",
                               missing[0])
    if not extra_keys:
        unknown = [k for k in obs if k not in layout.keys]
        if unknown:
            raise ObservationError(f"{where} has the key {_shown_key(unknown[0])}, which is not in the layout "
                                   f"{layout.describe()}; send only those keys", str(unknown[0]))
    parts = []
    for key, dim in zip(layout.keys, layout.dims):
        try:
            value = np.asarray(obs[key], dtype=dtype).reshape(-1)
        except (TypeError, ValueError, OverflowError):
            raise ObservationError(f"{where}[{key!r}] is not an array of numbers", key) from None
        if value.size != dim:
            raise ObservationError(f"{where}[{key!r}] has {value.size} values; the layout {layout.describe()} "
                                   f"gives it {dim}", key)
        parts.append(value)
    return np.concatenate(parts)


def env_id_with_keys(env_id: str, keys: Sequence[str] | None) -> str:
    """The evaluation env id that observes through ``keys``: ``env_id[k1,k2]`` (``env_id`` when None)."""
    if not keys:
        return env_id
    base, own = split_env_id(env_id)
    if own is not None:
        raise ValueError(f"env id {env_id!r} already names observation keys")
    return f"{base}[{','.join(check_keys(keys))}]"


def split_env_id(env_id: str) -> tuple[str, tuple[str, ...] | None]:
    """``"maze2d-umaze-dense[observation,desired_goal]"`` → ``("maze2d-umaze-dense", ("observation",
    "desired_goal"))``; an id without brackets → ``(env_id, None)``. :class:`ValueError` for a malformed one."""
    if "[" not in env_id and "]" not in env_id:
        return env_id, None
    m = _ENV_WITH_KEYS.match(env_id)
    if m is None:
        raise ValueError(f"env id {env_id!r}: expected <env id>[<key>,<key>,...]")
    keys = check_keys([k.strip() for k in m["keys"].split(",")] if m["keys"] else [], f"env id {env_id!r}")
    return m["base"], keys
