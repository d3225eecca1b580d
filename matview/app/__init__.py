"""The matview explorer: a JupyterLab widget app over a widget-free state.

    from matview.app import Explorer
    Explorer(photo="flash.png")

`ExplorerState` (in `state`, no widgets) holds settings, light, replicate cards and picks;
`Explorer` (in `view`, ipywidgets) binds to it; `preview3d.render_preview` renders a picked
material in 3D offscreen; `env_settings()` reads the MATVIEW_* settings the notebook uses.
"""

from __future__ import annotations

import importlib
import os


def flag(text: str) -> bool:
    """'1'/'true'/'yes'/'on' → True, '0'/'false'/'no'/'off' → False (any case)."""
    value = text.strip().lower()
    if value in ("1", "true", "yes", "on"):
        return True
    if value in ("0", "false", "no", "off"):
        return False
    raise ValueError(text)


flag.expects = "1 or 0 (true/false, yes/no, on/off)"  # env_settings' error message

def _capture_variables(*names: str) -> dict:
    """MATVIEW_<FIELD> → (field, type) for CaptureSettings fields (int and float fields parsed as such)."""
    from matview.core.settings import CaptureSettings

    kinds = {"int": int, "float": float}
    fields = CaptureSettings.__dataclass_fields__
    return {f"MATVIEW_{name.upper()}": (name, kinds.get(fields[name].type.split(" ")[0], str)) for name in names}


# The environment variables the explorer's notebook reads (`env_settings`): the capture settings
# it offers by their field names (matview.core.settings.CaptureSettings), and the explorer's own.
ENVIRONMENT = {
    "MATVIEW_PHOTO": ("photo", str),
    "MATVIEW_MODEL": ("model", str),
    **_capture_variables("variant", "num_seeds", "steps", "resolution", "camera_distance", "device", "photo_guidance"),
    "MATVIEW_SESSION": ("session_path", str),
    "MATVIEW_EXPORT_DIR": ("export_dir", str),
    "MATVIEW_BROWSER_RELIGHT": ("browser_relight", flag),
}


def env_settings(environ: dict | None = None, **defaults) -> dict:
    """Explorer settings: `defaults` that are not None, overridden by the MATVIEW_* environment
    variables that are set and non-empty (MATVIEW_PHOTO -> photo, MATVIEW_MODEL -> model,
    MATVIEW_NUM_SEEDS -> num_seeds, ...; see ENVIRONMENT)."""
    environ = os.environ if environ is None else environ
    settings = {name: value for name, value in defaults.items() if value is not None}
    for variable, (name, kind) in ENVIRONMENT.items():
        text = environ.get(variable, "").strip()
        if text:
            try:
                settings[name] = kind(text)
            except ValueError:
                raise ValueError(f"{variable}={text!r}: expected {getattr(kind, 'expects', kind.__name__)}") from None
    return settings


def __getattr__(name: str):
    if name in {"Explorer", "CardView"}:
        return getattr(importlib.import_module("matview.app.view"), name)
    if name in {"ExplorerState", "ReplicateCard", "SamplingCancelled"}:
        return getattr(importlib.import_module("matview.app.state"), name)
    raise AttributeError(f"module 'matview.app' has no attribute {name!r}")


__all__ = ["Explorer", "ExplorerState", "ReplicateCard", "SamplingCancelled", "env_settings"]
