"""Which bundle a request without a model name gets: the setting, else the folder's default_model.txt,
else the first bundle by name. Adding a bundle to a folder that names its default must not change it."""

from __future__ import annotations

import shutil
from pathlib import Path

import httpx
import pytest

from serving.model_registry import DEFAULT_MODEL_FILE, ModelRegistry, RegistryError
from serving.settings import REPO_MODELS_DIR


def _folder(models_dir: Path, tmp_path: Path, default_text: str | None) -> Path:
    root = tmp_path / "models"
    shutil.copytree(models_dir, root)
    if default_text is not None:
        (root / DEFAULT_MODEL_FILE).write_text(default_text, encoding="utf-8")
    return root


def test_the_folder_file_names_the_default_and_the_setting_overrides_it(models_dir, tmp_path):
    # without the file: the first by name ("dt-smoke" < "dtpro-smoke")
    assert ModelRegistry.discover(_folder(models_dir, tmp_path / "a", None))[1] == "dt-smoke"
    root = _folder(models_dir, tmp_path / "b", "# served when a request names no model\n\ndtpro-smoke\n")
    assert ModelRegistry.discover(root)[1] == "dtpro-smoke"
    assert ModelRegistry.discover(root, default="dt-smoke")[1] == "dt-smoke"


def test_a_bundle_added_before_the_default_by_name_does_not_take_its_place(models_dir, tmp_path):
    root = _folder(models_dir, tmp_path, "dtpro-smoke\n")
    shutil.copytree(root / "dt-smoke", root / "aaa-first-by-name")
    folders, default = ModelRegistry.discover(root)
    assert folders[0].name == "aaa-first-by-name" and default == "dtpro-smoke"


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("nope\n", "names 'nope', which is not among the bundles"),
        ("dt-smoke\ndtpro-smoke\n", "exactly one bundle name .found 2"),
        ("# only a comment\n", "exactly one bundle name .found 0"),
    ],
)
def test_a_bad_default_file_refuses_to_start_and_says_why(models_dir, tmp_path, text, match):
    root = _folder(models_dir, tmp_path, text)
    with pytest.raises(RegistryError, match=match):
        ModelRegistry.verify_dir(root)
    # an explicit setting does not read the file at all
    assert ModelRegistry.discover(root, default="dt-smoke")[1] == "dt-smoke"


def test_a_default_file_that_is_not_text_is_refused(models_dir, tmp_path):
    root = _folder(models_dir, tmp_path, None)
    (root / DEFAULT_MODEL_FILE).write_bytes(b"\xff\xfe\x00")
    with pytest.raises(RegistryError, match="cannot be read as UTF-8"):
        ModelRegistry.discover(root)


def test_a_live_server_reports_the_files_default_and_serves_it(live_server_factory, models_dir, tmp_path):
    root = _folder(models_dir, tmp_path, "dtpro-smoke\n")
    srv = live_server_factory(models_dir=root)
    with httpx.Client(base_url=srv.url, timeout=30) as c:
        listed = c.get("/v1/models").json()
        assert listed["default_model"] == "dtpro-smoke"
        assert [m["name"] for m in listed["models"] if m["is_default"]] == ["dtpro-smoke"]
        ep = c.post("/v1/episodes", json={}).json()
        assert ep["model"] == "dtpro-smoke"


def test_the_repository_folder_names_the_umaze_dtpro_bundle():
    # the quickstart, the container image's own default and the docs serve this one
    folders, default = ModelRegistry.discover(REPO_MODELS_DIR)
    assert default == "maze2d-umaze-dense"
    assert (REPO_MODELS_DIR / DEFAULT_MODEL_FILE).is_file() and len(folders) >= 2
