from pathlib import Path

import numpy as np
import pytest
import torch

from matview.core import materials
from matview.core.io import MaterialError, read_image, write_image
from matview.core.maps import SVBRDF, flip_normal_convention, normalize_normals, normals_from_height
from matview.core.materials import detect_layout, load_material, save_material
from tests.synthetic_materials import smooth_field, synthetic_svbrdf

torch.set_num_threads(1)

SHARED_MATERIALS = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "materials"
MATERIALGAN = sorted(SHARED_MATERIALS.glob("materialgan-*"))
PYPBR = sorted(SHARED_MATERIALS.glob("pypbr-*"))


def hwc(chw: torch.Tensor) -> np.ndarray:
    return chw.permute(1, 2, 0).numpy()


def chw(path: Path) -> torch.Tensor:
    return torch.from_numpy(read_image(path)).permute(2, 0, 1)


def assert_valid(svbrdf: SVBRDF):
    t = svbrdf.tensor
    assert t.dtype == torch.float32 and t.shape[0] == 10
    assert torch.isfinite(t).all()
    assert t[:7].min() >= 0 and t[:7].max() <= 1
    assert (svbrdf.normals[2] > 0).all()
    assert torch.allclose(svbrdf.normals.norm(dim=0), torch.ones(svbrdf.size), atol=1e-5)


# --- MatFusion layout round trips --------------------------------------------------------


@pytest.mark.parametrize(
    "format, extension, albedo_tol, normal_tol",
    [
        ("png", ".png", 2.2 * 0.5 / 255 + 1e-6, 1.5 / 255),  # gamma-encoded 8-bit quantisation
        ("png16", ".png", 3e-5, 1e-4),
        ("tiff", ".tiff", 3e-5, 1e-4),
        ("exr", ".exr", 1e-6, 1e-6),
    ],
)
def test_save_load_round_trip(tmp_path, format, extension, albedo_tol, normal_tol):
    truth = synthetic_svbrdf()
    folder = save_material(truth, tmp_path / "mat", format=format)
    assert sorted(p.name for p in folder.iterdir()) == sorted(f"{p}{extension}" for p in materials.MATFUSION_PARTS)
    loaded = load_material(folder)
    assert detect_layout(folder).kind == "matfusion"
    assert_valid(loaded)
    assert (loaded.tensor[:6] - truth.tensor[:6]).abs().max() <= albedo_tol
    assert (loaded.roughness - truth.roughness).abs().max() <= (0.5 / 255 + 1e-6 if format == "png" else 1e-5)
    assert (loaded.normals - truth.normals).abs().max() <= normal_tol


def test_saved_files_follow_the_file_conventions(tmp_path):
    truth = synthetic_svbrdf()
    save_material(truth, tmp_path / "png", format="png")
    save_material(truth, tmp_path / "exr", format="exr")
    stored = chw(tmp_path / "png" / "diffuse.png")
    assert torch.allclose(stored, truth.diffuse ** (1 / 2.2), atol=0.5 / 255 + 1e-6)  # gamma 2.2
    assert torch.allclose(chw(tmp_path / "exr" / "diffuse.exr"), truth.diffuse)  # float: linear
    assert torch.allclose(chw(tmp_path / "png" / "roughness.png"), truth.roughness, atol=0.5 / 255 + 1e-6)
    assert torch.allclose(chw(tmp_path / "exr" / "normals.exr"), truth.normals * 0.5 + 0.5, atol=1e-6)


def test_save_accepts_a_tensor_and_cleans_values(tmp_path):
    raw = synthetic_svbrdf().tensor.clone()
    raw[0, 0, 0] = 1.7
    raw[7:10, 1, 1] = torch.tensor([0.0, 0.0, -2.0])
    loaded = load_material(save_material(raw, tmp_path / "m", format="exr"))
    assert loaded.tensor[0, 0, 0] == 1.0
    assert torch.allclose(loaded.normals[:, 1, 1], torch.tensor([0.0, 0.0, 1.0]))


def test_load_with_size_area_resizes(tmp_path):
    truth = synthetic_svbrdf(32)
    folder = save_material(truth, tmp_path / "m", format="exr")
    small = load_material(folder, size=16)
    assert small.size == (16, 16)
    assert torch.allclose(small.diffuse, truth.diffuse.view(3, 16, 2, 16, 2).mean(dim=(2, 4)), atol=1e-6)
    assert_valid(small)


# --- saving safely ---------------------------------------------------------------------


def test_save_replaces_an_existing_material_folder(tmp_path):
    folder = save_material(synthetic_svbrdf(seed=1), tmp_path / "m", format="exr")
    save_material(synthetic_svbrdf(seed=2), folder, format="png")
    assert sorted(p.name for p in folder.iterdir()) == sorted(f"{p}.png" for p in materials.MATFUSION_PARTS)
    assert torch.allclose(load_material(folder).diffuse, synthetic_svbrdf(seed=2).diffuse, atol=0.005)
    assert [p.name for p in tmp_path.iterdir()] == ["m"]  # no temp or retired folders left


def test_save_refuses_to_replace_a_folder_with_other_files(tmp_path):
    folder = tmp_path / "precious"
    folder.mkdir()
    (folder / "notes.txt").write_text("keep me")
    with pytest.raises(MaterialError, match="precious: exists and holds files other than MatFusion maps"):
        save_material(synthetic_svbrdf(), folder)
    assert (folder / "notes.txt").read_text() == "keep me"
    with pytest.raises(MaterialError, match="not a folder"):
        save_material(synthetic_svbrdf(), folder / "notes.txt")


def test_failed_save_leaves_no_half_written_folder(tmp_path, monkeypatch):
    folder = save_material(synthetic_svbrdf(seed=1), tmp_path / "m", format="exr")
    before = {p.name: p.read_bytes() for p in folder.iterdir()}
    calls = []

    def failing_write(path, values, bits=None):
        calls.append(path)
        if len(calls) == 3:
            raise OSError("disk full")
        write_image(path, values, bits=bits)

    monkeypatch.setattr(materials, "write_image", failing_write)
    with pytest.raises(OSError, match="disk full"):
        save_material(synthetic_svbrdf(seed=2), folder, format="exr")
    calls.clear()
    with pytest.raises(OSError):
        save_material(synthetic_svbrdf(seed=2), tmp_path / "new", format="exr")
    assert {p.name: p.read_bytes() for p in folder.iterdir()} == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m"]


def test_save_rejects_bad_arguments(tmp_path):
    with pytest.raises(ValueError, match="format"):
        save_material(synthetic_svbrdf(), tmp_path / "m", format="webp")
    with pytest.raises(ValueError, match=r"\(10, H, W\)"):
        save_material(torch.zeros(2, 10, 4, 4), tmp_path / "m")


# --- bad inputs ------------------------------------------------------------------------


def test_missing_map_names_what_was_looked_for(tmp_path):
    folder = save_material(synthetic_svbrdf(), tmp_path / "m")
    (folder / "normals.png").unlink()
    with pytest.raises(MaterialError, match=r"normals missing \(looked for normals\{\.png,\.exr,\.tif,\.tiff\}\)"):
        load_material(folder)


def test_maps_of_different_sizes(tmp_path):
    folder = save_material(synthetic_svbrdf(32), tmp_path / "m")
    write_image(folder / "roughness.png", np.zeros((16, 16, 1), dtype=np.float32))
    with pytest.raises(MaterialError, match=r"maps differ in size.*roughness.png 16x16"):
        load_material(folder)


def test_truncated_map(tmp_path):
    folder = save_material(synthetic_svbrdf(64), tmp_path / "m")
    data = (folder / "specular.png").read_bytes()
    (folder / "specular.png").write_bytes(data[: len(data) // 2])
    with pytest.raises(MaterialError, match=r"specular.png: unreadable or truncated"):
        load_material(folder)


def test_nan_in_exr(tmp_path):
    folder = save_material(synthetic_svbrdf(), tmp_path / "m", format="exr")
    import OpenImageIO as oiio

    pixels = read_image(folder / "roughness.exr")
    pixels[2, 2, 0] = np.nan
    out = oiio.ImageOutput.create(str(folder / "roughness.exr"))
    out.open(str(folder / "roughness.exr"), oiio.ImageSpec(32, 32, 1, "float"))
    out.write_image(pixels)
    out.close()
    with pytest.raises(MaterialError, match="roughness.exr: 1 NaN/Inf"):
        load_material(folder)


def test_one_channel_image_where_three_are_needed(tmp_path):
    folder = save_material(synthetic_svbrdf(), tmp_path / "m")
    write_image(folder / "diffuse.png", np.full((32, 32), 0.5, dtype=np.float32))
    with pytest.raises(MaterialError, match=r"diffuse.png: diffuse map has 1 channel\(s\); expected 3"):
        load_material(folder)


def test_folder_of_something_else(tmp_path):
    write_image(tmp_path / "holiday.jpg", np.zeros((32, 32, 3), dtype=np.float32))
    (tmp_path / "readme.txt").write_text("hi")
    with pytest.raises(MaterialError, match="no recognisable material maps. Looked for the MatFusion layout"):
        load_material(tmp_path)


def test_missing_path_and_non_panel_image(tmp_path):
    with pytest.raises(MaterialError, match="nowhere: no such file or folder"):
        load_material(tmp_path / "nowhere")
    write_image(tmp_path / "photo.png", np.zeros((32, 48, 3), dtype=np.float32))
    with pytest.raises(MaterialError, match=r"48x32 image is neither an INRIA 5-panel"):
        load_material(tmp_path / "photo.png")


def test_non_square_material_with_size(tmp_path):
    rect = SVBRDF(torch.cat([synthetic_svbrdf(32).tensor[:, :, :24]], dim=0))
    folder = save_material(rect, tmp_path / "rect", format="exr")
    assert load_material(folder).size == (32, 24)  # fine without size
    with pytest.raises(MaterialError, match="material is 24x32; resizing to 16x16 needs a square material"):
        load_material(folder, size=16)


def test_bad_normal_convention_argument(tmp_path):
    with pytest.raises(ValueError, match="normal_convention"):
        load_material(tmp_path, normal_convention="opengl")


# --- importers on synthetic folders ------------------------------------------------------


def write_metal_rough(folder: Path, names: dict[str, str], truth_base, metallic, roughness, normals_gl, *, dx_name=None):
    """Write a metal-rough set as EXR (linear, exact) under the given file names."""
    folder.mkdir(parents=True, exist_ok=True)
    write_image(folder / names["base"], hwc(truth_base))
    if "metallic" in names:
        write_image(folder / names["metallic"], hwc(metallic))
    write_image(folder / names["roughness"], hwc(roughness))
    if "normal" in names:
        write_image(folder / names["normal"], hwc(normals_gl * 0.5 + 0.5))
    if dx_name:
        write_image(folder / dx_name, hwc(flip_normal_convention(normals_gl) * 0.5 + 0.5))


def metal_rough_truth(size=32):
    base = smooth_field(size, 3, 10)
    metallic = smooth_field(size, 1, 11, 0.0, 1.0)
    metallic[:, : size // 4] = 0.0
    roughness = smooth_field(size, 1, 12)
    normals = normals_from_height((smooth_field(size, 1, 13) - 0.5) * 0.4)
    return base, metallic, roughness, normals


def expected_from_metal_rough(base, metallic, roughness, normals):
    return SVBRDF.from_parts(base * (1 - metallic), (base * metallic + 0.04).clamp(max=1), roughness, normals)


NAMINGS = {
    "ambientcg": {
        "base": "Metal049A_1K-JPG_Color.exr",
        "metallic": "Metal049A_1K-JPG_Metalness.exr",
        "roughness": "Metal049A_1K-JPG_Roughness.exr",
        "normal": "Metal049A_1K-JPG_NormalGL.exr",
    },
    "polyhaven": {
        "base": "rusty_metal_diff_1k.exr",
        "metallic": "rusty_metal_metal_1k.exr",
        "roughness": "rusty_metal_rough_1k.exr",
        "normal": "rusty_metal_nor_gl_1k.exr",
    },
    "generic": {"base": "basecolor.exr", "metallic": "metallic.exr", "roughness": "roughness.exr", "normal": "normal.exr"},
    "generic-albedo": {"base": "Tiles_Albedo.exr", "metallic": "Tiles_Metalness.exr", "roughness": "Tiles_Roughness.exr", "normal": "Tiles_Normal.exr"},
}


@pytest.mark.parametrize("naming", sorted(NAMINGS))
def test_metal_rough_naming_schemes(tmp_path, naming):
    truth = metal_rough_truth()
    write_metal_rough(tmp_path / naming, NAMINGS[naming], *truth)
    for other in ("disp", "ao", "arm", "Displacement", "AmbientOcclusion", "height"):  # maps we do not use
        stem = NAMINGS[naming]["base"].rsplit("_", 1)[0] if naming == "ambientcg" else "rough_metal"
        write_image(tmp_path / naming / f"{stem}_{other}_1k.png", np.zeros((32, 32, 3), dtype=np.float32))
    layout = detect_layout(tmp_path / naming)
    assert layout.kind == "metal-rough"
    assert {role: path.name for role, path in layout.files.items()} == NAMINGS[naming]
    loaded = load_material(tmp_path / naming)
    assert_valid(loaded)
    assert torch.allclose(loaded.tensor, expected_from_metal_rough(*truth).tensor, atol=1e-5)


@pytest.mark.parametrize(
    "names",
    [
        {"base": "Bricks_Color.exr", "roughness": "Bricks_Roughness.exr"},  # ambientCG DX only
        {"base": "bricks_diff_2k.exr", "roughness": "bricks_rough_2k.exr"},  # Poly Haven DX
    ],
)
def test_directx_normals_are_flipped(tmp_path, names):
    base, metallic, roughness, normals = metal_rough_truth()
    dx_name = "Bricks_NormalDX.exr" if "Bricks" in names["base"] else "bricks_nor_dx_2k.exr"
    write_metal_rough(tmp_path, names, base, metallic, roughness, normals, dx_name=dx_name)
    layout = detect_layout(tmp_path)
    assert layout.normal_convention == "dx" and "metallic" not in layout.files
    loaded = load_material(tmp_path)
    expected = expected_from_metal_rough(base, torch.zeros_like(metallic), roughness, normals)  # no metal map: m = 0
    assert torch.allclose(loaded.tensor, expected.tensor, atol=1e-5)
    # stating the wrong convention reads the file as OpenGL: y comes out negated
    as_gl = load_material(tmp_path, normal_convention="gl")
    assert torch.allclose(as_gl.normals, flip_normal_convention(normals), atol=1e-5)


def test_both_gl_and_dx_present_pick_by_convention(tmp_path):
    base, metallic, roughness, normals = metal_rough_truth()
    write_metal_rough(tmp_path, NAMINGS["ambientcg"], base, metallic, roughness, normals, dx_name="Metal049A_1K-JPG_NormalDX.exr")
    assert detect_layout(tmp_path).files["normal"].name.endswith("NormalGL.exr")
    assert detect_layout(tmp_path, "dx").files["normal"].name.endswith("NormalDX.exr")
    expected = expected_from_metal_rough(base, metallic, roughness, normals).tensor
    assert torch.allclose(load_material(tmp_path).tensor, expected, atol=1e-5)
    assert torch.allclose(load_material(tmp_path, normal_convention="dx").tensor, expected, atol=1e-5)


def test_metal_rough_8_bit_base_colour_is_gamma_decoded(tmp_path):
    base, metallic, roughness, normals = metal_rough_truth()
    write_image(tmp_path / "wall_basecolor.png", hwc(base ** (1 / 2.2)))
    write_image(tmp_path / "wall_metallic.png", hwc(metallic))
    write_image(tmp_path / "wall_roughness.jpg", hwc(roughness.expand(3, -1, -1)))
    write_image(tmp_path / "wall_normal.png", hwc(normals * 0.5 + 0.5))
    loaded = load_material(tmp_path)
    stored_base = chw(tmp_path / "wall_basecolor.png") ** 2.2
    stored_metal = chw(tmp_path / "wall_metallic.png")
    assert torch.allclose(loaded.diffuse, stored_base * (1 - stored_metal), atol=1e-6)
    assert torch.allclose(loaded.roughness, chw(tmp_path / "wall_roughness.jpg")[:1], atol=1e-6)
    assert_valid(loaded)


def test_metal_rough_missing_and_ambiguous_maps(tmp_path):
    base, metallic, roughness, normals = metal_rough_truth()
    names = dict(NAMINGS["generic"])
    del names["normal"]
    write_metal_rough(tmp_path / "a", names, base, metallic, roughness, normals)
    with pytest.raises(MaterialError, match=r"without a normal map \(looked for normal: names containing normal/normals/nor"):
        load_material(tmp_path / "a")
    write_metal_rough(tmp_path / "b", NAMINGS["polyhaven"], base, metallic, roughness, normals)
    write_image(tmp_path / "b" / "rusty_metal_rough_2k.exr", hwc(roughness))
    with pytest.raises(MaterialError, match=r"several roughness maps \(rusty_metal_rough_1k.exr, rusty_metal_rough_2k.exr\)"):
        load_material(tmp_path / "b")


def test_inria_five_panel_is_linear(tmp_path):
    truth = synthetic_svbrdf(32)
    photo = torch.rand(3, 32, 32)
    panels = [photo, truth.normals * 0.5 + 0.5, truth.diffuse, truth.roughness.expand(3, -1, -1), truth.specular]
    write_image(tmp_path / "0001;inria.png", hwc(torch.cat(panels, dim=-1)))
    assert detect_layout(tmp_path / "0001;inria.png").kind == "inria"
    loaded = load_material(tmp_path / "0001;inria.png")
    stored = chw(tmp_path / "0001;inria.png")
    assert torch.allclose(loaded.diffuse, stored[:, :, 64:96])  # stored values, no gamma
    assert torch.allclose(loaded.roughness, stored[:1, :, 96:128])
    assert torch.allclose(loaded.specular, stored[:, :, 128:160])
    assert (loaded.normals - truth.normals).abs().max() < 1.5 / 255
    assert_valid(loaded)


def test_strip_is_read_like_the_matfusion_layout(tmp_path):
    truth = synthetic_svbrdf(32)
    strip = [truth.diffuse ** (1 / 2.2), truth.specular ** (1 / 2.2), truth.roughness.expand(3, -1, -1), truth.normals * 0.5 + 0.5]
    write_image(tmp_path / "pink_svbrdf.png", hwc(torch.cat(strip, dim=-1)))
    assert detect_layout(tmp_path / "pink_svbrdf.png").kind == "strip"
    loaded = load_material(tmp_path / "pink_svbrdf.png")
    assert (loaded.tensor[:6] - truth.tensor[:6]).abs().max() < 2.2 * 0.5 / 255 + 1e-6
    assert (loaded.normals - truth.normals).abs().max() < 1.5 / 255
    write_image(tmp_path / "strip.exr", hwc(torch.cat([truth.diffuse, truth.specular, truth.roughness.expand(3, -1, -1), truth.normals * 0.5 + 0.5], dim=-1)))
    assert torch.allclose(load_material(tmp_path / "strip.exr").tensor, truth.tensor, atol=1e-6)  # float: linear


def test_matfusion_dx_override_flips(tmp_path):
    truth = synthetic_svbrdf()
    folder = save_material(truth, tmp_path / "m", format="exr")
    assert torch.allclose(load_material(folder, normal_convention="dx").normals, flip_normal_convention(truth.normals), atol=1e-6)


# --- the shared real materials -------------------------------------------------------------


def test_shared_materials_are_present():
    assert len(MATERIALGAN) == 19 and len(PYPBR) == 2, f"expected the shared data at {SHARED_MATERIALS}"


@pytest.mark.parametrize("folder", MATERIALGAN, ids=lambda p: p.name)
def test_materialgan_materials_load(folder):
    svbrdf = load_material(folder)
    assert svbrdf.size == (512, 512)
    assert_valid(svbrdf)
    # the files are 8-bit gamma-2.2 albedos, linear roughness, n·0.5+0.5 normals
    assert torch.allclose(svbrdf.diffuse, chw(folder / "diffuse.png") ** 2.2, atol=1e-6)
    assert torch.allclose(svbrdf.roughness, chw(folder / "roughness.png")[:1], atol=1e-6)
    raw_normals = chw(folder / "normals.png") * 2 - 1
    assert torch.allclose(svbrdf.normals, normalize_normals(raw_normals), atol=1e-6)
    small = load_material(folder, size=64)
    assert small.size == (64, 64)
    assert_valid(small)


@pytest.mark.parametrize("folder", PYPBR, ids=lambda p: p.name)
def test_pypbr_sets_load_as_opengl_metal_rough(folder):
    layout = detect_layout(folder)
    assert layout.kind == "metal-rough" and layout.normal_convention == "gl"
    assert {role: p.name for role, p in layout.files.items()} == {
        "base": "basecolor.png",
        "metallic": "metallic.png",
        "roughness": "roughness.png",
        "normal": "normal.png",
    }
    svbrdf = load_material(folder)
    assert svbrdf.size == (1024, 1024)
    assert_valid(svbrdf)
    assert torch.allclose(svbrdf.specular, torch.full_like(svbrdf.specular, 0.04))  # metallic is 0 in both
    # the set's own diffuse.png (basecolor·(1-m) gamma-encoded) agrees with our conversion
    assert (svbrdf.diffuse - chw(folder / "diffuse.png") ** 2.2).abs().max() < 1e-6


def test_pypbr_normals_are_opengl_by_their_height_map():
    """The evidence for reading pypbr normals as OpenGL: with y up, n_y ∝ -∂h/∂y."""
    for folder in PYPBR:
        normals = load_material(folder, size=256).normals
        height = chw(folder / "height.png")[:1]
        from matview.core.maps import resize

        height = resize(height, 256)
        dh_dcol = height[0, :, 2:] - height[0, :, :-2]
        dh_drow = height[0, 2:, :] - height[0, :-2, :]  # rows go down, so this is -∂h/∂y
        nx, ny = normals[0, :, 1:-1], normals[1, 1:-1, :]
        corr_x = torch.corrcoef(torch.stack([nx.flatten(), -dh_dcol.flatten()]))[0, 1]
        corr_y = torch.corrcoef(torch.stack([ny.flatten(), dh_drow.flatten()]))[0, 1]
        assert corr_x > 0.5 and corr_y > 0.5, (folder.name, corr_x, corr_y)
