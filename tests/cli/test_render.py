"""`matview render`: float EXR maps in, float EXR image out, against the reference renders."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from matview import render as R
from matview.cli import main
from matview.core.io import read_image, write_image

FIXTURES = Path(__file__).resolve().parents[2] / ".." / "shared" / "fixtures" / "render" / "fixtures.npz"


@pytest.fixture(scope="module")
def fixture():
    return np.load(FIXTURES)


def write_exr_material(folder: Path, hwc: np.ndarray) -> Path:
    """The fixture's (H, W, 10) maps as MatFusion-layout float EXRs (normals stay n·0.5+0.5)."""
    write_image(folder / "diffuse.exr", hwc[..., 0:3], bits="float")
    write_image(folder / "specular.exr", hwc[..., 3:6], bits="float")
    write_image(folder / "roughness.exr", hwc[..., 6:7], bits="float")
    write_image(folder / "normals.exr", hwc[..., 7:10], bits="float")
    return folder


@pytest.mark.parametrize("index", [0, 1])
@pytest.mark.parametrize("setup, flags", [(0, ["--camera-distance", "4"]), (1, ["--fov", "45"])])
def test_float_exr_maps_in_float_exr_image_out(fixture, tmp_path, index, setup, flags):
    material = write_exr_material(tmp_path / "material", fixture["svbrdf"][index])
    out = tmp_path / "flash.exr"
    assert main(["render", str(material), "--light", "colocated", *flags, "-o", str(out)]) == 0
    image = read_image(out)
    assert image.shape == (64, 64, 3)
    np.testing.assert_allclose(image, np.clip(fixture["renders"][index, setup], 0, 1), rtol=0, atol=1e-4)


def test_explicit_negative_light_position_matches_the_dome_render(fixture, tmp_path):
    material = write_exr_material(tmp_path / "material", fixture["svbrdf"][0])
    x, y, z = (float(v) for v in fixture["light_pos"][4])  # dome_2, the grazing one, x < 0
    out = tmp_path / "dome2.exr"
    assert main(["render", str(material), f"--light={x!r},{y!r},{z!r}", "--camera-distance", "2.41", "-o", str(out)]) == 0
    np.testing.assert_allclose(read_image(out), np.clip(fixture["renders"][0, 4], 0, 1), rtol=0, atol=1e-4)
    assert main(["render", str(material), "--light=-1,0.5,2", "-o", str(tmp_path / "neg.exr")]) == 0


def test_png_is_gamma_encoded_and_exposure_applies(fixture, tmp_path):
    material = write_exr_material(tmp_path / "material", fixture["svbrdf"][0])
    out = tmp_path / "flash.png"
    assert main(["render", str(material), "--exposure", "0.5", "-o", str(out)]) == 0
    expected = np.clip(fixture["renders"][0, 1] * 0.5, 0, 1) ** (1 / 2.2)
    assert np.abs(read_image(out) - expected).max() <= 1 / 255 + 1e-6


def test_gl_backend_matches_torch(fixture, tmp_path):
    material = write_exr_material(tmp_path / "material", fixture["svbrdf"][1])
    torch_out, gl_out = tmp_path / "torch.exr", tmp_path / "gl.exr"
    assert main(["render", str(material), "--light=0.3,-0.4,1.5", "-o", str(torch_out)]) == 0
    assert main(["render", str(material), "--light=0.3,-0.4,1.5", "--backend", "gl", "-o", str(gl_out)]) == 0
    assert np.abs(read_image(gl_out) - read_image(torch_out)).max() <= 2 / 255


def test_dome_contact_sheet(fixture, tmp_path):
    material = write_exr_material(tmp_path / "material", fixture["svbrdf"][0])
    out = tmp_path / "dome.exr"
    assert main(["render", str(material), "--light", "dome", "--size", "16", "-o", str(out)]) == 0
    sheet = read_image(out)
    assert sheet.shape == (8 * 16, 16 * 16, 3)
    from matview.core.materials import load_material

    small = load_material(material, size=16).tensor
    expected = R.render_dome(small)[5].permute(1, 2, 0).numpy()  # light 5 is row 0, column 5
    np.testing.assert_allclose(sheet[0:16, 80:96], expected, rtol=0, atol=1e-5)


def test_size_resamples_the_material(fixture, tmp_path):
    material = write_exr_material(tmp_path / "material", fixture["svbrdf"][0])
    out = tmp_path / "small.png"
    assert main(["render", str(material), "--size", "32", "-o", str(out)]) == 0
    assert read_image(out).shape == (32, 32, 3)


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--light", "up"], "colocated"),
        (["--light=1,2"], "X,Y,Z"),
        (["--light=0,0,-1"], "above the material"),
        (["--fov", "45", "--camera-distance", "2"], "not allowed with"),
        (["--size", "0"], "expected an integer in 1..8192"),
    ],
)
def test_bad_arguments_are_usage_errors(tmp_path, capsys, argv, message):
    with pytest.raises(SystemExit) as exit_info:
        main(["render", str(tmp_path), *argv, "-o", str(tmp_path / "x.png")])
    assert exit_info.value.code == 2
    assert message in capsys.readouterr().err


def test_bad_output_and_missing_material_are_reported(fixture, tmp_path, capsys):
    material = write_exr_material(tmp_path / "material", fixture["svbrdf"][0])
    assert main(["render", str(material), "-o", str(tmp_path / "out.bmp")]) == 1
    assert "unsupported output type .bmp" in capsys.readouterr().err
    assert main(["render", str(tmp_path / "missing"), "-o", str(tmp_path / "out.png")]) == 1
    assert "missing" in capsys.readouterr().err


def test_help_explains_the_output_formats(capsys):
    with pytest.raises(SystemExit):
        main(["render", "--help"])
    text = capsys.readouterr().out
    assert "linear float" in text and "--light=-1,0.5,2" in text and "dome" in text


def test_python_dash_m_matview_is_the_matview_command():
    import subprocess
    import sys

    done = subprocess.run([sys.executable, "-m", "matview", "--help"], capture_output=True, text=True, check=False)
    assert done.returncode == 0 and "usage: matview" in done.stdout
