"""The `matview` command line: one subcommand per module in `matview.cli`."""

from __future__ import annotations

import argparse
import importlib
import sys

SUBCOMMANDS = [
    "render",
    "capture",
    "capture_batch",
    "export",
    "lpips",
    "baked_light",
    "eval",
    "compare_evals",
    "import_weights",
    "models",
    "explore",
    "session",
    "bench",
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="matview",
        description="Photo of a flat material in, relightable SVBRDF out (MatFusion-style diffusion).",
    )
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in SUBCOMMANDS:
        try:
            module = importlib.import_module(f"matview.cli.{name}")
        except ModuleNotFoundError as error:
            if error.name != f"matview.cli.{name}":
                raise
            continue
        module.register(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "run", None):
        parser.print_help()
        return 2
    from matview.core.io import MaterialError

    try:
        return int(args.run(args) or 0)
    except (MaterialError, OSError, ValueError) as error:
        print(f"matview {args.command}: error: {error}", file=sys.stderr)
        return 1

