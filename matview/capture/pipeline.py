"""Photo(s) in, ranked replicates out (DESIGN §1, §7).

`capture(photo)` loads the photo(s) at the model's resolution, builds the variant's condition,
samples one replicate per seed (each from its own generator, so a seed gives the same
replicate whatever the batch), converts them to SVBRDF maps, scores each by render error
(LPIPS against the photo under the capture lighting, `matview.capture.ranking`) and, with `out`,
writes `OUT/seed-NNNN/` (MatFusion layout) per replicate plus `OUT/ranking.json`. `capture`
itself is its stages called in turn (check inputs, prepare, sample, rank, write), each a private
function below it; the ranking step is public (`rank_replicates`, `rank_maps`).

Beside it: the capture folder's format in `matview.capture.output`, the device, memory planning
and precision in `matview.capture.runtime`, and which model a capture uses by default in
`matview.diffusion.models.defaults`; their names are imported from here too.
"""

from __future__ import annotations

import contextlib
import inspect
import math
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import Tensor
from tqdm.auto import tqdm

from matview.capture.baked_light import baked_light_row
from matview.capture.conditions import build_condition
from matview.capture.output import (  # noqa: F401  (the capture folder's names are the pipeline's API too)
    OPTIONAL_RANKING_KEYS,
    RANKING_FILE,
    RANKING_KEYS,
    check_capture_output,
    seed_folder_name,
    write_capture,
)
from matview.capture.flash_geometry import FlashGeometry, exif_camera_distance
from matview.capture.flash_geometry import resolve as resolve_flash
from matview.capture.photo_guidance import PhotoConsistentDenoiser
from matview.capture.ranking import ranks as rank_errors
from matview.capture.ranking import render_errors
from matview.capture.refine import enlarged, refine
from matview.capture.runtime import (  # noqa: F401  (as above)
    GUIDED_STATE_STACKS,
    MAX_WINDOWS_PER_CALL,
    TILED_STATE_STACKS,
    _AutocastModel,
    activation_bytes,
    auto_batch_size,
    autocast_dtype,
    available_memory,
    plan_tiled_batches,
    runs_per_item,
    resolve_device,
)
from matview.capture.selection import ranking_keys, replicate_features, resolve_ranker
from matview.capture.tileable import seam_ratios, tileable_condition
from matview.core import variants
from matview.core.geometry import DEFAULT_CAMERA_DISTANCE
from matview.core.framing import AUTO, FramedPhoto, Framing, frame_photo, pixel_box, pixel_corners
from matview.core.io import MaterialError, image_size
from matview.core.maps import from_model_space, resize, to_model_space
from matview.core.settings import CAPTURE, PRECISIONS, CaptureSettings  # noqa: F401  (PRECISIONS: matview.capture's)
from matview.core.variants import Variant
from matview.diffusion.denoiser import GuidedDenoiser, PreviewDenoiser, VDenoiser
from matview.diffusion.models import MAX_RESOLUTION, MIN_RESOLUTION
from matview.diffusion.models.defaults import DEFAULT_MODELS, DEFAULT_RESOLUTION, default_resolution, resolve_model  # noqa: F401
from matview.diffusion.models.defaults import resolve_null_model as _resolve_null_model
from matview.diffusion.network import circular_padding, keep_large_allocations, release_free_memory
from matview.diffusion.samplers import SeedNoise, get_sampler
from matview.diffusion.schedule import sampler_sigmas
from matview.diffusion.tiled import TiledDenoiser


PhotoInput = str | os.PathLike | Tensor


@dataclass
class CaptureResult:
    """What `capture` made.

    replicates: (N, 10, H, W) float32 SVBRDF maps (CPU), one per seed, in `seeds` order.
    render_errors: (N,) float32 LPIPS under the capture lighting (NaN when unconditional).
    ranks: (N,) int64, 1 = lowest render error.
    inputs: the linear (3, H, W) photos the model was conditioned on (at H × W).
    condition: the model-space condition (k, H, W), None when unconditional.
    features: per replicate, the features the rankers choose by (`matview.capture.selection`).
    ranks follow `settings["ranking"]` (render error unless another ranker was asked for).
    flash: the flash geometry the condition, ranking and photo guidance used
    (`matview.capture.flash_geometry`; recorded as settings["flash"]), None without a flash.
    """

    replicates: Tensor
    seeds: list[int]
    render_errors: Tensor
    ranks: Tensor
    inputs: list[Tensor]
    variant: Variant
    condition: Tensor | None = None
    settings: dict[str, Any] = field(default_factory=dict)
    out: Path | None = None
    features: dict[str, list[float]] | None = None
    flash: FlashGeometry | None = None

    def ranking(self) -> list[dict[str, Any]]:
        """[{"seed", "render_error", "rank", "baked_light"}, …] ordered by rank (render_error None
        if NaN; baked_light: the diffuse map's centre/edge ratio and flash-shading correlation at
        the capture's camera distance, `matview.capture.baked_light`); a tileable capture's rows
        also hold "seams", the seam metric per map (`matview.capture.tileable`)."""
        rows = []
        distance = float(self.settings.get("camera_distance", DEFAULT_CAMERA_DISTANCE))
        for index, (seed, error, rank) in enumerate(zip(self.seeds, self.render_errors.tolist(), self.ranks.tolist())):
            rows.append({"seed": int(seed), "render_error": None if math.isnan(error) else float(error), "rank": int(rank),
                         "baked_light": baked_light_row(self.replicates[index], distance)})
            if self.settings.get("tileable"):
                rows[-1]["seams"] = seam_ratios(self.replicates[index])
            if self.features is not None:
                rows[-1]["features"] = {name: values[index] for name, values in self.features.items()}
        return sorted(rows, key=lambda row: row["rank"])

    def best(self) -> Tensor:
        """The rank-1 replicate, (10, H, W)."""
        return self.replicates[int(torch.argmin(self.ranks))]


def _as_photo_list(photos: PhotoInput | Sequence[PhotoInput] | None) -> list[PhotoInput]:
    if photos is None:
        return []
    if isinstance(photos, (str, os.PathLike)) or (isinstance(photos, Tensor) and photos.ndim == 3):
        return [photos]
    if isinstance(photos, Tensor) and photos.ndim == 4:
        return list(photos)
    return list(photos)


def check_photos(photos: PhotoInput | Sequence[PhotoInput], variant: Variant | str = variants.COLOCATED, *,
                 framing: Framing | CaptureSettings | None = None) -> None:
    """Refuse what `capture` would refuse about its photos, without a model: the count for
    `variant`, each file (found, an image of at least 16x16 px) and the framing (a crop,
    corners or white-balance patch that does not fit the photo; `framing` a
    `matview.core.framing.Framing` or the CaptureSettings holding it). The same MaterialError /
    ValueError as `capture`, so `matview explore` and the explorer say what `matview capture` says."""
    variant = variants.get(variant)
    photo_list = _as_photo_list(photos)
    variant.check_photo_count(len(photo_list))
    load_photos(photo_list, variant, 16, framing)


def load_photos(photos: Sequence[PhotoInput], variant: Variant | str, resolution: int,
                framing: Framing | CaptureSettings | None = None) -> list[Tensor]:
    """The capture's linear (3, S, S) photos at `resolution`, framed (`matview.core.framing`):
    what the model is conditioned on and the ranking compares with. A white balance's gains
    come from the first photo and apply to all (one camera). MaterialError / ValueError naming
    the photo."""
    return [framed.photo for framed in _load_photos(list(photos), variants.get(variant), resolution, framing)]


def _load_photos(photos: list[PhotoInput], variant: Variant, resolution: int,
                 framing: Framing | CaptureSettings | None = None) -> list[FramedPhoto]:
    """Linear (3, S, S) photos at `resolution`, framed, with what was done; MaterialError /
    ValueError naming the photo."""
    framing = framing if isinstance(framing, Framing) or framing is None else Framing.of(framing)
    roles = variant.photo_roles
    loaded: list[FramedPhoto] = []
    for index, photo in enumerate(photos):
        role = roles[index] if index < len(roles) else f"photo {index + 1}"
        gains = None if not loaded else loaded[0].record.get("white_balance_gains")
        if isinstance(photo, (str, os.PathLike)):
            try:
                loaded.append(frame_photo(photo, resolution, framing, gains=gains))
            except MaterialError as error:
                raise MaterialError(
                    f"{error} — {role} for the {variant} variant must be an 8/16-bit PNG, JPEG or TIFF "
                    "or a float EXR of at least 16x16 px"
                ) from None
            continue
        tensor = torch.as_tensor(photo)
        if tensor.ndim != 3 or tensor.shape[0] != 3 or not tensor.is_floating_point():
            raise ValueError(f"{role}: expected a file path or a linear RGB float tensor (3, H, W), got {tuple(tensor.shape)} {tensor.dtype}")
        if min(tensor.shape[1:]) < 16:
            raise ValueError(f"{role} is {tensor.shape[2]}x{tensor.shape[1]} px; need at least 16 px on each side")
        try:
            loaded.append(frame_photo(tensor.to(torch.float32).cpu(), resolution, framing, gains=gains))
        except ValueError as error:
            raise ValueError(f"{role}: {error}") from None
    return loaded


def _check_framing(photos: list[PhotoInput], framing: Framing) -> None:
    """The framing against each photo's size (headers only): refused before the model loads."""
    for photo in photos:
        if isinstance(photo, (str, os.PathLike)):
            try:
                width, height = image_size(photo)
            except MaterialError:
                continue  # said with its context when the photo is loaded
        elif isinstance(photo, Tensor) and photo.ndim == 3:
            height, width = photo.shape[-2:]
        else:
            continue
        name = photo if isinstance(photo, (str, os.PathLike)) else None
        if framing.crop is not None:
            pixel_box(framing.crop, width, height, "crop", name)
        if framing.corners is not None:
            pixel_corners(framing.corners, width, height, name)
        if framing.white_balance not in (None, AUTO):
            pixel_box(framing.white_balance, width, height, "white balance patch", name)


def _check_resolution(model: Any, resolution: int) -> None:
    multiple = model.unet.config.size_multiple if hasattr(model, "unet") else 1
    if isinstance(resolution, bool) or not isinstance(resolution, int) or not MIN_RESOLUTION <= resolution <= MAX_RESOLUTION \
            or resolution % multiple:
        raise ValueError(
            f"resolution must be an integer in {MIN_RESOLUTION}..{MAX_RESOLUTION} and a multiple of {multiple} "
            f"for this network, got {resolution!r}"
        )


#: a guided capture's default size over the model's own: sampled at the model's size, refined to this
#: (benchmarks/README.md, "Quality versus time": at 256² the refined default scores better than the
#: 128² default enlarged, in a fraction of its time)
REFINE_FACTOR = 2


def capture_sizes(settings: CaptureSettings, model: Any) -> tuple[int, int]:
    """(the maps' size, the size the network samples at) of a capture with `model`.

    Given sizes are kept. By default a guided capture (photo guidance on) writes REFINE_FACTOR
    times the model's own size (`default_resolution`), sampled at the model's own and refined
    (`matview.capture.refine`); an unguided one writes and samples at the model's own. A given
    resolution above the model's own size and at most REFINE_FACTOR times it is sampled at the
    model's own size when guided or finished at full size (`finish_steps`); others are sampled
    at their own size (tiled above `--tile`).
    """
    own = default_resolution(model)
    guided = bool(settings.photo_guidance) and settings.variant.conditional
    finished = not settings.photo_guidance and settings.finish_steps > 0
    resolution = settings.resolution or (REFINE_FACTOR * own if guided else own)
    sample_size = settings.sample_resolution
    if sample_size is None:
        sample_size = own if (guided or finished) and own < resolution <= REFINE_FACTOR * own else resolution
    if sample_size > resolution:
        raise ValueError(f"sample_resolution {sample_size} is above the capture's resolution {resolution}: "
                         "the network samples at most at the capture's size")
    return resolution, sample_size


def default_tile(model: Any) -> int:
    """Window of tiled diffusion for `model`: twice its own size (`default_resolution`)."""
    return 2 * default_resolution(model)


def denoiser_overlap(window: int, overlap: int | None) -> int:
    return window // 4 if overlap is None else int(overlap)


def _tile_window(model: Any, resolution: int, tile: int | None) -> int:
    """The window tiled diffusion uses at `resolution` (0: untiled)."""
    if tile is None:
        tile = default_tile(model)
        return tile if resolution > tile else 0
    if isinstance(tile, bool) or not isinstance(tile, int) or tile < 0:
        raise ValueError(f"tile must be a window size in pixels (0: untiled), got {tile!r}")
    return tile if 0 < tile < resolution else 0


# replicates per network call in the previewed first pass: the first alone (measured, 10
# replicates of 128²: first preview 0.18-0.24 s alone against 0.34-0.41 s in pairs), then
# growing calls, which cost less per replicate
PREVIEW_CHUNKS = (1, 2, 3, 4)


def capture(
    photos: PhotoInput | Sequence[PhotoInput] | None,
    settings: CaptureSettings | None = None,
    *,
    model: Any = None,
    null_model: Any = None,
    callback: Callable[[dict[str, Any]], None] | None = None,
    preview: Callable[[dict[str, Any]], None] | None = None,
    progress: bool = True,
    out: str | os.PathLike | None = None,
    on_warning: Callable[[str], None] | None = None,
    **changes: Any,
) -> CaptureResult:
    """Sample ranked replicate SVBRDFs for one capture.

    photos: a path or a linear (3, H, W) tensor, or a list of them (flash-no-flash: flash
        first, then no-flash); none for the unconditional variant.
    settings: what to do (`matview.core.settings.CaptureSettings`, each field documented
        there: variant, seeds / num_seeds, steps, sampler, camera_distance, resolution, tiling,
        ranking, batch size and memory, device, precision, guidance, photo guidance, format);
        default `CAPTURE`. `changes` are fields of it to change (`capture(photo, num_seeds=4)`).
    model: a MatviewModel, a checkpoint name/path, or None for the embedded default of the
        variant (an untrained small network, with a warning, while none is installed).
        A given model is moved to the settings' device (default cuda if available, else cpu;
        on CPU the process keeps freed large blocks for reuse, `keep_large_allocations`).
    null_model: the unconditional backbone for classifier-free guidance (model, name or path;
        default the embedded unconditional model).
    callback: called per sampler step with {"i", "sigma", "x", "denoised" (model space,
        the batch's x0 estimates), "seeds" (the batch's seeds), "batch", "num_batches", "steps"}.
    preview: called during the first network pass (first step, first batch) each time a
        network chunk of replicates is ready, with {"seeds", "denoised" (their x0 estimates,
        model space, before photo guidance)}: a live view shows them before the step ends.
        Not called for tiled or classifier-free-guided captures.
    progress: tqdm progress bar on stderr.
    out: folder to write replicates and ranking.json to (see `write_capture`), in the settings' format.
    on_warning: receives capture's warnings (e.g. an app's log) instead of `warnings.warn`.

    Replicates do not depend on the batch size. A tiled capture (`tile`) fits `max_memory`
    (`plan_tiled_batches`); the ranking after sampling works a replicate at a time at large
    sizes; measured, the whole run stays within the budget plus ~0.5 GiB for the process
    itself (benchmarks/README.md). The result's `settings` record is the resolved settings'
    `to_dict()` (resolution, batch size, tile, seeds, device and precision as used) plus the
    model's label and schedule.

    The stages, in order: `_check_inputs` (everything refused before a model loads),
    `_prepare` (model, precision, sizes, framed photos, flash geometry, condition, batches and
    the denoiser), `_sample` (the sampler per batch, then, below the capture's size, the refinement
    or the finishing steps at full size),
    `_rank` (`rank_replicates`, the ranking step) and `_write` (the result and its folder).
    """
    settings = (CAPTURE if settings is None else settings).replace(**changes)
    checked = _check_inputs(photos, settings, out)
    prepared = _prepare(checked, settings, model=model, null_model=null_model, on_warning=on_warning)
    replicates = _sample(prepared, checked, settings, callback=callback, preview=preview, progress=progress)
    ranked = _rank(replicates, prepared, checked, settings)
    return _write(replicates, ranked, prepared, checked, settings, out)


@dataclass(frozen=True)
class _CheckedInputs:
    """What the check stage of `capture` resolved: the photos as a list (paths or (3, H, W)
    tensors), the seeds, the framing, the sampler function and the learned ranker (None
    unless `ranking` is learned)."""

    photos: list[PhotoInput]
    seeds: list[int]
    framing: Framing
    sampler: Callable[..., Tensor]
    learned_ranker: Any


def _check_inputs(photos: PhotoInput | Sequence[PhotoInput] | None, settings: CaptureSettings,
                  out: str | os.PathLike | None) -> _CheckedInputs:
    """The check stage: what `capture` refuses before a model loads (the ranker, the photo
    count, the sampler's name, the output folder, the framing against each photo's size)."""
    learned_ranker = resolve_ranker(settings.ranking, settings.ranker)
    photo_list = _as_photo_list(photos)
    settings.variant.check_photo_count(len(photo_list))
    sampler = get_sampler(settings.sampler)
    seeds = settings.seed_list
    if out is not None:
        check_capture_output(out, seeds)
    framing = Framing.of(settings)
    _check_framing(photo_list, framing)
    return _CheckedInputs(photo_list, seeds, framing, sampler, learned_ranker)


@dataclass(frozen=True)
class _Prepared:
    """What the prepare stage of `capture` resolved, for sampling, ranking and the record.

    network on `device` with its `label`; dtype: the autocast dtype (None: fp32). resolution S
    (the maps') and sample_size s (the network's); sigmas (steps + 1,) descending. framed: the
    photos framed at S, inputs their linear (3, S, S) images; flash: the flash geometry (None
    without a single flash photo), camera_distance the distance used (the flash's where
    estimated). condition: the model-space (k, s, s) condition, None when unconditional; cond:
    it as (1, k, s, s) on `device`. window: tiled diffusion's window (0: untiled); batch_size
    replicates a batch, windows_per_call windows a network call when tiled. previewed: the
    network's denoiser that previews its next call; model_denoiser: the chain without photo
    guidance (the denoising-consistency feature); denoiser: what the sampler calls;
    circular_networks: the networks that wrap around for an untiled tileable capture.
    """

    network: Any
    label: str
    device: torch.device
    dtype: torch.dtype | None
    resolution: int
    sample_size: int
    sigmas: Tensor
    framed: list[FramedPhoto]
    inputs: list[Tensor]
    flash: FlashGeometry | None
    camera_distance: float
    condition: Tensor | None
    cond: Tensor | None
    window: int
    batch_size: int
    windows_per_call: int | None
    previewed: PreviewDenoiser
    model_denoiser: Callable[..., Tensor]
    denoiser: Callable[..., Tensor]
    circular_networks: list[Any]


def _prepare(checked: _CheckedInputs, settings: CaptureSettings, *, model: Any, null_model: Any,
             on_warning: Callable[[str], None] | None) -> _Prepared:
    """The prepare stage: the model on its device at its precision, the sizes and σ schedule,
    the photos framed at the capture's size, the flash geometry, the condition, the batches
    and the denoiser chain (guidance, tiling, photo guidance)."""
    device = resolve_device(settings.device)
    dtype = autocast_dtype(settings.precision, device, per_item=runs_per_item(settings.photo_guidance, device))
    network, label = resolve_model(model, settings.variant, on_warning)
    network = network.to(device)
    if device.type == "cpu":
        keep_large_allocations()
    resolution, sample_size = capture_sizes(settings, network)
    _check_resolution(network, resolution)
    _check_resolution(network, sample_size)
    sigmas = sampler_sigmas(network, settings.steps)
    framed = _load_photos(checked.photos, settings.variant, resolution, checked.framing)
    inputs = [photo.photo for photo in framed]
    sampled_inputs = [resize(photo, sample_size) for photo in inputs]  # as is at the same size
    flash = flash_geometry_of(settings, checked.photos, framed)
    camera_distance = settings.camera_distance if flash is None else flash.camera_distance
    condition = _condition(settings, sampled_inputs, camera_distance, flash)
    window, batch_size, windows_per_call = _plan_batches(settings, network, sample_size, len(checked.seeds), device)
    previewed, model_denoiser, denoiser, circular = _denoisers(settings, network, device, dtype, null_model, window,
                                                               windows_per_call, sampled_inputs, camera_distance, flash)
    return _Prepared(network=network, label=label, device=device, dtype=dtype, resolution=resolution,
                     sample_size=sample_size, sigmas=sigmas, framed=framed, inputs=inputs, flash=flash,
                     camera_distance=camera_distance, condition=condition,
                     cond=None if condition is None else condition[None].to(device), window=window,
                     batch_size=batch_size, windows_per_call=windows_per_call, previewed=previewed,
                     model_denoiser=model_denoiser, denoiser=denoiser, circular_networks=circular)


def _condition(settings: CaptureSettings, photos: list[Tensor], camera_distance: float,
               flash: FlashGeometry | None) -> Tensor | None:
    """The model-space condition (k, s, s) of the linear (3, s, s) photos (None when
    unconditional), re-shaded to the paper's flash when asked, cross-faded when tileable."""
    condition = build_condition(settings.variant, photos, camera_distance=camera_distance,
                                normalize_exposure=settings.variant.normalizes_exposure,
                                flash=flash if settings.reshade_condition else None)
    if settings.tileable and condition is not None:
        condition = tileable_condition(condition)
    return condition


def _plan_batches(settings: CaptureSettings, network: Any, sample_size: int, count: int,
                  device: torch.device) -> tuple[int, int, int | None]:
    """(tiled diffusion's window, 0 untiled; replicates a batch; windows a network call, None
    untiled) for `count` replicates sampled at `sample_size`: the settings' batch size, else
    what fits the memory."""
    window = _tile_window(network, sample_size, settings.tile)
    batch_size, windows_per_call = settings.batch_size, None
    if window:
        _check_resolution(network, window)
        batch_size, windows_per_call = plan_tiled_batches(network, sample_size, window, count, device,
                                                          batch_size=batch_size, guided=bool(settings.photo_guidance),
                                                          memory=settings.max_memory)
    elif batch_size is None:
        batch_size = auto_batch_size(network, sample_size, count, device)
    return window, batch_size, windows_per_call


def _denoisers(settings: CaptureSettings, network: Any, device: torch.device, dtype: torch.dtype | None,
               null_model: Any, window: int, windows_per_call: int | None, photos: list[Tensor],
               camera_distance: float, flash: FlashGeometry | None) -> tuple[PreviewDenoiser, Callable, Callable, list]:
    """(the network's previewing denoiser, the chain without photo guidance, the chain the
    sampler calls, the networks in it): v-denoiser → classifier-free guidance against the
    backbone (guidance_scale ≠ 1) → tiled windows → photo guidance towards the linear
    (3, s, s) `photos` (photo_guidance > 0). Every network runs under the autocast `dtype`."""
    per_item = runs_per_item(settings.photo_guidance, device)
    previewed = PreviewDenoiser(VDenoiser.for_model(_AutocastModel(network, device, dtype, per_item=per_item),
                                                    network.schedule))
    denoiser = previewed
    networks = [network]
    if settings.guidance_scale != 1.0:
        backbone = _resolve_null_model(null_model).to(device)
        networks.append(backbone)
        null_denoiser = VDenoiser.for_model(_AutocastModel(backbone, device, dtype, per_item=per_item),
                                            network.schedule)
        denoiser = GuidedDenoiser(denoiser, null_denoiser, settings.guidance_scale)
    if window:
        denoiser = TiledDenoiser(denoiser, window, settings.tile_overlap, batch_size=windows_per_call,
                                 wrap=settings.tileable)
    model_denoiser = denoiser  # without photo guidance: the denoising-consistency feature
    if settings.photo_guidance:
        targets = [photo.to(device) for photo in photos]
        denoiser = PhotoConsistentDenoiser(denoiser, targets, settings.variant, camera_distance=camera_distance,
                                           strength=settings.photo_guidance, iterations=settings.iterations,
                                           warm_start=settings.photo_guidance_warm_start,
                                           fit_exposure=settings.fit_exposure, periodic=settings.tileable, flash=flash)
    return previewed, model_denoiser, denoiser, networks


def _sample(prepared: _Prepared, checked: _CheckedInputs, settings: CaptureSettings, *,
            callback: Callable[[dict[str, Any]], None] | None, preview: Callable[[dict[str, Any]], None] | None,
            progress: bool) -> Tensor:
    """The sample stage: (N, 10, S, S) float32 SVBRDF maps on the CPU, one per seed in the
    seeds' order, sampled batch by batch at s × s and, below the capture's size S, finished at
    full size when unguided (`_finish`), else enlarged and fitted to the photos
    (`matview.capture.refine`; enlarged only for a tiled unguided sample). A callback or preview that raises
    (a cancelled run) stops it there."""
    seeds, size, steps = checked.seeds, prepared.sample_size, settings.steps
    batches = [seeds[start : start + prepared.batch_size] for start in range(0, len(seeds), prepared.batch_size)]
    finish = _finish_steps(prepared, settings)
    bar = tqdm(total=(steps + finish) * len(batches), desc=f"capture {settings.variant}", unit="step",
               disable=not progress, leave=False)
    replicates = torch.empty(len(seeds), 10, size, size)  # filled batch by batch, never copied
    noises = []
    try:
        for index, batch_seeds in enumerate(batches):
            on_step = _step_callback(bar, callback, batch_seeds, index, len(batches), steps)
            if preview is not None and index == 0 and not prepared.window and settings.guidance_scale == 1.0:
                _arm_preview(prepared.previewed, preview, batch_seeds)
            first = index * prepared.batch_size
            noises.append(_sample_batch(prepared, checked.sampler, batch_seeds, on_step, settings.tileable,
                                        out=replicates[first : first + len(batch_seeds)]))
        if finish:
            replicates = _finish(prepared, checked.sampler, settings, replicates, batches, noises, finish,
                                 on_step=lambda event: bar.update(1))
    finally:
        bar.close()
    if not finish and size != prepared.resolution:
        replicates = refine(replicates.to(prepared.device), [photo.to(prepared.device) for photo in prepared.inputs],
                            settings.variant, iterations=settings.refine_iterations, strength=settings.photo_guidance,
                            camera_distance=prepared.camera_distance, flash=prepared.flash,
                            periodic=settings.tileable).cpu()
    if prepared.device.type == "cpu":
        release_free_memory()
    return replicates


def _step_callback(bar: tqdm, callback: Callable[[dict[str, Any]], None] | None, seeds: list[int], index: int,
                   num_batches: int, steps: int) -> Callable[[dict[str, Any]], None]:
    """The sampler's callback for batch `index`: advances the bar, then passes each step's
    event to `callback` with the batch's "seeds", "batch", "num_batches" and "steps"."""
    def on_step(event: dict[str, Any]) -> None:
        bar.update(1)
        if callback is not None:
            callback({**event, "seeds": list(seeds), "batch": index, "num_batches": num_batches, "steps": steps})
    return on_step


def _arm_preview(previewed: PreviewDenoiser, preview: Callable[[dict[str, Any]], None], seeds: list[int]) -> None:
    """Have the network's next call (the first step of the batch of `seeds`) report each chunk
    of PREVIEW_CHUNKS replicates to `preview` as {"seeds", "denoised" (B, 10, s, s) x0}."""
    def on_chunk(start: int, stop: int, x0: Tensor) -> None:
        preview({"seeds": list(seeds[start:stop]), "denoised": x0})
    previewed.preview_next(PREVIEW_CHUNKS, on_chunk)


def _sample_batch(prepared: _Prepared, sampler: Callable[..., Tensor], seeds: list[int],
                  on_step: Callable[[dict[str, Any]], None], tileable: bool, *, out: Tensor) -> SeedNoise:
    """One batch of the sample stage into `out` (B, 10, s, s): noise from each seed's own
    generator, scaled to σ_max, sampled with the prepared denoiser and condition (the networks
    wrapping around for an untiled tileable capture), mapped out of model space. Returns the
    batch's noise, its streams where sampling left them (`_finish` continues them)."""
    noise = SeedNoise(seeds, device=prepared.device)
    x = noise((10, prepared.sample_size, prepared.sample_size)) * prepared.sigmas[0].item()
    with torch.inference_mode(), contextlib.ExitStack() as padding:
        for net in (prepared.circular_networks if tileable and not prepared.window else []):
            padding.enter_context(circular_padding(net))
        out[:] = from_model_space(sampler(prepared.denoiser, x, prepared.sigmas, noise=noise, callback=on_step,
                                          cond=prepared.cond).float().cpu())
    return noise


def _finish_steps(prepared: _Prepared, settings: CaptureSettings) -> int:
    """How many of the last sampler steps an unguided capture sampled below its size runs
    again at full size (0: none, the replicates are only enlarged): `finish_steps`, at most
    `steps`, for an untiled capture without photo guidance."""
    if prepared.sample_size == prepared.resolution or settings.photo_guidance or prepared.window:
        return 0
    return min(settings.finish_steps, settings.steps)


def _finish(prepared: _Prepared, sampler: Callable[..., Tensor], settings: CaptureSettings, replicates: Tensor,
            batches: list[list[int]], noises: list[SeedNoise], steps: int, *,
            on_step: Callable[[dict[str, Any]], None]) -> Tensor:
    """The end of an unguided capture sampled at s × s below its size S: each replicate
    (N, 10, s, s) enlarged to S × S (`refine.enlarged`), noised to the σ of its last `steps`
    sampler steps with its own seed's noise stream (continued from its sampling, so a replicate
    does not depend on the batch), and those steps sampled at full size, conditioned on the
    photos at S × S → (N, 10, S, S) on the CPU. The network then works at the scale it was
    trained at for the structure and at full size only for the detail (benchmarks/README.md,
    "Quality versus time"). `on_step` gets the sampler's events (the progress bar); the capture's
    callback does not: a run can be cancelled before this stage, not during it."""
    size = prepared.resolution
    condition = _condition(settings, prepared.inputs, prepared.camera_distance, prepared.flash)
    cond = None if condition is None else condition[None].to(prepared.device)
    sigmas = prepared.sigmas[-(steps + 1):]
    finished = torch.empty(len(replicates), 10, size, size)
    first = 0
    for batch_seeds, noise in zip(batches, noises):
        start = enlarged(replicates[first : first + len(batch_seeds)].to(prepared.device), size,
                         periodic=settings.tileable)
        x = to_model_space(start) + noise((10, size, size)) * sigmas[0].item()
        with torch.inference_mode(), contextlib.ExitStack() as padding:
            for net in (prepared.circular_networks if settings.tileable else []):
                padding.enter_context(circular_padding(net))
            finished[first : first + len(batch_seeds)] = from_model_space(
                sampler(prepared.model_denoiser, x, sigmas, noise=noise, cond=cond, callback=on_step).float().cpu())
        first += len(batch_seeds)
    return finished


def _rank(replicates: Tensor, prepared: _Prepared, checked: _CheckedInputs, settings: CaptureSettings) -> Ranking:
    """The rank stage: `rank_replicates` of the (N, 10, S, S) maps against the framed photos,
    at the capture's camera distance and flash, with the denoising-consistency feature."""
    return rank_replicates(replicates.to(prepared.device), prepared.inputs, settings,
                           camera_distance=prepared.camera_distance, flash=prepared.flash,
                           learned=checked.learned_ranker, denoiser=prepared.model_denoiser,
                           condition=prepared.condition)


def _write(replicates: Tensor, ranked: Ranking, prepared: _Prepared, checked: _CheckedInputs,
           settings: CaptureSettings, out: str | os.PathLike | None) -> CaptureResult:
    """The write stage: the CaptureResult with its settings record (the settings as used,
    the model's label and schedule, the flash, the framing), written to `out` when given."""
    result = CaptureResult(
        replicates=replicates,
        seeds=checked.seeds,
        render_errors=ranked.render_errors,
        ranks=ranked.ranks,
        inputs=prepared.inputs,
        variant=settings.variant,
        condition=prepared.condition,
        features=ranked.features,
        flash=prepared.flash,
        settings=_record(prepared, checked, settings),
    )
    if out is not None:
        write_capture(result, out, format=settings.format)
    return result


def _record(prepared: _Prepared, checked: _CheckedInputs, settings: CaptureSettings) -> dict[str, Any]:
    """The capture's settings record: `to_dict()` of the settings as used (seeds, camera
    distance, sizes, batch size, tile, device, precision resolved) plus model, schedule, flash
    and, when framed, each photo's framing."""
    window = prepared.window
    used = settings.replace(
        seeds=tuple(checked.seeds), camera_distance=prepared.camera_distance,
        photo_guidance_iterations=settings.iterations, num_seeds=len(checked.seeds), resolution=prepared.resolution,
        sample_resolution=prepared.sample_size, batch_size=prepared.batch_size, tile=window or None,
        tile_overlap=denoiser_overlap(window, settings.tile_overlap) if window else None,
        device=str(prepared.device), precision="fp32" if prepared.dtype is None else "bf16",
        finish_steps=_finish_steps(prepared, settings))
    return {
        **used.to_dict(),
        "model": prepared.label,
        "schedule": dict(prepared.network.schedule),
        "flash": None if prepared.flash is None else prepared.flash.to_dict(),
        **({"framing": [photo.record for photo in prepared.framed]} if checked.framing else {}),
    }


@dataclass(frozen=True)
class Ranking:
    """What the ranking step gives, per replicate in the order given: render_errors (N,) float32
    (NaN when unconditional), features {name: [N floats]} (`matview.capture.selection.FEATURES`)
    and ranks (N,) int64, 1 = preferred by the settings' `ranking`."""

    render_errors: Tensor
    features: dict[str, list[float]]
    ranks: Tensor


def rank_replicates(replicates: Tensor, inputs: Sequence[Tensor], settings: CaptureSettings, *,
                    camera_distance: float | None = None, flash: FlashGeometry | None = None,
                    learned: Any = None, denoiser: Callable[..., Tensor] | None = None,
                    condition: Tensor | None = None, errors: Tensor | Sequence[float] | None = None) -> Ranking:
    """The capture's ranking step: render errors (LPIPS under the capture lighting), the
    rankers' features and the ranks by `settings.ranking` (`matview.capture.selection`).

    replicates (N, 10, H, W) SVBRDF maps; inputs the linear (3, H, W) photos at H × W, framed as
    the capture frames them; camera_distance (default the settings') and flash as the capture
    used; learned: the resolved ranker of the learned ranking (default resolved from the
    settings); denoiser and condition feed the denoising-consistency feature (without them it
    is 0). errors: render errors already measured (N,), used instead of measuring them.
    """
    variant = settings.variant
    camera_distance = settings.camera_distance if camera_distance is None else camera_distance
    if learned is None:
        learned = resolve_ranker(settings.ranking, settings.ranker)
    if errors is not None:
        errors = torch.as_tensor(errors, dtype=torch.float32).reshape(-1).cpu()
    elif not variant.conditional:
        errors = torch.full((replicates.shape[0],), float("nan"))
    else:
        errors = render_errors(replicates, inputs, variant, camera_distance=camera_distance,
                               fit_exposure=settings.fit_exposure, flash=flash)
    with torch.inference_mode():
        features = replicate_features(replicates, inputs, variant, render_errors=errors,
                                      camera_distance=camera_distance, denoiser=denoiser, condition=condition,
                                      flash=flash)
    return Ranking(render_errors=errors, features=features, ranks=rank_errors(ranking_keys(features, settings.ranking, learned)))


def rank_maps(replicates: Tensor, photos: PhotoInput | Sequence[PhotoInput], settings: CaptureSettings, *,
              errors: Tensor | Sequence[float] | None = None) -> Ranking:
    """`rank_replicates` for maps that did not come out of `capture` (the explorer's cancelled
    or interrupted run): the photos loaded and framed at the maps' size and the flash geometry
    found as `capture` does, then the capture's ranking step. errors: as `rank_replicates`."""
    photo_list = _as_photo_list(photos)
    framed = _load_photos(photo_list, settings.variant, replicates.shape[-1], Framing.of(settings))
    flash = flash_geometry_of(settings, photo_list, framed)
    camera_distance = settings.camera_distance if flash is None else flash.camera_distance
    return rank_replicates(replicates, [photo.photo for photo in framed], settings, camera_distance=camera_distance,
                           flash=flash, errors=errors)


def flash_geometry_of(settings: CaptureSettings, photos: Sequence[PhotoInput],
                      framed: Sequence[FramedPhoto]) -> FlashGeometry | None:
    """The flash geometry a capture assumes (setting `flash_geometry`,
    `matview.capture.flash_geometry`): for the colocated variant, the paper's at the camera
    distance or the one estimated from the framed photo (with "estimate-fov", at the camera
    distance of the photo file's EXIF focal length where it has one); None for variants whose
    photo is not a single flash photo (their light is not this model's)."""
    variant = settings.variant
    if not (variant.has_flash and variant.photos_needed == 1):
        return None
    exif = None
    if settings.flash_geometry == "estimate-fov" and isinstance(photos[0], (str, os.PathLike)):
        from matview.core.io import focal_length_35mm

        exif = exif_camera_distance(focal_length_35mm(photos[0]), framed[0].record)
    return resolve_flash(settings.flash_geometry, framed[0].photo, settings.camera_distance, exif_distance=exif)


def _signature() -> inspect.Signature:
    """capture's signature as `inspect` and `help()` show it: every CaptureSettings field a
    keyword with its default (the `changes`), so the defaults read where they live."""
    base = inspect.signature(capture)
    fields = [inspect.Parameter(name, inspect.Parameter.KEYWORD_ONLY, default=getattr(CAPTURE, name),
                                annotation=CaptureSettings.__dataclass_fields__[name].type)
              for name in CaptureSettings.__dataclass_fields__]
    parameters = [p for p in base.parameters.values() if p.kind is not inspect.Parameter.VAR_KEYWORD]
    return base.replace(parameters=parameters + fields)


capture.__signature__ = _signature()
