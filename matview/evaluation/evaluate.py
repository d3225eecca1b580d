"""`matview eval`: score a model (and baselines) on reference materials like the paper (DESIGN §6).

For each reference material (MatFusion layout or any `load_material` set) the input is the
folder's real flash photo `photos/00.png` for the colocated variant, else a render of the
reference under the variant's lighting. `capture` samples N replicates (seeds 0…N−1), and each
replicate and each baseline is scored against the reference, following the reference
implementation's `score.py`:

* RMSE per map on the [0, 1] maps as stored in memory: diffuse and specular linear, roughness,
  normals on their encoding n·0.5+0.5 (so the normal RMSE is half that of the unit vectors);
* mean angle between estimated and reference normals, in degrees;
* LPIPS over the 128-light evaluation dome (camera and lights at 2.41, renders clipped to [0, 1]),
  averaged over the lights;
* LPIPS between the input photo and the estimate re-rendered under the capture lighting.

`score.py` feeds LPIPS the clipped *linear* renders (its `--gamma` defaults to 1); so does
`lpips_gamma=1.0` here, while 2.2 compares display-encoded images instead. The capture's own
render-error ranking (`matview.capture.ranking`, display gamma 2.2) picks the render-error selection.

Selections per material: `fixed_seed` (seed 0), `render_error` (rank 1 of the capture's
ranking), `oracle` (lowest dome LPIPS, an upper bound on picking by hand), plus
`replicate_mean` (the metrics averaged over replicates: a random pick's expectation).
Baselines (`matview.capture.baselines`): `flat`, `photo`, `first_step` (the x0 estimate at the first
sampler step for seed 0), `optimise`. `reference` scores the reference material itself: only
its input LPIPS is informative (how well our geometry and renderer explain the real photo).
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from matview.capture import DEFAULT_MODELS, baselines, capture
from matview.capture import resolve_model as capture_resolve_model
from matview.capture.pipeline import resolve_device
from matview.capture.lpips import lpips_distance, model_on, unit_channels
from matview.capture.photo_guidance import DEFAULT_ITERATIONS
from matview.capture.ranking import capture_lighting_renders
from matview.capture.selection import cross_validate, pick
from matview.core import variants
from matview.core.geometry import DEFAULT_CAMERA_DISTANCE, DOME_RADIUS, auto_exposure, to_display
from matview.core.io import MaterialError, load_photo, write_text_atomic
from matview.core.maps import SVBRDF, from_model_space
from matview.core.materials import detect_layout, load_material
from matview.core.settings import EVALUATION, CaptureSettings
from matview.core.variants import Variant
from matview.evaluation import figures as figure_module
from matview.evaluation.figures import METHOD_NAMES
from matview.render import RENDERERS, TorchRenderer, colocated, dome_lights, open_renderer, render, render_colocated
from matview.render.envlight import render_environment

METRICS = ("lpips_dome", "lpips_input", "rmse_diffuse", "rmse_specular", "rmse_roughness", "rmse_normals", "normal_angle_deg")
SELECTIONS = ("fixed_seed", "render_error", "consensus", "oracle", "replicate_mean")
BASELINES = ("flat", "photo", "first_step", "optimise")
INPUT_PHOTO = Path("photos") / "00.png"
DOME_CHUNK = 16
ENV_SAMPLES = 64


# --- metrics -------------------------------------------------------------------------------


def map_errors(reference: Tensor, estimates: Tensor) -> dict[str, Tensor]:
    """Pixel metrics of estimates (N, 10, H, W) against reference (10, H, W): RMSE per map
    (normals on the n·0.5+0.5 encoding) and mean normal angle in degrees; each (N,)."""
    if reference.shape != estimates.shape[1:]:
        raise ValueError(f"reference {tuple(reference.shape)} and estimates {tuple(estimates.shape)} differ in maps or size")
    difference = estimates - reference
    squared = difference.square()

    def rmse(channels: slice, scale: float = 1.0) -> Tensor:
        return squared[:, channels].mean(dim=(1, 2, 3)).sqrt() * scale

    unit_reference = torch.nn.functional.normalize(reference[7:10], dim=0)
    unit_estimates = torch.nn.functional.normalize(estimates[:, 7:10], dim=1)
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


def _mean_metrics(rows: Sequence[dict[str, float]]) -> dict[str, float]:
    return {metric: sum(row[metric] for row in rows) / len(rows) for metric in METRICS}


# --- inputs --------------------------------------------------------------------------------


def find_materials(dataset: str | os.PathLike) -> list[Path]:
    """The material folders of `dataset` (sorted by name), or [dataset] if it is one itself.
    MaterialError if there are none."""
    dataset = Path(dataset)
    if not dataset.is_dir():
        raise MaterialError(f"{dataset}: not a folder; expected a folder of material folders (MatFusion layout)")

    def is_material(folder: Path) -> bool:
        try:
            detect_layout(folder)
        except MaterialError:
            return False
        return True

    if is_material(dataset):
        return [dataset]
    found = sorted(child for child in dataset.iterdir() if child.is_dir() and is_material(child))
    if not found:
        raise MaterialError(f"{dataset}: no material folders inside (each needs diffuse/specular/roughness/normals maps or a metal-rough set)")
    return found


def render_inputs(reference: Tensor, variant: Variant | str, *, camera_distance: float, envmap: Any = None) -> list[Tensor]:
    """The input photo(s) rendered from a reference (10, H, W) under the variant's lighting,
    linear (3, H, W) each: colocated — the flash at the camera, clipped; natural — direct
    light of `envmap` (an `EnvironmentMap`) with self-shadowing, exposed to the reference's
    95th-percentile white point; flash-no-flash — [the flash render, the natural render]."""
    variant = variants.get(variant)
    if not variant.conditional:
        raise ValueError("the unconditional variant takes no input photo; evaluate a conditional variant")
    flash = render_colocated(reference, float(camera_distance)).clamp(0.0, 1.0)
    if not variant.needs_envmap:
        return [flash]
    if envmap is None:
        raise ValueError(f"rendering the {variant} variant's input needs an environment map (--envmap FILE.exr)")
    generator = torch.Generator().manual_seed(0)
    natural = render_environment(reference, envmap, num_samples=ENV_SAMPLES, camera_distance=camera_distance, generator=generator)
    natural = (natural * auto_exposure(natural)[..., None, None, None]).clamp(0.0, 1.0)
    return [flash, natural] if variant.has_flash else [natural]


def material_inputs(
    folder: Path, reference: Tensor, variant: Variant | str, *, size: int, camera_distance: float, envmap: Any = None
) -> tuple[list[Tensor], str]:
    """(linear input photos at size², "photo" or "rendered"): the real `photos/00.png` (a flash
    photo) for a variant whose one input is a flash photo (colocated) when the folder has one,
    else `render_inputs`."""
    photo_path = folder / INPUT_PHOTO
    variant = variants.get(variant)
    if variant.has_flash and variant.photos_needed == 1 and photo_path.is_file():  # a flash photo is the whole input
        return [load_photo(photo_path, size)], "photo"
    return render_inputs(reference, variant, camera_distance=camera_distance, envmap=envmap), "rendered"


# --- the run -------------------------------------------------------------------------------


@dataclass(frozen=True)
class EvalSettings:
    """What `evaluate` does; see `matview eval --help` for each field."""

    variant: Variant = EVALUATION.variant  # a name is parsed in __post_init__
    num_seeds: int = EVALUATION.num_seeds
    steps: int = EVALUATION.steps
    sampler: str = EVALUATION.sampler
    size: int = 256
    baselines: tuple[str, ...] = BASELINES
    limit: int | None = None
    camera_distance: float = EVALUATION.camera_distance
    flash_geometry: str = EVALUATION.flash_geometry  # matview.capture.flash_geometry: what the capture assumes
    reshade_condition: bool = EVALUATION.reshade_condition
    lpips_gamma: float = 1.0
    dome_lights: int = 128
    optimise_steps: int = 200
    optimise_smoothness: float = 0.02
    photo_guidance: float = EVALUATION.photo_guidance  # 0: eval samples as the paper does (matview.core.settings)
    photo_guidance_iterations: int | None = EVALUATION.photo_guidance_iterations  # None: the default (32)
    photo_guidance_warm_start: bool = EVALUATION.photo_guidance_warm_start
    fit_exposure: bool = EVALUATION.fit_exposure
    guidance_scale: float = EVALUATION.guidance_scale
    dome_renderer: str = "auto"
    batch_size: int | None = EVALUATION.batch_size
    device: str | None = EVALUATION.device
    capture_size: int | None = None  # None: capture at `size`; else capture at it and score at `size`

    #: the fields that are CaptureSettings fields (`capture_settings`)
    CAPTURE_FIELDS = ("variant", "num_seeds", "steps", "sampler", "camera_distance", "flash_geometry", "reshade_condition",
                      "photo_guidance",
                      "photo_guidance_iterations", "photo_guidance_warm_start", "fit_exposure", "guidance_scale",
                      "batch_size", "device")

    def capture_settings(self, **changes: Any) -> CaptureSettings:
        """What each material's capture runs with: EVALUATION with this eval's capture fields
        (and `changes`, e.g. the resolution and device)."""
        return EVALUATION.replace(**{**{name: getattr(self, name) for name in self.CAPTURE_FIELDS}, **changes})

    def __post_init__(self):
        object.__setattr__(self, "variant", variants.conditional(self.variant, "eval"))
        for name in ("num_seeds", "steps", "size", "dome_lights"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        if self.capture_size is not None and (not isinstance(self.capture_size, int) or self.capture_size < 1):
            raise ValueError(f"capture_size must be a positive integer or None, got {self.capture_size!r}")
        if self.limit is not None and (not isinstance(self.limit, int) or self.limit < 1):
            raise ValueError(f"limit must be a positive integer, got {self.limit!r}")
        unknown = sorted(set(self.baselines) - set(BASELINES))
        if unknown:
            raise ValueError(f"unknown baselines {unknown}: expected any of {', '.join(BASELINES)} or 'all'")
        if not self.camera_distance > 0:
            raise ValueError(f"camera distance must be positive, got {self.camera_distance}")
        if not self.lpips_gamma > 0:
            raise ValueError(f"lpips_gamma must be positive, got {self.lpips_gamma}")


def parse_baselines(text: str) -> tuple[str, ...]:
    """'all', 'none' or a comma-separated subset of BASELINES → a tuple in BASELINES order."""
    text = text.strip()
    if text == "all":
        return BASELINES
    if text in ("", "none"):
        return ()
    names = [name.strip().replace("-", "_") for name in text.split(",") if name.strip()]
    unknown = [name for name in names if name not in BASELINES]
    if unknown:
        raise ValueError(f"unknown baselines {unknown}: expected any of flat, photo, first-step, optimise, 'all' or 'none'")
    return tuple(name for name in BASELINES if name in names)


def resolve_model(model: Any, variant: Variant) -> tuple[Any, str]:
    """(MatviewModel, the report's label for it): `capture.resolve_model` (the given model, a
    name or path, the variant's embedded default, else a freshly built untrained small network,
    seed 0), its default labelled as embedded or UNTRAINED (the report says so, no warning)."""
    network, label = capture_resolve_model(model, variant, warn=lambda message: None)
    if model is None:
        name = DEFAULT_MODELS[variant.name]
        label = f"embedded {name}" if label == name else f"UNTRAINED small preset (freshly built, seed 0; no embedded {name})"
    return network, label


def _write_json(path: Path, data: Any) -> None:
    write_text_atomic(path, json.dumps(data, indent=2) + "\n")


def downsampled(maps: Tensor, size: int) -> Tensor:
    """(..., 10, H, W) SVBRDF maps area-averaged to size² (normals renormalised); as is at H = size."""
    if maps.shape[-1] == size and maps.shape[-2] == size:
        return maps
    return SVBRDF(maps).resized(size).tensor


def evaluate_material(
    folder: Path, model: Any, settings: EvalSettings, *, envmap: Any = None, device: torch.device,
    dome_renderer: Any = None,
) -> tuple[dict[str, Any], dict[str, Tensor]]:
    """Score one material: (its report entry, tensors for the figures: "inputs" list,
    "reference" (10,H,W), "replicates" (N,10,H,W), "ranks" (N,))."""
    started = time.perf_counter()
    reference = load_material(folder, settings.size).tensor.to(device)
    photos, source = material_inputs(folder, reference, settings.variant, size=settings.size,
                                     camera_distance=settings.camera_distance, envmap=envmap)
    photos = [photo.to(device) for photo in photos]
    capture_size = settings.capture_size or settings.size
    capture_photos = photos
    if capture_size != settings.size:  # the same input at the capture's size (a real photo: from its file)
        capture_photos, _ = material_inputs(folder, load_material(folder, capture_size).tensor.to(device),
                                            settings.variant, size=capture_size,
                                            camera_distance=settings.camera_distance, envmap=envmap)
    first_step: dict[str, Tensor] = {}

    def keep_first_step(event: dict[str, Any]) -> None:
        if event["i"] == 0 and event["seeds"] and event["seeds"][0] == 0 and "x0" not in first_step:
            first_step["x0"] = from_model_space(event["denoised"][0].detach().float().cpu().clone())

    result = capture([photo.cpu() for photo in capture_photos], settings.capture_settings(resolution=capture_size,
                                                                                        device=str(device)),
                     model=model, callback=keep_first_step, progress=False)
    sampling_seconds = time.perf_counter() - started
    dome = DomeScorer(reference, num_lights=settings.dome_lights, gamma=settings.lpips_gamma, renderer=dome_renderer)

    def score_all(estimates: Tensor) -> list[dict[str, float]]:
        return score(reference, estimates, photos, settings.variant, camera_distance=settings.camera_distance, dome=dome)

    rows = score_all(downsampled(result.replicates, settings.size))
    features = result.features  # capture computed them (matview.capture.selection)
    replicates = [{"seed": int(seed), "render_error": float(error), "rank": int(rank), **row,
                   "features": {name: values[index] for name, values in features.items()}}
                  for index, (seed, error, rank, row) in enumerate(zip(result.seeds, result.render_errors, result.ranks, rows))]
    oracle = min(range(len(rows)), key=lambda i: rows[i]["lpips_dome"])
    chosen = int(torch.argmin(result.ranks))
    consensus = pick(features, "consensus")
    methods: dict[str, dict[str, Any]] = {
        "fixed_seed": {"seed": result.seeds[0], **rows[0]},
        "render_error": {"seed": result.seeds[chosen], **rows[chosen]},
        "consensus": {"seed": result.seeds[consensus], **rows[consensus]},
        "oracle": {"seed": result.seeds[oracle], **rows[oracle]},
        "replicate_mean": _mean_metrics(rows),
    }
    for name in settings.baselines:
        baseline_started = time.perf_counter()
        extra: dict[str, Any] = {}
        if name == "flat":
            maps = baselines.flat_material(photos[0], variant=settings.variant, camera_distance=settings.camera_distance)
        elif name == "photo":
            maps = baselines.photo_as_diffuse(photos[0])
        elif name == "first_step":
            maps = downsampled(first_step["x0"], settings.size)
        else:
            with torch.enable_grad():
                fitted = baselines.optimise(photos, variant=settings.variant, camera_distance=settings.camera_distance,
                                            steps=settings.optimise_steps, smoothness=settings.optimise_smoothness)
            maps = fitted.svbrdf
            extra = {"render_loss_start": fitted.losses[0], "render_loss_end": fitted.losses[-1]}
        methods[name] = {**score_all(maps[None].to(device))[0], **extra,
                         "seconds": round(time.perf_counter() - baseline_started, 3)}
    methods["reference"] = score_all(reference[None])[0]
    entry = {
        "name": folder.name,
        "path": str(folder),
        "input": source,
        "replicates": replicates,
        "methods": methods,
        "sampling_seconds": round(sampling_seconds, 3),
        "seconds": round(time.perf_counter() - started, 3),
    }
    tensors = {"inputs": [p.cpu() for p in photos], "reference": reference.cpu(), "replicates": result.replicates,
               "ranks": result.ranks}
    return entry, tensors


def aggregate(materials: Sequence[dict[str, Any]]) -> dict[str, dict[str, float]]:
    """Per method, each metric averaged over the materials that have it (+ "count")."""
    out: dict[str, dict[str, float]] = {}
    names = [name for name in METHOD_NAMES if any(name in m["methods"] for m in materials)]
    for name in names:
        rows = [m["methods"][name] for m in materials if name in m["methods"]]
        out[name] = {**_mean_metrics(rows), "count": len(rows)}
    return out


def _capture_size_note(settings: dict[str, Any]) -> str:
    size = settings.get("capture_size")
    return "" if not size or size == settings["size"] else f" (captured at {size}², area-averaged to {settings['size']}²)"


def _guidance_note(settings: dict[str, Any]) -> str:
    notes = []
    if settings.get("photo_guidance"):
        note = f"photo guidance {settings['photo_guidance']:g}"
        if "photo_guidance_iterations" in settings:  # reports before it was a setting ran 8
            note += f" ({settings['photo_guidance_iterations'] or DEFAULT_ITERATIONS} iterations"
            note += ", warm start)" if settings.get("photo_guidance_warm_start") else ")"
        notes.append(note)
    if settings.get("fit_exposure"):
        notes.append("fitted exposure")
    if settings.get("guidance_scale", 1.0) != 1.0:
        notes.append(f"classifier-free guidance {settings['guidance_scale']:g}")
    return "".join(f", {note}" for note in notes)


def markdown_table(report: dict[str, Any]) -> str:
    """The aggregate table (one row per method) as Markdown, with a header line naming the
    model, variant, materials and settings."""
    settings = report["settings"]
    header = (f"Model: {report['model']}; variant {settings['variant']}; {report['aggregate_count']} materials "
              f"({report['inputs']['photo']} real photos, {report['inputs']['rendered']} rendered inputs); "
              f"{settings['num_seeds']} seeds × {settings['steps']} {settings['sampler']} steps at {settings['size']}²"
              f"{_capture_size_note(settings)}{_guidance_note(settings)}; "
              f"camera distance {settings['camera_distance']}; LPIPS on {'linear' if settings['lpips_gamma'] == 1.0 else 'gamma ' + str(settings['lpips_gamma'])} "
              f"clipped renders, {settings['dome_lights']} dome lights ({report.get('dome_renderer', 'torch')} renderer).")
    columns = ["method", "LPIPS dome", "LPIPS input", "RMSE diffuse", "RMSE specular", "RMSE roughness",
               "RMSE normals", "normal angle (°)"]
    lines = [header, "", "| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    for name, metrics in report["aggregate"].items():
        cells = [METHOD_NAMES[name]] + [f"{metrics[m]:.4f}" if m != "normal_angle_deg" else f"{metrics[m]:.2f}" for m in METRICS]
        lines.append("| " + " | ".join(cells) + " |")
    selection = report.get("selection")
    if selection:
        lines += ["", f"Selection, leave-one-material-out over {selection['materials']} materials (the learned ranker "
                  "is fitted on the other materials' oracle picks, `matview.capture.selection.cross_validate`):", "",
                  "| ranker | LPIPS dome of its pick | picks the oracle | gap to the oracle closed |", "|---|---|---|---|"]
        for name, row in selection["rankers"].items():
            closed = "n/a" if row["gap_closed"] is None else f"{100 * row['gap_closed']:.0f} %"
            lines.append(f"| {name} | {row[selection['metric']]:.4f} | {row['oracle_hits']}/{selection['materials']} | {closed} |")
    return "\n".join(lines) + "\n"


def evaluate(
    dataset: str | os.PathLike,
    settings: EvalSettings,
    *,
    model: Any = None,
    out: str | os.PathLike,
    envmap: Any = None,
    figures: bool = True,
    log: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Evaluate every material of `dataset`; write `out` (JSON, rewritten after each material,
    "complete": false until the end; rerunning with the same settings resumes it, see
    `scored_before`), the Markdown table beside it (`out` with .md) and, with
    `figures`, `<out stem>-figures/` (bars.png, NAME-grid.png). Returns the report."""
    log = log or (lambda message: print(message, file=sys.stderr, flush=True))
    out = Path(out)
    folders = find_materials(dataset)[: settings.limit]
    device = resolve_device(settings.device or None)
    network, label = resolve_model(model, settings.variant)
    renderer, renderer_name = open_dome_renderer(settings.dome_renderer, settings.size)
    figure_dir = out.with_name(out.stem + "-figures")
    report: dict[str, Any] = {
        "format": "matview-eval", "version": 1, "complete": False,
        "dataset": str(dataset), "model": label, "settings": {**settings.__dict__, "variant": settings.variant.name,
                                                                  "baselines": list(settings.baselines)},
        "device": str(device), "torch": torch.__version__, "dome_renderer": renderer_name, "materials": [],
    }
    report["materials"] = scored_before(out, report, folders)
    if report["materials"]:
        log(f"resuming {out}: {len(report['materials'])} of {len(folders)} materials already scored with these settings")
    try:
        _evaluate_all(report, folders, network, settings, envmap=envmap, device=device, renderer=renderer,
                      out=out, figure_dir=figure_dir if figures else None, log=log)
    finally:
        if renderer is not None:
            renderer.close()
    table = markdown_table(report)
    write_text_atomic(out.with_suffix(".md"), table)
    if figures:
        report["figures"] = str(figure_module.bar_chart(report, figure_dir / "bars.png"))
        _write_json(out, report)
    return report


def _evaluate_all(report: dict[str, Any], folders: list[Path], network: Any, settings: EvalSettings, *, envmap: Any,
                  device: torch.device, renderer: Any, out: Path, figure_dir: Path | None,
                  log: Callable[[str], None]) -> None:
    done = {entry["name"] for entry in report["materials"]}
    order = {folder.name: index for index, folder in enumerate(folders)}
    for index, folder in enumerate(folders):
        if folder.name in done:
            continue
        entry, tensors = evaluate_material(folder, network, settings, envmap=envmap, device=device,
                                           dome_renderer=renderer)
        report["materials"].append(entry)
        report["materials"].sort(key=lambda scored: order[scored["name"]])
        summary = ", ".join(f"{name} {entry['methods'][name]['lpips_dome']:.3f}" for name in ("fixed_seed", "render_error", "oracle"))
        log(f"[{index + 1}/{len(folders)}] {folder.name} ({entry['input']} input, {entry['seconds']:.0f} s): dome LPIPS {summary}")
        if figure_dir is not None:
            figure_dir.mkdir(parents=True, exist_ok=True)
            figure_module.comparison_grid(tensors["inputs"][0], tensors["reference"], tensors["replicates"],
                                          figure_dir / f"{folder.name}-grid.png", ranks=tensors["ranks"],
                                          camera_distance=settings.camera_distance)
        _finish(report)
        _write_json(out, report)
    report["complete"] = True
    _finish(report)
    _write_json(out, report)


RESUME_KEYS = ("format", "version", "dataset", "model", "device", "torch", "dome_renderer")


def scored_before(out: Path, report: dict[str, Any], folders: list[Path]) -> list[dict[str, Any]]:
    """The material entries of an earlier report at `out` that this run would compute again:
    kept when that report was made of the same dataset, model, renderer and settings (`limit`
    aside, so a longer run extends a shorter one), and only for materials among `folders`.
    Rerunning an interrupted `matview eval` thus resumes it; anything else starts afresh."""
    try:
        earlier = json.loads(out.read_text())
    except (OSError, ValueError):
        return []
    if not isinstance(earlier, dict) or any(earlier.get(key) != report[key] for key in RESUME_KEYS):
        return []
    if not isinstance(earlier.get("settings"), dict) or not _same_settings(earlier["settings"], report["settings"]):
        return []
    wanted = {folder.name for folder in folders}
    entries = earlier.get("materials")
    return [entry for entry in entries if isinstance(entry, dict) and entry.get("name") in wanted] if isinstance(entries, list) else []


def _same_settings(earlier: dict[str, Any], current: dict[str, Any]) -> bool:
    """Equal apart from `limit`; a setting the earlier report predates counts as its default."""
    defaults = {field.name: field.default for field in fields(EvalSettings)}
    return all(earlier.get(key, defaults.get(key)) == value for key, value in current.items() if key != "limit") \
        and set(earlier) <= set(current)


def _finish(report: dict[str, Any]) -> None:
    materials = report["materials"]
    report["aggregate"] = aggregate(materials) if materials else {}
    report["aggregate_count"] = len(materials)
    report["inputs"] = {kind: sum(m["input"] == kind for m in materials) for kind in ("photo", "rendered")}
    finite = [m["seconds"] for m in materials if math.isfinite(m["seconds"])]
    report["seconds"] = round(sum(finite), 3)
    with_features = [m for m in materials if m.get("replicates") and all("features" in r for r in m["replicates"])
                     and len(m["replicates"]) >= 2]
    if len(with_features) >= 2:
        report["selection"] = cross_validate(with_features)
