"""`CaptureSettings`: the one home of a capture's settings and their defaults (DESIGN §7).

What `matview.capture.capture` does with a photo is decided by one frozen, typed record:
`capture(photos, settings)` reads it, `matview capture` / `capture-batch` / `matview eval`
make their options from its fields (`matview.cli.capture.add_setting_options`, each field's
help is its metadata, the way `python -m training.train` does for `TrainingConfig`), the
explorer's traits, saved settings and environment table name its fields, and the capture's
record (`CaptureResult.settings`, the batch records) is its `to_dict()`.

Where an entry point deliberately starts from other values it says so here, once, by name:

| name       | who                                         | differs from CAPTURE                        |
|------------|---------------------------------------------|---------------------------------------------|
| CAPTURE    | `capture()`, `matview capture`, batches     | (the defaults of the fields)                |
| EXPLORER   | the explorer's state                        | 4 seeds: a first look that fits one screen  |
| EVALUATION | `matview eval` (`EvalSettings`)             | no photo guidance, 20 steps: the paper's plain sampling, so scores compare with the paper's |

Importing this module loads nothing heavy (the explorer reads it before torch is loaded).
Names of things that live in heavier layers (samplers, save formats, the resolution bounds)
are given as "module:NAME" references that the CLI resolves when it builds its options.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import os
from dataclasses import dataclass, field
from typing import Any

from matview.core import framing, variants
from matview.core.geometry import DEFAULT_CAMERA_DISTANCE
from matview.core.variants import Variant

#: how a capture ranks its replicates (`matview.capture.selection`): the paper's render error,
#: the consensus (medoid) of the replicates, or a learned pairwise ranker
RANKINGS = ("render_error", "consensus", "learned")
#: the network's arithmetic (`matview.capture.pipeline.autocast_dtype`)
PRECISIONS = ("auto", "fp32", "bf16")
#: replicates per capture or evaluation
MAX_SEEDS = 1000
#: the Adam iterations of photo guidance's photo-consistency step per sampler step (with the default 8
#: Euler-A steps; 20 steps were guided with 32 before issue 30's table)
DEFAULT_PHOTO_GUIDANCE_ITERATIONS = 8
#: the Adam iterations that refine replicates sampled below the capture's size (`matview.capture.refine`)
DEFAULT_REFINE_ITERATIONS = 16
#: the sampler steps an unguided capture sampled below its size runs at full size on its enlarged
#: estimate (`matview.capture.pipeline`; benchmarks/README.md, "Quality versus time": 8 Euler-A steps at
#: 128² finished at 256² score better than 8 at 256²; with 1 finishing step better than with 3, in 0.6 of their time)
DEFAULT_FINISH_STEPS = 1
#: what a capture assumes about the flash photo's light (`matview.capture.flash_geometry`): estimate
#: the flash (its offset beside the lens, 1/r² falloff, a radial gain) at the camera distance,
#: also estimate the field of view (EXIF focal length, else fitted), the paper's geometry with the light
#: beyond it fitted per replicate as a smooth gain (fitted-gain), or the paper's geometry
FLASH_GEOMETRIES = ("estimate", "estimate-fov", "fitted-gain", "paper")


def _setting(default: Any, help: str, **cli: Any):
    """A field with its help text and how the command line offers it: `low`/`high` bounds (a
    number or a "module:NAME" reference), `choices` (a tuple or a "module:NAME" reference),
    `metavar`, `parse` (a "module:NAME" argparse type), `scale` (the command line's unit in
    the field's: --max-memory is GiB, the field bytes), `cli=False` for fields an entry point
    offers in its own way."""
    return field(default=default, metadata={"help": help, **cli})


@dataclass(frozen=True)
class CaptureSettings:
    """Everything that decides a capture besides its photos and model (`matview.capture.capture`).

    A name given as `variant` is parsed here (the entry point); every field is checked on
    construction, with a ValueError that names it. `replace(**changes)` gives a checked copy.
    """

    variant: Variant = _setting(variants.COLOCATED, "how the photo was lit (default: colocated, i.e. a flash next "
                                "to the lens)", choices=variants.CONDITIONAL_NAMES, cli=False)
    seeds: tuple[int, ...] | None = _setting(None, "explicit replicate seeds, e.g. 3,7,11", metavar="A,B,...",
                                             cli=False)
    num_seeds: int = _setting(10, "number of replicates, seeds 0..N-1", low=1, high=MAX_SEEDS, metavar="N")
    steps: int = _setting(8, "sampler steps (the paper's: 20 with euler_a)", low=1, high=1000)
    sampler: str = _setting("euler_a", "sampler (euler_a: the paper's Euler-ancestral, with 8 steps the best quality "
                            "per second of benchmarks/README.md's quality-versus-time table)",
                            choices="matview.diffusion.samplers:SAMPLERS")
    camera_distance: float = _setting(DEFAULT_CAMERA_DISTANCE, "camera (and flash) distance in units of half the "
                                      f"photographed width ({DEFAULT_CAMERA_DISTANCE}: a 45° field of view)",
                                      metavar="D", cli=False)
    flash_geometry: str = _setting("fitted-gain", "the flash photo's light: fitted-gain (the default: the paper's "
                                   "flash, and the light a photo has beyond it, a phone's falloff, vignette and offset "
                                   "flash, fitted per replicate as a smooth gain that the ranking and photo guidance "
                                   "render with, so the maps need not carry it), paper (the paper's flash alone: at the "
                                   "lens, no falloff), estimate (fit the flash's offset beside the lens, its 1/r² "
                                   "falloff and a radial vignette gain to the photo, at the camera distance; the ranking "
                                   "and photo guidance render under the estimate, and with --reshade-condition the "
                                   "condition is re-shaded to the paper's geometry) or estimate-fov (the same, and the "
                                   "field of view too: EXIF focal length when present, else fitted; --fov / "
                                   "--camera-distance fix it)",
                                   choices=FLASH_GEOMETRIES)
    reshade_condition: bool = _setting(False, "with an estimated flash geometry, also re-shade the photo the network "
                                       "is conditioned on into the paper's geometry (the estimated falloff and "
                                       "vignette divided out); off: the network sees the photo as it is and only the "
                                       "ranking and photo guidance use the estimate (benchmarks/README.md: the "
                                       "re-shading hurt specular and textured photos, where the fit mistakes the "
                                       "highlight or the texture for falloff)")
    crop: tuple[float, ...] | None = _setting(None, "keep only this rectangle of the photo: X,Y,W,H in pixels (X, Y: "
                                              "its top-left corner) or, all at most 1, in fractions of the photo's "
                                              "width and height (0.25,0,0.5,1: the middle half); a crop that is not "
                                              "square is then centre-cropped to a square", metavar="X,Y,W,H",
                                              parse="matview.cli.arguments:crop")
    corners: tuple[float, ...] | None = _setting(None, "perspective rectification: the four corners of a square patch "
                                                 "of the material in the photo (pixels or fractions, any order); the "
                                                 "photo is warped so they become a square (the explorer: four clicks "
                                                 "on the photo); instead of a crop",
                                                 metavar="X1,Y1,...,X4,Y4", parse="matview.cli.arguments:corners")
    white_balance: str | tuple[float, ...] | None = _setting(
        None, "white balance: X,Y,W,H of a grey or white patch anywhere in the photo (pixels or fractions), or auto "
        "(grey world on the framed photo's low-pass); per-channel gains on the linear photo, recorded in the "
        "capture's settings (white_balance_gains)", metavar="auto|X,Y,W,H", parse="matview.cli.arguments:white_balance")
    resolution: int | None = _setting(None, "replicate size in pixels (default: with photo guidance twice the model's "
                                      "own size, recorded at export, sampled at the model's size and refined, see "
                                      "--sample-resolution; without it the model's own; the embedded models: 256 / 128)", low=1, high="matview.diffusion.models:MAX_RESOLUTION",
                                      metavar="S")
    sample_resolution: int | None = _setting(None, "the size the network samples at; below --resolution the "
                                             "replicates are then enlarged to --resolution and fitted to the photo "
                                             "there (--refine-iterations Adam steps of photo guidance's objective; "
                                             "matview.capture.refine), at a fraction of the cost of sampling at full "
                                             "size (default: the model's own size when --resolution is above it and at most "
                                             "twice it, else --resolution; unguided replicates are then finished at "
                                             "full size, --finish-steps)", low=1,
                                             high="matview.diffusion.models:MAX_RESOLUTION", metavar="S")
    refine_iterations: int = _setting(DEFAULT_REFINE_ITERATIONS, "Adam steps of the fit that refines replicates "
                                      "sampled below --resolution", low=1, high=1000, metavar="N")
    finish_steps: int = _setting(DEFAULT_FINISH_STEPS, "without photo guidance, replicates sampled below --resolution "
                                 "run the last N (at most all) of the --steps sampler steps again at full size, from their enlarged "
                                 "estimate re-noised to that step's noise level (0: sampled at full size, or only enlarged when "
                                 "--sample-resolution asks for less)", low=0, high=1000,
                                 metavar="N")
    tile: int | None = _setting(None, "tiled diffusion: denoise replicates larger than W in overlapping W x W windows, "
                                "each with its part of the photo's geometry (default: twice the model's own size, so "
                                "the embedded models tile above 256; 0: never)",
                                low=0, high="matview.diffusion.models:MAX_RESOLUTION", metavar="W")
    tile_overlap: int | None = _setting(None, "pixels neighbouring windows share (default: W/4)",
                                        low=0, high="matview.diffusion.models:MAX_RESOLUTION", metavar="P")
    ranking: str = _setting(RANKINGS[0], "how the replicates are ranked: render_error (the paper's: LPIPS under the "
                            "capture lighting), consensus (the medoid, closest to the other replicates first) or "
                            "learned (with --ranker; see matview session fit-ranker)", choices=RANKINGS)
    ranker: Any = _setting(None, "the learned ranker for --ranking learned (written by matview session fit-ranker; "
                           "in Python also a PairwiseRanker)", metavar="RANKER.json")
    tileable: bool = _setting(False, "maps that tile without a seam: the photo is cross-faded with its mirror image "
                              "near the edges, the network wraps around them (circular padding, or windows that wrap "
                              "when tiled); the seam metric (matview.capture.tileable.seam_ratios) goes into "
                              "ranking.json")
    batch_size: int | None = _setting(None, "replicates sampled together (default: all that fit; results do not "
                                      "depend on it)", low=1, high=MAX_SEEDS, metavar="B")
    max_memory: float | None = _setting(None, "GiB a tiled capture's maps and network may take (default: half the "
                                        "available memory); replicates that do not fit are sampled in further batches "
                                        "(the field: bytes)", low=0.05, high=1 << 20, metavar="GIB", scale=2**30)
    device: str | None = _setting(None, "torch device, e.g. cpu or cuda (default: cuda if available)",
                                  parse="matview.cli.arguments:device")
    precision: str = _setting(PRECISIONS[0], "network arithmetic: auto = bf16 autocast on CUDA, and on a CPU with bf16 "
                              "instructions (there the network runs a replicate a call, so replicates stay independent "
                              "of the batch; measured: the same scores in less time), float32 otherwise; bf16 changes "
                              "replicates slightly",
                              choices=PRECISIONS)
    guidance_scale: float = _setting(1.0, "classifier-free guidance against an unconditional backbone (1: off, the "
                                     "paper's setting)", low=-100, high=100, metavar="S")
    photo_guidance: float = _setting(1.0, "pull every x0 estimate towards maps that re-render to the photo (strength "
                                     "S, 1 recommended; 0: the network's samples as they are, the paper's sampling with --steps 20). Better fits, about 1.6x the sampling time on a CPU with the default "
                                     "8 iterations; see matview.capture.photo_guidance",
                                     low=0, high=100, metavar="S")
    photo_guidance_iterations: int | None = _setting(None, "Adam steps of the photo-consistency step per sampler step "
                                                     f"(default {DEFAULT_PHOTO_GUIDANCE_ITERATIONS}; 32 with the paper's 20 Euler-A steps fits closer, ~5x the time; 8 takes about 1.7x "
                                                     "the plain sampling time and fits the photo less closely)",
                                                     low=1, high=1000, metavar="N")
    photo_guidance_warm_start: bool = _setting(False, "start each sampler step's photo-consistency iterations where "
                                               "the previous step's ended")
    fit_exposure: bool = _setting(False, "treat the photo's brightness as unknown (real flash photos are 0.5-3x "
                                  "brighter than the assumed flash): photo guidance fits it per replicate and the "
                                  "ranking compares renders at their best brightness")
    format: str = _setting("png", "map file format (png: 8-bit)", choices="matview.core.materials:SAVE_FORMATS")

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        set_(self, "variant", variants.get(self.variant))
        if self.seeds is not None:
            set_(self, "seeds", check_seeds(self.seeds))
        _positive_int("num_seeds", self.num_seeds)
        _positive_int("steps", self.steps)
        if not isinstance(self.sampler, str):
            raise ValueError(f"sampler must be a sampler's name, got {self.sampler!r}")
        if not (isinstance(self.camera_distance, numbers.Real) and 0 < self.camera_distance < math.inf):
            raise ValueError(f"camera distance must be a positive finite number, got {self.camera_distance}")
        framing.Framing(self.crop, self.corners, self.white_balance)  # ValueErrors naming the setting
        for name, check in (("crop", framing.check_box), ("corners", framing.check_corners),
                            ("white_balance", framing.check_white_balance)):
            if getattr(self, name) is not None:
                set_(self, name, check(getattr(self, name)))
        if self.flash_geometry not in FLASH_GEOMETRIES:
            raise ValueError(f"unknown flash geometry {self.flash_geometry!r}: expected one of {', '.join(FLASH_GEOMETRIES)}")
        if self.tile is not None and (isinstance(self.tile, bool) or not isinstance(self.tile, int) or self.tile < 0):
            raise ValueError(f"tile must be a window size in pixels (0: untiled), got {self.tile!r}")
        if self.sample_resolution is not None:
            _positive_int("sample_resolution", self.sample_resolution)
            if self.resolution is not None and self.sample_resolution > self.resolution:
                raise ValueError(f"sample_resolution {self.sample_resolution} is above resolution {self.resolution}: the "
                                 "network samples at most at the capture's size")
        _positive_int("refine_iterations", self.refine_iterations)
        if isinstance(self.finish_steps, bool) or not isinstance(self.finish_steps, int) or self.finish_steps < 0:
            raise ValueError(f"finish_steps must be a non-negative integer, got {self.finish_steps!r}")
        if self.ranking not in RANKINGS:
            raise ValueError(f"unknown ranking {self.ranking!r}: expected one of {', '.join(RANKINGS)}")
        if self.batch_size is not None and (isinstance(self.batch_size, bool) or not isinstance(self.batch_size, int)
                                            or self.batch_size < 1):
            raise ValueError(f"batch_size must be a positive integer, got {self.batch_size!r}")
        if self.max_memory is not None and not (isinstance(self.max_memory, numbers.Real)
                                                and 0 < self.max_memory < math.inf):
            raise ValueError(f"max_memory must be a positive number of bytes, got {self.max_memory!r}")
        if self.precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {', '.join(PRECISIONS)}, got {self.precision!r}")
        if not 0 <= self.photo_guidance < math.inf:
            raise ValueError(f"photo guidance must be >= 0 and finite (0: off), got {self.photo_guidance}")
        if not math.isfinite(self.guidance_scale):
            raise ValueError(f"guidance scale must be a finite number (1: off), got {self.guidance_scale}")
        iterations = self.photo_guidance_iterations
        if iterations is not None and (isinstance(iterations, bool) or not isinstance(iterations, int) or iterations < 1):
            raise ValueError(f"photo guidance iterations must be a positive integer, got {iterations!r}")
        if self.photo_guidance and not self.variant.conditional:
            raise ValueError("photo guidance needs a photo: use a conditional variant or photo guidance 0")

    def replace(self, **changes: Any) -> CaptureSettings:
        """A checked copy with `changes` (field names; TypeError naming an unknown one)."""
        unknown = sorted(set(changes) - set(FIELDS))
        if unknown:
            raise TypeError(f"unknown capture setting(s) {unknown}; expected some of {list(FIELDS)}")
        return dataclasses.replace(self, **changes)

    @property
    def iterations(self) -> int:
        """Photo guidance's iterations per sampler step: `photo_guidance_iterations`, else the default."""
        return DEFAULT_PHOTO_GUIDANCE_ITERATIONS if self.photo_guidance_iterations is None else self.photo_guidance_iterations

    @property
    def seed_list(self) -> list[int]:
        """The replicates' seeds: `seeds`, else 0..num_seeds-1."""
        return list(self.seeds) if self.seeds is not None else list(range(self.num_seeds))

    def to_dict(self) -> dict[str, Any]:
        """The settings as JSON values, what a capture records: the variant by name, the seeds
        as a list; settings that take no effect are None (photo guidance's iterations and warm
        start when it is off, the ranker of a ranking other than learned; a PairwiseRanker
        given as an object is "given")."""
        out = {}
        for name in FIELDS:
            value = getattr(self, name)
            if isinstance(value, Variant):
                value = value.name
            elif isinstance(value, tuple):
                value = list(value)
            elif isinstance(value, os.PathLike):
                value = os.fspath(value)
            out[name] = value
        if not self.photo_guidance:
            out["photo_guidance_iterations"] = out["photo_guidance_warm_start"] = None
        below = self.sample_resolution is not None and self.sample_resolution != self.resolution
        if not below or not self.photo_guidance:
            out["refine_iterations"] = None
        if not below or self.photo_guidance or not self.finish_steps:
            out["finish_steps"] = None
        if self.ranking != "learned":
            out["ranker"] = None
        elif self.ranker is not None and not isinstance(self.ranker, (str, os.PathLike)):
            out["ranker"] = "given"
        for name in ("camera_distance", "guidance_scale", "photo_guidance"):
            out[name] = float(out[name])
        return out


#: the field names, in order
FIELDS: tuple[str, ...] = tuple(f.name for f in dataclasses.fields(CaptureSettings))


def setting_help(name: str) -> str:
    """The help text of field `name`."""
    return CaptureSettings.__dataclass_fields__[name].metadata["help"]


def check_seeds(seeds: Any) -> tuple[int, ...]:
    """Explicit replicate seeds as a tuple: distinct, non-negative, at least one; else a ValueError."""
    seeds = tuple(int(seed) for seed in seeds)
    if not seeds:
        raise ValueError("seeds must list at least one seed")
    if any(seed < 0 for seed in seeds):
        raise ValueError(f"seeds must be non-negative integers, got {list(seeds)}")
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"seeds must be distinct (a seed always gives the same replicate), got {list(seeds)}")
    return seeds


def _positive_int(name: str, value: Any) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{name} must be a positive integer, got {value!r}")


#: `capture`, `matview capture` and `matview capture-batch`: the fields' defaults
CAPTURE = CaptureSettings()
#: the explorer: 4 seeds, a first look that fits on one screen and finishes sooner than 10
EXPLORER = CAPTURE.replace(num_seeds=4)
#: `matview eval`: the model sampled and ranked as the paper does (no photo guidance, the paper's flash), so its
#: scores compare with the paper's
EVALUATION = CAPTURE.replace(photo_guidance=0.0, steps=20, flash_geometry="paper")
