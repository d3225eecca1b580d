"""Train a matview model: `python -m training.train CONFIG [options]`, or under torchrun.

CONFIG is a shipped config name (`--list` shows them) or a JSON file of TrainingConfig
fields. Every scalar field can be overridden (`--batch-size 16`, `--lr 1e-4`, ...) and data
settings with `--data KEY=VALUE`. Rerunning the same command resumes from the newest
checkpoint in the run folder; SIGTERM or Ctrl-C stops after the current step with a checkpoint
(so `timeout -s TERM 30m python -m training.train ...` trains for a time box). `--export DEST`
writes the run's EMA weights as a matview model. Several processes:
`torchrun --nproc-per-node N -m training.train ...`.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import types
import typing

from training.configs import CONFIGS, TrainingConfig, resolve_config

#: fields set through dedicated options, not generated ones
_SPECIAL = {"name", "description", "data", "adam_betas", "unet_overrides", "loss", "validation"}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m training.train",
        description="Train (or resume) a matview diffusion model from a config. Rerun the same "
        "command to continue from the run folder's newest checkpoint.",
    )
    parser.add_argument("config", nargs="?", help="shipped config name (see --list) or path to a JSON config")
    parser.add_argument("--list", action="store_true", help="print the shipped config names, one per line")
    parser.add_argument("--dry-run", action="store_true", help="print the resolved config as JSON and exit")
    parser.add_argument("--data", action="append", default=[], metavar="KEY=VALUE",
                        help="override one data-pipeline setting (VALUE is parsed as JSON when it can be)")
    parser.add_argument("--loss", action="append", default=[], metavar="KEY=VALUE",
                        help="override one objective setting (training.losses.LossSettings: map_weights, "
                        "render_weight, render_lights, render_alpha_power; VALUE parsed as JSON when it can be)")
    parser.add_argument("--validation", action="append", default=[], metavar="KEY=VALUE",
                        help="override one validation setting (size, count, sets; with --validate-every N)")
    parser.add_argument("--no-progress", action="store_true", help="no tqdm progress bar")
    parser.add_argument("--export", metavar="DEST", default=None,
                        help="do not train: write the run's EMA weights as a matview checkpoint folder DEST "
                        "(config.json + model.safetensors; an existing checkpoint there is replaced)")
    parser.add_argument("--export-dtype", choices=("float32", "float16", "bfloat16"), default="float32",
                        help="weight type of --export (float16 halves the file; loading upcasts)")
    parser.add_argument("--export-resolution", type=int, default=None, metavar="S",
                        help="the replicate size `matview capture` defaults to with the exported model "
                        "(default: the run's training resolution)")
    for field in dataclasses.fields(TrainingConfig):
        if field.name in _SPECIAL:
            continue
        kind = _scalar_type(field.type)
        flag = "--" + field.name.replace("_", "-")
        if kind is bool:
            parser.add_argument(flag, type=_parse_bool, default=argparse.SUPPRESS, metavar="true|false",
                                help=_field_help(field))
        else:
            parser.add_argument(flag, type=_optional(kind), default=argparse.SUPPRESS, metavar=field.name.upper(),
                                help=_field_help(field))
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.list:
        print("\n".join(CONFIGS))
        return 0
    if args.config is None:
        parser.error("give a CONFIG (a shipped name from --list or a JSON file)")
    overrides = {
        field.name: getattr(args, field.name)
        for field in dataclasses.fields(TrainingConfig)
        if field.name not in _SPECIAL and hasattr(args, field.name)
    }
    try:
        config = resolve_config(args.config, overrides=overrides, data_overrides=_parse_pairs(args.data))
        if args.loss or args.validation:
            config = dataclasses.replace(config, loss={**config.loss, **_parse_pairs(args.loss)},
                                         validation={**config.validation, **_parse_pairs(args.validation)})
    except ValueError as error:
        parser.error(str(error))
    if args.dry_run:
        print(json.dumps(config.to_dict(), indent=2))
        return 0

    from training.loop import export_ema, training_loop

    command = ["python", "-m", "training.train", *argv]
    if args.export:
        import torch

        dest = export_ema(config.run_dir, args.export, dtype=getattr(torch, args.export_dtype), command=command,
                          resolution=args.export_resolution)
        print(f"exported the EMA of {config.run_dir} to {dest}")
        return 0
    training_loop(config, progress=not args.no_progress, command=command)
    return 0


def _scalar_type(annotation) -> type:
    """int/float/str/bool for a field annotated `X` or `X | None` (string annotations resolved)."""
    if isinstance(annotation, str):
        annotation = eval(annotation, {"Path": str}, {})  # our own dataclass's annotations only
    if isinstance(annotation, types.UnionType) or typing.get_origin(annotation) is typing.Union:
        annotation = next(a for a in typing.get_args(annotation) if a is not type(None))
    if annotation not in (int, float, str, bool):
        raise TypeError(f"TrainingConfig field type {annotation} has no command-line form")
    return annotation


def _optional(kind: type):
    def parse(text: str):
        return None if text.lower() in ("none", "null") else kind(text)

    parse.__name__ = kind.__name__
    return parse


def _parse_bool(text: str) -> bool:
    if text.lower() in ("1", "true", "yes", "on"):
        return True
    if text.lower() in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected true or false, got {text!r}")


def _parse_pairs(pairs: list[str]) -> dict:
    out = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key:
            raise SystemExit(f"--data, --loss and --validation expect KEY=VALUE, got {pair!r}")
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out


def _field_help(field: dataclasses.Field) -> str:
    return field.metadata.get("help", "") + " (default: from the config)"


if __name__ == "__main__":
    raise SystemExit(main())
