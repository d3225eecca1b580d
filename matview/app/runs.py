"""The explorer's runs on disk, so a page opened later finds them (no widgets, no torch).

Every Sample writes its run into `WORKDIR/matview-explorer-runs/RUN/` as it goes:

- `run.json`: the inputs and settings, the seeds, each seed's step, the overall progress, the
  owner (host and process id), `status` ("running", then "done", "cancelled", "error") and,
  once ranked, each replicate's render error, rank and features;
- `maps.npy`: (N, 10, H, W) the cards' current maps in seed order (float16 while running, at
  most every `WRITE_EVERY_S` and rarer when a write is slow, so writing costs the run at most
  `WRITE_SHARE` of its time; the final replicates float32), `run.json` saying which seeds have maps;
- `pick.json`: the pick made of it (the session database's ids and the export), if any;
- `cancel`: written by another page to stop the run; the owner checks it at every step.

Each file is replaced atomically. A closed tab's kernel keeps sampling and writing; the page
opened next (a reload, a reopened notebook, another Voilà page: a new kernel) reads the newest
run of its photo: a finished one comes back as it was (cards, ranks, the pick), a running one is
followed until it ends (its Cancel writes `cancel`), one whose owner died comes back as
interrupted. Only the newest `KEEP_RUNS` runs are kept.
"""

from __future__ import annotations

import datetime
import json
import math
import os
import secrets
import shutil
import socket
import time
from pathlib import Path

import numpy as np

RUNS_FOLDER = "matview-explorer-runs"
RUN_FILE = "run.json"
MAPS_FILE = "maps.npy"
PICK_FILE = "pick.json"
CANCEL_FILE = "cancel"
KEEP_RUNS = 3
WRITE_EVERY_S = 1.0  # the running maps reach the disk at most this often (the final maps always)
WRITE_SHARE = 0.1  # at most this share of the run's time goes to writing its running maps
FINAL = ("done", "cancelled", "error", "interrupted")


def _now() -> str:
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="milliseconds")


def _write_json(path: Path, data: dict) -> None:
    from matview.core.io import write_text_atomic

    write_text_atomic(path, json.dumps(data, indent=1) + "\n")


def _write_maps(path: Path, maps: np.ndarray) -> None:
    from matview.core.io import atomic_path

    with atomic_path(path) as temporary, open(temporary, "wb") as handle:
        np.save(handle, maps)


class RunWriter:
    """The run a Sample is making, written by the kernel that samples it."""

    def __init__(self, workdir: str | os.PathLike, *, settings: dict, seeds: list[int], steps: int,
                 photos: list[str], variant: str):
        root = Path(workdir) / RUNS_FOLDER
        stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
        self.folder = root / f"run-{stamp}-{os.getpid()}-{secrets.token_hex(3)}"
        self.folder.mkdir(parents=True)
        self.seeds = [int(seed) for seed in seeds]
        self.record = {"version": 1, "status": "running", "started": _now(), "updated": _now(),
                       "owner": {"host": socket.gethostname(), "pid": os.getpid()},
                       "photos": [str(p) for p in photos], "variant": variant, "settings": settings,
                       "seeds": self.seeds, "steps": int(steps), "step": {str(s): 0 for s in self.seeds},
                       "with_maps": [], "overall_progress": 0.0, "seconds_left": None}
        self._written = -math.inf
        self._interval = WRITE_EVERY_S
        _write_json(self.folder / RUN_FILE, self.record)
        prune(root, keep=KEEP_RUNS, current=self.folder)

    def cancel_requested(self) -> bool:
        return (self.folder / CANCEL_FILE).exists()

    def update(self, maps: dict[int, np.ndarray | None], step: dict[int, int], overall: float,
               seconds_left: float | None, *, force: bool = False) -> bool:
        """Write the cards' current maps and progress, at most every WRITE_EVERY_S unless `force`;
        True if written."""
        now = time.monotonic()
        if not force and now - self._written < self._interval:
            return False
        with_maps = [seed for seed in self.seeds if maps.get(seed) is not None]
        if with_maps:
            shape = maps[with_maps[0]].shape
            stack = np.zeros((len(self.seeds), *shape), dtype=np.float16)
            for index, seed in enumerate(self.seeds):
                if maps.get(seed) is not None:
                    stack[index] = maps[seed]
            _write_maps(self.folder / MAPS_FILE, stack)
        self.record.update(updated=_now(), with_maps=with_maps, step={str(s): int(step.get(s, 0)) for s in self.seeds},
                           overall_progress=float(overall), seconds_left=seconds_left)
        _write_json(self.folder / RUN_FILE, self.record)
        self._written = time.monotonic()
        self._interval = max(WRITE_EVERY_S, (self._written - now) / WRITE_SHARE)
        return True

    def finish(self, status: str, message: str, *, maps: np.ndarray | None = None, render_errors=None, ranks=None,
               features: dict | None = None, step: dict[int, int] | None = None) -> None:
        """The run's end: `maps` (N, 10, H, W) in seed order and, when ranked, its ranking."""
        if maps is not None:
            _write_maps(self.folder / MAPS_FILE, np.asarray(maps, dtype=np.float32))
            self.record["with_maps"] = list(self.seeds)
        if step is not None:
            self.record["step"] = {str(s): int(step.get(s, 0)) for s in self.seeds}
        if render_errors is not None and ranks is not None:
            self.record["ranking"] = {"render_errors": [float(e) for e in np.asarray(render_errors).reshape(-1)],
                                      "ranks": [int(r) for r in np.asarray(ranks).reshape(-1)],
                                      "features": {name: [float(v) for v in values] for name, values in (features or {}).items()}}
        self.record.update(status=status, message=message, updated=_now(), seconds_left=None,
                           finished=_now())
        if status == "done":
            self.record["overall_progress"] = 1.0
        _write_json(self.folder / RUN_FILE, self.record)


def read_run(folder: str | os.PathLike) -> dict | None:
    """A run's `run.json` (with "folder" added), None if it cannot be read."""
    folder = Path(folder)
    try:
        record = json.loads((folder / RUN_FILE).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if not isinstance(record, dict) or record.get("version") != 1 or not isinstance(record.get("seeds"), list):
        return None
    record["folder"] = str(folder)
    return record


def read_maps(record: dict) -> np.ndarray | None:
    """(N, 10, H, W) float32 maps of a run (rows of seeds without maps are zero), None if none."""
    try:
        return np.load(Path(record["folder"]) / MAPS_FILE, allow_pickle=False).astype(np.float32)
    except (OSError, ValueError):
        return None


def runs(workdir: str | os.PathLike) -> list[dict]:
    """The readable runs of `workdir`, newest first."""
    root = Path(workdir) / RUNS_FOLDER
    if not root.is_dir():
        return []
    found = [record for folder in root.iterdir() if folder.is_dir() and not folder.name.startswith(".")
             if (record := read_run(folder)) is not None]
    return sorted(found, key=lambda record: (record.get("started", ""), record["folder"]), reverse=True)


def owner_alive(record: dict) -> bool:
    """Whether the process that samples a "running" run still runs (a run of another host: trusted)."""
    owner = record.get("owner") or {}
    if owner.get("host") != socket.gethostname():
        return True
    try:
        os.kill(int(owner.get("pid")), 0)
    except ProcessLookupError:
        return False
    except (PermissionError, TypeError, ValueError, OverflowError):
        return True
    return True


def latest_run(workdir: str | os.PathLike, photos: list[str], variant: str) -> dict | None:
    """The newest run of these photos and variant (None if there is none): what a new page shows."""
    wanted = [str(Path(p).resolve()) for p in photos]
    for record in runs(workdir):
        inputs = (record.get("settings") or {}).get("inputs")
        if inputs == wanted and record.get("variant") == variant:
            return record
    return None


def request_cancel(folder: str | os.PathLike) -> None:
    """Ask the kernel that samples the run in `folder` to stop after its current step."""
    (Path(folder) / CANCEL_FILE).write_text(_now() + "\n", encoding="utf-8")


def write_pick(folder: str | os.PathLike, pick: dict | None) -> None:
    """Record the run's current pick (None: withdrawn)."""
    path = Path(folder) / PICK_FILE
    if pick is None:
        path.unlink(missing_ok=True)
    else:
        _write_json(path, pick)


def read_pick(record: dict) -> dict | None:
    try:
        pick = json.loads((Path(record["folder"]) / PICK_FILE).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return pick if isinstance(pick, dict) else None


def prune(root: Path, *, keep: int, current: Path | None = None) -> None:
    """Delete all but the newest `keep` runs under `root` (never one whose owner still samples)."""
    for record in runs(root.parent)[keep:]:
        folder = Path(record["folder"])
        if folder == current or (record.get("status") == "running" and owner_alive(record)):
            continue
        shutil.rmtree(folder, ignore_errors=True)
