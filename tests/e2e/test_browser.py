"""End to end in a real browser: `matview explore` serves JupyterLab on 127.0.0.1, Debian's
chromium (through Playwright) opens the notebook, runs all cells, samples 2 seeds with a tiny
model, drags the light on a card (its pixels must change), picks one and finds the pick in the
session database. `matview explore --app` serves the explorer alone with Voilà: the page shows the
app without code or notebook chrome, and sampling and picking work the same."""

from __future__ import annotations

import contextlib
import hashlib
import re
import sqlite3
import time
from pathlib import Path

import pytest

from tests import lab_harness as lab_tools

REPO = Path(__file__).resolve().parents[2]
PHOTO = (REPO / ".." / "shared" / "data" / "photos" / "henzler-0231.jpg").resolve()

pytestmark = pytest.mark.timeout(400)


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory) -> Path:
    import torch

    from matview.diffusion import models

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


@contextlib.contextmanager
def failure_report(page, tmp_path: Path, jupyter_root: Path, explorer_log: bool = True):
    """On a failure inside: a screenshot, the explorer's log and the server's log, then re-raise."""
    try:
        yield
    except Exception:
        page.screenshot(path=str(tmp_path / "failure.png"))
        print(f"screenshot: {tmp_path / 'failure.png'}")
        if explorer_log:
            print(f"explorer log:\n{lab_tools.log_text(page)}")
        print(lab_tools.server_log(jupyter_root))
        raise


def browser_folders(tmp_path: Path) -> tuple[Path, Path]:
    """(working folder, Jupyter root) for a browser test; Debian's chromium must be there."""
    pytest.importorskip("playwright")
    if not Path(lab_tools.CHROMIUM).exists():
        pytest.fail(f"{lab_tools.CHROMIUM} is missing: run scripts/setup.sh --dev (installs Debian's chromium)")
    workdir, jupyter_root = tmp_path / "work", tmp_path / "jupyter"
    workdir.mkdir()
    jupyter_root.mkdir()
    return workdir, jupyter_root


def test_open_run_sample_drag_pick(tmp_path, tiny_model):
    workdir, jupyter_root = browser_folders(tmp_path)
    env = {"MATVIEW_MODEL": str(tiny_model), "MATVIEW_NUM_SEEDS": "2", "MATVIEW_STEPS": "4",
           "MATVIEW_RESOLUTION": "32", "MATVIEW_BROWSER_RELIGHT": "0"}  # the kernel draws (no WebGL2's path)
    with lab_tools.jupyterlab(workdir, jupyter_root, photo=PHOTO, env=env) as lab, lab_tools.chromium_page() as page:
        with failure_report(page, tmp_path, jupyter_root):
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
    assert [pick[1] for pick in picks] == [seed]
    with sqlite3.connect(database) as db:
        replicates = db.execute("SELECT seed, rank FROM replicates WHERE capture_id = ?", (picks[0][0],)).fetchall()
        (path, sha), = db.execute("SELECT path, sha256 FROM capture_inputs").fetchall()
        (model_id, steps, variant), = db.execute("SELECT model_id, steps, variant FROM captures").fetchall()
    assert sorted(replicates) == [(0, 1), (1, 2)] or sorted(replicates) == [(0, 2), (1, 1)]
    assert dict(replicates)[seed] == 1
    assert Path(path) == PHOTO and sha == hashlib.sha256(PHOTO.read_bytes()).hexdigest()
    assert (model_id, steps, variant) == (str(tiny_model), 4, "colocated")
    assert len([p for p in (workdir / "matview-exports").iterdir() if p.is_dir()]) == 1


def test_the_app_serves_the_explorer_alone_and_records_a_pick(tmp_path, tiny_model):
    workdir, jupyter_root = browser_folders(tmp_path)
    env = {"MATVIEW_MODEL": str(tiny_model), "MATVIEW_NUM_SEEDS": "2", "MATVIEW_STEPS": "3", "MATVIEW_RESOLUTION": "32"}
    with lab_tools.voila_app(workdir, jupyter_root, photo=PHOTO, env=env) as app, lab_tools.chromium_page() as page:
        with failure_report(page, tmp_path, jupyter_root, explorer_log=False):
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
    assert [pick[1] for pick in picks] == [seed]
    assert (workdir / "explorer-app.ipynb").is_file() and not (workdir / "explorer.ipynb").exists()
    assert len([p for p in (workdir / "matview-exports").iterdir() if p.is_dir()]) == 1


def sample_and_wait(page, count: int) -> None:
    """Click Sample and wait for this run's "sampling done" line in the log (the status may
    still read "done" from the run before when the click has not reached the kernel yet)."""
    runs = lab_tools.log_text(page).count("sampling done in")
    page.click(".matview-sample")
    wait_until(lambda: lab_tools.log_text(page).count("sampling done in") > runs
               or "error" in lab_tools.status_text(page), 180, "sampling to finish")
    assert "done" in lab_tools.status_text(page), lab_tools.log_text(page)
    lab_tools.wait_for_cards(page, count)


def drag_changes_the_cards(page) -> None:
    surface = lab_tools.card_surface(page)
    surface.scroll_into_view_if_needed()
    time.sleep(0.3)
    before = lab_tools.surface_pixels(surface)
    lab_tools.drag(page, surface, [(0.1, 0.5), (0.02, 0.9), (0.01, 0.95)])   # on the first card
    wait_until(lambda: lab_tools.surface_pixels(surface) != before, 20, "the cards to change")


def upload(page, name: str, content: bytes) -> None:
    with page.expect_file_chooser() as chooser:
        page.locator(".matview-upload").click()
    chooser.value.set_files(files=[{"name": name, "mimeType": "image/png", "buffer": content}])


def photo_bytes(seed: int) -> bytes:
    import io

    import numpy as np
    from PIL import Image

    rng = np.random.default_rng(seed)
    buffer = io.BytesIO()
    Image.fromarray(rng.integers(0, 255, (48, 48, 3), dtype=np.uint8)).save(buffer, format="PNG")
    return buffer.getvalue()


def test_an_hour_of_work(tmp_path, tiny_model):
    """Issue 15's path: sample, pick, sample again (cards still render and drag), the compare
    view (wipe, readout) and the uncertainty view, sort, upload two photos with the same name
    (both captures keep their own photo), a bad photo's error in the status; no "No such comm",
    no title="null", no horizontal overflow."""
    pytest.importorskip("playwright")
    workdir, jupyter_root = tmp_path / "work", tmp_path / "jupyter"
    workdir.mkdir()
    jupyter_root.mkdir()
    env = {"MATVIEW_MODEL": str(tiny_model), "MATVIEW_NUM_SEEDS": "3", "MATVIEW_STEPS": "3",
           "MATVIEW_RESOLUTION": "32"}
    database = workdir / "matview-session.sqlite"
    with lab_tools.jupyterlab(workdir, jupyter_root, photo=PHOTO, env=env) as lab, lab_tools.chromium_page() as page:
        with failure_report(page, tmp_path, jupyter_root):
            lab_tools.open_and_run_all(page, lab)
            sample_and_wait(page, 3)
            page.locator(".matview-pick").first.click()
            wait_until(lambda: len(lab_tools.picks_in(database)) == 1, 20, "the first pick")
            wait_until(lambda: page.locator(".matview-preview3d").is_visible(), 60, "the 3D preview")
            assert "✓ picked" in page.locator(".matview-pick-info").inner_text()
            assert page.locator(".matview-pick-info a.matview-download").count() == 1

            sample_and_wait(page, 3)                                   # defect 1: after a pick, sample again
            assert not page.locator(".matview-preview3d").is_visible()  # the old capture's preview is gone
            drag_changes_the_cards(page)
            assert "drawing the cards failed" not in lab_tools.log_text(page)
            page.locator(".matview-card .matview-open").first.click()    # the compare view
            page.wait_for_selector(".matview-compare img.matview-compare-image", state="visible", timeout=30_000)
            page.wait_for_function("""() => { const i = document.querySelector('.matview-compare-image');
                                              return i.complete && i.naturalWidth === 32; }""", timeout=30_000)
            page.locator(".matview-compare-mode button", has_text="wipe").click()
            wiped = page.locator(".matview-wipe-box")                 # drawn by the page: photo over re-render
            wait_until(lambda: page.locator(".matview-compare-wipe").is_visible(), 20, "the wipe slider")
            page.wait_for_function("""() => Array.from(document.querySelectorAll('.matview-wipe-box img'))
                                      .filter(i => i.complete && i.naturalWidth === 32).length === 2""", timeout=30_000)
            before = wiped.screenshot()
            lab_tools.drag(page, wiped, [(0.9, 0.5), (0.2, 0.5), (0.1, 0.5)])
            wait_until(lambda: wiped.screenshot() != before, 20, "the wipe to move")
            slider = page.locator(".matview-compare-wipe .widget-readout")
            wait_until(lambda: float(slider.inner_text()) < 0.2, 20, "the kernel's wipe slider to follow the drag")
            assert "roughness" in page.locator(".matview-compare-readout").inner_text()
            page.screenshot(path=str(tmp_path / "compare.png"))
            page.locator(".matview-uncertainty-toggle").click()             # the uncertainty view
            page.wait_for_function("""() => Array.from(document.querySelectorAll('.matview-uncertainty img'))
                                      .filter(i => i.complete && i.naturalWidth === 32).length === 4""", timeout=30_000)
            wait_until(lambda: "normals: 0 …" in page.locator(".matview-uncertainty").inner_text(), 20,
                       "the uncertainty's last label")                 # labels and images arrive as separate updates
            page.screenshot(path=str(tmp_path / "uncertainty.png"), full_page=True)
            page.locator(".matview-compare-close").click()
            def shown_order(key: str) -> list[int]:
                """The cards' seeds or ranks in the order the page shows them ("seed 2 · rank 1")."""
                texts = page.locator(".matview-card").evaluate_all("cards => cards.map(c => c.innerText)")
                return [int(re.search(key + r" (\d+)", text).group(1)) for text in texts if re.search(key + r" (\d+)", text)]

            page.locator(".matview-sort button", has_text="by seed").click()  # each sort shown before the next
            wait_until(lambda: (seeds := shown_order("seed")) == sorted(seeds) and len(seeds) == 3, 30, "the cards by seed")
            page.locator(".matview-sort button", has_text="by rank").click()
            wait_until(lambda: (ranks := shown_order("rank")) == sorted(ranks) and len(ranks) == 3, 30, "the cards by rank")

            def focused_seed() -> str | None:
                """The seed class of the one focused card (None while none or two are: an update in flight)."""
                classes = page.locator(".matview-card.matview-focused").evaluate_all("cards => cards.map(c => c.className)")
                seeds = {c for names in classes for c in names.split() if c.startswith("matview-seed-")}
                return seeds.pop() if len(seeds) == 1 else None

            strip = lab_tools.card_surface(page)                        # keyboard: a click on a card, then keys
            strip.click(position={"x": 5, "y": 5})
            first = wait_until(focused_seed, 20, "the card's focus")
            page.evaluate("document.querySelector('.jp-Notebook').focus()")  # JupyterLab may take the focus after a click
            page.keyboard.press("ArrowRight")
            wait_until(lambda: focused_seed() not in (None, first), 20, "ArrowRight to focus the next card")
            time.sleep(0.5)                                             # one key, one step (never sent twice)
            order = [c for names in page.locator(".matview-card").evaluate_all("cards => cards.map(c => c.className)")
                     for c in names.split() if c.startswith("matview-seed-")]
            second = focused_seed()
            assert second == order[(order.index(first) + 1) % len(order)], (first, second, order)
            assert page.evaluate("window.__matviewShortcuts.size") == 1
            photo_field = page.locator(".matview-photo input")          # typing over the cards stays typing
            photo = photo_field.input_value()
            photo_field.click()
            page.keyboard.press("End")                                  # the caret where typing appends, however long the path
            strip.hover()
            picks = len(lab_tools.picks_in(database))
            uncertainty_shown = page.locator(".matview-uncertainty").is_visible()
            page.keyboard.type("up")                                    # u: uncertainty, p: pick, were they shortcuts
            page.keyboard.press("ArrowLeft")
            assert photo_field.input_value() == photo + "up"
            time.sleep(1.0)
            assert focused_seed() == second and len(lab_tools.picks_in(database)) == picks
            assert page.locator(".matview-uncertainty").is_visible() == uncertainty_shown
            photo_field.fill(photo)

            layout = page.evaluate("""() => ({
              nulls: document.querySelectorAll('.matview-explorer [title="null"]').length,
              overflowing: Array.from(document.querySelectorAll('.matview-card, .matview-explorer, .matview-row'))
                .filter(e => e.scrollWidth > e.clientWidth).length,
              fov: document.querySelector('.matview-fov input').value })""")
            assert layout == {"nulls": 0, "overflowing": 0, "fov": "45"}, layout

            contents = [photo_bytes(1), photo_bytes(2)]                 # defect 2: two uploads named 00.png
            for content in contents:
                shown = page.locator(".matview-photo input").input_value()
                upload(page, "00.png", content)                         # a new path (content-addressed), not the last one
                wait_until(lambda: (value := page.locator(".matview-photo input").input_value()) != shown
                           and value.endswith("00.png"), 20, "the upload")
                sample_and_wait(page, 3)
                before = len(lab_tools.picks_in(database))
                page.locator(".matview-pick").first.click()
                wait_until(lambda: len(lab_tools.picks_in(database)) == before + 1, 20, "the pick")

            photo_field = page.locator(".matview-photo input")          # defect 3: a bad photo
            photo_field.click()                                         # a user points at the field to type
            photo_field.fill(str(REPO / "README.md"))
            photo_field.press("Enter")
            wait_until(lambda: "error" in lab_tools.status_text(page), 20, "the error in the status")
            assert "cannot read as an image" in lab_tools.status_text(page)
            assert "cannot read as an image" in page.locator(".matview-message").inner_text()
            assert page.locator(".matview-card").count() == 0
            time.sleep(6)                                               # replaced widgets close after 5 s
        server_log = lab_tools.server_log(jupyter_root, tail=1_000_000)
    assert "No such comm" not in server_log
    with sqlite3.connect(database) as db:
        inputs = db.execute("SELECT c.id, i.path, i.sha256 FROM captures c JOIN capture_inputs i ON i.capture_id = c.id "
                            "ORDER BY c.id").fetchall()
    assert len(inputs) == 3
    uploaded = inputs[1:]
    assert uploaded[0][1] != uploaded[1][1] and all(Path(path).name.endswith("00.png") for _, path, _ in uploaded)
    for (_, path, digest), content in zip(uploaded, contents):
        assert digest == hashlib.sha256(content).hexdigest() == hashlib.sha256(Path(path).read_bytes()).hexdigest()


JS_CANVAS_PIXELS = "(canvas) => canvas.matviewPixels()"
JS_KERNEL_EXEC = """(code) => window.jupyterapp.shell.currentWidget.sessionContext.session.kernel
  .requestExecute({code, silent: true}).done.then(() => null)"""


def test_the_browser_relights_the_cards(tmp_path, tiny_model):
    """MATVIEW_BROWSER_RELIGHT=1: WebGL2 canvases draw the relit cards with the renderer's own
    shader (the same pixels as the kernel's GL renderer), a drag redraws every row in the page
    and the kernel's light follows."""
    import numpy as np

    workdir, jupyter_root = browser_folders(tmp_path)
    env = {"MATVIEW_MODEL": str(tiny_model), "MATVIEW_NUM_SEEDS": "7", "MATVIEW_STEPS": "3",
           "MATVIEW_RESOLUTION": "32", "MATVIEW_BROWSER_RELIGHT": "1"}
    with lab_tools.jupyterlab(workdir, jupyter_root, photo=PHOTO, env=env) as lab, lab_tools.chromium_page() as page:
        with failure_report(page, tmp_path, jupyter_root):
            lab_tools.open_and_run_all(page, lab)
            page.click(".matview-sample")
            wait_until(lambda: "done" in lab_tools.status_text(page) or "error" in lab_tools.status_text(page),
                       180, "sampling to finish")
            assert "done" in lab_tools.status_text(page), lab_tools.log_text(page)
            canvases = page.locator(".matview-relit-canvas")
            wait_until(lambda: canvases.count() == 2, 20, "two rows of browser-relit cards (5 + 2)")
            assert not page.locator(".matview-card-image").first.is_visible()   # the kernel's strip stays hidden
            frames = lambda: [int(canvases.nth(i).evaluate("c => c.parentElement.dataset.frames || '0'")) for i in range(2)]
            wait_until(lambda: min(frames()) > 0, 20, "both canvases to draw")
            assert "relighting in the browser failed" not in lab_tools.log_text(page)

            time.sleep(1.0)  # the last step's maps are in the page
            rendered = workdir / "kernel-render.npy"
            page.evaluate(JS_KERNEL_EXEC, (
                "import numpy as np\n"
                "from matview.render.gl import GLRenderer\n"
                "_row = app.cards.rows[0]\n"
                "_renderer = GLRenderer(32)\n"
                "_renderer.upload(np.stack([app.state.card(s).maps for s in _row.seeds]))\n"
                f"np.save({str(rendered)!r}, np.asarray(_renderer.render_uploaded(app.state.light, "
                "camera_distance=app.state.camera_distance)))\n"
                "_renderer.close()\n"))
            wait_until(rendered.is_file, 20, "the kernel's render of the first row")
            kernel = np.load(rendered)                                   # (5, 32, 32, 3), the cards in row order
            browser = np.array(canvases.first.evaluate(JS_CANVAS_PIXELS), dtype=np.int16).reshape(32, 5 * 32, 4)[..., :3]
            browser = browser.reshape(32, 5, 32, 3).transpose(1, 0, 2, 3)
            difference = np.abs(browser - kernel.astype(np.int16))      # nothing is picked yet: no frame
            assert difference.max() <= 3, difference.max()
            assert browser.std() > 1.0                                   # not a flat placeholder

            before = [frames(), canvases.nth(1).evaluate(JS_CANVAS_PIXELS)]
            azimuth = float(page.locator(".matview-azimuth .widget-readout").inner_text())
            lab_tools.drag(page, canvases.first, [(0.1, 0.5), (0.17, 0.3), (0.19, 0.1)])   # on the first card
            after = frames()
            assert after[0] > before[0][0] and after[1] > before[0][1]   # both rows redrew during the drag
            assert canvases.nth(1).evaluate(JS_CANVAS_PIXELS) != before[1]
            readout = page.locator(".matview-azimuth .widget-readout")
            wait_until(lambda: 20 < float(readout.inner_text()) < 70 and float(readout.inner_text()) != azimuth, 10,
                       "the kernel's light (the azimuth slider) to follow the drag to the upper right")


# --- issue 26, item 4: the explorer's defects seen in a day of standalone use ------------------------

JS_LAYOUT = """() => {
  const root = document.querySelector('.matview-explorer');
  const cut = (e) => e.offsetParent !== null && e.scrollWidth > e.clientWidth + 1;
  const canvas = document.createElement('canvas').getContext('2d');
  const placeholderCut = (input) => {
    const style = getComputedStyle(input);
    canvas.font = style.font;
    const room = input.clientWidth - parseFloat(style.paddingLeft) - parseFloat(style.paddingRight);
    return input.offsetParent !== null && canvas.measureText(input.placeholder).width > room + 1;
  };
  const text = (e) => (e.innerText || e.placeholder || '').trim();
  return {
    labels: Array.from(root.querySelectorAll('.widget-label, .widget-label-basic')).filter(cut).map(text),
    placeholders: Array.from(root.querySelectorAll('input[placeholder]')).filter(placeholderCut).map(text),
    buttons: Array.from(root.querySelectorAll('.matview-runbar button, .matview-card button')).filter(cut).map(text),
  };
}"""
JS_CARDS = """() => {
  const root = document.querySelector('.matview-explorer').getBoundingClientRect();
  return Array.from(document.querySelectorAll('.matview-card')).filter(c => c.offsetParent !== null).map(card => {
    const box = card.getBoundingClientRect(), pick = card.querySelector('.matview-pick').getBoundingClientRect();
    return {top: box.top - root.top, height: box.height, pick_top: pick.top - box.top, pick_left: pick.left - box.left,
            pick_width: pick.width, picked: card.classList.contains('matview-picked')};
  });
}"""
JS_HEADER_GAPS = """() => Array.from(document.querySelectorAll('.matview-stats-table th')).map(th => {
  const range = document.createRange(); range.selectNodeContents(th);
  const box = range.getBoundingClientRect(); return [box.left, box.right];
}).filter(([l, r]) => r > l).map(([l, r], i, all) => i ? l - all[i - 1][1] : null).slice(1)"""


def wait_for_steps(page, count: int, timeout: float = 120) -> None:
    """Until `count` cards show a step past 0: a run's estimates are on screen."""
    import re

    def stepped() -> bool:
        labels = page.locator(".matview-card-label").all_inner_texts()
        steps = [int(m[1]) for text in labels if (m := re.search(r"step (\d+)/", text))]
        return len(labels) == count and (len(steps) < count or min(steps) > 0)   # ranked cards say no step

    wait_until(stepped, timeout, f"{count} cards with estimates")


@pytest.fixture(scope="module")
def large_photo(tmp_path_factory) -> bytes:
    """A 27 MB PNG (noise does not compress), as a phone writes one: past the websocket's 10 MiB."""
    import io

    import numpy as np
    from PIL import Image

    buffer = io.BytesIO()
    Image.fromarray(np.random.default_rng(0).integers(0, 255, (3000, 3000, 3), dtype=np.uint8)).save(
        buffer, format="PNG", compress_level=1)
    assert buffer.tell() > 26_000_000
    return buffer.getvalue()


def test_the_printed_url_opens_the_explorer_notebook(tmp_path):
    """`matview explore PHOTO` printed .../lab?token=…, which opens JupyterLab's launcher."""
    import re

    workdir, jupyter_root = browser_folders(tmp_path)
    with lab_tools.jupyterlab(workdir, jupyter_root, photo=PHOTO) as lab, lab_tools.chromium_page() as page:
        with failure_report(page, tmp_path, jupyter_root, explorer_log=False):
            printed = wait_until(lambda: re.search(r"(http://127\.0\.0\.1:\d+/\S*)\?token=", lab_tools.server_log(jupyter_root)),
                                 30, "the URL JupyterLab prints")[1]
            assert printed == f"{lab.url}/lab/tree/explorer.ipynb"
            page.goto(f"{printed}?token={lab.token}", timeout=90_000)
            page.wait_for_function(lab_tools.JS_KERNEL_IDLE, timeout=90_000)
            assert page.evaluate("window.jupyterapp.shell.currentWidget.context.path") == "explorer.ipynb"
            page.goto(f"{lab.url}/?token={lab.token}", timeout=90_000)            # so does the server's root
            page.wait_for_function(lab_tools.JS_KERNEL_IDLE, timeout=90_000)
            assert page.evaluate("window.jupyterapp.shell.currentWidget.context.path") == "explorer.ipynb"


def test_the_layout_holds_and_a_reload_keeps_the_run(tmp_path, tiny_model, large_photo):
    """Sample/Cancel cut to "Sa…"/"Ca…" beside an error, labels cut ("camera d", "ranker.json (for
    learned"), the stats headers run together, the pick bar and the compare view pushing the cards
    down, the picked card's content out of line with the others; a reload (F5) lost the cards; a
    27 MB upload never arrived."""
    workdir, jupyter_root = browser_folders(tmp_path)
    env = {"MATVIEW_MODEL": str(tiny_model), "MATVIEW_NUM_SEEDS": "3", "MATVIEW_STEPS": "3", "MATVIEW_RESOLUTION": "32"}
    database = workdir / "matview-session.sqlite"
    with lab_tools.jupyterlab(workdir, jupyter_root, photo=PHOTO, env=env) as lab, lab_tools.chromium_page() as page:
        with failure_report(page, tmp_path, jupyter_root):
            lab_tools.open_and_run_all(page, lab)
            sample_and_wait(page, 3)
            before = page.evaluate(JS_CARDS)
            page.locator(".matview-pick").first.click()
            wait_until(lambda: len(lab_tools.picks_in(database)) == 1, 20, "the pick")
            page.wait_for_selector(".matview-pick-info .matview-picked-badge", state="visible", timeout=20_000)
            wait_until(lambda: sum(card["picked"] for card in page.evaluate(JS_CARDS)) == 1, 20, "the picked card")
            picked = page.evaluate(JS_CARDS)
            assert abs(picked[0]["top"] - before[0]["top"]) <= 1, (before, picked)      # the pick bar is below
            for key in ("top", "height", "pick_top", "pick_left", "pick_width"):     # the picked card in line
                assert max(c[key] for c in picked) - min(c[key] for c in picked) <= 1, (key, picked)
            page.locator(".matview-card .matview-open").first.click()
            page.wait_for_selector(".matview-compare img.matview-compare-image", state="visible", timeout=30_000)
            assert abs(page.evaluate(JS_CARDS)[0]["top"] - before[0]["top"]) <= 1     # so is the compare view
            page.screenshot(path=str(tmp_path / "picked-and-compare.png"), full_page=True)
            page.locator(".matview-compare-close").click()
            gaps = wait_until(lambda: page.evaluate(JS_HEADER_GAPS), 20, "the stats table")
            page.locator(".matview-stats").screenshot(path=str(tmp_path / "stats.png"))
            page.locator(".matview-grid").screenshot(path=str(tmp_path / "cards-picked.png"))
            assert len(gaps) == 3 and min(gaps) >= 8, gaps                          # the headers stand apart
            assert page.evaluate(JS_LAYOUT) == {"labels": [], "placeholders": [], "buttons": []}
            assert page.locator(".matview-camera-distance .widget-label").inner_text() == "camera distance"  # not "camera d"

            page.reload()                                                           # F5: the same kernel, a new page
            lab_tools.open_and_run_all(page, lab)
            lab_tools.wait_for_cards(page, 3)
            page.wait_for_selector(".matview-card.matview-picked", timeout=30_000)
            assert "✓ picked" in page.locator(".matview-pick-info").inner_text()
            assert page.locator(".matview-pick:not([disabled])").count() == 3       # every replicate, still pickable
            assert "done" in lab_tools.status_text(page)

            photo_field = page.locator(".matview-photo input")                      # an error banner
            photo_field.fill(str(REPO / "README.md"))
            photo_field.press("Enter")
            wait_until(lambda: "error" in lab_tools.status_text(page), 20, "the error in the status")
            page.locator(".matview-runbar").screenshot(path=str(tmp_path / "runbar-error.png"))
            assert page.evaluate(JS_LAYOUT) == {"labels": [], "placeholders": [], "buttons": []}
            for button in (".matview-sample", ".matview-cancel"):
                assert page.locator(button).bounding_box()["width"] >= 80

            upload(page, "phone.png", large_photo)                                  # 27 MB
            wait_until(lambda: "phone.png" in page.locator(".matview-photo input").input_value(), 120, "the upload")
            wait_until(lambda: "error" not in lab_tools.status_text(page), 60, "the error to clear")
    (stored,) = (workdir / "matview-uploads").iterdir()
    assert stored.read_bytes() == large_photo


def test_the_standalone_app_finds_its_run_again_and_gives_the_export(tmp_path, tiny_model, large_photo):
    """In Voilà: a 27 MB upload; a tab closed mid-run left the run in a kernel nobody could reach
    and the next page started empty; a reload lost the cards; the export's download link answered
    403 "File not allowlisted" (it pointed at /voila/files/files/…)."""
    workdir, jupyter_root = browser_folders(tmp_path)
    env = {"MATVIEW_MODEL": str(tiny_model), "MATVIEW_NUM_SEEDS": "2", "MATVIEW_STEPS": "1000",
           "MATVIEW_RESOLUTION": "32"}
    database = workdir / "matview-session.sqlite"
    with lab_tools.voila_app(workdir, jupyter_root, photo=PHOTO, env=env) as app, lab_tools.chromium_page() as page:
        with failure_report(page, tmp_path, jupyter_root, explorer_log=False):
            page.goto(app.url, timeout=120_000)
            page.wait_for_selector(".matview-sample", timeout=120_000)
            upload(page, "phone.png", large_photo)
            wait_until(lambda: "phone.png" in page.locator(".matview-photo input").input_value(), 120, "the upload")
            page.click(".matview-sample")
            wait_for_steps(page, 2)                                                   # estimates, mid-run
            assert "sampling" in lab_tools.status_text(page)
            page.goto("about:blank")                                                  # the tab closed mid-run

            page.goto(app.url, timeout=120_000)                                       # and opened again: a new kernel
            page.wait_for_selector(".matview-sample", timeout=120_000)
            assert "phone.png" in page.locator(".matview-photo input").input_value()
            wait_until(lambda: "following the run" in lab_tools.status_text(page), 60, "the page to find the run")
            wait_for_steps(page, 2)
            lab_tools.wait_for_cards(page, 2)
            page.click(".matview-cancel")                                             # reaches the other kernel
            wait_until(lambda: "cancelled" in lab_tools.status_text(page), 60, "the run to stop")
            wait_until(lambda: page.locator(".matview-pick:not([disabled])").count() == 2, 60, "pickable cards")
            page.locator(".matview-pick").first.click()
            picks = wait_until(lambda: lab_tools.picks_in(database), 20, "the pick in the database")
            link = page.locator(".matview-pick-info a.matview-download")
            link.wait_for(state="visible", timeout=20_000)
            with page.expect_download(timeout=60_000) as download:
                link.click()
            (archive,) = (workdir / "matview-exports").glob("*.zip")
            assert download.value.suggested_filename == archive.name
            assert Path(download.value.path()).read_bytes() == archive.read_bytes()
            page.screenshot(path=str(tmp_path / "app-picked.png"), full_page=True)

            page.reload()                                                             # F5: another new kernel
            page.wait_for_selector(".matview-card.matview-picked", timeout=120_000)
            lab_tools.wait_for_cards(page, 2)
            assert "✓ picked" in page.locator(".matview-pick-info").inner_text()
            assert page.locator(".matview-pick:not([disabled])").count() == 2
    assert len(picks) == 1


def test_four_clicks_on_the_photo_rectify_it(tmp_path, tiny_model):
    """Issue 26: Corners shows the whole photo; four clicks on it become the corners of the
    rectification (in the photo's own pixels, drawn on it, saved with the settings) and a
    capture runs with them."""
    import json

    workdir, jupyter_root = browser_folders(tmp_path)
    env = {"MATVIEW_MODEL": str(tiny_model), "MATVIEW_NUM_SEEDS": "2", "MATVIEW_STEPS": "2",
           "MATVIEW_RESOLUTION": "32", "MATVIEW_BROWSER_RELIGHT": "0"}
    clicks = [(0.8, 0.15), (0.15, 0.2), (0.2, 0.85), (0.9, 0.8)]   # fractions of the shown photo, any order
    with lab_tools.jupyterlab(workdir, jupyter_root, photo=PHOTO, env=env) as lab, lab_tools.chromium_page() as page:
        with failure_report(page, tmp_path, jupyter_root):
            lab_tools.open_and_run_all(page, lab)
            page.locator(".matview-corners-toggle").click()
            image = page.locator("img.matview-frame-photo")
            page.wait_for_function("""() => { const i = document.querySelector('img.matview-frame-photo');
                                              return i && i.complete && i.naturalWidth === 480; }""", timeout=60_000)
            image.scroll_into_view_if_needed()
            before = image.evaluate(lab_tools.JS_PIXELS)
            box = image.bounding_box()
            for u, v in clicks:
                page.mouse.click(box["x"] + u * box["width"], box["y"] + v * box["height"])
                time.sleep(0.2)
            status = page.locator(".matview-corners-status")
            wait_until(lambda: "rectified to the square of" in status.inner_text(), 30, "the fourth corner")
            settings_file = workdir / "matview-explorer.json"
            saved = wait_until(lambda: json.loads(settings_file.read_text()).get("corners"), 20, "the saved corners")
            # 640 x 480 photo shown at 480 x 360: a shown pixel is 4/3 of the photo's; ordered TL, TR, BR, BL
            expected = [(0.15, 0.2), (0.8, 0.15), (0.9, 0.8), (0.2, 0.85)]
            for (x, y), (u, v) in zip(zip(saved[0::2], saved[1::2]), expected):
                assert abs(x - u * 640) < 3 and abs(y - v * 480) < 3, (saved, expected)
            wait_until(lambda: image.evaluate(lab_tools.JS_PIXELS) != before, 20, "the corners drawn on the photo")
            pixels = image.evaluate(lab_tools.JS_PIXELS)
            x, y = round(0.15 * 480), round(0.2 * 360)
            offset = (y * 480 + x) * 4
            assert pixels[offset : offset + 3] == [255, 64, 160]           # the marker where it was clicked
            sample_and_wait(page, 2)
            assert "rectifying the photo" in lab_tools.log_text(page)
