"""Pictures for notebooks: matplotlib figures of replicates, photos and session picks, and a
relighting widget.

    from matview.app import plots
    result = matview.capture("flash.png", num_seeds=4)
    plots.capture_grid(result)           # one row per replicate, best first: re-render, maps, relit
    plots.RelightView(result.best())     # sliders move a point light over the material

Figures are returned, not shown or saved (`figure.savefig(path)`); images are display-encoded
(gamma 2.2 for renders and albedos, roughness as grey, normals as n·0.5+0.5).
"""

from __future__ import annotations

import io
import math
from collections import Counter
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import ipywidgets as widgets
import numpy as np
import torch
from torch import Tensor

from matview.core.geometry import DEFAULT_CAMERA_DISTANCE, to_display
from matview.core.geometry import light_position as geometry_light_position

if TYPE_CHECKING:
    from matview.capture.pipeline import CaptureResult

MAP_NAMES = ("diffuse", "specular", "roughness", "normals")
#: the raking light of the grids' last column (material spans [-1, 1]²)
RAKING_LIGHT = (-1.6, 1.6, 1.6)


def _figure(rows: int, columns: int, cell: float = 1.9, **options):
    from matplotlib.figure import Figure

    figure = Figure(figsize=(columns * cell, rows * cell + 0.4), layout="constrained")
    axes = figure.subplots(rows, columns, squeeze=False, **options)
    for axis in axes.flat:
        axis.set_xticks([])
        axis.set_yticks([])
    return figure, axes


def display_image(linear: Tensor) -> np.ndarray:
    """(3, H, W) linear RGB → (H, W, 3) float32 display values clip(x)^(1/2.2)."""
    return to_display(linear.detach().float()).permute(1, 2, 0).cpu().numpy()


def map_images(svbrdf: Tensor) -> dict[str, np.ndarray]:
    """The four maps of a (10, H, W) SVBRDF as (H, W, 3) display images, keyed by MAP_NAMES."""
    svbrdf = svbrdf.detach().float().cpu()
    return {
        "diffuse": display_image(svbrdf[0:3]),
        "specular": display_image(svbrdf[3:6]),
        "roughness": svbrdf[6:7].clamp(0, 1).expand(3, -1, -1).permute(1, 2, 0).numpy(),
        "normals": (svbrdf[7:10] * 0.5 + 0.5).clamp(0, 1).permute(1, 2, 0).numpy(),
    }


def light_position(azimuth: float, elevation: float, distance: float) -> Tensor:
    """(3,) position of a light `distance` from the material's centre; degrees, azimuth from
    +x towards +y, elevation above the material plane."""
    return torch.tensor(geometry_light_position(azimuth, elevation, distance))


def relight(svbrdf: Tensor, *, azimuth: float = 135.0, elevation: float = 45.0, distance: float = DEFAULT_CAMERA_DISTANCE,
            camera_distance: float = DEFAULT_CAMERA_DISTANCE, exposure: float = 1.0) -> np.ndarray:
    """(H, W, 3) uint8: the (10, H, W) material under a point light at (azimuth, elevation,
    distance), seen from the camera at `camera_distance` (the GGX renderer of DESIGN §3)."""
    from matview.render import colocated, render

    with torch.no_grad():
        image = render(svbrdf.detach().float().cpu(), light_position(azimuth, elevation, distance), colocated(camera_distance),
                       exposure=exposure)
    return (display_image(image) * 255.0 + 0.5).astype(np.uint8)


def png_bytes(image: np.ndarray) -> bytes:
    """(H, W, 3) uint8 → PNG file bytes."""
    from PIL import Image

    buffer = io.BytesIO()
    Image.fromarray(image).save(buffer, format="PNG")
    return buffer.getvalue()


class RelightView(widgets.VBox):
    """Sliders for a point light (azimuth, elevation, distance, exposure) over one (10, H, W)
    material; `.image` (an `ipywidgets.Image`, PNG) shows it relit, redrawn when a slider moves."""

    def __init__(self, svbrdf: Tensor, *, display_size: int = 320, camera_distance: float = DEFAULT_CAMERA_DISTANCE):
        self.svbrdf, self.camera_distance = svbrdf.detach().float().cpu(), float(camera_distance)
        slider = dict(continuous_update=True, layout=widgets.Layout(width="380px"))
        self.azimuth = widgets.FloatSlider(135.0, min=0.0, max=360.0, step=5.0, description="azimuth °", **slider)
        self.elevation = widgets.FloatSlider(45.0, min=5.0, max=90.0, step=5.0, description="elevation °", **slider)
        self.distance = widgets.FloatSlider(DEFAULT_CAMERA_DISTANCE, min=0.8, max=6.0, step=0.1, description="distance", **slider)
        self.exposure = widgets.FloatLogSlider(1.0, base=2, min=-3, max=3, step=0.25, description="exposure", **slider)
        self.image = widgets.Image(format="png", width=display_size, height=display_size)
        for control in (self.azimuth, self.elevation, self.distance, self.exposure):
            control.observe(self.redraw, names="value")
        self.redraw()
        super().__init__([self.image, self.azimuth, self.elevation, self.distance, self.exposure])

    def redraw(self, change: Any = None) -> None:
        self.image.value = png_bytes(relight(
            self.svbrdf, azimuth=self.azimuth.value, elevation=self.elevation.value, distance=self.distance.value,
            camera_distance=self.camera_distance, exposure=self.exposure.value))


def replicate_grid(replicates: Tensor, *, ranks: Tensor | None = None, render_errors: Tensor | None = None,
                   renders: Tensor | None = None, photo: Tensor | None = None,
                   camera_distance: float = DEFAULT_CAMERA_DISTANCE, labels: Sequence[str] | None = None,
                   render_title: str = "re-render (flash)", title: str | None = None):
    """A Figure with one row per replicate (rank order when `ranks` (N,) is given): a render
    (`renders` (N, 3, H, W) linear, titled `render_title`; default: under the colocated flash),
    the four maps, and the material under a raking light. `photo` (3, H, W) linear adds a
    first column with the photo (first row). Rows are labelled `labels` (default "#0", "#1", …)
    plus rank and render error when given."""
    from matview.render import render, render_colocated

    replicates = replicates.detach().float().cpu()
    order = torch.argsort(ranks).tolist() if ranks is not None else list(range(len(replicates)))
    labels = list(labels) if labels is not None else [f"#{index}" for index in range(len(replicates))]
    if len(labels) != len(replicates):
        raise ValueError(f"{len(labels)} labels for {len(replicates)} replicates")
    with torch.no_grad():
        if renders is None:
            renders = render_colocated(replicates, float(camera_distance))
        raking = render(replicates, torch.tensor(RAKING_LIGHT), torch.tensor([0.0, 0.0, float(camera_distance)]))
    lead = photo is not None
    columns = ["photo"] * lead + [render_title, *MAP_NAMES, "raking light"]
    figure, axes = _figure(len(order), len(columns))
    for row, index in enumerate(order):
        tiles = [display_image(renders[index]), *map_images(replicates[index]).values(), display_image(raking[index])]
        if lead:
            tiles.insert(0, display_image(photo) if row == 0 else None)
        for column, tile in enumerate(tiles):
            axis = axes[row, column]
            if tile is None:
                axis.set_axis_off()
                continue
            axis.imshow(tile, interpolation="nearest")
            if row == 0:
                axis.set_title(columns[column], fontsize=9)
        label = labels[index]
        if ranks is not None:
            label += f"\nrank {int(ranks[index])}"
        if render_errors is not None and not math.isnan(float(render_errors[index])):
            label += f"\nerror {float(render_errors[index]):.3f}"
        axes[row, int(lead)].set_ylabel(label, fontsize=8)
    if title:
        figure.suptitle(title, fontsize=10)
    return figure


def capture_grid(result: CaptureResult, *, title: str | None = None):
    """`replicate_grid` of a `CaptureResult`: its photo, its replicates best first with what the
    ranking compared with the photo (titled by the variant's `behaviour(variant).title`), ranks and render errors."""
    from matview.capture.behaviour import behaviour
    from matview.capture.ranking import capture_lighting_renders

    camera_distance = float(result.settings.get("camera_distance", DEFAULT_CAMERA_DISTANCE))
    with torch.no_grad():
        renders, photo = capture_lighting_renders(result.replicates, result.inputs, result.variant,
                                                  camera_distance=camera_distance, flash=getattr(result, "flash", None))
    return replicate_grid(result.replicates, ranks=result.ranks, render_errors=result.render_errors, renders=renders,
                          photo=photo, camera_distance=camera_distance, labels=[f"seed {s}" for s in result.seeds],
                          render_title=behaviour(result.variant).title,  # a CaptureResult's variant is a Variant
                          title=title or f"{result.variant}: {len(result.seeds)} replicates, best first")


def image_row(images: Mapping[str, Tensor | np.ndarray], *, title: str | None = None, cell: float = 2.6):
    """A Figure of images side by side, titled by their keys: (3, H, W) linear tensors (shown
    gamma 2.2) or (H, W, 3) display arrays."""
    figure, axes = _figure(1, len(images), cell=cell)
    for axis, (name, image) in zip(axes[0], images.items()):
        axis.imshow(display_image(image) if isinstance(image, Tensor) else image, interpolation="nearest")
        axis.set_title(name, fontsize=9)
    if title:
        figure.suptitle(title, fontsize=10)
    return figure


def _picked_ranks(db: Any) -> tuple[list[int], int]:
    picks = db.picks()
    counts = {capture.id: len(capture.replicates) for capture in db.captures()}
    return [pick.rank for pick in picks], max((counts[pick.capture_id] for pick in picks), default=1)


def pick_ranks_figure(db: Any):
    """A Figure of a `SessionDB`'s picks: how often each render-error rank was picked (left;
    the dashed line is what picking at random would give), and per variant the share of picks
    that were rank 1 against that chance level (right)."""
    from matplotlib.figure import Figure

    ranks, most = _picked_ranks(db)
    stats = db.stats()
    figure = Figure(figsize=(9.0, 3.4), layout="constrained")
    left, right = figure.subplots(1, 2, width_ratios=(3, 2))
    counts = Counter(ranks)
    positions = np.arange(1, most + 1)
    left.bar(positions, [counts.get(rank, 0) for rank in positions], color="#1f77b4")
    chance = [sum(1 / len(c.replicates) for c in db.captures() for p in db.picks(c.id) if rank <= len(c.replicates))
              for rank in positions]
    left.step(np.append(positions, most + 1) - 0.5, chance + chance[-1:], where="post", color="k", linestyle="--",
              linewidth=1, label="random picks")
    left.set_xticks(positions)
    left.set_xlabel("render-error rank of the picked replicate (1 = best re-render)")
    left.set_ylabel("picks")
    left.legend(fontsize=8, frameon=False)
    left.set_title(f"{stats.overall.count} picks", fontsize=10)
    variants = list(stats.by_variant)
    x = np.arange(len(variants))
    right.bar(x - 0.2, [stats.by_variant[v].rank1_rate for v in variants], 0.4, label="picked rank 1", color="#2ca02c")
    right.bar(x + 0.2, [stats.by_variant[v].chance_rank1_rate for v in variants], 0.4, label="chance", color="#bbbbbb")
    right.set_xticks(x, [f"{v}\n({stats.by_variant[v].count})" for v in variants], fontsize=8)
    right.set_ylim(0, 1)
    right.set_ylabel("share of picks")
    right.legend(fontsize=8, frameon=False)
    right.set_title("agreement with the ranking", fontsize=10)
    return figure


def pick_gallery(db: Any, *, limit: int = 12, columns: int = 4):
    """A Figure of the newest `limit` picks of a `SessionDB`: each capture's first input photo
    (from the copy stored in the database), titled with variant, picked seed, rank and error."""
    from PIL import Image

    captures = {capture.id: capture for capture in db.captures()}
    picks = db.picks()[-limit:][::-1]
    if not picks:
        raise ValueError(f"{db.path}: no picks recorded yet")
    rows = math.ceil(len(picks) / columns)
    figure, axes = _figure(rows, min(columns, len(picks)), cell=2.3)
    for axis in axes.flat[len(picks):]:
        axis.set_axis_off()
    for axis, pick in zip(axes.flat, picks):
        capture = captures[pick.capture_id]
        photo = Image.open(io.BytesIO(db.input_bytes(capture.inputs[0].sha256))).convert("RGB")
        axis.imshow(np.asarray(photo))
        axis.set_title(f"#{pick.id} {capture.variant}\nseed {pick.seed}: rank {pick.rank}/{len(capture.replicates)}, "
                       f"{pick.render_error:.3f}", fontsize=8)
    return figure


def pick_card(db: Any, pick_id: int):
    """A Figure of one pick of a `SessionDB`: the capture's input photo(s) and the render error
    of every replicate by rank, the picked one highlighted."""
    from PIL import Image

    pick = next((p for p in db.picks() if p.id == pick_id), None)
    if pick is None:
        raise KeyError(f"{db.path}: no pick {pick_id}")
    capture = next(c for c in db.captures() if c.id == pick.capture_id)
    from matplotlib.figure import Figure

    figure = Figure(figsize=(2.6 * len(capture.inputs) + 4.0, 2.8), layout="constrained")
    axes = figure.subplots(1, len(capture.inputs) + 1, width_ratios=[1] * len(capture.inputs) + [1.6])
    for axis, record in zip(axes, capture.inputs):
        axis.imshow(np.asarray(Image.open(io.BytesIO(db.input_bytes(record.sha256))).convert("RGB")))
        axis.set_title("/".join(Path(record.path).parts[-3:]), fontsize=7)
        axis.set_xticks([])
        axis.set_yticks([])
    chart = axes[-1]
    replicates = capture.replicates
    chart.bar([r.rank for r in replicates], [r.render_error for r in replicates],
              color=["#d62728" if r.seed == pick.seed else "#9ecae1" for r in replicates])
    chart.set_xticks([r.rank for r in replicates], [f"{r.rank}\ns{r.seed}" for r in replicates], fontsize=7)
    chart.set_xlabel("rank / seed (red: picked)", fontsize=8)
    chart.set_ylabel("render error (LPIPS)", fontsize=8)
    figure.suptitle(f"pick #{pick.id}: {capture.variant}, {capture.model_id}, {capture.steps} steps, "
                    f"{pick.picked_at[:19]}", fontsize=9)
    return figure
