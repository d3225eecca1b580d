"""Image files through OpenImageIO: reading with clear errors, atomic writes, photo loading.

No material logic lives here (see `matview.core.materials`). Guarantees and limits (atomic
writes, the decoding limit `MATVIEW_MAX_IMAGE_PIXELS`): docs/reliability.md. Depth names, shared by reading and
writing: 8 and 16 (unsigned integer, values mapped to [0, 1]), "half" and "float" (raw
values). Formats follow the file extension: .png (8/16), .jpg/.jpeg (8), .tif/.tiff
(8/16/half/float; OpenImageIO stores TIFF "half" as 32-bit float), .exr (half/float).
"""

from __future__ import annotations

import ctypes
import errno
import hashlib
import io
import os
import re
import shutil
import tempfile
from collections.abc import Collection, Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import OpenImageIO as oiio
import torch

from matview.core.geometry import DISPLAY_GAMMA
from matview.core.maps import resample_weights

Depth = int | str
MIN_PHOTO_SIDE = 16
PHOTO_GAMMA = DISPLAY_GAMMA

DEFAULT_MAX_IMAGE_PIXELS = 1 << 28
MAX_PIXELS_VARIABLE = "MATVIEW_MAX_IMAGE_PIXELS"
MAX_CHANNELS = 64
PHOTO_STRIP_ROWS = 256

_INTEGER_DEPTHS = {"uint8": 8, "uint16": 16}
_FLOAT_DEPTHS = {"half": "half", "float": "float", "double": "float"}
_WRITE_DEPTHS = {
    ".png": (8, 16),
    ".jpg": (8,),
    ".jpeg": (8,),
    ".tif": (8, 16, "half", "float"),
    ".tiff": (8, 16, "half", "float"),
    ".exr": ("half", "float"),
}
_DEFAULT_DEPTH = {".png": 8, ".jpg": 8, ".jpeg": 8, ".tif": 8, ".tiff": 8, ".exr": "float"}
_OIIO_TYPE = {8: "uint8", 16: "uint16", "half": "half", "float": "float"}


class MaterialError(ValueError):
    """A file or material that cannot be used; the message names the file and the problem."""


def is_float_depth(depth: Depth) -> bool:
    """True for "half"/"float" (values stored linear, as is), False for 8/16-bit integers."""
    return depth in ("half", "float")


def _oiio_message(handle) -> str:
    message = (_decoded(handle.geterror) if handle is not None else "") or _decoded(oiio.geterror)
    return " ".join(message.split()) or "unknown OpenImageIO error"


def _decoded(geterror) -> str:
    """OpenImageIO's error text; it may quote undecodable bytes of a corrupt file."""
    try:
        return geterror()
    except UnicodeDecodeError as error:
        return error.object.decode("utf-8", "replace")


def max_image_pixels() -> int:
    """The largest width x height decoded: $MATVIEW_MAX_IMAGE_PIXELS, else 2^28 (16384²)."""
    text = os.environ.get(MAX_PIXELS_VARIABLE)
    if text is None:
        return DEFAULT_MAX_IMAGE_PIXELS
    value = int(text) if text.strip().isdigit() else 0
    if value < 1:
        raise ValueError(f"{MAX_PIXELS_VARIABLE}={text!r}: expected a positive integer (pixels per image)")
    return value


# Read every file as data: OpenImageIO would otherwise multiply the colour of a PNG with an
# alpha channel by it (and its writer divide by it), which corrupts packed maps.
_DATA_CONFIG = oiio.ImageSpec()
_DATA_CONFIG.attribute("oiio:UnassociatedAlpha", 1)


def _open_image(path: Path):
    """(ImageInput, spec, depth) of an image file whose declared size is within the limit."""
    if not path.exists():
        raise MaterialError(f"{path}: no such file")
    if not path.is_file():
        raise MaterialError(f"{path}: not a file")
    image_input = oiio.ImageInput.open(str(path), _DATA_CONFIG)
    if image_input is None:
        raise MaterialError(f"{path}: cannot read as an image: not an image, an unsupported format or a truncated file ({_oiio_message(None)})")
    spec = image_input.spec()
    limit = max_image_pixels()
    type_name = str(spec.format)
    problem = None
    if spec.width * spec.height * max(spec.depth, 1) > limit:
        problem = (f"declares {spec.width}x{spec.height} px, past the decoding limit of {limit:,} px "
                   f"(set {MAX_PIXELS_VARIABLE} to allow larger images)")
    elif spec.nchannels > MAX_CHANNELS:
        problem = f"has {spec.nchannels} channels; at most {MAX_CHANNELS} are read"
    elif type_name not in _INTEGER_DEPTHS and type_name not in _FLOAT_DEPTHS:
        problem = f"unsupported pixel type {type_name} (expected 8/16-bit unsigned, half or float)"
    if problem:
        image_input.close()
        raise MaterialError(f"{path}: {problem}")
    return image_input, spec, _INTEGER_DEPTHS.get(type_name) or _FLOAT_DEPTHS[type_name]


def read_image_and_depth(path: str | os.PathLike) -> tuple[np.ndarray, Depth]:
    """Read the first subimage of `path` -> ((H, W, C) float32, depth).

    8/16-bit integer files come back in [0, 1]; half/float files as stored (raw).
    Raises MaterialError naming the file for a missing file, an unreadable, truncated or
    unsupported file, a declared size past `max_image_pixels()` (checked before decoding)
    and NaN/Inf values.
    """
    path = Path(path)
    image_input, spec, depth = _open_image(path)
    try:
        pixels = image_input.read_image(0, 0, 0, spec.nchannels, "float")
        failed = pixels is None or image_input.has_error
        message = _oiio_message(image_input) if failed else ""
    finally:
        image_input.close()
    if failed:
        raise MaterialError(f"{path}: unreadable or truncated image ({message})")
    pixels = np.asarray(pixels, dtype=np.float32).reshape(spec.height, spec.width, spec.nchannels)
    if not np.isfinite(pixels).all():
        bad = int((~np.isfinite(pixels)).sum())
        raise MaterialError(f"{path}: {bad} NaN/Inf values in the image")
    return pixels, depth


def image_size(path: str | os.PathLike) -> tuple[int, int]:
    """(width, height) of an image file from its header; MaterialError if it is not one."""
    path = Path(path)
    if not path.is_file():
        raise MaterialError(f"{path}: no such file")
    image_input = oiio.ImageInput.open(str(path))
    if image_input is None:
        raise MaterialError(f"{path}: cannot read as an image: not an image, an unsupported format or a truncated file ({_oiio_message(None)})")
    spec = image_input.spec()
    image_input.close()
    return spec.width, spec.height


def focal_length_35mm(path: str | os.PathLike) -> float | None:
    """The photo's EXIF focal length in 35 mm film terms (mm), from its header; None when the file
    has none (or is not an image OpenImageIO reads). `matview.capture.flash_geometry` turns it
    into a camera distance."""
    try:
        image_input = oiio.ImageInput.open(str(path))
    except Exception:  # noqa: BLE001 - no metadata is not an error here
        return None
    if image_input is None:
        return None
    try:
        value = image_input.spec().getattribute("Exif:FocalLengthIn35mmFilm")
    finally:
        image_input.close()
    try:
        value = float(value)
    except (TypeError, ValueError):
        return None
    return value if 0 < value < 10000 else None


def image_shape(path: str | os.PathLike) -> tuple[int, int, int]:
    """(width, height, channels) of an image file from its header, checked against the decoding
    limits (`max_image_pixels`, MAX_CHANNELS) as reading it would be; MaterialError if it is not one."""
    image_input, spec, _ = _open_image(Path(path))
    image_input.close()
    return spec.width, spec.height, spec.nchannels


DECODE_MEMORY_VARIABLE = "MATVIEW_MAX_DECODE_MEMORY"
DEFAULT_MAX_DECODE_MEMORY = 8 << 30


def decode_budget() -> int:
    """Bytes loading a material may take: $MATVIEW_MAX_DECODE_MEMORY, else half the available
    memory, at most 8 GiB."""
    text = os.environ.get(DECODE_MEMORY_VARIABLE)
    if text is not None:
        value = int(text) if text.strip().isdigit() else 0
        if value < 1:
            raise ValueError(f"{DECODE_MEMORY_VARIABLE}={text!r}: expected a positive integer (bytes)")
        return value
    try:
        available = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        available = 2 * DEFAULT_MAX_DECODE_MEMORY
    return min(DEFAULT_MAX_DECODE_MEMORY, available // 2)


def read_image(path: str | os.PathLike) -> np.ndarray:
    """(H, W, C) float32 pixels of `path`; see `read_image_and_depth`."""
    return read_image_and_depth(path)[0]


def _check_depth(path: Path, bits: Depth | None) -> Depth:
    extension = path.suffix.lower()
    if extension not in _WRITE_DEPTHS:
        raise ValueError(f"{path}: unsupported extension {extension!r} (expected one of {sorted(_WRITE_DEPTHS)})")
    depth = _DEFAULT_DEPTH[extension] if bits is None else bits
    if depth not in _WRITE_DEPTHS[extension]:
        raise ValueError(f"{path}: {extension} files cannot hold depth {depth!r} (supported: {_WRITE_DEPTHS[extension]})")
    return depth


def _encode(hwc: np.ndarray, depth: Depth) -> np.ndarray:
    if depth == 8:
        return np.round(np.clip(hwc, 0, 1) * 255).astype(np.uint8)
    if depth == 16:
        return np.round(np.clip(hwc, 0, 1) * 65535).astype(np.uint16)
    return hwc.astype(np.float32)


def write_image(path: str | os.PathLike, hwc: np.ndarray | torch.Tensor, bits: Depth | None = None) -> None:
    """Write (H, W, C) (or (H, W)) values to `path` atomically (`atomic_path`): the file is
    read back before it replaces `path`, and a failed write (a full or read-only disk) is a
    MaterialError naming `path`, which keeps its earlier content.

    `bits`: 8 or 16 (values clipped to [0, 1] and rounded), "half" or "float" (as is);
    None picks 8, or "float" for .exr. The format follows the extension. No colour
    transform is applied: callers encode gamma themselves.
    """
    path = Path(path)
    depth = _check_depth(path, bits)
    if isinstance(hwc, torch.Tensor):
        hwc = hwc.detach().cpu().numpy()
    array = np.asarray(hwc, dtype=np.float32)
    if array.ndim == 2:
        array = array[:, :, None]
    if array.ndim != 3 or array.shape[2] not in (1, 2, 3, 4) or 0 in array.shape:
        raise ValueError(f"{path}: expected an (H, W, C) array with 1-4 channels, got shape {array.shape}")
    if not np.isfinite(array).all():
        raise ValueError(f"{path}: refusing to write NaN/Inf values")
    pixels = np.ascontiguousarray(_encode(array, depth))
    height, width, channels = pixels.shape
    spec = oiio.ImageSpec(width, height, channels, _OIIO_TYPE[depth])
    spec.attribute("oiio:UnassociatedAlpha", 1)  # a 4th channel is data (e.g. smoothness), never premultiplied
    extension = path.suffix.lower()
    if extension == ".exr":
        spec.attribute("compression", "zip")
    elif extension in (".tif", ".tiff"):
        spec.attribute("compression", "zip")
        spec.attribute("tiff:write_exif", 0)
    try:
        with atomic_path(path) as temp_name:
            if extension in (".jpg", ".jpeg"):
                _write_jpeg(temp_name, pixels)
            else:
                _write_oiio(path, temp_name, pixels, spec)
    except OSError as error:
        raise _write_error(path, error.strerror or str(error)) from None


def _write_oiio(path: Path, temp_name: Path, pixels: np.ndarray, spec) -> None:
    """Write with OpenImageIO, then read the file back in full: its PNG writer reports success
    on a full disk while leaving an empty or truncated file."""
    image_output = oiio.ImageOutput.create(str(path))
    if image_output is None:
        raise MaterialError(f"{path}: cannot create a writer ({_oiio_message(None)})")
    def named(message: str) -> str:  # the user's file, not the temporary one it was written to
        return message.replace(str(temp_name), str(path))

    ok = image_output.open(str(temp_name), spec) and image_output.write_image(pixels)
    ok = image_output.close() and ok
    if not ok:
        raise _write_error(path, named(_oiio_message(image_output)))
    if path.suffix.lower() == ".png":  # before libpng reads it: a truncated file makes it print to stderr
        problem = _png_problem(Path(temp_name))
        if problem:
            raise _write_error(path, f"the written file is {problem}")
    check = oiio.ImageInput.open(str(temp_name))
    if check is None:
        raise _write_error(path, f"the written file does not read back: {named(_oiio_message(None))}")
    try:
        written = check.spec()
        same_shape = (written.width, written.height, written.nchannels) == (spec.width, spec.height, spec.nchannels)
        complete = same_shape and check.read_image(0, 0, 0, written.nchannels, "float") is not None and not check.has_error
        message = "" if complete else (named(_oiio_message(check)) if same_shape else "wrong size")
    finally:
        check.close()
    if not complete:
        raise _write_error(path, f"the written file is truncated or damaged: {message}")


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _png_problem(path: Path) -> str | None:
    """What is wrong with the chunks of a PNG file (truncated, a bad CRC, no IEND), or None: the
    check of a file OpenImageIO just wrote, without decoding it."""
    import zlib

    data = path.read_bytes()
    if not data.startswith(_PNG_SIGNATURE):
        return f"not a PNG file ({len(data):,} bytes)"
    offset = len(_PNG_SIGNATURE)
    while offset + 12 <= len(data):
        length = int.from_bytes(data[offset:offset + 4], "big")
        end = offset + 12 + length
        if end > len(data):
            break
        kind = data[offset + 4:offset + 8]
        if zlib.crc32(data[offset + 4:end - 4]) != int.from_bytes(data[end - 4:end], "big"):
            return f"damaged (a bad CRC in its {kind.decode('latin-1')!r} chunk at byte {offset:,})"
        if kind == b"IEND":
            return None
        offset = end
    return f"truncated ({len(data):,} bytes, no IEND chunk)"


def _write_jpeg(temp_name: Path, pixels: np.ndarray) -> None:
    """JPEG through Pillow into memory, then an ordinary file write: libjpeg inside
    OpenImageIO ends the process when a write fails. Grey (+alpha) -> grey, RGB(A) -> RGB."""
    from PIL import Image

    channels = pixels.shape[2]
    image = Image.fromarray(np.ascontiguousarray(pixels[:, :, 0] if channels <= 2 else pixels[:, :, :3]))
    buffer = io.BytesIO()
    image.save(buffer, format="JPEG", quality=95)
    Path(temp_name).write_bytes(buffer.getbuffer())


def _write_error(path: Path, detail: str) -> MaterialError:
    try:
        usage = os.statvfs(path.parent)
        free = f"; {usage.f_bavail * usage.f_frsize:,} bytes free on its disk"
    except OSError:
        free = ""
    return MaterialError(f"{path}: writing failed ({detail}){free}; the earlier file, if any, is unchanged")


def _umask() -> int:
    umask = os.umask(0)
    os.umask(umask)
    return umask


def _temporary_prefix(path: Path, kind: str = "tmp") -> str:
    return f".{path.name}.{kind}-{os.getpid()}-"


def _fsync(path: Path) -> None:
    descriptor = os.open(path, os.O_RDONLY)
    try:
        os.fsync(descriptor)
    finally:
        os.close(descriptor)


@contextmanager
def atomic_path(path: str | os.PathLike, *, folder: bool = False) -> Iterator[Path]:
    """Yield a temporary path beside `path` to write to; on success it replaces `path`, on
    error it is removed, so `path` is never half-written. Creates the parent folder.

    A file is flushed to disk and renamed over `path` (with a new file's permissions, 0666
    less the umask). With `folder=True` the temporary is an empty folder, swapped with an
    existing `path` in one atomic exchange (`replace_folder`; the earlier folder's mode is
    kept) and the earlier folder is then deleted; a folder that is the working folder, holds it
    or holds a mount point is refused first (`check_replaceable_folder`). Temporaries are named `.NAME.tmp-PID-*`
    (earlier folders on their way out `.NAME.old-PID-*`); `remove_stale_temporaries` clears
    those of dead processes and is called before a file or folder is written.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if folder:
        check_replaceable_folder(path)
        remove_stale_temporaries(path)
        temp = Path(tempfile.mkdtemp(dir=path.parent, prefix=_temporary_prefix(path)))
    else:
        remove_stale_temporaries(path)  # what a killed write of this file left
        descriptor, temp_name = tempfile.mkstemp(dir=path.parent, prefix=_temporary_prefix(path), suffix=path.suffix)
        os.close(descriptor)
        temp = Path(temp_name)
    try:
        yield temp
        if folder:
            os.chmod(temp, path.stat().st_mode & 0o7777 if path.is_dir() else 0o777 & ~_umask())
            replace_folder(temp, path)
        else:
            _fsync(temp)
            os.chmod(temp, 0o666 & ~_umask())
            os.replace(temp, path)
    except BaseException:
        if temp.is_dir() and not temp.is_symlink():
            remove_tree(temp)
        else:
            temp.unlink(missing_ok=True)
        raise


_RENAME_EXCHANGE = 2
_AT_FDCWD = -100


def _exchange(a: Path, b: Path) -> bool:
    """Swap two paths in one step (Linux renameat2 RENAME_EXCHANGE); False where unsupported."""
    try:
        renameat2 = ctypes.CDLL(None, use_errno=True).renameat2
    except (AttributeError, OSError):
        return False
    if renameat2(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    code = ctypes.get_errno()
    if code in (errno.EINVAL, errno.ENOSYS, errno.ENOTSUP):
        return False
    raise OSError(code, os.strerror(code), str(b))


MOUNTINFO = Path("/proc/self/mountinfo")


def _device(path: str | os.PathLike) -> int:
    """The device id of `path` itself (a symlink is not followed)."""
    return os.lstat(path).st_dev


def _listed_mount_points() -> list[Path]:
    """Every mount point of this process's mount namespace (field 5 of /proc/self/mountinfo,
    octal escapes such as \\040 decoded); none where the file is missing (not Linux)."""
    try:
        lines = MOUNTINFO.read_text(encoding="utf-8", errors="surrogateescape").splitlines()
    except OSError:
        return []
    points = []
    for line in lines:
        fields = line.split(" ")
        if len(fields) > 4:
            points.append(Path(re.sub(r"\\([0-7]{3})", lambda match: chr(int(match.group(1), 8)), fields[4])))
    return points


def mount_points_under(folder: str | os.PathLike) -> list[Path]:
    """The mount points at or under `folder` (as paths under `folder`, sorted): folders on another
    device than `folder` (st_dev) and those /proc/self/mountinfo lists (a bind mount keeps the
    device id). Symlinks are not followed; [] if `folder` is not a folder."""
    folder = Path(folder)
    if not folder.is_dir() or folder.is_symlink():
        return []
    found = set()
    top = _device(folder)
    for root, folders, _ in os.walk(folder):
        for name in list(folders):
            child = Path(root) / name
            try:
                elsewhere = _device(child) != top
            except OSError:
                continue
            if elsewhere:
                found.add(child)
                folders.remove(name)
    real = Path(os.path.realpath(folder))
    for point in _listed_mount_points():
        if point == real or real in point.parents:
            found.add(folder / point.relative_to(real))
    return sorted(found)


def remove_tree(path: str | os.PathLike) -> list[Path]:
    """Delete the folder `path` with everything in it (symlinks removed, not followed), unless it
    is or holds a mount point: then nothing is deleted, so a disk mounted there is never emptied,
    and those mount points are returned ([] once deleted)."""
    mounts = mount_points_under(path)
    if not mounts:
        shutil.rmtree(path, ignore_errors=True)
    return mounts


def check_replaceable_folder(path: str | os.PathLike) -> Path:
    """Refuse (MaterialError naming `path`) to replace the folder `path` as a whole where that
    would strand or delete what is not matview's: `path` is the working folder or holds it (the
    shell would be left in a deleted folder), or it is or holds a mount point (the disk mounted
    there would be emptied). Returns `path`."""
    path = Path(path)
    real = Path(os.path.realpath(path))
    try:
        working = Path(os.path.realpath(os.getcwd()))
    except FileNotFoundError:  # the working folder was deleted: it is nowhere under `path`
        working = None
    if working is not None and (real == working or real in working.parents):
        raise MaterialError(f"{path}: is the working folder or holds it ({working}); matview replaces this folder as a "
                            "whole, which would leave the shell in a deleted folder: run it from another folder or "
                            "choose another output folder (-o)")
    mounts = mount_points_under(path)
    if mounts:
        what = "is a mount point" if mounts[0] == path else f"holds the mount point {mounts[0]}"
        more = f" (and {len(mounts) - 1} more)" if len(mounts) > 1 else ""
        raise MaterialError(f"{path}: {what}{more}; matview replaces this folder as a whole and never deletes across "
                            "file systems: unmount it, move it out, or choose another output folder (-o)")
    return path


def replace_folder(new: Path, path: Path) -> None:
    """Put the folder `new` at `path` (a sibling), replacing the folder there, and delete the
    earlier one. Where the file system cannot exchange two names in one step, `path` is
    missing for the instant between two renames; `remove_stale_temporaries` puts the earlier
    folder back if a process dies there."""
    if not path.exists() and not path.is_symlink():
        os.rename(new, path)
        return
    if _exchange(new, path):
        remove_tree(new)
        return
    retired = Path(tempfile.mkdtemp(dir=path.parent, prefix=_temporary_prefix(path, "old")))
    os.rmdir(retired)
    os.rename(path, retired)
    try:
        os.rename(new, path)
    except BaseException:
        os.rename(retired, path)
        raise
    remove_tree(retired)


def _process_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def remove_stale_temporaries(path: str | os.PathLike) -> list[Path]:
    """Delete the `.NAME.tmp-PID-*` / `.NAME.old-PID-*` temporaries of `path` left by processes
    that died (a kill -9). If `path` is missing because one died between the two renames of
    `replace_folder`, its earlier folder is put back first. Returns what was removed."""
    path = Path(path)
    stale: dict[str, list[Path]] = {"tmp": [], "old": []}
    try:
        entries = list(path.parent.iterdir())
    except OSError:
        return []
    for entry in entries:
        for kind, found in stale.items():
            prefix = f".{path.name}.{kind}-"
            pid = entry.name[len(prefix):].split("-", 1)[0] if entry.name.startswith(prefix) else ""
            if pid.isdigit() and int(pid) != os.getpid() and not _process_alive(int(pid)):
                found.append(entry)
    if stale["old"] and not path.exists() and not path.is_symlink():
        earlier = max(stale["old"], key=lambda entry: entry.stat().st_mtime)
        os.rename(earlier, path)
        stale["old"].remove(earlier)
    removed = []
    for entry in stale["tmp"] + stale["old"]:
        if entry.is_dir() and not entry.is_symlink():
            if remove_tree(entry):
                continue  # a disk is mounted in it: left for its user, never emptied
        else:
            entry.unlink(missing_ok=True)
        removed.append(entry)
    return removed


def check_writable(path: str | os.PathLike, *, folder: bool = False) -> Path:
    """Check, before any work, that `path` (a file, or with `folder=True` a folder) can be
    written by `atomic_path`: MaterialError naming the problem if it is the wrong kind (a
    folder where a file goes, or the reverse), lies under a file, or its folder is read-only
    or not ours to write. Returns `path`."""
    path = Path(path)
    if path.is_dir() and not folder:
        raise MaterialError(f"{path}: is a folder; name an image file to write")
    if path.exists() and folder and not path.is_dir():
        raise MaterialError(f"{path}: exists and is not a folder; choose another output folder (-o)")
    existing = path.parent
    while not existing.exists():
        existing = existing.parent
    if not existing.is_dir():
        raise MaterialError(f"{path}: {existing} is a file, not a folder; choose another output path (-o)")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise MaterialError(f"{path}: cannot write in {existing} (read-only or no permission); choose another output path (-o)")
    return path


MAX_NAME_BYTES = 200  # leaves room for a temporary's `.NAME.tmp-PID-XXXXXXXX.ext` within 255 bytes
_NAME_HASH_CHARACTERS = 12


def plain_file_name(name: str, *, reserved: Collection[str] = ()) -> str:
    """`name` made one plain file name that stays in the folder it is joined to: separators and
    NUL become "_", leading dots "_" (so never "", ".", "..", a hidden file or one of matview's
    `.NAME.tmp-*` temporaries), a name in `reserved` (compared case-insensitively) gets a leading
    "_", and a name longer than MAX_NAME_BYTES (UTF-8) is cut and ended with a hash of the whole.
    A name that is already plain comes back unchanged; the same name always gives the same result."""
    text = re.sub(r"[/\\\0]", "_", name)
    dots = len(text) - len(text.lstrip("."))
    text = "_" * dots + text[dots:] or "_"
    if text.casefold() in {word.casefold() for word in reserved}:
        text = "_" + text
    encoded = text.encode("utf-8", "surrogateescape")
    if len(encoded) > MAX_NAME_BYTES:
        digest = hashlib.sha256(encoded).hexdigest()[:_NAME_HASH_CHARACTERS]
        stem, suffix = os.path.splitext(text)
        suffix = suffix if 0 < len(suffix.encode("utf-8", "surrogateescape")) <= 16 else ""  # keep an extension
        room = MAX_NAME_BYTES - _NAME_HASH_CHARACTERS - 1 - len(suffix.encode("utf-8", "surrogateescape"))
        head = (stem if suffix else text).encode("utf-8", "surrogateescape")[:room].decode("utf-8", "ignore")
        text = f"{head}-{digest}{suffix}"
    return text


def check_plain_name(name: str, what: str, *, reserved: Collection[str] = ()) -> str:
    """Refuse a `name` that is not a plain file name (`plain_file_name` would change it): a
    MaterialError naming `what`, the value and what is expected. Returns `name`."""
    if plain_file_name(name, reserved=reserved) != name:
        raise MaterialError(
            f"{what} {name!r}: expected a plain file name (no '/' or '\\', not empty, '.' or '..', not starting "
            f"with '.', at most {MAX_NAME_BYTES} bytes" + (f", not {', '.join(sorted(reserved))}" if reserved else "") + ")")
    return name


def write_text_atomic(path: str | os.PathLike, text: str) -> None:
    """Write UTF-8 `text` to `path` atomically (`atomic_path`); MaterialError naming `path`
    if the disk is full or not writable."""
    try:
        with atomic_path(path) as temp_name, open(temp_name, "w", encoding="utf-8") as handle:
            handle.write(text)
    except OSError as error:
        raise _write_error(Path(path), error.strerror or str(error)) from None


def load_photo(path: str | os.PathLike, size: int, *, linearize: bool = True,
               region: tuple[int, int, int, int] | None = None) -> torch.Tensor:
    """A photograph -> (3, size, size) float32 linear RGB.

    8/16-bit files are linearised with v^2.2 (the reference's convention; `linearize=False`
    keeps the stored values), float files are taken as linear. Grey images become 3 equal
    channels, alpha is dropped. The photo (or its `region`, (x, y, w, h) whole pixels within
    it: a crop, `matview.core.framing`) is centre-cropped to a square and resized with area
    averaging when shrinking (bilinear when enlarging), decoded in strips so a large photo
    needs little memory. Raises MaterialError for files that are not images, smaller than
    16 px on a side or past `max_image_pixels()`.
    """
    if not isinstance(size, int) or size < 1:
        raise ValueError(f"load_photo: size must be a positive int, got {size!r}")
    path = Path(path)
    image_input, spec, depth = _open_image(path)
    try:
        _check_photo_spec(path, spec)
        x, y, w, h = _region(path, spec, region)
        side = min(w, h)
        square = (x + (w - side) // 2, y + (h - side) // 2, side, side)
        return _read_photo(path, image_input, spec, linearize and not is_float_depth(depth), square, (size, size))
    finally:
        image_input.close()


def read_photo_region(path: str | os.PathLike, region: tuple[int, int, int, int], *, max_side: int | None = None,
                      linearize: bool = True) -> torch.Tensor:
    """(3, h, w) float32 linear RGB of the (x, y, w, h) pixels of a photo, decoded as
    `load_photo` decodes (in strips); with `max_side`, area-resampled so its longer side is at
    most that (the aspect kept)."""
    path = Path(path)
    image_input, spec, depth = _open_image(path)
    try:
        _check_photo_spec(path, spec)
        box = _region(path, spec, region)
        w, h = box[2], box[3]
        out = (h, w)
        if max_side is not None and max(w, h) > max_side:
            scale = max_side / max(w, h)
            out = (max(1, round(h * scale)), max(1, round(w * scale)))
        return _read_photo(path, image_input, spec, linearize and not is_float_depth(depth), box, out)
    finally:
        image_input.close()


def _check_photo_spec(path: Path, spec) -> None:
    if min(spec.height, spec.width) < MIN_PHOTO_SIDE:
        raise MaterialError(f"{path}: photo is {spec.width}x{spec.height} px; need at least {MIN_PHOTO_SIDE} px on each side")
    if spec.nchannels > 4:
        raise MaterialError(f"{path}: photo has {spec.nchannels} channels; expected grey, RGB or RGBA")


def _region(path: Path, spec, region) -> tuple[int, int, int, int]:
    """`region` (x, y, w, h) checked against the photo (the whole photo for None)."""
    if region is None:
        return 0, 0, spec.width, spec.height
    x, y, w, h = (int(v) for v in region)
    if x < 0 or y < 0 or w < 1 or h < 1 or x + w > spec.width or y + h > spec.height:
        raise ValueError(f"{path}: region {x},{y},{w},{h} is not within the photo, which is {spec.width}x{spec.height} px")
    return x, y, w, h


def _read_photo(path: Path, image_input, spec, linearize: bool, box: tuple[int, int, int, int],
                out: tuple[int, int]) -> torch.Tensor:
    """Decode the pixels of `box` (x, y, w, h) in strips of PHOTO_STRIP_ROWS rows, each
    resampled to `out` (h, w) at once (`resize` is separable), so memory stays near one strip
    whatever the photo's size."""
    width, channels = spec.width, spec.nchannels
    left, top, box_w, box_h = box
    rows = resample_weights(box_h, out[0]).to(torch.float32)
    cols = resample_weights(box_w, out[1]).to(torch.float32).T.contiguous()
    photo = torch.zeros(3, *out)
    for start in range(0, box_h, PHOTO_STRIP_ROWS):
        end = min(start + PHOTO_STRIP_ROWS, box_h)
        first = spec.y + top + start
        strip = image_input.read_scanlines(0, 0, first, first + end - start, 0, 0, channels, "float")
        if strip is None or image_input.has_error:
            raise MaterialError(f"{path}: unreadable or truncated image ({_oiio_message(image_input)})")
        strip = np.asarray(strip, dtype=np.float32).reshape(end - start, width, channels)[:, left : left + box_w]
        if not np.isfinite(strip).all():
            raise MaterialError(f"{path}: NaN/Inf values in the image")
        rgb = np.repeat(strip[:, :, :1], 3, axis=2) if channels <= 2 else strip[:, :, :3]
        if linearize:
            rgb = np.power(rgb, PHOTO_GAMMA)
        photo += rows[:, start:end] @ (torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1) @ cols)
    return photo
