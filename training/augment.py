"""SVBRDF augmentations of the paper's recipe (DESIGN §6), in torch, on (10, H, W) maps.

- `crop`: a rotated, scaled square crop, resampled (area pre-filter when shrinking, bilinear);
  the normals' xy turn with the image so the material is rotated, not just its picture.
  Scaling is a uniform magnification of the surface, which leaves normals unchanged.
- `flip_horizontal`, `flip_vertical`, `rotate90`, `dihedral`: exact pixel permutations with
  the matching normal transforms.
- `diversify_roughness`: blend the roughness with a procedural one made by a randomly
  initialised, never trained per-pixel MLP of (diffuse + specular albedo, height).
- `mix_materials`: a piecewise mixture of 2 or 3 materials chosen per pixel by the argmax of a
  random untrained MLP of each material's (albedo, height); mixed on a 2× bilinear upsampling
  and average-downsampled, so region edges are anti-aliased.

Heights come from integrating the normals (`matview.core.maps.height_from_normals`). Every random
choice is drawn from the torch.Generator passed in, so results are reproducible.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from matview.core.maps import height_from_normals, resize

__all__ = [
    "Augmentations",
    "crop",
    "dihedral",
    "diversify_roughness",
    "flip_horizontal",
    "flip_vertical",
    "mix_materials",
    "random_crop",
    "random_dihedral",
    "rotate90",
    "rotate_normals",
]


def _check(svbrdf: torch.Tensor, name: str = "svbrdf") -> None:
    if not isinstance(svbrdf, torch.Tensor) or svbrdf.dim() != 3 or svbrdf.shape[0] != 10:
        shape = tuple(svbrdf.shape) if isinstance(svbrdf, torch.Tensor) else type(svbrdf).__name__
        raise ValueError(f"{name}: expected a (10, H, W) SVBRDF tensor, got {shape}")


def unit_normals(normals: torch.Tensor, min_z: float = 1e-4) -> torch.Tensor:
    """(..., 3, H, W) → unit normals with z > 0, like `matview.core.maps.normalize_normals` (z < 0
    negated, z floored at min_z) but with a plain sum of squares, which torch runs ~100× faster
    than a vector norm over the channel dimension."""
    flipped = torch.where(normals[..., 2:3, :, :] < 0, -normals, normals)
    vector = torch.cat([flipped[..., 0:2, :, :], flipped[..., 2:3, :, :].clamp_min(min_z)], dim=-3)
    return vector * torch.rsqrt(vector.square().sum(dim=-3, keepdim=True))


def uniform(generator: torch.Generator, low: float = 0.0, high: float = 1.0) -> float:
    return low + (high - low) * torch.rand((), generator=generator).item()


# --- exact transforms ------------------------------------------------------------------------


def flip_horizontal(svbrdf: torch.Tensor) -> torch.Tensor:
    """Mirror left-right (x → −x): (..., 10, H, W), normal x negated."""
    out = svbrdf.flip(-1).clone()
    out[..., 7, :, :] = -out[..., 7, :, :]
    return out


def flip_vertical(svbrdf: torch.Tensor) -> torch.Tensor:
    """Mirror top-bottom (y → −y): (..., 10, H, W), normal y negated."""
    out = svbrdf.flip(-2).clone()
    out[..., 8, :, :] = -out[..., 8, :, :]
    return out


def rotate90(svbrdf: torch.Tensor, k: int = 1) -> torch.Tensor:
    """Rotate the material by k quarter turns counter-clockwise (as seen in the image):
    (..., 10, H, W) → (..., 10, W, H); the normal's (x, y) turns the same way."""
    k = k % 4
    out = torch.rot90(svbrdf, k, dims=(-2, -1)).clone()
    nx, ny = out[..., 7, :, :].clone(), out[..., 8, :, :].clone()
    for _ in range(k):
        nx, ny = -ny, nx
    out[..., 7, :, :], out[..., 8, :, :] = nx, ny
    return out


def dihedral(svbrdf: torch.Tensor, k: int, mirror: bool) -> torch.Tensor:
    """One of the 8 symmetries of the square: optional left-right mirror, then k quarter turns."""
    return rotate90(flip_horizontal(svbrdf) if mirror else svbrdf, k)


def random_dihedral(svbrdf: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    choice = int(torch.randint(0, 8, (), generator=generator))
    return dihedral(svbrdf, choice % 4, choice >= 4)


def rotate_normals(normals: torch.Tensor, angle: float) -> torch.Tensor:
    """(..., 3, H, W) normals with their (x, y) turned counter-clockwise by `angle` radians."""
    c, s = math.cos(angle), math.sin(angle)
    x, y = normals[..., 0:1, :, :], normals[..., 1:2, :, :]
    return torch.cat([c * x - s * y, s * x + c * y, normals[..., 2:3, :, :]], dim=-3)


# --- resampled crops -------------------------------------------------------------------------


def crop(
    svbrdf: torch.Tensor,
    size: int,
    *,
    center: tuple[float, float] = (0.0, 0.0),
    scale: float = 1.0,
    angle: float = 0.0,
    wrap: bool = False,
) -> torch.Tensor:
    """A square crop (10, size, size) of a (10, H, W) material.

    In material coordinates (the source spans [−1, 1]², y up) the crop is centred at `center`,
    its side is `scale` × the source's, and it is turned counter-clockwise by `angle` radians,
    so the material appears turned by −angle in the output. wrap=True samples a tileable
    material periodically (the crop may leave the source square); otherwise the crop must lie
    inside it (points outside clamp to the border). Shrinking pre-filters by area averaging.
    """
    _check(svbrdf)
    if size < 1 or not scale > 0:
        raise ValueError(f"crop size must be >= 1 and scale > 0, got size={size}, scale={scale}")
    source = svbrdf
    _, h, w = source.shape
    shrink = scale * min(h, w) / size
    if shrink >= 1.5:  # area pre-filter so that bilinear sampling does not alias
        h, w = max(1, round(h / shrink)), max(1, round(w / shrink))
        source = resize(source, (h, w))
    coords = (torch.arange(size, dtype=torch.float32) + 0.5) / size * 2 - 1
    y_out, x_out = -coords[:, None].expand(size, size), coords[None, :].expand(size, size)
    c, s = math.cos(angle), math.sin(angle)
    x_src = center[0] + scale * (c * x_out - s * y_out)
    y_src = center[1] + scale * (s * x_out + c * y_out)
    if wrap:
        x_src = torch.remainder(x_src + 1, 2) - 1
        y_src = torch.remainder(y_src + 1, 2) - 1
        source = F.pad(source[None], (1, 1, 1, 1), mode="circular")[0]
        x_grid, y_grid = x_src * w / (w + 2), -y_src * h / (h + 2)
    else:
        x_grid, y_grid = x_src, -y_src
    grid = torch.stack([x_grid, y_grid], -1)[None].to(source.dtype)
    out = F.grid_sample(source[None], grid, mode="bilinear", padding_mode="border", align_corners=False)[0]
    normals = unit_normals(rotate_normals(out[7:10], -angle))
    return torch.cat([out[:7], normals])


def random_crop(
    svbrdf: torch.Tensor,
    size: int,
    generator: torch.Generator,
    *,
    scale: tuple[float, float] = (0.5, 1.0),
    rotate: bool = True,
    wrap: bool = False,
) -> torch.Tensor:
    """`crop` with a random angle (uniform, if `rotate`), side fraction in `scale` and
    position; without wrap the rotated square is kept inside the source."""
    angle = uniform(generator, 0, 2 * math.pi) if rotate else 0.0
    side = uniform(generator, *scale)
    if wrap:
        center = (uniform(generator, -1, 1), uniform(generator, -1, 1))
    else:
        reach = abs(math.cos(angle)) + abs(math.sin(angle))  # half-extent of the turned square / side
        side = min(side, 1.0 / reach)
        room = max(0.0, 1.0 - side * reach)
        center = (uniform(generator, -room, room), uniform(generator, -room, room))
    return crop(svbrdf, size, center=center, scale=side, angle=angle, wrap=wrap)


# --- random untrained networks ---------------------------------------------------------------


def _standardise(features: torch.Tensor) -> torch.Tensor:
    """(C, H, W) → per-channel zero mean, unit std (flat channels become 0)."""
    mean = features.mean((1, 2), keepdim=True)
    std = features.std((1, 2), keepdim=True)
    return torch.where(std > 1e-6, (features - mean) / std.clamp_min(1e-6), torch.zeros_like(features))


def random_mlp(features: torch.Tensor, outputs: int, generator: torch.Generator, hidden: int = 16, layers: int = 2) -> torch.Tensor:
    """A randomly initialised, never trained per-pixel MLP: (C, H, W) → (outputs, H, W).

    Each layer is a N(0, 1) matrix followed by per-channel standardisation and tanh (the
    last layer skips the tanh), so every output is a smooth, non-linear random function of
    the inputs with zero mean and unit spread over the image."""
    x = _standardise(features)
    widths = [hidden] * (layers - 1) + [outputs]
    for index, width in enumerate(widths):
        weights = torch.randn(width, x.shape[0], generator=generator, dtype=x.dtype)
        x = _standardise(torch.einsum("oc,chw->ohw", weights, x))
        if index < len(widths) - 1:
            x = torch.tanh(x)
    return x


def diversify_roughness(
    svbrdf: torch.Tensor,
    generator: torch.Generator,
    *,
    height: torch.Tensor | None = None,
    blend: tuple[float, float] = (0.2, 0.8),
) -> torch.Tensor:
    """Blend the roughness with a procedural roughness from a random MLP of per-pixel
    (diffuse, specular albedo, height) (10, H, W) → (10, H, W). `height` (1, H, W) defaults
    to the integrated normals. The procedural map spans a random sub-range of [0.02, 1]."""
    _check(svbrdf)
    if height is None:
        height = height_from_normals(svbrdf[7:10])
    features = torch.cat([svbrdf[0:6], height.to(svbrdf.dtype)])
    z = random_mlp(features, 1, generator)[0]
    low = uniform(generator, 0.02, 0.6)
    high = uniform(generator, low + 0.1, 1.0)
    procedural = low + (high - low) * torch.sigmoid(z * uniform(generator, 0.5, 3.0))
    weight = uniform(generator, *blend)
    out = svbrdf.clone()
    out[6] = ((1 - weight) * svbrdf[6] + weight * procedural).clamp(0, 1)
    return out


def scale_relief(svbrdf: torch.Tensor, factor: float) -> torch.Tensor:
    """(10, H, W) → the same material with its relief `factor` times as steep: the normals'
    slopes (−n_x/n_z, −n_y/n_z), i.e. the height field's gradient, scaled by `factor`."""
    _check(svbrdf)
    normals = unit_normals(svbrdf[7:10])
    slopes = normals[0:2] / normals[2:3] * factor
    out = svbrdf.clone()
    out[7:10] = unit_normals(torch.cat([slopes, torch.ones_like(normals[2:3])]))
    return out


def mixture_count(generator: torch.Generator) -> int:
    """2 materials with probability 66 %, else 3 (the paper's mixture recipe)."""
    return 2 if uniform(generator) < 0.66 else 3


def mix_materials(
    svbrdfs: torch.Tensor, generator: torch.Generator, *, heights: torch.Tensor | None = None
) -> torch.Tensor:
    """Piecewise mixture of n materials (n, 10, H, W) → (10, H, W).

    Each pixel takes the material whose output of a random untrained MLP of all materials'
    (albedo = diffuse + specular, height) is largest. The choice and the maps are made on a
    2× bilinear upsampling and averaged back down (anti-aliased region edges); normals are
    renormalised. `heights` (n, 1, H, W) default to the integrated normals."""
    if svbrdfs.dim() != 4 or svbrdfs.shape[1] != 10 or svbrdfs.shape[0] < 2:
        raise ValueError(f"mix_materials: expected (n >= 2, 10, H, W) materials, got {tuple(svbrdfs.shape)}")
    n, _, h, w = svbrdfs.shape
    if heights is None:
        heights = height_from_normals(svbrdfs[:, 7:10])
    albedo = svbrdfs[:, 0:3] + svbrdfs[:, 3:6]
    features = torch.cat([albedo, heights.to(svbrdfs.dtype)], 1).reshape(n * 4, h, w)
    up = lambda x: F.interpolate(x[None], size=(2 * h, 2 * w), mode="bilinear", align_corners=False)[0]
    choice = random_mlp(up(features), n, generator).argmax(0)  # (2H, 2W)
    maps = F.interpolate(svbrdfs, size=(2 * h, 2 * w), mode="bilinear", align_corners=False)
    mask = F.one_hot(choice, n).permute(2, 0, 1).to(maps.dtype)  # (n, 2H, 2W)
    mixed = (maps * mask[:, None]).sum(0)
    mixed = F.avg_pool2d(mixed[None], 2)[0]
    return torch.cat([mixed[:7].clamp(0, 1), unit_normals(mixed[7:10])])


# --- the composed recipe ---------------------------------------------------------------------


@dataclass(frozen=True)
class Augmentations:
    """Which augmentations a training sample gets, and how often.

    crop_scale: side of the random crop as a fraction of the source; rotate: random angle;
    dihedral: a random flip/quarter turn on top; roughness_p: chance of roughness
    diversification; mixture_p: chance that a sample is a 2/3-material mixture; relief_p:
    chance that the relief is scaled (`scale_relief`) by a log-uniform factor in relief_range
    (0: never, and no random number is drawn, so streams without it are unchanged)."""

    crop_scale: tuple[float, float] = (0.5, 1.0)
    rotate: bool = True
    dihedral: bool = True
    roughness_p: float = 0.3
    mixture_p: float = 0.25
    relief_p: float = 0.0
    relief_range: tuple[float, float] = (1.0, 1.0)

    def __post_init__(self):
        low, high = self.crop_scale
        if not 0 < low <= high:
            raise ValueError(f"crop_scale must satisfy 0 < low <= high, got {self.crop_scale}")
        for name in ("roughness_p", "mixture_p", "relief_p"):
            if not 0 <= getattr(self, name) <= 1:
                raise ValueError(f"{name} must be a probability in [0, 1], got {getattr(self, name)}")
        low, high = self.relief_range
        if not 0 < low <= high:
            raise ValueError(f"relief_range must satisfy 0 < low <= high, got {self.relief_range}")

    def view(self, svbrdf: torch.Tensor, size: int, generator: torch.Generator, *, wrap: bool = False) -> torch.Tensor:
        """Random crop (+ dihedral symmetry) of one material to (10, size, size)."""
        out = random_crop(svbrdf, size, generator, scale=self.crop_scale, rotate=self.rotate, wrap=wrap)
        return random_dihedral(out, generator) if self.dihedral else out

    def finish(self, svbrdf: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        """Roughness diversification with probability roughness_p, then the relief scaled with
        probability relief_p."""
        if uniform(generator) < self.roughness_p:
            svbrdf = diversify_roughness(svbrdf, generator)
        if self.relief_p > 0 and uniform(generator) < self.relief_p:
            low, high = self.relief_range
            svbrdf = scale_relief(svbrdf, math.exp(uniform(generator, math.log(low), math.log(high))))
        return svbrdf
