"""Batch capture: every photo of a folder (or a list) captured into OUT/NAME/, resumable and
sharded over processes.

Each photo's capture is the same as `matview capture PHOTO -o OUT/NAME` (the folder is
replaced in one step, so a killed run leaves whole captures only), followed by a record
`OUT/.records/NAME.json` (photo, seeds, chosen seed, its render error, seconds, and the capture
arguments asked for). A photo whose record and ranking exist and whose record asked for the
same arguments (`batch_request`) is complete and skipped, so rerunning the same command resumes,
and rerunning it with other seeds, resolution, steps, … captures again. A photo that cannot be
captured (unreadable, not an image) is recorded as failed (its record holds the error) and the
batch goes on; the next run tries it again. Under `torchrun --nnodes N --nproc-per-node G` (or with RANK / WORLD_SIZE set) each
rank takes every WORLD_SIZE-th photo of the sorted list, on device cuda:LOCAL_RANK when
there are GPUs; every rank rewrites `OUT/summary.tsv` from all records when it finishes.
"""

from __future__ import annotations

import inspect
import json
import os
import re
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any
from pathlib import Path

from tqdm.auto import tqdm

from matview.capture.output import RANKING_FILE
from matview.capture.pipeline import capture as capture_photos
from matview.core.io import MaterialError, check_plain_name, plain_file_name, write_text_atomic

PHOTO_EXTENSIONS = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".exr")
RECORDS = ".records"
SUMMARY = "summary.tsv"
RESERVED_NAMES = (RECORDS, SUMMARY)
MAX_LIST_LINE = 4096               # bytes: PATH_MAX, the longest path Linux opens
MAX_LIST_BYTES = 16 << 20          # a list file of more is not a list of photos
SUMMARY_COLUMNS = ("name", "photo", "seeds", "chosen_seed", "render_error", "seconds", "error")
# capture arguments that do not change the captures (or cannot be compared): not part of a request
_NOT_REQUESTED = frozenset({"settings", "device", "batch_size", "max_memory", "progress", "callback", "preview", "on_warning", "out",
                            "num_seeds"})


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
        photos = _read_list(source)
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


def _read_list(source: Path) -> list[Path]:
    """The paths a list file names (relative to its folder), each line checked: MaterialError
    naming the file and the line for a file that is not UTF-8 text, a line longer than a path can
    be (`MAX_LIST_LINE` bytes) or one the system refuses as a path (a name past 255 bytes)."""
    size = source.stat().st_size
    if size > MAX_LIST_BYTES:
        raise MaterialError(f"{source}: {size:,} bytes; expected a text list of photo paths of at most {MAX_LIST_BYTES:,} bytes")
    photos = []
    for number, raw in enumerate(source.read_bytes().splitlines(), 1):
        if len(raw) > MAX_LIST_LINE:
            raise MaterialError(f"{source}: line {number} is {len(raw)} bytes long; expected a photo path of at most "
                                f"{MAX_LIST_LINE} bytes")
        try:
            line = raw.decode("utf-8").strip()
        except UnicodeDecodeError:
            line = None
        if line is None or "\0" in line:
            raise MaterialError(f"{source}: not a text list of photo paths (line {number} is not UTF-8 text)")
        if not line or line.startswith("#"):
            continue
        photo = source.parent / line
        try:
            photo.is_file()
        except OSError as error:
            raise MaterialError(f"{source}: line {number}: not a photo path ({error.strerror or error})") from None
        photos.append(photo)
    return photos


def capture_names(photos: Sequence[Path]) -> dict[Path, str]:
    """Each photo's output folder name: its file name without the extension (with it, as in
    a-jpg, beside a photo of the same name in the same folder), or, where photos of different
    folders share that (e.g. material folders each holding photos/00.png), led by as many of its
    parent folders as tell them apart, joined by "-" (materialgan-book2-photos-00), made safe by
    `capture_name` (never ".", "..", hidden or the batch's own files). Depends only on the list, so
    rerunning the same command finds the same folders."""
    resolved = [Path(os.path.abspath(photo)) for photo in photos]
    seen: dict[Any, Path] = {}
    for photo in resolved:  # the same file, also through a symlink or a hard link
        key = _file_identity(photo)
        if key in seen:
            same = "" if seen[key] == photo else f" (the same file as {seen[key]})"
            raise MaterialError(f"{photo} is listed more than once{same}")
        seen[key] = photo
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


def _file_identity(path: Path):
    """(device, inode) of the file `path` leads to; its path where it cannot be read."""
    try:
        status = os.stat(path)
    except OSError:
        return str(path)
    return status.st_dev, status.st_ino


def batch_request(capture_kwargs: dict) -> dict:
    """What a batch asks `matview.capture.capture` for, as JSON values: every argument that shapes
    the captures (capture's defaults filled in; seeds resolved to their list; device, batch size
    and memory budget left out, which do not change them). A model or ranker given as an object
    rather than a name or path is recorded by its type only."""
    defaults = {name: parameter.default for name, parameter in inspect.signature(capture_photos).parameters.items()
                if parameter.default is not inspect.Parameter.empty}
    arguments = {**defaults, **capture_kwargs}
    seeds = arguments.get("seeds")
    request = {key: _plain(value) for key, value in sorted(arguments.items()) if key not in _NOT_REQUESTED}
    request["seeds"] = [int(seed) for seed in seeds] if seeds is not None else list(range(int(arguments["num_seeds"])))
    return request


def _plain(value):
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    if isinstance(value, (list, tuple)):
        return [_plain(item) for item in value]
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    name = getattr(value, "name", None)  # a Variant
    return name if isinstance(name, str) else f"<{type(value).__name__}>"


def request_differences(record: dict, request: dict) -> list[str]:
    """The arguments in which `request` differs from what `record`'s capture was asked for
    (records written before requests were recorded: their seeds, steps, sampler, variant and
    resolution)."""
    if isinstance(record.get("request"), dict):
        earlier = record["request"]
        return sorted(key for key in set(earlier) | set(request) if earlier.get(key) != request.get(key))
    settings = record.get("settings") if isinstance(record.get("settings"), dict) else {}
    differences = ["seeds"] if record.get("seeds") != request["seeds"] else []
    return differences + [key for key in ("steps", "sampler", "variant", "resolution")
                          if request.get(key) is not None and settings.get(key) != request[key]]


def _read_record(out: Path, name: str) -> dict | None:
    path = out / RECORDS / f"{name}.json"
    try:
        record = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError, RecursionError):
        return None
    return record if _is_record(record, path) else None


def is_complete(out: Path, name: str, request: dict | None = None) -> bool:
    """Whether OUT/NAME holds a capture recorded as done (with `request`'s arguments, if given)."""
    record = _read_record(out, name)
    return (record is not None and record.get("error") is None and (out / name / RANKING_FILE).is_file()
            and (request is None or not request_differences(record, request)))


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
    written now, in order: a capture's, or a failed photo's, whose "error" names the photo and
    the problem (MaterialError, OSError or ValueError from the capture: the batch goes on).
    capture_kwargs go to `matview.capture.capture` (seeds, steps, model, …); a photo captured
    with other arguments (`batch_request`) is captured again."""
    capture = capture_photos if capture is None else capture
    out = Path(out)
    (out / RECORDS).mkdir(parents=True, exist_ok=True)
    names = capture_names(photos)  # of the whole list, so every shard names a photo alike
    request = batch_request(capture_kwargs)
    for record in read_records(out, failed=True):  # a failure is forgotten once its photo leaves the list
        if record["name"] not in names.values():
            (out / RECORDS / f"{record['name']}.json").unlink(missing_ok=True)
    todo = []
    for photo in shard.take(photos):
        record = _read_record(out, names[photo])
        if is_complete(out, names[photo], request):
            what = "skipped (complete)"
        else:
            todo.append(photo)
            differences = request_differences(record, request) if record and record.get("error") is None else []
            what = f"other settings than its capture ({', '.join(differences)}): capturing again" if differences else ""
        if on_photo is not None and what:
            on_photo(names[photo], what)
    records = []
    bar = tqdm(todo, desc=f"rank {shard.rank}/{shard.world_size}", unit="photo", position=shard.local_rank,
               disable=not progress)
    for photo in bar:
        name = check_plain_name(names[photo], "capture name", reserved=RESERVED_NAMES)  # never outside OUT
        started = time.perf_counter()
        try:
            result = capture(photo, out=out / name, progress=False, **capture_kwargs)
        except (MaterialError, OSError, ValueError) as error:
            message = str(error) if str(photo) in str(error) else f"{photo}: {error}"
            record = {"name": name, "photo": str(photo), "error": message,
                      "seconds": round(time.perf_counter() - started, 3), "rank": shard.rank, "request": request}
            what = f"failed: {message}"
        else:
            best = result.ranking()[0]
            record = {"name": name, "photo": str(photo), "seeds": list(map(int, result.seeds)),
                      "chosen_seed": best["seed"], "render_error": best["render_error"],
                      "seconds": round(time.perf_counter() - started, 3), "rank": shard.rank, "error": None,
                      "settings": result.settings, "request": request}
            what = f"captured in {record['seconds']:.1f} s, seed {best['seed']} chosen"
        write_text_atomic(out / RECORDS / f"{name}.json", json.dumps(record, indent=2) + "\n")
        records.append(record)
        if on_photo is not None:
            on_photo(name, what)
    bar.close()
    write_summary(out)
    return records


def read_records(out: str | os.PathLike, *, failed: bool = False) -> list[dict]:
    """The records of the complete captures in OUT, by name (with `failed`: those of the photos
    whose last capture failed instead)."""
    out = Path(out)
    records = []
    for path in sorted((out / RECORDS).glob("*.json")):
        try:
            record = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, ValueError, RecursionError):
            continue  # a record being replaced by another rank: its next summary has it
        if not _is_record(record, path):
            continue
        if failed and record.get("error") is not None:
            records.append(record)
        elif not failed and record.get("error") is None and (out / record["name"] / RANKING_FILE).is_file():
            records.append(record)
    return records


def _is_record(record, path: Path) -> bool:
    """Whether `record` (parsed from `path`) is a batch record, a capture's (the summary's fields)
    or a failed photo's (a string error), named like its file with a capture name (anything else
    in .records is not ours)."""
    if not (isinstance(record, dict) and isinstance(record.get("name"), str) and record["name"] == path.stem
            and capture_name(record["name"]) == record["name"] and isinstance(record.get("photo"), str)
            and isinstance(record.get("seconds"), (int, float))):
        return False
    if record.get("error") is not None:
        return isinstance(record["error"], str)
    return (all(key in record for key in SUMMARY_COLUMNS if key != "error")
            and isinstance(record["seeds"], list) and all(isinstance(seed, int) for seed in record["seeds"])
            and (record["render_error"] is None or isinstance(record["render_error"], (int, float))))


def write_summary(out: str | os.PathLike) -> Path:
    """OUT/summary.tsv from the record of every complete capture and every failed photo, by name
    (tab-separated, header first; "error" is empty for a capture)."""
    out = Path(out)
    lines = ["\t".join(SUMMARY_COLUMNS)]
    records = sorted(read_records(out) + read_records(out, failed=True), key=lambda record: record["name"])
    for record in records:
        if record.get("error") is not None:
            values = (record["name"], record["photo"], "", "", "", f"{record['seconds']:.1f}", record["error"])
        else:
            error = record["render_error"]
            values = (record["name"], record["photo"], ",".join(map(str, record["seeds"])), record["chosen_seed"],
                      "" if error is None else f"{error:.4f}", f"{record['seconds']:.1f}", "")
        lines.append("\t".join(re.sub(r"[\t\r\n]", " ", str(value)) for value in values))  # one row, no tabs inside
    path = out / SUMMARY
    write_text_atomic(path, "\n".join(lines) + "\n")
    return path
