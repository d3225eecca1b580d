"""`matview capture PHOTO [PHOTO2] -o OUT`: photo(s) in, ranked replicate SVBRDFs out."""

from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path

from matview.cli.arguments import (
    MAX_SEED,
    MAX_SEEDS,
    device,
    integer,
    number,
    output_folder,
    positive_distance,
)
from matview.core import variants
from matview.core.defaults import DEFAULT_FIT_EXPOSURE, DEFAULT_PHOTO_GUIDANCE, DEFAULT_PHOTO_GUIDANCE_WARM_START
from matview.core.geometry import DEFAULT_CAMERA_DISTANCE, fov_to_distance

DESCRIPTION = """\
Estimate SVBRDFs (diffuse, specular, roughness, normal maps) of a flat material from a photo
with a MatFusion-style diffusion model. One replicate is sampled per seed; each is re-rendered
under the capture lighting and ranked by its LPIPS render error against the photo (1 = best).

Writes OUT/seed-NNNN/{diffuse,specular,roughness,normals}.png per replicate (MatFusion layout)
and OUT/ranking.json: a list of {"seed", "render_error", "rank", "features"} ordered by rank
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

examples:
  matview capture photo.jpg --variant colocated --num-seeds 10 -o out/photo
  matview capture flash.png noflash.png --variant flash-no-flash --seeds 3,7 -o out/pair
  matview capture photo.jpg --fov 60 --steps 30 --sampler dpmpp_2m -o out/wide"""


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
    """The sampling, geometry, guidance and output options `capture` and `capture-batch` share."""
    from matview.capture import PRECISIONS
    from matview.diffusion.samplers import SAMPLERS
    from matview.core.materials import SAVE_FORMATS
    from matview.diffusion.models import MAX_RESOLUTION

    parser.add_argument("--variant", default=variants.COLOCATED.name, choices=variants.CONDITIONAL_NAMES,
                        help="how the photo was lit (default: colocated, i.e. a flash next to the lens)")
    seeds = parser.add_mutually_exclusive_group()
    seeds.add_argument("--num-seeds", type=integer(1, MAX_SEEDS), default=10, metavar="N",
                       help="number of replicates, seeds 0..N-1 (default: 10)")
    seeds.add_argument("--seeds", type=_seed_list, metavar="A,B,...", help="explicit replicate seeds, e.g. 3,7,11")
    parser.add_argument("--steps", type=integer(1, 1000), default=20, help="sampler steps (default: 20)")
    parser.add_argument("--sampler", default="euler_a", choices=list(SAMPLERS),
                        help="sampler (default: euler_a, the paper's Euler-ancestral)")
    parser.add_argument("--model", default=None, metavar="NAME|PATH",
                        help="embedded or installed model name (`matview models list`; `matview import-weights ARCHIVE` "
                        "installs a released one) or checkpoint folder (default: the embedded model for the variant)")
    geometry = parser.add_mutually_exclusive_group()
    geometry.add_argument("--camera-distance", type=positive_distance, default=None, metavar="D",
                          help="camera (and flash) distance in units of half the photographed width "
                          f"(default: {DEFAULT_CAMERA_DISTANCE}, i.e. a 45° field of view)")
    geometry.add_argument("--fov", type=number(0.01, 179), default=None, metavar="DEG",
                          help="the camera's full field of view across the cropped square, in degrees "
                          "(instead of --camera-distance; distance = 1/tan(fov/2))")
    parser.add_argument("--resolution", type=integer(1, MAX_RESOLUTION), default=None, metavar="S",
                        help="replicate size in pixels (default: the model's own, recorded at export; "
                        "the embedded models: 128)")
    parser.add_argument("--tile", type=integer(0, MAX_RESOLUTION), default=None, metavar="W",
                        help="tiled diffusion: denoise replicates larger than W in overlapping W x W windows, "
                        "each with its part of the photo's geometry (default: twice the model's own size, so "
                        "the embedded models tile above 256; 0: never)")
    parser.add_argument("--tile-overlap", type=integer(0, MAX_RESOLUTION), default=None, metavar="P",
                        help="pixels neighbouring windows share (default: W/4)")
    parser.add_argument("--ranking", default="render_error", choices=["render_error", "consensus", "learned"],
                        help="how the replicates are ranked: render_error (the paper's: LPIPS under the capture "
                        "lighting), consensus (the medoid, closest to the other replicates first) or learned "
                        "(with --ranker; see matview session fit-ranker)")
    parser.add_argument("--ranker", default=None, metavar="RANKER.json",
                        help="the learned ranker for --ranking learned (written by matview session fit-ranker)")
    parser.add_argument("--tileable", action="store_true",
                        help="maps that tile without a seam: the photo is cross-faded with its mirror image near the "
                        "edges, the network wraps around them (circular padding, or windows that wrap when tiled); "
                        "the seam metric (matview.capture.tileable.seam_ratios) goes into ranking.json")
    parser.add_argument("--batch-size", type=integer(1, MAX_SEEDS), default=None, metavar="B",
                        help="replicates sampled together (default: all that fit; results do not depend on it)")
    parser.add_argument("--max-memory", type=number(0.05, 1 << 20), default=None, metavar="GIB",
                        help="GiB a tiled capture's maps and network may take (default: half the available memory); "
                        "replicates that do not fit are sampled in further batches")
    parser.add_argument("--device", type=device, default=None, help="torch device, e.g. cpu or cuda (default: cuda if available)")
    parser.add_argument("--precision", default="auto", choices=list(PRECISIONS),
                        help="network arithmetic: auto = bf16 autocast on CUDA, float32 on CPU; bf16 on a CPU "
                        "with bf16 instructions is ~1.5x faster and changes replicates slightly")
    parser.add_argument("--guidance-scale", type=number(-100, 100), default=1.0, metavar="S",
                        help="classifier-free guidance against an unconditional backbone (default: 1, i.e. off, "
                        "the paper's setting)")
    parser.add_argument("--null-model", default=None, metavar="NAME|PATH",
                        help="unconditional backbone for --guidance-scale (default: the embedded one)")
    parser.add_argument("--photo-guidance", type=number(0, 100), default=DEFAULT_PHOTO_GUIDANCE, metavar="S",
                        help="pull every x0 estimate towards maps that re-render to the photo (strength S, "
                        "1 recommended; default %(default)s, matview.core.defaults.DEFAULT_PHOTO_GUIDANCE, shared with "
                        "the explorer; 0: the model sampled as the paper does). Better fits, "
                        "about 3x the sampling time on a CPU; see matview.capture.photo_guidance")
    parser.add_argument("--photo-guidance-iterations", type=integer(1, 1000), default=None, metavar="N",
                        help="Adam steps of the photo-consistency step per sampler step (default 32; "
                        "8 takes about 1.7x the plain sampling time and fits the photo less closely)")
    parser.add_argument("--photo-guidance-warm-start", action=argparse.BooleanOptionalAction,
                        default=DEFAULT_PHOTO_GUIDANCE_WARM_START,
                        help="start each sampler step's photo-consistency iterations where the previous step's ended "
                        "(default: %(default)s)")
    parser.add_argument("--fit-exposure", action=argparse.BooleanOptionalAction, default=DEFAULT_FIT_EXPOSURE,
                        help="treat the photo's brightness as unknown (real flash photos are 0.5-3x brighter than the "
                        "assumed flash): photo guidance fits it per replicate and the ranking compares renders at their "
                        "best brightness (default: %(default)s)")
    parser.add_argument("--format", default="png", choices=list(SAVE_FORMATS),
                        help="map file format (default: png, 8-bit)")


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
        print("rank  seed  render error  folder" + ("     worst seam ratio (1: seamless)" if args.tileable else ""))
        for row in result.ranking():
            error = "n/a" if row["render_error"] is None else f"{row['render_error']:.4f}"
            seam = ""
            if "seams" in row:
                name = max(row["seams"], key=row["seams"].get)
                seam = f"  {row['seams'][name]:>6.2f} ({name})"
            print(f"{row['rank']:>4}  {row['seed']:>4}  {error:>12}  {seed_folder_name(row['seed'])}{seam}")
    return 0


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    print(f"matview capture: warning: {message}", file=sys.stderr, flush=True)


def camera_distance_of(args: argparse.Namespace) -> float:
    """--camera-distance, or the distance of --fov, or the default."""
    if args.fov is not None:
        return fov_to_distance(args.fov)
    return args.camera_distance if args.camera_distance is not None else DEFAULT_CAMERA_DISTANCE


def capture_arguments(args: argparse.Namespace, distance: float) -> dict:
    """`matview.capture.capture` keyword arguments of the shared options (no photos, out, progress)."""
    return dict(
        variant=variants.get(args.variant), seeds=args.seeds, num_seeds=args.num_seeds, steps=args.steps, sampler=args.sampler,
        model=args.model, camera_distance=distance, batch_size=args.batch_size, device=args.device,
        resolution=args.resolution, format=args.format, guidance_scale=args.guidance_scale, null_model=args.null_model,
        precision=args.precision, photo_guidance=args.photo_guidance,
        photo_guidance_iterations=args.photo_guidance_iterations,
        photo_guidance_warm_start=args.photo_guidance_warm_start, fit_exposure=args.fit_exposure, tile=args.tile,
        tile_overlap=args.tile_overlap, tileable=args.tileable, ranking=args.ranking, ranker=args.ranker,
        max_memory=None if args.max_memory is None else args.max_memory * 2**30,
    )


def _capture(capture, args: argparse.Namespace, distance: float):
    return capture(args.photos, progress=not args.quiet, out=args.out, **capture_arguments(args, distance))
