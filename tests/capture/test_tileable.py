"""Issue 16, seamless tileable captures: the periodic condition, circular padding, windows that
wrap, and the seam metric, which passes a tileable capture and fails an ordinary one."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from matview.diffusion import models
from matview.capture import capture
from matview.diffusion.denoiser import VDenoiser
from matview.diffusion.network import circular_padding
from matview.diffusion.tiled import TiledDenoiser, wrapped_window_starts
from matview.capture.tileable import SEAMLESS_RATIO, periodic_blend, seam_ratios

pytestmark = pytest.mark.usefixtures("one_torch_thread")

REPO = Path(__file__).resolve().parents[2]
PHOTO = REPO / ".." / "shared" / "data" / "photos" / "henzler-2001.jpg"


def test_periodic_blend_meets_at_opposite_edges_and_keeps_the_interior():
    image = torch.rand(3, 40, 64)
    out = periodic_blend(image)                                     # bands of 5 rows and 8 columns
    torch.testing.assert_close(out[..., 0], out[..., -1])
    torch.testing.assert_close(out[..., 0, :], out[..., -1, :])
    torch.testing.assert_close(out[..., 5:-5, 8:-8], image[..., 5:-5, 8:-8])
    assert not torch.allclose(out[..., 0], image[..., 0])
    with pytest.raises(ValueError, match="band must be in 1..20 pixels"):
        periodic_blend(image, band=21)


def test_seam_metric_tells_a_seam_from_a_periodic_texture():
    u = torch.linspace(0, 1, 64)
    ramp = torch.ones(10, 64, 64) * u                               # 0 … 1 left to right: a seam at the wrap
    grid = torch.arange(64) * (2 * torch.pi / 64)
    periodic = torch.ones(10, 64, 64) * (torch.sin(3 * grid)[:, None] + torch.cos(2 * grid)[None, :])
    assert all(ratio > 10 for ratio in seam_ratios(ramp).values())
    assert all(ratio < SEAMLESS_RATIO for ratio in seam_ratios(periodic).values())
    assert set(seam_ratios(periodic)) == {"diffuse", "specular", "roughness", "normals"}


def test_circular_padding_makes_the_network_shift_equivariant_and_is_undone():
    torch.manual_seed(0)
    network = models.build("tiny", "colocated").eval()
    denoise = VDenoiser.for_model(network, network.schedule)
    x, cond = torch.randn(1, 10, 32, 32), torch.randn(1, 6, 32, 32)

    def roll(t):
        return torch.roll(t, (8, 16), (2, 3))                      # multiples of the network's downsampling

    with torch.no_grad():
        plain = (roll(denoise(x, 2.0, cond)) - denoise(roll(x), 2.0, roll(cond))).abs().max()
        with circular_padding(network):
            circular = (roll(denoise(x, 2.0, cond)) - denoise(roll(x), 2.0, roll(cond))).abs().max()
    assert circular < 1e-4 < plain
    assert {m.padding_mode for m in network.modules() if isinstance(m, torch.nn.Conv2d)} == {"zeros"}


def test_wrapped_windows_go_round_the_torus():
    starts = wrapped_window_starts(100, 32, 8)
    assert starts[0] == 0 and all(b - a <= 24 for a, b in zip(starts, starts[1:])) and 100 - starts[-1] <= 24
    tiled = TiledDenoiser(lambda x, sigma, cond: cond[:, :1].expand_as(x).clone(), window=16, overlap=4, wrap=True)
    x, cond = torch.randn(2, 10, 40, 48), torch.randn(1, 1, 40, 48)
    torch.testing.assert_close(tiled(x, 1.0, cond), cond.expand_as(x))  # each window read its own wrapped crop
    crops = []
    TiledDenoiser(lambda x, sigma, cond: crops.append(x) or x, window=16, overlap=4, wrap=True)(x, 1.0)
    windows = torch.cat(crops)
    assert any(torch.equal(window[:, :, -4:], x[0, :, :16, :4]) for window in windows)  # one ran past the edge


@pytest.mark.parametrize("photo_guidance", [0.0, 1.0])
def test_a_tileable_capture_has_no_seam_and_an_ordinary_one_has(photo_guidance):
    """Also with photo guidance (the default): it fits the periodic photo under mirrored lighting
    geometry with a smoothness prior across the wrap (without them: ratios 4–48 here)."""
    photo = str(PHOTO)
    common = dict(num_seeds=1, steps=12, resolution=64, progress=False, photo_guidance=photo_guidance)
    ordinary = capture(photo, **common)
    tileable = capture(photo, tileable=True, **common)
    seams_ordinary, seams_tileable = seam_ratios(ordinary.replicates[0]), seam_ratios(tileable.replicates[0])
    assert max(seams_ordinary.values()) > 2 * SEAMLESS_RATIO, seams_ordinary
    assert max(seams_tileable.values()) < SEAMLESS_RATIO, seams_tileable
    assert tileable.settings["tileable"] and tileable.ranking()[0]["seams"] == seams_tileable
    assert "seams" not in ordinary.ranking()[0]


def test_cli_tileable_writes_the_seam_metric(tmp_path):
    from matview.cli import main

    torch.manual_seed(0)
    model = models.save(models.build("tiny", "colocated"), tmp_path / "tiny")
    out = tmp_path / "out"
    assert main(["capture", str(PHOTO), "--model", str(model), "--num-seeds", "2", "--steps", "2",
                 "--resolution", "64", "--tileable", "--tile", "32", "-o", str(out), "--quiet"]) == 0
    rows = json.loads((out / "ranking.json").read_text())
    assert all(set(row["seams"]) == {"diffuse", "specular", "roughness", "normals"} for row in rows)
