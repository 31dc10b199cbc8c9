"""Serving, the evaluation env and the acting code must import without torch installed."""

from __future__ import annotations

import subprocess
import sys

BLOCK_TORCH = """
import sys
class _NoTorch:
    def find_spec(self, name, path=None, target=None):
        if name == "torch" or name.startswith("torch."):
            raise ImportError("torch is blocked in this test")
sys.meta_path.insert(0, _NoTorch())
"""


def test_torch_free_modules_import_without_torch():
    modules = [
        "dtpro_core.bundle",
        "dtpro_core.manifest",
        "serving.app",
        "serving.client",
        "serving.dependencies",
        "clients.driver",
        "serving.episode_service",
        "serving.episode_store",
        "serving.errors",
        "serving.metrics",
        "serving.middleware",
        "serving.model_registry",
        "serving.redis_store",
        "serving.routes",
        "serving.schemas",
        "serving.server",
        "serving.settings",
        "dtpro_cli.main",
        "dtpro_core.rollout",
        "dtpro_core.features",
        "dtpro_core.scoring",
        "dtpro_core.envs.maze2d",
        "training.data.loading",
    ]
    code = BLOCK_TORCH + "\n".join(f"import {m}" for m in modules) + "\nprint('ok')"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "ok"
    # building the CLI (what `dtpro serve` and `dtpro --help` do first) loads no torch module at all
    probe = subprocess.run(
        [sys.executable, "-c", BLOCK_TORCH + "import dtpro_cli.main, training.config, sys; dtpro_cli.main.build_parser(); "
         "print(sorted(m for m in sys.modules if m.startswith('torch')))"],
        capture_output=True, text=True,
    )
    assert probe.returncode == 0, probe.stderr
    assert probe.stdout.strip() == "[]"
