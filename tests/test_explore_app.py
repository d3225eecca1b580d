"""`matview explore --app`: the Voilà command line and the notebook it serves (the browser test
drives the served page)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from matview.app.state import read_saved_settings
from matview.cli import main
from matview.cli.explore_app import APP_NOTEBOOK_NAME

PHOTO = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "photos" / "henzler-0231.jpg"


def test_app_command_serves_the_regenerated_app_notebook_with_voila(tmp_path, capsys):
    assert main(["explore", "--app", str(PHOTO), "--dir", str(tmp_path), "--port", "8877", "--no-browser",
                 "--print-command", "--jupyter-arg=--Voila.port_retries=0"]) == 0
    command = capsys.readouterr().out.split()
    notebook = tmp_path / APP_NOTEBOOK_NAME
    assert command[:4] == [sys.executable, "-m", "voila", str(notebook)]
    assert "--port=8877" in command and "--Voila.ip=127.0.0.1" in command and "--no-browser" in command
    assert "--token" not in command and command[-1] == "--Voila.port_retries=0"
    cells = json.loads(notebook.read_text())["cells"]
    assert [cell["cell_type"] for cell in cells] == ["markdown", "code"]
    assert "Explorer(**env_settings())" in "".join(cells[1]["source"])
    assert read_saved_settings(tmp_path)["photos"] == [str(PHOTO.resolve())]   # the one record of the photo
    assert not (tmp_path / "explorer.ipynb").exists()

    assert main(["explore", "--app", "--dir", str(tmp_path), "--ip", "0.0.0.0", "--print-command"]) == 0
    command = capsys.readouterr().out.split()
    assert "--token" in command and "--no-browser" not in command     # other machines need the token; a browser opens
    assert json.loads(notebook.read_text())["cells"][1] == cells[1]   # regenerated, the same app cell
    assert read_saved_settings(tmp_path)["photos"] == [str(PHOTO.resolve())]   # no PHOTO: the current one stays


def test_app_command_refuses_a_missing_photo(tmp_path, capsys):
    assert main(["explore", "--app", str(tmp_path / "nope.png"), "--dir", str(tmp_path), "--print-command"]) == 1
    assert "nope.png" in capsys.readouterr().err   # the error matview capture gives, naming the file
    assert not (tmp_path / APP_NOTEBOOK_NAME).exists()
