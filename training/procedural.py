"""Procedural SVBRDFs: an infinite, seeded, diverse source of training materials.

`ProceduralMaterials(seed, size).sample(index)` returns a (10, H, W) SVBRDF (DESIGN §2 layout)
that depends only on (seed, index, size). Every material is built by one *family* (stone,
cells, tiles, wood, fabric, metal, bumps, paint) as four coherent layers, then optionally
weathered (scratches, dirt, rust, dust):

- base colour (linear RGB) and a metal mask → diffuse = base·(1 − m), specular =
  F0·(1 − m) + base·m with a homogeneous dielectric F0 in [0.03, 0.07] (metal-rough style, so
  dielectrics get grey ~0.04 specular and metals a coloured one and no diffuse);
- roughness, correlated with the structure (grout, grain, wear);
- a height field in *texture units* (the map is 1 unit wide), turned into normals with
  `matview.core.maps.normals_from_height`.

All noise is periodic, so every material tiles seamlessly. Fields are built from periodic
cubic-B-spline value noise evaluated with two small matrix products per octave (fast on CPU).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import torch
import torch.nn.functional as F

from matview.core.maps import normals_from_height

__all__ = ["FAMILIES", "ProceduralMaterials", "material_seed"]

FAMILIES = ("stone", "cells", "tiles", "wood", "fabric", "metal", "bumps", "paint")
_FAMILY_WEIGHTS = (0.15, 0.12, 0.15, 0.13, 0.11, 0.14, 0.09, 0.11)

_MASK64 = (1 << 64) - 1
_PLANE_UNITS = 2.0  # heights are built in texture units (map width 1); maps.py uses the [-1, 1]² plane


def material_seed(seed: int, index: int) -> int:
    """A well-mixed 63-bit seed for sample `index` of stream `seed` (splitmix64 of both)."""
    x = (int(seed) * 0x9E3779B97F4A7C15 + int(index) + 0x632BE59BD9B4E019) & _MASK64
    for _ in range(2):
        x = (x ^ (x >> 30)) * 0xBF58476D1CE4E5B9 & _MASK64
        x = (x ^ (x >> 27)) * 0x94D049BB133111EB & _MASK64
        x ^= x >> 31
    return x & ((1 << 63) - 1)


class _Rng:
    """Scalar and tensor draws from one torch.Generator (the only source of randomness)."""

    def __init__(self, seed: int):
        self.generator = torch.Generator().manual_seed(seed)

    def uniform(self, low: float = 0.0, high: float = 1.0) -> float:
        return low + (high - low) * torch.rand((), generator=self.generator).item()

    def loguniform(self, low: float, high: float) -> float:
        return math.exp(self.uniform(math.log(low), math.log(high)))

    def integer(self, low: int, high: int) -> int:
        """Uniform integer in [low, high]."""
        return int(torch.randint(low, high + 1, (), generator=self.generator).item())

    def chance(self, p: float) -> bool:
        return self.uniform() < p

    def choice(self, options, weights=None):
        w = torch.ones(len(options)) if weights is None else torch.tensor(weights, dtype=torch.float)
        return options[int(torch.multinomial(w, 1, generator=self.generator).item())]

    def rand(self, *shape) -> torch.Tensor:
        return torch.rand(shape, generator=self.generator)

    def randn(self, *shape) -> torch.Tensor:
        return torch.randn(shape, generator=self.generator)

    def child(self) -> "_Rng":
        """An independent stream that costs this one a single draw, so draws whose number
        depends on the resolution do not shift the rest of the material."""
        return _Rng(int(torch.randint(0, 2**62, (), generator=self.generator)))


# ---------------------------------------------------------------------------------------------
# Periodic noise primitives. Coordinates are in texture units: u (right) and v (down) in [0, 1).


@lru_cache(maxsize=256)
def _bspline_matrix(cells: int, size: int) -> torch.Tensor:
    """(size, cells) weights that evaluate a periodic cubic B-spline through `cells` knots."""
    p = (torch.arange(size, dtype=torch.float64) + 0.5) / size * cells - 0.5
    i0 = torch.floor(p)
    t = p - i0
    weights = torch.stack(
        [(1 - t) ** 3 / 6, (3 * t**3 - 6 * t**2 + 4) / 6, (-3 * t**3 + 3 * t**2 + 3 * t + 1) / 6, t**3 / 6], 1
    )
    matrix = torch.zeros(size, cells, dtype=torch.float64)
    rows = torch.arange(size)
    for k in range(4):
        cols = (i0.long() - 1 + k) % cells
        matrix.index_put_((rows, cols), weights[:, k], accumulate=True)
    return matrix.float()


def _normalise(x: torch.Tensor) -> torch.Tensor:
    return (x - x.mean()) / x.std().clamp_min(1e-6)


def _grid_noise(rng: _Rng, size: int, cells_x: int, cells_y: int) -> torch.Tensor:
    """One periodic octave of smooth value noise, (size, size), cells_x × cells_y knots."""
    if cells_x >= size and cells_y >= size:
        return rng.randn(size, size)
    cx, cy = min(cells_x, size), min(cells_y, size)
    knots = rng.randn(cy, cx)
    my = _bspline_matrix(cy, size) if cy < size else torch.eye(size)
    mx = _bspline_matrix(cx, size) if cx < size else torch.eye(size)
    return my @ knots @ mx.T


def fbm(rng: _Rng, size: int, cells: float, octaves: int = 5, gain: float = 0.5, stretch: float = 1.0) -> torch.Tensor:
    """Periodic fractal noise, (size, size), zero mean and unit std.

    cells: knots across the map at the first octave; stretch > 1 makes features longer along u
    (fewer knots in x) — fibres, brushing, grain."""
    rng = rng.child()
    total = torch.zeros(size, size)
    amplitude = 1.0
    for octave in range(octaves):
        c = cells * 2**octave
        cx = max(1, round(c / stretch))
        cy = max(1, round(c))
        total += amplitude * _normalise(_grid_noise(rng, size, cx, cy))
        amplitude *= gain
    return _normalise(total)


def sample_periodic(image: torch.Tensor, u: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Bilinear lookup of a periodic (..., S, S) image at texture coordinates u, v (any shape)."""
    size = image.shape[-1]
    x = u * size - 0.5
    y = v * size - 0.5
    x0, y0 = torch.floor(x), torch.floor(y)
    tx, ty = x - x0, y - y0
    x0, y0 = x0.long() % size, y0.long() % size
    x1, y1 = (x0 + 1) % size, (y0 + 1) % size
    flat = image.reshape(*image.shape[:-2], size * size)

    def at(yy, xx):
        return flat[..., (yy * size + xx).reshape(-1)].reshape(*image.shape[:-2], *u.shape)

    top = at(y0, x0) * (1 - tx) + at(y0, x1) * tx
    bottom = at(y1, x0) * (1 - tx) + at(y1, x1) * tx
    return top * (1 - ty) + bottom * ty


def _coords(size: int) -> tuple[torch.Tensor, torch.Tensor]:
    c = (torch.arange(size, dtype=torch.float32) + 0.5) / size
    v, u = torch.meshgrid(c, c, indexing="ij")
    return u, v


def smoothstep(edge0: float, edge1: float, x: torch.Tensor) -> torch.Tensor:
    t = ((x - edge0) / (edge1 - edge0)).clamp(0, 1)
    return t * t * (3 - 2 * t)


@dataclass
class _Voronoi:
    cells: int  # points per side (ids run to cells²)
    f1: torch.Tensor  # (S, S) distance to the nearest feature point (texture units)
    f2: torch.Tensor  # distance to the second nearest
    cell: torch.Tensor  # (S, S) int64 id of the nearest point's cell
    offset: torch.Tensor  # (2, S, S) vector from the nearest point to the pixel

    @property
    def edge(self) -> torch.Tensor:
        """Approximate distance to the cell border (half the F2 − F1 gap)."""
        return 0.5 * (self.f2 - self.f1)


def voronoi(rng: _Rng, size: int, cells: int, jitter: float = 0.9, squash: float = 1.0) -> _Voronoi:
    """Periodic jittered-grid Voronoi diagram with `cells`² points (3×3 neighbour search).

    squash > 1 stretches the cells along u (e.g. elongated stones)."""
    points = 0.5 + jitter * (rng.rand(cells, cells, 2) - 0.5)
    u, v = _coords(size)
    gu, gv = u * cells, v * cells
    ci, cj = torch.floor(gv).long(), torch.floor(gu).long()
    dists, ids, offs = [], [], []
    for di in (-1, 0, 1):
        for dj in (-1, 0, 1):
            ni, nj = ci + di, cj + dj
            p = points[ni % cells, nj % cells]  # (S, S, 2): (x, y) within the cell
            dx = gu - (nj.float() + p[..., 0])
            dy = gv - (ni.float() + p[..., 1])
            dists.append(torch.sqrt((dx / squash) ** 2 + dy**2) / cells)
            ids.append((ni % cells) * cells + nj % cells)
            offs.append(torch.stack([dx, dy]) / cells)
    dists_t = torch.stack(dists)
    two = torch.topk(dists_t, 2, dim=0, largest=False)
    nearest = two.indices[0]
    cell = torch.gather(torch.stack(ids), 0, nearest[None])[0]
    offset = torch.gather(torch.stack(offs), 0, nearest[None, None].expand(1, 2, size, size))[0]
    return _Voronoi(cells, two.values[0], two.values[1], cell, offset)


def splat_segments(size: int, start: torch.Tensor, end: torch.Tensor, weight: torch.Tensor, width: float) -> torch.Tensor:
    """Periodic anti-aliased lines: (S, S) coverage in [0, 1] of K segments (start, end (K, 2)
    in texture units) drawn with a Gaussian profile of `width` pixels; weight (K,) scales each
    line, tapered to zero at both ends. Cost grows with the total line length, not with K·S²."""
    lengths = torch.linalg.vector_norm(end - start, dim=1) * size
    steps = lengths.ceil().long().clamp_min(2) * 2
    segment = torch.repeat_interleave(torch.arange(start.shape[0]), steps)
    first = torch.cumsum(steps, 0) - steps
    t = (torch.arange(int(steps.sum())) - first[segment]).float() / (steps[segment] - 1).float()
    points = (start[segment] + (end - start)[segment] * t[:, None]) * size - 0.5
    value = weight[segment] * torch.sin(math.pi * t).clamp_min(0) ** 0.5 / 2  # two samples per pixel
    x0, y0 = torch.floor(points[:, 0]), torch.floor(points[:, 1])
    fx, fy = points[:, 0] - x0, points[:, 1] - y0
    image = torch.zeros(size * size)
    for dx, dy, w in ((0, 0, (1 - fx) * (1 - fy)), (1, 0, fx * (1 - fy)), (0, 1, (1 - fx) * fy), (1, 1, fx * fy)):
        index = ((y0.long() + dy) % size) * size + (x0.long() + dx) % size
        image.index_add_(0, index, value * w)
    image = image.view(1, 1, size, size)
    radius = max(1, math.ceil(2.5 * width))
    offsets = torch.arange(-radius, radius + 1).float()
    kernel = torch.exp(-0.5 * (offsets / width) ** 2)
    kernel = kernel / kernel.max()  # a line's peak stays ~weight
    image = F.conv2d(F.pad(image, (radius, radius, 0, 0), mode="circular"), kernel.view(1, 1, 1, -1))
    image = F.conv2d(F.pad(image, (0, 0, radius, radius), mode="circular"), kernel.view(1, 1, -1, 1))
    peak = kernel.sum()  # a horizontal line's cross-section sums the kernel once along y
    return (image[0, 0] / peak).clamp(0, 1)


def _cell_random(rng: _Rng, cell: torch.Tensor, count: int, channels: int = 1) -> torch.Tensor:
    """(channels, S, S) per-cell uniform random values for integer cell ids < count."""
    table = rng.rand(count, channels)
    return table[cell].permute(2, 0, 1)


# ---------------------------------------------------------------------------------------------
# Colours (sRGB HSV, converted to linear with the v^2.2 convention).


def _hsv(h: float, s: float, v: float) -> torch.Tensor:
    """(3,) linear RGB of an sRGB colour given as hue in degrees, saturation and value."""
    h = (h % 360) / 60
    c = v * s
    x = c * (1 - abs(h % 2 - 1))
    rgb = [(c, x, 0), (x, c, 0), (0, c, x), (0, x, c), (x, 0, c), (c, 0, x)][int(h) % 6]
    m = v - c
    return torch.tensor([channel + m for channel in rgb]).clamp(0, 1) ** 2.2


_PALETTES = {
    # name: (hue range, saturation range, value range) in sRGB HSV
    "stone": ((15, 60), (0.0, 0.25), (0.25, 0.8)),
    "sandstone": ((20, 45), (0.2, 0.5), (0.45, 0.85)),
    "brick": ((0, 25), (0.35, 0.7), (0.3, 0.65)),
    "wood": ((18, 40), (0.35, 0.75), (0.2, 0.8)),
    "soil": ((20, 45), (0.25, 0.6), (0.12, 0.45)),
    "rust": ((10, 30), (0.55, 0.85), (0.25, 0.6)),
    "grout": ((20, 50), (0.0, 0.15), (0.3, 0.85)),
    "leather": ((10, 35), (0.3, 0.75), (0.08, 0.6)),
    "vivid": ((0, 360), (0.3, 0.9), (0.25, 0.9)),
    "muted": ((0, 360), (0.05, 0.4), (0.2, 0.85)),
    "neutral": ((0, 360), (0.0, 0.06), (0.05, 0.95)),
}

# Linear F0 of common metals (standard PBR reference values).
_METALS = {
    "silver": (0.97, 0.96, 0.91),
    "aluminium": (0.91, 0.92, 0.92),
    "gold": (1.00, 0.78, 0.34),
    "copper": (0.96, 0.64, 0.54),
    "brass": (0.91, 0.78, 0.42),
    "iron": (0.56, 0.57, 0.58),
    "chrome": (0.55, 0.56, 0.55),
    "titanium": (0.54, 0.50, 0.45),
    "nickel": (0.66, 0.61, 0.53),
    "zinc": (0.66, 0.68, 0.70),
}


def _colour(rng: _Rng, palette: str) -> torch.Tensor:
    (h0, h1), (s0, s1), (v0, v1) = _PALETTES[palette]
    return _hsv(rng.uniform(h0, h1), rng.uniform(s0, s1), rng.uniform(v0, v1))


def _jitter(rng: _Rng, colour: torch.Tensor, amount: float) -> torch.Tensor:
    """A nearby colour: multiplicative jitter per channel and overall."""
    scale = math.exp(rng.uniform(-amount, amount))
    tint = torch.exp((rng.rand(3) - 0.5) * amount)
    return (colour * scale * tint).clamp(0, 1)


def _tint(colour: torch.Tensor, random: torch.Tensor, spread: float) -> torch.Tensor:
    """Per-region variations of one colour: random (3, S, S) uniforms → brightness (channel 0)
    and a warm/cool and green/magenta shift (channels 1, 2) of relative size `spread`."""
    brightness = torch.exp(spread * 2 * (random[0] - 0.5))
    warm = torch.exp(spread * (random[1] - 0.5) * torch.tensor([1.0, 0.0, -1.0])[:, None, None])
    green = torch.exp(spread * 0.5 * (random[2] - 0.5) * torch.tensor([-0.5, 1.0, -0.5])[:, None, None])
    return (colour[:, None, None] * brightness[None] * warm * green).clamp(0, 1)


def _metal_colour(rng: _Rng) -> torch.Tensor:
    base = torch.tensor(_METALS[rng.choice(list(_METALS))])
    return _jitter(rng, base, 0.08).clamp(0.3, 1.0)


def _lerp(a: torch.Tensor, b: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """a, b: (3,) or (3, S, S) colours; t: (S, S) weights → (3, S, S)."""
    if a.dim() == 1:
        a = a[:, None, None]
    if b.dim() == 1:
        b = b[:, None, None]
    return a + (b - a) * t


# ---------------------------------------------------------------------------------------------
# Material layers and families.


@dataclass
class _Layers:
    base: torch.Tensor  # (3, S, S) linear base colour
    metal: torch.Tensor  # (S, S) in [0, 1]
    rough: torch.Tensor  # (S, S) perceptual roughness
    height: torch.Tensor  # (S, S) texture units (the map is 1 wide)
    f0: float  # dielectric reflectance


def _dielectric(base, rough, height, rng: _Rng) -> _Layers:
    return _Layers(base, torch.zeros_like(rough), rough, height, rng.uniform(0.03, 0.07))


def _variation(rng: _Rng, size: int, colour: torch.Tensor, amount: float, cells: float = 6) -> torch.Tensor:
    """Colour modulated by low-frequency brightness/tint noise: (3, S, S)."""
    bright = fbm(rng, size, cells, 4) * amount
    tint = fbm(rng, size, cells * 0.7, 3) * amount * 0.4
    return (colour[:, None, None] * torch.exp(bright)[None] * torch.exp(tint * torch.tensor([1.0, 0.0, -1.0])[:, None, None])).clamp(0, 1)


def _stone(rng: _Rng, size: int) -> _Layers:
    kind = rng.choice(["rock", "granite", "marble", "concrete", "sand", "slate"])
    u, v = _coords(size)
    if kind == "marble":
        base_col = _colour(rng, rng.choice(["neutral", "muted", "stone"]))
        base_col = base_col.clamp_min(0.15) if rng.chance(0.7) else base_col
        vein_col = _jitter(rng, base_col * rng.uniform(0.05, 0.5), 0.3)
        angle = rng.uniform(0, math.pi)
        freq = rng.integer(1, 4)
        warp = fbm(rng, size, rng.uniform(2, 4), 6, 0.55) * rng.uniform(0.6, 1.4)
        phase = (math.cos(angle) * u + math.sin(angle) * v) * freq * 2 * math.pi + warp * 3
        veins = (1 - torch.sin(phase).abs()) ** rng.uniform(8, 30)
        fine = (1 - fbm(rng, size, 8, 5, 0.6).abs()).clamp(0, 1) ** 12 * rng.uniform(0.2, 0.8)
        t = (veins + fine).clamp(0, 1)
        base = _lerp(_variation(rng, size, base_col, 0.15), vein_col, t)
        rough = (rng.uniform(0.04, 0.3) + 0.1 * t + 0.02 * fbm(rng, size, 16, 3)).clamp(0.02, 1)
        height = 0.0004 * fbm(rng, size, 24, 3) - 0.0005 * t
        return _dielectric(base, rough, height, rng)
    if kind == "granite":
        # a mosaic of crystals, each of one mineral colour (feldspar, quartz, mica, ...)
        minerals = torch.stack([_colour(rng, rng.choice(["stone", "neutral", "sandstone", "muted"])) for _ in range(4)])
        minerals[3] = minerals[3] * rng.uniform(0.05, 0.3)
        share = torch.tensor([rng.uniform(0.5, 1), rng.uniform(0.1, 0.6), rng.uniform(0.0, 0.4), rng.uniform(0.05, 0.4)])
        crystals = voronoi(rng, size, rng.integer(24, 64), 1.0)
        per_crystal = _cell_random(rng, crystals.cell, crystals.cells**2, 4)
        which = torch.searchsorted(torch.cumsum(share / share.sum(), 0), per_crystal[0].flatten().contiguous())
        which = which.clamp(max=3).view(size, size)
        base = minerals[which].permute(2, 0, 1) * _tint(torch.ones(3), per_crystal[1:], 0.25)
        base = base * torch.exp(0.1 * fbm(rng, size, 6, 3))[None]
        polished = rng.chance(0.5)
        rough = torch.full((size, size), rng.uniform(0.05, 0.25) if polished else rng.uniform(0.5, 0.85))
        rough = (rough + 0.06 * (per_crystal[3] - 0.5)).clamp(0.02, 1)
        relief = (per_crystal[3] - 0.5) * 0.6 + fbm(rng, size, 8, 4)
        height = (0.0002 if polished else 0.0015) * relief
        return _dielectric(base, rough, height, rng)
    if kind == "sand":
        colour = _colour(rng, rng.choice(["sandstone", "soil", "stone"]))
        ripples = torch.sin((v + 0.05 * fbm(rng, size, 3, 3)) * rng.integer(4, 14) * 2 * math.pi)
        grains = fbm(rng, size, size / rng.uniform(1.5, 4), 2, 0.5)
        height = 0.006 * ripples * rng.uniform(0, 1) + 0.0015 * grains + 0.004 * fbm(rng, size, 4, 4)
        base = _variation(rng, size, colour, 0.15, 5) * torch.exp(0.12 * grains)[None]
        rough = (rng.uniform(0.7, 0.95) + 0.04 * grains).clamp(0, 1)
        return _dielectric(base.clamp(0, 1), rough, height, rng)
    if kind == "slate":
        colour = _colour(rng, rng.choice(["neutral", "stone", "muted"])) * rng.uniform(0.3, 0.8)
        layers = fbm(rng, size, rng.uniform(4, 8), 6, 0.6, stretch=rng.uniform(3, 8))
        steps = torch.floor(layers * rng.uniform(1.5, 3)) / 3
        height = 0.006 * steps + 0.002 * layers
        base = _variation(rng, size, colour, 0.2, 4) * torch.exp(0.15 * steps)[None]
        rough = (rng.uniform(0.35, 0.7) - 0.1 * steps.clamp(-1, 1)).clamp(0.05, 1)
        return _dielectric(base.clamp(0, 1), rough, height, rng)
    # rock and concrete
    colour_a = _colour(rng, rng.choice(["stone", "sandstone", "neutral"]))
    colour_b = _jitter(rng, colour_a, 0.5)
    cells = rng.uniform(2, 6)
    shape = fbm(rng, size, cells, 7, rng.uniform(0.45, 0.65))
    if kind == "rock":
        ridged = 1 - fbm(rng, size, cells * 1.5, 6, 0.55).abs()
        h = shape * 0.6 + ridged * rng.uniform(0.3, 1.0)
        height = rng.uniform(0.01, 0.03) * h
        cavity = smoothstep(-1.5, 1.0, _normalise(h))
        base = _lerp(colour_a, colour_b, smoothstep(-0.8, 0.8, fbm(rng, size, cells, 4)))
        base = base * (0.45 + 0.55 * cavity)[None]
        rough = (rng.uniform(0.55, 0.85) + 0.1 * (1 - cavity)).clamp(0, 1)
    else:  # concrete / plaster with pits
        height = rng.uniform(0.001, 0.004) * shape + 0.0008 * fbm(rng, size, size / 4, 2)
        pits = voronoi(rng, size, rng.integer(12, 40))
        radius = rng.uniform(0.1, 0.3) / pits.cells
        keep = _cell_random(rng, pits.cell, pits.cells**2)[0] < rng.uniform(0.2, 0.7)
        pit = (1 - (pits.f1 / radius).clamp(max=1) ** 2) * keep
        height = height - rng.uniform(0.001, 0.004) * pit
        base = _lerp(colour_a, colour_b, smoothstep(-1, 1, fbm(rng, size, cells, 5)) * 0.5)
        base = base * (1 - 0.5 * pit)[None] * torch.exp(0.08 * fbm(rng, size, size / 8, 2))[None]
        rough = (rng.uniform(0.65, 0.95) + 0.05 * fbm(rng, size, 8, 3)).clamp(0, 1)
    return _dielectric(base.clamp(0, 1), rough, height, rng)


def _cells(rng: _Rng, size: int) -> _Layers:
    kind = rng.choice(["cobble", "cracked", "leather", "scales"], [0.35, 0.3, 0.25, 0.1])
    warp_u, warp_v = fbm(rng, size, 3, 4), fbm(rng, size, 3, 4)
    if kind == "leather":
        colour = _colour(rng, rng.choice(["leather", "leather", "vivid", "neutral"]))
        cellular = voronoi(rng, size, rng.integer(20, 45), 1.0)
        crease = 1 - smoothstep(0, rng.uniform(0.002, 0.006), cellular.edge)
        pores = fbm(rng, size, size / 3, 1)
        fine = fbm(rng, size, 10, 4)
        height = -0.0025 * crease + 0.0003 * pores + 0.0008 * fine
        base = _variation(rng, size, colour, 0.12, 4) * (1 - 0.35 * crease)[None]
        rough = (rng.uniform(0.3, 0.7) + 0.15 * crease + 0.05 * fine).clamp(0, 1)
        return _dielectric(base.clamp(0, 1), rough, height, rng)
    count = rng.integer(3, 12) if kind != "scales" else rng.integer(8, 16)
    cellular = voronoi(rng, size, count, 0.9, squash=rng.uniform(1, 1.6) if kind == "cobble" else 1.0)
    n_cells = count * count
    per_cell = _cell_random(rng, cellular.cell, n_cells, 3)
    cell_size = 1.0 / count
    if kind == "scales":
        colour = _colour(rng, rng.choice(["vivid", "muted", "leather"]))
        dome = (1 - (cellular.f1 / (0.8 * cell_size)).clamp(max=1) ** 2).sqrt()
        height = 0.02 * cell_size * 8 * dome * (0.8 + 0.4 * per_cell[0])
        base = _lerp(colour * 0.4, colour, dome) * (0.8 + 0.4 * per_cell[1])[None]
        rough = (rng.uniform(0.2, 0.6) - 0.1 * dome).clamp(0.05, 1)
        return _dielectric(base.clamp(0, 1), rough, height, rng)
    edge_noise = 0.15 * cell_size * (warp_u * 0.5 + fbm(rng, size, count * 4, 3) * 0.5)
    edge = cellular.edge + edge_noise * 0.2
    if kind == "cobble":
        stone = _colour(rng, rng.choice(["stone", "sandstone", "brick", "neutral"]))
        mortar = _colour(rng, rng.choice(["grout", "soil"]))
        gap = rng.uniform(0.04, 0.12) * cell_size
        top = smoothstep(0, gap * 2, edge - gap / 2)
        dome = smoothstep(0, cell_size * 0.6, edge)
        detail = fbm(rng, size, count * 3, 5)
        height = cell_size * (0.05 * top + 0.08 * dome * rng.uniform(0.3, 1) + 0.01 * detail * top)
        mortar = mortar * rng.uniform(0.35, 0.9)
        spread = rng.uniform(0.1, 0.5)
        stone_map = _tint(stone, per_cell, spread) * torch.exp(0.15 * detail)[None]
        base = _lerp(mortar[:, None, None] * torch.exp(0.2 * fbm(rng, size, 20, 3))[None], stone_map, top)
        rough = (rng.uniform(0.5, 0.85) * top + 0.95 * (1 - top) + 0.05 * detail).clamp(0, 1)
        return _dielectric(base.clamp(0, 1), rough, height, rng)
    # cracked earth / dried paint
    surface = _colour(rng, rng.choice(["soil", "sandstone", "grout", "muted"]))
    depth_col = surface * rng.uniform(0.15, 0.5)
    width = rng.uniform(0.004, 0.012)
    crack = 1 - smoothstep(0, width, edge)
    curl = smoothstep(0, cell_size * 0.5, edge)
    detail = fbm(rng, size, 12, 5)
    height = -0.006 * crack - 0.004 * curl * rng.uniform(-1, 1) + 0.0015 * detail
    base = _lerp(_variation(rng, size, surface, 0.15, 5) * (0.85 + 0.3 * per_cell[0])[None], depth_col, crack)
    rough = (rng.uniform(0.75, 0.95) + 0.03 * detail).clamp(0, 1)
    return _dielectric(base.clamp(0, 1), rough, height, rng)


def _wood_pattern(rng: _Rng, size: int, along: torch.Tensor, across: torch.Tensor, boards: torch.Tensor | None = None) -> dict:
    """Wood on coordinates (along, across the grain, texture units): colour t in [0, 1] (0 =
    early wood, 1 = late wood), pore mask, fibre noise and ring relief."""
    offset = torch.zeros_like(along) if boards is None else boards
    ring_freq = rng.uniform(12, 40)
    axis_depth = rng.uniform(0.05, 0.6)
    wobble = sample_periodic(fbm(rng, size, 2, 4, 0.5, stretch=4), along, across * 0.2)
    knotty = sample_periodic(fbm(rng, size, 3, 4), along, across)
    radius = torch.sqrt((across + offset - 0.5) ** 2 + axis_depth**2) + 0.03 * wobble + 0.01 * knotty
    ring = torch.frac(radius * ring_freq + offset * 7.3)
    late = smoothstep(rng.uniform(0.5, 0.75), 0.98, ring) * (1 - smoothstep(0.98, 1.0, ring))
    fibres = sample_periodic(fbm(rng, size, 60, 3, 0.6, stretch=25), along, across)
    pores = smoothstep(1.4, 2.4, sample_periodic(fbm(rng, size, 90, 1, stretch=12), along, across))
    return {"late": late, "fibres": fibres, "pores": pores, "ring": ring}


def _wood(rng: _Rng, size: int, along=None, across=None, boards=None) -> _Layers:
    u, v = _coords(size)
    planks = along is None and rng.chance(0.6)
    if along is None:
        along, across = (u, v) if rng.chance(0.5) else (v, u)
    seams = torch.zeros_like(u)
    if planks:
        count = rng.integer(2, 7)
        board = torch.floor(across * count)
        board_rand = torch.rand(count, generator=rng.generator)
        stagger = torch.rand(count, generator=rng.generator)[board.long() % count]
        local = torch.frac(across * count)
        length = rng.choice([0.5, 1.0, 1.0])
        endpos = torch.frac(along / length + stagger)
        seam_w = rng.uniform(0.002, 0.006)
        seams = torch.maximum(
            1 - smoothstep(0, seam_w * count, torch.minimum(local, 1 - local)),
            1 - smoothstep(0, seam_w / length, torch.minimum(endpos, 1 - endpos)),
        )
        boards = board_rand[board.long() % count] + torch.floor(along / length + stagger) * 0.37
    pattern = _wood_pattern(rng, size, along, across, boards)
    early = _colour(rng, "wood")
    late = _jitter(rng, early * rng.uniform(0.35, 0.75), 0.2)
    if rng.chance(0.15):  # stained or painted dark wood
        early, late = early * 0.3, late * 0.3
    t = (pattern["late"] + 0.35 * pattern["fibres"]).clamp(0, 1)
    base = _lerp(early, late, t) * (1 - 0.5 * pattern["pores"])[None]
    if boards is not None:
        tint = torch.exp(0.25 * (torch.frac(boards * 13.7)[None] - 0.5)) * torch.exp(
            0.1 * (torch.frac(boards * 7.1)[None] - 0.5) * torch.tensor([1.0, 0.0, -1.0])[:, None, None]
        )
        base = base * tint
    base = base * (1 - 0.7 * seams)[None]
    varnish = rng.chance(0.5)
    rough_base = rng.uniform(0.08, 0.3) if varnish else rng.uniform(0.45, 0.8)
    rough = (rough_base + 0.15 * pattern["pores"] + 0.05 * pattern["late"] + 0.4 * seams).clamp(0.02, 1)
    relief = 0.0 if varnish else rng.uniform(0.0005, 0.0015)
    height = relief * (pattern["late"] + 0.4 * pattern["fibres"]) - 0.0008 * pattern["pores"] - 0.004 * seams
    return _dielectric(base.clamp(0, 1), rough, height, rng)


def _tiles(rng: _Rng, size: int) -> _Layers:
    kind = rng.choice(["ceramic", "brick", "slab", "parquet", "mosaic"])
    u, v = _coords(size)
    if kind == "brick":
        rows = 2 * rng.integer(3, 8)
        cols = max(1, round(rows / rng.uniform(2, 3.5) / 2)) * 2
        stagger = 0.5
    elif kind == "mosaic":
        rows = rng.integer(8, 20)
        cols, stagger = rows, 0.0
    elif kind == "parquet":
        rows = 2 * rng.integer(1, 3)
        cols, stagger = rows, 0.0
    else:
        rows = rng.integer(2, 8)
        cols = rows * rng.choice([1, 1, 2]) if rng.chance(0.7) else rows
        stagger = rng.choice([0.0, 0.0, 0.5]) if rows % 2 == 0 else 0.0
    row = torch.floor(v * rows)
    uu = u + stagger * (row % 2) / cols
    col = torch.floor(uu * cols) % cols
    fu, fv = torch.frac(uu * cols), torch.frac(v * rows)
    tile_id = (row.long() * cols + col.long())
    n_tiles = rows * cols
    per_tile = _cell_random(rng, tile_id, n_tiles, 4)
    # distance to the tile border in texture units, roughened for hand-made tiles/bricks
    edge = torch.minimum(torch.minimum(fu, 1 - fu) / cols, torch.minimum(fv, 1 - fv) / rows)
    chip = {"brick": 0.004, "slab": 0.002, "ceramic": 0.0005, "mosaic": 0.0005, "parquet": 0.0}[kind]
    edge = edge + chip * fbm(rng, size, 30, 3)
    grout_w = {"brick": rng.uniform(0.006, 0.015), "parquet": rng.uniform(0.0005, 0.0015)}.get(kind, rng.uniform(0.002, 0.008))
    bevel = rng.uniform(0.002, 0.008) if kind != "parquet" else 0.001
    top = smoothstep(grout_w / 2, grout_w / 2 + bevel, edge)
    grout_col = _colour(rng, "grout")
    grout = grout_col[:, None, None] * torch.exp(0.2 * fbm(rng, size, 30, 3))[None]
    if kind == "parquet":
        along = torch.where((row + col) % 2 == 0, u, v)
        across = torch.where((row + col) % 2 == 0, v, u) * rng.integer(2, 5)
        inner = _wood(rng, size, along, across, boards=torch.floor(across) + tile_id.float() * 0.61)
        inner.height = inner.height + 0.002 * top
        inner.base = inner.base * (0.6 + 0.4 * top)[None]
        return inner
    if kind in ("brick", "slab"):
        palette = "brick" if kind == "brick" else rng.choice(["stone", "sandstone", "neutral"])
        colour = _colour(rng, palette)
        detail = fbm(rng, size, rows * 3, 5)
        face = colour[:, None, None] * (0.65 + 0.7 * per_tile[:3]) ** 0.8 * torch.exp(0.2 * detail)[None]
        face_rough = (rng.uniform(0.6, 0.9) + 0.05 * detail) if kind == "brick" else (rng.uniform(0.3, 0.8) + 0.05 * detail)
        height = 0.008 * top + 0.0015 * detail * top + 0.002 * (per_tile[3] - 0.5) * top
        rough = face_rough * top + 0.95 * (1 - top)
    else:  # glazed ceramic / mosaic glass
        colours = [_colour(rng, rng.choice(["vivid", "muted", "neutral"])) for _ in range(3)]
        which = torch.floor(per_tile[0] * rng.integer(1, 3)).long().clamp(max=2)
        if rng.chance(0.3):  # checkerboard
            which = ((row + col) % 2).long()
        face = torch.stack(colours)[which].permute(2, 0, 1) * (0.9 + 0.2 * per_tile[1])[None]
        glaze = fbm(rng, size, rows * 2, 3)
        face = face * torch.exp(0.05 * glaze)[None]
        rough = rng.uniform(0.03, 0.25) * top + 0.9 * (1 - top) + 0.02 * glaze
        # glazed tiles are slightly pillowed and tilted individually
        pillow = torch.sin(math.pi * fu) * torch.sin(math.pi * fv)
        tilt = ((per_tile[2] - 0.5) * (fu - 0.5) / cols + (per_tile[3] - 0.5) * (fv - 0.5) / rows) * 0.1
        height = 0.005 * top + 0.0008 * pillow + tilt + 0.0002 * glaze
    base = _lerp(grout, face.clamp(0, 1), top)
    return _dielectric(base.clamp(0, 1), rough.clamp(0.02, 1), height, rng)


def _fabric(rng: _Rng, size: int) -> _Layers:
    kind = rng.choice(["plain", "twill", "basket", "satin"])
    threads = 2 * rng.integer(6, 30)
    u, v = _coords(size)
    cx, cy = torch.floor(u * threads).long(), torch.floor(v * threads).long()
    fx, fy = torch.frac(u * threads), torch.frac(v * threads)
    if kind == "plain":
        warp_on_top = (cx + cy) % 2 == 0
        span = 1
    elif kind == "twill":
        warp_on_top = (cx + cy) % 4 < 2
        span = 2
    elif kind == "basket":
        warp_on_top = (cx // 2 + cy // 2) % 2 == 0
        span = 2
    else:
        warp_on_top = (cx * 2 + cy) % 5 != 0
        span = 4
    # thread cross-sections (1 at the thread's centre line) and the over/under undulation
    across_warp = torch.sin(math.pi * fx).clamp_min(0) ** 0.5
    across_weft = torch.sin(math.pi * fy).clamp_min(0) ** 0.5
    bend_warp = torch.sin(math.pi * torch.frac(v * threads / span)) if span == 1 else 1.0
    bend_weft = torch.sin(math.pi * torch.frac(u * threads / span)) if span == 1 else 1.0
    h_warp = across_warp * (0.6 + 0.4 * bend_warp)
    h_weft = across_weft * (0.6 + 0.4 * bend_weft)
    top_h = torch.where(warp_on_top, h_warp, h_weft)
    fibres_warp = fbm(rng, size, threads * 3, 2, 0.5, stretch=1 / 6)
    fibres_weft = fbm(rng, size, threads * 3, 2, 0.5, stretch=6)
    fibres = torch.where(warp_on_top, fibres_warp, fibres_weft)
    thread_size = 1.0 / threads
    amplitude = rng.uniform(0.15, 0.35) * thread_size
    height = amplitude * top_h + 0.03 * thread_size * fibres
    colour_warp = _colour(rng, rng.choice(["vivid", "muted", "neutral"]))
    colour_weft = colour_warp if rng.chance(0.5) else _colour(rng, rng.choice(["vivid", "muted", "neutral"]))
    warp_map = colour_warp[:, None, None].expand(3, size, size)
    weft_map = colour_weft[:, None, None].expand(3, size, size)
    if rng.chance(0.35):  # stripes / tartan: thread colours follow a repeating colour sequence
        period = rng.integer(2, 4)
        hue = rng.uniform(0, 360)
        sequence = torch.stack(
            [_hsv(hue + rng.uniform(-40, 40), rng.uniform(0.2, 0.7), rng.uniform(0.15, 0.8)) for _ in range(period)]
            + [colour_warp]
        )
        pattern = torch.randint(0, period + 1, (threads,), generator=rng.generator)
        warp_map = sequence[pattern[cx]].permute(2, 0, 1)
        weft_map = sequence[pattern[cy]].permute(2, 0, 1) if rng.chance(0.6) else weft_map
    base = torch.where(warp_on_top[None], warp_map, weft_map)
    base = base * (0.55 + 0.45 * top_h)[None] * torch.exp(0.12 * fibres)[None]
    rough = (rng.uniform(0.6, 0.95) + 0.05 * fibres).clamp(0, 1)
    return _dielectric(base.clamp(0, 1), rough, height, rng)


def _metal(rng: _Rng, size: int) -> _Layers:
    kind = rng.choice(["polished", "brushed", "hammered", "cast", "anodised"])
    colour = _metal_colour(rng)
    u, v = _coords(size)
    detail = fbm(rng, size, 6, 5)
    if kind == "brushed":
        angle = rng.choice([0.0, math.pi / 2, rng.uniform(0, math.pi)])
        brush = fbm(rng, size, size, 1, stretch=rng.uniform(30, 120)) + 0.5 * fbm(rng, size, size / 4, 2, stretch=20)
        ca, sa = math.cos(angle), math.sin(angle)
        brush = sample_periodic(brush, ca * u + sa * v, -sa * u + ca * v) if angle else brush
        rough = rng.uniform(0.2, 0.45) + 0.03 * brush + 0.03 * detail
        height = 0.00003 * brush
    elif kind == "hammered":
        dents = voronoi(rng, size, rng.integer(8, 25), 1.0)
        r = 1.0 / dents.cells
        dome = (dents.f1 / r).clamp(max=1.2) ** 2
        height = rng.uniform(0.004, 0.01) * dome * r * 10
        rough = rng.uniform(0.1, 0.35) + 0.03 * detail
    elif kind == "cast":
        rough = rng.uniform(0.4, 0.7) + 0.1 * detail
        height = 0.002 * fbm(rng, size, 10, 5) + 0.0005 * fbm(rng, size, size / 4, 2)
    elif kind == "anodised":
        colour = _jitter(rng, _colour(rng, "vivid").clamp_min(0.05) ** 0.45, 0.1)
        rough = rng.uniform(0.15, 0.4) + 0.03 * detail
        height = 0.0003 * fbm(rng, size, size / 6, 2)
    else:
        rough = rng.uniform(0.03, 0.15) + 0.02 * detail
        height = 0.0002 * detail
    base = _variation(rng, size, colour, 0.05, 4)
    rough = torch.as_tensor(rough).expand(size, size).clamp(0.02, 1)
    return _Layers(base, torch.ones(size, size), rough, torch.as_tensor(height).expand(size, size).clone(), 0.04)


def _bumps(rng: _Rng, size: int) -> _Layers:
    kind = rng.choice(["diamond_plate", "dots", "rubber", "perforated"])
    u, v = _coords(size)
    count = rng.integer(4, 16)
    fu, fv = torch.frac(u * count), torch.frac(v * count)
    cell = 1.0 / count
    metal_surface = kind in ("diamond_plate", "perforated") and rng.chance(0.8)
    colour = _metal_colour(rng) if metal_surface else _colour(rng, rng.choice(["neutral", "vivid", "muted"]))
    detail = fbm(rng, size, 8, 4)
    if kind == "diamond_plate":
        row = torch.floor(v * count)
        angle = torch.where(row % 2 == 0, math.pi / 4, -math.pi / 4)
        x, y = fu - 0.5, fv - 0.5
        along = x * torch.cos(angle) + y * torch.sin(angle)
        across = -x * torch.sin(angle) + y * torch.cos(angle)
        lozenge = 1 - ((along / 0.42) ** 2 + (across / 0.09) ** 2)
        bump = smoothstep(0, 0.5, lozenge)
        height = 0.12 * cell * bump
        holes = torch.zeros_like(u)
    elif kind == "perforated":
        r = rng.uniform(0.15, 0.4)
        d = torch.sqrt((fu - 0.5) ** 2 + (fv - 0.5) ** 2)
        holes = 1 - smoothstep(r - 0.03, r + 0.03, d)
        height = -0.1 * cell * holes
        bump = torch.zeros_like(u)
    else:
        r = rng.uniform(0.2, 0.42)
        d = torch.sqrt((fu - 0.5) ** 2 + (fv - 0.5) ** 2) / r
        bump = (1 - d.clamp(max=1) ** 2).sqrt()
        height = (0.15 if kind == "dots" else 0.3) * cell * r * bump
        holes = torch.zeros_like(u)
    height = height + 0.0005 * detail
    base = _variation(rng, size, colour, 0.08, 4) * (1 - 0.85 * holes)[None]
    if metal_surface:
        rough = (rng.uniform(0.15, 0.45) + 0.05 * detail + 0.5 * holes).clamp(0.02, 1)
        metal = 1 - holes
        return _Layers(base, metal, rough, height, rng.uniform(0.03, 0.07))
    rough = (rng.uniform(0.3, 0.9) + 0.05 * detail).clamp(0.02, 1) * (1 - 0.1 * bump)
    return _dielectric(base, rough, height, rng)


def _paint(rng: _Rng, size: int) -> _Layers:
    """Plastics and paints; painted metal chips off to reveal the metal beneath."""
    kind = rng.choice(["plastic", "plastic", "painted_metal", "peeling"])
    colour = _colour(rng, rng.choice(["vivid", "vivid", "muted", "neutral"]))
    peel = fbm(rng, size, rng.uniform(2, 5), 4, 0.6) if kind == "plastic" else fbm(rng, size, rng.uniform(2, 6), 6, 0.6)
    orange_peel = fbm(rng, size, rng.uniform(size / 12, size / 5), 2)
    gloss = rng.uniform(0.05, 0.5)
    height = rng.uniform(0.0001, 0.0005) * orange_peel
    base = _variation(rng, size, colour, 0.06, 3)
    if kind == "plastic":
        rough = (gloss + 0.03 * orange_peel).clamp(0.02, 1)
        return _dielectric(base, rough, height, rng)
    threshold = rng.uniform(0.4, 1.5)
    paint = smoothstep(-threshold - 0.1, -threshold + 0.05, peel)
    rim = smoothstep(0, 0.3, paint) * (1 - smoothstep(0.3, 1.0, paint))
    under_metal = kind == "painted_metal"
    under = _metal_colour(rng) if under_metal else _colour(rng, rng.choice(["grout", "wood", "stone"]))
    under_map = _variation(rng, size, under, 0.1, 6)
    base = _lerp(under_map, base, paint)
    height = height + 0.0015 * paint + 0.0005 * rim
    rough = (gloss * paint + rng.uniform(0.3, 0.8) * (1 - paint) + 0.03 * orange_peel).clamp(0.02, 1)
    metal = (1 - paint) if under_metal else torch.zeros(size, size)
    return _Layers(base.clamp(0, 1), metal, rough, height, rng.uniform(0.03, 0.07))


_SCRATCH_CHANCE = {"stone": 0.03, "cells": 0.0, "tiles": 0.12, "wood": 0.15, "fabric": 0.0, "metal": 0.5, "bumps": 0.3, "paint": 0.35}

_BUILDERS = {
    "stone": _stone,
    "cells": _cells,
    "tiles": _tiles,
    "wood": _wood,
    "fabric": _fabric,
    "metal": _metal,
    "bumps": _bumps,
    "paint": _paint,
}


# ---------------------------------------------------------------------------------------------
# Weathering layers.


def _scratches(rng: _Rng, size: int, layers: _Layers) -> None:
    count = round(rng.loguniform(5, 60))
    start = rng.rand(count, 2)
    main_angle = rng.uniform(0, math.pi)
    spread = rng.choice([0.15, 0.5, math.pi])
    angles = main_angle + (rng.rand(count) - 0.5) * spread
    lengths = 0.03 + 0.4 * rng.rand(count) ** 3
    end = start + torch.stack([torch.cos(angles), torch.sin(angles)], 1) * lengths[:, None]
    depth = 0.2 + 0.8 * rng.rand(count) ** 2
    groove = splat_segments(size, start, end, depth, rng.uniform(0.5, 1.2) * size / 256)
    layers.height = layers.height - rng.uniform(0.3, 1.5) / 256 * groove
    layers.rough = (layers.rough + (rng.uniform(0.02, 0.15) * groove)).clamp(0.02, 1)
    layers.base = (layers.base * (1 + rng.uniform(-0.2, 0.2) * groove)[None]).clamp(0, 1)


def _dirt(rng: _Rng, size: int, layers: _Layers) -> None:
    colour = (_colour(rng, rng.choice(["soil", "grout", "neutral"])) * rng.uniform(0.3, 1.0)).clamp(max=0.35)
    cavity = -_normalise(layers.height) if layers.height.std() > 1e-7 else torch.zeros(size, size)
    patches = fbm(rng, size, rng.uniform(2, 6), 5, 0.6)
    amount = smoothstep(rng.uniform(0.0, 1.2), 2.5, patches + 0.6 * cavity) * rng.uniform(0.4, 0.95)
    layers.base = _lerp(layers.base, colour, amount)
    layers.rough = (layers.rough * (1 - amount) + rng.uniform(0.7, 1.0) * amount).clamp(0.02, 1)
    layers.metal = layers.metal * (1 - amount)


def _rust(rng: _Rng, size: int, layers: _Layers) -> None:
    colour_a, colour_b = _colour(rng, "rust"), _colour(rng, "rust") * 0.5
    spread = fbm(rng, size, rng.uniform(2, 5), 6, 0.6)
    cavity = -_normalise(layers.height) if layers.height.std() > 1e-7 else torch.zeros(size, size)
    amount = smoothstep(rng.uniform(-0.2, 1.2), 1.6, spread + 0.3 * cavity)
    grain = fbm(rng, size, size / 6, 3)
    rust_col = _lerp(colour_a, colour_b, smoothstep(-1, 1, grain + fbm(rng, size, 8, 3)))
    layers.base = _lerp(layers.base, rust_col, amount)
    layers.metal = layers.metal * (1 - amount)
    layers.rough = (layers.rough * (1 - amount) + (0.8 + 0.1 * grain) * amount).clamp(0.02, 1)
    layers.height = layers.height + amount * (0.0015 + 0.0008 * grain)


def _dust(rng: _Rng, size: int, layers: _Layers) -> None:
    colour = _colour(rng, "grout").clamp(0.1, 0.5)
    amount = smoothstep(-1, 2, fbm(rng, size, rng.uniform(1, 4), 4)) * rng.uniform(0.1, 0.3)
    layers.base = _lerp(layers.base, colour, amount)
    layers.rough = (layers.rough + 0.4 * amount).clamp(0.02, 1)


# ---------------------------------------------------------------------------------------------


def _assemble(layers: _Layers) -> torch.Tensor:
    """(10, S, S) SVBRDF from the layers (metal-rough conversion, normals from the height)."""
    metal = layers.metal.clamp(0, 1)[None]
    base = layers.base.clamp(0, 1)
    diffuse = base * (1 - metal)
    specular = layers.f0 * (1 - metal) + base * metal
    rough = layers.rough.clamp(0.02, 1)[None]
    normals = normals_from_height(_PLANE_UNITS * layers.height[None].float(), boundary="periodic")
    return torch.cat([diffuse, specular, rough, normals]).float()


class ProceduralMaterials:
    """Infinite stream of procedural SVBRDFs; sample(index) depends only on (seed, index, size).

    families: restrict to some of FAMILIES (default all, weighted towards the common ones).
    weathering: probability scale for scratches/dirt/rust/dust overlays (1 = default)."""

    def __init__(self, seed: int = 0, size: int = 256, families=None, weathering: float = 1.0):
        if size < 8:
            raise ValueError(f"procedural material size must be at least 8 pixels, got {size}")
        families = tuple(FAMILIES if families is None else families)
        unknown = [f for f in families if f not in _BUILDERS]
        if unknown or not families:
            raise ValueError(f"unknown procedural families {unknown or families}; expected some of {FAMILIES}")
        self.seed = int(seed)
        self.size = int(size)
        self.families = families
        self.weights = [_FAMILY_WEIGHTS[FAMILIES.index(f)] for f in families]
        self.weathering = float(weathering)

    def family(self, index: int) -> str:
        """The family that sample(index) comes from."""
        return self._draw(index)[1]

    def _draw(self, index: int) -> tuple[_Rng, str]:
        rng = _Rng(material_seed(self.seed, index))
        return rng, rng.choice(self.families, self.weights)

    def layers(self, index: int) -> tuple[str, _Layers]:
        rng, family = self._draw(index)
        layers = _BUILDERS[family](rng, self.size)
        metallic = float(layers.metal.mean()) > 0.5
        w = self.weathering
        if rng.chance(w * (0.5 if metallic else _SCRATCH_CHANCE[family])):
            _scratches(rng, self.size, layers)
        if metallic and rng.chance(w * 0.3):
            _rust(rng, self.size, layers)
        if rng.chance(w * 0.25):
            _dirt(rng, self.size, layers)
        if rng.chance(w * 0.1):
            _dust(rng, self.size, layers)
        layers.height = layers.height * rng.loguniform(0.5, 2.0)
        return family, layers

    def sample(self, index: int) -> torch.Tensor:
        """(10, size, size) float32 SVBRDF number `index`."""
        return _assemble(self.layers(index)[1])

    def height(self, index: int) -> torch.Tensor:
        """(1, size, size) the height field that sample(index)'s normals come from, in the units
        of `matview.core.maps` (the material spans [-1, 1]²), periodic boundary."""
        return _PLANE_UNITS * self.layers(index)[1].height[None].float()

    def batch(self, indices) -> torch.Tensor:
        """(B, 10, size, size) for a sequence of indices."""
        return torch.stack([self.sample(int(i)) for i in indices])

    def __getitem__(self, index: int) -> torch.Tensor:
        return self.sample(index)
