"""The capture folder: `OUT/seed-NNNN/` (MatFusion layout) per replicate and `OUT/ranking.json`,
written as one atomic replacement of OUT (`write_capture`) after the checks that refuse a folder
it must not replace (`check_capture_output`); batch capture (`matview.capture.batch`) reads the
same names."""

from __future__ import annotations

import json
import os
import re
import shutil
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from matview.core.io import MaterialError, atomic_path, check_replaceable_folder, check_writable, remove_stale_temporaries, write_text_atomic
from matview.core.materials import check_replaceable, foreign_files, save_material

RANKING_FILE = "ranking.json"


def seed_folder_name(seed: int) -> str:
    """Folder of a replicate in a capture output: seed-0007."""
    return f"seed-{int(seed):04d}"


def write_capture(result: Any, out: str | os.PathLike, *, format: str = "png") -> Path:
    """Write a `CaptureResult`'s `OUT/seed-NNNN/` (MatFusion layout) per replicate and `OUT/ranking.json` as one
    atomic replacement of OUT: the new capture is written into a temporary sibling folder that
    then takes OUT's place in one exchange, so OUT always holds either the earlier capture or
    this one, whole. Everything else in OUT is carried over (hard links): the user's files and
    folders, and the earlier capture's seed folders that hold files of the user's. The earlier
    capture's other seed folders and ranking go. Refusals (`check_capture_output`) come before
    anything is written. Returns OUT."""
    out = check_capture_output(out, result.seeds)
    earlier = _earlier_seed_folders(out)
    current = {seed_folder_name(seed) for seed in result.seeds}
    with atomic_path(out, folder=True) as staging:
        for seed, maps in zip(result.seeds, result.replicates):
            save_material(maps, staging / seed_folder_name(seed), format=format)
        write_text_atomic(staging / RANKING_FILE, json.dumps(result.ranking(), indent=2) + "\n")
        for entry in sorted(out.iterdir()) if out.is_dir() else []:
            replaced = entry.name in (RANKING_FILE, *current) or _CAPTURE_TEMPORARY.match(entry.name)
            dropped = entry.name in earlier and entry.is_dir() and not entry.is_symlink() and not foreign_files(entry)
            if not replaced and not dropped:
                _link_copy(entry, staging / entry.name)
    result.out = out
    return out


# Temporaries of seed folders and rankings (this version's and earlier ones'), never carried over.
_CAPTURE_TEMPORARY = re.compile(r"^\.(seed-\d+|ranking)\.(.*\.)?(tmp|old)")


def check_capture_output(out: str | os.PathLike, seeds: Sequence[int]) -> Path:
    """The folder a capture of `seeds` will replace, checked before any work. MaterialError
    naming the problem if OUT is a file or lies under one, its parent cannot be written (a
    read-only disk, no permission), it is the working folder or holds it or a mount point, it holds a ranking.json that is not matview's, or one of
    this capture's seed folders holds other files. Clears what killed captures left behind.
    Returns OUT with symlinks resolved."""
    out = check_replaceable_folder(check_writable(os.path.realpath(out), folder=True))
    if out.is_dir():
        remove_stale_temporaries(out)
        _earlier_seed_folders(out)
        for seed in seeds:
            check_replaceable(out / seed_folder_name(seed))
    return out


RANKING_KEYS = {"seed", "render_error", "rank"}
OPTIONAL_RANKING_KEYS = {"features", "seams", "baked_light"}  # per replicate: what rankers choose by; tileable seams; baked light


def _earlier_seed_folders(out: Path) -> set[str]:
    """The seed folder names the ranking.json in OUT lists (none if OUT has none); MaterialError
    if that file is not a matview ranking, so it is never overwritten."""
    path = out / RANKING_FILE
    if not path.exists() and not path.is_symlink():
        return set()
    try:
        rows = json.loads(path.read_text(encoding="utf-8"))
        ours = isinstance(rows, list) and all(
            isinstance(row, dict) and RANKING_KEYS <= set(row) <= RANKING_KEYS | OPTIONAL_RANKING_KEYS
            and isinstance(row["seed"], int) and row["seed"] >= 0 for row in rows)
    except (OSError, ValueError, RecursionError):
        ours = False
    if not ours:
        raise MaterialError(f"{path}: not a matview ranking (a list of {{seed, render_error, rank}}); refusing to "
                            "overwrite it: move it away or choose another output folder (-o)")
    return {seed_folder_name(row["seed"]) for row in rows}


def _link_copy(source: Path, target: Path) -> None:
    """Hard-link `source` (a file, a symlink or a folder tree) at `target`, copying where a
    link cannot be made."""
    if source.is_symlink():
        os.symlink(os.readlink(source), target)
    elif source.is_dir():
        shutil.copytree(source, target, symlinks=True, copy_function=_link_or_copy)
    else:
        _link_or_copy(source, target)


def _link_or_copy(source: str | os.PathLike, target: str | os.PathLike) -> None:
    try:
        os.link(source, target)
    except OSError:
        shutil.copy2(source, target)
