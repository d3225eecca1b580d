"""Seamless tileable captures: a periodic condition, and the seam metric that checks them.

A network with circular padding (`matview.diffusion.network.circular_padding`) maps a periodic
input to a periodic output, but a photo is not periodic: its left and right edges differ, and
a model that follows the photo would copy that seam into the maps. `periodic_blend` makes the
photo periodic by cross-fading each border band with its mirror image, so that opposite edges
meet at their average; the interior stays the photo. The condition's halfway map is blended the same way; `seam_ratios` measures what is left.
"""

from __future__ import annotations

import torch
from torch import Tensor

from matview.core.maps import DIFFUSE, NORMALS, ROUGHNESS, SPECULAR

MAPS = {"diffuse": DIFFUSE, "specular": SPECULAR, "roughness": ROUGHNESS, "normals": NORMALS}
#: fraction of the side each border band of `periodic_blend` covers by default
DEFAULT_BAND = 1 / 8
#: a seam ratio below this counts as seamless (neighbours across the wrap differ no more than inside)
SEAMLESS_RATIO = 1.5


def _edge_weights(length: int, band: int, dtype: torch.dtype, device: torch.device) -> Tensor:
    """(length,) mirror weights: 1/2 at both ends, falling linearly to 0 over `band` pixels."""
    position = torch.arange(length, dtype=dtype, device=device)
    distance = torch.minimum(position, length - 1 - position)
    return 0.5 * torch.clamp(1 - distance / band, min=0)


def periodic_blend(image: Tensor, band: int | None = None) -> Tensor:
    """(..., H, W) -> the same image made periodic: within `band` pixels of each edge (default
    H/8, W/8) it fades into its mirror image, so that row 0 equals row H-1 and column 0
    equals column W-1 (their average), and the interior outside the bands is unchanged."""
    height, width = image.shape[-2:]
    out = image
    for dim, length in ((-1, width), (-2, height)):
        size = band if band is not None else max(1, round(length * DEFAULT_BAND))
        if not 0 < size <= length // 2:
            raise ValueError(f"band must be in 1..{length // 2} pixels for a side of {length}, got {size}")
        weights = _edge_weights(length, size, image.dtype, image.device)
        weights = weights.view(-1, 1) if dim == -2 else weights
        out = (1 - weights) * out + weights * out.flip(dim)
    return out


def photo_share(height: int, width: int, band: int | None = None) -> Tensor:
    """(H, W): how much of each pixel of `periodic_blend`'s output is the photo's own pixel
    rather than its mirror image's: 1 outside the border bands, 0 on the edges (an average of
    two places of the photo, which no material renders to)."""
    shares = []
    for length in (height, width):
        size = band if band is not None else max(1, round(length * DEFAULT_BAND))
        shares.append(1 - 2 * _edge_weights(length, size, torch.float32, torch.device("cpu")))
    return shares[0].view(-1, 1) * shares[1].view(1, -1)


def tileable_condition(condition: Tensor, band: int | None = None) -> Tensor:
    """A model-space condition (k, H, W) made periodic by `periodic_blend`, every channel: the
    photos and the colocated halfway map alike (with the halfway map left as the true geometry
    the specular and normal maps kept a seam; benchmarks/README.md, "Production captures")."""
    return periodic_blend(condition, band)


def _mean_square_steps(maps: Tensor, dim: int) -> tuple[Tensor, Tensor]:
    """Mean squared difference of neighbours along `dim`: (across the wrap, inside)."""
    inside = maps.diff(dim=dim).square().mean()
    first, last = maps.select(dim, 0), maps.select(dim, maps.shape[dim] - 1)
    return (first - last).square().mean(), inside


def seam_ratios(maps: Tensor) -> dict[str, float]:
    """Seam metric of SVBRDF maps (..., 10, H, W), per map: the mean squared step between
    neighbours across the wrap boundary (last column to first, last row to first) over the
    mean squared step between neighbours inside. About 1 (or less) for maps that tile, above
    SEAMLESS_RATIO for a visible seam."""
    out = {}
    for name, channels in MAPS.items():
        part = maps[..., channels, :, :].double()
        wrap_x, inside_x = _mean_square_steps(part, -1)
        wrap_y, inside_y = _mean_square_steps(part, -2)
        inside = (inside_x + inside_y) / 2
        out[name] = float((wrap_x + wrap_y) / 2 / inside.clamp_min(1e-12))
    return out
