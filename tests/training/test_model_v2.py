"""Model v2: the space-to-depth stem, the real training data (CC0 sets, photo albedos), and the
v2 network through training, export and capture at tiny sizes."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch
from torch.utils.flop_counter import FlopCounterMode

from matview.diffusion import models
from matview.capture import capture
from matview.diffusion.network import UNet, UNetConfig
from matview.core.io import MaterialError, load_photo, write_image
from matview.core.maps import height_from_normals, normals_from_height
from matview.core.materials import load_material
from training import loop
from training.configs import CONFIGS, DEFAULT_CC0_MATERIALS, V2_UNET
from training.datasets import MaterialFolder
from training.photo_albedo import PhotoAlbedoMaterials, albedo_from_flash_photo
from training.pipeline import TrainingBatches

CC0 = Path(DEFAULT_CC0_MATERIALS)
TINY_V2 = dict(V2_UNET, widths=[8, 16], norm_groups=4, time_channels=8, time_embed_dim=16, attention_heads=2)

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.mark.parametrize("patch", [2, 4])
def test_space_to_depth_stem_keeps_the_image_size(patch):
    config = UNetConfig(in_channels=16, widths=(8, 16), attention_levels=(), attention_heads=2, norm_groups=4,
                        time_channels=8, time_embed_dim=16, patch_size=patch)
    net = UNet(config)
    assert config.size_multiple == 2 * patch
    assert net.conv_in.in_channels == 16 * patch**2 and net.conv_out.out_channels == 10 * patch**2
    out = net(torch.randn(2, 16, 8 * patch, 4 * patch), torch.tensor([3.0, 900.0]))
    assert out.shape == (2, 10, 8 * patch, 4 * patch)
    # every pixel of a patch has its own output: the stem is not a nearest-neighbour upsample
    assert (out[:, :, 0::patch, 0::patch] - out[:, :, 1::patch, 1::patch]).abs().max() > 1e-4
    with pytest.raises(ValueError, match=f"multiples of {2 * patch}"):
        net(torch.randn(1, 16, 2 * patch + patch, 4 * patch), 5.0)


def test_patch_size_round_trips_and_old_configs_read_as_one():
    config = UNetConfig(patch_size=4)
    assert UNetConfig.from_dict(json.loads(json.dumps(config.to_dict()))).patch_size == 4
    old = config.to_dict()
    del old["patch_size"]
    assert UNetConfig.from_dict(old).patch_size == 1
    with pytest.raises(ValueError, match="patch_size"):
        UNetConfig(patch_size=3)


def test_v2_config_is_cheaper_and_its_stem_keeps_every_patch_value():
    config = CONFIGS["colocated-v2"]
    assert config.unet_overrides == V2_UNET and config.init_from is None
    assert config.data["resolution"] == 128
    with torch.device("meta"):  # on the CPU, inference runs oneDNN ops that the counter cannot see
        model = models.build(config.model_preset, "colocated", **{k: tuple(v) if isinstance(v, list) else v
                                                                    for k, v in config.unet_overrides.items()})
        with torch.no_grad(), FlopCounterMode(display=False) as flops:
            model(torch.empty(1, 10, 256, 256), torch.tensor([500.0]), torch.empty(1, 6, 256, 256))
    unet = model.unet.config
    assert unet.patch_size == 2
    assert flops.get_total_flops() < 10e9  # v1: 37 GFLOP per replicate-forward at 256²
    # at low noise the network must reproduce every pixel of a patch: a level 0 narrower than the
    # patch's SVBRDF values (session 5's 4×4 stem into 48 channels) cannot, and samples noise
    assert unet.widths[0] >= unet.patch_size**2 * 10


def test_v2_network_trains_exports_and_captures(tmp_path):
    """A tiny v2-shaped network through training.train's loop, export and matview capture."""
    run = tmp_path / "run"
    loop.training_loop(run_dir=run, data={"sources": ["procedural"], "resolution": 16}, max_steps=2,
                       model_preset="tiny", unet_overrides=TINY_V2, variant="colocated", batch_size=2,
                       checkpoint_every=1, log_every=1, device="cpu", num_threads=1)
    exported = loop.export_ema(run, tmp_path / "model")
    model = models.load(exported)
    assert model.unet.config.patch_size == V2_UNET["patch_size"]
    photo = torch.rand(3, 32, 32) * 0.5
    result = capture([photo], variant="colocated", model=model, num_seeds=2, steps=2, resolution=32, progress=False)
    assert result.replicates.shape == (2, 10, 32, 32)
    multiple = model.unet.config.size_multiple
    with pytest.raises(ValueError, match=f"multiple of {multiple}"):
        capture([photo], variant="colocated", model=model, num_seeds=1, steps=1, resolution=32 + multiple // 2,
                progress=False)


# --- CC0 sets ---------------------------------------------------------------------------------


def test_cc0_sets_load_through_the_importer():
    folder = MaterialFolder(CC0, 32)
    assert len(folder) == 37
    maps = folder[0]
    assert maps.shape == (10, 32, 32) and maps[:7].min() >= 0 and maps[:7].max() <= 1


def test_cc0_normals_follow_their_height_maps_opengl():
    """Where a set has a height map, its loaded normals agree with normals derived from it (the
    OpenGL convention, +y up); flipping y (DirectX) would make the y components disagree."""
    with_height = sorted(p.parent for p in CC0.glob("*/height.png"))
    assert len(with_height) >= 15
    agreements = []
    for folder in with_height:
        normals = load_material(folder, 128).normals
        height = load_photo(folder / "height.png", 128, linearize=False)[:1]
        derived = normals_from_height(height * 0.05)
        agreements.append(float(torch.corrcoef(torch.stack([normals[1].flatten(), derived[1].flatten()]))[0, 1]))
    assert sum(a > 0 for a in agreements) >= 0.8 * len(agreements), agreements


# --- photo albedos -------------------------------------------------------------------------


def _flash_photo(albedo: torch.Tensor) -> torch.Tensor:
    """albedo (3, S, S) under a centred flash: cos⁴-like falloff and a sharp highlight."""
    size = albedo.shape[-1]
    y, x = torch.meshgrid(torch.linspace(-1, 1, size), torch.linspace(-1, 1, size), indexing="ij")
    falloff = 1.0 / (1.0 + 0.8 * (x**2 + y**2)) ** 2
    highlight = 6.0 * torch.exp(-(x**2 + y**2) / (2 * 0.04**2))
    return albedo * falloff + highlight * 0.08


def test_flash_falloff_and_highlight_are_removed():
    generator = torch.Generator().manual_seed(0)
    texture = torch.rand(1, 1, 32, 32, generator=generator)
    albedo = torch.nn.functional.interpolate(texture, size=128, mode="bilinear")[0].expand(3, -1, -1) * 0.4 + 0.1
    photo = _flash_photo(albedo)
    recovered = albedo_from_flash_photo(photo)

    def correlation(a, b):
        return float(torch.corrcoef(torch.stack([a[0].flatten(), b[0].flatten()]))[0, 1])

    def centre_over_corners(image):
        return float(image[:, 40:88, 40:88].mean() / torch.cat([image[:, :24, :24], image[:, -24:, -24:]]).mean())

    assert centre_over_corners(photo) > 3 and centre_over_corners(recovered) < 1.5  # albedo: 1.02
    assert correlation(recovered, albedo) > correlation(photo, albedo) + 0.1
    assert recovered[:, 56:72, 56:72].max() < 2 * recovered.mean()  # the highlight is gone


def test_photo_albedo_materials_are_valid_correlated_and_reproducible(tmp_path):
    generator = torch.Generator().manual_seed(1)
    for k in range(3):
        albedo = torch.rand(3, 8, 8, generator=generator).repeat_interleave(8, 1).repeat_interleave(8, 2) * 0.5
        write_image(tmp_path / f"flash-{k}.png", _flash_photo(albedo).clamp(0, 1).pow(1 / 2.2).permute(1, 2, 0))
    (tmp_path / "set").mkdir()
    write_image(tmp_path / "set" / "basecolor.png", torch.full((64, 64, 3), 0.5))
    source = PhotoAlbedoMaterials([tmp_path / "flash-*.png", tmp_path / "set" / "basecolor.png"], 64, seed=3)
    assert len(source.names) == 4 and len(source) > 1000
    items = [source[i] for i in range(40)]
    for maps in items:
        assert maps.shape == (10, 64, 64) and maps[:7].min() >= 0 and maps[:7].max() <= 1
        assert torch.allclose(maps[7:].norm(dim=0), torch.ones(1), atol=1e-4) and maps[9].min() > 0
    assert torch.equal(source[7], items[7])
    assert not torch.equal(source[0], source[4])  # same albedo, another recolouring and maps
    # the normals come from the albedo's own detail: the height correlates with its luminance
    textured = items[1]
    height = height_from_normals(textured[7:])[0]
    luminance = textured[:3].mean(0)
    assert abs(float(torch.corrcoef(torch.stack([height.flatten(), luminance.flatten()]))[0, 1])) > 0.2
    with pytest.raises(ValueError, match="no .jpg"):
        PhotoAlbedoMaterials([tmp_path / "missing-*.png"], 64)


def test_pipeline_reads_the_photo_albedo_spec(tmp_path):
    write_image(tmp_path / "flash.png", torch.full((32, 32, 3), 0.4))
    batches = TrainingBatches([f"photo-albedo:{tmp_path / '*.png'}"], resolution=16, folder_size=32, batch_size=2,
                              variant="colocated")
    batch = batches.batch_at(0)
    assert batch["x0"].shape == (2, 10, 16, 16) and batch["cond"].shape == (2, 6, 16, 16)
    assert not math.isnan(float(batch["x0"].sum()))
