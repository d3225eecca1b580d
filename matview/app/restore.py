"""Runs of earlier pages, shown again (`matview.app.runs`): `RestoredRuns`, a part of
`matview.app.state.ExplorerState`, finds the newest run of the current photo and variant on
disk and shows it finished (cards, ranks and pick as they were), or follows it while another
kernel still samples it."""

from __future__ import annotations

import datetime
import threading
from pathlib import Path

import numpy as np
from traitlets import HasTraits

from matview.app import runs
from matview.app.replicates import PartialResult, ReplicateCard

FOLLOW_POLL_S = 0.5  # how often a page reads the run another page's kernel samples


class RestoredRuns(HasTraits):
    """Restoring and following runs. A part of `ExplorerState`: it uses the state's lock, run id,
    cards, log, `_rank_cancelled` (the sampling run's) and the pick bookkeeping of `Picks`."""

    def _restore_last_run(self) -> None:
        """Show the newest run of the current photo and variant on disk: a page reloaded, a
        notebook reopened or a new Voilà page finds the run its earlier page made, finished
        (the cards, ranks and pick as they were) or still sampling in another kernel (followed)."""
        try:
            record = runs.latest_run(self.workdir, list(self.photos), self.variant)
        except Exception as error:
            self.log_message(f"reading the earlier runs failed: {type(error).__name__}: {error}")
            return
        if record is None:
            return
        with self._lock:
            self._run_id += 1
            run_id = self._run_id
            self._run_folder = record["folder"]
            self._run_settings = dict(record.get("settings") or {})
            seeds, steps = [int(seed) for seed in record["seeds"]], int(record.get("steps", 1))
            self.cards = [ReplicateCard(seed=seed, steps=steps) for seed in seeds]
        cards = {card.seed: card for card in self.cards}
        self._show_progress(record, cards, {})
        if record.get("status") == "running" and runs.owner_alive(record):
            stop = threading.Event()
            with self._lock:
                self._following = stop
                self.running = True
                self.status = f"following the run started {_clock(record)} in another page (this page may cancel it)"
                self._thread = threading.Thread(target=self._follow, args=(run_id, record, cards, stop),
                                                name="matview-follow", daemon=True)
                thread = self._thread
            self.log_message(f"following the run in {record['folder']}, started {_clock(record)} in another page")
            thread.start()
        else:
            self._show_finished(run_id, record, cards)

    def _stop_following(self) -> None:
        if self._following is not None:
            self._following.set()
            self._following = None

    def _follow(self, run_id: int, record: dict, cards: dict[int, "ReplicateCard"], stop: threading.Event) -> None:
        """Poll a run another kernel samples until it ends, showing its progress in these cards."""
        seen: dict = {}
        while not stop.wait(FOLLOW_POLL_S):
            latest = runs.read_run(record["folder"])
            if latest is None:
                continue
            record = latest
            if run_id != self._run_id:
                return
            self._show_progress(record, cards, seen)
            if record.get("status") != "running":
                break
            if not runs.owner_alive(record):
                record["status"] = "interrupted"
                break
        else:
            return  # stopped: another run or input took over
        with self._lock:
            if run_id != self._run_id:
                return
            self._following = None
            self.running = False
        self._show_finished(run_id, record, cards)

    def _show_progress(self, record: dict, cards: dict[int, "ReplicateCard"], seen: dict) -> None:
        """Cards' maps and steps from a run's files (maps only when the file changed)."""
        path = Path(record["folder"]) / runs.MAPS_FILE
        try:
            stamp = path.stat().st_mtime_ns
        except OSError:
            stamp = None
        with_maps = {int(seed) for seed in record.get("with_maps", [])}
        maps = runs.read_maps(record) if stamp is not None and stamp != seen.get("maps") and with_maps else None
        if maps is not None:
            seen["maps"] = stamp
        steps = record.get("step", {})
        for index, seed in enumerate(int(s) for s in record["seeds"]):
            card = cards.get(seed)
            if card is None:
                continue
            with card.hold_trait_notifications():
                card.step = int(steps.get(str(seed), card.step))
                card.progress = min(1.0, card.step / max(card.steps, 1))
                if maps is not None and seed in with_maps and index < len(maps):
                    card.set_maps(maps[index])  # written clean (float16 while running)
        with self.hold_trait_notifications():
            self.overall_progress = float(record.get("overall_progress") or 0.0)
            self.seconds_left = record.get("seconds_left") if record.get("status") == "running" else None

    def _show_finished(self, run_id: int, record: dict, cards: dict[int, "ReplicateCard"]) -> None:
        """A finished (or interrupted) run in the cards: ranked ones may be picked, the pick shown."""
        self._show_progress(record, cards, {})
        status, seeds = record.get("status"), [int(seed) for seed in record["seeds"]]
        if status not in runs.FINAL:
            status = "interrupted"  # "running" in a kernel that is gone
        ranking = record.get("ranking")
        complete = all(cards[seed].maps is not None for seed in seeds)
        result = None
        if ranking and complete and len(ranking.get("ranks", [])) == len(seeds):
            features = ranking.get("features") or {}
            result = PartialResult(replicates=np.stack([cards[seed].maps for seed in seeds]), seeds=seeds,
                                   render_errors=np.asarray(ranking["render_errors"], dtype=np.float32),
                                   ranks=np.asarray(ranking["ranks"], dtype=np.int64), features=features,
                                   cancelled=status != "done")
            for index, seed in enumerate(seeds):
                with cards[seed].hold_trait_notifications():
                    cards[seed].features = {name: float(values[index]) for name, values in features.items()}
                    cards[seed].render_error = float(ranking["render_errors"][index])
                    cards[seed].rank = int(ranking["ranks"][index])
                    cards[seed].done = status == "done"
                    if status == "done":
                        cards[seed].step, cards[seed].progress = cards[seed].steps, 1.0
                    cards[seed].pickable = True
        where = f"the run of {_clock(record)} ({Path(record['folder']).name})"
        with self._lock:
            if run_id != self._run_id:
                return
            self.result = result
            self.status = status
            if status == "done":
                self.overall_progress = 1.0
            if status == "error":
                self.error = str(record.get("message") or "the run failed")
        self.log_message(f"{where} is shown again: {record.get('message') or status}")
        if result is None and complete and status != "error":  # a kernel that died or was culled mid-run
            settings = record.get("settings") or {}
            photos = [Path(p) for p in settings.get("inputs", self.photos)]
            threading.Thread(target=self._rank_cancelled, args=(run_id, cards, photos), daemon=True,
                             kwargs=dict(camera_distance=settings.get("camera_distance"), status=status),
                             name="matview-rank-restored").start()
            return
        pick = runs.read_pick(record) if result is not None else None
        if pick and pick.get("session_path") == str(self.session_path) and pick.get("seed") in cards:
            with self._lock:
                if run_id != self._run_id:
                    return
                self._recorded, self._recorded_path = (result, int(pick["capture_id"])), str(self.session_path)
                self._active_pick = int(pick["pick_id"])
                for card in cards.values():
                    card.picked = card.seed == pick["seed"]
                self.selection = int(pick["seed"])
                self.last_pick = dict(pick.get("record") or {})


def _clock(record: dict) -> str:
    """When a run started, as the page's clock shows it (HH:MM:SS)."""
    try:
        return datetime.datetime.fromisoformat(record["started"]).astimezone().strftime("%H:%M:%S")
    except (KeyError, TypeError, ValueError):
        return "earlier"
