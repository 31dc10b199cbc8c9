"""Serving, the evaluation env and the acting code must import without torch installed."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

BLOCK_TORCH = """
import sys
class _NoTorch:
    def find_spec(self, name, path=None, target=None):
        if name == "torch" or name.startswith("torch."):
            raise ImportError("torch is blocked in this test")
sys.meta_path.insert(0, _NoTorch())
"""


def test_torch_free_modules_import_without_torch():
    # every module of the torch-free packages (found on disk, so a new one is covered too), and the
    # data loading that the evaluation env's users share with training
    root = Path(__file__).resolve().parents[1]
    modules = sorted(
        ".".join(p.relative_to(root).with_suffix("").parts).removesuffix(".__init__")
        for pkg in ("dtpro_core", "serving", "clients", "dtpro_cli")
        for p in (root / pkg).rglob("*.py")
        if p.name != "__main__.py"  # running it would run the CLI
    ) + ["training.data.loading"]
    assert {"serving.app", "clients.driver", "dtpro_core.bundle", "dtpro_cli.main"} <= set(modules)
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
