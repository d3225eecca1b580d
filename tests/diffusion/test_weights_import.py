"""Official diffusers-fork checkpoints: config reading, key mapping, numerics vs the fixtures."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file, save_file

import matview.diffusion.models as models
from matview.cli import main
from matview.diffusion.schedule import sampling_mode
from matview.diffusion.network import UNet, count_parameters, timestep_embedding
from matview.diffusion.weights_import import (
    convert_state_dict,
    import_weights,
    matview_key,
    unet_config_from_diffusers,
)

FIXTURES = Path(__file__).resolve().parents[2] / ".." / "shared" / "fixtures"
TINY = FIXTURES / "unet_tiny"


def _keys(path: Path) -> dict[str, tuple[int, ...]]:
    shapes = {}
    for line in path.read_text().splitlines():
        if line.startswith("#") or not line.strip():
            continue
        name, shape, _dtype = line.split("\t")
        shapes[name] = tuple(int(v) for v in shape.strip("()").split(",") if v.strip())
    return shapes


@pytest.fixture(scope="module")
def imported(tmp_path_factory) -> Path:
    dest = tmp_path_factory.mktemp("imported") / "tiny"
    assert main(["import-weights", str(TINY), "-o", str(dest)]) == 0
    return dest


@pytest.fixture(scope="module")
def io() -> dict[str, np.ndarray]:
    return dict(np.load(TINY / "io.npz"))


def test_imported_tiny_model_reproduces_the_reference_output(imported, io):
    model = models.load(imported)
    assert model.variant.name == "colocated" and model.unet.config.compat_swapped_heads
    x = torch.from_numpy(io["x"])
    with torch.no_grad():
        out = model(x[:, :10], torch.from_numpy(io["timestep_sched"]), x[:, 10:])
    reference = torch.from_numpy(io["out"])
    error = (out - reference).abs().max().item()
    assert error <= 1e-4 * reference.abs().max().item(), error


def test_imported_tiny_model_intermediates(imported, io):
    unet = models.load(imported).unet
    captured = {}
    unet.time_embed.register_forward_hook(lambda m, i, o: captured.__setitem__("time_embedding", o))
    unet.mid.register_forward_hook(lambda m, i, o: captured.__setitem__("mid_block", o))
    # the fork's down_blocks.k output is level k after its downsampler (if any)
    unet.down[2].resample.register_forward_hook(lambda m, i, o: captured.__setitem__("down_block_2", o))
    # level 3 has no attention and no downsampler: its output is its last block's
    unet.down[3].blocks[-1].register_forward_hook(lambda m, i, o: captured.__setitem__("down_block_3", o))
    t = torch.from_numpy(io["timestep_sched"])
    with torch.no_grad():
        unet(torch.from_numpy(io["x"]), t)
        captured["time_proj"] = timestep_embedding(unet.network_time(t, 2, torch.device("cpu")),
                                                   unet.config.time_channels, unet.config.time_max_period)
    for name in ("time_proj", "time_embedding", "down_block_2", "down_block_3", "mid_block"):
        reference = torch.from_numpy(io[name])
        error = (captured[name] - reference).abs().max().item()
        assert error <= 1e-5 * max(1.0, reference.abs().max().item()), (name, error)


def test_scalar_timestep_gives_the_batched_result(imported, io):
    model = models.load(imported)
    x = torch.from_numpy(io["x"])
    with torch.no_grad():
        batched = model(x[:1, :10], torch.tensor([999.0]), x[:1, 10:])
        scalar = model(x[:1, :10], 999.0, x[:1, 10:])
    torch.testing.assert_close(scalar, batched, rtol=0, atol=0)
    torch.testing.assert_close(batched, torch.from_numpy(io["out"][:1]), rtol=0, atol=1e-4)


def test_imported_checkpoint_records_compat_settings(imported):
    config = json.loads((imported / "config.json").read_text())
    assert config["format"] == "matview-checkpoint" and config["version"] == 1
    assert config["unet"]["norm_groups"] == 8  # read from the config, not assumed 32
    assert config["unet"]["timestep_scale"] == pytest.approx(1e-3)
    assert config["schedule"]["sampler_compat"] == "jax"
    assert config["provenance"]["wrong_heads"] is True
    # the schedule module samples it like the reference JAX Euler-ancestral; our own models
    # sample on their zero-SNR training schedule
    assert sampling_mode(models.load(imported)) == "jax"
    assert sampling_mode(models.build("tiny", "colocated")) == "matview"


def test_no_compat_imports_spatial_attention(tmp_path):
    dest = import_weights(TINY, tmp_path / "spatial", compat=False)
    assert models.read_config(dest).unet.compat_swapped_heads is False


def test_config_reading_matches_the_fork_module_manifests():
    """Every GroupNorm, Conv2d, Linear and Attention of the fork's built models has the same
    settings in ours (norm groups, kernels, strides, paddings, heads)."""
    for config_path, manifest_path in ((TINY / "config.json", TINY / "modules.json"),
                                       (FIXTURES / "unet_paper_config.json", FIXTURES / "unet_paper_flash_modules.json")):
        config = unet_config_from_diffusers(json.loads(config_path.read_text()))
        with torch.device("meta"):
            net = UNet(config)
        ours = dict(net.named_modules())
        levels = len(config.widths)
        checked = 0
        for name, entry in json.loads(manifest_path.read_text()).items():
            if entry["type"] not in ("GroupNorm", "Conv2d", "Linear", "Attention"):
                continue
            probe = ".to_q.weight" if entry["type"] == "Attention" else ".weight"
            module = ours[matview_key(name + probe, levels).removesuffix(probe)]
            if entry["type"] == "GroupNorm":
                assert (module.num_groups, module.num_channels, module.eps) == \
                    (entry["num_groups"], entry["num_channels"], entry["eps"]), name
            elif entry["type"] == "Conv2d":
                assert (module.in_channels, module.out_channels, list(module.kernel_size), list(module.stride),
                        module.groups) == (entry["in_channels"], entry["out_channels"], entry["kernel"],
                                           entry["stride"], entry["groups"]), name
                if list(module.padding) != entry["padding"]:
                    # the fork's Downsample2D pads right/bottom itself when its conv has padding 0
                    assert entry["padding"] == [0, 0] and name.endswith("downsamplers.0.conv"), name
            elif entry["type"] == "Linear":
                assert (module.in_features, module.out_features) == (entry["in_features"], entry["out_features"]), name
            else:
                assert module.heads == entry["heads"] and module.swapped_heads == entry["wrong_heads"], name
            checked += 1
        assert checked > 40


@pytest.mark.parametrize("kind, in_channels, parameters",
                         [("flash", 16, 256_069_770), ("unconditional", 10, 256_062_858)])
def test_paper_key_lists_map_one_to_one(kind, in_channels, parameters):
    suffix = "" if kind == "flash" else "_unconditional"
    official_config = json.loads((FIXTURES / f"unet_paper{suffix}_config.json").read_text())
    keys = _keys(FIXTURES / f"unet_paper_{kind}_keys.txt")
    assert len(keys) == 502
    config = unet_config_from_diffusers(official_config)
    assert config.in_channels == in_channels and config.norm_groups == 32
    with torch.device("meta"):
        net = UNet(config)
        official = {name: torch.empty(shape) for name, shape in keys.items()}
    assert count_parameters(net) == parameters
    ours = net.state_dict()
    converted = convert_state_dict(official, ours, len(config.widths))
    assert set(converted) == set(ours) and len(converted) == 502
    assert len({matview_key(k, 6) for k in keys}) == 502  # injective
    for name, tensor in converted.items():
        assert tensor.shape == ours[name].shape, name


def _copy_tiny(tmp_path: Path) -> Path:
    src = tmp_path / "official"
    shutil.copytree(TINY, src)
    return src


def _edit_config(src: Path, **changes):
    config = json.loads((src / "config.json").read_text())
    config.update(changes)
    (src / "config.json").write_text(json.dumps(config))


def test_unknown_block_type_is_rejected(tmp_path):
    src = _copy_tiny(tmp_path)
    config = json.loads((src / "config.json").read_text())
    _edit_config(src, down_block_types=["ResnetDownBlock2D"] + config["down_block_types"][1:])
    with pytest.raises(ValueError, match="unknown down block type 'ResnetDownBlock2D'"):
        import_weights(src, tmp_path / "out")


@pytest.mark.parametrize("changes, message", [
    ({"flip_sin_to_cos": True}, "flip_sin_to_cos=True is not supported"),
    ({"magic": 1}, "unknown keys \\['magic'\\]"),
    ({"norm_num_groups": 5}, "norm_groups=5 does not divide"),
])
def test_configs_that_do_not_fit_are_rejected(tmp_path, changes, message):
    src = _copy_tiny(tmp_path)
    _edit_config(src, **changes)
    with pytest.raises(ValueError, match=message):
        import_weights(src, tmp_path / "out")


def test_missing_config_key_is_named(tmp_path):
    src = _copy_tiny(tmp_path)
    config = json.loads((src / "config.json").read_text())
    del config["layers_per_block"]
    (src / "config.json").write_text(json.dumps(config))
    with pytest.raises(ValueError, match="config.json: missing key 'layers_per_block'"):
        import_weights(src, tmp_path / "out")


def test_missing_key_is_named(tmp_path):
    src = _copy_tiny(tmp_path)
    tensors = load_file(src / "diffusion_pytorch_model.safetensors")
    del tensors["mid_block.attentions.0.to_k.bias"]
    save_file(tensors, src / "diffusion_pytorch_model.safetensors")
    with pytest.raises(ValueError, match="missing 1 tensors.*mid.attention.to_k.bias"):
        import_weights(src, tmp_path / "out")


def test_unknown_tensor_is_named(tmp_path):
    src = _copy_tiny(tmp_path)
    tensors = load_file(src / "diffusion_pytorch_model.safetensors")
    tensors["down_blocks.0.resnets.0.norm2.weight"] = torch.ones(16)
    save_file(tensors, src / "diffusion_pytorch_model.safetensors")
    with pytest.raises(ValueError, match="unknown key 'down_blocks.0.resnets.0.norm2.weight'"):
        import_weights(src, tmp_path / "out")


def test_shape_mismatch_is_named(tmp_path):
    src = _copy_tiny(tmp_path)
    _edit_config(src, convnext_channels_mult=2)
    with pytest.raises(ValueError, match=r"down.0.blocks.0.expand.weight.*shape \(64, 16, 1, 1\).*\(32, 16, 1, 1\)"):
        import_weights(src, tmp_path / "out")


def test_truncated_safetensors_is_reported(tmp_path):
    src = _copy_tiny(tmp_path)
    weights = src / "diffusion_pytorch_model.safetensors"
    data = weights.read_bytes()
    weights.write_bytes(data[: len(data) // 2])
    with pytest.raises(models.CheckpointError, match="diffusion_pytorch_model.safetensors.*truncated or corrupt"):
        import_weights(src, tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_missing_files_are_named(tmp_path):
    src = _copy_tiny(tmp_path)
    (src / "config.json").unlink()
    with pytest.raises(FileNotFoundError, match="config.json: not found"):
        import_weights(src, tmp_path / "out")


def test_cli_reports_errors_without_a_traceback(tmp_path, capsys):
    assert main(["import-weights", str(tmp_path / "nowhere"), "-o", str(tmp_path / "out")]) == 1
    assert "nowhere: not found (pass a release archive" in capsys.readouterr().err
