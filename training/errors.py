"""The user errors of training's config and runs, below every training module that raises them
(training/config.py re-exports them; training/device.py raises ConfigError without importing the
config, so the two do not import each other)."""

from __future__ import annotations

from dtpro_core.errors import UserError


class ConfigError(UserError, ValueError):
    """A config the user wrote is wrong (unknown key or preset, bad value, run dir of another run)."""


class RunNotFoundError(UserError, FileNotFoundError):
    """A run folder that holds no trained run."""


class BundleNameError(UserError, ValueError):
    """A bundle name that is not one folder name (it names the folder and the model in the API)."""


class UnsupportedExportError(UserError, ValueError):
    """A run that a bundle cannot yet reproduce (what it needs at run time has no ONNX form yet)."""
