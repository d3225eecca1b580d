"""Explorer state: everything the explorer app knows, with no widgets (STYLE item 11).

`ExplorerState` holds the capture settings, the moving point light, one `ReplicateCard` per
seed and the selection. `start_sampling()` runs `matview.capture.capture` in a worker thread
and streams each step's x0 estimate into the cards; `pick(seed)` records the choice in the
session database and exports the chosen maps. The view (`matview.app.view`) only binds to it.

It is made of parts, each a `traitlets.HasTraits` in its own module and all one object (the
view and the parts observe each other's traits): the input photos and their framing
(`matview.app.inputs.PhotoInput`), the settings (`matview.app.settings.ExplorerSettings`,
`CaptureSettings` as traits), the sampling run (`matview.app.sampling.SamplingRun`: thread,
progress, cancel, partial result), runs of earlier pages (`matview.app.restore.RestoredRuns`)
and the picks (`matview.app.picks.Picks`: session database and export). This module holds the
light, the display, the log and the cards' order, and joins the parts.
"""

from __future__ import annotations

import contextlib
import datetime
import math
import os
import threading
from pathlib import Path
from typing import Any, Callable

import numpy as np
import traitlets
from traitlets import Bool, Enum, Float, Instance, Int, List, Unicode

# The names below are also imported from here by the explorer's users (and were defined here
# before the state was split into its parts).
from matview.app.inputs import MAX_UPLOAD_BYTES, UPLOAD_FOLDER, PhotoInput, default_photo  # noqa: F401
from matview.app.model_cache import ModelCache, import_capture
from matview.app.picks import DEFAULT_EXPORT_FOLDER, DEFAULT_SESSION_FILE, EXPORT_FORMATS, Picks  # noqa: F401
from matview.app.replicates import PartialResult, ReplicateCard, clean_svbrdf, error_labels  # noqa: F401
from matview.app.restore import FOLLOW_POLL_S, RestoredRuns  # noqa: F401
from matview.app.sampling import SamplingCancelled, SamplingRun, rank_estimates  # noqa: F401
from matview.app.settings import (  # noqa: F401
    CAPTURE_TRAITS,
    SAMPLER_SETTINGS,
    SAVED_SETTINGS,
    SETTINGS_FILE,
    VARIANTS,
    ExplorerSettings,
    distance_from_fov,
    explorer_wording,
    fov_from_distance,
    read_saved_settings,
    save_settings,
)
from matview.core.geometry import DEFAULT_CAMERA_DISTANCE
from matview.core.geometry import light_position as geometry_light_position

DISPLAY_MODES = ("relit", "environment", "diffuse", "specular", "roughness", "normals", "capture")
MAX_LOG_LINES = 200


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


def _capture(*args, **kwargs):
    from matview.capture import capture

    return capture(*args, **kwargs)


class ExplorerState(PhotoInput, ExplorerSettings, SamplingRun, RestoredRuns, Picks):
    """Capture settings, light, replicate cards and selection of the explorer (no widgets).

    `sampler` defaults to `matview.capture.capture`; tests may pass any callable with its
    signature. Trait changes made by the sampling thread fire observers on that thread.
    """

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
    log = List(Unicode())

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
        self._models = ModelCache() if sampler is None else None  # the real pipeline: load each model once
        self.ranker = ranker  # None: the capture's ranking step measures the render errors too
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

    def _warm_up(self) -> None:
        try:
            import_capture()
        except Exception as error:  # sampling will report it again, with its context
            self.log_message(f"loading the capture pipeline failed: {type(error).__name__}: {error}")
        self._check_input()
        try:
            self._models.warm_up(self.model, self.parsed_variant, self.capture_settings(), self.device, self.log_message)
        except Exception as error:  # sampling will report it again, with its context
            self.log_message(f"loading the model failed: {type(error).__name__}: {error}")
        with self._lock:
            if self.status == "loading the capture pipeline":
                self.status = "ready"

    # ---- light ----------------------------------------------------------------------------

    @traitlets.validate("light_elevation")
    def _clamp_elevation(self, proposal):
        return float(min(90.0, max(1.0, proposal.value)))

    @traitlets.validate("light_azimuth")
    def _wrap_azimuth(self, proposal):
        return float(proposal.value % 360.0)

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

    # ---- cards -------------------------------------------------------------------------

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
