"""The explorer notebook: one source for `notebooks/explorer.ipynb` and the copies that
`matview explore` writes into a working folder (with the photo preset in its first cell)."""

from __future__ import annotations

import json
import os
from pathlib import Path

NOTEBOOK_NAME = "explorer.ipynb"

INTRO = """\
# matview explorer

Sample several candidate SVBRDFs (*replicates*, one per seed) from a photo of a flat material,
compare them relit under a moving point light, and pick the one that matches best.

* **Sample** runs the diffusion model in the background; cards show each replicate's current
  estimate at every step, then its render error and rank (1 = closest re-render of the photo).
* Drag on any card to move the light (the wheel changes its distance), or use the sliders and **Orbit**.
* **show** switches between the relit replicates, their maps and the re-render under the capture light.
* **Compare** opens a card large beside the photo (wipe, difference heat map, the values under the pointer);
  **Uncertainty** shows where the replicates disagree; **3D view** shows any card as a surface you can turn.
* **Pick** records your choice (with the ranking) in `matview-session.sqlite` in this folder and
  exports the maps (MatFusion layout + glTF or MaterialX) into `matview-exports/`, with a download link;
  **Un-pick** withdraws it (recorded, nothing deleted). **Help** lists the keyboard shortcuts.

Settings may also come from the environment: `MATVIEW_PHOTO`, `MATVIEW_MODEL`, `MATVIEW_NUM_SEEDS`,
`MATVIEW_STEPS`, `MATVIEW_RESOLUTION`, `MATVIEW_SESSION`, ... (they win over the saved ones)."""

APP_CELL = """\
from matview.app import Explorer, env_settings

# The photo and settings are those saved in matview-explorer.json in this folder: `matview explore PHOTO`
# sets the photo there and the app saves what you change, so a restarted kernel comes back as you left it.
# MATVIEW_* environment variables override them; so do arguments, e.g. Explorer(photo="other.jpg").
app = Explorer(**env_settings())
app"""
# The app cell of notebooks written before the settings file: one of these, unchanged, may be replaced.
LEGACY_APP_CELL = """\
from matview.app import Explorer, env_settings

PHOTO = {photo}  # a photo path; None: the demo photo matview/samples/flash.png
MODEL = None  # a model name or checkpoint folder; None: the default model

app = Explorer(**env_settings(photo=PHOTO, model=MODEL))
app"""

SCRIPTING = """\
The state behind the widgets can be scripted too, e.g. sample, wait and pick the best-ranked replicate:

```python
app.state.start_sampling(); app.state.wait()
app.state.pick(app.state.ordered_cards()[0].seed)
app.state.stats()  # agreement of all picks with the ranking
```"""


def _cell(kind: str, source: str, index: int) -> dict:
    cell = {"cell_type": kind, "id": f"matview-{index}", "metadata": {}, "source": source.splitlines(keepends=True)}
    if kind == "code":
        cell.update(execution_count=None, outputs=[])
    return cell


def build_notebook() -> dict:
    """The explorer notebook as nbformat-4 JSON data (the photo comes from the settings file)."""
    cells = [("markdown", INTRO), ("code", APP_CELL), ("markdown", SCRIPTING)]
    return {
        "cells": [_cell(kind, source, i) for i, (kind, source) in enumerate(cells)],
        "metadata": {
            "kernelspec": {"display_name": "Python 3 (ipykernel)", "language": "python", "name": "python3"},
            "language_info": {"name": "python"},
            "matview": {"generated_by": "matview.app.notebook"},
        },
        "nbformat": 4,
        "nbformat_minor": 5,
    }


def notebook_text() -> str:
    return json.dumps(build_notebook(), indent=1, ensure_ascii=False) + "\n"


def write_notebook(path: str | os.PathLike) -> Path:
    """Write the notebook to `path` atomically (`matview.core.io.write_text_atomic`)."""
    from matview.core.io import write_text_atomic

    path = Path(path)
    write_text_atomic(path, notebook_text())
    return path


def is_legacy_copy(path: str | os.PathLike) -> bool:
    """True if `path` is a notebook matview wrote with the photo in its app cell (LEGACY_APP_CELL)
    and nobody has changed it since: safe to replace with the current notebook."""
    import re

    try:
        notebook = json.loads(Path(path).read_text(encoding="utf-8"))
        sources = ["".join(cell.get("source", [])) for cell in notebook["cells"]]
        generated = notebook.get("metadata", {}).get("matview", {}).get("generated_by") == "matview.app.notebook"
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return False
    pattern = re.escape(LEGACY_APP_CELL).replace(re.escape("{photo}"), r"(None|'[^'\n]*')")
    return generated and len(sources) == 3 and sources[0] == INTRO and sources[2] == SCRIPTING and \
        re.fullmatch(pattern, sources[1]) is not None
