"""The explorer notebook: in sync with its builder, runs headless (nbclient) with the real
capture, and `matview explore` writes the working-folder copy with the photo preset."""

from __future__ import annotations

import json
import sqlite3
import sys
from pathlib import Path

import pytest

from matview.app.notebook import build_notebook, notebook_text, write_notebook

REPO = Path(__file__).resolve().parents[2]
SHARED = REPO / ".." / "shared"
PHOTO = SHARED / "data" / "photos" / "henzler-0231.jpg"

DRIVE_CELL = """\
import time
app.runbar.sample_button.click()
assert app.state.wait(120), "sampling did not finish"
assert app.state.status == "done", app.state.log
cards = app.state.ordered_cards()
assert [c.rank for c in cards] == [1, 2] and all(c.render_error is not None for c in cards)
deadline = time.monotonic() + 20
while not app.images_ready():
    assert time.monotonic() < deadline, "card images were not drawn"
    time.sleep(0.05)
picked = cards[-1].seed
app.cards.views[picked].pick_button.click()
assert app.state.selection == picked, app.state.log
print("PICKED", picked, app.state.last_pick["folder"])
"""


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory) -> Path:
    import torch

    from matview.diffusion import models

    torch.manual_seed(0)
    return models.save(models.build("tiny", "colocated"), tmp_path_factory.mktemp("model") / "tiny-colocated")


def test_the_shipped_notebook_is_the_builders_output():
    assert (REPO / "notebooks" / "explorer.ipynb").read_text(encoding="utf-8") == notebook_text()
    source = "".join(build_notebook()["cells"][1]["source"])
    assert "PHOTO =" not in source and "matview-explorer.json" in source and "Explorer(**env_settings())" in source


def test_an_unchanged_legacy_copy_is_replaced_and_an_edited_one_kept(tmp_path):
    from matview.app.notebook import LEGACY_APP_CELL, is_legacy_copy

    legacy = build_notebook()
    legacy["cells"][1]["source"] = LEGACY_APP_CELL.format(photo="'/old/photo.jpg'").splitlines(keepends=True)
    path = tmp_path / "explorer.ipynb"
    path.write_text(json.dumps(legacy))
    assert is_legacy_copy(path)
    legacy["cells"][1]["source"].append("\nprint('my edit')")
    path.write_text(json.dumps(legacy))
    assert not is_legacy_copy(path)
    write_notebook(path)
    assert not is_legacy_copy(path) and path.read_text() == notebook_text()


def test_the_notebook_runs_headless_and_records_a_pick(tmp_path, tiny_model, monkeypatch):
    import nbformat
    from nbclient import NotebookClient

    for name in ("MATVIEW_PHOTO", "MATVIEW_SESSION", "MATVIEW_EXPORT_DIR"):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setenv("MATVIEW_MODEL", str(tiny_model))
    monkeypatch.setenv("MATVIEW_NUM_SEEDS", "2")
    monkeypatch.setenv("MATVIEW_STEPS", "3")
    monkeypatch.setenv("MATVIEW_RESOLUTION", "32")
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    monkeypatch.setenv("IPYTHONDIR", str(tmp_path / "ipython"))
    path = write_notebook(tmp_path / "explorer.ipynb")          # no saved settings: the demo photo
    notebook = nbformat.read(path, as_version=4)
    notebook.cells.append(nbformat.v4.new_code_cell(DRIVE_CELL))
    client = NotebookClient(notebook, timeout=180, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}})
    client.execute()
    outputs = [o for cell in notebook.cells if cell.cell_type == "code" for o in cell.get("outputs", [])]
    widget = [o for o in outputs if "application/vnd.jupyter.widget-view+json" in o.get("data", {})]
    assert widget, "the app cell did not display a widget"
    printed = "".join(o.get("text", "") for o in outputs if o.get("name") == "stdout")
    picked = int(printed.split("PICKED")[1].split()[0])
    with sqlite3.connect(tmp_path / "matview-session.sqlite") as db:
        assert db.execute("SELECT seed FROM picks").fetchall() == [(picked,)]
        (model_id, steps), = db.execute("SELECT model_id, steps FROM captures").fetchall()
        (sha,), = db.execute("SELECT sha256 FROM capture_inputs").fetchall()
    assert model_id == str(tiny_model) and steps == 3
    import hashlib

    demo = REPO / "matview" / "samples" / "flash.png"
    assert sha == hashlib.sha256(demo.read_bytes()).hexdigest()
    exported = [path for path in (tmp_path / "matview-exports").iterdir() if path.is_dir()]
    assert len(exported) == 1 and (exported[0] / "diffuse.png").is_file()
    assert exported[0].with_name(exported[0].name + ".zip").is_file()      # for the download link


def test_explore_writes_the_notebook_copy_and_saves_the_photo(tmp_path, capsys):
    from matview.cli import main

    assert main(["explore", str(PHOTO), "--dir", str(tmp_path), "--port", "8899", "--no-browser", "--print-command",
                 "--jupyter-arg=--LabApp.expose_app_in_browser=True"]) == 0
    command = capsys.readouterr().out.split()
    assert command[:3] == [sys.executable, "-m", "jupyterlab"]
    assert "--ServerApp.port=8899" in command and "--no-browser" in command
    assert "--LabApp.default_url=/lab/tree/explorer.ipynb" in command                  # the printed URL opens it (issue 26)
    assert "--LabApp.expose_app_in_browser=True" in command and command[-1] == str(tmp_path / "explorer.ipynb")
    copy = json.loads((tmp_path / "explorer.ipynb").read_text())
    assert "Explorer(**env_settings())" in "".join(copy["cells"][1]["source"])
    saved = json.loads((tmp_path / "matview-explorer.json").read_text())
    assert saved["photos"] == [str(PHOTO.resolve())]
    (tmp_path / "explorer.ipynb").write_text(json.dumps({**copy, "metadata": {**copy["metadata"], "mine": 1}}))
    assert main(["explore", "--dir", str(tmp_path), "--print-command"]) == 0      # an existing copy is kept
    assert json.loads((tmp_path / "explorer.ipynb").read_text())["metadata"]["mine"] == 1
    assert main(["explore", str(tmp_path / "nope.png"), "--dir", str(tmp_path), "--print-command"]) == 1
    assert "nope.png: no such file" in capsys.readouterr().err
    assert json.loads((tmp_path / "matview-explorer.json").read_text())["photos"] == [str(PHOTO.resolve())]
