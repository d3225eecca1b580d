"""Environment lighting for the explorer's cards: an HDR map (equirectangular, `matview.render.envlight`)
turned into a few importance-sampled distant lights, relit with the GL renderer and summed.

The estimate is (1/π)·(1/K)·Σ s(ω_k)·L(ω_k)/pdf(ω_k) over K fixed samples (the same samples every
frame, so a turning map does not shimmer), where s is the point-light shading of `matview.render`;
a uniform map of radiance L gives a white Lambertian card exactly L, as `envlight` defines.
Direct light only, no shadows: a preview, not `render_environment`.
"""

from __future__ import annotations

import math
import os
from functools import lru_cache
from pathlib import Path

import numpy as np

WHITE_LEVEL = 0.6  # linear luminance of a white Lambertian card under the explorer's environment
ENV_LIGHTS = 16  # 10 cards of 192² turn at ~6 fps on the 2-core test machine (a point light: ~30)


def envmap_folders() -> list[Path]:
    """Where the explorer looks for HDR maps: $MATVIEW_ENVMAPS (os.pathsep-separated), then the
    project's shared folder ../shared/data/envmaps beside the repository, if present."""
    folders = [Path(p) for p in os.environ.get("MATVIEW_ENVMAPS", "").split(os.pathsep) if p]
    shared = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "envmaps"
    return [folder for folder in [*folders, shared] if folder.is_dir()]


def available_envmaps() -> dict[str, str]:
    """{label: path} of the .exr/.hdr maps in `envmap_folders()`, sorted by label."""
    found = {}
    for folder in envmap_folders():
        for path in sorted(folder.rglob("*")):
            if path.suffix.lower() in (".exr", ".hdr") and path.is_file():
                found.setdefault(f"{path.parent.name}/{path.stem}", str(path))
    return dict(sorted(found.items()))


@lru_cache(maxsize=4)
def _samples(path: str, count: int, seed: int = 0):
    import torch

    from matview.render.envlight import EnvironmentMap

    envmap = EnvironmentMap.load(path)
    directions, pdf = envmap.sample(count, generator=torch.Generator().manual_seed(seed))
    radiance = envmap.lookup(directions)
    weights = radiance / (math.pi * count * pdf.clamp_min(1e-12))[:, None]
    return directions.double().numpy(), weights.double().numpy()


def environment_lights(path: str | os.PathLike, rotation_degrees: float = 0.0, count: int = ENV_LIGHTS, *,
                       white_level: float | None = None):
    """(directions (K, 3), weights (K, 3)): distant lights standing for the map at `path` turned
    by `rotation_degrees` about the normal (counter-clockwise seen from above), for
    `GLRenderer.render_uploaded(..., environment=...)`. `white_level`: scale the map so that a
    white Lambertian plane renders to this luminance (an auto exposure; HDR maps differ by
    orders of magnitude); None keeps the map's radiance."""
    directions, weights = _samples(str(path), int(count))
    if white_level is not None:
        luminance = weights @ np.array([0.2126, 0.7152, 0.0722])
        white = float((luminance * np.clip(directions[:, 2], 0.0, None)).sum())
        weights = weights * (white_level / white if white > 0 else 1.0)
    angle = math.radians(rotation_degrees)
    c, s = math.cos(angle), math.sin(angle)
    turned = directions @ np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
    return turned, weights
