"""The measure of baked lighting (issue 26): a stationary diffuse map gives a centre/edge ratio of
1 and no correlation with the flash's shading; a map multiplied by the flash pattern gives a
ratio above 1 and a correlation near 1. `matview baked-light` prints both for captures,
material folders and photos."""

from __future__ import annotations

import json
import math

import pytest
import torch

from matview.capture.baked_light import CENTRE_RADIUS, EDGE, LOW_PASS, baked_light, flash_shading, regions
from matview.cli import main
from matview.core.io import write_image
from matview.core.maps import resize
from matview.core.materials import save_material

pytestmark = pytest.mark.usefixtures("one_torch_thread")

SIZE = 64


def flash(size: int = SIZE, distance: float = 2.414) -> torch.Tensor:
    """The flash pattern at `size` (what a flash photo of a white material shows)."""
    return resize(flash_shading(distance, size=size)[None], size)[0]


def test_a_uniform_map_gives_one_and_zero():
    measured = baked_light(torch.full((3, SIZE, SIZE), 0.4))
    assert measured["centre_edge_ratio"].item() == pytest.approx(1.0, abs=1e-6)
    assert measured["flash_correlation"].item() == 0.0


def test_a_map_times_the_flash_pattern_is_baked():
    measured = baked_light(torch.full((3, SIZE, SIZE), 0.4) * flash())
    pattern = flash_shading()
    centre, edge = regions()
    assert measured["centre_edge_ratio"].item() == pytest.approx(float(pattern[centre].mean() / pattern[edge].mean()),
                                                                 rel=1e-4)
    assert measured["centre_edge_ratio"].item() > 1.2
    assert measured["flash_correlation"].item() > 0.999


def test_a_textured_map_times_the_flash_pattern_is_baked_too():
    generator = torch.Generator().manual_seed(0)
    texture = 0.3 + 0.4 * torch.rand(3, 128, 128, generator=generator)
    plain, lit = baked_light(texture), baked_light(texture * flash(128))
    assert abs(plain["centre_edge_ratio"].item() - 1) < 0.05 and abs(plain["flash_correlation"].item()) < 0.3
    assert lit["centre_edge_ratio"].item() > 1.2 and lit["flash_correlation"].item() > 0.9


def test_a_linear_ramp_is_not_baked_light():
    ramp = torch.linspace(0.1, 0.9, SIZE).expand(3, SIZE, SIZE)   # dark left, bright right: symmetric regions
    measured = baked_light(ramp)
    assert measured["centre_edge_ratio"].item() == pytest.approx(1.0, abs=1e-5)
    assert abs(measured["flash_correlation"].item()) < 1e-5


def test_regions_on_the_low_pass_grid():
    centre, edge = regions()
    # 16 x 16 pixel centres at ±1/16, ±3/16, ...: the disc r < 1/4 holds the 12 nearest the middle,
    # the band beyond 3/4 the outer two rings
    assert (LOW_PASS, CENTRE_RADIUS, EDGE) == (16, 0.25, 0.75)
    assert int(centre.sum()) == 12 and int(edge.sum()) == 16 * 16 - 12 * 12


def test_the_flash_pattern_falls_off_like_cos_cubed():
    near, far = flash_shading(2.414, size=64), flash_shading(2.414, size=64, falloff=False)
    # the pixel nearest the centre against the corner pixel (x = y = 63/64 half-widths)
    r2 = 2 * (63 / 64) ** 2
    cos = 2.414 / math.sqrt(2.414**2 + r2)
    cos_centre = 2.414 / math.sqrt(2.414**2 + 2 * (1 / 64) ** 2)
    assert float(near[-1, -1] / near[32, 32]) == pytest.approx(cos**3 / cos_centre**3, rel=2e-3)
    assert float(far[-1, -1] / far[32, 32]) == pytest.approx(cos / cos_centre, rel=2e-3)


def test_svbrdfs_give_their_diffuse_maps_measure():
    maps = torch.zeros(2, 10, SIZE, SIZE)
    maps[:, 0:3] = 0.5
    maps[1, 0:3] *= flash()
    maps[:, 9] = 1
    measured = baked_light(maps)
    assert measured["flash_correlation"].tolist() == pytest.approx([0.0, 1.0], abs=1e-3)
    with pytest.raises(ValueError, match="diffuse maps"):
        baked_light(torch.zeros(4, 8, 8))


def material(diffuse: torch.Tensor) -> torch.Tensor:
    maps = torch.zeros(10, *diffuse.shape[-2:])
    maps[0:3], maps[3:6], maps[6], maps[9] = diffuse, 0.04, 0.5, 1.0
    return maps


def test_cli_measures_captures_materials_and_photos(tmp_path, capsys):
    uniform, lit = torch.full((3, SIZE, SIZE), 0.4), torch.full((3, SIZE, SIZE), 0.4) * flash() * 4
    save_material(material(uniform), tmp_path / "uniform")
    write_image(tmp_path / "photo.png", lit.clamp(0, 1).pow(1 / 2.2).permute(1, 2, 0).numpy())
    capture = tmp_path / "capture"
    for seed, diffuse in ((3, lit), (5, uniform)):
        save_material(material(diffuse.clamp(0, 1)), capture / f"seed-{seed:04d}")
    (capture / "ranking.json").write_text(json.dumps([{"seed": 5, "render_error": 0.1, "rank": 1},
                                                      {"seed": 3, "render_error": 0.2, "rank": 2}]))
    assert main(["baked-light", str(tmp_path / "uniform"), str(tmp_path / "photo.png"), str(capture), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    rows = {(row["path"].split("/")[-1], row["rank"]): row for row in report["rows"]}
    assert set(rows) == {("uniform", None), ("photo.png", None), ("seed-0005", 1), ("seed-0003", 2)}
    for name in ("uniform", "seed-0005"):
        row = next(r for (n, _), r in rows.items() if n == name)
        assert row["centre_edge_ratio"] == pytest.approx(1.0, abs=0.01) and abs(row["flash_correlation"]) < 0.05
    for name in ("photo.png", "seed-0003"):   # 8-bit rounding: near, not exactly, the pattern
        row = next(r for (n, _), r in rows.items() if n == name)
        assert row["centre_edge_ratio"] > 1.2 and row["flash_correlation"] > 0.99
    assert report["summary"]["count"] == 4 and report["summary"]["within_goal"] == 2

    assert main(["baked-light", str(capture), "--best"]) == 0
    table = capsys.readouterr().out
    assert "centre/edge  flash r" in table and "seed-0005" in table and "seed-0003" not in table
    assert main(["baked-light", str(capture), "--summary-only"]) == 0
    assert "within the goal (centre/edge within 15% of 1, flash r below 0.2): 1 of 2" in capsys.readouterr().out
    assert main(["baked-light", str(tmp_path / "missing")]) == 1
    assert "no such file or folder" in capsys.readouterr().err
