"""Figures of `matview eval`: per-material bar charts and comparison grids (PNG).

`bar_chart` uses matplotlib when it is installed and otherwise draws plain bars (no text) with
numpy; `comparison_grid` is numpy + OpenImageIO only. All writes are atomic (`matview.core.io`).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from matview.core.geometry import DEFAULT_CAMERA_DISTANCE, to_display
from matview.core.io import atomic_path, write_image
from matview.render import colocated, render, render_colocated

# Novel lights of the grid's lower rows (material spans [-1, 1]²), as in the paper's figures:
# one raking from the upper left, one closer from the lower right.
GRID_LIGHTS = ((-1.6, 1.6, 1.6), (1.2, -0.8, 1.4))
BAR_METRICS = (("lpips_dome", "LPIPS over the dome"), ("lpips_input", "LPIPS of the re-render vs the input"))
#: how tables and figures name each method of an eval report (`matview.evaluation.evaluate`)
METHOD_NAMES = {
    "fixed_seed": "model, fixed seed 0",
    "render_error": "model, render-error selection",
    "consensus": "model, consensus selection (the medoid)",
    "oracle": "model, oracle (best dome LPIPS)",
    "replicate_mean": "model, mean over replicates",
    "flat": "baseline: flat material",
    "photo": "baseline: photo as diffuse",
    "first_step": "baseline: first-step x0",
    "optimise": "baseline: optimisation",
    "reference": "reference maps (re-rendered)",
}
PALETTE = np.array([[31, 119, 180], [255, 127, 14], [44, 160, 44], [214, 39, 40], [148, 103, 189],
                    [140, 86, 75], [227, 119, 194], [127, 127, 127], [188, 189, 34], [23, 190, 207]]) / 255.0


def _display(linear: Tensor) -> np.ndarray:
    """(3, H, W) linear → (H, W, 3) display values clip(x)^(1/2.2)."""
    return to_display(linear).permute(1, 2, 0).cpu().numpy()


def grid_renders(svbrdfs: Tensor, *, camera_distance: float) -> Tensor:
    """(N, 10, H, W) → (N, 1 + len(GRID_LIGHTS), 3, H, W): under the flash at the camera,
    then under each of GRID_LIGHTS (camera at the same distance), clipped, linear."""
    camera = colocated(float(camera_distance))
    flash = render_colocated(svbrdfs, float(camera_distance))
    lights = torch.tensor(GRID_LIGHTS, dtype=svbrdfs.dtype)
    novel = render(svbrdfs[:, None], lights, camera)
    return torch.cat([flash[:, None], novel], dim=1).clamp(0.0, 1.0)


def comparison_grid(
    photo: Tensor,
    reference: Tensor,
    replicates: Tensor,
    path: str | os.PathLike,
    *,
    ranks: Tensor | None = None,
    camera_distance: float = DEFAULT_CAMERA_DISTANCE,
    gap: int = 4,
) -> Path:
    """Write a PNG grid like the paper's figures and return its path.

    Columns: the input photo, the reference, then the replicates (in rank order when `ranks`
    (N,) is given, else as given). Rows: the capture lighting (the input photo itself in the
    first column), then the two novel lights of GRID_LIGHTS (first column left grey).
    photo (3, H, W) linear; reference (10, H, W); replicates (N, 10, H, W).
    """
    order = torch.argsort(ranks) if ranks is not None else torch.arange(len(replicates))
    materials = torch.cat([reference[None].cpu(), replicates.cpu()[order]], dim=0).float()
    with torch.no_grad():
        renders = grid_renders(materials, camera_distance=camera_distance)  # (1 + N, rows, 3, H, W)
    rows, (height, width) = renders.shape[1], renders.shape[-2:]
    columns = renders.shape[0] + 1
    canvas = np.ones((rows * height + (rows - 1) * gap, columns * width + (columns - 1) * gap, 3), np.float32)
    for row in range(rows):
        top = row * (height + gap)
        for column in range(columns):
            left = column * (width + gap)
            if column == 0:
                tile = _display(photo) if row == 0 else np.full((height, width, 3), 0.5, np.float32)
            else:
                tile = _display(renders[column - 1, row])
            canvas[top : top + height, left : left + width] = tile
    path = Path(path)
    write_image(path, canvas)
    return path


def _materials_and_methods(report: dict[str, Any]) -> tuple[list[str], list[str]]:
    materials = [m["name"] for m in report["materials"]]
    methods = [name for name in report["aggregate"] if name != "reference"]
    return materials, methods


def bar_chart(report: dict[str, Any], path: str | os.PathLike) -> Path:
    """Grouped bars per material (one bar per method) of the dome LPIPS and the input LPIPS;
    returns the PNG's path."""
    # matplotlib takes a while to import: only when a chart is drawn. No pyplot: the caller's
    # backend (e.g. a notebook's) stays as it is.
    from matplotlib.figure import Figure

    path = Path(path)
    materials, methods = _materials_and_methods(report)
    width = 0.8 / max(len(methods), 1)
    figure = Figure(figsize=(max(8.0, 0.6 * len(materials) * max(len(methods), 1) / 4 + 4), 4.2 * len(BAR_METRICS)))
    axes = figure.subplots(len(BAR_METRICS), 1, squeeze=False)
    positions = np.arange(len(materials))
    for axis, (metric, title) in zip(axes[:, 0], BAR_METRICS):
        for index, method in enumerate(methods):
            values = [m["methods"].get(method, {}).get(metric, np.nan) for m in report["materials"]]
            axis.bar(positions + (index - (len(methods) - 1) / 2) * width, values, width, label=METHOD_NAMES[method],
                     color=PALETTE[index % len(PALETTE)])
        axis.set_title(title + " (lower is better)")
        axis.set_xticks(positions, materials, rotation=45, ha="right", fontsize=8)
        axis.grid(axis="y", alpha=0.3)
    handles, labels = axes[0, 0].get_legend_handles_labels()
    figure.legend(handles, labels, loc="lower center", ncol=4, fontsize=8, frameon=False)
    figure.suptitle(f"matview eval: {report['model']}", fontsize=9)
    figure.tight_layout(rect=(0, 0.07, 1, 0.97))
    with atomic_path(path) as temp:
        figure.savefig(temp, dpi=110, format="png")
    return path
