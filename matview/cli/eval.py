"""`matview eval DATASET --variant V -o report.json`: score a model and baselines on reference materials."""

from __future__ import annotations

import argparse
from pathlib import Path

from matview.cli.arguments import add_setting, integer, number, output_file, positive_distance
from matview.core import variants
from matview.core.geometry import DEFAULT_CAMERA_DISTANCE
from matview.core.settings import EVALUATION

DESCRIPTION = """\
Score SVBRDF estimates against reference materials like the MatFusion paper (DESIGN §6).

DATASET is a folder of material folders (MatFusion layout NAME/{diffuse,specular,roughness,
normals}.png, or metal-rough sets), or one material folder. For the colocated variant a
folder's photos/00.png (a real flash photo) is the input when present; otherwise the input is
the reference rendered under the variant's lighting (colocated: the flash at the camera;
natural and flash-no-flash: direct light from --envmap). The model samples --num-seeds
replicates (seeds 0..N-1) per material; every replicate and every baseline is scored:

  RMSE per map on [0, 1] maps (diffuse/specular linear, normals encoded n*0.5+0.5),
  mean normal angle (degrees), mean LPIPS over the 128-light evaluation dome, and LPIPS of
  the re-render under the capture lighting against the input.

Selections (the report's "selections"): fixed_seed (seed 0), render_error (the capture's
ranking), consensus (the medoid of the replicates), oracle (best dome LPIPS) and replicate_mean
(the mean over all replicates); with features recorded, the rankers' leave-one-material-out
cross-validated picks (render error, consensus, learned) under "selection".
Baselines: flat (constant diffuse whose flash render has the photo's mean), photo (the photo
as diffuse), first-step (the model's x0 estimate at the first sampler step), optimise
(gradient descent on the maps through the differentiable renderer, TV prior).

Writes the JSON report (rewritten after each material; rerunning the same command resumes an
interrupted eval, and a larger --limit extends a smaller one), a Markdown table next to it
(.md) and figures in <report>-figures/: bars.png and NAME-grid.png (columns: input,
reference, replicates in rank order; rows: capture lighting and two novel lights).
Real photos: the camera distance is a guess (%(distance)s, about 45 degrees); their framing may
differ from the render geometry, which shows in the input LPIPS of the reference row."""


def register(subparsers: argparse._SubParsersAction) -> None:
    from matview.diffusion.models import MAX_RESOLUTION, MIN_RESOLUTION
    from matview.render import RENDERERS

    parser = subparsers.add_parser(
        "eval",
        help="score a model and baselines on a folder of reference materials (JSON + Markdown + figures)",
        description=DESCRIPTION % {"distance": DEFAULT_CAMERA_DISTANCE},
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("dataset", type=Path, metavar="DATASET", help="folder of reference material folders")
    parser.add_argument("--variant", required=True, choices=variants.CONDITIONAL_NAMES,
                        help="model variant (which input the model takes)")
    add_setting(parser, "num_seeds", EVALUATION, help="replicates per material, seeds 0..N-1 (default: %(default)s)")
    add_setting(parser, "steps", EVALUATION)
    parser.add_argument("--model", default=None,
                        help="embedded or installed model name (`matview models list`) or checkpoint folder (default: the embedded model of the variant; "
                             "an untrained small network, said so in the report, while none is embedded)")
    add_setting(parser, "sampler", EVALUATION)
    parser.add_argument("--size", type=integer(MIN_RESOLUTION, MAX_RESOLUTION), default=256, help="evaluation resolution, maps and photos (default 256)")
    parser.add_argument("--baselines", default="all",
                        help="comma-separated subset of flat,photo,first-step,optimise, or all, or none (default all)")
    parser.add_argument("--limit", type=integer(1, 10**9), default=None, help="evaluate only the first K materials (by name)")
    add_setting(parser, "camera_distance", EVALUATION, type=positive_distance)
    add_setting(parser, "flash_geometry", EVALUATION)
    add_setting(parser, "reshade_condition", EVALUATION)
    parser.add_argument("--envmap", type=Path, default=None,
                        help="equirectangular HDR (EXR) lighting the rendered inputs of the natural and flash-no-flash variants")
    parser.add_argument("--lpips-gamma", type=number(0.1, 10), default=1.0,
                        help="LPIPS compares clip(render)^(1/gamma); 1 (default) compares linear renders like the "
                             "reference score.py, 2.2 display-encoded ones")
    parser.add_argument("--dome-lights", type=integer(1, 4096), default=128, help="evaluation dome lights (default 128, the paper's)")
    parser.add_argument("--dome-renderer", choices=list(RENDERERS), default="auto",
                        help="renderer of the dome images: gl (OpenGL, same formulas, faster on a CPU), torch, or "
                             "auto (gl when an OpenGL context can be made; default)")
    parser.add_argument("--optimise-steps", type=integer(0, 100000), default=200, help="Adam steps of the optimisation baseline (default 200)")
    parser.add_argument("--optimise-smoothness", type=number(0, 1e6), default=0.02, metavar="W",
                        help="weight of the optimisation baseline's total-variation prior (default 0.02)")
    for name in ("photo_guidance", "photo_guidance_iterations", "photo_guidance_warm_start", "fit_exposure",
                 "guidance_scale"):
        add_setting(parser, name, EVALUATION)
    parser.add_argument("--capture-size", type=integer(MIN_RESOLUTION, MAX_RESOLUTION), default=None,
                        help="capture at this size (e.g. 1024: tiled diffusion) and score its replicates "
                             "area-averaged to --size (default: capture at --size)")
    for name in ("sample_resolution", "refine_iterations", "finish_steps", "precision", "batch_size", "device"):
        add_setting(parser, name, EVALUATION)
    parser.add_argument("--no-figures", action="store_true", help="skip the bar chart and the grid images")
    parser.add_argument("-o", "--output", type=output_file, required=True, metavar="REPORT.json", help="report file to write")
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from matview.evaluation.evaluate import EvalSettings, evaluate, markdown_table, parse_baselines

    if args.output.suffix.lower() != ".json":
        raise ValueError(f"-o {args.output}: the report is JSON; name it REPORT.json")
    baselines = parse_baselines(args.baselines)
    settings = EvalSettings(
        variant=variants.get(args.variant), num_seeds=args.num_seeds, steps=args.steps, sampler=args.sampler, size=args.size,
        baselines=baselines, limit=args.limit, camera_distance=args.camera_distance,
        flash_geometry=args.flash_geometry, reshade_condition=args.reshade_condition, lpips_gamma=args.lpips_gamma,
        dome_lights=args.dome_lights, optimise_steps=args.optimise_steps,
        optimise_smoothness=args.optimise_smoothness, dome_renderer=args.dome_renderer,
        batch_size=args.batch_size, device=args.device, photo_guidance=args.photo_guidance,
        guidance_scale=args.guidance_scale, photo_guidance_iterations=args.photo_guidance_iterations,
        photo_guidance_warm_start=args.photo_guidance_warm_start, fit_exposure=args.fit_exposure,
        capture_size=args.capture_size, sample_resolution=args.sample_resolution,
        refine_iterations=args.refine_iterations, finish_steps=args.finish_steps, precision=args.precision,
    )
    envmap = None
    if args.envmap is not None:
        from matview.render.envlight import EnvironmentMap

        envmap = EnvironmentMap.load(args.envmap)
    report = evaluate(args.dataset, settings, model=args.model, out=args.output, envmap=envmap,
                      figures=not args.no_figures)
    print(markdown_table(report))
    print(f"report: {args.output}; table: {args.output.with_suffix('.md')}"
          + ("" if args.no_figures else f"; figures: {args.output.with_name(args.output.stem + '-figures')}"))
    return 0
