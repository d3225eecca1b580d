"""The explorer's panels that report (ipywidgets), each bound to an `ExplorerState`: the pick
bar (the export and its download), the agreement of the picks with the ranking, the log and the
help with the keyboard shortcuts."""

from __future__ import annotations

import html
from pathlib import Path
from typing import Callable

import ipywidgets as widgets

from matview.app.cards import styled
from matview.app.download import DownloadLink


class PickPanel:
    """The last pick: where it was exported, and its zip as a download through the widget (no
    file server needed; Voilà serves none). `on_change()`: the pick changed (the cards redraw)."""

    def __init__(self, state, on_change: Callable[[], None]):
        self.state = state
        self._on_change = on_change
        self.summary = styled(widgets.HTML(), "matview-pick-summary")
        self.download = styled(DownloadLink(), "matview-download-link")
        self.box = styled(widgets.HBox([self.summary, self.download], layout=widgets.Layout(display="none")),
                          "matview-pick-info")
        state.observe(self.update, names="last_pick")

    def refresh(self) -> None:
        self.update()

    def update(self, change=None) -> None:
        pick = self.state.last_pick
        if not pick:
            self.summary.value = ""
            self.download.path = ""
            self.box.layout.display = "none"
            self._on_change()
            return
        folder = Path(pick["folder"])
        replaced = f" (replaces pick {pick['replaced_pick_id']})" if pick.get("replaced_pick_id") else ""
        self.summary.value = (f"<div class='matview-picked-summary'><span class='matview-picked-badge'>✓ picked</span> "
                              f"seed {pick['chosen_seed']}{replaced}: exported to <code>{html.escape(str(folder))}</code>"
                              f"{' ·' if pick.get('archive') else ''}</div>")
        self.download.path = pick.get("archive", "")
        self.box.layout.display = ""
        self._on_change()


class StatsPanel:
    """How often the picks in the session database agreed with the ranking (and each ranker)."""

    def __init__(self, state):
        self.state = state
        self.stats = styled(widgets.HTML(), "matview-stats")
        self.refresh_button = styled(widgets.Button(description="Refresh", icon="refresh",
                                                    tooltip="read the session database again"), "matview-stats-refresh")
        self.box = widgets.VBox([widgets.HBox([widgets.HTML("<b>agreement with the ranking</b>"), self.refresh_button]),
                                 self.stats])
        self.refresh_button.on_click(lambda _: self.refresh())

    def refresh(self) -> None:
        if not Path(self.state.session_path).is_file():
            self.stats.value = "<i>no picks recorded yet</i>"
            return
        try:
            stats = self.state.stats()
        except Exception:  # already in the log (ExplorerState.stats logs its errors)
            return
        self.stats.value = _stats_html(stats)


class LogPanel:
    """The state's log, newest line first."""

    def __init__(self, state):
        self.state = state
        self.area = styled(widgets.Textarea(disabled=True, layout=widgets.Layout(width="100%", height="90px")),
                           "matview-log")
        self.box = widgets.VBox([widgets.HTML("<b>log</b>"), self.area])
        state.observe(self.refresh, names="log")

    def refresh(self, change=None) -> None:
        self.area.value = "\n".join(reversed(self.state.log))


class HelpPanel:
    """What the explorer does and its keyboard shortcuts, behind a toggle."""

    def __init__(self):
        self.button = styled(widgets.ToggleButton(description="Help", icon="question",
                                                  tooltip="what the explorer does and its keyboard shortcuts (?)"),
                             "matview-help-toggle")
        self.panel = styled(widgets.HTML(HELP, layout=widgets.Layout(display="none")), "matview-help")
        self.box = widgets.VBox([self.button, self.panel])
        self.button.observe(lambda change: setattr(self.panel.layout, "display", "" if change.new else "none"),
                            names="value")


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
