"""Photo(s) in, ranked replicates out (DESIGN §1, §7).

`capture(photo)` loads the photo(s) at the model's resolution, builds the variant's condition,
samples one replicate per seed (each from its own generator, so a seed gives the same
replicate whatever the batch), converts them to SVBRDF maps, scores each by render error
(LPIPS against the photo under the capture lighting, `matview.capture.ranking`) and, with `out`,
writes `OUT/seed-NNNN/` (MatFusion layout) per replicate plus `OUT/ranking.json`.
"""

from __future__ import annotations

import contextlib
import inspect
import json
import math
import numbers
import os
import re
import shutil
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import Tensor
from tqdm.auto import tqdm

from matview.capture.baked_light import baked_light_row
from matview.capture.conditions import build_condition
from matview.capture.flash_geometry import FlashGeometry, exif_camera_distance
from matview.capture.flash_geometry import resolve as resolve_flash
from matview.capture.photo_guidance import GUIDANCE_BYTES_PER_PIXEL, GUIDANCE_PIXELS, PhotoConsistentDenoiser
from matview.capture.ranking import ranks as rank_errors
from matview.capture.ranking import render_errors
from matview.capture.selection import ranking_keys, replicate_features, resolve_ranker
from matview.capture.tileable import seam_ratios, tileable_condition
from matview.core import variants
from matview.core.geometry import DEFAULT_CAMERA_DISTANCE
from matview.core.framing import AUTO, FramedPhoto, Framing, frame_photo, pixel_box, pixel_corners
from matview.core.io import MaterialError, atomic_path, check_replaceable_folder, check_writable, image_size, remove_stale_temporaries, write_text_atomic
from matview.core.maps import from_model_space
from matview.core.materials import check_replaceable, foreign_files, save_material
from matview.core.settings import CAPTURE, PRECISIONS, CaptureSettings
from matview.core.variants import Variant
from matview.diffusion import models
from matview.diffusion.denoiser import GuidedDenoiser, PreviewDenoiser, VDenoiser
from matview.diffusion.models import MAX_RESOLUTION, MIN_RESOLUTION, recorded_resolution
from matview.diffusion.network import circular_padding, keep_large_allocations, release_free_memory
from matview.diffusion.samplers import SeedNoise, get_sampler
from matview.diffusion.schedule import sampler_sigmas
from matview.diffusion.tiled import TiledDenoiser

DEFAULT_MODELS = {name: f"small-{name}" for name in variants.NAMES}
DEFAULT_RESOLUTION = 256
MAX_WINDOWS_PER_CALL = 256  # tiled diffusion: windows (times replicates) per network call, memory permitting
RANKING_FILE = "ranking.json"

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


def seed_folder_name(seed: int) -> str:
    """Folder of a replicate in a capture output: seed-0007."""
    return f"seed-{int(seed):04d}"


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


def resolve_device(device: str | torch.device | None) -> torch.device:
    """The device capture runs on: the given one, else cuda when available, else cpu."""
    return torch.device(device if device is not None else ("cuda" if torch.cuda.is_available() else "cpu"))


def resolve_model(model: Any, variant: Variant, warn: Callable[[str], None] | None = None) -> tuple[Any, str]:
    """(MatviewModel for `variant`, a label for it): the given one, one loaded by name/path,
    the embedded default, or (no embedded default yet) an untrained small preset with a warning
    (to `warn`, else `warnings.warn`)."""
    label = str(model) if isinstance(model, (str, os.PathLike)) else "given model"
    if model is None:
        label = DEFAULT_MODELS[variant.name]
        name = DEFAULT_MODELS[variant.name]
        if name in models.available():
            model = models.load(name)
        else:
            message = (f"no embedded {variant} model ({name!r}) is installed: using a freshly built, UNTRAINED "
                       "'small' network, whose replicates are noise-like; pass model=NAME|PATH (--model) for real results")
            if warn is not None:
                warn(message)
            else:
                warnings.warn(message, stacklevel=3)
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(0)
                model = models.build("small", variant)
            label = "untrained small preset"
    elif isinstance(model, (str, os.PathLike)):
        model = models.load(model)
    model_variant = getattr(model, "variant", None)
    if model_variant != variant:
        takes = ""
        if isinstance(model_variant, variants.Variant):
            wanted = " and ".join(variant.photo_roles) or "no photo"
            given = " and ".join(model_variant.photo_roles) or "no photo"
            takes = f" ({label} takes {given}; this capture gives {wanted})"
        model_variant = getattr(model_variant, "name", model_variant)
        raise ValueError(
            f"the model is a {model_variant!r} model but the capture asks for variant {variant.name!r}{takes}; "
            f"pass --variant {model_variant} or a {variant} model"
        )
    return model.eval(), label


def _resolve_null_model(model: Any):
    """The unconditional backbone for guidance: the given model, a name/path, or the embedded one."""
    if model is None:
        name = DEFAULT_MODELS[variants.UNCONDITIONAL.name]
        if name not in models.available():
            raise ValueError(f"guidance needs an unconditional backbone: no embedded {name!r}; pass null_model=NAME|PATH (--null-model)")
        model = name
    if isinstance(model, (str, os.PathLike)):
        model = models.load(model)
    if getattr(getattr(model, "variant", None), "conditional", True):
        found = getattr(model, "variant", None)
        raise ValueError(f"the guidance null model must be unconditional, got a {getattr(found, 'name', found)!r} model")
    return model.eval()


def default_resolution(model: Any) -> int:
    """The replicate size captures with `model` default to: the resolution its provenance
    records (`models.recorded_resolution`: set at export, else the training resolution),
    else DEFAULT_RESOLUTION."""
    return recorded_resolution(getattr(model, "provenance", {}) or {}) or DEFAULT_RESOLUTION


def _check_resolution(model: Any, resolution: int) -> None:
    multiple = model.unet.config.size_multiple if hasattr(model, "unet") else 1
    if isinstance(resolution, bool) or not isinstance(resolution, int) or not MIN_RESOLUTION <= resolution <= MAX_RESOLUTION \
            or resolution % multiple:
        raise ValueError(
            f"resolution must be an integer in {MIN_RESOLUTION}..{MAX_RESOLUTION} and a multiple of {multiple} "
            f"for this network, got {resolution!r}"
        )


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


def activation_bytes(model: Any, size: int) -> int:
    """Rough bytes of network activations for one size² input: 40 live feature maps of the
    widest full-resolution level."""
    config = model.unet.config if hasattr(model, "unet") else None
    widths = config.widths if config else (128,)
    top = size // (config.patch_size if config else 1)
    return 40 * max(widths[0] * top**2, widths[-1] * (top // 2 ** (len(widths) - 1)) ** 2) * 4


def available_memory(device: torch.device) -> int:
    """Bytes free on `device` (CUDA: the allocator's view; CPU: available physical pages)."""
    if device.type == "cuda":
        return torch.cuda.mem_get_info(device)[0]
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return 8 << 30


def auto_batch_size(model: Any, resolution: int, num_seeds: int, device: torch.device) -> int:
    """Replicates per sampler batch: all of them unless the activations would not fit in
    about a quarter of the free memory (`activation_bytes` per replicate)."""
    return max(1, min(num_seeds, int(available_memory(device) // 4 // activation_bytes(model, resolution))))


# Full-resolution stacks of 10 maps a tiled capture holds per replicate while it samples (the
# state, the x0 estimate, the sampler's step and noise, the windows' blend sum and result, the
# condition's crops; measured, benchmarks/README.md), and what photo guidance adds
TILED_STATE_STACKS = 8
GUIDED_STATE_STACKS = 3


def plan_tiled_batches(model: Any, resolution: int, window: int, num_seeds: int, device: torch.device, *,
                       batch_size: int | None = None, guided: bool = False, memory: int | None = None) -> tuple[int, int]:
    """(replicates per sampler batch, windows per replicate per network call) of a tiled capture
    that fits in `memory` bytes (default: half the available memory): the finished replicates
    (one full-resolution map stack each, kept for the ranking), a batch's full-resolution maps
    (TILED_STATE_STACKS, + GUIDED_STATE_STACKS and one guidance chunk when guided) and the
    network's windows (`activation_bytes`), at least one replicate and one window a replicate
    per call. A given batch_size is kept and only the windows per call fit to it."""
    per_window = activation_bytes(model, window)
    stack = 10 * resolution**2 * 4
    per_replicate = (TILED_STATE_STACKS + (GUIDED_STATE_STACKS if guided else 0)) * stack
    budget = (available_memory(device) // 2 if memory is None else int(memory)) - num_seeds * stack
    if guided:
        budget -= GUIDANCE_PIXELS * GUIDANCE_BYTES_PER_PIXEL
    if batch_size is None:
        batch_size = max(1, min(num_seeds, budget // (per_replicate + per_window)))
    windows = (budget - batch_size * per_replicate) // (batch_size * per_window)
    return int(batch_size), int(max(1, min(windows, MAX_WINDOWS_PER_CALL // batch_size)))


def autocast_dtype(precision: str, device: torch.device) -> torch.dtype | None:
    """The network's autocast type: "auto" is bf16 on CUDA and float32 (None) elsewhere."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")
    if precision == "bf16" or (precision == "auto" and device.type == "cuda"):
        return torch.bfloat16
    return None


# replicates per network call in the previewed first pass: the first alone (measured, 10
# replicates of 128²: first preview 0.18-0.24 s alone against 0.34-0.41 s in pairs), then
# growing calls, which cost less per replicate
PREVIEW_CHUNKS = (1, 2, 3, 4)


class _AutocastModel:
    """The network under autocast to `dtype` (None: as is); the sampler's arithmetic stays float32.

    per_item: run the network on one batch item at a time. Batched convolutions round
    differently from single ones (~1e-6), and photo guidance's Adam steps amplify that to
    visible differences (measured before: up to 57/255 in diffuse and 40/255 in specular between
    a seed captured alone and in a batch of 3, `photo_guidance`); one item a call gives each
    replicate the same arithmetic whatever the batch, the preview's chunks or the tiled windows
    a call holds. On this CPU it costs nothing (6 guided 128² replicates: 7.1-7.8 s one at a
    time, 7.3-8.1 s in one batch)."""

    def __init__(self, model: Any, device: torch.device, dtype: torch.dtype | None, *, per_item: bool = False) -> None:
        self.model, self.device, self.dtype, self.per_item = model, device, dtype, per_item

    def __call__(self, y: Tensor, t: Tensor, cond: Tensor | None) -> Tensor:
        if not self.per_item or len(y) == 1:
            return self._network(y, t, cond)
        t = torch.as_tensor(t, device=y.device).expand(len(y))
        per_item_cond = cond is not None and cond.shape[0] == len(y)
        return torch.cat([self._network(y[i : i + 1], t[i : i + 1], cond[i : i + 1] if per_item_cond else cond)
                          for i in range(len(y))])

    def _network(self, y: Tensor, t: Tensor, cond: Tensor | None) -> Tensor:
        if self.dtype is not None:
            with torch.autocast(self.device.type, dtype=self.dtype):
                return self.model(y, t, cond).float()
        return self.model(y, t, cond)


def write_capture(result: CaptureResult, out: str | os.PathLike, *, format: str = "png") -> Path:
    """Write `OUT/seed-NNNN/` (MatFusion layout) per replicate and `OUT/ranking.json` as one
    atomic replacement of OUT: the new capture is written into a temporary sibling folder that
    then takes OUT's place in one exchange, so OUT always holds either the earlier capture or
    this one, whole. Everything else in OUT is carried over (hard links): the user's files and
    folders, and the earlier capture's seed folders that hold files of the user's. The earlier
    capture's other seed folders and ranking go. Refusals (`check_capture_output`) come before
    anything is written. Returns OUT."""
    out = check_capture_output(out, result.seeds)
    earlier = _earlier_seed_folders(out)
    current = {seed_folder_name(seed) for seed in result.seeds}
    with atomic_path(out, folder=True) as staging:
        for seed, maps in zip(result.seeds, result.replicates):
            save_material(maps, staging / seed_folder_name(seed), format=format)
        write_text_atomic(staging / RANKING_FILE, json.dumps(result.ranking(), indent=2) + "\n")
        for entry in sorted(out.iterdir()) if out.is_dir() else []:
            replaced = entry.name in (RANKING_FILE, *current) or _CAPTURE_TEMPORARY.match(entry.name)
            dropped = entry.name in earlier and entry.is_dir() and not entry.is_symlink() and not foreign_files(entry)
            if not replaced and not dropped:
                _link_copy(entry, staging / entry.name)
    result.out = out
    return out


# Temporaries of seed folders and rankings (this version's and earlier ones'), never carried over.
_CAPTURE_TEMPORARY = re.compile(r"^\.(seed-\d+|ranking)\.(.*\.)?(tmp|old)")


def check_capture_output(out: str | os.PathLike, seeds: Sequence[int]) -> Path:
    """The folder a capture of `seeds` will replace, checked before any work. MaterialError
    naming the problem if OUT is a file or lies under one, its parent cannot be written (a
    read-only disk, no permission), it is the working folder or holds it or a mount point, it holds a ranking.json that is not matview's, or one of
    this capture's seed folders holds other files. Clears what killed captures left behind.
    Returns OUT with symlinks resolved."""
    out = check_replaceable_folder(check_writable(os.path.realpath(out), folder=True))
    if out.is_dir():
        remove_stale_temporaries(out)
        _earlier_seed_folders(out)
        for seed in seeds:
            check_replaceable(out / seed_folder_name(seed))
    return out


RANKING_KEYS = {"seed", "render_error", "rank"}
OPTIONAL_RANKING_KEYS = {"features", "seams", "baked_light"}  # per replicate: what rankers choose by; tileable seams; baked light


def _earlier_seed_folders(out: Path) -> set[str]:
    """The seed folder names the ranking.json in OUT lists (none if OUT has none); MaterialError
    if that file is not a matview ranking, so it is never overwritten."""
    path = out / RANKING_FILE
    if not path.exists() and not path.is_symlink():
        return set()
    try:
        rows = json.loads(path.read_text(encoding="utf-8"))
        ours = isinstance(rows, list) and all(
            isinstance(row, dict) and RANKING_KEYS <= set(row) <= RANKING_KEYS | OPTIONAL_RANKING_KEYS
            and isinstance(row["seed"], int) and row["seed"] >= 0 for row in rows)
    except (OSError, ValueError, RecursionError):
        ours = False
    if not ours:
        raise MaterialError(f"{path}: not a matview ranking (a list of {{seed, render_error, rank}}); refusing to "
                            "overwrite it: move it away or choose another output folder (-o)")
    return {seed_folder_name(row["seed"]) for row in rows}


def _link_copy(source: Path, target: Path) -> None:
    """Hard-link `source` (a file, a symlink or a folder tree) at `target`, copying where a
    link cannot be made."""
    if source.is_symlink():
        os.symlink(os.readlink(source), target)
    elif source.is_dir():
        shutil.copytree(source, target, symlinks=True, copy_function=_link_or_copy)
    else:
        _link_or_copy(source, target)


def _link_or_copy(source: str | os.PathLike, target: str | os.PathLike) -> None:
    try:
        os.link(source, target)
    except OSError:
        shutil.copy2(source, target)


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
    """
    settings = (CAPTURE if settings is None else settings).replace(**changes)
    variant = settings.variant
    learned_ranker = resolve_ranker(settings.ranking, settings.ranker)
    photo_list = _as_photo_list(photos)
    variant.check_photo_count(len(photo_list))
    sample = get_sampler(settings.sampler)
    seed_list = settings.seed_list
    if out is not None:
        check_capture_output(out, seed_list)
    framing = Framing.of(settings)
    _check_framing(photo_list, framing)
    camera_distance, photo_guidance, tileable = settings.camera_distance, settings.photo_guidance, settings.tileable
    guidance_scale, fit_exposure, steps = settings.guidance_scale, settings.fit_exposure, settings.steps
    guidance_iterations, tile_overlap = settings.iterations, settings.tile_overlap
    batch_size, resolution = settings.batch_size, settings.resolution
    device = resolve_device(settings.device)
    network_dtype = autocast_dtype(settings.precision, device)
    network, model_label = resolve_model(model, variant, on_warning)
    network = network.to(device)
    if device.type == "cpu":
        keep_large_allocations()
    resolution = default_resolution(network) if resolution is None else resolution
    _check_resolution(network, resolution)
    sigmas = sampler_sigmas(network, steps)
    framed = _load_photos(photo_list, variant, resolution, framing)
    inputs = [photo.photo for photo in framed]
    flash = flash_geometry_of(settings, photo_list, framed)
    if flash is not None:
        camera_distance = flash.camera_distance
    condition = build_condition(variant, inputs, camera_distance=camera_distance,
                                normalize_exposure=variant.normalizes_exposure,
                                flash=flash if settings.reshade_condition else None)
    if tileable and condition is not None:
        condition = tileable_condition(condition)
    cond = None if condition is None else condition[None].to(device)
    window = _tile_window(network, resolution, settings.tile)
    if window:
        _check_resolution(network, window)
    if window:
        batch_size, windows_per_call = plan_tiled_batches(network, resolution, window, len(seed_list), device,
                                                          batch_size=batch_size, guided=bool(photo_guidance),
                                                          memory=settings.max_memory)
    elif batch_size is None:
        batch_size = auto_batch_size(network, resolution, len(seed_list), device)
    # photo guidance amplifies the ~1e-6 by which batched network calls round differently: one
    # replicate a call keeps guided replicates independent of the batch (`_AutocastModel`)
    per_item = bool(photo_guidance)
    previewed = PreviewDenoiser(VDenoiser.for_model(_AutocastModel(network, device, network_dtype, per_item=per_item),
                                                    network.schedule))
    denoiser = previewed
    circular_networks = [network]
    if guidance_scale != 1.0:
        backbone = _resolve_null_model(null_model).to(device)
        circular_networks.append(backbone)
        null_denoiser = VDenoiser.for_model(_AutocastModel(backbone, device, network_dtype, per_item=per_item),
                                            network.schedule)
        denoiser = GuidedDenoiser(denoiser, null_denoiser, guidance_scale)
    if window:
        denoiser = TiledDenoiser(denoiser, window, tile_overlap, batch_size=windows_per_call, wrap=tileable)
    model_denoiser = denoiser  # without photo guidance: the denoising-consistency feature
    if photo_guidance:
        targets = [photo.to(device) for photo in inputs]
        denoiser = PhotoConsistentDenoiser(denoiser, targets, variant,
                                           camera_distance=camera_distance, strength=photo_guidance,
                                           iterations=guidance_iterations, warm_start=settings.photo_guidance_warm_start,
                                           fit_exposure=fit_exposure, periodic=tileable, flash=flash)
    batches = [seed_list[start : start + batch_size] for start in range(0, len(seed_list), batch_size)]

    bar = tqdm(total=steps * len(batches), desc=f"capture {variant}", unit="step", disable=not progress, leave=False)
    replicates = torch.empty(len(seed_list), 10, resolution, resolution)  # filled batch by batch, never copied
    try:
        for index, batch_seeds in enumerate(batches):
            def on_step(event: dict[str, Any], batch_seeds=batch_seeds, index=index) -> None:
                bar.update(1)
                if callback is not None:
                    callback({**event, "seeds": list(batch_seeds), "batch": index, "num_batches": len(batches), "steps": steps})

            if preview is not None and index == 0 and not window and guidance_scale == 1.0:
                def on_chunk(start: int, stop: int, x0: Tensor, batch_seeds=batch_seeds) -> None:
                    preview({"seeds": list(batch_seeds[start:stop]), "denoised": x0})
                previewed.preview_next(PREVIEW_CHUNKS, on_chunk)
            noise = SeedNoise(batch_seeds, device=device)
            x = noise((10, resolution, resolution)) * sigmas[0].item()
            with torch.inference_mode(), contextlib.ExitStack() as padding:
                for net in (circular_networks if tileable and not window else []):
                    padding.enter_context(circular_padding(net))
                first = index * batch_size
                replicates[first : first + len(batch_seeds)] = from_model_space(
                    sample(denoiser, x, sigmas, noise=noise, callback=on_step, cond=cond).float().cpu())
    finally:
        bar.close()
    if device.type == "cpu":
        release_free_memory()
    if not variant.conditional:
        errors = torch.full((len(seed_list),), float("nan"))
    else:
        errors = render_errors(replicates.to(device), inputs, variant, camera_distance=camera_distance,
                               fit_exposure=fit_exposure, flash=flash)
    with torch.inference_mode():
        features = replicate_features(replicates.to(device), inputs, variant, render_errors=errors,
                                      camera_distance=camera_distance, denoiser=model_denoiser, condition=condition,
                                      flash=flash)
    result = CaptureResult(
        replicates=replicates,
        seeds=seed_list,
        render_errors=errors,
        ranks=rank_errors(ranking_keys(features, settings.ranking, learned_ranker)),
        inputs=inputs,
        variant=variant,
        condition=condition,
        features=features,
        flash=flash,
        settings={
            **settings.replace(seeds=tuple(seed_list), camera_distance=camera_distance, photo_guidance_iterations=guidance_iterations, num_seeds=len(seed_list), resolution=resolution,
                               batch_size=batch_size, tile=window or None,
                               tile_overlap=denoiser_overlap(window, tile_overlap) if window else None,
                               device=str(device), precision="fp32" if network_dtype is None else "bf16").to_dict(),
            "model": model_label,
            "schedule": dict(network.schedule),
            "flash": None if flash is None else flash.to_dict(),
            **({"framing": [photo.record for photo in framed]} if framing else {}),
        },
    )
    if out is not None:
        write_capture(result, out, format=settings.format)
    return result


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
