"""The explorer's ipywidgets view: builds widgets and binds them to an `ExplorerState`.

`Explorer` is a column of panels, each a class bound to the state in its own module: the
settings (`matview.app.controls.SettingsPanel`), the run bar, light, display options and
uncertainty (`matview.app.panels`), the pick bar, statistics, log and help (`matview.app.info`),
the compare view (`matview.app.compare`) and the live 3D view (`matview.app.preview_view`).
`Explorer` itself owns the cards: their views and rows (`matview.app.cards`), the keys, and the
frames. All card images come from one `FrameLoop` thread that owns the moderngl renderer: it
uploads the replicates when their maps change, relights them under the shared point light and
sends one strip image per row of cards, at most `fps` times a second and never far ahead of the
browser (see "Flow control" below). Every widget carries a `matview-*` CSS class
(matview-sample, matview-cancel, matview-card, matview-card-image, matview-pick, ...).
"""

from __future__ import annotations

import threading
import time
import warnings
from typing import Any, Callable

import ipywidgets as widgets
import numpy as np

from matview.app import imaging
from matview.app.cards import CSS, CardRow, CardView, styled, without_tooltips
from matview.app.compare import CompareView
from matview.app.controls import SettingsPanel, _model_choices  # noqa: F401  (_model_choices: imported from here)
from matview.app.frames import FrameLoop
from matview.app.info import HelpPanel, LogPanel, PickPanel, StatsPanel
from matview.app.keyboard import ROOT_CLASS as KEYBOARD_ROOT_CLASS
from matview.app.keyboard import KeyboardShortcuts
from matview.app.panels import DisplayPanel, LightPanel, RunBar, UncertaintyPanel, guarded
from matview.app.preview_view import Preview3DView
from matview.app.state import ExplorerState, ReplicateCard

ACK_EVERY = 8  # ~4 echoes a second at 30 fps
FRAMES_IN_FLIGHT = 2 * ACK_EVERY  # the browser is never more than ~0.5 s of frames behind
ACK_TIMEOUT_S = 0.5
DEFAULT_COLUMNS = 5
#: the keys `Explorer._key` handles (HELP lists them)
SHORTCUT_KEYS = ("ArrowRight", "ArrowDown", "ArrowLeft", "ArrowUp", "p", "P", "Enter", "o", "O", "u", "U",
                 "Escape", "?", "h", "H")
CLOSE_DELAY_S = 5.0  # replaced widgets close later: the browser may still send them events
#: the widgets the explorer had as attributes before it was made of panels (issue 28), by panel:
#: `explorer.NAME` still reaches them (with a DeprecationWarning), as `explorer.PANEL.ATTRIBUTE`
MOVED_WIDGETS = {
    "photo_path": ("controls", "photo_path"),
    "photo_path2": ("controls", "photo_path2"),
    "upload": ("controls", "upload"),
    "variant": ("controls", "variant"),
    "camera_distance": ("controls", "camera_distance"),
    "fov": ("controls", "fov"),
    "num_seeds": ("controls", "num_seeds"),
    "first_seed": ("controls", "first_seed"),
    "steps": ("controls", "steps"),
    "photo_guidance": ("controls", "photo_guidance"),
    "photo_guidance_cost": ("controls", "photo_guidance_cost"),
    "ranking": ("controls", "ranking"),
    "ranker_file": ("controls", "ranker_file"),
    "tileable": ("controls", "tileable"),
    "model": ("controls", "model"),
    "resolution": ("controls", "resolution"),
    "export_format": ("controls", "export_format"),
    "message": ("controls", "message"),
    "corners_toggle": ("controls", "corners_toggle"),
    "corners_clear": ("controls", "corners_clear"),
    "white_balance": ("controls", "white_balance"),
    "corners_status": ("controls", "corners_status"),
    "frame_image": ("controls", "frame_image"),
    "frame_box": ("controls", "frame_box"),
    "sample_button": ("runbar", "sample_button"),
    "cancel_button": ("runbar", "cancel_button"),
    "status": ("runbar", "status"),
    "overall": ("runbar", "overall"),
    "time_left": ("runbar", "time_left"),
    "azimuth": ("light", "azimuth"),
    "elevation": ("light", "elevation"),
    "light_distance": ("light", "light_distance"),
    "orbit": ("light", "orbit"),
    "display": ("display_options", "display"),
    "show_input": ("display_options", "show_input"),
    "sort": ("display_options", "sort"),
    "envmap": ("display_options", "envmap"),
    "envmaps": ("display_options", "envmaps"),
    "in_browser": ("display_options", "in_browser"),
    "input_image": ("display_options", "input_image"),
    "input_box": ("display_options", "input_box"),
    "display_box": ("display_options", "box"),
    "uncertainty_toggle": ("uncertainty", "toggle"),
    "uncertainty_images": ("uncertainty", "images"),
    "uncertainty_legends": ("uncertainty", "legends"),
    "uncertainty_box": ("uncertainty", "box"),
    "download": ("pick_bar", "download"),
    "pick_summary": ("pick_bar", "summary"),
    "pick_info": ("pick_bar", "box"),
    "preview_image": ("preview3d", "image"),
    "preview_status": ("preview3d", "status"),
    "preview_button": ("preview3d", "button"),
    "preview_tiles": ("preview3d", "tiles"),
    "preview_box": ("preview3d", "box"),
    "preview_frames": ("preview3d", "frames_sent"),
    "stats": ("stats_panel", "stats"),
    "stats_refresh": ("stats_panel", "refresh_button"),
    "stats_box": ("stats_panel", "box"),
    "log_area": ("log_panel", "area"),
    "log_box": ("log_panel", "box"),
    "help_button": ("help", "button"),
    "help_panel": ("help", "panel"),
    "help_box": ("help", "box"),
    "light_box": ("light", "box"),
}


class Explorer(widgets.VBox):
    """The matview explorer: sample replicates from a photo, relight them live, pick one.

    `Explorer(photo="flash.png", model=..., num_seeds=4)` makes its own `ExplorerState` from the
    keyword settings; pass `state=` to bind to an existing one. `renderer_factory(size)` makes
    the GL renderer (default `matview.render.gl.GLRenderer`); `fps` caps the frames sent per second;
    `columns` cards go in a row. `browser_relight`: the browser draws the relit display itself
    (WebGL2, `matview.app.browser_relight`), so a drag redraws without a frame from the kernel.
    The panels: `controls`, `runbar`, `light`, `display_options`, `uncertainty`, `pick_bar`,
    `compare`, `preview3d`, `stats_panel`, `log_panel`, `help`; the cards are in `grid`.
    """

    def __init__(self, state: ExplorerState | None = None, *, fps: float = 30.0, columns: int = DEFAULT_COLUMNS,
                 renderer_factory: Callable[[int], Any] | None = None, browser_relight: bool = True, **settings):
        if columns < 1:
            raise ValueError(f"columns must be at least 1, got {columns}")
        self.columns = int(columns)
        self.browser_relight = bool(browser_relight)
        self.state = state if state is not None else ExplorerState(**settings)
        if state is not None and settings:
            raise ValueError(f"Explorer: pass either state= or settings, not both (got {sorted(settings)})")
        self._renderer_factory = renderer_factory or _gl_renderer
        self._card_views: dict[int, CardView] = {}
        self._rows: list[CardRow] = []
        self._views_lock = threading.RLock()
        self._frame_state: dict = {"uploaded": None, "renderer": None, "size": None, "photo": None}
        self._last_tick = time.perf_counter()
        self.frames_sent = 0
        self.frame_stats = {"waited_s": 0.0, "drawn_s": 0.0}
        self._acks = threading.Condition()
        self._frames_pushed = self._frames_acked = 0
        self._closing = False
        self._frame_out = widgets.IntText(0, layout=widgets.Layout(display="none"))
        self._frame_in = widgets.IntText(0, layout=widgets.Layout(display="none"))
        self._frame_link = widgets.jsdlink((self._frame_out, "value"), (self._frame_in, "value"))
        self._frame_in.observe(self._frame_acked, names="value")
        s = self.state
        self.help = HelpPanel()
        self.controls = SettingsPanel(s)
        self.runbar = RunBar(s)
        self.light = LightPanel(s)
        self.uncertainty = UncertaintyPanel(s)
        self.display_options = DisplayPanel(s, browser_relight=self.browser_relight, on_in_browser=self._in_browser_changed,
                                            extra=[self.uncertainty.toggle])
        self.grid = styled(widgets.VBox(), "matview-grid", "matview-rows")
        self.pick_bar = PickPanel(s, on_change=self._redraw)
        self.preview3d = Preview3DView(s, fps=fps, on_error=self._frame_error)
        self.stats_panel = StatsPanel(s)
        self.log_panel = LogPanel(s)
        self.compare = CompareView(s)
        self.shortcuts = KeyboardShortcuts(SHORTCUT_KEYS, self._key)
        # What opens on demand (the pick bar, the compare view, the uncertainty) goes below the
        # cards, so the cards stay where the eye is when it opens.
        super().__init__([widgets.HTML(CSS), self.help.box, self.controls.box, self.light.box, self.display_options.box,
                          self.display_options.input_box, self.runbar.box, self.grid, self.pick_bar.box, self.compare.box,
                          self.uncertainty.box, self.preview3d.box, self.stats_panel.box, self.log_panel.box,
                          self._frame_out, self._frame_in, self.shortcuts])
        self.add_class(KEYBOARD_ROOT_CLASS)
        without_tooltips(self)
        self._frames = FrameLoop(self._draw, fps=fps, on_error=self._frame_error, cleanup=self._release_renderer)
        self._bind()
        if self.state.cards:  # a run shown again (matview.app.runs) or a state passed in
            self._rebuild_cards()
            if self.state.selection is not None:
                self._selection_changed()
        else:
            self._prebuild_cards()
        self.stats_panel.refresh()

    def __getattr__(self, name: str):
        """The widgets of MOVED_WIDGETS under their earlier names (called only for names that
        are not attributes)."""
        if name not in MOVED_WIDGETS:
            raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")
        panel, attribute = MOVED_WIDGETS[name]
        warnings.warn(f"Explorer.{name} is Explorer.{panel}.{attribute} since the explorer is made of panels; "
                      "the old name goes in matview 0.3.0", DeprecationWarning, stacklevel=2)
        return getattr(getattr(self, panel), attribute)

    def _bind(self) -> None:
        s = self.state
        s.observe(self._focus_changed, names="focus")
        s.observe(self._rebuild_cards, names="cards")
        s.observe(self._layout_rows, names="sort_order")
        s.observe(self._run_changed, names=["running", "status"])
        s.observe(self._selection_changed, names="selection")
        s.observe(self._redraw, names=["light_azimuth", "light_elevation", "light_distance", "orbit", "display",
                                       "camera_distance", "envmap"])
        for panel in (self.runbar, self.controls, self.log_panel, self.display_options, self.pick_bar):
            panel.refresh()

    # ---- state -> widgets ----------------------------------------------------------------

    def _prebuild_cards(self) -> None:
        """Build the first run's card widgets (and browser-relit rows) before its Sample, hidden:
        the page creates them now, not while the first estimates arrive (measured: the first row
        drew 0.59-0.76 s after the click, the kernel's first estimate was ready at 0.31-0.67 s).
        The run binds its cards to these views by seed (`_rebuild_cards`)."""
        state = self.state
        seeds = range(state.first_seed, state.first_seed + state.num_seeds)
        with self._views_lock:
            self._card_views = {seed: self._new_card_view(ReplicateCard(seed=seed, steps=state.steps)) for seed in seeds}
            self.grid.layout.display = "none"
            self._layout_rows()

    def _new_card_view(self, card: ReplicateCard) -> CardView:
        card.observe(self._card_changed, names=["version", "rank"])
        return CardView(card, self._pick, self._error_label, self._open_compare)

    def _rebuild_cards(self, change=None) -> None:
        if self.state.cards:
            self.grid.layout.display = ""
        with self._views_lock:
            old = dict(self._card_views)
            for view in old.values():
                view.card.unobserve(self._card_changed, names=["version", "rank"])
            seeds = {card.seed for card in self.state.cards}
            spare = [view for seed, view in old.items() if seed not in seeds]
            views = {}
            for card in self.state.cards:  # the widgets of the last run show the new one (same seed first)
                view = old.pop(card.seed, None) or (spare.pop(0) if spare else None)
                if view is None:
                    view = self._new_card_view(card)
                else:
                    view.bind(card)
                    card.observe(self._card_changed, names=["version", "rank"])
                views[card.seed] = view
            self._card_views = views
            self._frame_state["uploaded"] = None
            for row in self._rows:
                row.shown_key = None
            self._layout_rows()
            self._close_later(spare)
        self._focus_changed()
        self.preview3d.clear()
        self._redraw()

    def _layout_rows(self, change=None) -> None:
        """Rows of `columns` cards in the state's sort order (rebuilt when the order or the card
        views change; a view rebound to another run's card stays in its row)."""
        with self._views_lock:
            cards = self.state.ordered_cards() or [view.card for view in self._card_views.values()]  # or prebuilt
            ordered = [self._card_views[c.seed] for c in cards if c.seed in self._card_views]
            chunks = [ordered[i:i + self.columns] for i in range(0, len(ordered), self.columns)]
            if [row.cards for row in self._rows] == chunks:
                return
            old = self._rows
            self._rows = [CardRow(chunk, self._pointer, self._open_compare, self._set_focus,
                                  browser_relight=self.browser_relight, on_error=self._relit_error)
                          for chunk in chunks]
            self.grid.children = [row.box for row in self._rows]
            self._close_later(old)
        self._redraw()

    def _set_focus(self, seed: int) -> None:
        self.state.focus = seed

    def _open_compare(self, seed: int) -> None:
        self.state.focus = seed
        self.state.compare_seed = seed

    def _focus_changed(self, change=None) -> None:
        with self._views_lock:
            for seed, view in self._card_views.items():
                view.set_focused(seed == self.state.focus)

    def _key(self, event: dict) -> None:
        """Keyboard shortcuts (HELP): arrows step through the cards, P picks, Enter compares,
        U shows the uncertainty, Esc closes the large view or cancels, ? the help."""
        s, key = self.state, event.get("key", "")
        if key in ("ArrowRight", "ArrowDown"):
            s.move_focus(1)
        elif key in ("ArrowLeft", "ArrowUp"):
            s.move_focus(-1)
        elif key in ("p", "P") and s.focus is not None:
            self._pick(s.focus)
        elif key in ("Enter", "o", "O") and s.focus is not None:
            s.compare_seed = s.focus
        elif key in ("u", "U"):
            s.show_uncertainty = not s.show_uncertainty
        elif key == "Escape":
            if s.compare_seed is not None:
                s.compare_seed = None
            else:
                s.cancel()
        elif key in ("?", "h", "H"):
            self.help.button.value = not self.help.button.value

    def _close_later(self, items) -> None:
        """Close replaced rows or card views after CLOSE_DELAY_S: closing at once made JupyterLab
        log "No such comm" for the events and updates still on their way."""
        items = list(items)
        if items:
            timer = threading.Timer(CLOSE_DELAY_S, lambda: [item.close() for item in items])
            timer.daemon = True
            timer.start()

    def _error_label(self, card: ReplicateCard) -> tuple[str, float | None]:
        """A card's render-error text (digits that tell the cards apart) and its place between
        the lowest (0) and highest (1) error of the cards."""
        labels = self.state.card_labels()
        errors = [c.render_error for c in self.state.cards if c.render_error is not None]
        if card.render_error is None or len(errors) < 2 or max(errors) == min(errors):
            return labels.get(card.seed, ""), None
        return labels.get(card.seed, ""), (card.render_error - min(errors)) / (max(errors) - min(errors))

    def _card_changed(self, change) -> None:
        if change.owner.seed == self.state.compare_seed:
            self.compare.update()  # the large view follows the live estimate too
        if change.name == "rank":
            self._layout_rows()
            with self._views_lock:
                views = list(self._card_views.values())
            for view in views:  # the digits and bars depend on every card's error
                view._update()
        self._redraw()

    def _pick(self, seed: int) -> None:
        if self.state.selection == seed:
            guarded(self.state, "un-pick", self.state.unpick)
        else:
            guarded(self.state, f"pick of seed {seed}", self.state.pick, seed)

    def _pointer(self, event: dict, index: int, u: float, v: float) -> None:
        """ipyevents handler of the card strips: a drag (or click) on card `index` of a row at
        (u, v) of its image moves the light, the wheel changes its distance."""
        kind = event.get("type")
        if kind == "wheel":
            step = 1.1 if event.get("deltaY", 0) > 0 else 1 / 1.1
            self.state.light_distance = float(np.clip(self.state.light_distance * step, 1.05, 10.0))
            return
        if kind == "mousemove" and not (event.get("buttons", 0) & 1):
            return
        self.state.point_light_at(u, v)

    def _run_changed(self, change=None) -> None:
        if not self.state.running and self.state.status == "done":
            self._redraw()

    def _selection_changed(self, change=None) -> None:
        self.preview3d.button.disabled = self.state.selection is None
        self.stats_panel.refresh()
        if self.state.selection is not None:
            self.preview3d.start(self.state.selection)
        elif self.preview3d.seed not in [c.seed for c in self.state.cards]:
            self.preview3d.clear()

    # ---- frames ---------------------------------------------------------------------------

    def _redraw(self, change=None) -> None:
        self._frames.request()
        self.preview3d.request()

    def _draw(self) -> bool:
        """One frame on the frame thread: wait until the browser has caught up, then upload
        changed maps, render and push the images that changed. True while the light orbits."""
        self._await_browser()
        now = time.perf_counter()
        self.state.advance_orbit(min(now - self._last_tick, 0.1))
        self._last_tick = now
        with self._views_lock:
            views = [self._card_views[c.seed] for c in self.state.cards if c.seed in self._card_views]
            rows = list(self._rows)
        mode = self.state.display
        in_browser = mode == "relit" and self.browser_relight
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
            images = dict(zip([card.seed for card in ready], self._relight(ready, environment=mode == "environment")))
        elif ready and mode == "capture":
            images = dict(zip([card.seed for card in ready], self._capture_renders(ready)))
        elif ready:
            images = {card.seed: imaging.map_image(card.maps, mode) for card in ready}
        size = next(iter(images.values())).shape[0] if images else 32
        picked = self.state.selection
        if picked in images:
            images[picked] = _framed(images[picked])
        for row in stale:
            tiles = [images[seed] if seed in images else imaging.placeholder(size) for seed in row.seeds]
            row.show(tiles, tuple(keys.get(seed) for seed in row.seeds))
        self.frames_sent += 1
        self.frame_stats["drawn_s"] += time.perf_counter() - now
        self._frame_pushed()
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
    # ACK_EVERY-th frame the kernel writes its number into `_frame_out`; a jsdlink copies it into
    # `_frame_in` in the browser, whose change comes back to the kernel once the browser has
    # handled everything sent before it. At most FRAMES_IN_FLIGHT frames go unacknowledged;
    # without a browser (nbclient, a closed tab) a wait ends after ACK_TIMEOUT_S. Not every
    # frame: each echo is a kernel request, and JupyterLab redraws its toolbar's kernel status
    # for every request (busy, then idle), which cost as much browser time as the frame itself.

    # Flow control: ipywidgets has no back-pressure, and frames sent faster than the browser
    # shows them cancel each other's image loads (fewer frames shown, not more). The FrameLoop's
    # pacing (30 fps) is the main throttle; the echo below is the safety net for a browser that
    # falls behind (a busy machine, a background tab) or is gone. Every
    # ACK_EVERY-th frame the kernel writes its number into `_frame_out`; a jsdlink copies it into
    # `_frame_in` in the browser, whose change comes back to the kernel once the browser has
    # handled everything sent before it. At most FRAMES_IN_FLIGHT frames go unacknowledged;
    # without a browser (nbclient, a closed tab) a wait ends after ACK_TIMEOUT_S. Not every
    # frame: each echo is a kernel request, and JupyterLab redraws its toolbar's kernel status
    # for every request (busy, then idle), which cost as much browser time as the frame itself.

    def _frame_pushed(self) -> None:
        with self._acks:
            self._frames_pushed += 1
            number = self._frames_pushed
        if number % ACK_EVERY == 0:
            self._frame_out.value = number

    def _frame_acked(self, change) -> None:
        with self._acks:
            self._frames_acked = max(self._frames_acked, int(change.new))
            self._acks.notify_all()

    def _await_browser(self) -> None:
        start = time.perf_counter()
        with self._acks:
            self._acks.wait_for(lambda: self._frames_pushed - self._frames_acked < FRAMES_IN_FLIGHT or self._closing,
                                timeout=ACK_TIMEOUT_S)
        self.frame_stats["waited_s"] += time.perf_counter() - start

    @property
    def frames_acked(self) -> int:
        """Frames the browser has confirmed (0 without one)."""
        return self._frames_acked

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

    def _relight(self, cards: list[ReplicateCard], environment: bool = False) -> np.ndarray:
        """(N, H, W, 3) uint8 renders of the cards' maps under the shared point light (GL), or
        under the HDR map `state.envmap` turned by the light's azimuth."""
        # versions before maps: a step landing in between then uploads again next frame,
        # instead of recording the new version for the old maps (a stale card until the next step)
        versions = tuple((card.seed, card.version) for card in cards)
        stack = np.stack([card.maps for card in cards]).astype(np.float32)
        size = stack.shape[-1]
        frame = self._frame_state
        if frame["renderer"] is None or frame["size"] != size:
            self._release_renderer()
            frame["renderer"], frame["size"] = self._renderer_factory(size), size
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

    def _release_renderer(self) -> None:
        renderer = self._frame_state.get("renderer")
        self._frame_state.update(renderer=None, uploaded=None)
        if renderer is not None:
            renderer.close()

    def _in_browser_changed(self, value: bool) -> None:
        """The 'relight in the browser' box (`DisplayPanel.in_browser`) changed."""
        self.browser_relight = bool(value)
        with self._views_lock:
            if self.browser_relight and any(row.relit is None for row in self._rows):
                old, self._rows = self._rows, []  # rows made without a canvas: make them again
                self._layout_rows()
                self._close_later(old)
            for row in self._rows:
                row.shown_key = None
        self._redraw()

    def _relit_error(self, message: str) -> None:
        """The browser cannot relight the cards (no WebGL2): the kernel draws them again."""
        if self.browser_relight:
            self.browser_relight = False
            self.display_options.in_browser.value = False
            self.state.log_message(f"relighting in the browser failed ({message}); the kernel draws the cards")
            with self._views_lock:
                for row in self._rows:
                    row.shown_key = None
            self._redraw()

    def _frame_error(self, error: BaseException) -> None:
        self.state.log_message(f"drawing the cards failed: {type(error).__name__}: {error}")

    def shown_tile(self, seed: int) -> np.ndarray:
        """(S, S, 3) uint8: the image the browser was last sent for the card of `seed`."""
        with self._views_lock:
            for row in self._rows:
                if seed in row.seeds and row.shown_tiles:
                    return row.shown_tiles[row.seeds.index(seed)]
        raise ValueError(f"no image has been sent for seed {seed} yet")

    def images_ready(self) -> bool:
        """True once every card's image shows its maps (not the placeholder of a card still waiting);
        relit by the browser: once every card's maps went to the page."""
        with self._views_lock:
            if self.browser_relight and self.state.display == "relit":
                return bool(self._rows) and all(row.relit_key is not None and None not in row.relit_key
                                                for row in self._rows)
            return bool(self._rows) and all(row.shown_key is not None and "placeholder" not in row.shown_key
                                            for row in self._rows)

    # ---- lifetime -------------------------------------------------------------------------

    def close(self) -> None:
        if not hasattr(self, "_frames") or getattr(self, "_closed", False):  # half-built or closed already
            return super().close()
        self._closed = True
        self.state.cancel()
        with self._acks:
            self._closing = True
            self._acks.notify_all()
        self._frames.close()
        for panel in (self.preview3d, self.controls, self.compare, self.runbar, self.light, self.display_options,
                      self.uncertainty):
            panel.close()
        for widget in (self._frame_link, self._frame_out, self._frame_in, self.shortcuts):
            widget.close()
        with self._views_lock:
            for row in self._rows:
                row.close()
            for view in self._card_views.values():
                view.close()
            self._card_views, self._rows = {}, []
        super().close()


def _framed(tile: np.ndarray, width: int | None = None) -> np.ndarray:
    """The picked card's tile with a green frame, so the pick shows on the image itself."""
    width = width or max(1, tile.shape[0] // 32)
    framed = np.array(tile, copy=True)
    framed[:width], framed[-width:], framed[:, :width], framed[:, -width:] = (imaging.PICKED_FRAME,) * 4
    return framed


def _gl_renderer(size: int):
    from matview.render.gl import GLRenderer

    return GLRenderer(size)
