"""Helpers for driving the explorer in a real browser: JupyterLab started through
`matview explore` (or Voilà through `matview explore --app`) on 127.0.0.1 with hermetic Jupyter
folders, and Debian's chromium through Playwright (never a Playwright browser download). Used by
tests/e2e/test_browser.py and benchmarks/app_bench.py."""

from __future__ import annotations

import contextlib
import os
import secrets
import signal
import socket
import sqlite3
import subprocess
import sys
import time
import urllib.request
from dataclasses import dataclass
from pathlib import Path

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]
JS_KERNEL_IDLE = """() => {
  const app = window.jupyterapp; const w = app && app.shell.currentWidget;
  const kernel = w && w.sessionContext && w.sessionContext.session && w.sessionContext.session.kernel;
  return !!(kernel && kernel.status === 'idle' && w.content && w.content.widgets && w.content.widgets.length);
}"""
JS_PIXELS = """(img) => {
  const c = document.createElement('canvas'); c.width = img.naturalWidth; c.height = img.naturalHeight;
  const g = c.getContext('2d'); g.drawImage(img, 0, 0);
  return Array.from(g.getImageData(0, 0, c.width, c.height).data);
}"""
JS_COUNT_LOADS = """() => {
  window.__matviewLoads = 0;
  document.addEventListener('load', (e) => {
    if (e.target.classList && e.target.classList.contains('matview-card-image')) window.__matviewLoads += 1;
  }, true);
}"""


@dataclass
class Lab:
    url: str
    token: str
    workdir: Path
    process: subprocess.Popen

    def notebook_url(self, name: str = "explorer.ipynb") -> str:
        return f"{self.url}/lab/tree/{name}?token={self.token}&reset"


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def hermetic_env(root: Path, extra: dict[str, str] | None = None) -> dict[str, str]:
    """Environment whose Jupyter/IPython config, data, runtime and settings live under `root`."""
    env = {k: v for k, v in os.environ.items() if not k.startswith(("JUPYTER", "IPYTHON", "MATVIEW_"))}
    for name, sub in [("JUPYTER_CONFIG_DIR", "config"), ("JUPYTER_DATA_DIR", "data"), ("JUPYTER_RUNTIME_DIR", "runtime"),
                      ("IPYTHONDIR", "ipython"), ("JUPYTERLAB_SETTINGS_DIR", "lab-settings"),
                      ("JUPYTERLAB_WORKSPACES_DIR", "lab-workspaces")]:
        (root / sub).mkdir(parents=True, exist_ok=True)
        env[name] = str(root / sub)
    notification = root / "lab-settings" / "@jupyterlab" / "apputils-extension" / "notification.jupyterlab-settings"
    notification.parent.mkdir(parents=True, exist_ok=True)
    notification.write_text('{"fetchNews": "false", "checkForUpdates": false}')
    env["JUPYTER_PLATFORM_DIRS"] = "1"
    env["OMP_NUM_THREADS"] = env.get("OMP_NUM_THREADS", "1")
    env.update(extra or {})
    return env


@contextlib.contextmanager
def jupyterlab(workdir: Path, jupyter_root: Path, *, photo: Path | None = None, env: dict[str, str] | None = None,
               timeout: float = 90.0):
    """`matview explore [photo] --no-browser` on a free port of 127.0.0.1 in `workdir`; yields a
    `Lab` once the server answers, and stops the server (its whole process group) on exit."""
    port, token = free_port(), secrets.token_hex(16)
    command = [sys.executable, "-m", "matview.cli", "explore", *([str(photo)] if photo else []),
               "--dir", str(workdir), "--port", str(port), "--no-browser",
               "--jupyter-arg=--LabApp.expose_app_in_browser=True", f"--jupyter-arg=--IdentityProvider.token={token}",
               "--jupyter-arg=--ServerApp.port_retries=0", "--jupyter-arg=--LabApp.news_url=",
               "--jupyter-arg=--LabApp.check_for_updates_class=jupyterlab.NeverCheckForUpdate"]
    log = open(jupyter_root / "server.log", "wb")
    process = subprocess.Popen(command, cwd=workdir, env=hermetic_env(jupyter_root, env), stdout=log,
                               stderr=subprocess.STDOUT, start_new_session=True)
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + timeout
        while True:
            if process.poll() is not None:
                raise RuntimeError(f"JupyterLab exited with {process.returncode}:\n{server_log(jupyter_root)}")
            try:
                with urllib.request.urlopen(f"{url}/api/status?token={token}", timeout=2) as response:
                    if response.status == 200:
                        break
            except OSError:
                pass
            if time.monotonic() > deadline:
                raise RuntimeError(f"JupyterLab did not answer within {timeout} s:\n{server_log(jupyter_root)}")
            time.sleep(0.25)
        yield Lab(url, token, workdir, process)
    finally:
        stop(process)
        log.close()


@dataclass
class App:
    url: str
    workdir: Path
    process: subprocess.Popen


@contextlib.contextmanager
def voila_app(workdir: Path, jupyter_root: Path, *, photo: Path | None = None, env: dict[str, str] | None = None,
              timeout: float = 90.0):
    """`matview explore --app [photo] --no-browser` on a free port of 127.0.0.1 in `workdir`, with a
    token of ours; yields an `App` (its url carries the token) once the port accepts connections
    (asking for the page would start a kernel), and stops the server (its whole process group) on exit."""
    port, token = free_port(), secrets.token_hex(16)
    command = [sys.executable, "-m", "matview.cli", "explore", "--app", *([str(photo)] if photo else []),
               "--dir", str(workdir), "--port", str(port), "--no-browser", "--jupyter-arg=--Voila.port_retries=0",
               f"--jupyter-arg=--Voila.token={token}"]
    log = open(jupyter_root / "server.log", "wb")
    process = subprocess.Popen(command, cwd=workdir, env=hermetic_env(jupyter_root, env), stdout=log,
                               stderr=subprocess.STDOUT, start_new_session=True)
    try:
        deadline = time.monotonic() + timeout
        while True:
            if process.poll() is not None:
                raise RuntimeError(f"Voilà exited with {process.returncode}:\n{server_log(jupyter_root)}")
            with contextlib.suppress(OSError), socket.create_connection(("127.0.0.1", port), timeout=1):
                break
            if time.monotonic() > deadline:
                raise RuntimeError(f"Voilà did not listen within {timeout} s:\n{server_log(jupyter_root)}")
            time.sleep(0.25)
        yield App(f"http://127.0.0.1:{port}/?token={token}", workdir, process)
    finally:
        stop(process)
        log.close()


def stop(process: subprocess.Popen) -> None:
    """SIGTERM to the server's process group (the kernels it started shut down with it), then SIGKILL."""
    if process.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(process.pid, signal.SIGTERM)
        try:
            process.wait(15)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(process.pid, signal.SIGKILL)
            process.wait(5)


def server_log(jupyter_root: Path, tail: int = 4000) -> str:
    path = jupyter_root / "server.log"
    return path.read_text(errors="replace")[-tail:] if path.exists() else ""


@contextlib.contextmanager
def chromium_page(viewport=(1400, 1100)):
    from playwright.sync_api import sync_playwright

    with sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS, headless=True)
        try:
            page = browser.new_page(viewport={"width": viewport[0], "height": viewport[1]})
            yield page
        finally:
            browser.close()


def open_and_run_all(page, lab: Lab, timeout_ms: int = 90_000) -> None:
    """Open the explorer notebook, wait for an idle kernel, run all cells, wait for the app."""
    page.goto(lab.notebook_url(), timeout=timeout_ms)
    page.wait_for_function(JS_KERNEL_IDLE, timeout=timeout_ms)
    page.evaluate("() => window.jupyterapp.commands.execute('notebook:run-all-cells')")
    page.wait_for_selector(".matview-sample", timeout=timeout_ms)


def card_pixels(page, index: int = 0) -> list[int]:
    return page.locator(".matview-card-image").nth(index).evaluate(JS_PIXELS)


def card_surface(page):
    """The first row of cards as the user sees it: the browser-relit canvas (the default) or,
    where the kernel draws, the strip image."""
    canvas = page.locator(".matview-relit-canvas >> visible=true").first   # rows replaced by a sort linger hidden
    return canvas if canvas.count() else page.locator(".matview-card-image >> visible=true").first


def surface_pixels(surface) -> list[int]:
    """RGBA bytes that `card_surface` shows now."""
    return surface.evaluate("(e) => e.matviewPixels ? e.matviewPixels() : (%s)(e)" % JS_PIXELS)


def wait_for_cards(page, count: int, timeout_ms: int = 120_000) -> None:
    """Until there are `count` cards and every row has drawn: each card image strip has loaded a
    frame, or each browser-relit canvas has drawn one."""
    page.wait_for_function(
        """(n) => { const imgs = Array.from(document.querySelectorAll('.matview-card-image'));
                    const canvases = Array.from(document.querySelectorAll('.matview-relit-canvas'))
                      .filter(c => c.offsetParent !== null);
                    const drawn = canvases.length > 0
                      ? canvases.every(c => Number(c.parentElement.dataset.frames || 0) > 0)
                      : imgs.length > 0 && imgs.every(i => i.complete && i.naturalWidth > 0);
                    return document.querySelectorAll('.matview-card').length === n && drawn; }""",
        arg=count, timeout=timeout_ms)


def status_text(page) -> str:
    return page.locator(".matview-status").inner_text()


def log_text(page) -> str:
    return page.locator(".matview-log textarea").input_value(timeout=5000)


def drag(page, locator, points: list[tuple[float, float]], steps: int = 5) -> None:
    """Press on `locator` at the first (u, v) (fractions of its box), move through the others, release."""
    box = locator.bounding_box()
    xy = [(box["x"] + u * box["width"], box["y"] + v * box["height"]) for u, v in points]
    page.mouse.move(*xy[0])
    page.mouse.down()
    for x, y in xy[1:]:
        page.mouse.move(x, y, steps=steps)
    page.mouse.up()


def picks_in(database: Path) -> list[tuple]:
    if not database.exists():
        return []
    with contextlib.closing(sqlite3.connect(database, timeout=5)) as db:
        try:
            return db.execute("SELECT capture_id, seed FROM picks ORDER BY id").fetchall()
        except sqlite3.OperationalError:
            return []
