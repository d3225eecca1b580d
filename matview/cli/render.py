"""`matview render MATERIAL --light ... -o OUT`: render a material with the GGX renderer."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np
import torch

from matview.cli.arguments import MAX_COORDINATE, MAX_IMAGE_SIZE, device, integer, number, output_file, positive_distance
from matview.core.geometry import DEFAULT_CAMERA_DISTANCE, DISPLAY_GAMMA, DOME_RADIUS, to_display

DESCRIPTION = """\
Render a material (a MatFusion-layout folder, a metal-rough set, or an INRIA/strip image) with
matview's GGX point-light renderer, the MatFusion reference formulation: the material is the
plane z = 0 spanning [-1, 1]^2 (x right, y up), seen by a camera at (0, 0, D) looking down,
lit by a unit point light without distance falloff.

Output by extension:
  .exr          linear float RGB, clip(radiance * exposure, 0, 1)
  .png, .jpg    8-bit, the same values gamma-encoded (v^(1/gamma), gamma 2.2)
  .tif, .tiff   16-bit, gamma-encoded like PNG

Examples:
  matview render rocks/ --light colocated -o rocks.png
  matview render rocks/ --light=-1,0.5,2 --fov 45 -o rocks.exr
  matview render rocks/ --light dome --size 128 -o dome.png   (16 x 8 sheet of the 128 dome lights)

Negative coordinates need the --light=X,Y,Z form."""

OUTPUT_DEPTHS = {".exr": "float", ".png": 8, ".jpg": 8, ".jpeg": 8, ".tif": 16, ".tiff": 16}
DOME_COLUMNS = 16


def parse_light(text: str) -> str | tuple[float, float, float]:
    """'colocated', 'dome' or 'X,Y,Z' (z > 0, above the material)."""
    word = text.strip().lower()
    if word in ("colocated", "dome"):
        return word
    parts = text.split(",")
    try:
        values = tuple(float(part) for part in parts)
    except ValueError:
        values = ()
    if len(values) != 3 or not all(math.isfinite(v) and abs(v) <= MAX_COORDINATE for v in values):
        raise argparse.ArgumentTypeError(
            f"expected 'colocated', 'dome' or a position X,Y,Z such as 0.5,-0.2,2 with coordinates within "
            f"±{MAX_COORDINATE:g} (negative numbers: --light=-1,0.5,2), got {text!r}"
        )
    if values[2] <= 0:
        raise argparse.ArgumentTypeError(f"the light must be above the material (Z > 0), got {text!r}")
    return values


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "render",
        help="render a material under a point light (EXR linear float, PNG gamma 2.2)",
        description=DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("material", type=Path, metavar="MATERIAL", help="material folder or image")
    parser.add_argument(
        "--light",
        type=parse_light,
        default="colocated",
        metavar="colocated|dome|X,Y,Z",
        help="'colocated' (a flash at the camera, the default), a light position X,Y,Z, or 'dome' "
        "for a contact sheet of the 128 evaluation-dome lights (radius 2.41)",
    )
    camera = parser.add_mutually_exclusive_group()
    camera.add_argument(
        "--camera-distance",
        type=positive_distance,
        metavar="D",
        help=f"camera height above the material, in half-widths of the material (default {DEFAULT_CAMERA_DISTANCE}, "
        f"a 45° field of view; {DOME_RADIUS} for --light dome)",
    )
    camera.add_argument(
        "--fov", type=number(0.01, 179), metavar="DEG", help="full field of view in degrees instead of a distance: D = 1/tan(fov/2)"
    )
    parser.add_argument("--size", type=integer(1, MAX_IMAGE_SIZE), metavar="N", help="resample the (square) material to N x N first")
    parser.add_argument("--exposure", type=number(high=1e6, above=0), default=1.0, metavar="E", help="multiply radiance by E before clipping (default 1)")
    parser.add_argument("--gamma", type=number(0.1, 10), default=DISPLAY_GAMMA, metavar="G", help="display gamma for PNG/JPEG/TIFF output (default %(default)s)")
    parser.add_argument(
        "--backend", choices=("torch", "gl"), default="torch", help="torch (default) or gl (moderngl on EGL; same formulas)"
    )
    parser.add_argument("--device", type=device, default="cpu", help="torch device for --backend torch (default: cpu)")
    parser.add_argument("-o", "--output", type=output_file, required=True, metavar="OUT", help="output image: .exr, .png, .jpg or .tif")
    parser.set_defaults(run=run)


def camera_distance(args: argparse.Namespace) -> float:
    from matview.core.geometry import DEFAULT_CAMERA_DISTANCE, DOME_RADIUS, fov_to_distance

    if args.fov is not None:
        return fov_to_distance(args.fov)
    if args.camera_distance is not None:
        return args.camera_distance
    return DOME_RADIUS if args.light == "dome" else DEFAULT_CAMERA_DISTANCE


def light_positions(light, distance: float) -> np.ndarray:
    """(M, 3) float32 light positions for a parsed --light value."""
    from matview.render import dome_lights

    if light == "colocated":
        return np.array([[0.0, 0.0, distance]], dtype=np.float32)
    if light == "dome":
        return dome_lights().numpy()
    return np.array([light], dtype=np.float32)


def render_images(svbrdf: torch.Tensor, lights: np.ndarray, distance: float, exposure: float, backend: str, device: str) -> np.ndarray:
    """(10, H, W) material under (M, 3) lights → (M, H, W, 3) clipped linear float32."""
    from matview.render import open_renderer

    height, width = svbrdf.shape[-2:]
    if backend == "gl" and height != width:
        raise ValueError(f"--backend gl renders square materials; this one is {width}x{height} (use --size N)")
    svbrdf = svbrdf.to(device)
    with open_renderer(backend, height) as renderer, torch.no_grad():
        images = renderer.relight(svbrdf[None], torch.from_numpy(lights).to(device), distance, exposure=exposure)[0]
    return images.permute(0, 2, 3, 1).cpu().numpy()


def contact_sheet(images: np.ndarray, columns: int = DOME_COLUMNS) -> np.ndarray:
    """(M, H, W, 3) → one (rows·H, columns·W, 3) image, row-major, unused tiles black."""
    count, height, width, channels = images.shape
    rows = math.ceil(count / columns)
    sheet = np.zeros((rows, columns, height, width, channels), dtype=images.dtype)
    sheet.reshape(rows * columns, height, width, channels)[:count] = images
    return sheet.transpose(0, 2, 1, 3, 4).reshape(rows * height, columns * width, channels)


def run(args: argparse.Namespace) -> int:
    from matview.core.io import write_image
    from matview.core.materials import load_material

    extension = args.output.suffix.lower()
    if extension not in OUTPUT_DEPTHS:
        raise ValueError(f"{args.output}: unsupported output type {extension or '(none)'}; use one of {', '.join(OUTPUT_DEPTHS)}")
    svbrdf = load_material(args.material, size=args.size).tensor
    distance = camera_distance(args)
    images = render_images(svbrdf, light_positions(args.light, distance), distance, args.exposure, args.backend, args.device)
    image = contact_sheet(images) if args.light == "dome" else images[0]
    if not np.isfinite(image).all():
        raise ValueError(f"the render holds NaN/Inf values (light {args.light}, camera distance {distance:g}); nothing was written")
    depth = OUTPUT_DEPTHS[extension]
    if depth != "float":
        image = to_display(image, args.gamma)
    write_image(args.output, image, bits=depth)
    height, width = image.shape[:2]
    print(f"wrote {args.output} ({width}x{height}, camera distance {distance:.4g}, {args.backend})")
    return 0
