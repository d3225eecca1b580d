"""`matview models list|add|remove`: the models kept by name in the per-user models folder."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

DESCRIPTION = """\
The models `--model NAME` finds (capture, capture-batch, eval, the explorer): the ones embedded in
the package and the ones installed in the per-user models folder by `matview import-weights
ARCHIVE` or `matview models add`. The folder is the platform's user data folder
(~/.local/share/matview/models on Linux) unless $MATVIEW_MODELS_DIR names another."""


def register(subparsers: argparse._SubParsersAction) -> None:
    from matview.cli.import_weights import add_import_options

    parser = subparsers.add_parser("models", help="list, add or remove the models --model NAME finds",
                                   description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    actions = parser.add_subparsers(dest="action", metavar="ACTION")
    listing = actions.add_parser("list", help="the embedded and installed models: variant, parameters, resolution, source")
    listing.add_argument("--json", action="store_true", help="print JSON (one object per model)")
    listing.set_defaults(run=run_list)
    adding = actions.add_parser("add", help="install a release archive or folder (as import-weights does)")
    adding.add_argument("src", type=Path, metavar="SRC",
                        help="release archive (.tar.lz4, .tar.gz, .tar), its folder, or a matview checkpoint folder")
    adding.add_argument("--name", default=None, help="installed name (default: the release's, e.g. flash_v1)")
    adding.add_argument("--replace", action="store_true", help="replace an installed model of that name")
    add_import_options(adding)
    adding.set_defaults(run=run_add)
    removing = actions.add_parser("remove", help="delete an installed model")
    removing.add_argument("name", metavar="NAME")
    removing.set_defaults(run=run_remove)
    parser.set_defaults(run=lambda args: (parser.print_help(), 2)[1])


def _rows() -> list:
    from matview.diffusion import model_store
    from matview.diffusion.models import EMBEDDED_DIR, available, installed

    rows = [model_store.describe(name, folder=EMBEDDED_DIR / name, where="embedded") for name in available()]
    for name in installed.installed():
        try:
            rows.append(model_store.describe(name))
        except (OSError, ValueError) as error:
            print(f"matview models: warning: {name}: {error}")
    return rows


def run_list(args: argparse.Namespace) -> int:
    from matview.diffusion.models import installed

    rows = _rows()
    if args.json:
        print(json.dumps({"models_dir": str(installed.models_dir()), "models": [row.to_dict() for row in rows]}, indent=2))
        return 0
    print(f"installed models folder: {installed.models_dir()}" + ("" if installed.models_dir().is_dir() else " (none yet)"))
    header = ("name", "where", "variant", "parameters", "size", "source")
    table = [header]
    for row in rows:
        source = "package" if row.where == "embedded" else (Path(row.archive).name if row.archive else "?")
        if row.sha256:
            source += f" (sha256 {row.sha256[:12]}…)"
        table.append((row.name, row.where, row.variant, f"{row.parameters:,}",
                      f"{row.resolution}²" if row.resolution else "?", source + (f", {row.format}" if row.format else "")))
    widths = [max(len(line[i]) for line in table) for i in range(len(header))]
    for line in table:
        print("  ".join(cell.ljust(width) for cell, width in zip(line, widths)).rstrip())
    return 0


def run_add(args: argparse.Namespace) -> int:
    from matview.cli.import_weights import print_imported
    from matview.core import variants
    from matview.diffusion import model_store

    variant = None if args.variant is None else variants.get(args.variant)
    dest = model_store.add(args.src, args.name, variant=variant, compat=args.compat, replace=args.replace)
    print_imported(dest, dest.name)
    return 0


def run_remove(args: argparse.Namespace) -> int:
    from matview.diffusion import model_store

    folder = model_store.remove(args.name)
    print(f"removed {args.name} ({folder})")
    return 0
