"""Replicate cards of the explorer view: one `CardView` (progress, label, Pick) per replicate,
grouped into `CardRow`s whose card images travel as one strip image per row.

A strip per row rather than an image per card: every image message costs the browser a
message dispatch and an image load, which at 10 cards × 30 fps saturates it long before the
kernel (measured: 2.8x less browser CPU per shown frame with 5-card strips). The strip sits
right above its cards, tile k over card k, so each card still shows its own image.
"""

from __future__ import annotations

import html

from typing import Any, Callable

import ipywidgets as widgets
import numpy as np
from ipyevents import Event
from ipywidgets.widgets.widget_description import DescriptionWidget

from matview.app import imaging
from matview.app.replicates import ReplicateCard

CARD_PIXELS = 192
# At most 20 light moves a second while dragging. Each pointer event is a kernel request, and
# JupyterLab redraws its kernel-status toolbar twice per request: on a busy 2-core machine a
# 50 ms throttle showed more frames during a drag than 33 ms did (15.7/12.9 vs 12.0/4.8 fps).
POINTER_THROTTLE_MS = 50
# A row the browser relights moves the light in the page at once; the kernel only needs the
# pointer for the sliders and the state, and each report costs the page two toolbar redraws
# and an echo of the light to every row (measured: 17 fps at 50 ms over 10 cards of 128²,
# 20-21 reported every 150 ms), so a drag reports where the pointer rests or is released.
RELIT_POINTER_REST_MS = 150
CSS = f"""
<style>
.matview-explorer {{ max-width: 100%; box-sizing: border-box; }}
.matview-row {{ max-width: 100%; box-sizing: border-box; }}
.matview-card-row {{ gap: 0; margin: 0; width: 100%; }}
.matview-card {{ flex: 1 1 0; min-width: 0; max-width: {CARD_PIXELS}px; box-sizing: border-box; margin: 0;
  padding: 4px; border: 1px solid #ccc; border-top: none; overflow: hidden; }}
.matview-card > * {{ max-width: 100%; box-sizing: border-box; }}
.matview-card .widget-button, .matview-card .widget-hprogress, .matview-card .widget-html {{ width: 100%;
  margin-left: 0; margin-right: 0; }}
/* the picked card: a frame drawn inside its box (box-shadow), so its content stays where the other cards' is */
.matview-card.matview-picked {{ border-color: #1a8f4f; background: #e6f6ec;
  box-shadow: inset 2px 0 #1a8f4f, inset -2px 0 #1a8f4f, inset 0 -2px #1a8f4f; }}
.matview-card-title {{ white-space: nowrap; overflow: hidden; text-overflow: ellipsis; }}
.matview-card.matview-focused {{ outline: 3px solid #2a6fdb; outline-offset: -3px; }}
.matview-compare, .matview-uncertainty {{ border: 1px solid #bbb; padding: 6px; margin: 4px 0; }}
.matview-compare img, .matview-uncertainty img {{ image-rendering: pixelated; }}
.matview-picked-badge {{ color: #fff; background: #1a8f4f; border-radius: 3px; padding: 0 4px; font-weight: bold; }}
img.matview-card-image {{ image-rendering: pixelated; cursor: crosshair; user-select: none;
  -webkit-user-drag: none; margin: 0; display: block; max-width: 100%; height: auto !important; }}
.matview-error-bar {{ height: 4px; background: #c77; }}
.matview-rows {{ gap: 8px; }}
.matview-message {{ color: #b00; font-weight: bold; }}
/* Sample and Cancel keep their size whatever the status says; a long status is cut (the message by the controls has it whole) */
.matview-runbar {{ align-items: center; }}
.matview-runbar > .widget-button {{ flex: 0 0 auto; }}
.matview-runbar > .widget-hprogress {{ flex: 0 0 auto; }}
.matview-runbar > .matview-status {{ flex: 1 1 0; min-width: 0; }}
.matview-runbar > .matview-status .widget-html-content {{ min-width: 0; overflow: hidden; }}
.matview-runbar > .matview-status .widget-html-content > span {{ display: block; white-space: nowrap; overflow: hidden;
  text-overflow: ellipsis; }}
.matview-pick-info {{ align-items: baseline; flex-wrap: wrap; gap: 4px; }}
.matview-pick-info .matview-pick-summary {{ flex: 0 1 auto; min-width: 0; overflow-wrap: anywhere; }}
.matview-stats-table {{ border-collapse: collapse; }}
.matview-stats-table th, .matview-stats-table td {{ padding: 2px 10px; text-align: right; white-space: nowrap; }}
.matview-stats-table th:first-child, .matview-stats-table td:first-child {{ text-align: left; padding-left: 0; }}
.matview-log textarea {{ font-family: monospace; font-size: 11px; }}
</style>
"""


def styled(widget: widgets.Widget, *classes: str) -> widgets.Widget:
    for name in classes:
        widget.add_class(name)
    without_tooltips(widget)
    return widget


def without_tooltips(widget: widgets.Widget) -> None:
    """Give `widget` and its children an empty tooltip where they have none: ipywidgets shows
    a tooltip of None as a literal title="null"."""
    if isinstance(widget, DescriptionWidget) and widget.tooltip is None:
        widget.tooltip = ""
    for child in getattr(widget, "children", ()):
        without_tooltips(child)


class CardView:
    """Progress, label and Pick button of one replicate, kept in step with its `ReplicateCard`."""

    WATCHED = ["step", "progress", "render_error", "rank", "done", "pickable", "picked", "version", "features"]

    def __init__(self, card: ReplicateCard, on_pick: Callable[[int], None],
                 error_label: Callable[[ReplicateCard], tuple[str, float | None]] | None = None,
                 on_open: Callable[[int], None] | None = None):
        self.card = card
        self._error_label = error_label or (lambda c: ("" if c.render_error is None else f"LPIPS {c.render_error:.4f}", None))
        self.progress = styled(widgets.FloatProgress(min=0.0, max=1.0, layout=widgets.Layout(width="100%")),
                               "matview-card-progress")
        self.label = styled(widgets.HTML(), "matview-card-label")
        self.pick_button = styled(widgets.Button(description="Pick", button_style="success"), "matview-pick")
        self.pick_button.on_click(lambda _: on_pick(self.card.seed))
        self.open_button = styled(widgets.Button(description="Compare", icon="search-plus",
                                                 tooltip="open large beside the photo: wipe, difference, pixel values (Enter)"),
                                  "matview-open")
        self.open_button.on_click(lambda _: on_open(self.card.seed) if on_open else None)
        self.box = styled(widgets.VBox([self.progress, self.label, self.pick_button, self.open_button],
                                       layout=widgets.Layout(margin="0")),
                          "matview-card", f"matview-seed-{card.seed}")
        card.observe(self._update, names=self.WATCHED)
        self._update()

    def bind(self, card: ReplicateCard) -> None:
        """Show `card` instead (a new run): the widgets stay, so the browser keeps its elements."""
        self.card.unobserve(self._update, names=self.WATCHED)
        if card.seed != self.card.seed:
            self.box.remove_class(f"matview-seed-{self.card.seed}")
            self.box.add_class(f"matview-seed-{card.seed}")
        self.card = card
        card.observe(self._update, names=self.WATCHED)
        self._update()

    def _update(self, change=None) -> None:
        card = self.card
        badge = " <span class='matview-picked-badge'>✓ picked</span>" if card.picked else ""
        features = "; ".join(f"{name.replace('_', ' ')} {value:.4g}" for name, value in card.features.items())
        rank = f" · <span title='{html.escape(features, quote=True)}'>rank {card.rank}</span>" if card.rank is not None else ""
        title = f"<div class='matview-card-title'><b>seed {card.seed}</b>{rank}{badge}</div>"
        text, relative = self._error_label(card)
        detail = f"<span title='render error: LPIPS between the photo and this replicate re-rendered under the capture light (lower is closer)'>{text}</span>"
        if relative is not None:
            detail += f"<div class='matview-error-bar' style='width:{max(4.0, 100.0 * relative):.0f}%'></div>"
        if not card.done:
            detail = f"step {card.step}/{card.steps}" + (f" (cancelled) · {detail}" if card.pickable else "")
        with self.progress.hold_sync():
            self.progress.value = card.progress
            self.progress.bar_style = "success" if card.done else ""
        self.label.value = f"{title}{detail}"
        with self.pick_button.hold_sync():
            self.pick_button.disabled = not card.pickable
            self.pick_button.description = "Un-pick" if card.picked else "Pick"
            self.pick_button.button_style = "warning" if card.picked else "success"
            self.pick_button.tooltip = (
                "withdraw this pick (it stays recorded as withdrawn)" if card.picked else
                "record this replicate as the best match and export it" if card.pickable else
                "picking opens when sampling finishes (or after Cancel, once every card has an estimate)")
        self.open_button.disabled = card.maps is None
        if card.picked:
            self.box.add_class("matview-picked")
        else:
            self.box.remove_class("matview-picked")

    def set_focused(self, focused: bool) -> None:
        if focused:
            self.box.add_class("matview-focused")
        else:
            self.box.remove_class("matview-focused")

    def close(self) -> None:
        self.card.unobserve(self._update, names=self.WATCHED)
        for widget in (self.progress, self.label, self.pick_button, self.box):
            widget.close()


class CardRow:
    """A row of cards: one strip image (tile k shows card k) above the cards' controls. Drags
    and wheel turns on the strip call `on_pointer(event, card_index, u, v)` with (u, v) in
    [0, 1]² of that card's tile (top-left origin); a press calls `on_press(seed)` first (the
    keyboard then acts on that card), a double click calls `on_open(seed)`."""

    def __init__(self, cards: list[CardView], on_pointer: Callable[[dict, int, float, float], None],
                 on_open: Callable[[int], None] | None = None, on_press: Callable[[int], None] | None = None,
                 browser_relight: bool = False, on_error: Callable[[str], None] | None = None):
        self.cards = cards
        self._on_open = on_open
        self._on_press = on_press
        width = CARD_PIXELS * len(cards)
        self.image = styled(widgets.Image(format="url", value=b"",
                                          layout=widgets.Layout(width=f"{width}px", height=f"{CARD_PIXELS}px", margin="0")),
                            "matview-card-image")
        self.controls = styled(widgets.HBox([c.box for c in cards], layout=widgets.Layout(margin="0")), "matview-card-row")
        # the browser relights this row itself in the "relit" display (matview.app.browser_relight)
        self.relit = None
        self.relit_key: Any = None
        strips = [self.image]
        if browser_relight:
            from matview.app.browser_relight import RelitStrip

            self.relit = styled(RelitStrip(len(cards), CARD_PIXELS, lambda event: self._relit_pointer(event, on_pointer),
                                           on_error=on_error, rest_ms=RELIT_POINTER_REST_MS), "matview-relit")
            self.relit.layout.display = "none"
            strips.append(self.relit)
        self.box = styled(widgets.VBox([*strips, self.controls], layout=widgets.Layout(margin="0", width=f"{width}px")),
                          "matview-row")
        self.drag = Event(source=self.image, watched_events=["mousemove", "wheel"], prevent_default_action=True,
                          throttle_or_debounce="throttle", wait=POINTER_THROTTLE_MS)
        self.press = Event(source=self.image, watched_events=["mousedown", "dblclick"], prevent_default_action=True)
        self.drag.on_dom_event(lambda event: self._pointer(event, on_pointer))
        self.press.on_dom_event(lambda event: self._pointer(event, on_pointer))
        self.shown_key: Any = None
        self.shown_tiles: list[np.ndarray] = []

    @property
    def seeds(self) -> list[int]:
        return [view.card.seed for view in self.cards]

    def _pointer(self, event: dict, on_pointer: Callable[[dict, int, float, float], None]) -> None:
        width, height = event.get("boundingRectWidth") or 1, event.get("boundingRectHeight") or 1
        x = float(np.clip(event.get("relativeX", 0) / width, 0.0, 1.0 - 1e-9)) * len(self.cards)
        index = int(x)
        v = float(np.clip(event.get("relativeY", 0) / height, 0.0, 1.0))
        if event.get("type") == "dblclick":
            if self._on_open is not None:
                self._on_open(self.seeds[index])
            return
        if event.get("type") == "mousedown" and self._on_press is not None:
            self._on_press(self.seeds[index])
        on_pointer(event, index, x - index, v)

    def _relit_pointer(self, event: dict, on_pointer: Callable[[dict, int, float, float], None]) -> None:
        index = min(max(int(event.get("tile", 0)), 0), len(self.cards) - 1)
        u, v = float(np.clip(event.get("u", 0.0), 0.0, 1.0)), float(np.clip(event.get("v", 0.0), 0.0, 1.0))
        kind = event.get("kind")
        if kind == "dblclick":
            if self._on_open is not None:
                self._on_open(self.seeds[index])
            return
        if kind == "mousedown" and self._on_press is not None:
            self._on_press(self.seeds[index])
        on_pointer({"type": kind, "buttons": 1, "deltaY": event.get("deltaY", 0)}, index, u, v)

    def show(self, tiles: list[np.ndarray], key: Any) -> None:
        """Send the strip of `tiles` ((S, S, 3) uint8 each, in card order) as one image."""
        self.image.value = imaging.data_url(np.concatenate(tiles, axis=1))
        self.shown_key, self.shown_tiles = key, tiles

    def show_relit(self, maps: list[np.ndarray | None], picked: int, key: Any) -> None:
        """Send the cards' maps ((10, S, S) each, None before a card's first step) to the
        browser-relit strip; `picked`: the index of the picked card in the row, or -1."""
        self.relit.show(maps, picked)
        self.relit_key = key

    def use_relit(self, relit: bool) -> None:
        """Show the browser-relit strip (True) or the kernel's strip image."""
        if self.relit is None:
            return
        self.image.layout.display = "none" if relit else None
        self.relit.layout.display = None if relit else "none"

    def close(self) -> None:
        for widget in (self.drag, self.press, self.image, self.controls, self.box, self.relit):
            if widget is not None:
                widget.close()
