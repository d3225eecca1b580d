"""The explorer's ipywidgets view: builds widgets and binds them to an `ExplorerState`.

All card images come from one `FrameLoop` thread that owns the moderngl renderer: it uploads
the replicates when their maps change, relights them under the shared point light and sends
one strip image per row of cards (`matview.app.cards`), at most `fps` times a second and never
far ahead of the browser (see "Flow control" below). Every widget carries a `matview-*` CSS
class (matview-sample, matview-cancel, matview-card, matview-card-image, matview-pick, ...).
"""

from __future__ import annotations

import html
import threading
import time
from pathlib import Path
from typing import Any, Callable

import ipywidgets as widgets
import numpy as np
from ipyevents import Event

from matview.app import imaging
from matview.app.cards import CARD_PIXELS, CSS, CardRow, CardView, styled, without_tooltips
from matview.app.compare import CompareView
from matview.app.download import DownloadLink
from matview.app.frames import FrameLoop
from matview.app.keyboard import ROOT_CLASS as KEYBOARD_ROOT_CLASS
from matview.app.keyboard import KeyboardShortcuts
from matview.app.state import DISPLAY_MODES, VARIANTS, ExplorerState, ReplicateCard
from matview.app.upload import ChunkedUpload
from matview.core.settings import RANKINGS

ACK_EVERY = 8  # ~4 echoes a second at 30 fps
FRAMES_IN_FLIGHT = 2 * ACK_EVERY  # the browser is never more than ~0.5 s of frames behind
ACK_TIMEOUT_S = 0.5
SLIDER_SYNC_S = 0.2
DEFAULT_COLUMNS = 5
PREVIEW_SIZE = (320, 240)
FRAME_PIXELS = 480  # the longer side of the photo shown for clicking the corners
PREVIEW_CAMERA = (-90.0, 40.0, 3.4)  # azimuth, elevation (degrees), distance: oblique from -y
#: the keys `Explorer._key` handles (HELP lists them)
SHORTCUT_KEYS = ("ArrowRight", "ArrowDown", "ArrowLeft", "ArrowUp", "p", "P", "Enter", "o", "O", "u", "U",
                 "Escape", "?", "h", "H")
CLOSE_DELAY_S = 5.0  # replaced widgets close later: the browser may still send them events


class Explorer(widgets.VBox):
    """The matview explorer: sample replicates from a photo, relight them live, pick one.

    `Explorer(photo="flash.png", model=..., num_seeds=4)` makes its own `ExplorerState` from the
    keyword settings; pass `state=` to bind to an existing one. `renderer_factory(size)` makes
    the GL renderer (default `matview.render.gl.GLRenderer`); `fps` caps the frames sent per second;
    `columns` cards go in a row. `browser_relight`: the browser draws the relit display itself
    (WebGL2, `matview.app.browser_relight`), so a drag redraws without a frame from the kernel.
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
        self._links: list = []
        self._frame_state: dict = {"uploaded": None, "renderer": None, "size": None, "photo": None}
        self._last_tick = time.perf_counter()
        self._sliders_synced = 0.0
        self.frames_sent = 0
        self.frame_stats = {"waited_s": 0.0, "drawn_s": 0.0}
        self._acks = threading.Condition()
        self._frames_pushed = self._frames_acked = 0
        self._closing = False
        self._frame_out = widgets.IntText(0, layout=widgets.Layout(display="none"))
        self._frame_in = widgets.IntText(0, layout=widgets.Layout(display="none"))
        self._frame_link = widgets.jsdlink((self._frame_out, "value"), (self._frame_in, "value"))
        self._frame_in.observe(self._frame_acked, names="value")
        self._build()
        self.compare = CompareView(self.state)
        self.shortcuts = KeyboardShortcuts(SHORTCUT_KEYS, self._key)
        # What opens on demand (the pick bar, the compare view, the uncertainty) goes below the
        # cards, so the cards stay where the eye is when it opens.
        super().__init__([widgets.HTML(CSS), self.help_box, self.controls, self.light_box, self.display_box,
                          self.input_box, self.runbar, self.grid, self.pick_info, self.compare.box,
                          self.uncertainty_box, self.preview_box, self.stats_box, self.log_box, self._frame_out,
                          self._frame_in, self.shortcuts])
        self.add_class(KEYBOARD_ROOT_CLASS)
        without_tooltips(self)
        self._frames = FrameLoop(self._draw, fps=fps, on_error=self._frame_error, cleanup=self._release_renderer)
        self._preview = {"seed": None, "renderer": None, "material": None, "camera": list(PREVIEW_CAMERA), "last": None}
        self.preview_frames = 0
        self._frames3d = FrameLoop(self._draw3d, fps=fps, on_error=self._frame_error, cleanup=self._release_preview,
                                   name="matview-frames-3d")
        self._bind()
        if self.state.cards:  # a run shown again (matview.app.runs) or a state passed in
            self._rebuild_cards()
            if self.state.selection is not None:
                self._selection_changed()
        else:
            self._prebuild_cards()
        self._refresh_stats()

    # ---- construction ---------------------------------------------------------------------

    def _build(self) -> None:
        s = self.state
        narrow = widgets.Layout(width="190px")
        wide = widgets.Layout(width="auto", flex="1 1 auto", min_width="200px", max_width="720px")
        self.photo_path = styled(widgets.Text(value=s.photos[0] if s.photos else "", description="photo",
                                               placeholder="path to a photo", layout=wide, continuous_update=False,
                                               tooltip=s.photos[0] if s.photos else "path to a photo"),
                                  "matview-photo")
        self.photo_path2 = styled(widgets.Text(value=s.photos[1] if len(s.photos) > 1 else "", description="no-flash",
                                                placeholder="second photo (flash/no-flash)", layout=wide,
                                                continuous_update=False,
                                                tooltip="the no-flash photo of a flash/no-flash pair"), "matview-photo2")
        from matview.app.inputs import MAX_UPLOAD_BYTES

        self.upload = styled(ChunkedUpload(self._uploaded, self._upload_error, max_bytes=MAX_UPLOAD_BYTES,
                                           tooltip=f"upload one photo (two for flash/no-flash), up to "
                                                   f"{MAX_UPLOAD_BYTES / 2**20:.0f} MiB each"), "matview-upload")
        self.variant = styled(widgets.Dropdown(options=list(VARIANTS), description="variant", layout=narrow,
                                               tooltip="how the photo was lit"), "matview-variant")
        self.camera_distance = styled(widgets.BoundedFloatText(min=1.01, max=100.0, step=0.1, description="camera distance",
                                                                layout=widgets.Layout(width="220px"),
                                                                style={"description_width": "110px"},
                                                                tooltip="camera distance (the material spans [-1, 1])"),
                                      "matview-camera-distance")
        self.fov = styled(widgets.BoundedFloatText(min=1.0, max=89.9, step=1.0, description="fov °", layout=narrow,
                                                   tooltip="the camera's field of view"), "matview-fov")
        self.num_seeds = styled(widgets.BoundedIntText(min=1, max=64, description="seeds", layout=narrow,
                                                       tooltip="replicates to sample, one per seed"), "matview-num-seeds")
        self.first_seed = styled(widgets.IntText(description="first seed", layout=narrow, tooltip="seed of the first replicate"),
                                 "matview-first-seed")
        self.steps = styled(widgets.BoundedIntText(min=1, max=1000, description="steps", layout=narrow,
                                                   tooltip="sampler steps"), "matview-steps")
        self.photo_guidance = styled(widgets.BoundedFloatText(
            min=0.0, max=100.0, step=0.5, description="photo fit", layout=narrow,
            tooltip="photo-consistency guidance: 0 samples as the paper does; 1 pulls every step's "
                    "estimate towards re-rendering the photo (sharper, truer colours, ~3x the time)"),
            "matview-photo-guidance")
        self.photo_guidance_cost = styled(widgets.HTML(), "matview-photo-guidance-cost")
        self.ranking = styled(widgets.Dropdown(options=[(name.replace("_", " "), name) for name in RANKINGS],
                                               description="rank by", layout=widgets.Layout(width="230px"),
                                               tooltip="how the cards are ranked: render error (the paper's), consensus "
                                                       "(the medoid first), learned (a ranker file from matview session "
                                                       "fit-ranker, set as ranker_file=). Hover a card's rank for its features."),
                              "matview-ranking")
        self.ranker_file = styled(widgets.Text(placeholder="ranker.json (for learned)", layout=widgets.Layout(width="230px"),
                                               tooltip="the learned ranker: a file written by matview session fit-ranker"),
                                  "matview-ranker-file")
        self.tileable = styled(widgets.Checkbox(description="tileable", indent=False, layout=widgets.Layout(width="90px"),
                                                tooltip="maps that tile without a seam (see them with 3D preview, tile 3×3)"),
                               "matview-tileable")
        self.model = styled(widgets.Combobox(description="model", placeholder="default", layout=wide,
                                             options=_model_choices(), ensure_option=False,
                                             tooltip="a model name (the embedded ones and those `matview import-weights` "
                                                     "installed are offered) or checkpoint folder; empty: the default model"),
                            "matview-model")
        self.resolution = styled(widgets.BoundedIntText(min=0, max=4096, step=32, description="size px",
                                                         tooltip="replicate size; 0: the model's own", layout=narrow),
                                  "matview-resolution")
        self.export_format = styled(widgets.Dropdown(options=[("glTF 2.0", "gltf"), ("MaterialX", "materialx"), ("Poly Haven", "polyhaven"),
                                                               ("ambientCG", "ambientcg"), ("Unreal", "unreal"),
                                                               ("Unity", "unity"), ("Blender", "blender")],
                                                      description="export", layout=narrow,
                                                      tooltip="what a pick exports besides the map images"),
                                    "matview-export-format")
        self.sample_button = styled(widgets.Button(description="Sample", button_style="primary", icon="play",
                                                    tooltip="sample the replicates (one per seed)"), "matview-sample")
        self.cancel_button = styled(widgets.Button(description="Cancel", button_style="warning", icon="stop",
                                                    disabled=True, tooltip="stop after the current step (Esc)"),
                                    "matview-cancel")
        self.status = styled(widgets.HTML(), "matview-status")
        self.message = styled(widgets.HTML(), "matview-message")
        self.overall = styled(widgets.FloatProgress(min=0.0, max=1.0, layout=widgets.Layout(width="240px")),
                              "matview-overall-progress")
        self.time_left = styled(widgets.HTML(), "matview-time-left")
        self.corners_toggle = styled(widgets.ToggleButton(
            description="Corners", icon="crop", layout=widgets.Layout(width="110px"),
            tooltip="rectify the photo: show it and click the four corners of a square patch of the material"),
            "matview-corners-toggle")
        self.corners_clear = styled(widgets.Button(description="No corners", icon="times",
                                                   layout=widgets.Layout(width="120px"),
                                                   tooltip="forget the corners: the photo is centre-cropped again"),
                                    "matview-corners-clear")
        self.white_balance = styled(widgets.Text(description="white bal.", placeholder="auto or X,Y,W,H of a grey patch",
                                                 continuous_update=False, layout=widgets.Layout(width="330px"),
                                                 tooltip="white balance: auto (grey world) or the X,Y,W,H pixels of a "
                                                         "grey or white patch in the photo; empty: none"),
                                    "matview-white-balance")
        self.corners_status = styled(widgets.HTML(), "matview-corners-status")
        self.frame_image = styled(widgets.Image(format="png", layout=widgets.Layout(width=f"{FRAME_PIXELS}px",
                                                                                  max_width="100%")),
                                  "matview-frame-photo")
        self.frame_box = styled(widgets.VBox([
            widgets.HTML("<b>click the four corners of a square patch of the material</b> (any order; a fifth click "
                         "starts again): the photo is warped to that square before capture"),
            self.frame_image], layout=widgets.Layout(display="none")), "matview-frame")
        self.controls = styled(widgets.VBox([
            widgets.HBox([self.photo_path, self.upload]), self.photo_path2,
            widgets.HBox([self.corners_toggle, self.corners_clear, self.white_balance, self.corners_status]),
            self.frame_box,
            widgets.HBox([self.variant, self.camera_distance, self.fov]),
            widgets.HBox([self.num_seeds, self.first_seed, self.steps, self.photo_guidance, self.photo_guidance_cost]),
            widgets.HBox([self.model, self.resolution, self.export_format]),
            widgets.HBox([self.ranking, self.ranker_file, self.tileable]),
            self.message,
        ]), "matview-controls")
        self.pick_summary = styled(widgets.HTML(), "matview-pick-summary")
        self.download = styled(DownloadLink(), "matview-download-link")
        self.pick_info = styled(widgets.HBox([self.pick_summary, self.download], layout=widgets.Layout(display="none")),
                                "matview-pick-info")
        # Right above the cards, where one watches the run: Sample, Cancel, overall progress, status.
        self.runbar = styled(widgets.HBox([self.sample_button, self.cancel_button, self.overall, self.time_left,
                                           self.status]), "matview-runbar")

        slider = dict(continuous_update=True, readout_format=".1f", layout=widgets.Layout(width="320px"))
        self.azimuth = styled(widgets.FloatSlider(min=0.0, max=360.0, step=1.0, description="azimuth °", **slider),
                               "matview-azimuth")
        self.elevation = styled(widgets.FloatSlider(min=1.0, max=90.0, step=1.0, description="elevation °", **slider),
                                 "matview-elevation")
        self.light_distance = styled(widgets.FloatSlider(min=1.05, max=10.0, step=0.05, description="distance",
                                                          **slider), "matview-light-distance")
        self.orbit = styled(widgets.ToggleButton(description="Orbit", icon="refresh",
                                                  tooltip="animate the light around the material"), "matview-orbit")
        for slider_widget, tip in ((self.azimuth, "light direction around the material (or drag on a card)"),
                                   (self.elevation, "light height above the material plane"),
                                   (self.light_distance, "light distance (or the wheel on a card)")):
            slider_widget.tooltip = tip
        self.light_box = styled(widgets.HBox([self.azimuth, self.elevation, self.light_distance, self.orbit]),
                                 "matview-light")

        self.display = styled(widgets.ToggleButtons(options=[(_DISPLAY_LABELS[m], m) for m in DISPLAY_MODES],
                                                     description="show", tooltips=[_DISPLAY_TIPS[m] for m in DISPLAY_MODES]),
                              "matview-display")
        self.show_input = styled(widgets.Checkbox(description="input photo", tooltip="show the input photo"),
                                 "matview-show-input")
        self.sort = styled(widgets.ToggleButtons(options=[("by rank", "rank"), ("by seed", "seed")], description="sort",
                                                  tooltips=["lowest render error first", "in seed order"]),
                           "matview-sort")
        from matview.app.environment import available_envmaps

        self.envmaps = available_envmaps()
        if self.envmaps and s.envmap not in self.envmaps.values():
            s.envmap = next(iter(self.envmaps.values()))
        self.envmap = styled(widgets.Dropdown(options=[(label, path) for label, path in self.envmaps.items()] or [("none found", "")],
                                              value=s.envmap if s.envmap in self.envmaps.values() else (
                                                  next(iter(self.envmaps.values()), "")),
                                              description="HDR map", layout=widgets.Layout(width="320px"),
                                              tooltip="the environment of 'environment' (drag or Orbit turns it; "
                                                      "$MATVIEW_ENVMAPS adds folders)"), "matview-envmap")
        self.in_browser = styled(widgets.Checkbox(value=self.browser_relight, description="relight in the browser",
                                                  tooltip="the browser draws the relit cards itself (WebGL2): a drag "
                                                          "redraws at the display's rate, no frames from the kernel"),
                                 "matview-in-browser")
        self.in_browser.observe(self._in_browser_changed, names="value")
        self.display_box = widgets.VBox([self.display, widgets.HBox([self.sort, self.show_input, self.envmap]),
                                         self.in_browser])
        self.input_image = styled(widgets.Image(format="png", layout=widgets.Layout(width=f"{CARD_PIXELS}px")),
                                   "matview-input")
        self.input_box = widgets.VBox([widgets.HTML("<b>input photo</b>"), self.input_image],
                                      layout=widgets.Layout(display="none"))
        self.grid = styled(widgets.VBox(), "matview-grid", "matview-rows")
        self.uncertainty_toggle = styled(widgets.ToggleButton(description="Uncertainty", icon="bullseye",
                                                              tooltip="where the replicates disagree (U)"),
                                         "matview-uncertainty-toggle")
        self.uncertainty_images = {name: styled(widgets.Image(format="png", layout=widgets.Layout(width="192px")),
                                                f"matview-uncertainty-{name}") for name in ("diffuse", "specular",
                                                                                            "roughness", "normals")}
        self.uncertainty_legends = {name: widgets.HTML() for name in self.uncertainty_images}
        self.uncertainty_box = styled(widgets.VBox([
            widgets.HTML("<b>uncertainty</b>: per-pixel spread across the replicates (black: they agree; "
                         "pale yellow: the largest spread, value below each map)"),
            widgets.HBox([widgets.VBox([self.uncertainty_images[n], self.uncertainty_legends[n]])
                          for n in self.uncertainty_images])], layout=widgets.Layout(display="none")),
            "matview-uncertainty")
        self.display_box.children = (*self.display_box.children, self.uncertainty_toggle)
        self.help_button = styled(widgets.ToggleButton(description="Help", icon="question",
                                                       tooltip="what the explorer does and its keyboard shortcuts (?)"),
                                  "matview-help-toggle")
        self.help_panel = styled(widgets.HTML(HELP, layout=widgets.Layout(display="none")), "matview-help")
        self.help_box = widgets.VBox([self.help_button, self.help_panel])

        self.preview_image = styled(widgets.Image(format="png", layout=widgets.Layout(width="320px", display="none")),
                                     "matview-preview3d")
        self.preview_status = styled(widgets.HTML(), "matview-preview3d-status")
        self.preview_button = styled(widgets.Button(description="3D view", icon="cube", disabled=True,
                                                     tooltip="the card with the blue outline (or the picked one) as a "
                                                             "displaced 3D surface under the shared light"),
                                      "matview-preview3d-button")
        self.preview_tiles = styled(widgets.Checkbox(description="tile 3×3", tooltip="repeat the material 3×3"),
                                    "matview-preview3d-tiles")
        self.preview_box = widgets.VBox([widgets.HBox([self.preview_button, self.preview_tiles, self.preview_status]),
                                         self.preview_image])
        self.stats = styled(widgets.HTML(), "matview-stats")
        self.stats_refresh = styled(widgets.Button(description="Refresh", icon="refresh",
                                                   tooltip="read the session database again"), "matview-stats-refresh")
        self.stats_box = widgets.VBox([widgets.HBox([widgets.HTML("<b>agreement with the ranking</b>"),
                                                     self.stats_refresh]), self.stats])
        self.log_area = styled(widgets.Textarea(disabled=True, layout=widgets.Layout(width="100%", height="90px")),
                           "matview-log")
        self.log_box = widgets.VBox([widgets.HTML("<b>log</b>"), self.log_area])

    def _bind(self) -> None:
        s = self.state
        self._links.append(widgets.link((s, "fov"), (self.fov, "value"), transform=(lambda v: round(v, 2), lambda v: v)))
        for trait, widget in [("variant", self.variant), ("camera_distance", self.camera_distance),
                              ("num_seeds", self.num_seeds), ("first_seed", self.first_seed), ("steps", self.steps),
                              ("photo_guidance", self.photo_guidance), ("tileable", self.tileable),
                              ("ranking", self.ranking),
                              ("orbit", self.orbit), ("display", self.display), ("show_input", self.show_input),
                              ("sort_order", self.sort), ("export_format", self.export_format)]:
            self._links.append(widgets.link((s, trait), (widget, "value")))
        self._links.append(widgets.link((s, "show_uncertainty"), (self.uncertainty_toggle, "value")))
        s.observe(self._envmap_changed, names="envmap")
        self.envmap.observe(lambda change: setattr(self.state, "envmap", change.new or self.state.envmap), names="value")
        self.help_button.observe(lambda change: setattr(self.help_panel.layout, "display", "" if change.new else "none"),
                                 names="value")
        s.observe(self._uncertainty_changed, names=["show_uncertainty", "status"])
        s.observe(self._focus_changed, names="focus")
        self._links.append(widgets.link((s, "resolution"), (self.resolution, "value"),
                                        transform=(lambda size: size or 0, lambda size: size or None)))
        # The light sliders follow the state once per frame (`_sync_light_sliders`), not once per
        # pointer event: a drag then costs the browser one slider update per frame.
        for trait, widget in self._light_sliders():
            widget.value = getattr(s, trait)
            widget.observe(lambda change, trait=trait: setattr(self.state, trait, change.new), names="value")
        self.model.value = "" if s.model is None else s.model_id
        self.model.disabled = s.model is not None and not isinstance(s.model, (str, Path))
        self.model.observe(self._model_edited, names="value")
        self.ranker_file.value = s.ranker_file or ""
        self.ranker_file.observe(lambda change: setattr(self.state, "ranker_file", change.new.strip() or None), names="value")
        self.photo_path.observe(self._photo_edited, names="value")
        self.white_balance.value = s.white_balance
        self._links.append(widgets.link((s, "white_balance"), (self.white_balance, "value")))
        self.corners_toggle.observe(lambda change: self._frame_toggled(), names="value")
        self.corners_clear.on_click(lambda _: self.state.clear_corners())
        self._frame_events = Event(source=self.frame_image, watched_events=["click"], prevent_default_action=True)
        self._frame_events.on_dom_event(self._frame_clicked)
        self._frame = {"key": None, "image": None, "scale": 1.0}
        s.observe(lambda change: self._guarded("drawing the corners", self._draw_frame), names=["corner_clicks", "photos"])
        self._corners_changed()
        s.observe(self._corners_changed, names=["corner_clicks", "corners"])
        self.photo_path2.observe(self._photo_edited, names="value")
        s.observe(self._photos_changed, names="photos")
        self.sample_button.on_click(lambda _: self._guarded("sampling", s.start_sampling))
        self.cancel_button.on_click(lambda _: s.cancel())
        self.stats_refresh.on_click(lambda _: self._refresh_stats())
        self.preview_button.on_click(lambda _: self._start_preview3d(self.state.focus))
        self.preview_tiles.observe(lambda change: self._frames3d.request(), names="value")
        self._preview_events = Event(source=self.preview_image, watched_events=["mousemove", "mousedown", "wheel"],
                                     prevent_default_action=True, throttle_or_debounce="throttle", wait=30)
        self._preview_events.on_dom_event(self._preview_pointer)
        s.observe(self._rebuild_cards, names="cards")
        s.observe(self._layout_rows, names="sort_order")
        s.observe(self._running_changed, names=["running", "status", "error"])
        s.observe(self._cost_changed, names=["photo_guidance", "photo_guidance_iterations"])
        s.observe(self._pick_changed, names="last_pick")
        s.observe(self._progress_changed, names=["overall_progress", "seconds_left", "running"])
        s.observe(self._log_changed, names="log")
        s.observe(self._selection_changed, names="selection")
        s.observe(self._redraw, names=["light_azimuth", "light_elevation", "light_distance", "orbit", "display",
                                       "camera_distance", "envmap"])
        s.observe(self._input_toggled, names=["show_input", "photos", "corners", "white_balance"])
        self._running_changed()
        self._log_changed()
        self._input_toggled()
        self._cost_changed()
        self._pick_changed()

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
        self._clear_preview()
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

    def _envmap_changed(self, change=None) -> None:
        """Show the state's HDR map in the dropdown, adding a map from elsewhere to its choices."""
        path = self.state.envmap
        if path and path not in [value for _, value in self.envmap.options]:
            known = [(label, value) for label, value in self.envmap.options if value]
            self.envmap.options = [*known, (Path(path).stem, path)]
        if path:
            self.envmap.value = path

    def _set_focus(self, seed: int) -> None:
        self.state.focus = seed

    def _open_compare(self, seed: int) -> None:
        self.state.focus = seed
        self.state.compare_seed = seed

    def _focus_changed(self, change=None) -> None:
        with self._views_lock:
            for seed, view in self._card_views.items():
                view.set_focused(seed == self.state.focus)

    def _uncertainty_changed(self, change=None) -> None:
        s = self.state
        if not s.show_uncertainty:
            self.uncertainty_box.layout.display = "none"
            return
        if change is not None and change.name == "status" and s.running:
            return
        try:
            spread = s.uncertainty()
        except ValueError as error:
            self.uncertainty_box.layout.display = "none"
            s.log_message(f"uncertainty: {error}")
            return
        from matview.capture.uncertainty import UNITS, heat_map

        for name, values in spread.items():
            image, vmax = heat_map(values)
            self.uncertainty_images[name].value = imaging.encode(image, "png")[0]
            unit = "°" if UNITS[name] == "degrees" else " (std)"
            self.uncertainty_legends[name].value = f"<small>{name}: 0 … {vmax:.3g}{unit}</small>"
        self.uncertainty_box.layout.display = ""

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
            self.help_button.value = not self.help_button.value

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

    def _running_changed(self, change=None) -> None:
        s = self.state
        self.sample_button.disabled = False
        self.cancel_button.disabled = not s.running
        self.sample_button.description = "Restart" if s.running else "Sample"
        text = html.escape(f"error: {s.error}" if s.status == "error" and s.error else s.status)
        self.status.value = f"<span class='matview-status-{s.status.split()[0]}' title='{text}'>{text}</span>"
        self.message.value = f"⚠ {html.escape(s.error)}" if s.error else ""
        self.photo_path.tooltip = s.photos[0] if s.photos else "path to a photo"
        if s.error and not s.cards:
            self.input_image.value = b""
        if not s.running and s.status == "done":
            self._redraw()

    def _cost_changed(self, change=None) -> None:
        self.photo_guidance_cost.value = f"<i>{html.escape(self.state.photo_guidance_cost)}</i>"

    def _progress_changed(self, change=None) -> None:
        s = self.state
        self.overall.value = s.overall_progress
        if s.running and s.seconds_left is not None:
            self.time_left.value = f"{s.overall_progress:.0%} · about {s.seconds_left:.0f} s left"
        elif s.running:
            self.time_left.value = f"{s.overall_progress:.0%}"
        else:
            self.time_left.value = ""

    def _pick_changed(self, change=None) -> None:
        pick = self.state.last_pick
        if not pick:
            self.pick_summary.value = ""
            self.download.path = ""
            self.pick_info.layout.display = "none"
            self._redraw()
            return
        folder = Path(pick["folder"])
        replaced = f" (replaces pick {pick['replaced_pick_id']})" if pick.get("replaced_pick_id") else ""
        self.pick_summary.value = (f"<div class='matview-picked-summary'><span class='matview-picked-badge'>✓ picked</span> "
                                   f"seed {pick['chosen_seed']}{replaced}: exported to <code>{html.escape(str(folder))}</code>"
                                   f"{' ·' if pick.get('archive') else ''}</div>")
        # the zip comes through the widget's connection: no file server needed (Voilà serves none)
        self.download.path = pick.get("archive", "")
        self.pick_info.layout.display = ""
        self._redraw()

    def _log_changed(self, change=None) -> None:
        self.log_area.value = "\n".join(reversed(self.state.log))

    def _selection_changed(self, change=None) -> None:
        self.preview_button.disabled = self.state.selection is None
        self._refresh_stats()
        if self.state.selection is not None:
            self._start_preview3d(self.state.selection)
        elif self._preview["seed"] not in [c.seed for c in self.state.cards]:
            self._clear_preview()

    def _clear_preview(self) -> None:
        """Hide the 3D preview of a capture that is no longer on screen."""
        self._preview["seed"] = None
        self.preview_button.disabled = not self.state.cards
        self.preview_image.layout.display = "none"
        self.preview_image.value = b""
        self.preview_status.value = ""

    def _input_toggled(self, change=None) -> None:
        self.input_box.layout.display = "" if self.state.show_input else "none"
        if self.state.show_input:
            self._guarded("showing the input photo", self._show_input)

    def _frame_toggled(self) -> None:
        self.frame_box.layout.display = "" if self.corners_toggle.value else "none"
        if self.corners_toggle.value:
            self._guarded("showing the photo for its corners", self._draw_frame)

    def _draw_frame(self) -> None:
        """The whole photo (FRAME_PIXELS on its longer side) with the corners clicked so far."""
        if not self.corners_toggle.value or not self.state.photos:
            return
        path = self.state.photos[0]
        if self._frame["key"] != path:
            from matview.core.io import image_size, read_photo_region

            width, height = image_size(path)
            photo = read_photo_region(path, (0, 0, width, height), max_side=FRAME_PIXELS)
            self._frame.update(key=path, image=imaging.to_display(np.moveaxis(photo.numpy(), 0, -1)),
                               scale=width / photo.shape[-1])
        scale = self._frame["scale"]
        clicks = [(x / scale, y / scale) for x, y in self.state.corner_clicks]
        image = imaging.draw_corners(self._frame["image"], clicks, closed=len(clicks) == 4)
        self.frame_image.value = imaging.encode(image, "png")[0]

    def _frame_clicked(self, event: dict) -> None:
        """A click on the shown photo: a corner at that point of the photo's own pixels."""
        if "dataX" not in event or self._frame["key"] is None:
            return
        scale = self._frame["scale"]
        self._guarded("adding a corner", self.state.add_corner, event["dataX"] * scale,
                      event["dataY"] * scale)

    def _corners_changed(self, change=None) -> None:
        s = self.state
        if len(s.corners) == 8:
            points = " ".join(f"({s.corners[i]:.0f}, {s.corners[i + 1]:.0f})" for i in range(0, 8, 2))
            self.corners_status.value = f"<span class='matview-corners-set'>rectified to the square of {points}</span>"
        elif s.corner_clicks:
            self.corners_status.value = f"{len(s.corner_clicks)} of 4 corners"
        else:
            self.corners_status.value = "<i>no corners: the centre square of the photo</i>"
        self.corners_clear.disabled = not (s.corners or s.corner_clicks)

    def _show_input(self) -> None:
        photo = self.state.framed_photos(256)[0]
        image = imaging.to_display(np.moveaxis(np.asarray(photo, dtype=np.float32), 0, -1))
        self.input_image.value, self.input_image.format = imaging.encode(image)

    def _refresh_stats(self) -> None:
        if not Path(self.state.session_path).is_file():
            self.stats.value = "<i>no picks recorded yet</i>"
            return
        try:
            stats = self.state.stats()
        except Exception:  # already in the log (ExplorerState.stats logs its errors)
            return
        self.stats.value = _stats_html(stats)

    # ---- widgets -> state -----------------------------------------------------------------

    def _guarded(self, action: str, function: Callable, *args) -> Any:
        """Run a handler; its error is already (or now) in the state's log instead of lost."""
        try:
            return function(*args)
        except Exception as error:
            if not self.state.log or type(error).__name__ not in self.state.log[-1]:
                self.state.log_message(f"{action} failed: {type(error).__name__}: {error}")
            return None

    def _model_edited(self, change) -> None:
        self.state.model = change.new.strip() or None

    def _photo_edited(self, change=None) -> None:
        photos = [p.strip() for p in (self.photo_path.value, self.photo_path2.value) if p.strip()]
        if photos != list(self.state.photos):
            self.state.photos = photos

    def _photos_changed(self, change) -> None:
        photos = list(change.new)
        self.photo_path.value = photos[0] if photos else ""
        self.photo_path2.value = photos[1] if len(photos) > 1 else ""

    def _uploaded(self, files: list[tuple[str, bytes]]) -> None:
        """The chosen photos have arrived (`ChunkedUpload`); an error shows beside the button and in the log."""
        self.state.use_uploads(files)

    def _upload_error(self, message: str) -> None:
        self.state.log_message(message)

    def _pick(self, seed: int) -> None:
        if self.state.selection == seed:
            self._guarded("un-pick", self.state.unpick)
        else:
            self._guarded(f"pick of seed {seed}", self.state.pick, seed)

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

    # ---- frames ---------------------------------------------------------------------------

    def _redraw(self, change=None) -> None:
        self._frames.request()
        if self._preview["seed"] is not None:
            self._frames3d.request()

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
        sliders_behind = self._sync_light_sliders(now)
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
        sliders_behind = self._sync_light_sliders(now)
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

    def _light_sliders(self) -> list[tuple[str, widgets.FloatSlider]]:
        return [("light_azimuth", self.azimuth), ("light_elevation", self.elevation),
                ("light_distance", self.light_distance)]

    def _sync_light_sliders(self, now: float) -> bool:
        """Move the light sliders to the state's light, at most every SLIDER_SYNC_S (a slider
        redraw costs the browser about as much as a frame of cards). True while they lag behind."""
        behind = [(widget, getattr(self.state, trait)) for trait, widget in self._light_sliders()
                  if abs(widget.value - getattr(self.state, trait)) > 1e-9]
        if behind and now - self._sliders_synced >= SLIDER_SYNC_S:
            for widget, value in behind:
                widget.value = value
            self._sliders_synced = now
            return False
        return bool(behind)

    def _capture_renders(self, cards: list[ReplicateCard]) -> np.ndarray:
        """(N, H, W, 3) uint8: the cards' maps re-rendered under the capture lighting, as the
        ranking compares them with the photo (`matview.capture.ranking.capture_lighting_renders`)."""
        import torch

        from matview.capture.ranking import capture_lighting_renders

        stack = torch.from_numpy(np.stack([card.maps for card in cards]).astype(np.float32))
        renders, _ = capture_lighting_renders(stack, self._photos_at(stack.shape[-1]), self.state.variant,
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

    def _in_browser_changed(self, change) -> None:
        self.browser_relight = bool(change.new)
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
            self.in_browser.value = False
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

    # ---- 3D preview -----------------------------------------------------------------------

    def _start_preview3d(self, seed: int | None = None) -> None:
        """Show card `seed` (default: the picked or first card) live in 3D: it follows the shared
        light; dragging on it turns the camera, the wheel moves it nearer or further."""
        cards = {card.seed: card for card in self.state.cards if card.maps is not None}
        seed = seed if seed in cards else self.state.selection if self.state.selection in cards else next(iter(cards), None)
        if seed is None:
            return
        self._preview["seed"] = seed
        self.preview_status.value = (f"seed {seed}, displaced by its integrated normals, under the current light · "
                                     "drag to turn, wheel to zoom")
        self._frames3d.request()

    def _draw3d(self) -> bool:
        """One frame of the 3D view on its own thread (its own GL context)."""
        preview = self._preview
        seed = preview["seed"]
        if seed is None:
            return False
        try:
            card = self.state.card(seed)
        except ValueError:
            return False
        if card.maps is None:
            return False
        from matview.app.preview3d import surface_heights
        from matview.render.gl.surface import SurfaceRenderer, orbit_camera

        if preview["renderer"] is None:
            preview["renderer"] = SurfaceRenderer(PREVIEW_SIZE)
        material = (seed, card.version)  # read before the maps (see `_relight`)
        if preview["material"] != material:
            maps = card.maps
            preview["renderer"].set_material(maps, surface_heights(maps))
            preview["material"] = material
        tiles = 3 if self.preview_tiles.value else 1
        eye = orbit_camera(*preview["camera"])
        key = (preview["material"], tuple(np.round(self.state.light, 5)), tuple(preview["camera"]), tiles)
        if key == preview["last"]:
            return False
        image = preview["renderer"].render(self.state.light, eye, tiles=tiles)
        if self._preview["seed"] != seed:
            return False  # cleared meanwhile
        with self.preview_image.hold_sync():
            self.preview_image.value = imaging.encode(image, "png")[0]
        self.preview_image.layout.display = ""
        self.preview_button.disabled = False
        preview["last"] = key
        self.preview_frames += 1
        return False

    def _preview_pointer(self, event: dict) -> None:
        camera = self._preview["camera"]
        if event.get("type") == "wheel":
            camera[2] = float(np.clip(camera[2] * (1.1 if event.get("deltaY", 0) > 0 else 1 / 1.1), 1.5, 12.0))
        elif event.get("type") == "mousedown":
            self._preview["drag"] = (event.get("relativeX", 0), event.get("relativeY", 0))
            return
        elif event.get("buttons", 0) & 1 and self._preview.get("drag") is not None:
            x0, y0 = self._preview["drag"]
            x, y = event.get("relativeX", 0), event.get("relativeY", 0)
            self._preview["drag"] = (x, y)
            camera[0] = (camera[0] - 0.5 * (x - x0)) % 360.0
            camera[1] = float(np.clip(camera[1] + 0.5 * (y - y0), 5.0, 89.0))
        else:
            return
        self._frames3d.request()

    def _release_preview(self) -> None:
        renderer = self._preview.get("renderer")
        self._preview.update(renderer=None, material=None, last=None)
        if renderer is not None:
            renderer.close()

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
        self._frames3d.close()
        self._preview_events.close()
        self._frame_events.close()
        self.compare.close()
        for widget in (self._frame_link, self._frame_out, self._frame_in, self.shortcuts):
            widget.close()
        for link in self._links:
            link.unlink()
        with self._views_lock:
            for row in self._rows:
                row.close()
            for view in self._card_views.values():
                view.close()
            self._card_views, self._rows = {}, []
        super().close()


HELP = """
<div class='matview-help-text'>
<b>Sample</b> draws one replicate per seed; each card shows its live estimate, then its render error
(LPIPS between the photo and the replicate re-rendered under the capture light; lower is closer) and rank.
Drag on a card to move the light, the wheel sets its distance. <b>Compare</b> opens a card large beside the
photo (wipe, difference, the values under the pointer). <b>Uncertainty</b> shows where the replicates disagree.
<b>Pick</b> records your choice in the session database and exports the maps; <b>Un-pick</b> withdraws it.
<table>
<tr><td><kbd>←</kbd> <kbd>→</kbd></td><td>previous / next card</td></tr>
<tr><td><kbd>P</kbd></td><td>pick (or un-pick) the card with the blue outline</td></tr>
<tr><td><kbd>Enter</kbd></td><td>open it in the compare view</td></tr>
<tr><td><kbd>U</kbd></td><td>show / hide the uncertainty</td></tr>
<tr><td><kbd>Esc</kbd></td><td>close the compare view; otherwise cancel sampling</td></tr>
<tr><td><kbd>?</kbd></td><td>this help</td></tr>
</table>
Keys reach the explorer after a click on a card or on a large view, never while you type in a field.
</div>"""

_DISPLAY_TIPS = {"relit": "the replicates under the shared point light",
                 "environment": "under the HDR map (drag or Orbit turns it)", "diffuse": "diffuse albedo maps",
                 "specular": "specular albedo maps", "roughness": "roughness maps", "normals": "normal maps",
                 "capture": "re-rendered under the capture lighting, as the ranking compares them with the photo"}


def _framed(tile: np.ndarray, width: int | None = None) -> np.ndarray:
    """The picked card's tile with a green frame, so the pick shows on the image itself."""
    width = width or max(1, tile.shape[0] // 32)
    framed = np.array(tile, copy=True)
    framed[:width], framed[-width:], framed[:, :width], framed[:, -width:] = (imaging.PICKED_FRAME,) * 4
    return framed


_DISPLAY_LABELS = {"relit": "relit", "environment": "environment", "diffuse": "diffuse", "specular": "specular", "roughness": "roughness",
                   "normals": "normals", "capture": "as captured"}


def _gl_renderer(size: int):
    from matview.render.gl import GLRenderer

    return GLRenderer(size)


def _stats_html(stats: dict) -> str:
    def row(name: str, entry: dict) -> str:
        def fmt(value, spec):
            return "–" if value is None else format(value, spec)

        return (f"<tr><td>{name}</td><td>{entry['count']}</td><td>{fmt(entry['rank1_rate'], '.0%')}</td>"
                f"<td>{fmt(entry['chance_rank1_rate'], '.0%')}</td><td>{fmt(entry['mean_rank'], '.2f')}</td></tr>")

    rows = [row("all", stats["overall"])] + [row(v, e) for v, e in stats.get("by_variant", {}).items()]
    rankers = ", ".join(f"{name.replace('_', ' ')} {row['agree']}/{row['count']}" for name, row in stats.get("rankers", {}).items())
    return ("<table class='matview-stats-table'><tr><th></th><th>picks</th><th>picked rank 1</th>"
            "<th>by chance</th><th>mean rank picked</th></tr>" + "".join(rows) + "</table>"
            + (f"<div class='matview-ranker-agreement'>first choice = your pick: {rankers}</div>" if rankers else ""))


def _model_choices() -> list[str]:
    """The names the model field offers: the embedded models, then the installed ones; [] if
    the models folder cannot be read (the field still takes any name or path)."""
    from matview.diffusion.models import model_names

    try:
        return model_names()
    except OSError:
        return []
