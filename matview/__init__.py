"""matview: photo of a flat material in, relightable SVBRDF out.

`matview.capture(...)` is the main entry point (see `matview.capture.capture`); submodules are
imported lazily so `import matview` stays cheap.
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"


def capture(*args, **kwargs):
    """Photo(s) in, ranked replicates out: see `matview.capture.capture`."""
    return importlib.import_module("matview.capture").capture(*args, **kwargs)


def __getattr__(name: str):
    if name in {"maps", "io", "materials", "render", "envlight", "lpips", "models", "diffusion",
                "ranking", "session", "export", "app", "gl"}:
        return importlib.import_module(f"matview.{name}")
    raise AttributeError(f"module 'matview' has no attribute {name!r}")
