"""Installed models by name: `matview import-weights ARCHIVE`, `matview models list|add|remove`,
and `--model NAME` in capture, eval and the explorer."""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import pytest

from tests import fake_releases as fr
import matview.diffusion.models as models
from matview.cli import main
from matview.core import variants
from matview.diffusion import model_store
from matview.diffusion.models import installed

FIXTURES = Path(__file__).resolve().parents[2] / ".." / "shared" / "fixtures"
TINY = FIXTURES / "unet_tiny"
PHOTO = Path(__file__).resolve().parents[2] / "matview" / "samples" / "flash.png"


@pytest.fixture
def models_dir(tmp_path, monkeypatch) -> Path:
    folder = tmp_path / "user-data" / "models"
    monkeypatch.setenv(installed.ENV_VAR, str(folder))
    return folder


@pytest.fixture(scope="module")
def flash_archive(tmp_path_factory) -> Path:
    """The official tiny fixture (the released flash model's format) packed as the release is."""
    root = tmp_path_factory.mktemp("download")
    folder = root / "flash_v1_diffusers"
    folder.mkdir()
    for name in ("config.json", "diffusion_pytorch_model.safetensors"):
        shutil.copy(TINY / name, folder / name)
    archive = fr.pack(folder, root / "flash_v1_diffusers.tar.lz4", "lz4")
    shutil.rmtree(folder)
    return archive


@pytest.fixture(scope="module")
def env_archive(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("download-env")
    config = json.loads((TINY / "config.json").read_text())
    config["in_channels"] = 13
    tensors = fr.random_tensors(fr.diffusers_shapes(config), seed=4)
    folder = fr.write_diffusers(root / "env_v1_diffusers", config, tensors)
    return fr.pack(folder, root / "env_v1_diffusers.tar.gz", "gz")


def test_models_dir_follows_the_environment(models_dir, monkeypatch):
    assert installed.models_dir() == models_dir
    monkeypatch.delenv(installed.ENV_VAR)
    default = installed.models_dir()
    assert default.name == "models" and default.parent.name == "matview"


def test_import_list_capture_remove(models_dir, flash_archive, tmp_path, capsys):
    assert main(["import-weights", str(flash_archive)]) == 0
    printed = capsys.readouterr().out
    digest = hashlib.sha256(flash_archive.read_bytes()).hexdigest()
    assert f"wrote {models_dir / 'flash_v1'}: colocated model" in printed and digest in printed
    assert "matview capture PHOTO --variant colocated --model flash_v1" in printed
    assert installed.installed() == ["flash_v1"] and "flash_v1" in models.model_names()

    assert main(["models", "list", "--json"]) == 0
    listed = {row["name"]: row for row in json.loads(capsys.readouterr().out)["models"]}
    row = listed["flash_v1"]
    assert row["where"] == "installed" and row["variant"] == "colocated" and row["parameters"] == 716_506
    assert row["resolution"] == 64 and row["archive"] == "flash_v1_diffusers.tar.lz4" and row["sha256"] == digest
    assert listed["small-colocated"]["where"] == "embedded"
    assert main(["models", "list"]) == 0
    table = capsys.readouterr().out
    assert "flash_v1" in table and "716,506" in table and "64²" in table and digest[:12] in table

    out = tmp_path / "capture"
    assert main(["capture", str(PHOTO), "--model", "flash_v1", "--num-seeds", "1", "--steps", "1",
                 "--photo-guidance", "0", "--quiet", "-o", str(out)]) == 0
    ranking = json.loads((out / "ranking.json").read_text())
    assert [row["seed"] for row in ranking] == [0] and (out / "seed-0000" / "diffuse.png").is_file()

    assert main(["models", "remove", "flash_v1"]) == 0
    assert installed.installed() == [] and not (models_dir / "flash_v1").exists()
    assert main(["capture", str(PHOTO), "--model", "flash_v1", "--num-seeds", "1", "--steps", "1",
                 "--quiet", "-o", str(tmp_path / "again")]) == 1
    assert "no embedded model of that name" in capsys.readouterr().err


def test_a_natural_model_refuses_a_flash_photo(models_dir, env_archive, tmp_path, capsys):
    assert main(["models", "add", str(env_archive)]) == 0
    capsys.readouterr()
    assert models.read_config("env_v1").variant is variants.NATURAL
    assert main(["capture", str(PHOTO), "--model", "env_v1", "--num-seeds", "1", "--steps", "1",
                 "--quiet", "-o", str(tmp_path / "out")]) == 1
    error = capsys.readouterr().err
    assert "the model is a 'natural' model but the capture asks for variant 'colocated'" in error
    assert "env_v1 takes a photo under the ambient light; this capture gives a flash photo" in error


def test_names_are_checked(models_dir, flash_archive, capsys):
    assert main(["models", "add", str(flash_archive), "--name", "flash"]) == 0
    assert main(["models", "add", str(flash_archive), "--name", "flash"]) == 1
    assert "an installed model is already there; pass --replace" in capsys.readouterr().err
    assert main(["models", "add", str(flash_archive), "--name", "flash", "--replace"]) == 0
    assert main(["models", "add", str(flash_archive), "--name", "small-colocated"]) == 1
    assert "is an embedded model's; choose another" in capsys.readouterr().err
    assert main(["models", "add", str(flash_archive), "--name", "../escape"]) == 1
    assert "model name '../escape'" in capsys.readouterr().err
    assert main(["models", "remove", "small-colocated"]) == 1
    assert "is an embedded model" in capsys.readouterr().err
    assert main(["models", "remove", "nothing"]) == 1
    assert "no installed model 'nothing'" in capsys.readouterr().err


def test_a_matview_checkpoint_folder_can_be_added(models_dir, tmp_path):
    folder = models.save(models.build("tiny", "natural"), tmp_path / "mine")
    dest = model_store.add(folder, "mine")
    assert models.load("mine").variant is variants.NATURAL and dest == models_dir / "mine"


def test_a_folder_path_wins_over_an_installed_name(models_dir, flash_archive, tmp_path, monkeypatch):
    model_store.add(flash_archive)
    local = models.save(models.build("tiny", "natural"), tmp_path / "flash_v1")
    monkeypatch.chdir(tmp_path)
    assert models.resolve("flash_v1") == Path("flash_v1") and models.read_config("flash_v1").variant is variants.NATURAL
    monkeypatch.chdir(local.parent.parent)
    assert models.resolve("flash_v1") == models_dir / "flash_v1"


def test_eval_and_the_explorer_take_installed_names(models_dir, flash_archive):
    from matview.app.view import _model_choices
    from matview.evaluation.evaluate import resolve_model

    model_store.add(flash_archive)
    network, label = resolve_model("flash_v1", variants.COLOCATED)
    assert label == "flash_v1" and network.variant is variants.COLOCATED
    assert _model_choices()[-1] == "flash_v1" and "small-colocated" in _model_choices()
