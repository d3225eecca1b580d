"""The explorer's card grid (ipywidgets), bound to an `ExplorerState` like the other panels: one
`matview.app.cards.CardView` per seed, in `CardRow`s of `columns` cards in the state's sort
order. It keeps the views of the last run for the next (same seed first), builds the first
run's before its Sample, follows the keyboard focus and says what each card's image shows
(`shown_tile`, `images_ready`); the images themselves come from `matview.app.card_frames`."""

from __future__ import annotations

import threading
from typing import Callable

import ipywidgets as widgets
import numpy as np

from matview.app.cards import CardRow, CardView, styled
from matview.app.replicates import ReplicateCard

CLOSE_DELAY_S = 5.0  # replaced widgets close later: the browser may still send them events


class CardGrid:
    """The cards in `box` (rows of `columns`). `views` ({seed: CardView}) and `rows` (the
    `CardRow`s shown) change together under `lock`, which the frame thread takes too.
    `on_pick(seed)` (a card's Pick), `on_pointer(event, index, u, v)` (a drag on a row's image),
    `on_card_changed(change)` (a card's maps or rank), `on_rebuilt()` (the cards of a new run),
    `on_redraw()` (the images are out of date) and `on_relit_error(message)` (a row's browser
    relighting failed) are the explorer's. `browser_relight`: rows are made with a canvas."""

    def __init__(self, state, *, columns: int, browser_relight: bool, on_pick: Callable[[int], None],
                 on_pointer: Callable, on_card_changed: Callable, on_rebuilt: Callable[[], None],
                 on_redraw: Callable[[], None], on_relit_error: Callable[[str], None]):
        self.state = state
        self.columns = int(columns)
        self.browser_relight = bool(browser_relight)
        self._on_pick, self._on_pointer, self._on_card_changed = on_pick, on_pointer, on_card_changed
        self._on_rebuilt, self._on_redraw, self._on_relit_error = on_rebuilt, on_redraw, on_relit_error
        self.views: dict[int, CardView] = {}
        self.rows: list[CardRow] = []
        self.lock = threading.RLock()
        self.box = styled(widgets.VBox(), "matview-grid", "matview-rows")

    def bind(self) -> None:
        """Follow the state's focus, cards and sort order."""
        self.state.observe(self.focus_changed, names="focus")
        self.state.observe(self.rebuild, names="cards")
        self.state.observe(self.layout_rows, names="sort_order")

    def prebuild(self) -> None:
        """Build the first run's card widgets (and browser-relit rows) before its Sample, hidden:
        the page creates them now, not while the first estimates arrive (measured: the first row
        drew 0.59-0.76 s after the click, the kernel's first estimate was ready at 0.31-0.67 s).
        The run binds its cards to these views by seed (`rebuild`)."""
        state = self.state
        seeds = range(state.first_seed, state.first_seed + state.num_seeds)
        with self.lock:
            self.views = {seed: self._new_view(ReplicateCard(seed=seed, steps=state.steps)) for seed in seeds}
            self.box.layout.display = "none"
            self.layout_rows()

    def _new_view(self, card: ReplicateCard) -> CardView:
        card.observe(self._card_changed, names=["version", "rank"])
        return CardView(card, self._on_pick, self.error_label, self.open_compare)

    def rebuild(self, change=None) -> None:
        """Views for the state's cards: the widgets of the last run show the new one."""
        if self.state.cards:
            self.box.layout.display = ""
        with self.lock:
            old = dict(self.views)
            for view in old.values():
                view.card.unobserve(self._card_changed, names=["version", "rank"])
            seeds = {card.seed for card in self.state.cards}
            spare = [view for seed, view in old.items() if seed not in seeds]
            views = {}
            for card in self.state.cards:  # the widgets of the last run show the new one (same seed first)
                view = old.pop(card.seed, None) or (spare.pop(0) if spare else None)
                if view is None:
                    view = self._new_view(card)
                else:
                    view.bind(card)
                    card.observe(self._card_changed, names=["version", "rank"])
                views[card.seed] = view
            self.views = views
            self.invalidate()
            self.layout_rows()
            self.close_later(spare)
        self.focus_changed()
        self._on_rebuilt()

    def layout_rows(self, change=None) -> None:
        """Rows of `columns` cards in the state's sort order (rebuilt when the order or the card
        views change; a view rebound to another run's card stays in its row)."""
        with self.lock:
            cards = self.state.ordered_cards() or [view.card for view in self.views.values()]  # or prebuilt
            ordered = [self.views[c.seed] for c in cards if c.seed in self.views]
            chunks = [ordered[i:i + self.columns] for i in range(0, len(ordered), self.columns)]
            if [row.cards for row in self.rows] == chunks:
                return
            old = self.rows
            self.rows = [CardRow(chunk, self._on_pointer, self.open_compare, self.set_focus,
                                 browser_relight=self.browser_relight, on_error=self._on_relit_error)
                         for chunk in chunks]
            self.box.children = [row.box for row in self.rows]
            self.close_later(old)
        self._on_redraw()

    def invalidate(self) -> None:
        """Every row's image is out of date (drawn again on the next frame)."""
        with self.lock:
            for row in self.rows:
                row.shown_key = None

    def set_browser_relight(self, value: bool) -> None:
        """Rows with a canvas (the browser relights them) or without; rows made without one are
        made again."""
        self.browser_relight = bool(value)
        with self.lock:
            if self.browser_relight and any(row.relit is None for row in self.rows):
                old, self.rows = self.rows, []  # rows made without a canvas: make them again
                self.layout_rows()
                self.close_later(old)
            self.invalidate()

    def set_focus(self, seed: int) -> None:
        self.state.focus = seed

    def open_compare(self, seed: int) -> None:
        self.state.focus = seed
        self.state.compare_seed = seed

    def focus_changed(self, change=None) -> None:
        with self.lock:
            for seed, view in self.views.items():
                view.set_focused(seed == self.state.focus)

    def error_label(self, card: ReplicateCard) -> tuple[str, float | None]:
        """A card's render-error text (digits that tell the cards apart) and its place between
        the lowest (0) and highest (1) error of the cards."""
        labels = self.state.card_labels()
        errors = [c.render_error for c in self.state.cards if c.render_error is not None]
        if card.render_error is None or len(errors) < 2 or max(errors) == min(errors):
            return labels.get(card.seed, ""), None
        return labels.get(card.seed, ""), (card.render_error - min(errors)) / (max(errors) - min(errors))

    def _card_changed(self, change) -> None:
        if change.name == "rank":
            self.layout_rows()
            with self.lock:
                views = list(self.views.values())
            for view in views:  # the digits and bars depend on every card's error
                view._update()
        self._on_card_changed(change)

    def close_later(self, items) -> None:
        """Close replaced rows or card views after CLOSE_DELAY_S: closing at once made JupyterLab
        log "No such comm" for the events and updates still on their way."""
        items = list(items)
        if items:
            timer = threading.Timer(CLOSE_DELAY_S, lambda: [item.close() for item in items])
            timer.daemon = True
            timer.start()

    def shown_tile(self, seed: int) -> np.ndarray:
        """(S, S, 3) uint8: the image the browser was last sent for the card of `seed`."""
        with self.lock:
            for row in self.rows:
                if seed in row.seeds and row.shown_tiles:
                    return row.shown_tiles[row.seeds.index(seed)]
        raise ValueError(f"no image has been sent for seed {seed} yet")

    def images_ready(self) -> bool:
        """True once every card's image shows its maps (not the placeholder of a card still waiting);
        relit by the browser: once every card's maps went to the page."""
        with self.lock:
            if self.browser_relight and self.state.display == "relit":
                return bool(self.rows) and all(row.relit_key is not None and None not in row.relit_key
                                               for row in self.rows)
            return bool(self.rows) and all(row.shown_key is not None and "placeholder" not in row.shown_key
                                           for row in self.rows)

    def close(self) -> None:
        self.state.unobserve(self.focus_changed, names="focus")
        self.state.unobserve(self.rebuild, names="cards")
        self.state.unobserve(self.layout_rows, names="sort_order")
        with self.lock:
            for row in self.rows:
                row.close()
            for view in self.views.values():
                view.close()
            self.views, self.rows = {}, []
