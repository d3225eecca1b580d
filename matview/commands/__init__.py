"""CLI subcommands: each module defines `register(subparsers)`, which adds its parser and sets `run`."""
