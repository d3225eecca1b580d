"""The tests' synthetic SVBRDFs, in one place (each test keeps the kind it was written for)."""

from __future__ import annotations

import torch

from matview.core.maps import SVBRDF, normalize_normals, normals_from_height


def smooth_material(seed: int, size: int = 32) -> torch.Tensor:
    """(10, size, size) smooth random SVBRDF: bicubic upsampling of 4×4 random maps, specular
    below 0.3, roughness in [0.2, 0.9], unit normals tilted up to about 17°."""
    generator = torch.Generator().manual_seed(seed)
    coarse = torch.rand(1, 10, 4, 4, generator=generator)
    maps = torch.nn.functional.interpolate(coarse, size=(size, size), mode="bicubic", align_corners=False)[0].clamp(0, 1)
    maps[3:6] = maps[3:6] * 0.3
    maps[6] = maps[6] * 0.7 + 0.2
    normal = maps[7:10] * 0.6 - 0.3
    normal[2] = 1.0
    maps[7:10] = normal / normal.norm(dim=0, keepdim=True)
    return maps


def smooth_svbrdf(size=32, seed=0):
    """A valid SVBRDF (10, S, S) with smooth spatial variation."""
    g = torch.Generator().manual_seed(seed)
    y, x = torch.meshgrid(torch.linspace(-1, 1, size), torch.linspace(-1, 1, size), indexing="ij")
    wave = lambda: torch.sin(3 * x * torch.rand(1, generator=g) + 2 * y * torch.rand(1, generator=g) + 6 * torch.rand(1, generator=g))
    diffuse = torch.stack([0.35 + 0.25 * wave() for _ in range(3)])
    specular = torch.stack([0.08 + 0.04 * wave()] * 3)
    roughness = (0.45 + 0.3 * wave())[None]
    normals = torch.stack([0.2 * wave(), 0.2 * wave(), torch.ones(size, size)])
    normals = normals / normals.norm(dim=0, keepdim=True)
    return torch.cat([diffuse, specular, roughness, normals])


def random_svbrdfs(count: int, size: int, seed: int) -> torch.Tensor:
    generator = torch.Generator().manual_seed(seed)
    maps = torch.rand(count, 7, size, size, generator=generator)
    maps[:, 6] = maps[:, 6] * 0.95 + 0.05
    normal = torch.randn(count, 3, size, size, generator=generator) * 0.4
    normal[:, 2] = normal[:, 2].abs() + 0.3
    return torch.cat((maps, normal / normal.norm(dim=1, keepdim=True)), dim=1)


def random_svbrdf(*batch, size=(16, 20), seed=0):
    g = torch.Generator().manual_seed(seed)
    values = torch.rand(*batch, 7, *size, generator=g)
    normals = normalize_normals(torch.randn(*batch, 3, *size, generator=g) + torch.tensor([0, 0, 2.0]).view(3, 1, 1))
    return SVBRDF(torch.cat([values, normals], dim=-3))


def smooth_field(size, channels, seed, low=0.05, high=0.95):
    """(channels, size, size) smooth random values in [low, high]."""
    g = torch.Generator().manual_seed(seed)
    coarse = torch.rand(1, channels, 4, 4, generator=g, dtype=torch.float64)
    field = torch.nn.functional.interpolate(coarse, size=(size, size), mode="bicubic", align_corners=False)[0]
    field = (field - field.amin()) / (field.amax() - field.amin())
    return (low + (high - low) * field).float()


def synthetic_svbrdf(size=32, seed=0) -> SVBRDF:
    height = (smooth_field(size, 1, seed + 3) - 0.5) * 0.3
    return SVBRDF.from_parts(
        smooth_field(size, 3, seed),
        smooth_field(size, 3, seed + 1, 0.02, 0.6),
        smooth_field(size, 1, seed + 2),
        normals_from_height(height),
    )
