"""The explorer's ipywidgets view: builds widgets and binds them to an `ExplorerState`.

`Explorer` is a column of panels, each a class bound to the state in its own module: the
settings (`matview.app.controls.SettingsPanel`), the run bar, light, display options and
uncertainty (`matview.app.panels`), the pick bar, statistics, log and help (`matview.app.info`),
the card grid (`matview.app.card_grid.CardGrid`: a view per card, in rows), the card images
(`matview.app.card_frames.CardFrames`: one frame thread owning the moderngl renderer, paced to
the browser), the compare view (`matview.app.compare`) and the live 3D view
(`matview.app.preview_view`). `Explorer` itself joins them and handles the keys, a pick and a
drag on the cards. Every widget carries a `matview-*` CSS class (matview-sample, matview-cancel,
matview-card, matview-card-image, matview-pick, ...).
"""

from __future__ import annotations

import warnings
from typing import Any, Callable

import ipywidgets as widgets
import numpy as np

from matview.app.card_frames import ACK_EVERY, ACK_TIMEOUT_S, FRAMES_IN_FLIGHT, CardFrames  # noqa: F401  (imported from here)
from matview.app.card_frames import _gl_renderer, framed as _framed  # noqa: F401  (as above)
from matview.app.card_grid import CLOSE_DELAY_S, CardGrid  # noqa: F401  (as above)
from matview.app.cards import CSS, without_tooltips
from matview.app.compare import CompareView
from matview.app.controls import SettingsPanel, _model_choices  # noqa: F401  (_model_choices: imported from here)
from matview.app.info import HelpPanel, LogPanel, PickPanel, StatsPanel
from matview.app.keyboard import ROOT_CLASS as KEYBOARD_ROOT_CLASS
from matview.app.keyboard import KeyboardShortcuts
from matview.app.panels import DisplayPanel, LightPanel, RunBar, UncertaintyPanel, guarded
from matview.app.preview_view import Preview3DView
from matview.app.state import ExplorerState

DEFAULT_COLUMNS = 5
#: the keys `Explorer._key` handles (HELP lists them)
SHORTCUT_KEYS = ("ArrowRight", "ArrowDown", "ArrowLeft", "ArrowUp", "p", "P", "Enter", "o", "O", "u", "U",
                 "Escape", "?", "h", "H")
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
    The panels: `controls`, `runbar`, `light`, `display_options`, `uncertainty`, `cards` (the
    card grid, its widget also `grid`), `card_frames` (the cards' images), `pick_bar`,
    `compare`, `preview3d`, `stats_panel`, `log_panel`, `help`.
    """

    def __init__(self, state: ExplorerState | None = None, *, fps: float = 30.0, columns: int = DEFAULT_COLUMNS,
                 renderer_factory: Callable[[int], Any] | None = None, browser_relight: bool = True, **settings):
        if columns < 1:
            raise ValueError(f"columns must be at least 1, got {columns}")
        self.state = state if state is not None else ExplorerState(**settings)
        if state is not None and settings:
            raise ValueError(f"Explorer: pass either state= or settings, not both (got {sorted(settings)})")
        s = self.state
        self.help = HelpPanel()
        self.controls = SettingsPanel(s)
        self.runbar = RunBar(s)
        self.light = LightPanel(s)
        self.uncertainty = UncertaintyPanel(s)
        self.display_options = DisplayPanel(s, browser_relight=browser_relight, on_in_browser=self._in_browser_changed,
                                            extra=[self.uncertainty.toggle])
        self.cards = CardGrid(s, columns=columns, browser_relight=browser_relight, on_pick=self._pick,
                              on_pointer=self._pointer, on_card_changed=self._card_changed,
                              on_rebuilt=self._cards_rebuilt, on_redraw=self._redraw, on_relit_error=self._relit_error)
        self.grid = self.cards.box
        self.card_frames = CardFrames(s, self.cards, self.light, fps=fps, renderer_factory=renderer_factory,
                                      on_error=self._frame_error)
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
                          *self.card_frames.widgets, self.shortcuts])
        self.add_class(KEYBOARD_ROOT_CLASS)
        without_tooltips(self)
        self.card_frames.start()
        self._bind()
        if self.state.cards:  # a run shown again (matview.app.runs) or a state passed in
            self.cards.rebuild()
            if self.state.selection is not None:
                self._selection_changed()
        else:
            self.cards.prebuild()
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
        self.cards.bind()
        s.observe(self._run_changed, names=["running", "status"])
        s.observe(self._selection_changed, names="selection")
        s.observe(self._redraw, names=["light_azimuth", "light_elevation", "light_distance", "orbit", "display",
                                       "camera_distance", "envmap"])
        for panel in (self.runbar, self.controls, self.log_panel, self.display_options, self.pick_bar):
            panel.refresh()

    @property
    def columns(self) -> int:
        return self.cards.columns

    @property
    def browser_relight(self) -> bool:
        """Whether the browser relights the cards (WebGL2) rather than the kernel."""
        return self.cards.browser_relight

    @property
    def frames_sent(self) -> int:
        return self.card_frames.frames_sent

    @property
    def frame_stats(self) -> dict:
        """Seconds the frame thread waited for the browser and spent drawing."""
        return self.card_frames.frame_stats

    @property
    def frames_acked(self) -> int:
        """Frames the browser has confirmed (0 without one)."""
        return self.card_frames.frames_acked

    def shown_tile(self, seed: int) -> np.ndarray:
        """(S, S, 3) uint8: the image the browser was last sent for the card of `seed`."""
        return self.cards.shown_tile(seed)

    def images_ready(self) -> bool:
        """True once every card's image shows its maps (`CardGrid.images_ready`)."""
        return self.cards.images_ready()

    # ---- events ---------------------------------------------------------------------------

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

    def _card_changed(self, change) -> None:
        if change.owner.seed == self.state.compare_seed:
            self.compare.update()  # the large view follows the live estimate too
        self._redraw()

    def _cards_rebuilt(self) -> None:
        self.card_frames.forget_upload()
        self.preview3d.clear()
        self._redraw()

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

    def _redraw(self, change=None) -> None:
        self.card_frames.request()
        self.preview3d.request()

    def _in_browser_changed(self, value: bool) -> None:
        """The 'relight in the browser' box (`DisplayPanel.in_browser`) changed."""
        self.cards.set_browser_relight(value)
        self._redraw()

    def _relit_error(self, message: str) -> None:
        """The browser cannot relight the cards (no WebGL2): the kernel draws them again."""
        if self.cards.browser_relight:
            self.cards.browser_relight = False
            self.display_options.in_browser.value = False
            self.state.log_message(f"relighting in the browser failed ({message}); the kernel draws the cards")
            self.cards.invalidate()
            self._redraw()

    def _frame_error(self, error: BaseException) -> None:
        self.state.log_message(f"drawing the cards failed: {type(error).__name__}: {error}")

    # ---- lifetime -------------------------------------------------------------------------

    def close(self) -> None:
        if not hasattr(self, "card_frames") or getattr(self, "_closed", False):  # half-built or closed already
            return super().close()
        self._closed = True
        self.state.cancel()
        self.card_frames.close()
        for panel in (self.preview3d, self.controls, self.compare, self.runbar, self.light, self.display_options,
                      self.uncertainty):
            panel.close()
        self.shortcuts.close()
        self.cards.close()
        super().close()
