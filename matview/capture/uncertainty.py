"""Where the replicates disagree: per-pixel spread across a capture's replicates, per map.

The replicates are samples of the model's posterior for one photo, so their spread says where
the model is unsure (an artist checks there first). `replicate_spread` gives, per pixel,
the standard deviation across replicates of the diffuse and specular albedo (mean over RGB),
of the roughness, and the angular spread of the normals (mean angle in degrees between each
replicate's normal and their mean direction). `write_uncertainty` saves them as heat-map PNGs
(with the scale in a JSON file) and as float EXRs of the raw values.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

MAPS = ("diffuse", "specular", "roughness", "normals")
UNITS = {"diffuse": "std", "specular": "std", "roughness": "std", "normals": "degrees"}
# Anchors of the heat colour map: black (no spread) -> purple -> orange -> pale yellow.
HEAT_STOPS = np.array([[0, 0, 4], [120, 28, 109], [237, 105, 37], [252, 255, 164]], dtype=np.float32)


def replicate_spread(replicates) -> dict[str, np.ndarray]:
    """{map name: (H, W) float32 spread} of (N, 10, H, W) replicate maps (N >= 2; torch or numpy)."""
    maps = replicates.detach().cpu().numpy() if hasattr(replicates, "detach") else np.asarray(replicates)
    maps = maps.astype(np.float64)
    if maps.ndim != 4 or maps.shape[1] != 10:
        raise ValueError(f"replicates must have shape (N, 10, H, W), got {maps.shape}")
    if maps.shape[0] < 2:
        raise ValueError(f"the spread needs at least 2 replicates, got {maps.shape[0]}")
    normals = maps[:, 7:10] / np.maximum(np.linalg.norm(maps[:, 7:10], axis=1, keepdims=True), 1e-12)
    mean = normals.mean(axis=0)
    mean /= np.maximum(np.linalg.norm(mean, axis=0, keepdims=True), 1e-12)
    angles = np.degrees(np.arccos(np.clip((normals * mean[None]).sum(axis=1), -1.0, 1.0)))
    spread = {
        "diffuse": maps[:, 0:3].std(axis=0).mean(axis=0),
        "specular": maps[:, 3:6].std(axis=0).mean(axis=0),
        "roughness": maps[:, 6].std(axis=0),
        "normals": angles.mean(axis=0),
    }
    return {name: value.astype(np.float32) for name, value in spread.items()}


def heat_map(values: np.ndarray, vmax: float | None = None) -> tuple[np.ndarray, float]:
    """((H, W, 3) uint8 heat-map image, the value shown brightest): 0 is black, `vmax` (default:
    the largest value, at least 1e-6) pale yellow."""
    values = np.asarray(values, dtype=np.float32)
    vmax = float(vmax if vmax is not None else max(float(values.max(initial=0.0)), 1e-6))
    position = np.clip(values / vmax, 0.0, 1.0) * (len(HEAT_STOPS) - 1)
    low = np.minimum(position.astype(int), len(HEAT_STOPS) - 2)
    fraction = (position - low)[..., None]
    image = HEAT_STOPS[low] * (1.0 - fraction) + HEAT_STOPS[low + 1] * fraction
    return (image + 0.5).astype(np.uint8), vmax


def write_uncertainty(spread: dict[str, np.ndarray], folder: str | os.PathLike) -> dict[str, Path]:
    """Write `folder`/{map}.png (heat map, brightest = the map's largest spread), {map}.exr (the
    raw spread, float) and scale.json ({map: {"max", "unit"}}), each atomically. Returns the paths."""
    from matview.core.io import write_image, write_text_atomic

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    written, scale = {}, {}
    for name, values in spread.items():
        image, vmax = heat_map(values)
        write_image(folder / f"{name}.png", image.astype(np.float32) / 255.0, bits=8)
        write_image(folder / f"{name}.exr", values[..., None].astype(np.float32))
        scale[name] = {"max": vmax, "unit": UNITS.get(name, "")}
        written[name] = folder / f"{name}.png"
    write_text_atomic(folder / "scale.json", json.dumps(scale, indent=1) + "\n")
    written["scale"] = folder / "scale.json"
    return written
