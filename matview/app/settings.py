"""The explorer's settings, with no widgets: the `CaptureSettings` fields it shows as traits
(`ExplorerSettings`, a part of `matview.app.state.ExplorerState`), the settings file that keeps
them across kernel restarts, and the names of both."""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import traitlets
from traitlets import Any as AnyTrait
from traitlets import Bool, Enum, Float, HasTraits, Int, List, Unicode

from matview.core import variants
from matview.core.defaults import DEFAULT_PHOTO_GUIDANCE, DEFAULT_PHOTO_GUIDANCE_ITERATIONS, time_factor
from matview.core.geometry import distance_to_fov, fov_to_distance
from matview.core.settings import EXPLORER, RANKINGS, CaptureSettings, setting_help
from matview.core.variants import Variant

#: the variants the explorer offers (the `variant` trait holds a name; it is parsed when sampling starts)
VARIANTS = variants.CONDITIONAL_NAMES
SETTINGS_FILE = "matview-explorer.json"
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


# The camera's field of view ↔ distance, under the names the explorer has always used.
fov_from_distance = distance_to_fov
distance_from_fov = fov_to_distance


class ExplorerSettings(HasTraits):
    """The capture settings of the explorer as traits (CAPTURE_TRAITS, from the named defaults
    EXPLORER), their checks, and the `CaptureSettings` they make. A part of `ExplorerState`:
    `__init__` sets `_syncing_fov` before the traits, and `_settings_changed` (observed on
    SAVED_SETTINGS by the state) writes them to the settings file."""

    # the CaptureSettings fields the explorer shows (CAPTURE_TRAITS), from its named defaults EXPLORER
    variant = Enum(VARIANTS, default_value=EXPLORER.variant.name, help=setting_help("variant"))
    camera_distance = Float(EXPLORER.camera_distance, help=setting_help("camera_distance"))
    fov = Float(fov_from_distance(EXPLORER.camera_distance), help="degrees, kept in step with camera_distance")
    num_seeds = Int(EXPLORER.num_seeds, help=setting_help("num_seeds") + " (the explorer's default: EXPLORER)")
    first_seed = Int(0, help="the first seed; the seeds are first_seed .. first_seed + num_seeds - 1")
    steps = Int(EXPLORER.steps, help=setting_help("steps"))
    model = AnyTrait(None, allow_none=True, help="model name, path or loaded model; None: capture's default")
    resolution = Int(EXPLORER.resolution, allow_none=True, help="replicate size; None: the capture default (matview.capture.pipeline.capture_sizes)")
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

    def _settings_changed(self, change) -> None:
        if not self._save_settings:
            return
        value = change.new
        if change.name == "model" and value is not None and not isinstance(value, (str, os.PathLike)):
            return  # a loaded model object has no file form
        with self.logged("saving the explorer settings"):
            save_settings(self.workdir, {change.name: str(value) if isinstance(value, os.PathLike) else value})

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

    @traitlets.validate("camera_distance", "light_distance")  # (the light's distance too: the same rule)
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
    def parsed_variant(self) -> Variant:
        """The `variant` trait parsed: the trait holds the name (as the dropdown, the settings file
        and the run records do); the explorer passes this `Variant` on."""
        return variants.get(self.variant)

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
