"""Explorer state: everything the explorer app knows, with no widgets (STYLE item 11).

`ExplorerState` holds the capture settings, the moving point light, one `ReplicateCard` per
seed and the selection. `start_sampling()` runs `matview.capture.capture` in a worker thread
and streams each step's x0 estimate into the cards; `pick(seed)` records the choice in the
session database and exports the chosen maps. The view (`matview.app.view`) only binds to it.
"""

from __future__ import annotations

import contextlib
import datetime
import hashlib
import json
import math
import re
import os
import threading
import time
import traceback
from pathlib import Path
from typing import Any, Callable

import numpy as np
import traitlets
from traitlets import Any as AnyTrait
from traitlets import Bool, Dict, Enum, Float, HasTraits, Instance, Int, List, Unicode

from matview.app import runs
from matview.core import variants
from matview.core.geometry import DEFAULT_CAMERA_DISTANCE, distance_to_fov, fov_to_distance
from matview.core.geometry import light_position as geometry_light_position
from matview.core.defaults import DEFAULT_PHOTO_GUIDANCE, DEFAULT_PHOTO_GUIDANCE_ITERATIONS, time_factor
from matview.core.settings import EXPLORER, RANKINGS, CaptureSettings, setting_help

#: the variants the explorer offers (the `variant` trait holds a name; it is parsed when sampling starts)
VARIANTS = variants.CONDITIONAL_NAMES
DISPLAY_MODES = ("relit", "environment", "diffuse", "specular", "roughness", "normals", "capture")
DEFAULT_SESSION_FILE = "matview-session.sqlite"
DEFAULT_EXPORT_FOLDER = "matview-exports"
# what a pick exports besides the MatFusion-layout maps: a glTF or MaterialX document beside them,
# or a texture set of `matview.core.export_presets` in a subfolder named after the preset
EXPORT_FORMATS = ("gltf", "materialx", "polyhaven", "ambientcg", "unreal", "unity", "blender")
MAX_LOG_LINES = 200
SETTINGS_FILE = "matview-explorer.json"
UPLOAD_FOLDER = "matview-uploads"
MAX_UPLOAD_BYTES = 256 << 20  # an uploaded photo's largest size
FOLLOW_POLL_S = 0.5  # how often a page reads the run another page's kernel samples
# The CaptureSettings fields the explorer's traits hold (`ExplorerState.capture_settings()`),
# and those of them a sampler is called with (besides the model; `seeds` stands for num_seeds).
CAPTURE_TRAITS = ("variant", "camera_distance", "num_seeds", "steps", "resolution", "batch_size", "device",
                  "photo_guidance", "photo_guidance_iterations", "tileable", "ranking", "corners", "white_balance")
SAMPLER_SETTINGS = ("variant", "seeds", "steps", "camera_distance", "resolution", "batch_size", "device",
                    "photo_guidance", "photo_guidance_iterations", "tileable", "ranking", "ranker", "corners",
                    "white_balance")
# What the working folder's SETTINGS_FILE keeps across kernel restarts: the one record of the
# current photo and settings (`matview explore PHOTO` writes the photo there too): the capture
# settings but the machine's (batch size, device), and the explorer's own.
SAVED_SETTINGS = ("photos", *(name for name in CAPTURE_TRAITS if name not in ("batch_size", "device")),
                  "first_seed", "ranker_file", "export_format", "model", "envmap")


def explorer_wording(message: str) -> str:
    """A capture error worded for the explorer's controls instead of the CLI's flags."""
    message = re.sub(r"--variant ([\w-]+)", r"variant \1", message)
    return message.replace("(--model)", "(the model field)").replace("--model", "the model field")


def error_labels(errors: list[float | None], digits: int = 3, max_digits: int = 6) -> list[str]:
    """Render errors formatted with the fewest decimals (at least `digits`) that tell the
    different values apart; None stays ''."""
    known = [e for e in errors if e is not None]
    for places in range(digits, max_digits + 1):
        shown = {format(e, f".{places}f") for e in known}
        if len(shown) == len(set(known)):
            break
    return ["" if e is None else format(e, f".{places}f") for e in errors]


def read_saved_settings(workdir: str | os.PathLike) -> dict:
    """The settings saved in `workdir`/SETTINGS_FILE ({} when there is none); a broken file is
    an error that names it, not a silent reset."""
    path = Path(workdir) / SETTINGS_FILE
    if not path.is_file():
        return {}
    try:
        saved = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as error:
        raise ValueError(f"{path}: not a readable explorer settings file ({error}); fix or delete it") from None
    if not isinstance(saved, dict):
        raise ValueError(f"{path}: expected a JSON object of settings")
    return {key: value for key, value in saved.items() if key in SAVED_SETTINGS}


def save_settings(workdir: str | os.PathLike, settings: dict) -> Path:
    """Merge `settings` into `workdir`/SETTINGS_FILE (atomically)."""
    from matview.core.io import write_text_atomic

    path = Path(workdir) / SETTINGS_FILE
    merged = {**read_saved_settings(workdir), **{k: v for k, v in settings.items() if k in SAVED_SETTINGS}}
    write_text_atomic(path, json.dumps(merged, indent=1, sort_keys=True) + "\n")
    return path


class SamplingCancelled(Exception):
    """Raised from the capture callback to stop a run that `cancel()` (or a new run) ended."""


def default_photo() -> Path:
    """The demo photograph shipped with matview (`matview/samples/flash.png`)."""
    return Path(__file__).resolve().parents[1] / "samples" / "flash.png"


# The camera's field of view ↔ distance, under the names the explorer has always used.
fov_from_distance = distance_to_fov
distance_from_fov = fov_to_distance


def light_position(azimuth: float, elevation: float, distance: float) -> np.ndarray:
    """(3,) float32 position of a light at `distance` from the origin; angles in degrees,
    azimuth from +x towards +y, elevation above the material plane z = 0."""
    return np.array(geometry_light_position(azimuth, elevation, distance), dtype=np.float32)


def light_angles_from_pointer(u: float, v: float, min_elevation: float = 5.0) -> tuple[float, float]:
    """(azimuth, elevation) in degrees for a pointer at (u, v) on a card image, both in [0, 1]
    from the top-left corner: the light leans towards the pointer, straight overhead at the
    centre and down to `min_elevation` at the edge of the unit disc."""
    x, y = 2.0 * u - 1.0, 1.0 - 2.0 * v
    radius = min(math.hypot(x, y), 1.0)
    azimuth = math.degrees(math.atan2(y, x)) % 360.0
    elevation = max(min_elevation, 90.0 * (1.0 - radius))
    return azimuth, elevation


def _to_numpy(x: Any) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().to("cpu").float().numpy()
    return np.asarray(x, dtype=np.float32)


def _svbrdf_from_model_space(x: Any) -> np.ndarray:
    """(B, 10, H, W) model-space x0 estimate -> (B, 10, H, W) float32 SVBRDF in valid ranges."""
    import torch

    from matview.core.maps import from_model_space

    x = torch.as_tensor(x).detach().to("cpu", torch.float32)
    maps = from_model_space(x)
    maps = getattr(maps, "tensor", maps)
    return clean_svbrdf(_to_numpy(maps))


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


def _rank_estimates(maps: np.ndarray, photos: list[Path], variant: variants.Variant, camera_distance: float,
                    framing: Any = None) -> np.ndarray:
    """Render errors (N,) of (N, 10, H, W) maps against the photos (framed as capture frames
    them, `matview.core.framing.Framing`), as capture ranks replicates."""
    import torch

    from matview.capture import load_photos
    from matview.capture.ranking import render_errors

    stack = torch.from_numpy(np.ascontiguousarray(maps, dtype=np.float32))
    loaded = load_photos(photos, variant, stack.shape[-1], framing)
    return render_errors(stack, loaded, variant, camera_distance=camera_distance).numpy()


def _capture(*args, **kwargs):
    from matview.capture import capture

    return capture(*args, **kwargs)


def _import_capture() -> None:
    """Import torch and the capture pipeline (seconds on a busy CPU) so the first Sample does not wait for it."""
    import matview.capture  # noqa: F401
    import matview.capture.ranking  # noqa: F401


class _ModelCache:
    """Models the explorer has loaded, by (name or path or None for the embedded default,
    variant): a Sample does not load the model again (0.1–0.4 s) and the first one finds the
    network's kernels already prepared (`warm_up`)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._loaded: dict[tuple[str | None, str], tuple[Any, str]] = {}

    def get(self, model: Any, variant: Any, warn: Callable[[str], None]) -> tuple[Any, str | None]:
        """(the model to sample with, its label for the session database; None: capture's)."""
        if model is not None and not isinstance(model, (str, os.PathLike)):
            return model, None  # a loaded model: as given
        from matview.capture.pipeline import resolve_model

        key = (None if model is None else str(model), variant.name)
        with self._lock:
            if key not in self._loaded:
                self._loaded[key] = resolve_model(model, variant, warn)
            return self._loaded[key]

    def warm_up(self, model: Any, variant: Any, resolution: int | None, device: str | None,
                warn: Callable[[str], None]) -> None:
        """Load the model and run its network once at the size of the first preview's calls."""
        import torch

        from matview.capture.pipeline import PREVIEW_CHUNKS, default_resolution, resolve_device

        network, _ = self.get(model, variant, warn)
        device = resolve_device(device or None)
        network = network.to(device)
        size = resolution or default_resolution(network)
        channels = getattr(network, "condition_channels", 0)
        x = torch.zeros(PREVIEW_CHUNKS[0], 10, size, size, device=device)
        cond = torch.zeros(1, channels, size, size, device=device) if channels else None
        with torch.inference_mode():
            network(x, torch.zeros(PREVIEW_CHUNKS[0], device=device), cond)


class ExplorerState(HasTraits):
    """Capture settings, light, replicate cards and selection of the explorer (no widgets).

    `sampler` defaults to `matview.capture.capture`; tests may pass any callable with its
    signature. Trait changes made by the sampling thread fire observers on that thread.
    """

    photos = List(Unicode(), help="input photo path(s); flash/no-flash takes two")
    # the CaptureSettings fields the explorer shows (CAPTURE_TRAITS), from its named defaults EXPLORER
    variant = Enum(VARIANTS, default_value=EXPLORER.variant.name, help=setting_help("variant"))
    camera_distance = Float(EXPLORER.camera_distance, help=setting_help("camera_distance"))
    fov = Float(fov_from_distance(EXPLORER.camera_distance), help="degrees, kept in step with camera_distance")
    num_seeds = Int(EXPLORER.num_seeds, help=setting_help("num_seeds") + " (the explorer's default: EXPLORER)")
    first_seed = Int(0, help="the first seed; the seeds are first_seed .. first_seed + num_seeds - 1")
    steps = Int(EXPLORER.steps, help=setting_help("steps"))
    model = AnyTrait(None, allow_none=True, help="model name, path or loaded model; None: capture's default")
    resolution = Int(EXPLORER.resolution, allow_none=True, help="replicate size; None: the model's own")
    batch_size = Int(EXPLORER.batch_size, allow_none=True, help=setting_help("batch_size"))
    device = Unicode(EXPLORER.device, allow_none=True, help=setting_help("device"))
    photo_guidance = Float(EXPLORER.photo_guidance, help=setting_help("photo_guidance"))
    photo_guidance_iterations = Int(EXPLORER.iterations, help=setting_help("photo_guidance_iterations"))
    tileable = Bool(EXPLORER.tileable, help=setting_help("tileable"))
    ranking = Enum(RANKINGS, EXPLORER.ranking, help=setting_help("ranking") + "; learned needs `ranker_file`")
    ranker_file = Unicode(None, allow_none=True, help="the learned ranker's JSON file (matview session fit-ranker)")
    corners = List(Float(), help=setting_help("corners") + " As 8 numbers in the photo's pixels; []: none. "
                   "`add_corner` sets it from four clicks.")
    corner_clicks = List(List(Float()), help="the corners clicked so far, [x, y] in the photo's pixels (the fourth "
                         "sets `corners`, ordered top-left, top-right, bottom-right, bottom-left)")
    white_balance = Unicode("", help=setting_help("white_balance") + " ('': none)")

    light_azimuth = Float(45.0)
    light_elevation = Float(60.0)
    light_distance = Float(DEFAULT_CAMERA_DISTANCE)
    orbit = Bool(False, help="animate the light around the material")
    orbit_speed = Float(45.0, help="degrees of azimuth per second while orbiting")

    cards = List(Instance(ReplicateCard))
    sort_order = Enum(("rank", "seed"), default_value="rank")
    display = Enum(DISPLAY_MODES, default_value="relit")
    show_input = Bool(False)
    envmap = Unicode("", help="HDR map of the 'environment' display (turned by light_azimuth); '': the first found")
    selection = Int(None, allow_none=True, help="the picked seed")
    compare_seed = Int(None, allow_none=True, help="the card open in the large compare view")
    compare_mode = Enum(("side by side", "wipe", "difference"), default_value="side by side")
    wipe = Float(0.5, help="photo | re-render boundary of the wipe, 0..1 of the width")
    focus = Int(None, allow_none=True, help="the card the keyboard acts on (arrow keys move it)")
    show_uncertainty = Bool(False, help="show the spread across the replicates")

    running = Bool(False)
    status = Unicode("idle")
    error = Unicode("", help="what went wrong with the current input or run ('' when nothing did)")
    first_preview_seconds = Float(None, allow_none=True, help="time from start_sampling to the first x0 estimate")
    overall_progress = Float(0.0, help="fraction of the run's sampler steps done over all cards, 0..1")
    seconds_left = Float(None, allow_none=True, help="estimated time to the end of the sampling (None: unknown)")
    result = AnyTrait(None, allow_none=True, help="the last finished CaptureResult")
    log = List(Unicode())

    session_path = Unicode(help="SQLite session database; default: ./matview-session.sqlite")
    export_dir = Unicode(help="picked materials go here; default: ./matview-exports")
    export_format = Enum(EXPORT_FORMATS, default_value="gltf")
    last_pick = Dict()

    def __init__(self, *, photo: str | os.PathLike | None = None, sampler: Callable | None = None,
                 workdir: str | os.PathLike | None = None, ranker: Callable | None = None,
                 save_settings: bool = True, restore: bool = True, **settings):
        workdir = Path(workdir) if workdir is not None else Path.cwd()
        self.workdir = workdir
        if photo is not None:
            settings.setdefault("photos", [str(photo)])
        for key, value in read_saved_settings(workdir).items():
            settings.setdefault(key, value)
        settings.setdefault("session_path", str(workdir / DEFAULT_SESSION_FILE))
        settings.setdefault("export_dir", str(workdir / DEFAULT_EXPORT_FOLDER))
        settings.setdefault("photos", [str(default_photo())])
        for key in ("session_path", "export_dir"):
            settings[key] = str(settings[key])
        settings["photos"] = [str(p) for p in settings["photos"]]
        unknown = sorted(set(settings) - set(self.trait_names()))
        if unknown:
            raise ValueError(f"ExplorerState: unknown setting(s) {unknown}; expected some of {sorted(self.trait_names())}")
        self._syncing_fov = False
        try:
            super().__init__(**settings)
        except traitlets.TraitError as error:
            raise ValueError(f"ExplorerState: {error}") from None
        if len(self.corners) == 8:
            self.corner_clicks = [list(self.corners[i : i + 2]) for i in range(0, 8, 2)]
        if "fov" in settings and "camera_distance" not in settings:
            self.camera_distance = distance_from_fov(self.fov)
        else:
            self.fov = fov_from_distance(self.camera_distance)
        self.sampler = sampler or _capture
        self._models = _ModelCache() if sampler is None else None  # the real pipeline: load each model once
        self.ranker = ranker or _rank_estimates
        self._lock = threading.RLock()
        self._run_id = 0
        self._cancel = threading.Event()
        self._thread: threading.Thread | None = None
        self._run_settings: dict = {}
        self._db = None
        self._db_path: str | None = None
        self._session_id: int | None = None
        self._recorded: tuple[Any, int] | None = None  # (CaptureResult, its capture id in the DB)
        self._recorded_path: str | None = None  # the database of a restored run's `_recorded`
        self._active_pick: int | None = None  # the pick id `unpick` or a re-pick withdraws
        if sampler is not None:
            self._check_input()  # real use checks in the warm-up thread, once matview.capture is imported
        self._save_settings = save_settings
        self._run_folder: str | None = None  # the run folder of the cards shown (own, restored or followed)
        self._following: threading.Event | None = None  # set to stop following another page's run
        self.observe(self._settings_changed, names=list(SAVED_SETTINGS))
        self.observe(self._input_changed, names=["photos", "variant", "corners", "white_balance"])
        if sampler is None:
            self.status = "loading the capture pipeline"
            threading.Thread(target=self._warm_up, name="matview-warm-up", daemon=True).start()
        if restore:
            self._restore_last_run()

    # ---- the current input ----------------------------------------------------------------

    def _settings_changed(self, change) -> None:
        if not self._save_settings:
            return
        value = change.new
        if change.name == "model" and value is not None and not isinstance(value, (str, os.PathLike)):
            return  # a loaded model object has no file form
        with self.logged("saving the explorer settings"):
            save_settings(self.workdir, {change.name: str(value) if isinstance(value, os.PathLike) else value})

    def _input_changed(self, change) -> None:
        """A new photo, variant or framing: what was sampled from the old one no longer belongs on
        screen. A new photo also clears the corners (they were the old photo's)."""
        if change.name == "photos":
            self.corner_clicks = []
            if self.corners:
                self.corners = []  # observed: comes back here for the rest
                return
        self.cancel(followed=False)  # a run of another page that this one follows goes on
        with self._lock:
            self._stop_following()
            self._run_id += 1
            self._run_folder = None
            self.running = False
            self.result = None
            self.selection = None
            self.last_pick = {}
            self.cards = []
            self.compare_seed = self.focus = None
            self._active_pick = None  # the pick of the old input stands; the next one is for the new input
        self._check_input()

    def _check_input(self) -> bool:
        """Check the photos as `matview capture` would; on failure `error` and `status` say why."""
        try:
            if not self.photos:
                raise ValueError("no input photo: type a photo path or upload one")
            from matview.capture import check_photos

            check_photos(list(self.photos), self.variant, framing=self.framing())
        except Exception as error:
            self._show_error(f"{explorer_wording(str(error))}")
            return False
        if self.error:
            self.error = ""
            self.status = "ready"
        return True

    def _show_error(self, message: str) -> None:
        self.error = message
        self.status = "error"
        self.log_message(message)

    def save_upload(self, name: str, content: bytes) -> Path:
        """Keep an uploaded photo in `UPLOAD_FOLDER` beside the session database under a name
        made from its sha256, so uploads of the same file name never replace each other (nor a
        photo a recorded capture points at); the same content is stored once."""
        from matview.core.io import MaterialError, atomic_path, image_size, plain_file_name

        content = bytes(content)
        if len(content) > MAX_UPLOAD_BYTES:
            raise MaterialError(f"upload {name!r}: {len(content):,} bytes, past the limit of {MAX_UPLOAD_BYTES:,} bytes "
                                "for a photo; nothing was stored")
        digest = hashlib.sha256(content).hexdigest()
        safe = re.sub(r"[^\w.-]", "_", Path(name).name) or "photo"
        target = Path(self.session_path).parent / UPLOAD_FOLDER / plain_file_name(f"{digest[:16]}-{safe}")  # cut if long
        if target.is_file():
            if hashlib.sha256(target.read_bytes()).hexdigest() == digest:
                return target
            raise FileExistsError(f"{target}: exists with other content; not replacing it")
        with atomic_path(target) as temporary:
            temporary.write_bytes(content)
            try:
                image_size(temporary)  # a photo, by its header: anything else is not stored
            except MaterialError:
                raise MaterialError(f"upload {name!r}: not an image OpenImageIO can read (by its content and its "
                                    "extension); nothing was stored") from None
        return target

    def use_uploads(self, files: list[tuple[str, bytes]]) -> list[Path]:
        """Save uploaded (name, content) photos (`save_upload`) and make them the input."""
        with self.logged("upload"):
            if not files:
                raise ValueError("nothing was uploaded")
            paths = [self.save_upload(name, content) for name, content in files[:2]]
        self.photos = [str(p) for p in paths]
        self.log_message(f"uploaded {', '.join(str(p) for p in paths)}")
        return paths

    # ---- framing ----------------------------------------------------------------------------

    def framing(self):
        """The `matview.core.framing.Framing` of the corners and white balance (ValueError for a bad value)."""
        from matview.core.framing import Framing

        return Framing(corners=tuple(self.corners) or None, white_balance=self.white_balance.strip() or None)

    def framed_photos(self, size: int) -> list:
        """The input photos as capture frames and loads them: linear (3, size, size) tensors."""
        from matview.capture import load_photos

        return load_photos(list(self.photos), self.variant, size, self.framing())

    def add_corner(self, x: float, y: float) -> None:
        """A click on the photo at (x, y) of its pixels: the fourth click sets `corners` (the
        photo is then rectified before capture); a fifth starts a new set."""
        from matview.core.framing import order_corners

        clicks = [] if len(self.corner_clicks) >= 4 else [list(point) for point in self.corner_clicks]
        clicks.append([float(x), float(y)])
        if len(clicks) < 4:
            self.corner_clicks = clicks
            if self.corners:
                self.corners = []
            return
        try:
            ordered = order_corners(clicks)
        except ValueError as error:
            self.corner_clicks = []
            self._show_error(str(error))
            return
        self.corner_clicks = [list(point) for point in ordered]
        self.corners = [round(value, 2) for point in ordered for value in point]
        self.log_message("rectifying the photo to the square of the corners "
                         + ", ".join(f"({x:.0f}, {y:.0f})" for x, y in ordered))

    def clear_corners(self) -> None:
        """No rectification: the photo is centre-cropped again."""
        self.corner_clicks = []
        self.corners = []

    @property
    def photo_guidance_cost(self) -> str:
        """What the photo-guidance setting costs, for the UI."""
        if not self.photo_guidance:
            return "photo fit off: plain sampling (the paper's)"
        factor = time_factor(self.photo_guidance, self.photo_guidance_iterations)
        default = " (the default)" if (self.photo_guidance, self.photo_guidance_iterations) == (
            DEFAULT_PHOTO_GUIDANCE, DEFAULT_PHOTO_GUIDANCE_ITERATIONS) else ""
        return (f"photo fit {self.photo_guidance:g} with {self.photo_guidance_iterations} iterations a step{default}: "
                f"about {factor:.1f}× the time of plain sampling (0: the paper's plain sampling)")

    # ---- settings -------------------------------------------------------------------------

    @traitlets.validate("camera_distance", "light_distance")
    def _positive_distance(self, proposal):
        if not proposal.value > 1.0:
            raise traitlets.TraitError(f"{proposal.trait.name} must be > 1 (the material spans [-1, 1]²), got {proposal.value}")
        return proposal.value

    @traitlets.validate("photo_guidance")
    def _non_negative_guidance(self, proposal):
        if not proposal.value >= 0:
            raise traitlets.TraitError(f"photo_guidance must be >= 0 (0: off), got {proposal.value}")
        return proposal.value

    @traitlets.validate("fov")
    def _valid_fov(self, proposal):
        if not 1.0 <= proposal.value < 90.0:
            raise traitlets.TraitError(f"fov must be in [1, 90) degrees, got {proposal.value}")
        return proposal.value

    @traitlets.validate("num_seeds", "steps")
    def _at_least_one(self, proposal):
        if proposal.value < 1:
            raise traitlets.TraitError(f"{proposal.trait.name} must be at least 1, got {proposal.value}")
        return proposal.value

    @traitlets.validate("light_elevation")
    def _clamp_elevation(self, proposal):
        return float(min(90.0, max(1.0, proposal.value)))

    @traitlets.validate("light_azimuth")
    def _wrap_azimuth(self, proposal):
        return float(proposal.value % 360.0)

    @traitlets.observe("camera_distance")
    def _distance_to_fov(self, change):
        if not self._syncing_fov:
            self._syncing_fov = True
            try:
                self.fov = fov_from_distance(change.new)
            finally:
                self._syncing_fov = False

    @traitlets.observe("fov")
    def _fov_to_distance(self, change):
        if not self._syncing_fov:
            self._syncing_fov = True
            try:
                self.camera_distance = distance_from_fov(change.new)
            finally:
                self._syncing_fov = False

    def capture_settings(self) -> CaptureSettings:
        """The CaptureSettings of the current traits (EXPLORER with CAPTURE_TRAITS and the seeds;
        photo guidance's iterations only when it is on, the ranker file only for the learned ranking)."""
        chosen = {name: getattr(self, name) for name in CAPTURE_TRAITS}
        chosen["photo_guidance_iterations"] = self.photo_guidance_iterations if self.photo_guidance else None
        chosen["corners"] = tuple(self.corners) or None
        chosen["white_balance"] = self.white_balance.strip() or None
        return EXPLORER.replace(**chosen, seeds=tuple(self.seeds),
                                ranker=self.ranker_file if self.ranking == "learned" else None)

    @property
    def seeds(self) -> list[int]:
        return list(range(self.first_seed, self.first_seed + self.num_seeds))

    @property
    def model_id(self) -> str:
        """What the session database records as the model: its name or path, else the class name."""
        if self.model is None:
            return "default"
        if isinstance(self.model, (str, os.PathLike)):
            return str(self.model)
        for attribute in ("name", "model_id", "path"):
            value = getattr(self.model, attribute, None)
            if isinstance(value, (str, os.PathLike)) and str(value):
                return str(value)
        return type(self.model).__name__

    def _warm_up(self) -> None:
        try:
            _import_capture()
        except Exception as error:  # sampling will report it again, with its context
            self.log_message(f"loading the capture pipeline failed: {type(error).__name__}: {error}")
        self._check_input()
        try:
            self._models.warm_up(self.model, variants.get(self.variant), self.resolution, self.device, self.log_message)
        except Exception as error:  # sampling will report it again, with its context
            self.log_message(f"loading the model failed: {type(error).__name__}: {error}")
        with self._lock:
            if self.status == "loading the capture pipeline":
                self.status = "ready"

    # ---- light ----------------------------------------------------------------------------

    @property
    def light(self) -> np.ndarray:
        """(3,) float32 position of the shared point light."""
        return light_position(self.light_azimuth, self.light_elevation, self.light_distance)

    def point_light_at(self, u: float, v: float) -> None:
        """Move the light towards pointer (u, v) in [0, 1]² of a card image (top-left origin)."""
        azimuth, elevation = light_angles_from_pointer(u, v)
        with self.hold_trait_notifications():
            self.light_azimuth = azimuth
            self.light_elevation = elevation

    def advance_orbit(self, seconds: float) -> None:
        """Turn the light by `orbit_speed * seconds` degrees of azimuth when `orbit` is on."""
        if self.orbit:
            self.light_azimuth = self.light_azimuth + self.orbit_speed * seconds

    # ---- log ------------------------------------------------------------------------------

    def log_message(self, message: str) -> None:
        stamp = datetime.datetime.now().strftime("%H:%M:%S")
        self.log = (self.log + [f"{stamp} {message}"])[-MAX_LOG_LINES:]

    @contextlib.contextmanager
    def logged(self, action: str):
        """Run a block; an exception is written to `log` (with its type and message) and re-raised."""
        try:
            yield
        except Exception as error:
            self.log_message(f"{action} failed: {type(error).__name__}: {error}")
            raise

    # ---- sampling -------------------------------------------------------------------------

    def ordered_cards(self) -> list[ReplicateCard]:
        """Cards in display order: by rank (unranked last, then by seed) or by seed."""
        if self.sort_order == "seed":
            return sorted(self.cards, key=lambda card: card.seed)
        return sorted(self.cards, key=lambda card: (card.rank is None, card.rank or 0, card.seed))

    def card(self, seed: int) -> ReplicateCard:
        for card in self.cards:
            if card.seed == seed:
                return card
        raise ValueError(f"no replicate with seed {seed}; seeds shown: {[c.seed for c in self.cards]}")

    def start_sampling(self) -> threading.Thread:
        """Start a capture in a worker thread and return the thread. Cards for every seed
        appear at once; each sampler step replaces their maps with the current x0 estimate.
        A run still going is cancelled first (the new one waits for it to stop)."""
        photos = [Path(p) for p in self.photos]
        try:
            if not photos:
                raise ValueError("no input photo: type a photo path or upload one")
            missing = [str(p) for p in photos if not p.is_file()]
            if missing:
                raise FileNotFoundError(f"input photo not found: {', '.join(missing)}")
        except Exception as error:
            self._show_error(f"sampling failed: {type(error).__name__}: {error}")
            raise
        if not self._check_input():
            raise ValueError(self.error)
        with self._lock:
            if self._following is not None:  # the run of another page shown here: this one replaces it
                self.cancel()
                self._stop_following()
            previous = self._thread
            self._cancel.set()
            self._run_id += 1
            run_id = self._run_id
            cancel = threading.Event()
            self._cancel = cancel
            seeds, steps = self.seeds, self.steps
            self.result = None
            self.selection = None
            self.last_pick = {}
            self._active_pick = None
            self.first_preview_seconds = None
            self.overall_progress, self.seconds_left = 0.0, None
            self.cards = [ReplicateCard(seed=seed, steps=steps) for seed in seeds]
            if self.compare_seed not in seeds:
                self.compare_seed = None
            self._run_settings = dict(inputs=[str(p.resolve()) for p in photos], variant=self.variant,
                                      model_id=self.model_id, steps=steps, camera_distance=float(self.camera_distance),
                                      photo_guidance=float(self.photo_guidance))
            self.running = True
            self.error = ""
            self.status = f"sampling {len(seeds)} seed(s), {steps} steps"
            chosen = self.capture_settings()
            settings = dict(model=self.model, **{name: getattr(chosen, name) for name in SAMPLER_SETTINGS})
            cards = {card.seed: card for card in self.cards}
            writer = self._persisted("writing the run to disk", lambda: runs.RunWriter(
                self.workdir, settings=dict(self._run_settings), seeds=seeds, steps=steps, photos=list(self.photos),
                variant=self.variant))
            self._run_folder = str(writer.folder) if writer is not None else None
            thread = threading.Thread(target=self._run, name=f"matview-capture-{run_id}", daemon=True,
                                      args=(run_id, cancel, previous, cards, photos, settings, time.perf_counter(), writer))
            self._thread = thread
        self.log_message(f"sampling seeds {seeds[0]}..{seeds[-1]} with model {self.model_id}, {steps} steps")
        thread.start()
        return thread

    def cancel(self, *, followed: bool = True) -> None:
        """Stop the running capture after its current step; the cards keep their last estimate.
        A run of another page that this one follows is asked to stop too (`followed`)."""
        with self._lock:
            if self.running and self._following is not None:
                if followed and self._run_folder is not None:
                    self._persisted("asking the other page's run to stop", runs.request_cancel, self._run_folder)
                    self.status = "cancelling"
            elif self.running:
                self._cancel.set()
                self.status = "cancelling"

    def _persisted(self, action: str, function: Callable, *args, **kwargs) -> Any:
        """Run a write of the run folder; a failure (a full disk) goes to the log, not into the run."""
        try:
            return function(*args, **kwargs)
        except Exception as error:
            self.log_message(f"{action} failed: {type(error).__name__}: {error}")
            return None

    def wait(self, timeout: float | None = None) -> bool:
        """Block until the current run ends; True if it has."""
        thread = self._thread
        if thread is not None:
            thread.join(timeout)
            return not thread.is_alive()
        return True

    def _run(self, run_id: int, cancel: threading.Event, previous: threading.Thread | None,
             cards: dict[int, ReplicateCard], photos: list[Path], settings: dict, started: float,
             writer: runs.RunWriter | None = None) -> None:
        if previous is not None:
            previous.join()

        def cancelled() -> bool:
            return cancel.is_set() or (writer is not None and writer.cancel_requested())

        def persist(force: bool = False) -> None:
            nonlocal writer
            if writer is None:
                return
            written = self._persisted("writing the run to disk", writer.update,
                                      {seed: card.maps for seed, card in cards.items()},
                                      {seed: card.step for seed, card in cards.items()},
                                      self.overall_progress, self.seconds_left, force=force)
            if written is None:
                writer = None  # could not write: the run goes on in this page only

        def on_step(info: dict) -> None:
            if cancelled():
                raise SamplingCancelled()
            maps = _svbrdf_from_model_space(info["denoised"])
            step = int(info["i"]) + 1
            for seed, replicate in zip(info["seeds"], maps):
                card = cards.get(int(seed))
                if card is not None:
                    with card.hold_trait_notifications():
                        card.step = step
                        card.progress = min(1.0, step / max(card.steps, 1))
                        card.set_maps(replicate)
            elapsed = time.perf_counter() - started
            done = sum(card.progress for card in cards.values()) / max(len(cards), 1)
            with self.hold_trait_notifications():
                self.overall_progress = done
                self.seconds_left = elapsed * (1.0 - done) / done if done > 0 else None
            note_first_estimate()
            persist()

        def on_preview(info: dict) -> None:
            """The first replicates' estimates while the first step still runs for the others."""
            if cancelled():
                raise SamplingCancelled()
            for seed, replicate in zip(info["seeds"], _svbrdf_from_model_space(info["denoised"])):
                card = cards.get(int(seed))
                if card is not None and card.maps is None:
                    card.set_maps(replicate)
            note_first_estimate()
            persist()

        def note_first_estimate() -> None:
            if self.first_preview_seconds is None:
                self.first_preview_seconds = time.perf_counter() - started
                self.log_message(f"first live estimate after {self.first_preview_seconds:.2f} s")

        kwargs = {key: value for key, value in settings.items() if value is not None}
        kwargs["preview"] = on_preview
        chosen_label = None
        photo_arg = photos[0] if len(photos) == 1 else photos
        def finish(status: str, message: str, result: Any = None) -> None:
            if writer is None:
                return
            seeds = sorted(cards)
            ranked = result is not None
            maps = None
            if all(cards[seed].maps is not None for seed in seeds):
                maps = np.stack([cards[seed].maps for seed in seeds])
            errors = ranks = features = None
            if ranked:
                order = {int(seed): index for index, seed in enumerate(result.seeds)}
                index = [order[seed] for seed in seeds]
                errors = _to_numpy(result.render_errors).reshape(-1)[index]
                ranks = _to_numpy(result.ranks).reshape(-1).astype(int)[index]
                features = {name: [float(values[i]) for i in index] for name, values in
                            (getattr(result, "features", None) or {}).items()}
            self._persisted("writing the run to disk", lambda: writer.finish(
                status, message, maps=maps, render_errors=errors, ranks=ranks, features=features,
                step={seed: card.step for seed, card in cards.items()}))

        try:
            if cancelled():
                raise SamplingCancelled()
            if self._models is not None:
                kwargs["model"], chosen_label = self._models.get(settings["model"], settings["variant"], self.log_message)
            result = self.sampler(photo_arg, callback=on_step, progress=False, on_warning=self.log_message, **kwargs)
        except SamplingCancelled:
            self._finish(run_id, "cancelled", "sampling cancelled")
            finish("cancelled", "sampling cancelled", self._rank_cancelled(run_id, cards, photos))
            return
        except Exception as error:
            detail = explorer_wording(traceback.format_exception_only(type(error), error)[-1].strip())
            self._finish(run_id, "error", f"sampling failed: {detail}")
            finish("error", f"sampling failed: {detail}")
            return
        label = chosen_label or (getattr(result, "settings", None) or {}).get("model")
        if settings["model"] is None and isinstance(label, str) and label:  # what capture chose for "the default model"
            with self._lock:
                if run_id == self._run_id:
                    self._run_settings["model_id"] = label
            if writer is not None:
                writer.record["settings"]["model_id"] = label
        self._apply_result(result, cards)
        seconds = time.perf_counter() - started
        finish("done", f"sampling done in {seconds:.1f} s", result)
        self._finish(run_id, "done", f"sampling done in {seconds:.1f} s", result=result)

    def _rank_cancelled(self, run_id: int, cards: dict[int, ReplicateCard], photos: list[Path], *,
                        camera_distance: float | None = None, status: str = "cancelled") -> PartialResult | None:
        """Rank a cancelled run's last estimates (complete maps for every seed) by render error,
        so they can be picked like a finished run's replicates. Returns the ranking (None: none)."""
        if run_id != self._run_id or not cards or any(card.maps is None for card in cards.values()):
            return None
        seeds = sorted(cards)
        stack = np.stack([cards[seed].maps for seed in seeds])
        distance = float(self.camera_distance if camera_distance is None else camera_distance)
        try:
            framing = self.framing()
            errors = np.asarray(self.ranker(stack, photos, variants.get(self.variant), distance,
                                            **({"framing": framing} if framing else {})), dtype=np.float64)
        except Exception as error:
            self.log_message(f"ranking the {status} run's estimates failed: {type(error).__name__}: {error}")
            return None
        order = np.argsort(errors, kind="stable")
        ranks = np.empty(len(seeds), dtype=np.int64)
        ranks[order] = np.arange(1, len(seeds) + 1)
        result = PartialResult(replicates=stack, seeds=seeds, render_errors=errors.astype(np.float32), ranks=ranks)
        with self._lock:
            if run_id != self._run_id:
                return None
            for seed, error, rank in zip(seeds, errors, ranks):
                with cards[seed].hold_trait_notifications():
                    cards[seed].render_error, cards[seed].rank, cards[seed].pickable = float(error), int(rank), True
            self.result = result
            self.status = status
        self.log_message(f"the {status} run's estimates are ranked and may be picked")
        return result

    def _apply_result(self, result: Any, cards: dict[int, ReplicateCard]) -> None:
        replicates = clean_svbrdf(_to_numpy(result.replicates))
        errors = _to_numpy(result.render_errors).reshape(-1)
        ranks = _to_numpy(result.ranks).reshape(-1).astype(int)
        features = getattr(result, "features", None) or {}
        for index, (seed, maps, error, rank) in enumerate(zip(result.seeds, replicates, errors, ranks)):
            card = cards.get(int(seed))
            if card is None:
                continue
            with card.hold_trait_notifications():
                card.set_maps(maps)
                card.features = {name: float(values[index]) for name, values in features.items()}
                card.render_error = float(error)
                card.rank = int(rank)
                card.step = card.steps
                card.progress = 1.0
                card.done = True
                card.pickable = True

    def _finish(self, run_id: int, status: str, message: str, result: Any = None) -> None:
        with self._lock:
            if run_id != self._run_id:
                return
            if result is not None:
                self.result = result
            self.running = False
            self.status = status
            self.seconds_left = None
            if status == "done":
                self.overall_progress = 1.0
            if status == "error":
                self.error = message
        self.log_message(message)

    # ---- runs of earlier pages (matview.app.runs) ------------------------------------------

    def _restore_last_run(self) -> None:
        """Show the newest run of the current photo and variant on disk: a page reloaded, a
        notebook reopened or a new Voilà page finds the run its earlier page made, finished
        (the cards, ranks and pick as they were) or still sampling in another kernel (followed)."""
        try:
            record = runs.latest_run(self.workdir, list(self.photos), self.variant)
        except Exception as error:
            self.log_message(f"reading the earlier runs failed: {type(error).__name__}: {error}")
            return
        if record is None:
            return
        with self._lock:
            self._run_id += 1
            run_id = self._run_id
            self._run_folder = record["folder"]
            self._run_settings = dict(record.get("settings") or {})
            seeds, steps = [int(seed) for seed in record["seeds"]], int(record.get("steps", 1))
            self.cards = [ReplicateCard(seed=seed, steps=steps) for seed in seeds]
        cards = {card.seed: card for card in self.cards}
        self._show_progress(record, cards, {})
        if record.get("status") == "running" and runs.owner_alive(record):
            stop = threading.Event()
            with self._lock:
                self._following = stop
                self.running = True
                self.status = f"following the run started {_clock(record)} in another page (this page may cancel it)"
                self._thread = threading.Thread(target=self._follow, args=(run_id, record, cards, stop),
                                                name="matview-follow", daemon=True)
                thread = self._thread
            self.log_message(f"following the run in {record['folder']}, started {_clock(record)} in another page")
            thread.start()
        else:
            self._show_finished(run_id, record, cards)

    def _stop_following(self) -> None:
        if self._following is not None:
            self._following.set()
            self._following = None

    def _follow(self, run_id: int, record: dict, cards: dict[int, "ReplicateCard"], stop: threading.Event) -> None:
        """Poll a run another kernel samples until it ends, showing its progress in these cards."""
        seen: dict = {}
        while not stop.wait(FOLLOW_POLL_S):
            latest = runs.read_run(record["folder"])
            if latest is None:
                continue
            record = latest
            if run_id != self._run_id:
                return
            self._show_progress(record, cards, seen)
            if record.get("status") != "running":
                break
            if not runs.owner_alive(record):
                record["status"] = "interrupted"
                break
        else:
            return  # stopped: another run or input took over
        with self._lock:
            if run_id != self._run_id:
                return
            self._following = None
            self.running = False
        self._show_finished(run_id, record, cards)

    def _show_progress(self, record: dict, cards: dict[int, "ReplicateCard"], seen: dict) -> None:
        """Cards' maps and steps from a run's files (maps only when the file changed)."""
        path = Path(record["folder"]) / runs.MAPS_FILE
        try:
            stamp = path.stat().st_mtime_ns
        except OSError:
            stamp = None
        with_maps = {int(seed) for seed in record.get("with_maps", [])}
        maps = runs.read_maps(record) if stamp is not None and stamp != seen.get("maps") and with_maps else None
        if maps is not None:
            seen["maps"] = stamp
        steps = record.get("step", {})
        for index, seed in enumerate(int(s) for s in record["seeds"]):
            card = cards.get(seed)
            if card is None:
                continue
            with card.hold_trait_notifications():
                card.step = int(steps.get(str(seed), card.step))
                card.progress = min(1.0, card.step / max(card.steps, 1))
                if maps is not None and seed in with_maps and index < len(maps):
                    card.set_maps(maps[index])  # written clean (float16 while running)
        with self.hold_trait_notifications():
            self.overall_progress = float(record.get("overall_progress") or 0.0)
            self.seconds_left = record.get("seconds_left") if record.get("status") == "running" else None

    def _show_finished(self, run_id: int, record: dict, cards: dict[int, "ReplicateCard"]) -> None:
        """A finished (or interrupted) run in the cards: ranked ones may be picked, the pick shown."""
        self._show_progress(record, cards, {})
        status, seeds = record.get("status"), [int(seed) for seed in record["seeds"]]
        if status not in runs.FINAL:
            status = "interrupted"  # "running" in a kernel that is gone
        ranking = record.get("ranking")
        complete = all(cards[seed].maps is not None for seed in seeds)
        result = None
        if ranking and complete and len(ranking.get("ranks", [])) == len(seeds):
            features = ranking.get("features") or {}
            result = PartialResult(replicates=np.stack([cards[seed].maps for seed in seeds]), seeds=seeds,
                                   render_errors=np.asarray(ranking["render_errors"], dtype=np.float32),
                                   ranks=np.asarray(ranking["ranks"], dtype=np.int64), features=features,
                                   cancelled=status != "done")
            for index, seed in enumerate(seeds):
                with cards[seed].hold_trait_notifications():
                    cards[seed].features = {name: float(values[index]) for name, values in features.items()}
                    cards[seed].render_error = float(ranking["render_errors"][index])
                    cards[seed].rank = int(ranking["ranks"][index])
                    cards[seed].done = status == "done"
                    if status == "done":
                        cards[seed].step, cards[seed].progress = cards[seed].steps, 1.0
                    cards[seed].pickable = True
        where = f"the run of {_clock(record)} ({Path(record['folder']).name})"
        with self._lock:
            if run_id != self._run_id:
                return
            self.result = result
            self.status = status
            if status == "done":
                self.overall_progress = 1.0
            if status == "error":
                self.error = str(record.get("message") or "the run failed")
        self.log_message(f"{where} is shown again: {record.get('message') or status}")
        if result is None and complete and status != "error":  # a kernel that died or was culled mid-run
            settings = record.get("settings") or {}
            photos = [Path(p) for p in settings.get("inputs", self.photos)]
            threading.Thread(target=self._rank_cancelled, args=(run_id, cards, photos), daemon=True,
                             kwargs=dict(camera_distance=settings.get("camera_distance"), status=status),
                             name="matview-rank-restored").start()
            return
        pick = runs.read_pick(record) if result is not None else None
        if pick and pick.get("session_path") == str(self.session_path) and pick.get("seed") in cards:
            with self._lock:
                if run_id != self._run_id:
                    return
                self._recorded, self._recorded_path = (result, int(pick["capture_id"])), str(self.session_path)
                self._active_pick = int(pick["pick_id"])
                for card in cards.values():
                    card.picked = card.seed == pick["seed"]
                self.selection = int(pick["seed"])
                self.last_pick = dict(pick.get("record") or {})

    # ---- picks ----------------------------------------------------------------------------

    def pick(self, seed: int) -> dict:
        """Record `seed` as the chosen replicate of the last capture in the session database
        (the capture with its input photos, settings and every replicate's seed, render error
        and rank, written once; then the pick) and export its maps. Returns what was recorded
        and where the maps went; errors also go to `log`."""
        with self.logged(f"pick of seed {seed}"):
            result = self.result
            if result is None or self.running:
                raise ValueError("nothing to pick yet: wait for sampling to finish (render errors and ranks come last)")
            seed = int(seed)
            replicates = self._replicates(result)
            if seed not in [r["seed"] for r in replicates]:
                raise ValueError(f"seed {seed} is not among the replicates {[r['seed'] for r in replicates]}")
            with self._lock:
                db = self._session_db()
                if self._recorded is None or self._recorded[0] is not result:
                    if self._session_id is None:
                        self._session_id = db.start_session()
                    capture_id = db.add_capture(self._session_id, replicates=replicates, **self._run_settings)
                    self._recorded = (result, capture_id)
                    self._active_pick = None
                capture_id = self._recorded[1]
                replaced = self._active_pick
                if replaced is not None:
                    db.record_unpick(replaced)
                pick_id = db.record_pick(capture_id, seed)
                self._active_pick = pick_id
            record = dict(self._run_settings, replicates=replicates, chosen_seed=seed,
                          session_path=str(self.session_path), session_id=self._session_id,
                          capture_id=capture_id, pick_id=pick_id, replaced_pick_id=replaced,
                          cancelled_run=bool((getattr(result, "settings", None) or {}).get("cancelled")),
                          timestamp=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"))
            record.update(self._export(self.card(seed).maps, record))
            for other in self.cards:
                other.picked = other.seed == seed
            self.selection = seed
            self.last_pick = record
            if self._run_folder is not None:  # a page opened later shows the pick too
                self._persisted("recording the pick in the run folder", runs.write_pick, self._run_folder, {
                    "seed": seed, "pick_id": pick_id, "capture_id": capture_id, "session_path": str(self.session_path),
                    "record": record})
        self.log_message(f"picked seed {seed}: recorded in {self.session_path}, exported to {record['folder']}"
                         + (f" (replaces pick {replaced})" if replaced is not None else ""))
        return record

    def unpick(self) -> int:
        """Withdraw the current pick: recorded as withdrawn in the session database (nothing is
        deleted; the export stays). Returns the withdrawn pick's id."""
        with self.logged("un-pick"), self._lock:
            if self._active_pick is None:
                raise ValueError("nothing is picked")
            withdrawn = self._active_pick
            self._session_db().record_unpick(withdrawn)
            self._active_pick = None
            for card in self.cards:
                card.picked = False
            self.selection = None
            self.last_pick = {}
            if self._run_folder is not None:
                self._persisted("recording the un-pick in the run folder", runs.write_pick, self._run_folder, None)
        self.log_message(f"pick {withdrawn} withdrawn")
        return withdrawn

    @staticmethod
    def _replicates(result: Any) -> list[dict]:
        errors = _to_numpy(result.render_errors).reshape(-1)
        ranks = _to_numpy(result.ranks).reshape(-1).astype(int)
        rows = [{"seed": int(s), "render_error": float(e), "rank": int(r)} for s, e, r in zip(result.seeds, errors, ranks)]
        features = getattr(result, "features", None)  # what a learned ranker fits on (matview.capture.selection)
        if features:
            for index, row in enumerate(rows):
                row["features"] = {name: float(values[index]) for name, values in features.items()}
        return rows

    def _session_db(self):
        """The open session database for `session_path` (reopened when the path changes)."""
        from matview.app.session import SessionDB

        if self._db is None or self._db_path != self.session_path:
            if self._db is not None:
                self.close_session()
            elif self._recorded is not None and self._recorded_path != self.session_path:
                self._recorded = None  # a restored run's capture is in another database
            Path(self.session_path).parent.mkdir(parents=True, exist_ok=True)
            self._db = SessionDB(self.session_path)
            self._db_path = self.session_path
        return self._db

    def close_session(self) -> None:
        """Close the session database (a later pick reopens it and starts a new session)."""
        with self._lock:
            if self._db is not None:
                self._db.close()
            self._db, self._db_path, self._session_id, self._recorded = None, None, None, None

    def _export(self, maps: np.ndarray, record: dict) -> dict:
        import torch

        from matview.core import export
        from matview.core.materials import save_material

        stem = Path(record["inputs"][0]).stem
        stamp = record["timestamp"].replace(":", "").replace("-", "").replace("+0000", "Z")
        name = f"{stem}-seed{record['chosen_seed']:04d}-{stamp}-pick{record['pick_id']}"
        folder = Path(self.export_dir) / name
        for number in range(2, 1000):  # another session database may have used the same pick id
            if not folder.exists():
                break
            folder = Path(self.export_dir) / f"{name}-{number}"
        svbrdf = torch.from_numpy(np.ascontiguousarray(maps))
        save_material(svbrdf, folder)
        if self.export_format == "gltf":
            target = export.export_gltf(svbrdf, folder / "material.gltf")
        elif self.export_format == "materialx":
            target = export.export_materialx(svbrdf, folder / "material.mtlx")
        else:
            from matview.core.export_presets import export_preset

            target = folder / self.export_format
            export_preset(svbrdf, target, re.sub(r"[^A-Za-z0-9_-]+", "_", stem).strip("_") or "material", self.export_format)
        return {"folder": str(folder), "export": str(target or ""), "archive": str(_zip_folder(folder))}

    def card_labels(self) -> dict[int, str]:
        """Each card's render error ("LPIPS 0.0291"), with the digits that tell the cards apart."""
        cards = list(self.cards)
        labels = error_labels([card.render_error for card in cards])
        return {card.seed: (f"LPIPS {label}" if label else "") for card, label in zip(cards, labels)}

    def move_focus(self, step: int) -> int | None:
        """Move the keyboard focus `step` cards along the display order (wrapping); the focused seed."""
        order = [card.seed for card in self.ordered_cards()]
        if not order:
            self.focus = None
            return None
        index = order.index(self.focus) + step if self.focus in order else (0 if step > 0 else len(order) - 1)
        self.focus = order[index % len(order)]
        if self.compare_seed is not None:
            self.compare_seed = self.focus
        return self.focus

    def uncertainty(self) -> dict[str, np.ndarray]:
        """`matview.capture.uncertainty.replicate_spread` of the cards' current maps (at least 2 with maps)."""
        from matview.capture.uncertainty import replicate_spread

        maps = [card.maps for card in self.cards if card.maps is not None]
        if len(maps) < 2:
            raise ValueError(f"the spread needs at least 2 replicates with maps; {len(maps)} have maps yet")
        return replicate_spread(np.stack(maps))

    def stats(self) -> dict:
        """Agreement of all picks in the session database with the render-error ranking
        (`SessionDB.stats().to_dict()`: overall and per variant) and, under "rankers", how
        often each ranker's first choice was the pick (`selection.ranker_agreement`)."""
        from matview.capture.selection import PairwiseRanker, ranker_agreement

        with self.logged("reading session statistics"), self._lock:
            db = self._session_db()
            learned = PairwiseRanker.load(self.ranker_file) if self.ranker_file else None
            return {**db.stats().to_dict(), "rankers": ranker_agreement(db.ranker_groups(), learned)}


def _clock(record: dict) -> str:
    """When a run started, as the page's clock shows it (HH:MM:SS)."""
    try:
        return datetime.datetime.fromisoformat(record["started"]).astimezone().strftime("%H:%M:%S")
    except (KeyError, TypeError, ValueError):
        return "earlier"


def _zip_folder(folder: Path) -> Path:
    """`folder`.zip beside it (written atomically), for a download from the browser."""
    import zipfile

    from matview.core.io import atomic_path

    archive = folder.with_name(folder.name + ".zip")
    with atomic_path(archive) as temporary, zipfile.ZipFile(temporary, "w", zipfile.ZIP_DEFLATED) as handle:
        for path in sorted(folder.rglob("*")):
            if path.is_file():
                handle.write(path, f"{folder.name}/{path.relative_to(folder)}")
    return archive
