"""The explorer's card images: `CardFrames` draws them on one `FrameLoop` thread that owns the
moderngl renderer. It uploads the replicates when their maps change, relights them under the
shared point light (or an HDR map, or shows a map or the capture re-render) and sends one strip
image per row of cards (`matview.app.card_grid`), at most `fps` times a second and never far
ahead of the browser (see "Flow control" below); with the browser relighting the rows, it sends
their maps and the light instead."""

from __future__ import annotations

import threading
import time
from typing import Any, Callable

import ipywidgets as widgets
import numpy as np

from matview.app import imaging
from matview.app.frames import FrameLoop
from matview.app.replicates import ReplicateCard

ACK_EVERY = 8  # ~4 echoes a second at 30 fps
FRAMES_IN_FLIGHT = 2 * ACK_EVERY  # the browser is never more than ~0.5 s of frames behind
ACK_TIMEOUT_S = 0.5


class CardFrames:
    """The frames of the cards in `grid` (a `CardGrid`). `light` is the `LightPanel` whose
    sliders follow the light once per frame; `renderer_factory(size)` makes the GL renderer
    (default `matview.render.gl.GLRenderer`); `on_error(exception)` receives a frame's failure.
    `widgets` (the hidden echo of the flow control) go into the explorer's children."""

    def __init__(self, state, grid, light, *, fps: float, renderer_factory: Callable[[int], Any] | None,
                 on_error: Callable[[BaseException], None]):
        self.state, self.grid, self.light = state, grid, light
        self.renderer_factory = renderer_factory or _gl_renderer
        self._frame_state: dict = {"uploaded": None, "renderer": None, "size": None, "photo": None}
        self._last_tick = time.perf_counter()
        self.frames_sent = 0
        self.frame_stats = {"waited_s": 0.0, "drawn_s": 0.0}
        self._acks = threading.Condition()
        self.frames_pushed = self.frames_acked = 0
        self._closing = False
        self.frame_out = widgets.IntText(0, layout=widgets.Layout(display="none"))
        self.frame_in = widgets.IntText(0, layout=widgets.Layout(display="none"))
        self.frame_link = widgets.jsdlink((self.frame_out, "value"), (self.frame_in, "value"))
        self.frame_in.observe(self._acked, names="value")
        self.widgets = [self.frame_out, self.frame_in]
        self._on_error = on_error
        self._loop: FrameLoop | None = None
        self._fps = fps

    def start(self) -> None:
        """Start the frame thread (once the explorer is built)."""
        self._loop = FrameLoop(self.draw, fps=self._fps, on_error=self._on_error, cleanup=self.release_renderer)

    def request(self) -> None:
        if self._loop is not None:
            self._loop.request()

    def forget_upload(self) -> None:
        """The renderer's maps are not the cards' (a new run): upload them again."""
        self._frame_state["uploaded"] = None

    def draw(self) -> bool:
        """One frame on the frame thread: wait until the browser has caught up, then upload
        changed maps, render and push the images that changed. True while the light orbits."""
        self._await_browser()
        now = time.perf_counter()
        self.state.advance_orbit(min(now - self._last_tick, 0.1))
        self._last_tick = now
        grid = self.grid
        with grid.lock:
            views = [grid.views[c.seed] for c in self.state.cards if c.seed in grid.views]
            rows = list(grid.rows)
        mode = self.state.display
        in_browser = mode == "relit" and grid.browser_relight
        for row in rows:
            row.use_relit(in_browser)
        if in_browser:
            return self._draw_in_browser(views, rows, now)
        if mode == "relit":
            light_key = (mode, tuple(np.round(self.state.light, 5)), self.state.camera_distance)
        elif mode == "environment":
            light_key = (mode, self.state.envmap, round(self.state.light_azimuth, 3), self.state.camera_distance)
        else:  # the maps ignore the light; the capture render depends on the photos and the camera
            light_key = (mode, tuple(self.state.photos), self.state.variant, self.state.camera_distance)
        keys = {view.card.seed: (light_key, view.card.version, view.card.picked) if view.card.maps is not None
                else "placeholder" for view in views}
        stale = [row for row in rows if tuple(keys.get(seed) for seed in row.seeds) != row.shown_key]
        sliders_behind = self.light.sync(now)
        if not stale:
            return self.state.orbit or sliders_behind
        ready = [view.card for view in views if view.card.maps is not None]
        images: dict[int, np.ndarray] = {}
        if ready and mode in ("relit", "environment"):
            images = dict(zip([card.seed for card in ready], self.relight(ready, environment=mode == "environment")))
        elif ready and mode == "capture":
            images = dict(zip([card.seed for card in ready], self._capture_renders(ready)))
        elif ready:
            images = {card.seed: imaging.map_image(card.maps, mode) for card in ready}
        size = next(iter(images.values())).shape[0] if images else 32
        picked = self.state.selection
        if picked in images:
            images[picked] = framed(images[picked])
        for row in stale:
            tiles = [images[seed] if seed in images else imaging.placeholder(size) for seed in row.seeds]
            row.show(tiles, tuple(keys.get(seed) for seed in row.seeds))
        self.frames_sent += 1
        self.frame_stats["drawn_s"] += time.perf_counter() - now
        self._pushed()
        return self.state.orbit or sliders_behind

    def _draw_in_browser(self, views: list, rows: list, now: float) -> bool:
        """The relit display drawn by the browser: send a row's maps when its cards change and
        the light when it moved (a drag has already moved it in the page)."""
        by_seed = {view.card.seed: view.card for view in views}
        light = [float(value) for value in self.state.light]
        for row in rows:
            cards = [by_seed.get(seed) for seed in row.seeds]
            key = tuple((card.version, card.picked) if card is not None and card.maps is not None else None
                        for card in cards)
            if key != row.relit_key:
                picked = next((i for i, card in enumerate(cards) if card is not None and card.picked), -1)
                row.show_relit([card.maps if card is not None else None for card in cards], picked, key)
            with row.relit.hold_sync():
                row.relit.light = light
                row.relit.camera_distance = float(self.state.camera_distance)
        sliders_behind = self.light.sync(now)
        return self.state.orbit or sliders_behind

    # Flow control: ipywidgets has no back-pressure, and frames sent faster than the browser
    # shows them cancel each other's image loads (fewer frames shown, not more). The FrameLoop's
    # pacing (30 fps) is the main throttle; the echo below is the safety net for a browser that
    # falls behind (a busy machine, a background tab) or is gone. Every
    # ACK_EVERY-th frame the kernel writes its number into `frame_out`; a jsdlink copies it into
    # `frame_in` in the browser, whose change comes back to the kernel once the browser has
    # handled everything sent before it. At most FRAMES_IN_FLIGHT frames go unacknowledged;
    # without a browser (nbclient, a closed tab) a wait ends after ACK_TIMEOUT_S. Not every
    # frame: each echo is a kernel request, and JupyterLab redraws its toolbar's kernel status
    # for every request (busy, then idle), which cost as much browser time as the frame itself.

    def _pushed(self) -> None:
        with self._acks:
            self.frames_pushed += 1
            number = self.frames_pushed
        if number % ACK_EVERY == 0:
            self.frame_out.value = number

    def _acked(self, change) -> None:
        with self._acks:
            self.frames_acked = max(self.frames_acked, int(change.new))
            self._acks.notify_all()

    def _await_browser(self) -> None:
        start = time.perf_counter()
        with self._acks:
            self._acks.wait_for(lambda: self.frames_pushed - self.frames_acked < FRAMES_IN_FLIGHT or self._closing,
                                timeout=ACK_TIMEOUT_S)
        self.frame_stats["waited_s"] += time.perf_counter() - start

    def _capture_renders(self, cards: list[ReplicateCard]) -> np.ndarray:
        """(N, H, W, 3) uint8: the cards' maps re-rendered under the capture lighting, as the
        ranking compares them with the photo (`matview.capture.ranking.capture_lighting_renders`)."""
        import torch

        from matview.capture.ranking import capture_lighting_renders

        stack = torch.from_numpy(np.stack([card.maps for card in cards]).astype(np.float32))
        renders, _ = capture_lighting_renders(stack, self._photos_at(stack.shape[-1]), self.state.parsed_variant,
                                              camera_distance=self.state.camera_distance)
        return imaging.to_display(renders.permute(0, 2, 3, 1).numpy())

    def _photos_at(self, size: int) -> list:
        """The input photos, linear (3, size, size), as capture frames and loads them (cached per
        path, size and framing)."""
        key = (tuple(self.state.photos), size, tuple(self.state.corners), self.state.white_balance, self.state.variant)
        if self._frame_state["photo"] is None or self._frame_state["photo"][0] != key:
            self._frame_state["photo"] = (key, self.state.framed_photos(size))
        return self._frame_state["photo"][1]

    def relight(self, cards: list[ReplicateCard], environment: bool = False) -> np.ndarray:
        """(N, H, W, 3) uint8 renders of the cards' maps under the shared point light (GL), or
        under the HDR map `state.envmap` turned by the light's azimuth."""
        # versions before maps: a step landing in between then uploads again next frame,
        # instead of recording the new version for the old maps (a stale card until the next step)
        versions = tuple((card.seed, card.version) for card in cards)
        stack = np.stack([card.maps for card in cards]).astype(np.float32)
        size = stack.shape[-1]
        frame = self._frame_state
        if frame["renderer"] is None or frame["size"] != size:
            self.release_renderer()
            frame["renderer"], frame["size"] = self.renderer_factory(size), size
        distance = self.state.camera_distance
        if frame["uploaded"] != versions:
            frame["renderer"].upload(stack)
            frame["uploaded"] = versions
        lights = None
        if environment:
            from matview.app.environment import WHITE_LEVEL, environment_lights

            if not self.state.envmap:
                raise ValueError("no HDR map found for the environment display: set $MATVIEW_ENVMAPS to a folder of .exr/.hdr maps")
            lights = environment_lights(self.state.envmap, self.state.light_azimuth, white_level=WHITE_LEVEL)
        return np.asarray(frame["renderer"].render_uploaded(self.state.light, camera_distance=distance, environment=lights))

    def release_renderer(self) -> None:
        renderer = self._frame_state.get("renderer")
        self._frame_state.update(renderer=None, uploaded=None)
        if renderer is not None:
            renderer.close()

    def close(self) -> None:
        """Stop the frame thread (a wait for the browser ends at once) and close the echo."""
        with self._acks:
            self._closing = True
            self._acks.notify_all()
        if self._loop is not None:
            self._loop.close()
        for widget in (self.frame_link, self.frame_out, self.frame_in):
            widget.close()


def framed(tile: np.ndarray, width: int | None = None) -> np.ndarray:
    """The picked card's tile with a green frame, so the pick shows on the image itself."""
    width = width or max(1, tile.shape[0] // 32)
    framed = np.array(tile, copy=True)
    framed[:width], framed[-width:], framed[:, :width], framed[:, -width:] = (imaging.PICKED_FRAME,) * 4
    return framed


def _gl_renderer(size: int):
    from matview.render.gl import GLRenderer

    return GLRenderer(size)
