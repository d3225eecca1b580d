"""Explorer responsiveness, measured in a real browser (JupyterLab + Debian's chromium).

    .venv/bin/python benchmarks/app_bench.py [--preset tiny] [--seeds 10] [--resolution 64] [--steps 8]

Two figures, both taken with page JavaScript in the browser:
* first_preview_s: from the click on Sample (once the app reports "ready": torch and the
  capture pipeline imported) to the first card image showing a live x0 estimate
  (the first card `load` event whose pixels are not the flat placeholder); goal ≤ 1 s with a
  small model. `kernel_first_preview_s` is the same span seen by the kernel (start_sampling to
  the first sampler callback).
* drag_fps: card image `load` events per strip per second (each row of cards is one strip
  image, see matview.app.cards) while the light is dragged
  continuously over the cards for `--drag-seconds` (button-held mousemove events dispatched by
  page JS at `--pointer-rate` per second on a fixed schedule, like a real mouse: a busy page
  gets the late events in a burst, not a slower mouse; Playwright's own mouse needs a round
  trip per move); goal ≥ 15. The view forwards at most 20 pointer events a second
  (matview.app.cards.POINTER_THROTTLE_MS) and paces frames at 30 fps: 20 is the ceiling.
  `orbit_fps` is the same with the light orbiting by itself (no pointer events).
* cpu_ms_per_frame: CPU time of all processes involved (kernel, JupyterLab server, chromium)
  per shown frame, from /proc. Unlike the rates it does not depend on what else the machine
  runs: on an idle 2-core machine about 2000 / cpu_ms_per_frame frames per second fit.
The model is a freshly built (untrained) `--preset` network saved to a temporary folder: the
timings depend on its size, not on its training. JupyterLab, its kernel and chromium run as in
tests/e2e/test_browser.py (hermetic Jupyter folders, OMP_NUM_THREADS=1 unless set). Prints JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

JS_WATCH = """() => {
  window.__matview = {click: null, firstPreview: null, firstRow: null, loads: 0, counting: false};
  const placeholder = (img) => {
    const c = document.createElement('canvas'); c.width = img.naturalWidth; c.height = img.naturalHeight;
    const g = c.getContext('2d'); g.drawImage(img, 0, 0);
    const d = g.getImageData(0, 0, c.width, c.height).data;
    for (let i = 0; i < d.length; i += 4) if (d[i] !== d[0] || d[i + 1] !== d[1] || d[i + 2] !== d[2]) return false;
    return true;
  };
  document.addEventListener('click', (e) => {
    if (e.target.closest && e.target.closest('.matview-sample')) window.__matview.click = performance.now();
  }, true);
  document.addEventListener('load', (e) => {
    const m = window.__matview;
    if (!(e.target.classList && e.target.classList.contains('matview-card-image'))) return;
    if (m.counting) m.loads += 1;
    if (m.click !== null && m.firstPreview === null && !placeholder(e.target)) m.firstPreview = performance.now();
  }, true);
  new MutationObserver((records) => {   // relit by the browser: the first frame with a card's maps
    const m = window.__matview;
    if (m.click === null || m.firstPreview !== null) return;
    if (m.firstRow === null) m.firstRow = performance.now();   // a row drawn, placeholders or maps
    if (records.some((r) => Number(r.target.dataset.ready || 0) > 0)) m.firstPreview = performance.now();
  }).observe(document.body, {subtree: true, attributes: true, attributeFilter: ['data-ready']});
}"""

JS_DRAG = """async ({seconds, rate}) => {
  const imgs = Array.from(document.querySelectorAll('.matview-card-image'));
  const m = window.__matview;
  const at = (img, u, v) => { const r = img.getBoundingClientRect();
    return {bubbles: true, cancelable: true, buttons: 1, clientX: r.left + u * r.width, clientY: r.top + v * r.height}; };
  imgs[0].dispatchEvent(new MouseEvent('mousedown', at(imgs[0], 0.5, 0.5)));
  m.loads = 0; m.counting = true;
  const t0 = performance.now(); let n = 0;
  while (performance.now() - t0 < seconds * 1000) {
    const img = imgs[Math.floor(n / 60) % imgs.length];
    const phase = (n % 60) / 60;
    img.dispatchEvent(new MouseEvent('mousemove', at(img, 0.05 + 0.9 * phase, 0.2 + 1.2 * Math.abs(0.5 - phase))));
    n += 1;
    await new Promise((resolve) => setTimeout(resolve, Math.max(0, t0 + n * 1000 / rate - performance.now())));
  }
  const elapsed = performance.now() - t0;
  m.counting = false;
  imgs[0].dispatchEvent(new MouseEvent('mouseup', at(imgs[0], 0.5, 0.5)));
  return [m.loads, elapsed, n];
}"""

JS_DRAG_ON = """async ({selector, seconds, rate}) => {
  const img = document.querySelector(selector);
  let loads = 0;
  const count = (e) => { if (e.target === img) loads += 1; };
  document.addEventListener('load', count, true);
  const at = (u, v) => { const r = img.getBoundingClientRect();
    return {bubbles: true, cancelable: true, buttons: 1, clientX: r.left + u * r.width, clientY: r.top + v * r.height}; };
  img.dispatchEvent(new MouseEvent('mousedown', at(0.5, 0.5)));
  const t0 = performance.now(); let n = 0;
  while (performance.now() - t0 < seconds * 1000) {
    const phase = (n % 60) / 60;
    img.dispatchEvent(new MouseEvent('mousemove', at(0.05 + 0.9 * Math.abs(1 - 2 * phase), 0.3 + 0.4 * phase)));
    n += 1;
    await new Promise((resolve) => setTimeout(resolve, Math.max(0, t0 + n * 1000 / rate - performance.now())));
  }
  const elapsed = performance.now() - t0;
  img.dispatchEvent(new MouseEvent('mouseup', at(0.5, 0.5)));
  document.removeEventListener('load', count, true);
  return [loads, elapsed];
}"""

JS_DRAG_CANVAS = """async ({seconds, rate}) => {
  const canvases = Array.from(document.querySelectorAll('.matview-relit-canvas'));
  const frames = () => canvases.map((c) => Number(c.parentElement.dataset.frames || 0));
  const target = canvases[0];
  const tiles = Math.round(target.width / target.height);   // square cards side by side
  const at = (u, v) => { const r = target.getBoundingClientRect();
    return {bubbles: true, cancelable: true, button: 0, buttons: 1, clientX: r.left + u * r.width, clientY: r.top + v * r.height}; };
  target.dispatchEvent(new MouseEvent('mousedown', at(0.5 / tiles, 0.5)));
  const before = frames();
  const t0 = performance.now(); let n = 0;
  while (performance.now() - t0 < seconds * 1000) {
    const phase = (n % 60) / 60;   // across the first card, as JS_DRAG does
    target.dispatchEvent(new MouseEvent('mousemove', at((0.05 + 0.9 * phase) / tiles, 0.2 + 1.2 * Math.abs(0.5 - phase))));
    n += 1;
    await new Promise((resolve) => setTimeout(resolve, Math.max(0, t0 + n * 1000 / rate - performance.now())));
  }
  const elapsed = performance.now() - t0;
  const drawn = frames().map((f, i) => f - before[i]);
  target.dispatchEvent(new MouseEvent('mouseup', at(0.1, 0.5)));
  return [drawn, elapsed, n];
}"""

JS_CANVAS_FRAMES = """() => Array.from(document.querySelectorAll('.matview-relit-canvas'))
  .map((c) => Number(c.parentElement.dataset.frames || 0))"""

JS_KERNEL_EXEC = """(code) => window.jupyterapp.shell.currentWidget.sessionContext.session.kernel
  .requestExecute({code, silent: true}).done.then(() => null)"""


def descendants_cpu_by_process() -> dict[str, float]:
    """User + system CPU seconds of every process below this one (the JupyterLab server, its
    kernel, Playwright's driver and chromium), keyed by "pid command", from /proc."""
    children: dict[int, list[int]] = {}
    stats: dict[int, tuple[str, list[str]]] = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                text = open(f"/proc/{entry}/stat").read()
                command = open(f"/proc/{entry}/cmdline").read().replace("\0", " ")[:80]
            except OSError:
                continue
            fields = text[text.rindex(")") + 2:].split()
            stats[int(entry)] = (command, fields)
            children.setdefault(int(fields[1]), []).append(int(entry))
    seconds, stack = {}, list(children.get(os.getpid(), []))
    while stack:
        pid = stack.pop()
        if pid in stats:
            command, fields = stats[pid]
            seconds[f"{pid} {command}"] = (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
        stack.extend(children.get(pid, []))
    return seconds


def descendants_cpu_seconds() -> float:
    """Total CPU seconds below this process: a figure other users' load does not change, unlike wall-clock rates."""
    return sum(descendants_cpu_by_process().values())


def debug_cpu(before: dict, after: dict) -> None:
    """With MATVIEW_BENCH_DEBUG set: the CPU seconds each process spent between two
    `descendants_cpu_by_process()` readings, on stderr."""
    if os.environ.get("MATVIEW_BENCH_DEBUG"):
        for key in after:
            print(round(after[key] - before.get(key, 0.0), 2), key, file=sys.stderr)


def measure(*, preset: str = "tiny", seeds: int = 10, resolution: int | None = 64, steps: int = 8,
            drag_seconds: float = 3.0, pointer_rate: float = 60.0, photo: Path | None = None,
            model: str | None = None, views: bool = False, browser_relight: bool = True) -> dict:
    """Run the explorer in chromium and return the measured figures (see the module docstring).
    `model`: a model name or path instead of a fresh `preset` network ("default": capture's
    default, the embedded model); `views`: also the compare view's wipe and the live 3D view's
    frame rates while dragging on them."""
    import torch

    if str(REPO / "tests") not in sys.path:
        sys.path.insert(0, str(REPO / "tests"))  # the JupyterLab + chromium helpers shared with tests/e2e/test_browser.py
    import lab_harness as lab_tools
    from matview.diffusion import models

    photo = photo or (REPO / ".." / "shared" / "data" / "photos" / "henzler-0231.jpg").resolve()
    with tempfile.TemporaryDirectory() as folder:
        root = Path(folder)
        torch.manual_seed(0)
        if model is None:
            model = models.save(models.build(preset, "colocated"), root / f"{preset}-colocated")
        workdir, jupyter_root = root / "work", root / "jupyter"
        workdir.mkdir()
        jupyter_root.mkdir()
        env = {"MATVIEW_NUM_SEEDS": str(seeds), "MATVIEW_STEPS": str(steps)}
        if str(model) != "default":
            env["MATVIEW_MODEL"] = str(model)
        if resolution:
            env["MATVIEW_RESOLUTION"] = str(resolution)
        env["MATVIEW_BROWSER_RELIGHT"] = "1" if browser_relight else "0"
        with lab_tools.jupyterlab(workdir, jupyter_root, photo=photo, env=env) as lab, \
                lab_tools.chromium_page(viewport=(1600, 1400)) as page:
            lab_tools.open_and_run_all(page, lab)
            page.wait_for_selector(".matview-status:has-text('ready')", timeout=120_000)  # imports done
            page.evaluate(JS_WATCH)
            page.click(".matview-sample")
            deadline = time.monotonic() + 600
            while not any(word in lab_tools.status_text(page) for word in ("done", "error")):
                if time.monotonic() > deadline:
                    raise RuntimeError("sampling did not finish within 600 s")
                time.sleep(0.1)
            if "error" in lab_tools.status_text(page):
                raise RuntimeError(f"sampling failed: {lab_tools.log_text(page)}")
            lab_tools.wait_for_cards(page, seeds)
            first = page.evaluate("() => window.__matview.firstPreview - window.__matview.click")
            log = lab_tools.log_text(page)
            kernel_first = float(log.split("first live estimate after ")[1].split()[0])
            if browser_relight:
                return {"preset": preset if str(model).startswith(folder) else str(model), "seeds": seeds,
                        "resolution": resolution, "steps": steps, "browser_relight": True,
                        "first_preview_s": round(first / 1000.0, 3), "kernel_first_preview_s": kernel_first,
                        "first_row_drawn_s": round(page.evaluate("() => window.__matview.firstRow - window.__matview.click") / 1000.0, 3),
                        **measure_relit_canvases(page, lab_tools, drag_seconds, pointer_rate),
                        **(measure_views(page, drag_seconds, pointer_rate) if views else {})}
            strips = page.locator(".matview-card-image").count()
            counter = workdir / "frames-pushed.json"
            kernel_code = (f"import json; open({str(counter)!r}, 'w').write(json.dumps([app.frames_sent, "
                           "app.frames_acked, app.frame_stats['waited_s'], app.frame_stats['drawn_s']]))")

            def kernel_frames() -> list:
                page.evaluate(JS_KERNEL_EXEC, kernel_code)
                return json.loads(counter.read_text())

            by_before = descendants_cpu_by_process()
            pushed_before = kernel_frames()
            loads, elapsed_ms, moves = page.evaluate(JS_DRAG, {"seconds": drag_seconds, "rate": pointer_rate})
            pushed_after = kernel_frames()
            by_after = descendants_cpu_by_process()
            cpu = sum(by_after.values()) - sum(by_before.get(key, 0.0) for key in by_after)
            debug_cpu(by_before, by_after)
            pushed, _, waited, drawn = (after - before for after, before in zip(pushed_after, pushed_before))
            figures = {
                "preset": preset if str(model).startswith(folder) else str(model), "seeds": seeds,
                "resolution": resolution, "steps": steps,
                "first_preview_s": round(first / 1000.0, 3),
                "kernel_first_preview_s": kernel_first,
                "drag_fps": round(loads / strips / (elapsed_ms / 1000.0), 1),
                "pointer_events_per_s": round(moves / (elapsed_ms / 1000.0), 1),
                "card_image_loads": loads,
                "frames_pushed_per_s": round(pushed / (elapsed_ms / 1000.0), 1),
                "kernel_ms_per_frame": round(1000 * drawn / max(pushed, 1), 1),
                "cpu_ms_per_frame": round(1000 * cpu / max(loads / strips, 1), 1),
                "cpu_cores_busy": round(cpu / (elapsed_ms / 1000.0), 2),
                "load_average_1min": os.getloadavg()[0],
                "kernel_ms_waiting_per_frame": round(1000 * waited / max(pushed, 1), 1),
            }
            # The same frames without pointer traffic: the light orbits on its own.
            page.click(".matview-orbit")
            time.sleep(0.5)
            cpu_before = descendants_cpu_seconds()
            page.evaluate("() => { const m = window.__matview; m.loads = 0; m.counting = true; m.t0 = performance.now(); }")
            time.sleep(drag_seconds)
            loads, elapsed_ms = page.evaluate(
                "() => { const m = window.__matview; m.counting = false; return [m.loads, performance.now() - m.t0]; }")
            cpu = descendants_cpu_seconds() - cpu_before
            page.click(".matview-orbit")
            figures["orbit_fps"] = round(loads / strips / (elapsed_ms / 1000.0), 1)
            figures["orbit_cpu_ms_per_frame"] = round(1000 * cpu / max(loads / strips, 1), 1)
            if views:
                figures.update(measure_views(page, drag_seconds, pointer_rate))
    return figures


def measure_relit_canvases(page, lab_tools, seconds: float, rate: float) -> dict:
    """Frames drawn by the browser-relit rows (`matview.app.browser_relight`) while the light is
    dragged across the first card, and while it orbits (the kernel moving it): the slowest row's
    frames per second, and the CPU time of every process per frame of a row."""
    page.wait_for_function("() => { const c = document.querySelectorAll('.matview-relit-canvas');"
                           " return c.length > 0 && Array.from(c).every((x) => Number(x.parentElement.dataset.frames || 0) > 0); }",
                           timeout=60_000)
    page.locator(".matview-relit-canvas").first.scroll_into_view_if_needed()
    time.sleep(0.5)
    by_before = descendants_cpu_by_process()
    drawn, elapsed_ms, moves = page.evaluate(JS_DRAG_CANVAS, {"seconds": seconds, "rate": rate})
    by_after = descendants_cpu_by_process()
    cpu = sum(by_after.values()) - sum(by_before.get(key, 0.0) for key in by_after)
    debug_cpu(by_before, by_after)
    figures = {"rows": len(drawn), "drag_fps": round(min(drawn) / (elapsed_ms / 1000.0), 1),
               "drag_fps_per_row": [round(d / (elapsed_ms / 1000.0), 1) for d in drawn],
               "pointer_events_per_s": round(moves / (elapsed_ms / 1000.0), 1),
               "cpu_ms_per_frame": round(1000 * cpu / max(min(drawn), 1), 1),
               "cpu_cores_busy": round(cpu / (elapsed_ms / 1000.0), 2), "load_average_1min": os.getloadavg()[0]}
    page.click(".matview-orbit")
    time.sleep(0.5)
    cpu_before, before, start = descendants_cpu_seconds(), page.evaluate(JS_CANVAS_FRAMES), time.perf_counter()
    time.sleep(seconds)
    after, elapsed, cpu = page.evaluate(JS_CANVAS_FRAMES), time.perf_counter() - start, descendants_cpu_seconds() - cpu_before
    page.click(".matview-orbit")
    orbit = min(a - b for a, b in zip(after, before))
    figures.update(orbit_fps=round(orbit / elapsed, 1), orbit_cpu_ms_per_frame=round(1000 * cpu / max(orbit, 1), 1))
    return figures


JS_DRAG_WIPE = """async ({seconds, rate}) => {
  const view = document.querySelector('.matview-wipe-view');
  const box = view.querySelector('.matview-wipe-box');
  const frames = () => Number(view.dataset.frames || 0);
  const at = (u, v) => { const r = box.getBoundingClientRect();
    return {bubbles: true, cancelable: true, button: 0, buttons: 1, clientX: r.left + u * r.width, clientY: r.top + v * r.height}; };
  box.dispatchEvent(new MouseEvent('mousedown', at(0.5, 0.5)));
  const before = frames();
  const t0 = performance.now(); let n = 0;
  while (performance.now() - t0 < seconds * 1000) {
    const phase = (n % 60) / 60;
    box.dispatchEvent(new MouseEvent('mousemove', at(0.05 + 0.9 * Math.abs(1 - 2 * phase), 0.3 + 0.4 * phase)));
    n += 1;
    await new Promise((resolve) => setTimeout(resolve, Math.max(0, t0 + n * 1000 / rate - performance.now())));
  }
  const elapsed = performance.now() - t0;
  const drawn = frames() - before;
  box.dispatchEvent(new MouseEvent('mouseup', at(0.5, 0.5)));
  window.dispatchEvent(new MouseEvent('mouseup', at(0.5, 0.5)));
  return [drawn, elapsed, n];
}"""


def measure_views(page, seconds: float, rate: float) -> dict:
    """Frames per second of the compare view (the wipe dragged across the large image: frames
    the page draws, matview.app.wipe) and of the live 3D view (camera turned by a drag: image
    loads in the browser)."""
    page.locator(".matview-card .matview-open").first.click()
    page.wait_for_selector(".matview-compare img.matview-compare-image", state="visible", timeout=60_000)
    page.locator(".matview-compare-mode button", has_text="wipe").click()
    page.wait_for_function("""() => Array.from(document.querySelectorAll('.matview-wipe-box img'))
                              .filter(i => i.complete && i.naturalWidth > 0).length === 2""", timeout=60_000)
    time.sleep(0.5)
    debug = os.environ.get("MATVIEW_BENCH_DEBUG")
    if debug:  # the page's own accounting (Chrome DevTools Performance metrics) during the drag
        cdp = page.context.new_cdp_session(page)
        cdp.send("Performance.enable")
        metrics = lambda: {m["name"]: m["value"] for m in cdp.send("Performance.getMetrics")["metrics"]}
        metrics_before, by_before = metrics(), descendants_cpu_by_process()
    trace = os.environ.get("MATVIEW_BENCH_TRACE")
    if trace:  # a Chrome trace of the wipe drag (open it in chrome://tracing or Perfetto)
        page.context.browser.start_tracing(page=page, path=trace, categories=["devtools.timeline", "disabled-by-default-devtools.timeline", "cc", "viz", "blink"])
    drawn, elapsed_ms, moves = page.evaluate(JS_DRAG_WIPE, {"seconds": seconds, "rate": rate})
    if trace:
        page.context.browser.stop_tracing()
    if debug:
        metrics_after, by_after = metrics(), descendants_cpu_by_process()
        for name in ("TaskDuration", "ScriptDuration", "LayoutDuration", "RecalcStyleDuration", "LayoutCount",
                     "RecalcStyleCount", "Nodes"):
            print("page", name, round(metrics_after[name] - metrics_before[name], 3), file=sys.stderr)
        debug_cpu(by_before, by_after)
    figures = {"compare_wipe_fps": round(drawn / (elapsed_ms / 1000.0), 1),
               "compare_pointer_events_per_s": round(moves / (elapsed_ms / 1000.0), 1)}
    page.locator(".matview-compare-close").click()
    page.locator(".matview-preview3d-button").click()
    page.wait_for_selector(".matview-preview3d", state="visible", timeout=60_000)
    time.sleep(0.5)
    loads, elapsed_ms = page.evaluate(JS_DRAG_ON, {"selector": ".matview-preview3d", "seconds": seconds, "rate": rate})
    figures["live3d_fps"] = round(loads / (elapsed_ms / 1000.0), 1)
    return figures


def run_all(quick: bool = False) -> list[dict]:
    """`matview bench`'s app figures at the defaults (quick: 2 tiny replicates of 32², 2 steps, a
    1 s drag; for tests)."""
    if quick:
        return [measure(preset="tiny", seeds=2, resolution=32, steps=2, drag_seconds=1.0)]
    return [measure()]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--preset", default="tiny", help="network preset of the stand-in model (tiny, small)")
    parser.add_argument("--seeds", type=int, default=10, help="replicates, i.e. cards in the grid (default 10)")
    parser.add_argument("--resolution", type=int, default=64, help="replicate size in pixels (default 64; 0: the model's own)")
    parser.add_argument("--model", help="a model name or path instead of a fresh --preset network; 'default': the embedded one")
    parser.add_argument("--views", action="store_true", help="also the compare view's and the live 3D view's fps")
    parser.add_argument("--steps", type=int, default=8, help="sampler steps (default 8)")
    parser.add_argument("--drag-seconds", type=float, default=3.0, help="how long to drag the light (default 3)")
    parser.add_argument("--pointer-rate", type=float, default=60.0, help="mousemove events per second (default 60)")
    parser.add_argument("--photo", type=Path, help="input photo (default: a shared test photo)")
    parser.add_argument("--browser-relight", action=argparse.BooleanOptionalAction, default=True,
                        help="the browser relights the cards (WebGL2, the explorer's default): frames drawn per row; "
                             "--no-browser-relight: the kernel draws them, image loads counted")
    args = parser.parse_args(argv)
    print(json.dumps(measure(preset=args.preset, seeds=args.seeds, resolution=args.resolution, steps=args.steps,
                             drag_seconds=args.drag_seconds, pointer_rate=args.pointer_rate, photo=args.photo,
                             model=args.model, views=args.views, browser_relight=args.browser_relight), indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
