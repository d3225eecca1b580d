"""Batch capture: every photo of a folder (or a list) captured into OUT/NAME/, resumable and
sharded over processes.

Each photo's capture is the same as `matview capture PHOTO -o OUT/NAME` (the folder is
replaced in one step, so a killed run leaves whole captures only), followed by a record
`OUT/.records/NAME.json` (photo, seeds, chosen seed, its render error, seconds). A photo
whose record and ranking exist is complete and skipped, so rerunning the same command
resumes. Under `torchrun --nnodes N --nproc-per-node G` (or with RANK / WORLD_SIZE set) each
rank takes every WORLD_SIZE-th photo of the sorted list, on device cuda:LOCAL_RANK when
there are GPUs; every rank rewrites `OUT/summary.tsv` from all records when it finishes.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from tqdm.auto import tqdm

from matview.capture.pipeline import capture as capture_photos
from matview.core.io import MaterialError, check_plain_name, plain_file_name, write_text_atomic

PHOTO_EXTENSIONS = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".exr")
RECORDS = ".records"
SUMMARY = "summary.tsv"
RESERVED_NAMES = (RECORDS, SUMMARY)
SUMMARY_COLUMNS = ("name", "photo", "seeds", "chosen_seed", "render_error", "seconds")


@dataclass(frozen=True)
class Shard:
    """This process's part of a batch: rank r of world_size takes photos r, r + size, …"""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @classmethod
    def from_environment(cls) -> Shard:
        """RANK / WORLD_SIZE / LOCAL_RANK as torchrun sets them (0 / 1 / 0 without)."""
        try:
            rank, size, local = (int(os.environ.get(key, default)) for key, default in
                                 (("RANK", 0), ("WORLD_SIZE", 1), ("LOCAL_RANK", 0)))
        except ValueError as error:
            raise ValueError(f"RANK / WORLD_SIZE / LOCAL_RANK must be integers ({error})") from None
        if not 0 <= rank < size:
            raise ValueError(f"RANK={rank} must be in 0..WORLD_SIZE-1 (WORLD_SIZE={size})")
        return cls(rank, size, local)

    def take(self, photos: Sequence[Path]) -> list[Path]:
        return list(photos[self.rank::self.world_size])


def find_photos(source: str | os.PathLike) -> list[Path]:
    """The photos of a folder (its image files, sorted by name) or of a text file (one path per
    line, relative to the file's folder; blank lines and # comments skipped)."""
    source = Path(source)
    if source.is_dir():
        photos = sorted(p for p in source.iterdir() if p.is_file() and p.suffix.lower() in PHOTO_EXTENSIONS)
        if not photos:
            raise MaterialError(f"{source}: no photos (looked for {', '.join(PHOTO_EXTENSIONS)})")
    elif source.is_file():
        lines = [line.strip() for line in source.read_text().splitlines()]
        photos = [(source.parent / line) for line in lines if line and not line.startswith("#")]
        missing = [str(p) for p in photos if not p.is_file()]
        if missing:
            raise MaterialError(f"{source}: lists photos that do not exist: {', '.join(missing[:5])}"
                                + (f" and {len(missing) - 5} more" if len(missing) > 5 else ""))
        if not photos:
            raise MaterialError(f"{source}: lists no photos")
    else:
        raise MaterialError(f"{source}: no such folder or list file")
    capture_names(photos)  # refuses a list naming one photo twice
    return photos


def capture_names(photos: Sequence[Path]) -> dict[Path, str]:
    """Each photo's output folder name: its file name without the extension (with it, as in
    a-jpg, beside a photo of the same name in the same folder), or, where photos of different
    folders share that (e.g. material folders each holding photos/00.png), led by as many of its
    parent folders as tell them apart, joined by "-" (materialgan-book2-photos-00), made safe by
    `capture_name` (never ".", "..", hidden or the batch's own files). Depends only on the list, so
    rerunning the same command finds the same folders."""
    resolved = [Path(os.path.abspath(photo)) for photo in photos]
    duplicates = sorted({str(p) for p in resolved if resolved.count(p) > 1})
    if duplicates:
        raise MaterialError(f"{duplicates[0]} is listed more than once")
    siblings = [(photo.parent, photo.stem) for photo in resolved]
    base = {photo: photo.stem if siblings.count((photo.parent, photo.stem)) == 1  # a.jpg beside a.png: a-jpg, a-png
            else f"{photo.stem}-{photo.suffix.lstrip('.').lower()}" for photo in resolved}
    depth = {photo: 1 for photo in resolved}
    while True:
        names = {photo: capture_name("-".join([*photo.parent.parts[len(photo.parent.parts) - depth[photo] + 1:],
                                               base[photo]]))
                 for photo in resolved}
        clashes = {name for name in names.values() if list(names.values()).count(name) > 1}
        if not clashes:
            return {original: names[photo] for original, photo in zip(photos, resolved)}
        for photo in resolved:
            if names[photo] in clashes:
                if depth[photo] > len(photo.parent.parts):
                    raise MaterialError(f"{photo}: no folder name tells it apart from another photo named {names[photo]}")
                depth[photo] += 1


def capture_name(name: str) -> str:
    """A capture folder name that stays a child of OUT and is none of the batch's own files:
    `plain_file_name` (a photo named `...png` or `..png` would make `..` or `.`, one named
    `.records.png` or `summary.tsv.png` the batch's bookkeeping), so "..", ".records" and
    "summary.tsv" become "__", "_records" and "_summary.tsv"; other names are kept as they are."""
    return plain_file_name(name, reserved=RESERVED_NAMES)


def is_complete(out: Path, name: str) -> bool:
    return (out / RECORDS / f"{name}.json").is_file() and (out / name / "ranking.json").is_file()


def capture_batch(
    photos: Sequence[Path],
    out: str | os.PathLike,
    *,
    shard: Shard = Shard(),
    capture: Callable | None = None,
    progress: bool = True,
    on_photo: Callable[[str, str], None] | None = None,
    **capture_kwargs,
) -> list[dict]:
    """Capture this shard's photos into OUT/NAME/ (skipping complete ones); returns the records
    written now. capture_kwargs go to `matview.capture.capture` (seeds, steps, model, …)."""
    capture = capture_photos if capture is None else capture
    out = Path(out)
    (out / RECORDS).mkdir(parents=True, exist_ok=True)
    names = capture_names(photos)  # of the whole list, so every shard names a photo alike
    mine = shard.take(photos)
    todo = [photo for photo in mine if not is_complete(out, names[photo])]
    if on_photo is not None:
        for photo in mine:
            if photo not in todo:
                on_photo(names[photo], "skipped (complete)")
    records = []
    bar = tqdm(todo, desc=f"rank {shard.rank}/{shard.world_size}", unit="photo", position=shard.local_rank,
               disable=not progress)
    for photo in bar:
        name = check_plain_name(names[photo], "capture name", reserved=RESERVED_NAMES)  # never outside OUT
        started = time.perf_counter()
        result = capture(photo, out=out / name, progress=False, **capture_kwargs)
        best = result.ranking()[0]
        record = {"name": name, "photo": str(photo), "seeds": list(map(int, result.seeds)), "chosen_seed": best["seed"],
                  "render_error": best["render_error"], "seconds": round(time.perf_counter() - started, 3),
                  "rank": shard.rank, "settings": result.settings}
        write_text_atomic(out / RECORDS / f"{name}.json", json.dumps(record, indent=2) + "\n")
        records.append(record)
        if on_photo is not None:
            on_photo(name, f"captured in {record['seconds']:.1f} s, seed {best['seed']} chosen")
    bar.close()
    write_summary(out)
    return records


def read_records(out: str | os.PathLike) -> list[dict]:
    """The records of the complete captures in OUT, by name."""
    out = Path(out)
    records = []
    for path in sorted((out / RECORDS).glob("*.json")):
        try:
            record = json.loads(path.read_text())
        except (OSError, ValueError, RecursionError):
            continue  # a record being replaced by another rank: its next summary has it
        if _is_record(record, path) and is_complete(out, record["name"]):
            records.append(record)
    return records


def _is_record(record, path: Path) -> bool:
    """Whether `record` (parsed from `path`) is a batch record: a dict with the summary's fields,
    named like its file with a capture name (anything else in .records is not ours)."""
    return (isinstance(record, dict) and all(key in record for key in SUMMARY_COLUMNS)
            and isinstance(record["name"], str) and record["name"] == path.stem
            and capture_name(record["name"]) == record["name"]
            and isinstance(record["seeds"], list) and all(isinstance(seed, int) for seed in record["seeds"])
            and (record["render_error"] is None or isinstance(record["render_error"], (int, float)))
            and isinstance(record["seconds"], (int, float)))


def write_summary(out: str | os.PathLike) -> Path:
    """OUT/summary.tsv from every complete capture's record (tab-separated, header first)."""
    out = Path(out)
    lines = ["\t".join(SUMMARY_COLUMNS)]
    for record in read_records(out):
        error = record["render_error"]
        values = (record["name"], record["photo"], ",".join(map(str, record["seeds"])), record["chosen_seed"],
                  "" if error is None else f"{error:.4f}", f"{record['seconds']:.1f}")
        lines.append("\t".join(str(value) for value in values))
    path = out / SUMMARY
    write_text_atomic(path, "\n".join(lines) + "\n")
    return path
