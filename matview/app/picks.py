"""The explorer's picks, with no widgets: `Picks`, a part of `matview.app.state.ExplorerState`,
records the chosen replicate of a capture in the session database (`matview.sessions`),
withdraws it, exports the chosen maps and reads the database's statistics."""

from __future__ import annotations

import datetime
import re
from pathlib import Path
from typing import Any

import numpy as np
from traitlets import Dict, Enum, HasTraits, Unicode

from matview.app import runs
from matview.app.replicates import to_numpy

DEFAULT_SESSION_FILE = "matview-session.sqlite"
DEFAULT_EXPORT_FOLDER = "matview-exports"
# what a pick exports besides the MatFusion-layout maps: a glTF or MaterialX document beside them,
# or a texture set of `matview.core.export_presets` in a subfolder named after the preset
EXPORT_FORMATS = ("gltf", "materialx", "polyhaven", "ambientcg", "unreal", "unity", "blender")


class Picks(HasTraits):
    """Picks and exports. A part of `ExplorerState`: it uses the state's lock, log, cards,
    `result`, `running`, the run's settings (`_run_settings`) and run folder (`_run_folder`)."""

    session_path = Unicode(help="SQLite session database; default: ./matview-session.sqlite")
    export_dir = Unicode(help="picked materials go here; default: ./matview-exports")
    export_format = Enum(EXPORT_FORMATS, default_value="gltf")
    last_pick = Dict()

    def pick(self, seed: int) -> dict:
        """Record `seed` as the chosen replicate of the last capture in the session database
        (the capture with its input photos, settings and every replicate's seed, render error
        and rank, written once; then the pick) and export its maps. Returns what was recorded
        and where the maps went; errors also go to `log`."""
        with self.logged(f"pick of seed {seed}"):
            result = self.result
            if result is None or self.running:
                raise ValueError("nothing to pick yet: wait for sampling to finish (render errors and ranks come last)")
            seed = int(seed)
            replicates = self._replicates(result)
            if seed not in [r["seed"] for r in replicates]:
                raise ValueError(f"seed {seed} is not among the replicates {[r['seed'] for r in replicates]}")
            with self._lock:
                db = self._session_db()
                if self._recorded is None or self._recorded[0] is not result:
                    if self._session_id is None:
                        self._session_id = db.start_session()
                    capture_id = db.add_capture(self._session_id, replicates=replicates, **self._run_settings)
                    self._recorded = (result, capture_id)
                    self._active_pick = None
                capture_id = self._recorded[1]
                replaced = self._active_pick
                if replaced is not None:
                    db.record_unpick(replaced)
                pick_id = db.record_pick(capture_id, seed)
                self._active_pick = pick_id
            record = dict(self._run_settings, replicates=replicates, chosen_seed=seed,
                          session_path=str(self.session_path), session_id=self._session_id,
                          capture_id=capture_id, pick_id=pick_id, replaced_pick_id=replaced,
                          cancelled_run=bool((getattr(result, "settings", None) or {}).get("cancelled")),
                          timestamp=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"))
            record.update(self._export(self.card(seed).maps, record))
            for other in self.cards:
                other.picked = other.seed == seed
            self.selection = seed
            self.last_pick = record
            if self._run_folder is not None:  # a page opened later shows the pick too
                self._persisted("recording the pick in the run folder", runs.write_pick, self._run_folder, {
                    "seed": seed, "pick_id": pick_id, "capture_id": capture_id, "session_path": str(self.session_path),
                    "record": record})
        self.log_message(f"picked seed {seed}: recorded in {self.session_path}, exported to {record['folder']}"
                         + (f" (replaces pick {replaced})" if replaced is not None else ""))
        return record

    def unpick(self) -> int:
        """Withdraw the current pick: recorded as withdrawn in the session database (nothing is
        deleted; the export stays). Returns the withdrawn pick's id."""
        with self.logged("un-pick"), self._lock:
            if self._active_pick is None:
                raise ValueError("nothing is picked")
            withdrawn = self._active_pick
            self._session_db().record_unpick(withdrawn)
            self._active_pick = None
            for card in self.cards:
                card.picked = False
            self.selection = None
            self.last_pick = {}
            if self._run_folder is not None:
                self._persisted("recording the un-pick in the run folder", runs.write_pick, self._run_folder, None)
        self.log_message(f"pick {withdrawn} withdrawn")
        return withdrawn

    @staticmethod
    def _replicates(result: Any) -> list[dict]:
        errors = to_numpy(result.render_errors).reshape(-1)
        ranks = to_numpy(result.ranks).reshape(-1).astype(int)
        rows = [{"seed": int(s), "render_error": float(e), "rank": int(r)} for s, e, r in zip(result.seeds, errors, ranks)]
        features = getattr(result, "features", None)  # what a learned ranker fits on (matview.capture.selection)
        if features:
            for index, row in enumerate(rows):
                row["features"] = {name: float(values[index]) for name, values in features.items()}
        return rows

    def _session_db(self):
        """The open session database for `session_path` (reopened when the path changes)."""
        from matview.sessions import SessionDB

        if self._db is None or self._db_path != self.session_path:
            if self._db is not None:
                self.close_session()
            elif self._recorded is not None and self._recorded_path != self.session_path:
                self._recorded = None  # a restored run's capture is in another database
            Path(self.session_path).parent.mkdir(parents=True, exist_ok=True)
            self._db = SessionDB(self.session_path)
            self._db_path = self.session_path
        return self._db

    def close_session(self) -> None:
        """Close the session database (a later pick reopens it and starts a new session)."""
        with self._lock:
            if self._db is not None:
                self._db.close()
            self._db, self._db_path, self._session_id, self._recorded = None, None, None, None

    def _export(self, maps: np.ndarray, record: dict) -> dict:
        import torch

        from matview.core import export
        from matview.core.materials import save_material

        stem = Path(record["inputs"][0]).stem
        stamp = record["timestamp"].replace(":", "").replace("-", "").replace("+0000", "Z")
        name = f"{stem}-seed{record['chosen_seed']:04d}-{stamp}-pick{record['pick_id']}"
        folder = Path(self.export_dir) / name
        for number in range(2, 1000):  # another session database may have used the same pick id
            if not folder.exists():
                break
            folder = Path(self.export_dir) / f"{name}-{number}"
        svbrdf = torch.from_numpy(np.ascontiguousarray(maps))
        save_material(svbrdf, folder)
        if self.export_format == "gltf":
            target = export.export_gltf(svbrdf, folder / "material.gltf")
        elif self.export_format == "materialx":
            target = export.export_materialx(svbrdf, folder / "material.mtlx")
        else:
            from matview.core.export_presets import export_preset

            target = folder / self.export_format
            export_preset(svbrdf, target, re.sub(r"[^A-Za-z0-9_-]+", "_", stem).strip("_") or "material", self.export_format)
        return {"folder": str(folder), "export": str(target or ""), "archive": str(_zip_folder(folder))}
    def stats(self) -> dict:
        """Agreement of all picks in the session database with the render-error ranking
        (`SessionDB.stats().to_dict()`: overall and per variant) and, under "rankers", how
        often each ranker's first choice was the pick (`selection.ranker_agreement`)."""
        from matview.capture.selection import PairwiseRanker, ranker_agreement

        with self.logged("reading session statistics"), self._lock:
            db = self._session_db()
            learned = PairwiseRanker.load(self.ranker_file) if self.ranker_file else None
            return {**db.stats().to_dict(), "rankers": ranker_agreement(db.ranker_groups(), learned)}


def _zip_folder(folder: Path) -> Path:
    """`folder`.zip beside it (written atomically), for a download from the browser."""
    import zipfile

    from matview.core.io import atomic_path

    archive = folder.with_name(folder.name + ".zip")
    with atomic_path(archive) as temporary, zipfile.ZipFile(temporary, "w", zipfile.ZIP_DEFLATED) as handle:
        for path in sorted(folder.rglob("*")):
            if path.is_file():
                handle.write(path, f"{folder.name}/{path.relative_to(folder)}")
    return archive
