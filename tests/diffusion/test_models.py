"""Checkpoints: build, save/load round trip, atomic writes, widening, clear errors."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest
import torch

import matview.diffusion.models as models
from matview.diffusion.network import UNetConfig
from matview.core.io import MaterialError

SMALL = UNetConfig(
    widths=(8, 16), attention_levels=(1,), attention_heads=2, norm_groups=4,
    time_channels=8, time_embed_dim=16,
)


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)


@pytest.fixture
def colocated(tmp_path) -> tuple[models.MatviewModel, Path]:
    model = models.build(SMALL, "colocated")
    return model, models.save(model, tmp_path / "ckpt", provenance={"trained_by": "test"})


@pytest.mark.parametrize("variant, k", [("unconditional", 0), ("colocated", 6), ("natural", 3), ("flash-no-flash", 6)])
def test_build_sets_input_channels_per_variant(variant, k):
    model = models.build("tiny", variant)
    assert model.unet.config.in_channels == 10 + k
    assert model.condition_channels == k and model.variant.name == variant
    assert model.config.unet == models.PRESETS["tiny"].replace(in_channels=10 + k)


def test_build_rejects_unknown_names():
    with pytest.raises(ValueError, match="unknown preset 'huge'"):
        models.build("huge")
    with pytest.raises(ValueError, match="unknown variant 'polarised'"):
        models.build("tiny", "polarised")


def test_forward_concatenates_x_then_condition():
    model = models.build(SMALL, "natural").eval()
    x, cond = torch.randn(2, 10, 8, 8), torch.randn(2, 3, 8, 8)
    with torch.no_grad():
        out = model(x, torch.tensor([5.0, 700.0]), cond)
        expected = model.unet(torch.cat([x, cond], 1), torch.tensor([5.0, 700.0]))
        broadcast = model(x, 5.0, cond[:1])
        explicit = model(x, 5.0, cond[:1].expand(2, -1, -1, -1))
    torch.testing.assert_close(out, expected, rtol=0, atol=0)
    torch.testing.assert_close(broadcast, explicit, rtol=0, atol=0)


def test_forward_checks_the_condition():
    conditional, unconditional = models.build(SMALL, "colocated"), models.build(SMALL)
    x = torch.randn(1, 10, 8, 8)
    with pytest.raises(ValueError, match="needs cond of shape"):
        conditional(x, 1.0)
    with pytest.raises(ValueError, match=r"cond must be \(B or 1, 6, 8, 8\)"):
        conditional(x, 1.0, torch.randn(1, 3, 8, 8))
    with pytest.raises(ValueError, match="cond must be None"):
        unconditional(x, 1.0, torch.randn(1, 6, 8, 8))


def test_save_load_round_trip(colocated):
    model, path = colocated
    assert sorted(p.name for p in path.iterdir()) == ["config.json", "model.safetensors"]
    config = json.loads((path / "config.json").read_text())
    assert config["format"] == "matview-checkpoint" and config["version"] == 1
    assert config["variant"] == "colocated" and config["provenance"] == {"trained_by": "test"}
    assert config["schedule"]["name"] == "linear" and config["schedule"]["zero_snr"] is True
    assert UNetConfig.from_dict(config["unet"]) == model.unet.config
    loaded = models.load(path)
    assert loaded.config == dataclasses.replace(model.config, provenance={"trained_by": "test"})
    x, cond = torch.randn(2, 10, 8, 8), torch.randn(2, 6, 8, 8)
    with torch.no_grad():
        torch.testing.assert_close(loaded(x, 3.0, cond), model(x, 3.0, cond), rtol=0, atol=0)
    assert not loaded.training


def test_save_replaces_a_checkpoint_atomically_and_leaves_no_temporaries(colocated, tmp_path):
    model, path = colocated
    other = models.build(SMALL, "colocated")
    models.save(other, path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ckpt"]
    loaded = models.load(path)
    torch.testing.assert_close(loaded.unet.conv_in.weight, other.unet.conv_in.weight, rtol=0, atol=0)


def test_save_refuses_to_replace_other_folders(tmp_path):
    folder = tmp_path / "photos"
    folder.mkdir()
    (folder / "me.png").write_bytes(b"not a checkpoint")
    with pytest.raises(MaterialError, match="not a matview checkpoint folder"):
        models.save(models.build(SMALL), folder)
    assert (folder / "me.png").exists()


def test_widen_input_keeps_the_backbone_function():
    backbone = models.build(SMALL).eval()
    for variant, k in (("colocated", 6), ("natural", 3), ("flash-no-flash", 6)):
        widened = models.widen_input(backbone, variant).eval()
        assert widened.variant.name == variant and widened.unet.config.in_channels == 10 + k
        assert torch.count_nonzero(widened.unet.conv_in.weight[:, 10:]) == 0
        x = torch.randn(2, 10, 8, 8)
        with torch.no_grad():
            for cond in (torch.randn(2, k, 8, 8) * 100, torch.full((2, k, 8, 8), -3.0)):
                torch.testing.assert_close(widened(x, 40.0, cond), backbone(x, 40.0), rtol=0, atol=0)
        assert widened.provenance["widened_from"]["variant"] == "unconditional"
    # the backbone itself is untouched and its weights are not shared
    assert backbone.unet.config.in_channels == 10
    widened.unet.conv_out.weight.data.zero_()
    assert torch.count_nonzero(backbone.unet.conv_out.weight) > 0


def test_widen_input_needs_an_unconditional_backbone():
    with pytest.raises(ValueError, match="needs an unconditional backbone"):
        models.widen_input(models.build(SMALL, "natural"), "colocated")
    with pytest.raises(ValueError, match="must be conditional"):
        models.widen_input(models.build(SMALL), "unconditional")


def _rewrite(path: Path, edit):
    config = json.loads((path / "config.json").read_text())
    edit(config)
    (path / "config.json").write_text(json.dumps(config))


@pytest.mark.parametrize("edit, message", [
    (lambda c: c["unet"].__setitem__("num_heads", 3), "unknown UNetConfig keys \\['num_heads'\\]"),
    (lambda c: c.__setitem__("optimizer", {}), "unknown keys \\['optimizer'\\]"),
    (lambda c: c.__setitem__("variant", "natural"), "variant 'natural' needs 13 U-Net input channels"),
    (lambda c: c.__setitem__("format", "diffusers"), "not a matview checkpoint"),
    (lambda c: c.__setitem__("version", 7), "checkpoint version 7"),
    (lambda c: c.pop("unet"), "missing key 'unet'"),
])
def test_configs_that_do_not_fit_are_rejected(colocated, edit, message):
    _model, path = colocated
    _rewrite(path, edit)
    with pytest.raises(models.CheckpointError, match=message) as error:
        models.load(path)
    assert str(path / "config.json") in str(error.value)


def test_weights_that_do_not_fit_the_config_are_rejected(colocated):
    _model, path = colocated
    _rewrite(path, lambda c: c["unet"].__setitem__("convnext_mult", 2))
    with pytest.raises(models.CheckpointError, match=r"expand.weight has shape \(32, 8, 1, 1\).*implies \(16, 8, 1, 1\)"):
        models.load(path)
    _rewrite(path, lambda c: c["unet"].__setitem__("widths", [8, 16, 16]))
    with pytest.raises(models.CheckpointError, match="tensors do not fit.*missing"):
        models.load(path)


def test_truncated_weights_are_reported(colocated):
    _model, path = colocated
    weights = path / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[:1000])
    with pytest.raises(models.CheckpointError, match="model.safetensors: not a readable safetensors file"):
        models.load(path)


def test_missing_files_name_the_path(colocated, tmp_path):
    _model, path = colocated
    (path / "model.safetensors").unlink()
    with pytest.raises(FileNotFoundError, match="ckpt/model.safetensors: weights file not found"):
        models.load(path)
    with pytest.raises(FileNotFoundError, match="no checkpoint folder there and no embedded model"):
        models.load(tmp_path / "nothing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="empty/config.json: not found"):
        models.load(tmp_path / "empty")


def test_embedded_models_load_by_name(colocated, tmp_path, monkeypatch):
    model, path = colocated
    monkeypatch.setattr(models, "EMBEDDED_DIR", path.parent)
    assert models.available() == ["ckpt"]
    loaded = models.load("ckpt")
    torch.testing.assert_close(loaded.unet.conv_in.weight, model.unet.conv_in.weight, rtol=0, atol=0)
    monkeypatch.setattr(models, "EMBEDDED_DIR", tmp_path / "no-such-folder")
    assert models.available() == []


def test_load_to_a_device_and_trainable_parameters(colocated):
    _model, path = colocated
    loaded = models.load(path, device="cpu")
    assert all(p.device.type == "cpu" and p.requires_grad for p in loaded.parameters())
    assert all(p.dtype == torch.float32 for p in loaded.parameters())
