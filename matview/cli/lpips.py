"""`matview lpips A B`: the LPIPS (AlexNet, v0.1) distance of two images."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from matview.cli.arguments import device

DESCRIPTION = """\
Print the LPIPS distance (AlexNet backbone, v0.1 linear layers; Zhang et al. 2018) of two
images: 0 for identical images, larger for more different ones (typically 0 to ~1).
Pixel values are used as stored, v/255 for 8-bit and v/65535 for 16-bit files (no sRGB
linearisation), so two 8-bit sRGB photos compare as the reference LPIPS package compares them.
Grey images are repeated to RGB; an alpha channel is ignored. Both images must have the same
size unless --resize is given. Each side must be at least 31 px."""


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "lpips",
        help="print the LPIPS (AlexNet, v0.1) distance of two images",
        description=DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("a", type=Path, metavar="A", help="first image (PNG, JPEG, TIFF, EXR, ...)")
    parser.add_argument("b", type=Path, metavar="B", help="second image")
    parser.add_argument(
        "--resize",
        action="store_true",
        help="resize B to A's size (area averaging when shrinking, bilinear when enlarging) "
        "instead of refusing images of different sizes",
    )
    parser.add_argument("--device", type=device, default="cpu", help="torch device to run on (default: cpu)")
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from matview.capture.lpips import lpips_distance
    from matview.core.maps import resize

    a, b = read_rgb(args.a), read_rgb(args.b)
    if a.shape != b.shape:
        if not args.resize:
            raise ValueError(
                f"{args.a} is {a.shape[-1]}x{a.shape[-2]} but {args.b} is {b.shape[-1]}x{b.shape[-2]}; "
                "LPIPS compares images of the same size (pass --resize to resize B to A's size)"
            )
        b = resize(b, tuple(a.shape[-2:]))
    with torch.no_grad():
        distance = lpips_distance(a, b, device=args.device)
    print(f"{distance.item():.6f}")
    return 0


def read_rgb(path: Path) -> torch.Tensor:
    """An image file as (3, H, W) float32 with stored values scaled to [0, 1]."""
    from matview.core.io import read_image

    hwc = read_image(path)
    if hwc.ndim == 2:
        hwc = hwc[:, :, None]
    channels = hwc.shape[2]
    if channels in (1, 2):
        hwc = np.repeat(hwc[:, :, :1], 3, axis=2)
    elif channels >= 3:
        hwc = hwc[:, :, :3]
    return torch.from_numpy(np.ascontiguousarray(hwc)).permute(2, 0, 1)

