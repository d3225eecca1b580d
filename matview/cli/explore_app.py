"""`matview explore --app [PHOTO]`: the explorer alone as a web page, served by Voilà.

Voilà runs a notebook and shows only its outputs (no code cells, no notebook chrome). The
notebook it serves, `explorer-app.ipynb` in the working folder, is regenerated on every start:
a title and the explorer's app cell; PHOTO is saved as the current photo in the working
folder's matview-explorer.json, which the explorer reads. Its kernel runs in the working folder, so
picks go to matview-session.sqlite and exports to matview-exports/ there, as with JupyterLab.
The server is `matview.cli.voila_server`: Voilà with a token (generated unless --jupyter-arg gives
one), a Host check, idle kernels culled after CULL_IDLE_S and no tracebacks sent to the page.
"""

from __future__ import annotations

import importlib.util
import json
import os
import sys
from pathlib import Path

from matview.app.notebook import build_notebook
from matview.cli.server import is_loopback, prepare_workdir, serve
from matview.core.io import write_text_atomic

APP_NOTEBOOK_NAME = "explorer-app.ipynb"
APP_TITLE = """\
# matview explorer

**Sample** replicates from the photo, drag on a card to move the light, **Pick** the one that matches
(recorded in `matview-session.sqlite`, exported to `matview-exports/` in the working folder)."""
CULL_IDLE_S = 600  # a kernel no page is connected to, idle this long, is shut down
CULL_INTERVAL_S = 60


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
    token = _given_token(args.jupyter_args)
    if token == "" and not is_loopback(args.ip):
        raise ValueError(f"--ip {args.ip} without a token would let every machine that reaches it drive the explorer: "
                         "drop the empty --Voila.token (a token is generated) or serve 127.0.0.1")
    defaults = ["--theme=light", "--VoilaConfiguration.show_tracebacks=False",
                f"--MappingKernelManager.cull_idle_timeout={CULL_IDLE_S}",
                f"--MappingKernelManager.cull_interval={CULL_INTERVAL_S}"]
    given = {arg.split("=", 1)[0] for arg in args.jupyter_args}  # a setting may be given once: the user's wins
    command = [sys.executable, "-m", "matview.cli.voila_server", str(notebook), f"--Voila.ip={args.ip}",
               f"--port={args.port}", *(flag for flag in defaults if flag.split("=", 1)[0] not in given)]
    if token is None:
        command.append("--token")  # a generated token, in the URL Voilà prints and the browser opens
    if args.no_browser:
        command.append("--no-browser")
    command += args.jupyter_args
    return command, env, notebook


def _given_token(jupyter_args: list[str]) -> str | None:
    """The token a --jupyter-arg sets (--Voila.token=T or --token=T; "" for none), None if none does."""
    token = None
    for arg in jupyter_args:
        for flag in ("--Voila.token=", "--token="):
            if arg.startswith(flag):
                token = arg[len(flag):].strip("'\"")
    return token


def run(args) -> int:
    command, env, notebook = prepare(args)
    if args.print_command:
        print(" ".join(command))
        return 0
    print(f"matview explore --app: serving {notebook} with Voilà (Ctrl-C stops it)", file=sys.stderr)
    return serve(command, env, notebook.parent)
