"""The authors' released checkpoints as downloaded: a `.tar.lz4`, `.tar.gz` or `.tar` archive,
or the folder it unpacks to.

The MatFusion README offers each model twice, `NAME_v1_jax.tar.lz4` and
`NAME_v1_diffusers.tar.lz4`, each unpacking to one folder: the JAX one holds `mode.json` (the
training mode: network, inputs, schedule) and `checkpoint.msgpack` (flax-serialised train
state), the diffusers one `config.json` and `diffusion_pytorch_model.safetensors` (the fork's
`UNet2DModel.save_pretrained`). `opened(src)` streams an archive through its decompressor
(never holding it in memory) into a staging folder, writing only those four files, hashes the
archive on the way, and finds the checkpoint folder inside; a folder is searched in place.

Members are checked before anything is written: an absolute path, a `..` component, a link
(symbolic or hard) or a device/fifo refuses the whole archive with one error naming the
member, so nothing can land outside the staging folder. A truncated or corrupt archive is
one error too (`ReleaseError`).
"""

from __future__ import annotations

import gzip
import hashlib
import os
import tarfile
import tempfile
import zlib
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import BinaryIO, Iterator

from matview.diffusion.models.checkpoint_format import CONFIG_FILE, FORMAT, CheckpointError

DIFFUSERS_CONFIG = "config.json"
DIFFUSERS_WEIGHTS = "diffusion_pytorch_model.safetensors"
DIFFUSERS_PICKLE = "diffusion_pytorch_model.bin"
JAX_MODE = "mode.json"
JAX_CHECKPOINT = "checkpoint.msgpack"
# The only files written when unpacking: everything a checkpoint of either format needs.
WANTED_FILES = frozenset({DIFFUSERS_CONFIG, DIFFUSERS_WEIGHTS, JAX_MODE, JAX_CHECKPOINT})
ARCHIVE_SUFFIXES = (".tar.lz4", ".tar.gz", ".tgz", ".tar", ".lz4", ".gz")
CHUNK = 1 << 20
SEARCH_DEPTH = 4  # folder levels searched for the checkpoint (the releases have one)

_LZ4_MAGIC = b"\x04\x22\x4d\x18"
_GZIP_MAGIC = b"\x1f\x8b"


class ReleaseError(CheckpointError):
    """A release archive or folder that cannot be imported (a ValueError): unsafe members, a
    truncated or corrupt archive, no checkpoint or several inside."""


@dataclass(frozen=True)
class Release:
    """A checkpoint found in a release.

    folder: the checkpoint folder (inside the staging folder for an archive; valid only inside
    `opened`). format: "jax", "diffusers" or "matview" (an already converted checkpoint).
    source: the archive or folder given. sha256: the archive file's hash (None for a folder).
    member: the checkpoint folder's path inside the archive or folder ("." for its top).
    """

    folder: Path
    format: str
    source: Path
    sha256: str | None
    member: str

    @property
    def label(self) -> str:
        """The release's name for messages and model names: the archive's or folder's."""
        return self.source.name


def archive_kind(path: str | os.PathLike) -> str:
    """"lz4", "gzip" or "tar" by the file's first bytes (not its name); ReleaseError otherwise."""
    path = Path(path)
    with open(path, "rb") as handle:
        head = handle.read(512)
    if head.startswith(_LZ4_MAGIC):
        return "lz4"
    if head.startswith(_GZIP_MAGIC):
        return "gzip"
    with open(path, "rb") as handle:
        handle.seek(257)
        if handle.read(5) == b"ustar":
            return "tar"
    if not head:
        raise ReleaseError(f"{path}: empty file (an interrupted download?)")
    raise ReleaseError(
        f"{path}: not a .tar.lz4, .tar.gz or .tar archive (unknown first bytes {head[:4].hex()}); "
        "pass the release file as downloaded or the folder it unpacks to"
    )


class _HashingReader:
    """A read-only file object that hashes every byte read through it."""

    def __init__(self, raw: BinaryIO):
        self.raw = raw
        self.hash = hashlib.sha256()

    def read(self, size: int = -1) -> bytes:
        data = self.raw.read(size)
        self.hash.update(data)
        return data

    def readinto(self, buffer) -> int:
        data = self.read(len(buffer))
        buffer[: len(data)] = data
        return len(data)

    def readable(self) -> bool:
        return True

    def seekable(self) -> bool:
        return False

    def close(self) -> None:
        pass

    @property
    def closed(self) -> bool:
        return False

    def drain(self) -> str:
        """Hash what is left of the file; the hex digest of all of it."""
        while self.read(CHUNK):
            pass
        return self.hash.hexdigest()


def _decompressor(kind: str, stream: _HashingReader):
    if kind == "lz4":
        import lz4.frame

        return lz4.frame.LZ4FrameFile(stream, mode="rb")
    if kind == "gzip":
        return gzip.GzipFile(fileobj=stream, mode="rb")
    return stream


def member_parts(name: str, archive: str) -> tuple[str, ...]:
    """The path components a member unpacks to; ReleaseError for an absolute path or `..`."""
    text = name.replace("\\", "/")
    if text.startswith("/") or (len(text) > 1 and text[1] == ":"):
        raise ReleaseError(f"{archive}: member {name!r} has an absolute path and would be written outside "
                           "the folder the archive unpacks to; refusing the archive")
    parts = tuple(part for part in PurePosixPath(text).parts if part not in ("", "."))
    if ".." in parts:
        raise ReleaseError(f"{archive}: member {name!r} climbs out with '..' and would be written outside "
                           "the folder the archive unpacks to; refusing the archive")
    return parts


def _check_member(member: tarfile.TarInfo, archive: str) -> tuple[str, ...]:
    parts = member_parts(member.name, archive)
    if member.issym() or member.islnk():
        kind = "symbolic" if member.issym() else "hard"
        raise ReleaseError(f"{archive}: member {member.name!r} is a {kind} link (to {member.linkname!r}); "
                           "matview unpacks no links, so a release cannot point outside its folder; refusing the archive "
                           "(if you trust it, unpack it yourself and pass the folder)")
    if not (member.isfile() or member.isdir()):
        raise ReleaseError(f"{archive}: member {member.name!r} is not a file or folder (a device or fifo); "
                           "refusing the archive")
    return parts


def unpack(archive: str | os.PathLike, dest: str | os.PathLike) -> str:
    """Stream `archive` into the folder `dest`, writing only the checkpoint files
    (`WANTED_FILES`, at their paths inside the archive); returns the archive's sha256.

    Every member is checked first (`member_parts`; no links, devices or fifos); the archive is
    read once, in chunks, through its decompressor and then to its end, so a truncated or
    corrupt archive raises ReleaseError wherever it is cut.
    """
    archive, dest = Path(archive), Path(dest)
    kind = archive_kind(archive)
    label = str(archive)
    with open(archive, "rb") as raw:
        hashed = _HashingReader(raw)
        stream = _decompressor(kind, hashed)
        try:
            with tarfile.open(fileobj=stream, mode="r|") as tar:
                for member in tar:
                    parts = _check_member(member, label)
                    if member.isdir() or not parts or parts[-1] not in WANTED_FILES:
                        continue
                    target = dest.joinpath(*parts)
                    source = tar.extractfile(member)
                    _copy(source, target)
                    if target.stat().st_size != member.size:
                        raise EOFError(f"member {member.name!r} ends early")
            if stream is not hashed:
                while stream.read(CHUNK):  # the rest of the compressed stream: its end mark and checksum
                    pass
        except ReleaseError:
            raise
        except (tarfile.TarError, EOFError, zlib.error, gzip.BadGzipFile, RuntimeError, OSError) as error:
            raise ReleaseError(
                f"{label}: truncated or corrupt {kind} archive ({type(error).__name__}: {error}); "
                "download it again (its size and sha256 should match the release page)"
            ) from None
        return hashed.drain()


def file_sha256(path: str | os.PathLike) -> str:
    """The sha256 of a file, read in chunks."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        while chunk := handle.read(CHUNK):
            digest.update(chunk)
    return digest.hexdigest()


def _copy(source: BinaryIO, target: Path) -> None:
    """Copy a member's stream to `target` in chunks; a failure to write (a full disk) is a
    ReleaseError of its own, not taken for a corrupt archive."""
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        out = open(target, "wb")
    except OSError as error:
        raise ReleaseError(f"{target}: cannot unpack there ({error})") from None
    with out:
        while chunk := source.read(CHUNK):
            try:
                out.write(chunk)
            except OSError as error:
                raise ReleaseError(f"{target}: cannot unpack there ({error}; the paper checkpoints need ~1 GB "
                                   "free beside the destination)") from None


def _kind_of_folder(folder: Path) -> str | None:
    names = {entry.name for entry in folder.iterdir() if entry.is_file()}
    if JAX_CHECKPOINT in names:
        return "jax"
    if DIFFUSERS_CONFIG in names and DIFFUSERS_WEIGHTS in names:
        if _is_matview_config(folder / CONFIG_FILE):
            return "matview"
        return "diffusers"
    if CONFIG_FILE in names and _is_matview_config(folder / CONFIG_FILE):
        return "matview"
    return None


def _is_matview_config(path: Path) -> bool:
    import json

    try:
        return json.loads(path.read_text(encoding="utf-8")).get("format") == FORMAT
    except (OSError, ValueError, AttributeError, RecursionError):
        return False


def find_checkpoint(root: str | os.PathLike, *, label: str | None = None, archive: bool = False) -> tuple[Path, str]:
    """(folder, format) of the one checkpoint under `root` (searched `SEARCH_DEPTH` levels deep,
    links not followed); ReleaseError naming what was found when there is none or several."""
    root = Path(root)
    label = label or str(root)
    found: list[tuple[Path, str]] = []
    pickles: list[Path] = []
    partial: list[str] = []
    for current, folders, files in os.walk(root, followlinks=False):
        depth = len(Path(current).relative_to(root).parts)
        folders[:] = sorted(name for name in folders if depth < SEARCH_DEPTH)
        here = Path(current)
        kind = _kind_of_folder(here)
        if kind is not None:
            found.append((here, kind))
            continue
        if DIFFUSERS_PICKLE in files:
            pickles.append(here)
        if JAX_MODE in files or (DIFFUSERS_CONFIG in files) != (DIFFUSERS_WEIGHTS in files):
            partial.append(str(here.relative_to(root)) or ".")
    if len(found) == 1:
        return found[0]
    if len(found) > 1:
        listed = ", ".join(f"{path.relative_to(root).as_posix() or '.'} ({kind})" for path, kind in found)
        raise ReleaseError(f"{label}: holds {len(found)} checkpoints ({listed}); import one of them: "
                           "unpack it and pass its folder")
    if pickles:
        raise ReleaseError(
            f"{label}: holds {DIFFUSERS_PICKLE} (a pickle), which matview does not load (no pickles); "
            f"convert it with the authors' diffusers fork (save_pretrained(..., safe_serialization=True) writes "
            f"{DIFFUSERS_WEIGHTS}) or import the JAX release"
        )
    if len(partial) == 1:
        here = root / partial[0]
        pairs = ((JAX_MODE, JAX_CHECKPOINT, "a JAX release folder"),
                 (DIFFUSERS_CONFIG, DIFFUSERS_WEIGHTS, "a diffusers release folder"))
        for first, second, what in pairs:
            present = [name for name in (first, second) if (here / name).is_file()]
            if len(present) == 1 and not (first == DIFFUSERS_CONFIG and _is_matview_config(here / first)):
                missing = second if present[0] == first else first
                shown = f"{label}/{partial[0]}" if partial[0] != "." else label
                note = " (a truncated archive?)" if archive else ""
                raise FileNotFoundError(f"{shown}/{missing}: not found{note} ({what} holds {first} and {second})")
    hint = (f"; found only part of one in {', '.join(partial)}" if partial else "")
    cut = " (or the archive is truncated)" if archive else ""
    raise ReleaseError(
        f"{label}: no MatFusion checkpoint inside{cut}: expected a folder with {JAX_MODE} + {JAX_CHECKPOINT} "
        f"(the JAX release) or {DIFFUSERS_CONFIG} + {DIFFUSERS_WEIGHTS} (the diffusers release){hint}"
    )


@contextmanager
def opened(src: str | os.PathLike, *, staging: str | os.PathLike | None = None) -> Iterator[Release]:
    """The checkpoint in the release `src` (an archive or a folder), for the duration of the
    `with` block. An archive is unpacked into a temporary folder under `staging` (default: the
    system's temporary folder; put it on the destination's disk for the ~1 GB paper
    checkpoints), removed afterwards."""
    src = Path(src)
    if src.is_dir():
        folder, kind = find_checkpoint(src)
        yield Release(folder=folder, format=kind, source=src, sha256=None,
                      member=folder.relative_to(src).as_posix() or ".")
        return
    if not src.is_file():
        raise FileNotFoundError(f"{src}: not found (pass a release archive such as flash_v1_jax.tar.lz4, "
                                "or the folder it unpacks to)")
    if staging is not None:
        Path(staging).mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=staging, prefix=".matview-unpack-") as temp:
        digest = unpack(src, temp)
        folder, kind = find_checkpoint(temp, label=str(src), archive=True)
        yield Release(folder=folder, format=kind, source=src, sha256=digest,
                      member=folder.relative_to(temp).as_posix() or ".")


def release_model_name(src: str | os.PathLike) -> str:
    """The model name a release file or folder suggests: `flash_v1_jax.tar.lz4` → `flash_v1`,
    `env_v1_diffusers/` → `env_v1` (the format suffix and archive extensions dropped; the
    release table's `unconditonal_v1_jax` spelled `unconditional_v1`)."""
    name = Path(src).name
    lowered = name.lower()
    for suffix in ARCHIVE_SUFFIXES:
        if lowered.endswith(suffix):
            name, lowered = name[: -len(suffix)], lowered[: -len(suffix)]
            break
    for suffix in ("_jax", "-jax", "_diffusers", "-diffusers"):
        if lowered.endswith(suffix):
            name = name[: -len(suffix)]
            break
    if name.lower().startswith("unconditonal"):
        name = "unconditional" + name[len("unconditonal"):]
    return name
