"""Per-pixel spread across replicates (`matview.capture.uncertainty`) and `matview capture --uncertainty`."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from matview.capture.uncertainty import heat_map, replicate_spread, write_uncertainty

from tests.capture.test_pipeline import SIZE, model_dirs, photo_path, run_cli  # noqa: F401  (fixtures)


def flat_replicates(count: int, size: int = 8) -> np.ndarray:
    maps = np.zeros((count, 10, size, size), np.float32)
    maps[:, 0:3], maps[:, 3:6], maps[:, 6], maps[:, 9] = 0.5, 0.04, 0.5, 1.0
    return maps


def test_spread_is_zero_where_replicates_agree_and_known_where_they_differ():
    maps = flat_replicates(2)
    maps[0, 0:3, :, :4], maps[1, 0:3, :, :4] = 0.3, 0.7          # left half: diffuse 0.3 vs 0.7
    tilt = np.radians(20.0)
    maps[1, 7:10, 2, 5] = [np.sin(tilt), 0.0, np.cos(tilt)]        # one normal tilted by 20°
    maps[0, 6, 4:, :] = 0.9                                         # bottom half: roughness 0.9 vs 0.5
    spread = replicate_spread(torch.from_numpy(maps))
    assert set(spread) == {"diffuse", "specular", "roughness", "normals"}
    np.testing.assert_allclose(spread["diffuse"][:, :4], 0.2, atol=1e-6)      # std of (0.3, 0.7)
    np.testing.assert_allclose(spread["diffuse"][:, 4:], 0.0, atol=1e-6)
    np.testing.assert_allclose(spread["roughness"][4:], 0.2, atol=1e-6)
    assert spread["specular"].max() == pytest.approx(0.0, abs=1e-6)
    assert spread["normals"][2, 5] == pytest.approx(10.0, abs=1e-3)          # each is 10° from the mean
    assert spread["normals"][0, 0] == pytest.approx(0.0, abs=1e-3)
    with pytest.raises(ValueError, match="at least 2"):
        replicate_spread(maps[:1])


def test_heat_map_runs_black_to_pale_yellow():
    image, vmax = heat_map(np.array([[0.0, 0.5, 1.0]]))
    assert vmax == 1.0 and image.dtype == np.uint8
    assert image[0, 0].tolist() == [0, 0, 4] and image[0, 2].tolist() == [252, 255, 164]
    assert image[0, 0].sum() < image[0, 1].sum() < image[0, 2].sum()


def test_written_files_hold_the_spread(tmp_path):
    from matview.core.io import read_image

    maps = flat_replicates(3)
    maps[0, 6] = 0.1
    spread = replicate_spread(maps)
    written = write_uncertainty(spread, tmp_path / "uncertainty")
    assert sorted(p.name for p in (tmp_path / "uncertainty").iterdir()) == sorted(
        [f"{m}.{e}" for m in spread for e in ("png", "exr")] + ["scale.json"])
    np.testing.assert_allclose(read_image(tmp_path / "uncertainty" / "roughness.exr")[..., 0], spread["roughness"], atol=1e-6)
    scale = json.loads(written["scale"].read_text())
    assert scale["roughness"]["max"] == pytest.approx(spread["roughness"].max()) and scale["normals"]["unit"] == "degrees"


def test_capture_cli_writes_uncertainty(model_dirs, photo_path, tmp_path):  # noqa: F811
    out = tmp_path / "out"
    assert run_cli(photo_path, "--seeds", "0,1,2", "--steps", "2", "--model", model_dirs["colocated"], "--resolution",
                   SIZE, "--device", "cpu", "--quiet", "--uncertainty", "-o", out) == 0
    from matview.core.io import read_image
    from matview.core.materials import load_material

    replicates = torch.stack([getattr(load_material(out / f"seed-{s:04d}"), "tensor", None) for s in (0, 1, 2)])
    diffuse = read_image(out / "uncertainty" / "diffuse.exr")[..., 0]
    assert diffuse.shape == (SIZE, SIZE)
    np.testing.assert_allclose(diffuse, replicate_spread(replicates)["diffuse"], atol=0.01)   # 8-bit maps on disk
    assert (out / "uncertainty" / "normals.png").is_file()
