"""Small synthetic SVBRDFs shared by the evaluation and baseline tests."""

from __future__ import annotations

import torch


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
