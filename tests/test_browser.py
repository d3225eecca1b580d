"""End to end in a real browser: `matview explore` serves JupyterLab on 127.0.0.1, Debian's
chromium (through Playwright) opens the notebook, runs all cells, samples 2 seeds with a tiny
model, drags the light on a card (its pixels must change), picks one and finds the pick in the
session database. `matview explore --app` serves the explorer alone with Voilà: the page shows the
app without code or notebook chrome, and sampling and picking work the same."""

from __future__ import annotations

import hashlib
import sqlite3
import time
from pathlib import Path

import pytest

import lab_harness as lab_tools

REPO = Path(__file__).resolve().parents[1]
PHOTO = (REPO / ".." / "shared" / "data" / "photos" / "henzler-0231.jpg").resolve()

pytestmark = pytest.mark.timeout(400)


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory) -> Path:
    import torch

    from matview import models

    torch.manual_seed(0)
    return models.save(models.build("tiny", "colocated"), tmp_path_factory.mktemp("model") / "tiny-colocated")


def wait_until(condition, timeout: float, what: str, poll: float = 0.1):
    deadline = time.monotonic() + timeout
    while True:
        value = condition()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(poll)


def test_open_run_sample_drag_pick(tmp_path, tiny_model):
    pytest.importorskip("playwright")
    if not Path(lab_tools.CHROMIUM).exists():
        pytest.fail(f"{lab_tools.CHROMIUM} is missing: run scripts/setup.sh --dev (installs Debian's chromium)")
    workdir, jupyter_root = tmp_path / "work", tmp_path / "jupyter"
    workdir.mkdir()
    jupyter_root.mkdir()
    env = {"MATVIEW_MODEL": str(tiny_model), "MATVIEW_NUM_SEEDS": "2", "MATVIEW_STEPS": "4",
           "MATVIEW_RESOLUTION": "32"}
    with lab_tools.jupyterlab(workdir, jupyter_root, photo=PHOTO, env=env) as lab, lab_tools.chromium_page() as page:
        try:
            lab_tools.open_and_run_all(page, lab)
            page.click(".matview-sample")
            wait_until(lambda: "done" in lab_tools.status_text(page) or "error" in lab_tools.status_text(page),
                       180, "sampling to finish")
            assert "done" in lab_tools.status_text(page), lab_tools.log_text(page)
            lab_tools.wait_for_cards(page, 2)
            assert "rank 1" in page.locator(".matview-card").first.inner_text()  # sorted by rank

            image = page.locator(".matview-card-image").first
            image.scroll_into_view_if_needed()
            time.sleep(0.3)
            before = lab_tools.card_pixels(page)
            assert len(before) == 2 * 32 * 32 * 4                   # one strip: both cards' 32² images
            lab_tools.drag(page, image, [(0.5, 0.5), (0.85, 0.3), (0.95, 0.1)])
            wait_until(lambda: lab_tools.card_pixels(page) != before, 20, "the card image to change")
            readout = page.locator(".matview-azimuth .widget-readout")
            wait_until(lambda: 20 < float(readout.inner_text()) < 70, 10,   # the light leans to the upper right
                       "the azimuth slider to follow the drag")

            card = page.locator(".matview-card").first
            seed = int(next(c for c in card.get_attribute("class").split() if c.startswith("matview-seed-"))[13:])
            card.locator(".matview-pick").click()
            database = workdir / "matview-session.sqlite"
            picks = wait_until(lambda: lab_tools.picks_in(database), 20, "the pick in the database")
        except Exception:
            page.screenshot(path=str(tmp_path / "failure.png"))
            print(f"screenshot: {tmp_path / 'failure.png'}\nexplorer log:\n{lab_tools.log_text(page)}")
            print(lab_tools.server_log(jupyter_root))
            raise
    assert [pick[1] for pick in picks] == [seed]
    with sqlite3.connect(database) as db:
        replicates = db.execute("SELECT seed, rank FROM replicates WHERE capture_id = ?", (picks[0][0],)).fetchall()
        (path, sha), = db.execute("SELECT path, sha256 FROM capture_inputs").fetchall()
        (model_id, steps, variant), = db.execute("SELECT model_id, steps, variant FROM captures").fetchall()
    assert sorted(replicates) == [(0, 1), (1, 2)] or sorted(replicates) == [(0, 2), (1, 1)]
    assert dict(replicates)[seed] == 1
    assert Path(path) == PHOTO and sha == hashlib.sha256(PHOTO.read_bytes()).hexdigest()
    assert (model_id, steps, variant) == (str(tiny_model), 4, "colocated")
    assert len(list((workdir / "matview-exports").iterdir())) == 1


def test_the_app_serves_the_explorer_alone_and_records_a_pick(tmp_path, tiny_model):
    pytest.importorskip("playwright")
    if not Path(lab_tools.CHROMIUM).exists():
        pytest.fail(f"{lab_tools.CHROMIUM} is missing: run scripts/setup.sh --dev (installs Debian's chromium)")
    workdir, jupyter_root = tmp_path / "work", tmp_path / "jupyter"
    workdir.mkdir()
    jupyter_root.mkdir()
    env = {"MATVIEW_MODEL": str(tiny_model), "MATVIEW_NUM_SEEDS": "2", "MATVIEW_STEPS": "3", "MATVIEW_RESOLUTION": "32"}
    with lab_tools.voila_app(workdir, jupyter_root, photo=PHOTO, env=env) as app, lab_tools.chromium_page() as page:
        try:
            page.goto(app.url, timeout=120_000)
            page.wait_for_selector(".matview-sample", timeout=120_000)
            html = page.content()
            assert "matview explorer" in page.locator("h1").first.inner_text()
            assert "from matview.app import" not in html and "env_settings(" not in html       # no code
            assert page.locator(".jp-InputArea-editor, .cm-editor, .CodeMirror, .jp-InputPrompt").count() == 0
            assert page.locator(".lm-MenuBar, #jp-menu-panel, .jp-Toolbar, #jp-top-panel").count() == 0  # no chrome
            assert page.locator(".matview-photo input").input_value() == str(PHOTO)         # PHOTO preset
            page.click(".matview-sample")
            wait_until(lambda: "done" in lab_tools.status_text(page) or "error" in lab_tools.status_text(page),
                       180, "sampling to finish")
            assert "done" in lab_tools.status_text(page), lab_tools.log_text(page)
            lab_tools.wait_for_cards(page, 2)
            card = page.locator(".matview-card").first
            seed = int(next(c for c in card.get_attribute("class").split() if c.startswith("matview-seed-"))[13:])
            card.locator(".matview-pick").click()
            picks = wait_until(lambda: lab_tools.picks_in(workdir / "matview-session.sqlite"), 20, "the pick in the database")
        except Exception:
            page.screenshot(path=str(tmp_path / "failure.png"))
            print(f"screenshot: {tmp_path / 'failure.png'}")
            print(lab_tools.server_log(jupyter_root))
            raise
    assert [pick[1] for pick in picks] == [seed]
    assert (workdir / "explorer-app.ipynb").is_file() and not (workdir / "explorer.ipynb").exists()
    assert len(list((workdir / "matview-exports").iterdir())) == 1
