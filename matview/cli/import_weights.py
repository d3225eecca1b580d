"""`matview import-weights SRC -o DEST`: convert an official MatFusion checkpoint."""

from __future__ import annotations

import argparse
from pathlib import Path

from matview.cli.arguments import output_path
from matview.core import variants

DESCRIPTION = """\
Convert an official MatFusion checkpoint released in the format of the authors' diffusers fork
(a folder with config.json and diffusion_pytorch_model.safetensors, class UNet2DModel) into a
matview checkpoint folder (config.json + model.safetensors) that `matview capture --model DEST`
and `matview.diffusion.models.load(DEST)` read.

The network is read from the official config.json (widths, block types, attention levels, norm
groups, ...); every tensor is checked to map one to one onto matview's U-Net with the same shape.
By default the released models' quirks are reproduced (compat mode): attention that mixes the
8-channel groups of each pixel instead of pixels (the config's `wrong_heads`), and timesteps
fed to the network multiplied by 1/1000. The checkpoint samples like the reference JAX
Euler-ancestral sampler."""

VARIANT_CHOICES = variants.NAMES


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "import-weights",
        help="convert an official MatFusion (diffusers-fork) checkpoint into a matview checkpoint",
        description=DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("src", type=Path, metavar="SRC",
                        help="official checkpoint folder (config.json + diffusion_pytorch_model.safetensors)")
    parser.add_argument("-o", "--output", type=output_path, required=True, metavar="DEST",
                        help="matview checkpoint folder to write (replaced if it is a matview checkpoint)")
    compat = parser.add_mutually_exclusive_group()
    compat.add_argument("--compat", dest="compat", action="store_true", default=None,
                        help="force the released swapped-head attention (default: as the config's wrong_heads says)")
    compat.add_argument("--no-compat", dest="compat", action="store_false",
                        help="use ordinary spatial attention even if the config says wrong_heads "
                        "(the released weights were not trained for it; for finetuning experiments)")
    parser.add_argument("--variant", choices=VARIANT_CHOICES, default=None,
                        help="what the model is conditioned on (default: from the input channels: "
                        "10 unconditional, 13 natural, 16 colocated, which is the released flash model)")
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from matview.diffusion.models import read_config
    from matview.diffusion.weights_import import import_weights

    variant = None if args.variant is None else variants.get(args.variant)
    dest = import_weights(args.src, args.output, compat=args.compat, variant=variant)
    config = read_config(dest)
    unet = config.unet
    print(
        f"wrote {dest}: {config.variant} model, widths {list(unet.widths)}, "
        f"{'swapped-head (compat)' if unet.compat_swapped_heads else 'spatial'} attention, "
        f"timestep scale {unet.timestep_scale:g}"
    )
    return 0
