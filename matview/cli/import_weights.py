"""`matview import-weights ARCHIVE [-o DEST]`: convert an official MatFusion checkpoint, as
downloaded, into an installed model (or a checkpoint folder)."""

from __future__ import annotations

import argparse
from pathlib import Path

from matview.cli.arguments import output_path
from matview.core import variants

DESCRIPTION = """\
Convert an official MatFusion checkpoint into a matview model. SRC is a release file as
downloaded from the MatFusion README's table (NAME_v1_jax.tar.lz4 or NAME_v1_diffusers.tar.lz4;
.tar.gz and .tar work too) or the folder it unpacks to. Both formats are read: the JAX/Flax one
(mode.json + checkpoint.msgpack, the EMA weights the authors evaluate; no jax or flax needed)
and the diffusers-fork one (config.json + diffusion_pytorch_model.safetensors). The archive is
streamed (never held in memory), only the checkpoint's files are unpacked, and members with an
absolute path, '..' or a link refuse the archive.

Without -o the model is installed by name (default: the release's, flash_v1_jax.tar.lz4 ->
flash_v1) in the per-user models folder (`matview models list`; $MATVIEW_MODELS_DIR overrides
it), so `matview capture photo.jpg --model flash_v1` finds it. With -o DEST a checkpoint folder
is written there instead (config.json + model.safetensors, for --model DEST).

The network is read from the checkpoint's own config (widths, blocks, attention levels, norm
groups, ...); every tensor is checked to map one to one onto matview's U-Net with the same
shape. The variant comes from the JAX mode's inputs, else the release's name (flash, env, fnf,
unconditional), else the input width; --variant must agree with them. By default the released
models' quirks are reproduced (compat mode): attention that mixes the 8-channel groups of each
pixel instead of pixels, and timesteps fed to the network multiplied by 1/1000. The model
samples like the reference JAX Euler-ancestral sampler."""


def add_import_options(parser: argparse.ArgumentParser) -> None:
    """--variant and --compat/--no-compat, shared with `matview models add`."""
    compat = parser.add_mutually_exclusive_group()
    compat.add_argument("--compat", dest="compat", action="store_true", default=None,
                        help="force the released swapped-head attention (default: as the checkpoint's wrong_heads says)")
    compat.add_argument("--no-compat", dest="compat", action="store_false",
                        help="use ordinary spatial attention even if the checkpoint says wrong_heads "
                        "(the released weights were not trained for it; for finetuning experiments)")
    parser.add_argument("--variant", choices=variants.NAMES, default=None,
                        help="what the model is conditioned on (default: from the checkpoint: the JAX mode's inputs, "
                        "else the release's name, else the input width); must agree with the checkpoint")


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "import-weights",
        help="import an official MatFusion checkpoint (.tar.lz4 as downloaded, JAX or diffusers) by name",
        description=DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("src", type=Path, metavar="SRC",
                        help="release archive (.tar.lz4, .tar.gz, .tar) or folder (JAX or diffusers format)")
    parser.add_argument("-o", "--output", type=output_path, default=None, metavar="DEST",
                        help="write a checkpoint folder here instead of installing the model by name "
                        "(replaced if it is a matview checkpoint)")
    parser.add_argument("--name", default=None,
                        help="installed name (default: the release's, e.g. flash_v1); not with -o")
    parser.add_argument("--replace", action="store_true", help="replace an installed model of that name")
    add_import_options(parser)
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from matview.diffusion import model_store
    from matview.diffusion.weights_import import import_weights

    variant = None if args.variant is None else variants.get(args.variant)
    if args.output is not None:
        if args.name is not None:
            raise ValueError("--name names an installed model; with -o DEST the checkpoint folder is DEST")
        dest = import_weights(args.src, args.output, compat=args.compat, variant=variant)
        name = str(dest)
    else:
        dest = model_store.add(args.src, args.name, variant=variant, compat=args.compat, replace=args.replace)
        name = dest.name
    print_imported(dest, name)
    return 0


def print_imported(dest: Path, name: str) -> None:
    from matview.diffusion import model_store
    from matview.diffusion.models import read_config

    config = read_config(dest)
    info = model_store.describe(name, folder=dest)
    unet = config.unet
    provenance = config.provenance
    source = provenance.get("archive") or provenance.get("source_path") or provenance.get("installed_from")
    digest = provenance.get("archive_sha256")
    print(
        f"wrote {dest}: {config.variant} model (variant from {provenance.get('variant_from', 'the checkpoint')}), "
        f"{info.parameters:,} parameters, widths {list(unet.widths)}, "
        f"{'swapped-head (compat)' if unet.compat_swapped_heads else 'spatial'} attention, "
        f"timestep scale {unet.timestep_scale:g}"
        + (f", {info.resolution}² replicates" if info.resolution else "")
    )
    if source:
        print(f"from {source} ({provenance.get('format', 'matview')} format" + (f", sha256 {digest})" if digest else ")"))
    if config.variant.conditional:
        print(f"use it: matview capture PHOTO{' PHOTO2' if config.variant.photos_needed == 2 else ''} "
              f"--variant {config.variant} --model {name}")
