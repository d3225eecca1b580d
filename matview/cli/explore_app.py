"""`matview explore --app [PHOTO]`: the explorer alone as a web page, served by Voilà.

Voilà runs a notebook and shows only its outputs (no code cells, no notebook chrome). The
notebook it serves, `explorer-app.ipynb` in the working folder, is regenerated on every start:
a title and the explorer's app cell; PHOTO is saved as the current photo in the working
folder's matview-explorer.json, which the explorer reads. Its kernel runs in the working folder, so
picks go to matview-session.sqlite and exports to matview-exports/ there, as with JupyterLab.
"""

from __future__ import annotations

import importlib.util
import json
import os
import sys
from pathlib import Path

from matview.app.notebook import build_notebook
from matview.cli.server import prepare_workdir, serve
from matview.core.io import write_text_atomic

APP_NOTEBOOK_NAME = "explorer-app.ipynb"
APP_TITLE = """\
# matview explorer

**Sample** replicates from the photo, drag on a card to move the light, **Pick** the one that matches
(recorded in `matview-session.sqlite`, exported to `matview-exports/` in the working folder)."""
LOOPBACK = ("127.0.0.1", "localhost", "::1")


def app_notebook() -> dict:
    """The notebook Voilà serves: the title and the explorer notebook's app cell (the photo comes
    from the working folder's matview-explorer.json, as in JupyterLab)."""
    notebook = build_notebook()
    title = {"cell_type": "markdown", "id": "matview-app-title", "metadata": {}, "source": APP_TITLE.splitlines(keepends=True)}
    app_cell = next(cell for cell in notebook["cells"] if cell["cell_type"] == "code")
    return {**notebook, "cells": [title, app_cell]}


def write_app_notebook(path: Path) -> Path:
    write_text_atomic(path, json.dumps(app_notebook(), indent=1, ensure_ascii=False) + "\n")
    return path


def prepare(args) -> tuple[list[str], dict[str, str], Path]:
    """Write the app notebook; return the Voilà command line, its environment and the notebook."""
    if importlib.util.find_spec("voila") is None:
        raise RuntimeError("matview explore --app needs Voilà: pip install voila")
    workdir = prepare_workdir(args)
    notebook = write_app_notebook(workdir / APP_NOTEBOOK_NAME)
    env = dict(os.environ)
    if args.model:
        env["MATVIEW_MODEL"] = args.model
    command = [sys.executable, "-m", "voila", str(notebook), f"--Voila.ip={args.ip}", f"--port={args.port}",
               "--theme=light", "--VoilaConfiguration.show_tracebacks=True"]
    if args.ip not in LOOPBACK:
        command.append("--token")  # reachable from other machines: require the token Voilà prints
    if args.no_browser:
        command.append("--no-browser")
    command += args.jupyter_args
    return command, env, notebook


def run(args) -> int:
    command, env, notebook = prepare(args)
    if args.print_command:
        print(" ".join(command))
        return 0
    print(f"matview explore --app: serving {notebook} with Voilà (Ctrl-C stops it)", file=sys.stderr)
    return serve(command, env, notebook.parent)
