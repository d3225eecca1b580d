"""`matview capture PHOTO [PHOTO2] -o OUT`: photo(s) in, ranked replicate SVBRDFs out."""

from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path

from matview.cli.arguments import (
    MAX_SEED,
    MAX_SEEDS,
    add_setting,
    number,
    output_folder,
    positive_distance,
    settings_from_args,
)
from matview.core.geometry import fov_to_distance
from matview.core.settings import CAPTURE, FIELDS, CaptureSettings, setting_help

DESCRIPTION = """\
Estimate SVBRDFs (diffuse, specular, roughness, normal maps) of a flat material from a photo
with a MatFusion-style diffusion model. One replicate is sampled per seed; each is re-rendered
under the capture lighting and ranked by its LPIPS render error against the photo (1 = best).

Writes OUT/seed-NNNN/{diffuse,specular,roughness,normals}.png per replicate (MatFusion layout)
and OUT/ranking.json: a list of {"seed", "render_error", "rank", "baked_light", "features"} ordered by rank
(--ranking: render error, the paper's; consensus; or a learned ranker). A capture
into the folder of an earlier one replaces it as a whole, in one step: an interruption leaves
the earlier capture or the new one, never a mix. Other files in OUT are kept; a ranking.json
that is not matview's, or a seed folder holding other files, is refused before sampling.

Variants and their photos:
  colocated       one photo taken with the flash next to the lens (a phone's flash)
  natural         one photo under the ambient light
  flash-no-flash  two photos of the same view: the flash photo, then the no-flash photo

8-bit photos are taken as sRGB-ish (linearised with v^2.2), centre-cropped to a square and
resized to the model's resolution. The same seed gives the same replicate every time.

Flash photos (colocated): by default the paper's flash geometry (at the lens, no falloff). With
--flash-geometry estimate the flash is estimated from the photo (its offset beside the lens, 1/r²
falloff and a radial vignette gain, fitted to the photo's low-pass at the camera distance) and the
ranking and photo guidance render under it, so a phone's falloff is not pushed into the diffuse
map (on photos taken in the paper's geometry it scores worse: benchmarks/README.md); --reshade-condition
also shows the network the photo re-shaded into the paper's flash geometry. The estimate is
recorded in the capture's settings ("flash"); see matview.capture.flash_geometry.

examples:
  matview capture photo.jpg --variant colocated --num-seeds 10 -o out/photo
  matview capture flash.png noflash.png --variant flash-no-flash --seeds 3,7 -o out/pair
  matview capture photo.jpg --fov 60 --steps 30 --sampler dpmpp_2m -o out/wide
  matview capture phone.jpg --flash-geometry estimate-fov -o out/phone    # fov from EXIF or fitted
  matview capture phone.jpg --flash-geometry estimate -o out/phone-est     # the flash estimated, the default distance
  matview capture wide.jpg --crop 0.25,0.2,0.5,0.5 --white-balance auto -o out/cropped
  matview capture tilted.jpg --corners 120,80,520,95,560,470,90,440 --white-balance 10,10,40,40 -o out/face-on"""


def _seed_list(text: str) -> list[int]:
    try:
        seeds = [int(part) for part in text.split(",") if part.strip()]
    except ValueError:
        seeds = []
    if not seeds or any(not 0 <= seed <= MAX_SEED for seed in seeds) or len(seeds) > MAX_SEEDS:
        raise argparse.ArgumentTypeError(
            f"--seeds wants comma-separated non-negative integers like 3,7,11 (at most {MAX_SEEDS} seeds, each "
            f"below 2^63), got {text!r}")
    return seeds


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "capture",
        help="photo(s) of a flat material in, ranked replicate SVBRDFs out",
        description=DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("photos", nargs="+", type=Path, metavar="PHOTO",
                        help="the photo (flash-no-flash: the flash photo, then the no-flash photo)")
    parser.add_argument("-o", "--out", type=output_folder, required=True, metavar="OUT",
                        help="output folder for seed-NNNN/ replicate folders and ranking.json")
    add_capture_options(parser)
    parser.add_argument("--uncertainty", action="store_true",
                        help="also write OUT/uncertainty/{diffuse,specular,roughness,normals}.png|exr: the per-pixel "
                        "spread across the replicates (std; normals: mean angle in degrees), see matview.capture.uncertainty")
    parser.add_argument("--quiet", action="store_true", help="no progress bar or ranking table")
    parser.set_defaults(run=run)


def add_capture_options(parser: argparse.ArgumentParser) -> None:
    """The sampling, geometry, guidance and output options `capture` and `capture-batch` share:
    one per field of `matview.core.settings.CaptureSettings` (flag, help, type and default from
    the field), the variant, seeds and geometry written out for their choices and groups."""
    parser.add_argument("--variant", default=CAPTURE.variant.name, choices=_meta("variant")["choices"],
                        help=setting_help("variant"))
    seeds = parser.add_mutually_exclusive_group()
    add_setting(seeds, "num_seeds")
    seeds.add_argument("--seeds", type=_seed_list, metavar=_meta("seeds")["metavar"], help=setting_help("seeds"))
    for name in ("steps", "sampler"):
        add_setting(parser, name)
    parser.add_argument("--model", default=None, metavar="NAME|PATH",
                        help="embedded or installed model name (`matview models list`; `matview import-weights ARCHIVE` "
                        "installs a released one) or checkpoint folder (default: the embedded model for the variant)")
    geometry = parser.add_mutually_exclusive_group()
    geometry.add_argument("--camera-distance", type=positive_distance, default=None, metavar="D",
                          help=setting_help("camera_distance") + f" (default: {CAPTURE.camera_distance})")
    geometry.add_argument("--fov", type=number(0.01, 179), default=None, metavar="DEG",
                          help="the camera's full field of view across the cropped square, in degrees "
                          "(instead of --camera-distance; distance = 1/tan(fov/2))")
    add_setting(parser, "flash_geometry")
    add_setting(parser, "reshade_condition")
    framing = parser.add_argument_group("framing (before the photo is centre-cropped and resized; see "
                                        "matview.core.framing)")
    for name in ("crop", "corners", "white_balance"):
        add_setting(framing, name)
    for name in ("resolution", "sample_resolution", "refine_iterations", "finish_steps", "tile", "tile_overlap", "ranking", "ranker", "tileable", "batch_size", "max_memory",
                 "device", "precision", "guidance_scale"):
        add_setting(parser, name)
    parser.add_argument("--null-model", default=None, metavar="NAME|PATH",
                        help="unconditional backbone for --guidance-scale (default: the embedded one)")
    for name in ("photo_guidance", "photo_guidance_iterations", "photo_guidance_warm_start", "fit_exposure", "format"):
        add_setting(parser, name)


def _meta(name: str):
    return CaptureSettings.__dataclass_fields__[name].metadata


def run(args: argparse.Namespace) -> int:
    from matview.capture import capture, seed_folder_name

    distance = camera_distance_of(args)
    with warnings.catch_warnings():
        warnings.showwarning = _show_warning
        result = _capture(capture, args, distance)
    if args.uncertainty:
        from matview.capture.uncertainty import replicate_spread, write_uncertainty

        write_uncertainty(replicate_spread(result.replicates), Path(args.out) / "uncertainty")
    if not args.quiet:
        print(f"{len(result.seeds)} replicates ({result.settings['model']}, {args.steps} {args.sampler} steps, "
              f"{result.settings['resolution']}²) in {args.out}")
        print("rank  seed  render error  folder     centre/edge  flash r"
              + ("  worst seam ratio (1: seamless)" if args.tileable else ""))
        for row in result.ranking():
            error = "n/a" if row["render_error"] is None else f"{row['render_error']:.4f}"
            seam = ""
            if "seams" in row:
                name = max(row["seams"], key=row["seams"].get)
                seam = f"  {row['seams'][name]:>6.2f} ({name})"
            baked = row["baked_light"]
            print(f"{row['rank']:>4}  {row['seed']:>4}  {error:>12}  {seed_folder_name(row['seed'])}  "
                  f"{baked['centre_edge_ratio']:>11.3f}  {baked['flash_correlation']:>7.3f}{seam}")
    return 0


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    print(f"matview capture: warning: {message}", file=sys.stderr, flush=True)


def camera_distance_of(args: argparse.Namespace) -> float:
    """--camera-distance, or the distance of --fov, or the default."""
    if args.fov is not None:
        return fov_to_distance(args.fov)
    return args.camera_distance if args.camera_distance is not None else CAPTURE.camera_distance


def capture_settings(args: argparse.Namespace, distance: float) -> CaptureSettings:
    """The CaptureSettings of the shared options. A --fov or --camera-distance given overrides
    what --flash-geometry estimate-fov would estimate: the flash is still estimated, at that distance."""
    settings = settings_from_args(args, camera_distance=distance)
    given = getattr(args, "fov", None) is not None or getattr(args, "camera_distance", None) is not None
    if given and settings.flash_geometry == "estimate-fov":
        settings = settings.replace(flash_geometry="estimate")
    return settings


def capture_arguments(args: argparse.Namespace, distance: float) -> dict:
    """`matview.capture.capture` keyword arguments of the shared options (no photos, out, progress):
    the model, the null model and every field of `capture_settings`."""
    settings = capture_settings(args, distance)
    return dict(model=args.model, null_model=args.null_model, **{name: getattr(settings, name) for name in FIELDS})


def _capture(capture, args: argparse.Namespace, distance: float):
    return capture(args.photos, capture_settings(args, distance), model=args.model, null_model=args.null_model,
                   progress=not args.quiet, out=args.out)
