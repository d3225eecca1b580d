"""Stateless, batched, differentiable GGX point-light renderer (DESIGN §3).

The material is the plane z = 0 spanning [-1, 1]²; pixel (i, j) of an H×W map sits at
x = 2(j + 0.5)/W - 1, y = 1 - 2(i + 0.5)/H. Every function takes and returns torch tensors
on the SVBRDF's device and dtype; leading ("batch") dimensions broadcast like numpy, so an
SVBRDF of shape (N, 1, 10, H, W) lit by lights of shape (M, 3) renders to (N, M, 3, H, W).

Default shading is the MatFusion reference formulation (the official checkpoints were
trained on it): a unit light without distance falloff, per pixel

    radiance = D·G·F/4·(n·wi)·π + diffuse·(n·wi),   image = clip(radiance·exposure, 0, 1)

which equals π·f·(n·wi) for the BRDF f = diffuse/π + D·F·G'/(4(n·wi)(n·wo)), i.e. a light
whose irradiance at normal incidence is π. `falloff=True` divides by the squared distance and
scales by `light_power`, so a white Lambertian plane facing a light of power P at distance 1
has radiance P.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor

from matview.core.geometry import DEFAULT_CAMERA_DISTANCE, DOME_RADIUS
from matview.core.maps import unit_vectors

EPS = 1e-8
DOME_SOBOL_SEED = 51234
# Elements per intermediate (..., 3, rows, W) tensor before rendering is split into row bands.
BAND_ELEMENTS = 1 << 17


def pixel_positions(
    height: int, width: int, *, device: torch.device | str | None = None, dtype: torch.dtype = torch.float32
) -> Tensor:
    """Surface points of an H×W map on the z = 0 plane: (3, H, W), rows top (y = +1) to bottom."""
    if height < 1 or width < 1:
        raise ValueError(f"map size must be positive, got {height}x{width}")
    x = (2 * (torch.arange(width, device=device, dtype=dtype) + 0.5) / width - 1).expand(height, width)
    y = (1 - 2 * (torch.arange(height, device=device, dtype=dtype) + 0.5) / height)[:, None].expand(height, width)
    return torch.stack((x, y, torch.zeros_like(x)))




def _dot(a: Tensor, b: Tensor) -> Tensor:
    return (a * b).sum(dim=-3, keepdim=True).clamp_min(EPS)


def _check_svbrdf(svbrdf: Tensor) -> None:
    if not isinstance(svbrdf, Tensor):
        raise ValueError(f"svbrdf must be a torch tensor of shape (..., 10, H, W), got {type(svbrdf).__name__}")
    if svbrdf.dim() < 3 or svbrdf.shape[-3] != 10:
        raise ValueError(f"svbrdf must have shape (..., 10, H, W), got {tuple(svbrdf.shape)}")
    if not svbrdf.is_floating_point():
        raise ValueError(f"svbrdf must be a floating-point tensor, got {svbrdf.dtype}")


def _as_points(value: Tensor | np.ndarray | tuple | list, name: str, like: Tensor) -> Tensor:
    points = torch.as_tensor(value, dtype=like.dtype, device=like.device)
    if points.dim() < 1 or points.shape[-1] != 3:
        raise ValueError(f"{name} must have shape (..., 3), got {tuple(points.shape)}")
    return points


def _as_batch_scalar(value: float | Tensor, like: Tensor) -> Tensor | float:
    """A float stays a float; a tensor of shape (...) becomes (..., 1, 1, 1) for (..., 3, H, W)."""
    if isinstance(value, Tensor):
        return value.to(dtype=like.dtype, device=like.device)[..., None, None, None]
    return float(value)


def shade(svbrdf: Tensor, wi: Tensor, wo: Tensor) -> Tensor:
    """π·f·(n·wi) of DESIGN §3 for given unit directions; no exposure, no clipping.

    svbrdf: (..., 10, H, W); wi (towards the light) and wo (towards the camera): unit vectors
    (..., 3, H, W), (..., 3, 1, 1) or anything broadcasting to them. Returns (..., 3, H, W) with
    the broadcast leading shape. Normals are normalized and flipped to n_z ≥ 0, albedos clamped
    to [0, 1], roughness to [0.01, 1], all dot products floored at 1e-8.
    """
    diffuse = svbrdf[..., 0:3, :, :].clamp(0.0, 1.0)
    specular = svbrdf[..., 3:6, :, :].clamp(0.0, 1.0)
    roughness = svbrdf[..., 6:7, :, :].clamp(0.01, 1.0)
    normal = unit_vectors(svbrdf[..., 7:10, :, :])
    normal = torch.where(normal[..., 2:3, :, :] < 0, -normal, normal)

    halfway = unit_vectors(wi + wo)
    n_dot_h = _dot(normal, halfway)
    n_dot_wi = _dot(normal, wi)
    n_dot_wo = _dot(normal, wo)
    wo_dot_h = _dot(wo, halfway)

    alpha = roughness.square()
    alpha2 = alpha.square()
    distribution = alpha2 / (math.pi * (n_dot_h.square() * (alpha2 - 1) + 1).clamp_min(EPS).square())
    fresnel = specular + (1 - specular) * torch.exp2((-5.55473 * wo_dot_h - 6.98316) * wo_dot_h)
    k = (alpha / 2).clamp_min(EPS)
    geometry = 1 / ((n_dot_wi * (1 - k) + k) * (n_dot_wo * (1 - k) + k))
    return (distribution * geometry * math.pi / 4) * fresnel * n_dot_wi + diffuse * n_dot_wi


def _render_band(
    svbrdf: Tensor, positions: Tensor, light_pos: Tensor, camera_pos: Tensor, falloff: bool, light_power
) -> Tensor:
    to_light = light_pos[..., :, None, None] - positions
    wi = unit_vectors(to_light)
    wo = unit_vectors(camera_pos[..., :, None, None] - positions)
    radiance = shade(svbrdf, wi, wo)
    if falloff:
        radiance = radiance * light_power / to_light.square().sum(dim=-3, keepdim=True).clamp_min(EPS)
    return radiance


def render(
    svbrdf: Tensor,
    light_pos: Tensor | np.ndarray | tuple | list,
    camera_pos: Tensor | np.ndarray | tuple | list,
    *,
    exposure: float | Tensor = 1.0,
    clip: bool = True,
    falloff: bool = False,
    light_power: float | Tensor = 1.0,
    positions: Tensor | None = None,
) -> Tensor:
    """Render SVBRDFs under point lights with a pinhole camera at `camera_pos` (DESIGN §3).

    svbrdf: (..., 10, H, W) float tensor (channel layout of DESIGN §2; normals need not be unit).
    light_pos: (..., 3) world positions; camera_pos: (..., 3) or (3,). All leading shapes
    broadcast: (N, 1, 10, H, W) with lights (M, 3) gives (N, M, 3, H, W).
    exposure, light_power: float or tensor broadcasting to the leading shape (...).
    clip: clamp to [0, 1] after exposure (the reference "tonemap"); the result stays linear.
    falloff: physically based mode, radiance·light_power/distance² (see the module docstring).
    positions: (3, H, W) surface points of the pixels (default `pixel_positions`: the flat
        material spanning [−1, 1]²; a tileable capture's photo guidance passes mirrored ones).
    Returns (..., 3, H, W) linear RGB, same dtype and device as `svbrdf`; differentiable in
    every input. Large batches are rendered in row bands so intermediates stay bounded.
    """
    _check_svbrdf(svbrdf)
    light_pos = _as_points(light_pos, "light_pos", svbrdf)
    camera_pos = _as_points(camera_pos, "camera_pos", svbrdf)
    height, width = svbrdf.shape[-2:]
    try:
        batch = torch.broadcast_shapes(svbrdf.shape[:-3], light_pos.shape[:-1], camera_pos.shape[:-1])
    except RuntimeError as error:
        raise ValueError(
            f"cannot broadcast svbrdf {tuple(svbrdf.shape)}, light_pos {tuple(light_pos.shape)} and "
            f"camera_pos {tuple(camera_pos.shape)} leading dimensions: {error}"
        ) from None
    exposure = _as_batch_scalar(exposure, svbrdf)
    light_power = _as_batch_scalar(light_power, svbrdf)
    if positions is None:
        positions = pixel_positions(height, width, device=svbrdf.device, dtype=svbrdf.dtype)
    elif positions.shape != (3, height, width):
        raise ValueError(f"positions must have shape (3, {height}, {width}), got {tuple(positions.shape)}")
    else:
        positions = positions.to(dtype=svbrdf.dtype, device=svbrdf.device)

    rows_per_band = max(1, BAND_ELEMENTS // max(1, math.prod(batch) * 3 * width))
    tracked = torch.is_grad_enabled() and any(
        isinstance(t, Tensor) and t.requires_grad for t in (svbrdf, light_pos, camera_pos, exposure, light_power)
    )
    bands, image = [], None
    for top in range(0, height, rows_per_band):
        rows = slice(top, min(height, top + rows_per_band))
        band = _render_band(svbrdf[..., rows, :], positions[:, rows], light_pos, camera_pos, falloff, light_power)
        band = band * exposure
        band = band.clamp(0.0, 1.0) if clip else band
        if tracked or rows_per_band >= height:
            bands.append(band)
        else:  # no autograd: write bands into one output instead of concatenating copies
            if image is None:
                image = band.new_empty(*band.shape[:-2], height, width)
            image[..., rows, :] = band
    if image is not None:
        return image
    return bands[0] if len(bands) == 1 else torch.cat(bands, dim=-2)


def colocated(distance: float | Tensor = DEFAULT_CAMERA_DISTANCE) -> Tensor:
    """Position (0, 0, d) of a camera with a colocated flash: (3,) for a float, (..., 3) for (...)."""
    if not isinstance(distance, Tensor):
        distance = torch.tensor(float(distance))
    return torch.stack((torch.zeros_like(distance), torch.zeros_like(distance), distance), dim=-1)


def render_colocated(svbrdf: Tensor, distance: float | Tensor = DEFAULT_CAMERA_DISTANCE, **options) -> Tensor:
    """Flash photo: light and camera both at (0, 0, d). (..., 10, H, W) → (..., 3, H, W).

    `distance`: float or tensor (...) broadcasting to the leading shape; `options` go to `render`.
    """
    _check_svbrdf(svbrdf)
    position = colocated(distance).to(dtype=svbrdf.dtype, device=svbrdf.device)
    return render(svbrdf, position, position, **options)


def halfway_map(
    height: int,
    width: int,
    distance: float | Tensor = DEFAULT_CAMERA_DISTANCE,
    *,
    device: torch.device | str | None = None,
    dtype: torch.dtype = torch.float32,
) -> Tensor:
    """Unit halfway vectors normalize(wi + wo) of the colocated setup: (3, H, W), or (..., 3, H, W)
    for a distance tensor (...). This is the colocated model's second condition, as is."""
    position = colocated(distance).to(dtype=dtype, device=device)
    points = pixel_positions(height, width, device=device, dtype=dtype)
    to_camera = unit_vectors(position[..., :, None, None] - points)
    return unit_vectors(2 * to_camera)






def dome_angles(n: int = 128) -> np.ndarray:
    """The evaluation dome's (φ fraction u, cos θ v) pairs, (n, 2) float64, from scrambled Sobol
    points (scipy `qmc.Sobol(d=2, scramble=True, seed=51234)`); n = 128 is the paper's dome."""
    from scipy.stats import qmc

    if n < 1:
        raise ValueError(f"number of dome lights must be positive, got {n}")
    sobol = qmc.Sobol(d=2, scramble=True, seed=DOME_SOBOL_SEED)
    return sobol.random_base2(max(0, math.ceil(math.log2(n))))[:n]


def dome_lights(
    n: int = 128, radius: float = DOME_RADIUS, *, device: torch.device | str | None = None, dtype: torch.dtype = torch.float32
) -> Tensor:
    """Evaluation dome light positions (n, 3): radius·(sinθ cos 2πu, sinθ sin 2πu, cosθ), cosθ = v.

    Computed in `dtype` from angles rounded to it, as the reference does in float32.
    """
    angles = torch.as_tensor(dome_angles(n), dtype=dtype, device=device)
    phi = angles[:, 0] * (2 * math.pi)
    theta = torch.arccos(angles[:, 1])
    directions = torch.stack((torch.sin(theta) * torch.cos(phi), torch.sin(theta) * torch.sin(phi), torch.cos(theta)), dim=-1)
    return directions * radius


def render_dome(
    svbrdf: Tensor,
    *,
    num_lights: int = 128,
    radius: float = DOME_RADIUS,
    camera_distance: float = DOME_RADIUS,
    **options,
) -> Tensor:
    """The material under each evaluation dome light: (..., 10, H, W) → (..., n, 3, H, W)."""
    _check_svbrdf(svbrdf)
    lights = dome_lights(num_lights, radius, device=svbrdf.device, dtype=svbrdf.dtype)
    camera = colocated(camera_distance).to(dtype=svbrdf.dtype, device=svbrdf.device)
    return render(svbrdf.unsqueeze(-4), lights, camera, **options)
