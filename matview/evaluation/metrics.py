"""The paper's metrics (DESIGN §6), following the reference implementation's `score.py`: RMSE
per map and the mean normal angle (`map_errors`), mean LPIPS over the 128-light evaluation dome
(`DomeScorer`), LPIPS against the input photo under the capture lighting (`input_lpips`), and
all of them for a stack of estimates (`score`). See `matview.evaluation.evaluate` for what they
are computed on."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from torch import Tensor

from matview.capture.lpips import lpips_distance, model_on, unit_channels
from matview.capture.ranking import capture_lighting_renders
from matview.core.geometry import DOME_RADIUS, to_display
from matview.core.maps import unit_vectors
from matview.core.variants import Variant
from matview.render import RENDERERS, TorchRenderer, colocated, dome_lights, open_renderer

METRICS = ("lpips_dome", "lpips_input", "rmse_diffuse", "rmse_specular", "rmse_roughness", "rmse_normals", "normal_angle_deg")
DOME_CHUNK = 16


def map_errors(reference: Tensor, estimates: Tensor) -> dict[str, Tensor]:
    """Pixel metrics of estimates (N, 10, H, W) against reference (10, H, W): RMSE per map
    (normals on the n·0.5+0.5 encoding) and mean normal angle in degrees; each (N,)."""
    if reference.shape != estimates.shape[1:]:
        raise ValueError(f"reference {tuple(reference.shape)} and estimates {tuple(estimates.shape)} differ in maps or size")
    difference = estimates - reference
    squared = difference.square()

    def rmse(channels: slice, scale: float = 1.0) -> Tensor:
        return squared[:, channels].mean(dim=(1, 2, 3)).sqrt() * scale

    unit_reference = unit_vectors(reference[7:10], dim=0)
    unit_estimates = unit_vectors(estimates[:, 7:10], dim=1)
    cosine = (unit_reference * unit_estimates).sum(dim=1).clamp(-1.0, 1.0)
    return {
        "rmse_diffuse": rmse(slice(0, 3)),
        "rmse_specular": rmse(slice(3, 6)),
        "rmse_roughness": rmse(slice(6, 7)),
        "rmse_normals": rmse(slice(7, 10), 0.5),
        "normal_angle_deg": torch.rad2deg(torch.arccos(cosine)).mean(dim=(1, 2)),
    }


def _lpips_units(images: Tensor) -> list[Tensor]:
    """Channel-normalised AlexNet features of (N, 3, H, W) images in [0, 1] (LPIPS internals)."""
    model = model_on(images.device)
    x = (images * 2 - 1 - model.shift) / model.scale
    return [unit_channels(feature) for feature in model.features(x)]


def _lpips_from_units(units_a: list[Tensor], units_b: list[Tensor]) -> Tensor:
    model = model_on(units_a[0].device)
    return sum(lin((a - b).square()).mean(dim=(1, 2, 3)) for lin, a, b in zip(model.lins, units_a, units_b))


def _gamma(images: Tensor, gamma: float) -> Tensor:
    return to_display(images, None if gamma == 1.0 else gamma)


class DomeScorer:
    """Mean LPIPS over the evaluation dome against one reference material.

    The reference's dome renders and their LPIPS features are computed once; `__call__`
    (N, 10, H, W) → (N,) renders each candidate under the same lights (clipped, then raised to
    1/gamma) and averages LPIPS over them. Equals `lpips_distance` per light, averaged.
    renderer: a renderer of `matview.render.open_renderer` (None: the torch renderer); a
    `matview.render.gl.GLRenderer` of the maps' size renders the same formulas with OpenGL (float32
    readback, within ~4e-4 of torch per pixel, and several times faster on a CPU).
    """

    def __init__(self, reference: Tensor, *, num_lights: int = 128, gamma: float = 1.0, chunk: int = DOME_CHUNK,
                 renderer: Any = None):
        self.gamma, self.chunk, self.renderer = gamma, chunk, renderer
        self._renderer = TorchRenderer() if renderer is None else renderer  # the renderer interface
        self.lights = dome_lights(num_lights, device=reference.device)
        self.camera = colocated(DOME_RADIUS).to(reference.device)
        with torch.no_grad():
            self.reference_units = [self._units(reference, lights) for lights in self.lights.split(chunk)]

    def _units(self, svbrdf: Tensor, lights: Tensor) -> list[Tensor]:
        renders = self._renderer.relight(svbrdf[None], lights, DOME_RADIUS)[0]
        return _lpips_units(_gamma(renders, self.gamma))

    @torch.no_grad()
    def __call__(self, candidates: Tensor) -> Tensor:
        scores = []
        for candidate in candidates:
            total = 0.0
            for lights, reference_units in zip(self.lights.split(self.chunk), self.reference_units):
                total = total + _lpips_from_units(self._units(candidate, lights), reference_units).sum()
            scores.append(total / len(self.lights))
        return torch.stack(scores).float().cpu()


def open_dome_renderer(choice: str, size: int) -> tuple[Any, str]:
    """(renderer for `DomeScorer`, its name): "torch" → (None, "torch"); "gl" → a GLRenderer
    (RuntimeError if no OpenGL context can be made); "auto" → GL when possible, else torch."""
    if choice not in RENDERERS:
        raise ValueError(f"dome renderer must be auto, gl or torch, got {choice!r}")
    renderer = open_renderer(choice, size)
    return (None, "torch") if renderer.name == "torch" else (renderer, renderer.name)


@torch.no_grad()
def input_lpips(estimates: Tensor, photos: Sequence[Tensor], variant: Variant | str, *, camera_distance: float, gamma: float = 1.0) -> Tensor:
    """LPIPS between the input photo and each estimate (N, 10, H, W) re-rendered under the
    capture lighting (`matview.capture.ranking.capture_lighting_renders`), both clipped and raised to
    1/gamma: (N,)."""
    renders, photo = capture_lighting_renders(estimates, photos, variant, camera_distance=camera_distance)
    return lpips_distance(_gamma(renders, gamma), _gamma(photo, gamma).expand_as(renders)).float().cpu()


def score(
    reference: Tensor, estimates: Tensor, photos: Sequence[Tensor], variant: Variant | str, *,
    camera_distance: float, dome: DomeScorer,
) -> list[dict[str, float]]:
    """Every metric of METRICS for each estimate (N, 10, H, W): a list of N dicts."""
    estimates = estimates.to(reference.device, torch.float32)
    columns = {
        "lpips_dome": dome(estimates),
        "lpips_input": input_lpips(estimates, photos, variant, camera_distance=camera_distance, gamma=dome.gamma),
        **{key: value.cpu() for key, value in map_errors(reference, estimates).items()},
    }
    return [{metric: float(columns[metric][i]) for metric in METRICS} for i in range(len(estimates))]


def mean_metrics(rows: Sequence[dict[str, float]]) -> dict[str, float]:
    return {metric: sum(row[metric] for row in rows) / len(rows) for metric in METRICS}

