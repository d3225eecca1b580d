"""Direct lighting of a flat material by an equirectangular HDR environment map.

Directions: the material's normal is +z ("up"). Row r of an H×W map spans the polar angle
θ ∈ [rπ/H, (r+1)π/H] from +z (row 0 is the zenith), column c the azimuth
φ ∈ [2πc/W, 2π(c+1)/W], direction (sinθ cosφ, sinθ sinφ, cosθ); a `rotation` ψ (radians,
counter-clockwise seen from above) turns the map about the normal, so the map's azimuth φ
lights the world direction φ + ψ. The map is piecewise constant per texel; only the upper
hemisphere (θ < π/2) reaches the plane.

Units: map values are radiance. The rendered value is the outgoing radiance
∫ f·L·cos dω = (1/π)∫ s(ω)·L(ω) dω, where s = π·f·(n·ω) is what `matview.render.shade`
computes for a point light, so a uniform environment of radiance L renders a white Lambertian
plane to exactly L (and albedo a to a·L), the same value a default unit point light gives it
at normal incidence.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import Tensor

from matview.core.geometry import DEFAULT_CAMERA_DISTANCE
from matview.core.maps import height_from_normals
from matview.render.ggx import _check_svbrdf, pixel_positions, shade

LUMINANCE = (0.2126, 0.7152, 0.0722)
# Elements per (..., K, 3, H, W) intermediate before samples are processed in smaller groups.
CHUNK_ELEMENTS = 1 << 22


@dataclass(frozen=True, eq=False)
class EnvironmentMap:
    """An equirectangular environment: `radiance` (3, H, W) linear RGB, non-negative.

    The importance-sampling tables (a 2D piecewise-constant distribution over the texels of the
    upper hemisphere, weighted by luminance × texel solid angle) are built on construction.
    """

    radiance: Tensor
    _row_cdf: Tensor = field(init=False, repr=False)
    _col_cdf: Tensor = field(init=False, repr=False)
    _texel_pdf: Tensor = field(init=False, repr=False)  # per-texel density in solid angle

    def __post_init__(self) -> None:
        radiance = self.radiance
        if not isinstance(radiance, Tensor) or radiance.dim() != 3 or radiance.shape[0] != 3:
            shape = tuple(radiance.shape) if isinstance(radiance, Tensor) else type(radiance).__name__
            raise ValueError(f"environment radiance must be a (3, H, W) tensor, got {shape}")
        if radiance.shape[1] < 2 or radiance.shape[2] < 1:
            raise ValueError(f"environment map needs at least 2 rows, got {tuple(radiance.shape)}")
        if not torch.isfinite(radiance).all():
            raise ValueError("environment radiance has NaN/Inf values")
        radiance = radiance.float().clamp_min(0.0)  # lossy HDR codecs (DWAB) leave small negatives
        object.__setattr__(self, "radiance", radiance)
        self._build_distribution()

    # -- construction ---------------------------------------------------------------------
    @classmethod
    def load(cls, path: str | os.PathLike) -> "EnvironmentMap":
        """Read a linear float equirectangular map (EXR, HDR; any OpenImageIO codec, DWAB included)."""
        from matview.core.io import MaterialError, read_image_and_depth

        pixels, depth = read_image_and_depth(path)
        if depth not in ("half", "float"):
            raise MaterialError(f"{path}: environment maps must be linear float images (EXR/HDR), got {depth}-bit")
        if pixels.shape[2] == 1:
            pixels = pixels.repeat(3, axis=2)
        elif pixels.shape[2] < 3:
            raise MaterialError(f"{path}: expected RGB(A) channels, got {pixels.shape[2]}")
        if pixels.shape[1] != 2 * pixels.shape[0]:
            raise MaterialError(f"{path}: an equirectangular map is twice as wide as tall, got {pixels.shape[1]}x{pixels.shape[0]}")
        return cls(torch.from_numpy(pixels[..., :3].copy()).permute(2, 0, 1))

    @classmethod
    def uniform(cls, radiance: float | tuple[float, float, float] = 1.0, height: int = 8) -> "EnvironmentMap":
        """A constant environment of the given radiance (float or RGB)."""
        value = torch.as_tensor(radiance, dtype=torch.float32).reshape(-1, 1, 1).expand(3, height, 2 * height)
        return cls(value.clone())

    @property
    def shape(self) -> tuple[int, int]:
        return tuple(self.radiance.shape[1:])

    # -- the distribution -----------------------------------------------------------------
    def _row_bounds(self) -> tuple[Tensor, Tensor]:
        """cos θ at the top and bottom of each row, the bottom floored at the horizon: (H,), (H,)."""
        rows = self.radiance.shape[1]
        edges = torch.cos(torch.arange(rows + 1, dtype=torch.float64) * (math.pi / rows))
        return edges[:-1].clamp_min(0.0), edges[1:].clamp_min(0.0)

    def _build_distribution(self) -> None:
        rows, cols = self.shape
        cos_top, cos_bottom = self._row_bounds()
        solid_angle = (cos_top - cos_bottom) * (2 * math.pi / cols)  # (H,), 0 below the horizon
        luminance = torch.einsum("c,chw->hw", torch.tensor(LUMINANCE, dtype=torch.float64), self.radiance.double())
        weights = luminance * solid_angle[:, None]
        if weights.sum() <= 0:  # a black sky: any distribution will do, use solid angle
            weights = solid_angle[:, None].expand(rows, cols).clone()
        weights = weights / weights.sum()
        row_mass = weights.sum(dim=1)
        object.__setattr__(self, "_row_cdf", torch.cumsum(row_mass, 0))
        col_mass = weights / row_mass.clamp_min(1e-300)[:, None]
        object.__setattr__(self, "_col_cdf", torch.cumsum(col_mass, 1))
        texel_pdf = torch.where(solid_angle[:, None] > 0, weights / solid_angle.clamp_min(1e-300)[:, None], 0.0)
        object.__setattr__(self, "_texel_pdf", texel_pdf)

    def _texel(self, directions: Tensor, rotation: float) -> tuple[Tensor, Tensor]:
        rows, cols = self.shape
        theta = torch.arccos(directions[..., 2].clamp(-1.0, 1.0))
        phi = torch.remainder(torch.atan2(directions[..., 1], directions[..., 0]) - rotation, 2 * math.pi)
        row = (theta * (rows / math.pi)).long().clamp(0, rows - 1)
        col = (phi * (cols / (2 * math.pi))).long().clamp(0, cols - 1)
        return row, col

    def lookup(self, directions: Tensor, rotation: float = 0.0) -> Tensor:
        """Radiance arriving from unit world directions (..., 3) → (..., 3)."""
        row, col = self._texel(directions, rotation)
        return self.radiance[:, row, col].movedim(0, -1)

    def pdf(self, directions: Tensor, rotation: float = 0.0) -> Tensor:
        """Solid-angle density (...,) of `sample` at unit world directions (..., 3); 0 below the horizon."""
        row, col = self._texel(directions, rotation)
        density = self._texel_pdf[row, col].float()
        return torch.where(directions[..., 2] > 0, density, 0.0)

    def sample(self, count: int, *, rotation: float = 0.0, generator: torch.Generator | None = None) -> tuple[Tensor, Tensor]:
        """`count` upper-hemisphere directions drawn ∝ luminance: (directions (count, 3), pdf (count,))."""
        rows, cols = self.shape
        u = torch.rand(count, 4, generator=generator, dtype=torch.float64)
        row = torch.searchsorted(self._row_cdf, u[:, 0] * self._row_cdf[-1], right=True).clamp(0, rows - 1)
        row_cdf = self._col_cdf[row]
        col = torch.searchsorted(row_cdf, (u[:, 1] * row_cdf[:, -1])[:, None], right=True)[:, 0].clamp(0, cols - 1)
        cos_top, cos_bottom = self._row_bounds()
        cos_theta = cos_bottom[row] + u[:, 2] * (cos_top[row] - cos_bottom[row])
        phi = (col + u[:, 3]) * (2 * math.pi / cols) + rotation
        directions = _spherical(cos_theta, phi).float()
        return directions, self.pdf(directions, rotation)  # the density `lookup` agrees with at texel edges


def _spherical(cos_theta: Tensor, phi: Tensor) -> Tensor:
    sin_theta = (1 - cos_theta.square()).clamp_min(0.0).sqrt()
    return torch.stack((sin_theta * torch.cos(phi), sin_theta * torch.sin(phi), cos_theta), dim=-1)


def uniform_hemisphere(count: int, *, generator: torch.Generator | None = None) -> tuple[Tensor, Tensor]:
    """`count` directions uniform over the upper hemisphere: ((count, 3), pdf (count,) = 1/2π)."""
    u = torch.rand(count, 2, generator=generator, dtype=torch.float64)
    directions = _spherical(u[:, 0], u[:, 1] * (2 * math.pi)).float()
    return directions, torch.full((count,), 1 / (2 * math.pi))


# -- self-shadowing from the height field ---------------------------------------------------
def surface_height(svbrdf: Tensor) -> Tensor:
    """Height field (..., 1, H, W) integrated from the SVBRDF's normals (plane units, zero mean)."""
    normal = svbrdf[..., 7:10, :, :].detach()
    normal = normal / normal.norm(dim=-3, keepdim=True).clamp_min(1e-12)
    normal = torch.where(normal[..., 2:3, :, :] < 0, -normal, normal)
    return height_from_normals(normal).to(svbrdf.dtype)


def _sample_height(height: Tensor, x: Tensor, y: Tensor) -> Tensor:
    """Bilinear height (B, 1, H, W) at plane points x, y (B, R, W) → (B, R, W); -inf off the material."""
    grid = torch.stack((x, -y), dim=-1)  # grid_sample: x right, y down, ±1 at the outer edges
    values = F.grid_sample(height, grid, mode="bilinear", padding_mode="border", align_corners=False)[:, 0]
    outside = (x.abs() > 1) | (y.abs() > 1)
    return values.masked_fill(outside, float("-inf"))


def shadow_visibility(height: Tensor, directions: Tensor, *, max_steps: int = 64, bias: float = 0.02) -> Tensor:
    """1 where the distant light along each direction reaches the point, 0 where the height
    field blocks it (ray marching at one-pixel steps towards the light).

    height: (B, 1, H, W) plane units; directions: (K, 3) unit vectors with z > 0.
    Returns (B, K, 1, H, W) float. `bias` (in pixels of height) avoids self-shadowing acne.
    """
    batch, _, rows, cols = height.shape
    count = directions.shape[0]
    points = pixel_positions(rows, cols, device=height.device, dtype=height.dtype)
    pixel = 2.0 / max(rows, cols)
    horizontal = directions[:, :2].norm(dim=-1).clamp_min(1e-12)
    slope = directions[:, 2] / horizontal  # height gained per unit of horizontal travel
    relief = float(height.amax() - height.amin())
    reach = torch.clamp(relief / slope.clamp_min(1e-12), max=2 * math.sqrt(2))
    steps = int(torch.clamp(torch.ceil(reach.max() / pixel), min=0, max=max_steps))
    step_length = torch.maximum(reach / max(steps, 1), torch.full_like(reach, pixel))
    blocked = torch.zeros(batch, count, rows, cols, dtype=torch.bool, device=height.device)
    start = height[:, :, None, :, :]  # (B, 1, 1, H, W)
    for step in range(1, steps + 1):
        travel = step_length * step  # (K,)
        live = travel <= reach + 1e-9
        if not live.any():
            break
        dx = (directions[:, 0] / horizontal * travel)[:, None, None]
        dy = (directions[:, 1] / horizontal * travel)[:, None, None]
        x = (points[0] + dx).reshape(1, count * rows, cols).expand(batch, -1, -1)
        y = (points[1] + dy).reshape(1, count * rows, cols).expand(batch, -1, -1)
        terrain = _sample_height(height, x, y).reshape(batch, count, rows, cols)
        ray = start[:, :, 0] + (slope * travel)[None, :, None, None] + bias * pixel
        blocked |= (terrain > ray) & live[None, :, None, None]
    return (~blocked).to(height.dtype)[:, :, None]


def ambient_occlusion_map(height: Tensor, *, num_directions: int = 16, max_steps: int = 32) -> Tensor:
    """Cosine-weighted fraction of the sky each point sees over the height field: (B, 1, H, W).

    Horizon based: per azimuth the highest horizon elevation α found by marching up to
    `max_steps` pixels; a slice then contributes cos²α (its unblocked projected solid angle).
    """
    batch, _, rows, cols = height.shape
    points = pixel_positions(rows, cols, device=height.device, dtype=height.dtype)
    pixel = 2.0 / max(rows, cols)
    azimuths = torch.arange(num_directions, device=height.device, dtype=height.dtype) * (2 * math.pi / num_directions)
    horizon = torch.zeros(batch, num_directions, rows, cols, dtype=height.dtype, device=height.device)
    for step in range(1, max_steps + 1):
        travel = pixel * step
        x = (points[0] + (torch.cos(azimuths) * travel)[:, None, None]).reshape(1, -1, cols).expand(batch, -1, -1)
        y = (points[1] + (torch.sin(azimuths) * travel)[:, None, None]).reshape(1, -1, cols).expand(batch, -1, -1)
        terrain = _sample_height(height, x, y).reshape(batch, num_directions, rows, cols)
        horizon = torch.maximum(horizon, (terrain - height) / travel)  # tan of the elevation
    cos2 = 1 / (1 + horizon.clamp_min(0).square())
    return cos2.mean(dim=1, keepdim=True)


# -- rendering ------------------------------------------------------------------------------
def render_environment(
    svbrdf: Tensor,
    envmap: EnvironmentMap,
    *,
    num_samples: int,
    rotation: float = 0.0,
    camera_distance: float = DEFAULT_CAMERA_DISTANCE,
    shadows: bool = True,
    ambient_occlusion: bool = False,
    sampling: str = "importance",
    exposure: float = 1.0,
    generator: torch.Generator | None = None,
) -> Tensor:
    """Monte Carlo direct lighting of SVBRDFs (..., 10, H, W) by `envmap` → (..., 3, H, W).

    Radiance units: see the module docstring (uniform L on white Lambertian → L). Each sample is
    a distant light: one direction wi shared by every pixel (and every batch item), drawn ∝
    luminance (`sampling="importance"`) or uniformly over the hemisphere (`"uniform"`).
    shadows: height-field self-shadowing (height from the normals, marched towards each wi).
    ambient_occlusion: multiply by `ambient_occlusion_map` of the height field (a cheap
    darkening of creases; on its own, without shadows, it approximates them).
    The result is linear and unclipped, scaled by `exposure`; differentiable in `svbrdf`
    (the shadowing itself is not differentiated).
    """
    _check_svbrdf(svbrdf)
    if num_samples < 1:
        raise ValueError(f"num_samples must be positive, got {num_samples}")
    if sampling == "importance":
        directions, density = envmap.sample(num_samples, rotation=rotation, generator=generator)
    elif sampling == "uniform":
        directions, density = uniform_hemisphere(num_samples, generator=generator)
    else:
        raise ValueError(f"sampling must be 'importance' or 'uniform', got {sampling!r}")
    radiance = envmap.lookup(directions, rotation)  # (K, 3)
    weights = radiance / (math.pi * num_samples * density.clamp_min(1e-30))[:, None]
    weights = torch.where(density[:, None] > 0, weights, 0.0).to(svbrdf.device, svbrdf.dtype)
    directions = directions.to(svbrdf.device, svbrdf.dtype)

    rows, cols = svbrdf.shape[-2:]
    batch = svbrdf.shape[:-3]
    flat = svbrdf.reshape(-1, 10, rows, cols)
    height = surface_height(flat) if shadows or ambient_occlusion else None
    camera = torch.tensor([0.0, 0.0, float(camera_distance)], device=svbrdf.device, dtype=svbrdf.dtype)
    wo = camera[:, None, None] - pixel_positions(rows, cols, device=svbrdf.device, dtype=svbrdf.dtype)
    wo = wo / wo.norm(dim=0, keepdim=True)

    group = max(1, CHUNK_ELEMENTS // (flat.shape[0] * 3 * rows * cols))
    total = None
    for first in range(0, num_samples, group):
        wi = directions[first : first + group]
        contribution = shade(flat[:, None], wi[:, :, None, None], wo) * weights[first : first + group, :, None, None]
        if shadows:
            with torch.no_grad():
                visibility = shadow_visibility(height, wi)
            contribution = contribution * visibility
        partial = contribution.sum(dim=1)
        total = partial if total is None else total + partial
    if ambient_occlusion:
        with torch.no_grad():
            occlusion = ambient_occlusion_map(height)
        total = total * occlusion
    return (total * exposure).reshape(*batch, 3, rows, cols)
