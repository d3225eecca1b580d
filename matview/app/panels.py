"""The explorer's smaller panels (ipywidgets), each bound to an `ExplorerState` like
`matview.app.compare.CompareView`: the run bar (Sample, Cancel, progress), the light sliders,
the display options (with the input photo) and the uncertainty; `matview.app.info` has those
that report (the pick, the statistics, the log, the help). Each has its widgets in `box` and
lets go of the state in `close()`; `refresh()` shows the state as it is."""

from __future__ import annotations

import html
from pathlib import Path
from typing import Any, Callable

import ipywidgets as widgets
import numpy as np

from matview.app import imaging
from matview.app.cards import CARD_PIXELS, styled
from matview.app.state import DISPLAY_MODES

SLIDER_SYNC_S = 0.2


def guarded(state, action: str, function: Callable, *args) -> Any:
    """Run a handler; its error is already (or now) in the state's log instead of lost."""
    try:
        return function(*args)
    except Exception as error:
        if not state.log or type(error).__name__ not in state.log[-1]:
            state.log_message(f"{action} failed: {type(error).__name__}: {error}")
        return None


class RunBar:
    """Right above the cards, where one watches the run: Sample, Cancel, overall progress with
    the time left, and the status."""

    def __init__(self, state):
        self.state = s = state
        self.sample_button = styled(widgets.Button(description="Sample", button_style="primary", icon="play",
                                                    tooltip="sample the replicates (one per seed)"), "matview-sample")
        self.cancel_button = styled(widgets.Button(description="Cancel", button_style="warning", icon="stop",
                                                    disabled=True, tooltip="stop after the current step (Esc)"),
                                    "matview-cancel")
        self.status = styled(widgets.HTML(), "matview-status")
        self.overall = styled(widgets.FloatProgress(min=0.0, max=1.0, layout=widgets.Layout(width="240px")),
                              "matview-overall-progress")
        self.time_left = styled(widgets.HTML(), "matview-time-left")
        self.box = styled(widgets.HBox([self.sample_button, self.cancel_button, self.overall, self.time_left,
                                        self.status]), "matview-runbar")
        self.sample_button.on_click(lambda _: guarded(self.state, "sampling", self.state.start_sampling))
        self.cancel_button.on_click(lambda _: self.state.cancel())
        s.observe(self._running_changed, names=["running", "status", "error"])
        s.observe(self._progress_changed, names=["overall_progress", "seconds_left", "running"])

    def refresh(self) -> None:
        self._running_changed()
        self._progress_changed()

    def _running_changed(self, change=None) -> None:
        s = self.state
        self.sample_button.disabled = False
        self.cancel_button.disabled = not s.running
        self.sample_button.description = "Restart" if s.running else "Sample"
        text = html.escape(f"error: {s.error}" if s.status == "error" and s.error else s.status)
        self.status.value = f"<span class='matview-status-{s.status.split()[0]}' title='{text}'>{text}</span>"

    def _progress_changed(self, change=None) -> None:
        s = self.state
        self.overall.value = s.overall_progress
        if s.running and s.seconds_left is not None:
            self.time_left.value = f"{s.overall_progress:.0%} · about {s.seconds_left:.0f} s left"
        elif s.running:
            self.time_left.value = f"{s.overall_progress:.0%}"
        else:
            self.time_left.value = ""

    def close(self) -> None:
        self.state.unobserve(self._running_changed, names=["running", "status", "error"])
        self.state.unobserve(self._progress_changed, names=["overall_progress", "seconds_left", "running"])


class LightPanel:
    """The shared point light's sliders and Orbit. The sliders follow the state once per frame
    (`sync`, called by the frame thread), not once per pointer event: a drag then costs the
    browser one slider update per frame."""

    def __init__(self, state):
        self.state = state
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
        self.box = styled(widgets.HBox([self.azimuth, self.elevation, self.light_distance, self.orbit]),
                          "matview-light")
        self._links = [widgets.link((state, "orbit"), (self.orbit, "value"))]
        for trait, widget in self.sliders():
            widget.value = getattr(state, trait)
            widget.observe(lambda change, trait=trait: setattr(self.state, trait, change.new), names="value")
        self._synced = 0.0

    def sliders(self) -> list[tuple[str, widgets.FloatSlider]]:
        return [("light_azimuth", self.azimuth), ("light_elevation", self.elevation),
                ("light_distance", self.light_distance)]

    def sync(self, now: float) -> bool:
        """Move the light sliders to the state's light, at most every SLIDER_SYNC_S (a slider
        redraw costs the browser about as much as a frame of cards). True while they lag behind."""
        behind = [(widget, getattr(self.state, trait)) for trait, widget in self.sliders()
                  if abs(widget.value - getattr(self.state, trait)) > 1e-9]
        if behind and now - self._synced >= SLIDER_SYNC_S:
            for widget, value in behind:
                widget.value = value
            self._synced = now
            return False
        return bool(behind)

    def close(self) -> None:
        for link in self._links:
            link.unlink()


class DisplayPanel:
    """What the cards show (relit, environment, a map, the capture re-render), their order, the
    HDR map, relighting in the browser, and the input photo beside them (`input_box`).
    `on_in_browser(value)`: the 'relight in the browser' box changed; `extra` widgets go last."""

    def __init__(self, state, *, browser_relight: bool, on_in_browser: Callable[[bool], None], extra=()):
        from matview.app.environment import available_envmaps

        self.state = s = state
        self.display = styled(widgets.ToggleButtons(options=[(_DISPLAY_LABELS[m], m) for m in DISPLAY_MODES],
                                                     description="show", tooltips=[_DISPLAY_TIPS[m] for m in DISPLAY_MODES]),
                              "matview-display")
        self.show_input = styled(widgets.Checkbox(description="input photo", tooltip="show the input photo"),
                                 "matview-show-input")
        self.sort = styled(widgets.ToggleButtons(options=[("by rank", "rank"), ("by seed", "seed")], description="sort",
                                                  tooltips=["lowest render error first", "in seed order"]),
                           "matview-sort")
        self.envmaps = available_envmaps()
        if self.envmaps and s.envmap not in self.envmaps.values():
            s.envmap = next(iter(self.envmaps.values()))
        self.envmap = styled(widgets.Dropdown(options=[(label, path) for label, path in self.envmaps.items()] or [("none found", "")],
                                              value=s.envmap if s.envmap in self.envmaps.values() else (
                                                  next(iter(self.envmaps.values()), "")),
                                              description="HDR map", layout=widgets.Layout(width="320px"),
                                              tooltip="the environment of 'environment' (drag or Orbit turns it; "
                                                      "$MATVIEW_ENVMAPS adds folders)"), "matview-envmap")
        self.in_browser = styled(widgets.Checkbox(value=browser_relight, description="relight in the browser",
                                                  tooltip="the browser draws the relit cards itself (WebGL2): a drag "
                                                          "redraws at the display's rate, no frames from the kernel"),
                                 "matview-in-browser")
        self.in_browser.observe(lambda change: on_in_browser(bool(change.new)), names="value")
        self.box = widgets.VBox([self.display, widgets.HBox([self.sort, self.show_input, self.envmap]),
                                 self.in_browser, *extra])
        self.input_image = styled(widgets.Image(format="png", layout=widgets.Layout(width=f"{CARD_PIXELS}px")),
                                   "matview-input")
        self.input_box = widgets.VBox([widgets.HTML("<b>input photo</b>"), self.input_image],
                                      layout=widgets.Layout(display="none"))
        self._links = [widgets.link((s, trait), (widget, "value")) for trait, widget in
                       (("display", self.display), ("show_input", self.show_input), ("sort_order", self.sort))]
        s.observe(self._envmap_changed, names="envmap")
        self.envmap.observe(lambda change: setattr(self.state, "envmap", change.new or self.state.envmap), names="value")
        s.observe(self._input_toggled, names=["show_input", "photos", "corners", "white_balance"])
        s.observe(self._error_changed, names=["running", "status", "error"])

    def refresh(self) -> None:
        self._error_changed()
        self._input_toggled()

    def _envmap_changed(self, change=None) -> None:
        """Show the state's HDR map in the dropdown, adding a map from elsewhere to its choices."""
        path = self.state.envmap
        if path and path not in [value for _, value in self.envmap.options]:
            known = [(label, value) for label, value in self.envmap.options if value]
            self.envmap.options = [*known, (Path(path).stem, path)]
        if path:
            self.envmap.value = path

    def _error_changed(self, change=None) -> None:
        if self.state.error and not self.state.cards:
            self.input_image.value = b""

    def _input_toggled(self, change=None) -> None:
        self.input_box.layout.display = "" if self.state.show_input else "none"
        if self.state.show_input:
            guarded(self.state, "showing the input photo", self._show_input)

    def _show_input(self) -> None:
        photo = self.state.framed_photos(256)[0]
        image = imaging.to_display(np.moveaxis(np.asarray(photo, dtype=np.float32), 0, -1))
        self.input_image.value, self.input_image.format = imaging.encode(image)

    def close(self) -> None:
        for link in self._links:
            link.unlink()


class UncertaintyPanel:
    """Where the replicates disagree: per-pixel spread heat maps (`matview.capture.uncertainty`),
    shown while `state.show_uncertainty` (the `toggle`)."""

    def __init__(self, state):
        self.state = state
        self.toggle = styled(widgets.ToggleButton(description="Uncertainty", icon="bullseye",
                                                  tooltip="where the replicates disagree (U)"), "matview-uncertainty-toggle")
        self.images = {name: styled(widgets.Image(format="png", layout=widgets.Layout(width="192px")),
                                    f"matview-uncertainty-{name}") for name in ("diffuse", "specular", "roughness", "normals")}
        self.legends = {name: widgets.HTML() for name in self.images}
        self.box = styled(widgets.VBox([
            widgets.HTML("<b>uncertainty</b>: per-pixel spread across the replicates (black: they agree; "
                         "pale yellow: the largest spread, value below each map)"),
            widgets.HBox([widgets.VBox([self.images[n], self.legends[n]]) for n in self.images])],
            layout=widgets.Layout(display="none")), "matview-uncertainty")
        self._links = [widgets.link((state, "show_uncertainty"), (self.toggle, "value"))]
        state.observe(self.update, names=["show_uncertainty", "status"])

    def update(self, change=None) -> None:
        s = self.state
        if not s.show_uncertainty:
            self.box.layout.display = "none"
            return
        if change is not None and change.name == "status" and s.running:
            return
        try:
            spread = s.uncertainty()
        except ValueError as error:
            self.box.layout.display = "none"
            s.log_message(f"uncertainty: {error}")
            return
        from matview.capture.uncertainty import UNITS, heat_map

        for name, values in spread.items():
            image, vmax = heat_map(values)
            self.images[name].value = imaging.encode(image, "png")[0]
            unit = "°" if UNITS[name] == "degrees" else " (std)"
            self.legends[name].value = f"<small>{name}: 0 … {vmax:.3g}{unit}</small>"
        self.box.layout.display = ""

    def close(self) -> None:
        for link in self._links:
            link.unlink()


_DISPLAY_TIPS = {"relit": "the replicates under the shared point light",
                 "environment": "under the HDR map (drag or Orbit turns it)", "diffuse": "diffuse albedo maps",
                 "specular": "specular albedo maps", "roughness": "roughness maps", "normals": "normal maps",
                 "capture": "re-rendered under the capture lighting, as the ranking compares them with the photo"}


_DISPLAY_LABELS = {"relit": "relit", "environment": "environment", "diffuse": "diffuse", "specular": "specular", "roughness": "roughness",
                   "normals": "normals", "capture": "as captured"}
