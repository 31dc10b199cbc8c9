"""A user's mistake at the `dtpro` command line gets one clear line on stderr and exit status 2."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

from dtpro_cli.main import main


def _err(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err
    return err


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["train", "--preset", "smoke", "--set", "n_layer=3"], "--set n_layer: unknown config key"),
        (["train", "--preset", "smoke", "--set", "plan_token_mode=fuse"], "'fused', 'before_state' or 'separate'"),
        (["train", "--preset", "smoke", "--set", "n_layers=three"], "--set n_layers=three"),
        (["train", "--preset", "smoke", "--set", "lr"], "--set expects key=value"),
        (["train", "--preset", "gpu"], "unknown preset 'gpu'"),
        (["eval", "no/such/run"], "no/such/run is not a trained run"),
    ],
)
def test_user_errors_exit_2_with_one_line(argv, needle, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    err = _err(capsys)
    assert needle in err and err.startswith("error: ") and len(err.splitlines()) == 1


def test_a_run_dir_of_another_config_says_how_to_resume(tiny_dataset_dir, tmp_path, capsys):
    run = tmp_path / "run"
    base = ["train", "--preset", "smoke", "--data-dir", str(tiny_dataset_dir), "--run-dir", str(run),
            "--ledger", str(tmp_path / "l.jsonl"), "--set", "eval_episodes=1"]
    assert main(base + ["--method", "dt"]) == 0
    capsys.readouterr()
    assert main(base + ["--method", "dt", "--set", "n_layers=2"]) == 2
    err = _err(capsys)
    assert "differs in: n_layers" in err and "repeat its flags" in err and "new --run-dir" in err


def test_a_command_that_needs_torch_says_which_extra_to_install(tmp_path):
    # a serving-only install: torch is not importable
    code = ("import sys; sys.modules['torch'] = None; from dtpro_cli.main import main; "
            f"sys.exit(main(['eval', {str(tmp_path)!r}]))")
    (tmp_path / "config.json").write_text("{}")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 2, out.stderr
    assert "needs torch" in out.stderr and ".[train]" in out.stderr and "Traceback" not in out.stderr


def test_evaluation_reports_progress_while_it_runs(tiny_dataset_dir, capsys):
    """A long evaluation is not silent: run_episodes feeds a progress line (every 10 s; here every step)."""
    from dtpro_core.features import Normalizer
    from dtpro_core.rollout import run_episodes
    from training.method.evaluate import make_envs, progress_printer

    class Zero:
        context_length, max_timestep, plan_dim = 4, 300, 0

        def act(self, **w):
            return np.zeros((w["states"].shape[0], 2), np.float32)

    envs = make_envs("maze2d-umaze-dense", 2)
    calls = []
    printer = progress_printer("eval", envs[0].spec.max_episode_steps, every_s=0.0)
    run_episodes(Zero(), Normalizer(np.zeros(4), np.ones(4), 100.0), envs, [1, 2], 100.0,
                 envs[0].action_space.low, envs[0].action_space.high,
                 progress=lambda t, d, n: (calls.append((t, d, n)), printer(t, d, n)))
    assert calls[0] == (1, 0, 2) and calls[-1][1:] == (2, 2) and len(calls) == envs[0].spec.max_episode_steps
    err = capsys.readouterr().err.splitlines()
    assert len(err) == len(calls) and err[-1].startswith(f"[eval] env step {len(calls)}/{len(calls)}: 2/2 episodes done")


@pytest.mark.parametrize(
    ("tamper", "needle"),
    [
        (lambda b: (b / "policy.onnx").write_bytes((b / "policy.onnx").read_bytes() + b"\0"), "policy.onnx sha256"),
        (lambda b: (b / "plan_encoder.onnx").unlink(), "plan_encoder.onnx is listed in the manifest but missing"),
        (lambda b: (b / "manifest.json").write_text((b / "manifest.json").read_text()[:-20]), "manifest.json is not valid JSON"),
        (lambda b: (b / "manifest.json").write_text((b / "manifest.json").read_text().replace('"obs_dim": ', '"obs_dim": -')),
         "manifest.json is invalid: obs_dim"),
    ],
    ids=["onnx-edited", "onnx-missing", "manifest-truncated", "manifest-edited"],
)
def test_a_tampered_bundle_at_serve_is_one_line_and_exit_2(tamper, needle, smoke_bundle_dir, tmp_path, capsys):
    import shutil

    bundle = tmp_path / "models" / smoke_bundle_dir.name
    shutil.copytree(smoke_bundle_dir, bundle)
    tamper(bundle)
    # before any server starts (the port is never bound, so no uvicorn log and no traceback)
    assert main(["serve", "--models-dir", str(bundle.parent), "--port", "1"]) == 2
    err = _err(capsys)
    assert err.startswith(f"error: bundle {bundle}: ") and needle in err and len(err.splitlines()) == 1, err


def test_serve_with_a_missing_models_dir_is_one_error_line_naming_it(tmp_path):
    """The real command in its own process: the registry's error reaches the CLI's one printer (exit 2)."""
    missing = tmp_path / "no-models-here"
    env = {k: v for k, v in os.environ.items() if not k.startswith("DTPRO_")}
    out = subprocess.run([sys.executable, "-m", "dtpro_cli", "serve", "--models-dir", str(missing), "--port", "1"],
                         capture_output=True, text=True, timeout=120, env=env)
    assert out.returncode == 2, out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and str(missing) in lines[0], out.stderr
    assert "does not exist" in lines[0] and "Traceback" not in out.stderr
