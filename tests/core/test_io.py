import os
from pathlib import Path

import numpy as np
import OpenImageIO as oiio
import pytest
import torch

from matview.core.io import (
    MaterialError,
    image_size,
    is_float_depth,
    load_photo,
    read_image,
    read_image_and_depth,
    write_image,
)

torch.set_num_threads(1)


def smooth_image(h=24, w=32, c=3, seed=0):
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:h, 0:w] / max(h, w)
    phases = rng.uniform(0, 2 * np.pi, size=c)
    return (0.5 + 0.45 * np.sin(3 * x[..., None] + 2 * y[..., None] + phases)).astype(np.float32)


def truncate(path: Path) -> Path:
    data = path.read_bytes()
    broken = path.with_name("truncated-" + path.name)
    broken.write_bytes(data[: len(data) // 2])
    return broken


def write_raw(path: Path, pixels: np.ndarray, type_name: str) -> None:
    """Write with OpenImageIO directly (bypassing write_image's checks)."""
    h, w, c = pixels.shape
    out = oiio.ImageOutput.create(str(path))
    assert out.open(str(path), oiio.ImageSpec(w, h, c, type_name))
    assert out.write_image(pixels)
    assert out.close()


def test_material_error_is_a_value_error():
    assert issubclass(MaterialError, ValueError)


@pytest.mark.parametrize(
    "name, bits, tolerance, depth",
    [
        ("a.png", 8, 0.5 / 255 + 1e-7, 8),
        ("a.png", 16, 0.5 / 65535 + 1e-7, 16),
        ("a.tif", 8, 0.5 / 255 + 1e-7, 8),
        ("a.tiff", 16, 0.5 / 65535 + 1e-7, 16),
        ("a.tif", "float", 0.0, "float"),
        ("a.exr", "half", 1e-3, "half"),
        ("a.exr", "float", 0.0, "float"),
    ],
)
def test_round_trip_within_quantisation(tmp_path, name, bits, tolerance, depth):
    image = smooth_image()
    path = tmp_path / name
    write_image(path, image, bits=bits)
    pixels, read_depth = read_image_and_depth(path)
    assert pixels.dtype == np.float32 and pixels.shape == image.shape
    assert read_depth == depth
    assert np.abs(pixels - image).max() <= tolerance


def test_float_formats_keep_values_outside_unit_range(tmp_path):
    image = smooth_image() * 4 - 1.5
    write_image(tmp_path / "hdr.exr", image)  # default depth for .exr is float
    assert np.array_equal(read_image(tmp_path / "hdr.exr"), image)


def test_integer_formats_clip_and_round(tmp_path):
    image = np.array([[[-0.2, 0.5, 1.7]]], dtype=np.float32).repeat(4, 0).repeat(4, 1)
    write_image(tmp_path / "c.png", image)
    assert np.allclose(read_image(tmp_path / "c.png")[0, 0], [0.0, 128 / 255, 1.0])


def test_jpeg_round_trip_of_a_smooth_image(tmp_path):
    image = smooth_image(64, 64)
    write_image(tmp_path / "a.jpg", image)
    pixels, depth = read_image_and_depth(tmp_path / "a.jpg")
    assert depth == 8 and np.abs(pixels - image).mean() < 0.01


def test_grey_and_rgba_and_torch_input(tmp_path):
    grey = smooth_image(c=1)[:, :, 0]
    write_image(tmp_path / "g.png", grey, bits=16)
    assert read_image(tmp_path / "g.png").shape == (24, 32, 1)
    rgba = torch.from_numpy(smooth_image(c=4))
    write_image(tmp_path / "rgba.exr", rgba, bits="float")
    assert np.array_equal(read_image(tmp_path / "rgba.exr"), rgba.numpy())
    assert image_size(tmp_path / "rgba.exr") == (32, 24)


@pytest.mark.parametrize("name, bits", [("a.exr", 8), ("a.png", "float"), ("a.jpg", 16), ("a.bmp", 8), ("a.png", 12)])
def test_write_rejects_depths_the_format_cannot_hold(tmp_path, name, bits):
    with pytest.raises(ValueError, match=name.split(".")[1]):
        write_image(tmp_path / name, smooth_image(), bits=bits)
    assert list(tmp_path.iterdir()) == []


def test_write_rejects_bad_arrays(tmp_path):
    with pytest.raises(ValueError, match="NaN"):
        write_image(tmp_path / "n.exr", np.full((4, 4, 3), np.nan, dtype=np.float32))
    with pytest.raises(ValueError, match="1-4 channels"):
        write_image(tmp_path / "five.exr", np.zeros((4, 4, 5), dtype=np.float32))
    assert list(tmp_path.iterdir()) == []


def test_write_is_atomic_and_replaces(tmp_path):
    path = tmp_path / "sub" / "a.png"
    write_image(path, np.zeros((8, 8, 3), dtype=np.float32))
    write_image(path, np.ones((8, 8, 3), dtype=np.float32))
    assert np.all(read_image(path) == 1.0)
    assert [p.name for p in path.parent.iterdir()] == ["a.png"]  # no temp files left
    mask = os.umask(0)
    os.umask(mask)
    assert path.stat().st_mode & 0o777 == 0o666 & ~mask
    # a failed write leaves the old file untouched
    with pytest.raises(ValueError):
        write_image(path, np.full((8, 8, 3), np.inf, dtype=np.float32))
    assert np.all(read_image(path) == 1.0)


def test_read_errors_name_the_file(tmp_path):
    with pytest.raises(MaterialError, match="missing.png: no such file"):
        read_image(tmp_path / "missing.png")
    with pytest.raises(MaterialError, match="not a file"):
        read_image(tmp_path)
    junk = tmp_path / "junk.png"
    junk.write_text("not an image")
    with pytest.raises(MaterialError, match="junk.png: cannot read as an image"):
        read_image(junk)


@pytest.mark.parametrize("name, bits", [("a.png", 8), ("a.png", 16), ("a.exr", "half"), ("a.exr", "float"), ("a.tif", 16), ("a.jpg", 8)])
def test_truncated_files_raise(tmp_path, name, bits):
    path = tmp_path / name
    write_image(path, smooth_image(64, 64), bits=bits)
    broken = truncate(path)
    with pytest.raises(MaterialError, match=f"truncated-{name}.*(unreadable|truncated)"):
        read_image(broken)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_float_images_raise(tmp_path, bad):
    pixels = smooth_image()
    pixels[3, 4, 1] = bad
    write_raw(tmp_path / "bad.exr", pixels, "float")
    with pytest.raises(MaterialError, match="bad.exr: 1 NaN/Inf"):
        read_image(tmp_path / "bad.exr")


def test_is_float_depth():
    assert is_float_depth("half") and is_float_depth("float")
    assert not is_float_depth(8) and not is_float_depth(16)


# --- load_photo ----------------------------------------------------------------------


def test_load_photo_linearises_8_and_16_bit_and_keeps_float(tmp_path):
    image = smooth_image(32, 32)
    write_image(tmp_path / "p8.png", image)
    write_image(tmp_path / "p16.png", image, bits=16)
    write_image(tmp_path / "pf.exr", image)
    stored8 = torch.from_numpy(read_image(tmp_path / "p8.png")).permute(2, 0, 1)
    assert torch.allclose(load_photo(tmp_path / "p8.png", 32), stored8**2.2, atol=1e-6)
    assert torch.allclose(load_photo(tmp_path / "p8.png", 32, linearize=False), stored8)
    assert torch.allclose(load_photo(tmp_path / "p16.png", 32), torch.from_numpy(image).permute(2, 0, 1) ** 2.2, atol=1e-4)
    assert torch.equal(load_photo(tmp_path / "pf.exr", 32), torch.from_numpy(image).permute(2, 0, 1))


def test_load_photo_centre_crops_and_area_averages(tmp_path):
    image = np.zeros((32, 48, 3), dtype=np.float32)
    image[:, 8:40] = smooth_image(32, 32)  # the centre square; the sides must be cut off
    image[:, :8] = 1.0
    image[:, 40:] = 1.0
    write_image(tmp_path / "wide.exr", image)
    photo = load_photo(tmp_path / "wide.exr", 16)
    assert photo.shape == (3, 16, 16) and photo.dtype == torch.float32
    centre = torch.from_numpy(image[:, 8:40]).permute(2, 0, 1)
    assert torch.allclose(photo, centre.view(3, 16, 2, 16, 2).mean(dim=(2, 4)), atol=1e-6)


def test_load_photo_enlarges_grey_and_drops_alpha(tmp_path):
    grey = smooth_image(20, 20, c=1)
    write_image(tmp_path / "grey.exr", grey)
    photo = load_photo(tmp_path / "grey.exr", 40)
    assert photo.shape == (3, 40, 40)
    assert torch.equal(photo[0], photo[1]) and torch.equal(photo[1], photo[2])
    rgba = smooth_image(20, 20, c=4)
    write_image(tmp_path / "rgba.exr", rgba)
    assert torch.allclose(load_photo(tmp_path / "rgba.exr", 20), torch.from_numpy(rgba[..., :3]).permute(2, 0, 1))


def test_load_photo_errors(tmp_path):
    write_image(tmp_path / "tiny.png", smooth_image(15, 40))
    with pytest.raises(MaterialError, match=r"tiny.png: photo is 40x15 px; need at least 16"):
        load_photo(tmp_path / "tiny.png", 256)
    (tmp_path / "notes.txt").write_text("hello")
    with pytest.raises(MaterialError, match="notes.txt"):
        load_photo(tmp_path / "notes.txt", 256)
    with pytest.raises(ValueError, match="size"):
        load_photo(tmp_path / "tiny.png", 0)
