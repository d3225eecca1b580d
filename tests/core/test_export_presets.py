"""Issue 16, export presets: each preset's names, packing and normal convention, and the way back
through `load_material` (with the manifest, and by the file names alone where they say enough)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from matview.cli import main
from matview.core.export_presets import MANIFEST, PRESETS, displacement_map, export_preset
from matview.core.io import read_image
from matview.core.maps import SVBRDF, normals_from_height
from matview.core.materials import load_material, save_material

SIZE = 64

EXPECTED_NAMES = {
    "gltf": {"oak.gltf", "oak_baseColor.png", "oak_occlusionRoughnessMetallic.png", "oak_normal.png", "oak_displacement.png"},
    "polyhaven": {"oak_diff_64px.png", "oak_rough_64px.png", "oak_metal_64px.png", "oak_nor_gl_64px.png", "oak_disp_64px.png"},
    "ambientcg": {"oak_64PX-PNG_Color.png", "oak_64PX-PNG_Roughness.png", "oak_64PX-PNG_Metalness.png",
                  "oak_64PX-PNG_NormalGL.png", "oak_64PX-PNG_NormalDX.png", "oak_64PX-PNG_Displacement.png"},
    "unreal": {"T_oak_BC.png", "T_oak_ORM.png", "T_oak_N.png", "T_oak_H.png"},
    "unity": {"oak_Albedo.png", "oak_MetallicSmoothness.png", "oak_Normal.png", "oak_Height.png"},
    "blender": {"oak_BaseColor.png", "oak_Roughness.png", "oak_Metallic.png", "oak_Normal.png", "oak_Displacement.png"},
}
# the presets whose file names alone tell load_material every role and convention
READABLE_BY_NAMES = ("gltf", "polyhaven", "ambientcg", "unity", "blender")


def bumpy_material() -> SVBRDF:
    """A metal-rough-representable material (dielectric and metal regions) on a known height field."""
    y, x = torch.meshgrid(torch.linspace(-1, 1, SIZE), torch.linspace(-1, 1, SIZE), indexing="ij")
    height = (0.08 * torch.exp(-((x - 0.3) ** 2 + (y + 0.2) ** 2) / 0.1) - 0.05 * torch.exp(-((x + 0.4) ** 2 + (y - 0.4) ** 2) / 0.05))[None]
    metallic = (x > 0.5).float()[None]
    base = torch.stack([0.2 + 0.6 * (x + 1) / 2, 0.3 + 0.2 * (y + 1) / 2, torch.full_like(x, 0.5)])
    diffuse = base * (1 - metallic)
    specular = (base * metallic + 0.04 * (1 - metallic)).clamp(0, 1)
    roughness = (0.2 + 0.6 * (y + 1) / 2)[None]
    return SVBRDF.from_parts(diffuse, specular, roughness, normals_from_height(height)), height


@pytest.mark.parametrize("preset", sorted(PRESETS))
def test_each_preset_round_trips_with_its_names_packing_and_normals(tmp_path, preset):
    material, _ = bumpy_material()
    paths = export_preset(material, tmp_path / preset, "oak", preset)
    assert {p.name for p in (tmp_path / preset).iterdir()} == EXPECTED_NAMES[preset] | {MANIFEST}
    loaded = load_material(tmp_path / preset)
    error = (loaded.tensor - material.tensor).abs()
    assert error[0:6].max() < 0.01 and error[6].max() < 0.005 and error[7:10].max() < 0.01  # 8-bit steps
    stored_y = read_image(paths["normal"])[..., 1] * 2 - 1
    y_up = material.normals[1].numpy()                              # OpenGL: +y towards the image top
    expected_y = y_up if PRESETS[preset].normal_convention == "gl" else -y_up
    assert np.abs(stored_y - expected_y).max() < 0.01 and np.abs(y_up).max() > 0.2
    if "orm" in paths:
        orm = read_image(paths["orm"])
        assert np.allclose(orm[..., 0], 1.0) and np.abs(orm[..., 1] - material.roughness[0].numpy()).max() < 0.005
    if "metallic_smoothness" in paths:
        packed = read_image(paths["metallic_smoothness"])
        assert packed.shape[2] == 4 and np.abs(packed[..., 3] - (1 - material.roughness[0].numpy())).max() < 0.005
    manifest = json.loads(paths["manifest"].read_text())
    assert manifest["preset"] == preset and manifest["normal_convention"] == PRESETS[preset].normal_convention


@pytest.mark.parametrize("preset", READABLE_BY_NAMES)
def test_presets_read_back_by_their_file_names_alone(tmp_path, preset):
    """Without the manifest (files copied into another tool's folder): the names still say it,
    base colour then read as gamma 2.2, so within the sRGB-vs-2.2 difference."""
    material, _ = bumpy_material()
    paths = export_preset(material, tmp_path, "oak", preset)
    paths["manifest"].unlink()
    loaded = load_material(tmp_path)
    error = (loaded.tensor - material.tensor).abs()
    assert error[0:6].max() < 0.03 and error[6].max() < 0.005 and error[7:10].max() < 0.01


def test_sixteen_bit_and_exr_keep_more_precision(tmp_path):
    material, _ = bumpy_material()
    errors = {}
    for format in ("png", "png16", "exr"):
        export_preset(material, tmp_path / format, "oak", "polyhaven", format=format)
        errors[format] = float((load_material(tmp_path / format).tensor - material.tensor).abs().max())
    assert errors["png16"] < errors["png"] / 10 and errors["exr"] < errors["png"] / 3
    assert (tmp_path / "exr" / "oak_diff_64px.exr").is_file()
    with pytest.raises(ValueError, match="glTF 2.0 allows PNG"):
        export_preset(material, tmp_path / "gltf", "oak", "gltf", format="exr")


def test_displacement_is_the_height_the_normals_came_from(tmp_path):
    material, height = bumpy_material()
    shown, extent = displacement_map(material)
    y, x = np.mgrid[0:SIZE, 0:SIZE]
    design = np.stack([np.ones(SIZE * SIZE), x.ravel(), y.ravel()], axis=1)
    truth = height.flatten().numpy()
    truth = truth - design @ np.linalg.lstsq(design, truth, rcond=None)[0]  # the export removes a tilt
    assert np.corrcoef(shown.flatten().numpy(), truth)[0, 1] > 0.99
    assert extent == pytest.approx(float(truth.max() - truth.min()), rel=0.1)
    paths = export_preset(material, tmp_path, "oak", "gltf", physical_size=0.5)
    manifest = json.loads(paths["manifest"].read_text())
    assert manifest["displacement_range_m"] == pytest.approx(extent * 0.25)
    assert json.loads(paths["gltf"].read_text())["nodes"][0]["scale"] == [0.25, 0.25, 0.25]


def test_one_material_per_folder_and_clear_errors(tmp_path):
    material, _ = bumpy_material()
    export_preset(material, tmp_path, "oak", "blender")
    export_preset(material, tmp_path, "oak", "blender")                 # the same material again: fine
    with pytest.raises(ValueError, match="holds the exported material 'oak'"):
        export_preset(material, tmp_path, "pine", "blender")
    with pytest.raises(ValueError, match="unknown export preset 'maya'"):
        export_preset(material, tmp_path / "x", "oak", "maya")
    with pytest.raises(ValueError, match="physical size"):
        export_preset(material, tmp_path / "x", "oak", "unreal", physical_size=-1.0)


def test_cli_exports_a_capture_folder(tmp_path, capsys):
    material, _ = bumpy_material()
    save_material(material.tensor, tmp_path / "seed-0003")
    assert main(["export", str(tmp_path / "seed-0003"), "--preset", "unreal", "--format", "png16",
                 "-o", str(tmp_path / "ue")]) == 0
    assert (tmp_path / "ue" / "T_seed-0003_ORM.png").is_file() and "wrote unreal export" in capsys.readouterr().out
    assert (load_material(tmp_path / "ue").tensor - material.tensor).abs().max() < 0.02
