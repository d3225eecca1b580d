"""Synthetic SVBRDFs whose albedo comes from real photographs: natural image statistics for the prior.

`PhotoAlbedoMaterials(images, size, seed)` turns flash photographs of flat materials into
albedo maps — the flash falloff divided out (the photo over a heavily blurred copy of its own
luminance) and the highlight masked and filled from its surroundings (normalised convolution) —
and takes basecolor maps of metal-rough sets as they are. Item i is a
(10, size, size) SVBRDF: albedo number i mod N, recoloured (hue rotation, saturation, brightness)
under procedural specular, roughness and normals that follow the albedo's own detail (its
high-passed luminance drives the height, the roughness and the specular level, each with a
random sign and strength), so that the maps are correlated as in real materials. A few are
metals (the albedo becomes the specular colour). Item i depends only on (seed, i).

These are not measurements; they teach the network what real albedo texture looks like, which
procedural noise does not. `wrap` is False: photographs do not tile.
"""

from __future__ import annotations

import glob
import math
import os
from collections.abc import Sequence
from pathlib import Path

import torch
from torch.nn import functional as F

from matview.core.io import load_photo
from matview.core.maps import normals_from_height
from training.augment import uniform
from training.procedural import material_seed

__all__ = ["PhotoAlbedoMaterials", "albedo_from_flash_photo", "find_images"]

_PHOTO_EXTENSIONS = (".jpg", ".jpeg", ".png")
_VARIANTS_PER_ALBEDO = 1 << 20
_LUMA = torch.tensor([0.2126, 0.7152, 0.0722])


def _luminance(rgb: torch.Tensor) -> torch.Tensor:
    """(..., 3, H, W) -> (..., 1, H, W)."""
    return (rgb * _LUMA.to(rgb)[:, None, None]).sum(-3, keepdim=True)


def _blur(image: torch.Tensor, sigma: float) -> torch.Tensor:
    """Separable Gaussian blur of (C, H, W) with reflected borders."""
    radius = max(1, int(3 * sigma))
    taps = torch.arange(-radius, radius + 1, dtype=image.dtype)
    kernel = torch.exp(-0.5 * (taps / sigma) ** 2)
    kernel = kernel / kernel.sum()
    channels = image.shape[0]
    x = image[None]
    pad = min(radius, image.shape[-1] - 1, image.shape[-2] - 1)
    x = F.pad(x, (pad, pad, pad, pad), mode="reflect")
    if pad < radius:
        x = F.pad(x, (radius - pad,) * 4, mode="replicate")
    x = F.conv2d(x, kernel.view(1, 1, 1, -1).expand(channels, 1, 1, -1), groups=channels)
    x = F.conv2d(x, kernel.view(1, 1, -1, 1).expand(channels, 1, -1, 1), groups=channels)
    return x[0]


def albedo_from_flash_photo(photo: torch.Tensor, *, highlight_ratio: float = 1.3) -> torch.Tensor:
    """Linear flash photo (3, S, S) -> albedo-like map (3, S, S) in [0, 1].

    Divides by the photo's luminance blurred at S/6 (the flash falloff and any broad lighting
    gradient), masks blobs brighter than `highlight_ratio` times that (the highlight, found on a copy
    blurred at S/64 so that bright texture is not taken for it, then dilated)
    and fills them from the unmasked
    neighbourhood; the result is scaled to a mean luminance of
    0.25 (the brightness is re-drawn when sampling)."""
    size = photo.shape[-1]
    luminance = _luminance(photo).clamp_min(1e-4)
    shading = _blur(luminance, size / 6).clamp_min(1e-4)
    flat = photo / shading
    # a highlight is a bright blob, not bright texture: detect it on a slightly blurred ratio
    ratio = _blur(luminance, max(1.0, size / 64)) / shading
    mask = (ratio > highlight_ratio).float()
    dilation = 2 * max(2, size // 24) + 1
    mask = F.max_pool2d(mask[None], dilation, stride=1, padding=dilation // 2)[0]
    keep = 1.0 - mask
    filled = flat.mean((-2, -1), keepdim=True).expand_as(flat)
    for sigma in (size / 4, size / 16):  # coarse to fine: wide holes take the wider average
        weight = _blur(keep, sigma)
        estimate = _blur(flat * keep, sigma) / weight.clamp_min(1e-6)
        filled = torch.where(weight > 0.05, estimate, filled)
    albedo = flat * keep + filled * mask
    albedo = albedo / _luminance(albedo).mean().clamp_min(1e-4) * 0.25
    return albedo.clamp(0.0, 1.0)


def find_images(patterns: Sequence[str | os.PathLike]) -> list[Path]:
    """Sorted image files matching glob `patterns` (a folder stands for every image in it)."""
    found: set[Path] = set()
    for pattern in map(str, patterns):
        if Path(pattern).is_dir():
            pattern = str(Path(pattern) / "**" / "*")
        found.update(Path(p) for p in glob.glob(pattern, recursive=True) if Path(p).suffix.lower() in _PHOTO_EXTENSIONS)
    return sorted(found)


class PhotoAlbedoMaterials:
    """Synthetic SVBRDFs (10, size, size) on albedos from photographs (see the module notes).

    images: glob patterns or folders of images; files named `basecolor.*` (metal-rough sets) are
        taken as albedo as they are, every other image as a flash photograph
        (`albedo_from_flash_photo`).
    size: working resolution of the cached albedos (crops are taken from them later).
    """

    wrap = False

    def __init__(self, images: Sequence[str | os.PathLike], size: int = 256, seed: int = 0, *,
                 metal_chance: float = 0.1):
        if not isinstance(size, int) or size < 16:
            raise ValueError(f"PhotoAlbedoMaterials: size must be an int >= 16, got {size!r}")
        paths = find_images(images)
        if not paths:
            raise ValueError(f"PhotoAlbedoMaterials: no .jpg/.jpeg/.png images match {list(map(str, images))}")
        albedos = []
        for path in paths:
            image = load_photo(path, size)
            albedos.append(image.clamp(0.0, 1.0) if path.stem.lower() == "basecolor" else albedo_from_flash_photo(image))
        self.size, self.seed, self.metal_chance = size, int(seed), float(metal_chance)
        self.names = [str(p) for p in paths]
        self._albedos = torch.stack(albedos).to(torch.float16)

    def __len__(self) -> int:
        return len(self.names) * _VARIANTS_PER_ALBEDO

    def __getitem__(self, index: int) -> torch.Tensor:
        if not 0 <= index < len(self):
            raise IndexError(f"PhotoAlbedoMaterials index {index} out of range [0, {len(self)})")
        generator = torch.Generator().manual_seed(material_seed(self.seed, index))
        albedo = _recolour(self._albedos[index % len(self.names)].float(), generator)
        return _svbrdf_on(albedo, generator, self.metal_chance)

    def __repr__(self) -> str:
        return f"PhotoAlbedoMaterials({len(self.names)} albedos, size={self.size})"


def _loguniform(generator: torch.Generator, low: float, high: float) -> float:
    return math.exp(uniform(generator, math.log(low), math.log(high)))


def _recolour(albedo: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    """Hue rotation about the grey axis, saturation and brightness changes; (3, H, W) in [0, 1]."""
    grey = _luminance(albedo)
    chroma = albedo - grey
    angle = uniform(generator, -math.pi, math.pi) if torch.rand((), generator=generator) < 0.5 else 0.0
    axis = torch.ones(3) / math.sqrt(3.0)
    cross = torch.tensor([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    rotation = torch.eye(3) * math.cos(angle) + math.sin(angle) * cross + (1 - math.cos(angle)) * torch.outer(axis, axis)
    chroma = torch.einsum("ij,jhw->ihw", rotation, chroma) * _loguniform(generator, 0.4, 1.6)
    brightness = _loguniform(generator, 0.05, 0.7) / grey.mean().clamp_min(1e-4)
    return ((grey + chroma) * brightness).clamp(0.0, 1.0)


def _detail(albedo: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    """The albedo's high-passed luminance at a random scale, unit standard deviation (1, H, W)."""
    luminance = _luminance(albedo).clamp_min(1e-4).log()
    scale = _loguniform(generator, 1.0, albedo.shape[-1] / 16)
    detail = _blur(luminance, 0.7) - _blur(luminance, 3 * scale)
    return detail / detail.std().clamp_min(1e-4)


def _svbrdf_on(albedo: torch.Tensor, generator: torch.Generator, metal_chance: float) -> torch.Tensor:
    """(3, H, W) albedo -> (10, H, W) SVBRDF with albedo-correlated specular, roughness, normals."""
    size = albedo.shape[-1]
    detail = _detail(albedo, generator)
    sign = lambda: 1.0 if torch.rand((), generator=generator) < 0.5 else -1.0  # noqa: E731
    roughness = uniform(generator, 0.12, 0.9) + sign() * uniform(generator, 0.0, 0.12) * detail
    if torch.rand((), generator=generator) < metal_chance:
        specular = albedo * uniform(generator, 0.6, 1.0)
        diffuse = albedo * uniform(generator, 0.0, 0.08)
    else:
        level = _loguniform(generator, 0.02, 0.3)
        specular = (level * torch.exp(sign() * uniform(generator, 0.0, 0.3) * detail)).expand(3, -1, -1)
        diffuse = albedo
    height = sign() * _loguniform(generator, 0.002, 0.03) * _blur(detail, uniform(generator, 0.5, 2.0))
    normals = normals_from_height(height)
    return torch.cat([diffuse, specular.clamp(0.0, 1.0), roughness.clamp(0.05, 1.0), normals]).float()

