"""`matview explore [PHOTO]`: open the explorer notebook in JupyterLab."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from urllib.parse import quote

from matview.app.notebook import NOTEBOOK_NAME, is_legacy_copy, write_notebook
from matview.cli import explore_app
from matview.cli.server import prepare_workdir, serve

DESCRIPTION = """\
Start JupyterLab on the explorer notebook: sample replicates from a photo, relight them under
a moving light, see them ranked by render error and pick the best one. The notebook is copied
into the working folder (kept if it is already there); PHOTO is saved as the current photo in
matview-explorer.json there, which the explorer reads and updates. Picks go to
matview-session.sqlite and exports to matview-exports/ in that folder. The URL JupyterLab prints
opens the explorer notebook. Stop with Ctrl-C.

With --app the explorer is served alone as a web page by Voilà (no notebook, no code cells)
from explorer-app.ipynb, which is regenerated in the working folder on every start. It wants a
token, printed in the URL it opens (as JupyterLab does), answers only requests addressed to
localhost unless --ip names another address (which then needs a token), shows no tracebacks
and shuts down kernels no page has used for 10 minutes."""


def register(subparsers) -> None:
    parser = subparsers.add_parser("explore", help="open the explorer notebook in JupyterLab (--app: alone, as a web page)",
                                   description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("photo", nargs="?", type=Path, help="photo to start with (default: the demo photo)")
    parser.add_argument("--dir", type=Path, default=Path("."), help="working folder (default: the current one)")
    parser.add_argument("--port", type=int, default=8888, help="JupyterLab (or Voilà) port (default 8888; the next free one if busy)")
    parser.add_argument("--ip", default="127.0.0.1", help="address to listen on (default 127.0.0.1)")
    parser.add_argument("--model", help="embedded or installed model name (`matview models list`) or checkpoint folder "
                        "(default: the default model)")
    parser.add_argument("--app", action="store_true",
                        help="serve the explorer alone as a web page with Voilà instead of JupyterLab")
    parser.add_argument("--no-browser", action="store_true", help="do not open a web browser")
    parser.add_argument("--browser-relight", action=argparse.BooleanOptionalAction, default=None,
                        help="the browser relights the cards itself (WebGL2; the default, and the explorer's 'relight "
                             "in the browser' box); --no-browser-relight: the kernel draws them")
    parser.add_argument("--print-command", action="store_true",
                        help="write the notebook, print the JupyterLab (or Voilà) command line and exit")
    parser.add_argument("--jupyter-arg", dest="jupyter_args", action="append", default=[], metavar="ARG",
                        help="pass ARG to JupyterLab, or to Voilà with --app (repeatable), e.g. --jupyter-arg=--ServerApp.token=secret")
    parser.set_defaults(run=run)


def prepare(args) -> tuple[list[str], dict[str, str], Path]:
    """Write the notebook copy; return the JupyterLab command line, its environment and the notebook."""
    workdir = prepare_workdir(args)
    notebook = workdir / NOTEBOOK_NAME
    if not notebook.exists() or is_legacy_copy(notebook):
        write_notebook(notebook)
    env = dict(os.environ)
    if args.model:
        env["MATVIEW_MODEL"] = args.model
    browser_relight = getattr(args, "browser_relight", None)  # callers building their own Namespace may leave it out
    if browser_relight is not None:
        env["MATVIEW_BROWSER_RELIGHT"] = "1" if browser_relight else "0"
    # the URL JupyterLab prints (and `/`) opens the notebook, not the launcher
    command = [sys.executable, "-m", "jupyterlab", f"--ServerApp.root_dir={workdir}", f"--ServerApp.ip={args.ip}",
               f"--ServerApp.port={args.port}", f"--LabApp.default_url=/lab/tree/{quote(NOTEBOOK_NAME)}"]
    if args.no_browser:
        command.append("--no-browser")
    if hasattr(os, "geteuid") and os.geteuid() == 0:
        command.append("--ServerApp.allow_root=True")
    command += [*args.jupyter_args, str(notebook)]
    return command, env, notebook


def run(args) -> int:
    if args.app:
        return explore_app.run(args)
    command, env, notebook = prepare(args)
    if args.print_command:
        print(" ".join(command))
        return 0
    print(f"matview explore: opening {notebook}", file=sys.stderr)
    return serve(command, env, notebook.parent)
