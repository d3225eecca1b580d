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

This module runs the evaluation (`EvalSettings`, `evaluate`, `evaluate_material`, resuming an
interrupted run); the metrics are in `matview.evaluation.metrics`, the materials and their
inputs in `matview.evaluation.dataset`, the aggregate and the table in `matview.evaluation.report`.
"""

from __future__ import annotations

import json
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from matview.capture import DEFAULT_MODELS, baselines, capture
from matview.capture import resolve_model as capture_resolve_model
from matview.capture.pipeline import resolve_device
from matview.capture.selection import pick
from matview.core import variants
from matview.core.io import write_text_atomic
from matview.core.maps import from_model_space
from matview.core.materials import load_material
from matview.core.settings import EVALUATION, CaptureSettings
from matview.core.variants import Variant
from matview.evaluation import figures as figure_module

# The metrics, the dataset and the report have modules of their own; their names are imported
# from here too (and were defined here before).
from matview.evaluation.dataset import (  # noqa: F401
    ENV_SAMPLES,
    INPUT_PHOTO,
    downsampled,
    find_materials,
    material_inputs,
    render_inputs,
)
from matview.evaluation.metrics import (  # noqa: F401
    DOME_CHUNK,
    METRICS,
    DomeScorer,
    input_lpips,
    map_errors,
    mean_metrics,
    open_dome_renderer,
    score,
)
from matview.evaluation.report import aggregate, finish_report, markdown_table  # noqa: F401

SELECTIONS = ("fixed_seed", "render_error", "consensus", "oracle", "replicate_mean")
BASELINES = ("flat", "photo", "first_step", "optimise")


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
    sample_resolution: int | None = EVALUATION.sample_resolution  # None: as capture decides (`capture_sizes`)
    refine_iterations: int = EVALUATION.refine_iterations
    finish_steps: int = EVALUATION.finish_steps
    precision: str = EVALUATION.precision

    #: the fields that are CaptureSettings fields (`capture_settings`)
    CAPTURE_FIELDS = ("variant", "num_seeds", "steps", "sampler", "camera_distance", "flash_geometry", "reshade_condition",
                      "photo_guidance",
                      "photo_guidance_iterations", "photo_guidance_warm_start", "fit_exposure", "guidance_scale",
                      "batch_size", "device", "sample_resolution", "refine_iterations", "finish_steps", "precision")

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
        "replicate_mean": mean_metrics(rows),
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
        finish_report(report)
        _write_json(out, report)
    report["complete"] = True
    finish_report(report)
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
