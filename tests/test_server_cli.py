"""``dtpro serve`` / ``dtpro drive`` command lines and the settings they build."""

from __future__ import annotations

import subprocess
import sys

import pytest

from serving.settings import REPO_MODELS_DIR, ServerSettings


def test_serve_help_lists_every_setting_with_its_default_and_env_var():
    out = subprocess.run([sys.executable, "-m", "dtpro_cli", "serve", "--help"], capture_output=True, text=True, check=True).stdout
    flat = " ".join(out.split())
    for name in ServerSettings.model_fields:
        assert f"--{name.replace('_', '-')}" in out, name
        assert f"env DTPRO_{name.upper()}" in flat, name
    assert "(default: 1024;" in flat and "(default: 127.0.0.1;" in flat


def test_drive_help():
    out = subprocess.run([sys.executable, "-m", "dtpro_cli", "drive", "--help"], capture_output=True, text=True, check=True).stdout
    for flag in ("--url", "--episodes", "--seed", "--model", "--target-return"):
        assert flag in out


def test_settings_from_env_and_flags_override_env(monkeypatch, tmp_path):
    monkeypatch.setenv("DTPRO_PORT", "9100")
    monkeypatch.setenv("DTPRO_API_KEYS", " alpha, beta ,")
    monkeypatch.setenv("DTPRO_MODELS_DIR", str(tmp_path))
    s = ServerSettings()
    assert s.port == 9100 and s.api_keys == ["alpha", "beta"] and s.resolved_models_dir() == tmp_path

    import serving.server
    from dtpro_cli.main import main

    seen = {}
    monkeypatch.setattr(serving.server, "serve", lambda settings: seen.setdefault("s", settings) and 0)
    assert main(["serve", "--port", "9200", "--max-episodes", "7", "--api-keys", "k1,k2", "--log-level", "warning"]) == 0
    s = seen["s"]
    assert (s.port, s.max_episodes, s.api_keys, s.log_level) == (9200, 7, ["k1", "k2"], "warning")
    assert s.resolved_models_dir() == tmp_path  # not given as a flag: the env var still applies


def test_invalid_flags_are_refused_with_a_message(capsys):
    from dtpro_cli.main import main

    assert main(["serve", "--max-episodes", "0"]) == 2
    assert "max_episodes" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["serve", "--store", "nonsense"])


def test_default_models_dir_is_the_repo_exported_models(monkeypatch):
    monkeypatch.delenv("DTPRO_MODELS_DIR", raising=False)
    assert ServerSettings().resolved_models_dir() == REPO_MODELS_DIR
    assert REPO_MODELS_DIR.name == "exported_models" and (REPO_MODELS_DIR.parent / "serving").is_dir()


def test_access_log_is_off_unless_asked_for(monkeypatch, tmp_path):
    from serving.uvicorn_setup import uvicorn_config

    assert uvicorn_config(ServerSettings(models_dir=tmp_path)).access_log is False
    monkeypatch.setenv("DTPRO_ACCESS_LOG", "true")
    assert uvicorn_config(ServerSettings(models_dir=tmp_path)).access_log is True
