"""The five tutorial notebooks: each executes headless (nbclient) at its tiny size
(MATVIEW_NOTEBOOK_TINY=1) and shows what it promises (pictures, tables with rows); the committed
notebooks carry no outputs and open with what they show and how long they take."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
NOTEBOOKS = REPO / "notebooks"
SHARED_DATA = REPO.parent / "shared" / "data"
TUTORIALS = ("quickstart", "variants", "evaluation", "training", "sessions")

pytestmark = pytest.mark.timeout(400)


def execute(name: str, workdir: Path, monkeypatch, *, data: Path | None) -> list[dict]:
    """Run notebooks/NAME.ipynb tiny in `workdir`; returns its code cells (with outputs)."""
    import nbformat
    from nbclient import NotebookClient

    for variable in [v for v in os.environ if v.startswith("MATVIEW_")]:
        monkeypatch.delenv(variable)
    monkeypatch.setenv("MATVIEW_NOTEBOOK_TINY", "1")
    monkeypatch.setenv("MATVIEW_REPO", str(REPO))  # the training notebook finds training/ there (pip installs matview alone)
    monkeypatch.setenv("MATVIEW_DATA", str(data if data is not None else workdir / "no-shared-data"))
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    monkeypatch.setenv("IPYTHONDIR", str(workdir / ".ipython"))
    notebook = nbformat.read(NOTEBOOKS / f"{name}.ipynb", as_version=4)
    NotebookClient(notebook, timeout=300, kernel_name="python3", resources={"metadata": {"path": str(workdir)}}).execute()
    return [cell for cell in notebook.cells if cell.cell_type == "code"]


def images(cells) -> int:
    return sum("image/png" in output.get("data", {}) for cell in cells for output in cell.outputs)


def text(cells) -> str:
    parts = []
    for cell in cells:
        for output in cell.outputs:
            parts.append(output.get("text", ""))
            parts.append(output.get("data", {}).get("text/markdown", ""))
    return "".join(parts)


def widgets(cells) -> int:
    return sum("application/vnd.jupyter.widget-view+json" in output.get("data", {}) for cell in cells for output in cell.outputs)


def test_quickstart(tmp_path, monkeypatch):
    cells = execute("quickstart", tmp_path, monkeypatch, data=SHARED_DATA)
    printed = text(cells)
    assert "rank 1: seed" in printed and "rank 2: seed" in printed
    assert images(cells) >= 5                       # photo, grid, relit row, truth, own-photo grid
    assert widgets(cells) == 1                      # the relight sliders
    out = tmp_path / "out" / "quickstart"
    assert json.loads((out / "capture" / "ranking.json").read_text())[0]["rank"] == 1
    assert (out / "best" / "demo-brick.gltf").is_file() and (out / "best" / "demo-brick.mtlx").is_file()


def test_variants(tmp_path, monkeypatch):
    cells = execute("variants", tmp_path, monkeypatch, data=None)
    printed = text(cells)
    for variant in ("colocated", "natural", "flash-no-flash"):
        assert f"{variant}: best seed" in printed
    rows = [line for line in printed.splitlines() if line.count("|") == 4 and "variant" not in line]
    assert len(rows) == 3 and all(0 < float(row.split("|")[1]) < 1 for row in rows)   # dome LPIPS per variant
    assert images(cells) == 5                       # bundled photos, three capture grids, side by side


@pytest.mark.parametrize("data", ["shared", "bundled"])
def test_evaluation(tmp_path, monkeypatch, data):
    cells = execute("evaluation", tmp_path, monkeypatch, data=SHARED_DATA if data == "shared" else None)
    table = text(cells)
    for method in ("model, render-error selection", "baseline: flat material", "baseline: optimisation"):
        assert f"| {method} |" in table
    assert images(cells) == 4                       # bar chart, one comparison grid, baselines, loss curve
    report = json.loads((tmp_path / "out" / "evaluation" / "report.json").read_text())
    assert report["complete"] and len(report["materials"]) == 1
    assert report["materials"][0]["name"].startswith("materialgan-" if data == "shared" else "demo-brick")


def test_training(tmp_path, monkeypatch):
    cells = execute("training", tmp_path, monkeypatch, data=None)
    printed = text(cells)
    assert "trained to step 4" in printed and "from step 1 to 6 without a gap: True" in printed
    assert images(cells) == 4                       # two live curves, the final curve, the capture grid
    model = tmp_path / "out" / "training" / "model"
    assert json.loads((model / "config.json").read_text())["provenance"]["steps"] == 6


def test_sessions(tmp_path, monkeypatch):
    cells = execute("sessions", tmp_path, monkeypatch, data=None)
    printed = text(cells)
    assert "3 captures, 3 picks" in printed
    assert any(line.split()[:2] == ["all", "3"] for line in printed.splitlines())
    assert images(cells) == 3 and widgets(cells) == 1   # ranks figure, gallery, one pick; the pick browser


@pytest.mark.parametrize("path", sorted(NOTEBOOKS.glob("*.ipynb")), ids=lambda p: p.name)
def test_committed_notebooks_carry_no_outputs(path):
    notebook = json.loads(path.read_text(encoding="utf-8"))
    for cell in notebook["cells"]:
        if cell["cell_type"] == "code":
            assert cell["outputs"] == [] and cell["execution_count"] is None, f"{path.name}: strip the outputs"
    assert "widgets" not in notebook["metadata"], f"{path.name}: strip the saved widget state"


@pytest.mark.parametrize("name", TUTORIALS)
def test_each_tutorial_says_what_it_shows_how_long_and_how_ci_shrinks_it(name):
    cells = json.loads((NOTEBOOKS / f"{name}.ipynb").read_text(encoding="utf-8"))["cells"]
    opening = "".join(cells[0]["source"])
    assert cells[0]["cell_type"] == "markdown" and "**What this shows:**" in opening and "**How long:**" in opening
    parameters = [cell for cell in cells if "parameters" in cell["metadata"].get("tags", [])]
    assert len(parameters) == 1 and 'os.environ.get("MATVIEW_NOTEBOOK_TINY") == "1"' in "".join(parameters[0]["source"])
