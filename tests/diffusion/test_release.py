"""The authors' releases as downloaded: archives (.tar.lz4, .tar.gz, .tar) and folders, the
JAX/Flax format beside the diffusers one, unsafe members, truncation and wrong variants.

The releases are tiny fakes built by `fake_releases` from the same random weights in both
official layouts; nothing is downloaded."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import shutil
import tarfile
from pathlib import Path

import pytest
import torch

from tests import fake_releases as fr
import matview.diffusion.models as models
from matview.core import variants
from matview.diffusion import flax_import, release
from matview.diffusion.network import UNet
from matview.diffusion.weights_import import import_weights

FIXTURES = Path(__file__).resolve().parents[2] / ".." / "shared" / "fixtures"
TINY = FIXTURES / "unet_tiny"
FLASH_MODE = "CONVNEXT_V1_DIRECT_RAST_IMAGES_MODE"
ENV_MODE = "CONVNEXT_V1_DIRECT_RENDERED_IMAGES_MODE"


@pytest.fixture(scope="module")
def weights() -> dict[str, torch.Tensor]:
    """One set of random weights of the tiny flash network, in the fork's layout."""
    return fr.random_tensors(fr.diffusers_shapes(fr.diffusers_config()), seed=0)


@pytest.fixture(scope="module")
def folders(tmp_path_factory, weights) -> dict[str, Path]:
    """The same weights as an unpacked diffusers release and an unpacked JAX release (the
    latter unpruned: `params` holds other weights, `ema` these)."""
    root = tmp_path_factory.mktemp("releases")
    other = fr.random_tensors(fr.diffusers_shapes(fr.diffusers_config()), seed=1)
    return {
        "diffusers": fr.write_diffusers(root / "flash_v1_diffusers", fr.diffusers_config(), weights),
        "jax": fr.write_jax(root / "flash_v1_jax", fr.jax_mode(["rast_flash", "rast_halfway"], FLASH_MODE), weights,
                            params=other),
    }


@pytest.fixture(scope="module")
def imported(folders, tmp_path_factory) -> dict[str, Path]:
    out = tmp_path_factory.mktemp("imported")
    return {kind: import_weights(folder, out / kind) for kind, folder in folders.items()}


def _io(model):
    generator = torch.Generator().manual_seed(3)
    x = torch.randn(2, 10, 32, 32, generator=generator)
    cond = torch.randn(2, 6, 32, 32, generator=generator)
    return x, torch.tensor([999.0, 250.0]), cond


def test_both_formats_give_the_same_tensors(imported, weights):
    diffusers, jax = models.load(imported["diffusers"]), models.load(imported["jax"])
    ours, theirs = diffusers.unet.state_dict(), jax.unet.state_dict()
    assert set(ours) == set(theirs) and len(ours) == len(weights)
    for key in ours:
        torch.testing.assert_close(theirs[key], ours[key], rtol=0, atol=0, msg=key)
    assert diffusers.variant is jax.variant is variants.COLOCATED


def test_both_formats_give_the_same_outputs(imported):
    """Each import reproduces its own release's network; they differ only in two flax details
    (GroupNorm epsilon 1e-6, GELU's tanh approximation). With those set alike the outputs are
    bit-identical; as imported they agree to float32 noise."""
    diffusers, jax = models.load(imported["diffusers"]), models.load(imported["jax"])
    differing = {f.name for f in dataclasses.fields(diffusers.unet.config)
                 if getattr(diffusers.unet.config, f.name) != getattr(jax.unet.config, f.name)}
    assert differing == {"norm_eps", "mid_activation"}
    assert (jax.unet.config.norm_eps, jax.unet.config.mid_activation) == (1e-6, "gelu_tanh")
    x, t, cond = _io(diffusers)
    aligned = UNet(jax.unet.config.replace(norm_eps=1e-5, mid_activation="gelu"))
    aligned.load_state_dict(jax.unet.state_dict())
    with torch.no_grad():
        reference = diffusers(x, t, cond)
        as_imported = jax(x, t, cond)
        same_network = aligned(torch.cat([x, cond], 1), t)
    torch.testing.assert_close(same_network, reference, rtol=0, atol=0)
    assert (as_imported - reference).abs().max().item() <= 1e-4 * reference.abs().max().item()


def test_jax_import_reads_the_ema_weights_and_records_the_mode(imported):
    config = models.read_config(imported["jax"])
    provenance = config.provenance
    assert provenance["format"] == "jax" and provenance["params_tree"] == "ema" and provenance["step"] == 123_456
    assert provenance["mode"] == FLASH_MODE and provenance["variant_from"] == "the checkpoint's mode.json"
    assert provenance["resolution"] == 256 and config.schedule["sampler_compat"] == "jax"
    assert config.unet.compat_swapped_heads and config.unet.timestep_scale == pytest.approx(1e-3)
    assert config.unet.time_channels == 128 and config.unet.time_embed_dim == 512 and config.unet.norm_groups == 32


@pytest.mark.parametrize("compression", ["lz4", "gz", ""])
@pytest.mark.parametrize("kind", ["jax", "diffusers"])
def test_archives_as_downloaded(folders, imported, tmp_path, kind, compression):
    archive = fr.pack(folders[kind], tmp_path / (folders[kind].name + ".tar" + (f".{compression}" if compression else "")),
                      compression)
    dest = import_weights(archive, tmp_path / "out")
    provenance = models.read_config(dest).provenance
    assert provenance["archive"] == archive.name and provenance["member"] == folders[kind].name
    assert provenance["archive_sha256"] == hashlib.sha256(archive.read_bytes()).hexdigest()
    expected = models.load(imported[kind]).unet.state_dict()
    for key, tensor in models.load(dest).unet.state_dict().items():
        torch.testing.assert_close(tensor, expected[key], rtol=0, atol=0)
    # unpacked into a staging folder beside the destination, gone again
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([archive.name, "out"])


def test_archives_are_streamed_in_chunks(folders, tmp_path, monkeypatch):
    """The archive is read in bounded pieces (never whole), every byte once, for the hash."""
    archive = fr.pack(folders["jax"], tmp_path / "flash_v1_jax.tar.lz4", "lz4")
    sizes = []
    read = release._HashingReader.read

    def recording(self, size=-1):
        sizes.append(size)
        return read(self, size)

    monkeypatch.setattr(release._HashingReader, "read", recording)
    digest = release.unpack(archive, tmp_path / "unpacked")
    assert digest == hashlib.sha256(archive.read_bytes()).hexdigest()
    assert sizes and all(0 < size <= release.CHUNK for size in sizes), sorted(set(sizes))
    assert archive.stat().st_size > 4 * release.CHUNK  # so a whole-file read would have shown
    assert sorted(p.name for p in (tmp_path / "unpacked" / "flash_v1_jax").iterdir()) == ["checkpoint.msgpack", "mode.json"]


def test_the_official_tiny_fixture_as_a_lz4_release(tmp_path):
    folder = tmp_path / "flash_v1_diffusers"
    shutil.copytree(TINY, folder)
    (folder / "io.npz").unlink()
    archive = fr.pack(folder, tmp_path / "flash_v1_diffusers.tar.lz4", "lz4")
    shutil.rmtree(folder)
    model = models.load(import_weights(archive, tmp_path / "out"))
    import numpy as np

    io = dict(np.load(TINY / "io.npz"))
    x = torch.from_numpy(io["x"])
    with torch.no_grad():
        out = model(x[:, :10], torch.from_numpy(io["timestep_sched"]), x[:, 10:])
    reference = torch.from_numpy(io["out"])
    assert (out - reference).abs().max().item() <= 1e-4 * reference.abs().max().item()
    assert models.read_config(tmp_path / "out").provenance["resolution"] == 64  # the config's sample_size


def test_archive_kind_is_read_from_the_bytes(folders, tmp_path):
    archive = fr.pack(folders["jax"], tmp_path / "renamed.bin", "lz4")
    assert release.archive_kind(archive) == "lz4"
    assert models.read_config(import_weights(archive, tmp_path / "out", variant="colocated")).variant is variants.COLOCATED
    (tmp_path / "notes.txt").write_text("hello")
    with pytest.raises(release.ReleaseError, match="not a .tar.lz4, .tar.gz or .tar archive"):
        import_weights(tmp_path / "notes.txt", tmp_path / "out2")


@pytest.mark.parametrize("kind, message", [
    ("parent", "climbs out with '..'"),
    ("absolute", "has an absolute path"),
    ("symlink", "is a symbolic link"),
    ("hardlink", "is a hard link"),
])
def test_unsafe_members_refuse_the_archive(tmp_path, kind, message):
    work = tmp_path / "work"
    work.mkdir()
    archive = fr.evil_archive(work / "flash_v1_jax.tar", kind)
    with pytest.raises(release.ReleaseError, match=f"{message}.*refusing the archive"):
        import_weights(archive, work / "out")
    assert not (tmp_path / "escaped").exists() and not (work / "escaped").exists()
    assert sorted(p.name for p in work.iterdir()) == ["flash_v1_jax.tar"]  # no staging folder left behind


@pytest.mark.parametrize("compression", ["lz4", "gz", ""])
def test_a_truncated_archive_is_one_clear_error(folders, tmp_path, compression):
    archive = fr.pack(folders["jax"], tmp_path / "flash_v1_jax.tar", compression)
    data = archive.read_bytes()
    archive.write_bytes(data[: len(data) * 2 // 3])
    with pytest.raises(release.ReleaseError, match="truncated or corrupt .* archive.*download it again"):
        import_weights(archive, tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_a_truncated_flax_checkpoint_is_one_clear_error(folders, tmp_path):
    folder = shutil.copytree(folders["jax"], tmp_path / "flash_v1_jax")
    data = (folder / "checkpoint.msgpack").read_bytes()
    (folder / "checkpoint.msgpack").write_bytes(data[: len(data) // 2])
    with pytest.raises(models.CheckpointError, match="checkpoint.msgpack: not a readable flax checkpoint.*truncated"):
        import_weights(folder, tmp_path / "out")


def test_wrong_variant_checkpoints(weights, tmp_path):
    shapes = fr.diffusers_shapes(fr.diffusers_config(in_channels=13))
    natural = fr.random_tensors(shapes, seed=2)
    env = fr.write_jax(tmp_path / "env_v1_jax", fr.jax_mode(["render"], ENV_MODE), natural)
    archive = fr.pack(env, tmp_path / "env_v1_jax.tar.lz4", "lz4")
    assert models.read_config(import_weights(archive, tmp_path / "ok")).variant is variants.NATURAL
    with pytest.raises(ValueError, match="wrong variant: the checkpoint is a natural model .*inputs \\['render'\\].*not a colocated"):
        import_weights(archive, tmp_path / "out", variant="colocated")
    mislabelled = shutil.copy(archive, tmp_path / "flash_v1_jax.tar.lz4")
    with pytest.raises(ValueError, match="wrong variant: the release's file name says colocated but its mode.json makes it a natural"):
        import_weights(mislabelled, tmp_path / "out")
    diffusers = fr.write_diffusers(tmp_path / "converted", fr.diffusers_config(in_channels=13), natural)
    with pytest.raises(ValueError, match="wrong variant: --variant says colocated, but the network takes 3 condition channels"):
        import_weights(diffusers, tmp_path / "out", variant="colocated")
    assert not (tmp_path / "out").exists()


def test_the_variant_comes_from_the_release_name_for_diffusers(weights, tmp_path):
    fnf = fr.write_diffusers(tmp_path / "fnf_v1_diffusers", fr.diffusers_config(), weights)
    config = models.read_config(import_weights(fnf, tmp_path / "out"))
    assert config.variant is variants.FLASH_NO_FLASH and config.provenance["variant_from"] == "the release's file name"
    plain = fr.write_diffusers(tmp_path / "some_checkpoint", fr.diffusers_config(), weights)
    config = models.read_config(import_weights(plain, tmp_path / "out2"))
    assert config.variant is variants.COLOCATED and config.provenance["variant_from"].startswith("the input width")


def test_release_names():
    assert release.release_model_name("flash_v1_jax.tar.lz4") == "flash_v1"
    assert release.release_model_name("/x/env_v1_diffusers") == "env_v1"
    assert release.release_model_name("unconditonal_v1_jax.tar.lz4") == "unconditional_v1"
    assert release.release_model_name("fnf_v1_diffusers.tar.gz") == "fnf_v1"
    assert release.release_model_name("unconditional_v1_corrected_jax.tar.lz4") == "unconditional_v1_corrected"
    assert variants.from_release_name("flash_v1_jax.tar.lz4") is variants.COLOCATED
    assert variants.from_release_name("env_v1_diffusers") is variants.NATURAL
    assert variants.from_release_name("fnf_v1_jax") is variants.FLASH_NO_FLASH
    assert variants.from_release_name("unconditonal_v1_jax.tar.lz4") is variants.UNCONDITIONAL
    assert variants.from_release_name("unet_tiny") is None


def test_several_or_no_checkpoints_are_named(folders, tmp_path):
    both = tmp_path / "both"
    for folder in folders.values():
        shutil.copytree(folder, both / folder.name)
    with pytest.raises(release.ReleaseError, match="holds 2 checkpoints"):
        import_weights(both, tmp_path / "out")
    empty = tmp_path / "empty" / "inside"
    empty.mkdir(parents=True)
    (empty / "README.txt").write_text("nothing")
    with tarfile.open(tmp_path / "empty.tar", "w") as tar:
        tar.add(empty.parent, arcname="empty")
    with pytest.raises(release.ReleaseError, match="no MatFusion checkpoint inside \\(or the archive is truncated\\)"):
        import_weights(tmp_path / "empty.tar", tmp_path / "out")
    pickled = tmp_path / "pickled"
    pickled.mkdir()
    (pickled / "config.json").write_text(json.dumps(fr.diffusers_config()))
    (pickled / "diffusion_pytorch_model.bin").write_bytes(b"\x80\x04")
    with pytest.raises(release.ReleaseError, match="diffusion_pytorch_model.bin \\(a pickle\\), which matview does not load"):
        import_weights(pickled, tmp_path / "out")


def test_flax_paths_map_onto_the_fork_keys():
    assert flax_import.official_key("down_blocks/resnet_2_1/conv_extra/kernel") == "down_blocks.1.resnets.0.time_emb_proj.weight"
    assert flax_import.official_key("up_blocks/attention_3_2/proj_attn/bias") == "up_blocks.2.attentions.1.to_out.0.bias"
    assert flax_import.official_key("mid_block/attention_1/group_norm/scale") == "mid_block.attentions.0.group_norm.weight"
    assert flax_import.official_key("down_blocks/downsample_1/conv/kernel") == "down_blocks.0.downsamplers.0.conv.weight"
    assert flax_import.official_key("up_blocks/conv_out/kernel") == "conv_out.weight"
    assert flax_import.official_key("linear_2/bias") == "time_embedding.linear_2.bias"
    with pytest.raises(ValueError, match="unknown parameter 'up_blocks/resnet_1_1/norm_2/scale'"):
        flax_import.official_key("up_blocks/resnet_1_1/norm_2/scale")


def test_the_paper_mode_maps_onto_the_paper_network():
    """The released flash mode (config.py's CONVNEXT_V1 defaults) is the fork's paper network."""
    from matview.diffusion.network import count_parameters
    from matview.diffusion.weights_import import unet_config_from_diffusers

    mode = fr.jax_mode(["rast_flash", "rast_halfway"], FLASH_MODE, features=[128, 256, 512, 512, 1024, 1024], layers=2)
    del mode["noise_model"]["layers_per"]  # the reference's default, 2
    ours = flax_import.unet_config_from_mode(mode)
    fork = unet_config_from_diffusers(json.loads((FIXTURES / "unet_paper_config.json").read_text()))
    assert ours.replace(norm_eps=fork.norm_eps, mid_activation=fork.mid_activation) == fork
    with torch.device("meta"):
        assert count_parameters(UNet(ours)) == 256_069_770


@pytest.mark.parametrize("change, message", [
    ({"block": "resnet"}, "noise_model.block='resnet' is not supported"),
    ({"magic": 1}, "unknown noise_model keys \\['magic'\\]"),
])
def test_modes_that_do_not_fit_are_rejected(change, message):
    mode = fr.jax_mode(["rast_flash", "rast_halfway"], FLASH_MODE)
    mode["noise_model"].update(change)
    with pytest.raises(ValueError, match=message):
        flax_import.unet_config_from_mode(mode)
    with pytest.raises(ValueError, match="condition='clip' is not supported"):
        flax_import.unet_config_from_mode({**fr.jax_mode(["render"], ENV_MODE), "condition": "clip"})
    with pytest.raises(ValueError, match="takes inputs \\['rast_flash'\\], which no matview variant takes"):
        flax_import.variant_from_mode(fr.jax_mode(["rast_flash"], "CONVNEXT_V1_DIRECT_RAST_NOHALFWAY_IMAGES_MODE"))
