"""The capture geometry and display constants every layer shares (DESIGN §3, §6).

The material is the plane z = 0 spanning [−1, 1]²; the camera looks down −z from (0, 0, d),
and a camera at distance d frames the material exactly with a full field of view
2·atan(1/d). Photos and renders are linear; they are shown through `to_display`
(clip, then gamma 2.2) and normalised for exposure by `white_point`. Importing this module
loads nothing heavy (the explorer's state reads it before torch is loaded).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # the functions use tensor methods only, so the module imports without torch
    from torch import Tensor

#: camera (and colocated flash) distance for real photos: ≈ 45° field of view, the reference's guess
DEFAULT_CAMERA_DISTANCE = 2.414
#: radius of the evaluation dome's lights, and its camera distance
DOME_RADIUS = 2.41
#: gamma of the display transfer (and of 8-bit albedo maps and photos)
DISPLAY_GAMMA = 2.2


def fov_to_distance(fov_degrees: float) -> float:
    """Camera distance d of a camera whose full field of view spans the material: fov = 2·atan(1/d)."""
    if not 0 < fov_degrees < 180:
        raise ValueError(f"field of view must be in (0, 180) degrees, got {fov_degrees}")
    return 1.0 / math.tan(math.radians(fov_degrees) / 2)


def distance_to_fov(distance: float) -> float:
    """Full field of view in degrees of a camera at distance d: 2·atan(1/d)."""
    if not distance > 0:
        raise ValueError(f"camera distance must be positive, got {distance}")
    return math.degrees(2 * math.atan(1.0 / distance))


def light_position(azimuth: float, elevation: float, distance: float = 1.0, *,
                   degrees: bool = True) -> tuple[float, float, float]:
    """(x, y, z) of a point at `distance` from the material's centre: azimuth from +x towards
    +y, elevation above the material plane z = 0 (degrees, or radians with degrees=False).
    The one place angles become a light (or camera) position: the explorer's light, the plots'
    relight, the 3D preview's orbit camera and training's procedural sun (a direction: distance 1)."""
    az, el = (math.radians(azimuth), math.radians(elevation)) if degrees else (azimuth, elevation)
    return (distance * math.cos(el) * math.cos(az), distance * math.cos(el) * math.sin(az), distance * math.sin(el))


def to_display(linear, gamma: float | None = DISPLAY_GAMMA, *, exposure=1.0):
    """Linear RGB → display values in [0, 1]: clip(linear·exposure)^(1/gamma), the one display
    transfer. A tensor (..., 3, H, W) gives a tensor, a numpy array (any layout) an array.

    gamma=None keeps the clipped values linear.
    """
    image = (linear * exposure).clip(0.0, 1.0)
    return image if gamma is None else image ** (1.0 / gamma)


def white_point(images: Tensor) -> Tensor:
    """The reference's exposure white point of linear images (..., 3, H, W): the 95th percentile
    of all of an image's channel values × 1.2, shape (...). Dividing by it normalises the
    exposure; training renders and capture's photos (`Variant.normalizes_exposure`) both use it."""
    flat = images.flatten(-3).float()
    index = (flat.shape[-1] - 1) * 95 // 100
    return flat.kthvalue(index + 1, dim=-1).values * 1.2


def auto_exposure(linear: Tensor, *, percentile: float = 95.0, headroom: float = 1.2) -> Tensor:
    """Exposure that puts the white point at `percentile` × `headroom` of each image's luminance.
    (..., 3, H, W) → (...). `matview eval` exposes its rendered natural inputs with it; it is
    not `white_point` (luminance, interpolated quantile), and is kept so eval scores stay comparable."""
    luminance = linear[..., 0, :, :] * 0.2126 + linear[..., 1, :, :] * 0.7152 + linear[..., 2, :, :] * 0.0722
    white = luminance.flatten(-2).float().quantile(percentile / 100.0, dim=-1).to(linear.dtype) * headroom
    return 1.0 / white.clamp_min(1e-8)
