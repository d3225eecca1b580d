"""A measure of lighting baked into a diffuse map, needing no reference (issue 26).

A flash photo is brightest where the flash points (the centre, for a flash beside the lens)
and darker towards the edges: cosine, 1/r² falloff, the beam and the lens's vignette. A
capture that puts that shading into the diffuse map gives a material that is lit twice when
relit. Two numbers per diffuse map, both on its low-pass luminance (Rec. 709 luminance of the
linear albedo, area-averaged to LOW_PASS x LOW_PASS, so the material's own texture averages out):

- `centre_edge_ratio`: mean low-pass luminance within CENTRE_RADIUS of the centre (in
  half-widths: the map spans [-1, 1]²) over the mean in the border band beyond EDGE (in the
  max-norm: the outer eighth on each side). A stationary material gives ~1; a hotspot > 1; a
  linear ramp exactly 1 (the band and the disc are symmetric).
- `flash_correlation`: Pearson correlation of the low-pass with the flash's shading pattern,
  the low-pass luminance of a white Lambertian flat material's colocated render at the
  capture's camera distance (`flash_shading`; with the physical 1/r² falloff by default,
  which real flash photos have). A stationary material gives ~0 (exactly 0 for a uniform map,
  whose low-pass has no variance), a map multiplied by the pattern 1.

`baked_light(diffuse)` computes both; capture records them per replicate in ranking.json
("baked_light", `matview.capture.CaptureResult.ranking`); `matview baked-light` prints them for
captures, material folders and photos (a photo as its own diffuse map, the naive estimate).
"""

from __future__ import annotations

import torch
from torch import Tensor

from matview.core.geometry import DEFAULT_CAMERA_DISTANCE
from matview.core.maps import resize
from matview.render.ggx import render_colocated

#: the low-pass: area averages over LOW_PASS x LOW_PASS blocks of the map
LOW_PASS = 16
#: the centre disc's radius, in half-widths of the map
CENTRE_RADIUS = 0.25
#: the border band: pixels whose centres lie beyond EDGE in the max-norm (half-widths)
EDGE = 0.75
#: the flash pattern is rendered at this many pixels a side, then low-passed like the maps
PATTERN_PIXELS = 4 * LOW_PASS
#: a low-pass whose standard deviation is below this fraction of its mean has no pattern (correlation 0)
FLAT = 1e-6
MEASURES = ("centre_edge_ratio", "flash_correlation")
#: issue 26's goal for the default capture's diffuse maps: a centre/edge ratio within 15 % of 1, a correlation below 0.2
GOAL_RATIO_TOLERANCE = 0.15
GOAL_CORRELATION = 0.2


def looks_unlit(row: dict) -> bool:
    """Whether a measured map ({"centre_edge_ratio", "flash_correlation"}) meets the goal: no
    hotspot or falloff left to see."""
    return abs(row["centre_edge_ratio"] - 1) <= GOAL_RATIO_TOLERANCE and row["flash_correlation"] < GOAL_CORRELATION


def luminance(rgb: Tensor) -> Tensor:
    """(..., 3, H, W) linear RGB -> (..., H, W), Rec. 709 weights."""
    return 0.2126 * rgb[..., 0, :, :] + 0.7152 * rgb[..., 1, :, :] + 0.0722 * rgb[..., 2, :, :]


def low_pass(image: Tensor, size: int = LOW_PASS) -> Tensor:
    """(..., H, W) -> (..., size, size) area averages (`matview.core.maps.resize`); a smaller
    image is enlarged bilinearly."""
    return resize(image.to(torch.float32), size)


def regions(size: int = LOW_PASS) -> tuple[Tensor, Tensor]:
    """(centre, edge) boolean (size, size) masks of the low-pass grid (pixel centres)."""
    steps = (torch.arange(size, dtype=torch.float64) + 0.5) / size * 2 - 1
    y, x = torch.meshgrid(steps, steps, indexing="ij")
    return torch.hypot(x, y) < CENTRE_RADIUS, torch.maximum(x.abs(), y.abs()) > EDGE


def flash_shading(camera_distance: float = DEFAULT_CAMERA_DISTANCE, *, size: int = LOW_PASS,
                  falloff: bool = True) -> Tensor:
    """(size, size) the flash's shading pattern: the low-pass luminance of a white Lambertian
    flat material (diffuse 1, specular 0, flat normals) rendered with the colocated camera and
    flash at `camera_distance`, unclipped; `falloff`: with 1/r² (radiance ∝ cos³ of the angle
    off the axis), else the paper's light without falloff (∝ cos)."""
    flat = torch.zeros(10, PATTERN_PIXELS, PATTERN_PIXELS)
    flat[0:3], flat[6], flat[9] = 1.0, 1.0, 1.0
    render = render_colocated(flat, float(camera_distance), clip=False, falloff=falloff)
    return low_pass(luminance(render), size)


def _correlation(a: Tensor, b: Tensor) -> Tensor:
    """Pearson correlation over the last two dims, (..., S, S) with (S, S) -> (...); 0 where `a`
    is flat (standard deviation below FLAT of its mean)."""
    a = a.flatten(-2).to(torch.float64)
    b = b.flatten().to(torch.float64)
    mean = a.mean(-1, keepdim=True)
    a, b = a - mean, b - b.mean()
    std = a.square().mean(-1).sqrt()
    r = (a * b).sum(-1) / (a.norm(dim=-1) * b.norm()).clamp_min(1e-30)
    return torch.where(std <= FLAT * mean[..., 0].abs() + 1e-12, torch.zeros_like(r), r)


@torch.no_grad()
def baked_light(diffuse: Tensor, camera_distance: float = DEFAULT_CAMERA_DISTANCE, *,
                falloff: bool = True) -> dict[str, Tensor]:
    """The two measures of the module doc for diffuse maps (..., 3, H, W) (linear albedo; an
    SVBRDF (..., 10, H, W) gives its diffuse channels): {"centre_edge_ratio": (...),
    "flash_correlation": (...)} float32 tensors."""
    if diffuse.shape[-3] == 10:
        diffuse = diffuse[..., 0:3, :, :]
    if diffuse.dim() < 3 or diffuse.shape[-3] != 3:
        raise ValueError(f"baked_light: expected diffuse maps (..., 3, H, W) or SVBRDFs (..., 10, H, W), got "
                         f"{tuple(diffuse.shape)}")
    low = low_pass(luminance(diffuse.to(torch.float32).cpu()))
    centre, edge = regions(low.shape[-1])
    centre_mean = low[..., centre].mean(-1)
    edge_mean = low[..., edge].mean(-1)
    ratio = centre_mean.to(torch.float64) / edge_mean.to(torch.float64).clamp_min(1e-12)
    pattern = flash_shading(camera_distance, size=low.shape[-1], falloff=falloff)
    return {"centre_edge_ratio": ratio.to(torch.float32),
            "flash_correlation": _correlation(low, pattern).to(torch.float32)}


def baked_light_row(diffuse: Tensor, camera_distance: float = DEFAULT_CAMERA_DISTANCE) -> dict[str, float]:
    """`baked_light` of one diffuse map (3, H, W) (or SVBRDF (10, H, W)) as plain floats, rounded
    to 6 decimals: what a ranking.json row holds."""
    measured = baked_light(diffuse, camera_distance)
    return {name: round(float(measured[name]), 6) for name in MEASURES}
