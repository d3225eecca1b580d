"""Where installed models live: matview checkpoints kept by name in a per-user data folder.

`matview import-weights ARCHIVE` (or `matview models add`; `matview.diffusion.model_store`)
converts a release into `models_dir()/NAME/` (an ordinary checkpoint folder: config.json +
model.safetensors, the provenance naming the archive and its sha256); `matview capture --model
NAME`, eval and the explorer then find it by name (`matview.diffusion.models.resolve`: a folder
path first, then the embedded models, then these). The folder is platformdirs' user data
folder (`~/.local/share/matview/models` on Linux), or `$MATVIEW_MODELS_DIR` when set.
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

from matview.diffusion.models.checkpoint_format import CONFIG_FILE, FORMAT

ENV_VAR = "MATVIEW_MODELS_DIR"
NAME_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9._+-]{0,63}")


def models_dir() -> Path:
    """The folder installed models live in: `$MATVIEW_MODELS_DIR`, else the user data folder's
    `models/` (platformdirs: `~/.local/share/matview/models` on Linux,
    `~/Library/Application Support/matview/models` on macOS, `%LOCALAPPDATA%\\matview\\models`
    on Windows). Not created here."""
    override = os.environ.get(ENV_VAR)
    if override:
        return Path(override).expanduser()
    import platformdirs

    return Path(platformdirs.user_data_dir("matview", appauthor=False)) / "models"


def _is_checkpoint(folder: Path) -> bool:
    try:
        return json.loads((folder / CONFIG_FILE).read_text(encoding="utf-8")).get("format") == FORMAT
    except (OSError, ValueError, AttributeError):
        return False


def installed() -> list[str]:
    """Names of the installed models (checkpoint folders in `models_dir()`), sorted."""
    root = models_dir()
    if not root.is_dir():
        return []
    return sorted(entry.name for entry in root.iterdir()
                  if NAME_PATTERN.fullmatch(entry.name) and entry.is_dir() and not entry.is_symlink()
                  and _is_checkpoint(entry))


def path_of(name: str) -> Path | None:
    """The folder of the installed model `name`, None when there is none."""
    if not isinstance(name, str) or not NAME_PATTERN.fullmatch(name):
        return None
    folder = models_dir() / name
    return folder if folder.is_dir() and not folder.is_symlink() and _is_checkpoint(folder) else None


