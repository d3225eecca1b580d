"""Argument types shared by the subcommands: every value is checked while the command line is
parsed, before any work, and a bad one is a single argparse error naming the flag and what
was expected (no traceback, nothing written)."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from matview.core.settings import MAX_SEEDS  # replicates per capture or evaluation  # noqa: F401
MAX_SEED = 2**63 - 1  # seeds are stored as 64-bit integers
MAX_IMAGE_SIZE = 8192  # renders and evaluation maps, pixels per side
MAX_DISTANCE = 1e4  # camera distance in half-widths of the material (fov 0.01°)
MAX_COORDINATE = 1e4


def integer(low: int, high: int):
    """An argparse type: an integer in low..high."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            value = None
        if value is None or not low <= value <= high:
            raise argparse.ArgumentTypeError(f"expected an integer in {low}..{high}, got {text!r}")
        return value

    return parse


def number(low: float = -math.inf, high: float = math.inf, *, above: float | None = None):
    """An argparse type: a finite number in low..high (and greater than `above`)."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            value = math.nan
        if not math.isfinite(value) or not low <= value <= high or (above is not None and not value > above):
            bounds = f"{low:g}..{high:g}" if above is None else f"({above:g}, {high:g}]"
            raise argparse.ArgumentTypeError(f"expected a finite number in {bounds}, got {text!r}")
        return value

    return parse


positive_distance = number(high=MAX_DISTANCE, above=0)


def device(text: str) -> str:
    """An argparse type: a torch device that exists on this machine (cpu, cuda, cuda:N, mps)."""
    import torch

    try:
        parsed = torch.device(text)
    except (RuntimeError, ValueError):
        raise argparse.ArgumentTypeError(f"expected a torch device such as cpu, cuda or cuda:0, got {text!r}") from None
    if parsed.type == "cpu":
        return text
    backend = getattr(torch, parsed.type, None)
    available = backend is not None and hasattr(backend, "is_available") and backend.is_available()
    if parsed.type == "mps":
        available = torch.backends.mps.is_available()
    if available and parsed.index is not None and hasattr(backend, "device_count"):
        available = parsed.index < backend.device_count()
    if not available:
        raise argparse.ArgumentTypeError(f"{text} is not available on this machine; use --device cpu")
    return text


def _not_empty(text: str) -> None:
    if not text.strip():
        raise argparse.ArgumentTypeError(f"expected a path, got an empty path ({text!r}); an empty -o is not taken as '.'")


def _framing_type(check, flag: str):
    def parse(text: str):
        try:
            return check(text)
        except ValueError as error:
            raise argparse.ArgumentTypeError(str(error)) from None

    parse.__name__ = flag
    return parse


def crop(text: str) -> tuple:
    """An argparse type: --crop X,Y,W,H (pixels, or fractions all at most 1; `matview.core.framing`)."""
    from matview.core.framing import check_box

    return _framing_type(check_box, "crop")(text)


def corners(text: str) -> tuple:
    """An argparse type: --corners X1,Y1,...,X4,Y4 (`matview.core.framing.check_corners`)."""
    from matview.core.framing import check_corners

    return _framing_type(check_corners, "corners")(text)


def white_balance(text: str):
    """An argparse type: --white-balance auto|X,Y,W,H (`matview.core.framing.check_white_balance`)."""
    from matview.core.framing import check_white_balance

    return _framing_type(check_white_balance, "white balance")(text)


def output_path(text: str) -> Path:
    """An argparse type: a path to write, not empty (Path("") would be the working folder)."""
    _not_empty(text)
    return Path(text)


def output_file(text: str) -> Path:
    """An argparse type: a file path `matview.core.io.atomic_path` can write (checked, not created)."""
    from matview.core.io import MaterialError, check_writable

    _not_empty(text)
    try:
        return check_writable(text)
    except MaterialError as error:
        raise argparse.ArgumentTypeError(str(error)) from None


def output_folder(text: str) -> Path:
    """An argparse type: a folder path that can be created or replaced (checked, not created)."""
    from matview.core.io import MaterialError, check_writable

    _not_empty(text)
    try:
        return check_writable(text, folder=True)
    except MaterialError as error:
        raise argparse.ArgumentTypeError(str(error)) from None


# --- options made from matview.core.settings.CaptureSettings -----------------------------


def _resolve(reference):
    """A "module:NAME" reference of a setting's metadata, resolved (anything else as it is)."""
    if isinstance(reference, str) and ":" in reference:
        import importlib

        module, _, name = reference.partition(":")
        return getattr(importlib.import_module(module), name)
    return reference


def add_setting(parser, name: str, defaults=None, **overrides) -> None:
    """Add the option of CaptureSettings field `name` to `parser` (or an argument group): its
    flag (--num-seeds), help (the field's metadata, with the default), type (checked bounds,
    choices, or the field's own parser), the default from `defaults` (a CaptureSettings,
    default `CAPTURE`); `overrides` go to `add_argument` as they are."""
    from matview.core.settings import CAPTURE, CaptureSettings

    defaults = CAPTURE if defaults is None else defaults
    field = CaptureSettings.__dataclass_fields__[name]
    meta = field.metadata
    default = getattr(defaults, name)
    scale = meta.get("scale", 1)
    kwargs: dict = {"default": default if default is None or scale == 1 else default / scale}
    help_text = meta["help"]
    if "default" not in help_text:
        help_text += " (default: %(default)s)"
    kwargs["help"] = help_text
    kind = field.type
    if "metavar" in meta:
        kwargs["metavar"] = meta["metavar"]
    if "choices" in meta:
        kwargs["choices"] = list(_resolve(meta["choices"]))
    elif "parse" in meta:
        kwargs["type"] = _resolve(meta["parse"])
    elif kind == "bool":
        kwargs["action"] = argparse.BooleanOptionalAction
    elif kind.startswith("int"):
        kwargs["type"] = integer(int(_resolve(meta["low"])), int(_resolve(meta["high"])))
    elif kind.startswith("float"):
        kwargs["type"] = number(_resolve(meta.get("low", -math.inf)), _resolve(meta.get("high", math.inf)))
    kwargs.update(overrides)
    parser.add_argument("--" + name.replace("_", "-"), **kwargs)


def settings_from_args(args: argparse.Namespace, defaults=None, **values):
    """The CaptureSettings of parsed options: `defaults` (default `CAPTURE`) with every field that
    has an option in `args` (in the field's unit), then `values`."""
    from matview.core.settings import CAPTURE, CaptureSettings

    defaults = CAPTURE if defaults is None else defaults
    changes = {}
    for name, field in CaptureSettings.__dataclass_fields__.items():
        if hasattr(args, name):
            value = getattr(args, name)
            scale = field.metadata.get("scale", 1)
            changes[name] = value * scale if value is not None and scale != 1 else value
    changes.update(values)
    return defaults.replace(**changes)
