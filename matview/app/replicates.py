"""Replicate cards and results of the explorer, with no widgets: `ReplicateCard` (one seed's
maps, progress and rank), `PartialResult` (what a pick needs of a cancelled or restored run) and
the numpy helpers that turn the sampler's estimates into clean maps."""

from __future__ import annotations

from typing import Any

import numpy as np
from traitlets import Any as AnyTrait
from traitlets import Bool, Dict, Float, HasTraits, Int


def error_labels(errors: list[float | None], digits: int = 3, max_digits: int = 6) -> list[str]:
    """Render errors formatted with the fewest decimals (at least `digits`) that tell the
    different values apart; None stays ''."""
    known = [e for e in errors if e is not None]
    for places in range(digits, max_digits + 1):
        shown = {format(e, f".{places}f") for e in known}
        if len(shown) == len(set(known)):
            break
    return ["" if e is None else format(e, f".{places}f") for e in errors]


def to_numpy(x: Any) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().to("cpu").float().numpy()
    return np.asarray(x, dtype=np.float32)


def svbrdf_from_model_space(x: Any) -> np.ndarray:
    """(B, 10, H, W) model-space x0 estimate -> (B, 10, H, W) float32 SVBRDF in valid ranges."""
    import torch

    from matview.core.maps import from_model_space

    x = torch.as_tensor(x).detach().to("cpu", torch.float32)
    maps = from_model_space(x)
    maps = getattr(maps, "tensor", maps)
    return clean_svbrdf(to_numpy(maps))


def clean_svbrdf(maps: np.ndarray) -> np.ndarray:
    """Clip albedos and roughness to [0, 1] and renormalise the normals (z >= 0) of (..., 10, H, W)."""
    maps = np.nan_to_num(np.array(maps, dtype=np.float32, copy=True))
    maps[..., 0:7, :, :] = np.clip(maps[..., 0:7, :, :], 0.0, 1.0)
    normals = maps[..., 7:10, :, :]
    normals[..., 2, :, :] = np.maximum(normals[..., 2, :, :], 1e-3)
    normals /= np.linalg.norm(normals, axis=-3, keepdims=True)
    return maps


class ReplicateCard(HasTraits):
    """One replicate: its seed, the current maps (live x0 estimate, then the final sample),
    sampling progress, and render error / rank once the capture has finished."""

    seed = Int()
    maps = AnyTrait(None, allow_none=True, help="(10, H, W) float32 SVBRDF, or None before the first step")
    version = Int(0, help="incremented whenever `maps` changes")
    step = Int(0)
    steps = Int(1)
    progress = Float(0.0, help="fraction of sampler steps done, 0..1")
    render_error = Float(None, allow_none=True)
    rank = Int(None, allow_none=True, help="1 = preferred by the capture's ranking (render error unless chosen otherwise)")
    features = Dict(help="the replicate's features for the rankers (matview.capture.selection), once ranked")
    done = Bool(False)
    pickable = Bool(False, help="ranked maps that may be picked: a finished run, or a cancelled run's last estimates")
    picked = Bool(False)

    def set_maps(self, maps: np.ndarray) -> None:
        self.maps = maps
        self.version += 1


class PartialResult:
    """What `pick` needs of a CaptureResult: a cancelled run's last estimates ranked by render
    error, or a run read back from disk (`matview.app.runs`; `cancelled` as it was)."""

    def __init__(self, *, replicates: np.ndarray, seeds: list[int], render_errors: np.ndarray, ranks: np.ndarray,
                 features: dict | None = None, cancelled: bool = True):
        self.replicates, self.seeds, self.render_errors, self.ranks = replicates, seeds, render_errors, ranks
        self.features = features or None
        self.settings = {"cancelled": cancelled}

