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
* **Pick** records your choice (with the ranking) in `matview-session.sqlite` in this folder and
  exports the maps (MatFusion layout + glTF or MaterialX) into `matview-exports/`.

Settings may also come from the environment: `MATVIEW_PHOTO`, `MATVIEW_MODEL`, `MATVIEW_NUM_SEEDS`,
`MATVIEW_STEPS`, `MATVIEW_RESOLUTION`, `MATVIEW_SESSION`, ... (they win over the values below)."""

APP_CELL = """\
from matview.app import Explorer, env_settings

PHOTO = {photo!r}  # a photo path; None: the demo photo matview/samples/flash.png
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


def build_notebook(photo: str | os.PathLike | None = None) -> dict:
    """The explorer notebook as nbformat-4 JSON data, with `photo` preset (None: the demo photo)."""
    photo = None if photo is None else str(Path(photo).resolve())
    cells = [("markdown", INTRO), ("code", APP_CELL.format(photo=photo)), ("markdown", SCRIPTING)]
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


def notebook_text(photo: str | os.PathLike | None = None) -> str:
    return json.dumps(build_notebook(photo), indent=1, ensure_ascii=False) + "\n"


def write_notebook(path: str | os.PathLike, photo: str | os.PathLike | None = None) -> Path:
    """Write the notebook to `path` atomically (temporary file in the same folder, then rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    temporary.write_text(notebook_text(photo), encoding="utf-8")
    os.replace(temporary, path)
    return path
