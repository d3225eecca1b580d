"""Image files through OpenImageIO: reading with clear errors, atomic writes, photo loading.

No material logic lives here (see `matview.materials`). Depth names, shared by reading and
writing: 8 and 16 (unsigned integer, values mapped to [0, 1]), "half" and "float" (raw
values). Formats follow the file extension: .png (8/16), .jpg/.jpeg (8), .tif/.tiff
(8/16/half/float; OpenImageIO stores TIFF "half" as 32-bit float), .exr (half/float).
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import OpenImageIO as oiio
import torch

from matview.maps import center_crop_square, resize

Depth = int | str
MIN_PHOTO_SIDE = 16
PHOTO_GAMMA = 2.2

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
    message = (handle.geterror() if handle is not None else "") or oiio.geterror()
    return " ".join(message.split()) or "unknown OpenImageIO error"


def read_image_and_depth(path: str | os.PathLike) -> tuple[np.ndarray, Depth]:
    """Read the first subimage of `path` -> ((H, W, C) float32, depth).

    8/16-bit integer files come back in [0, 1]; half/float files as stored (raw).
    Raises MaterialError naming the file for a missing file, an unreadable, truncated or
    unsupported file, and NaN/Inf values.
    """
    path = Path(path)
    if not path.exists():
        raise MaterialError(f"{path}: no such file")
    if not path.is_file():
        raise MaterialError(f"{path}: not a file")
    image_input = oiio.ImageInput.open(str(path))
    if image_input is None:
        raise MaterialError(f"{path}: cannot read as an image: not an image, an unsupported format or a truncated file ({_oiio_message(None)})")
    try:
        spec = image_input.spec()
        pixels = image_input.read_image(0, 0, 0, spec.nchannels, "float")
        failed = pixels is None or image_input.has_error
        message = _oiio_message(image_input) if failed else ""
    finally:
        image_input.close()
    if failed:
        raise MaterialError(f"{path}: unreadable or truncated image ({message})")
    type_name = str(spec.format)
    if type_name in _INTEGER_DEPTHS:
        depth: Depth = _INTEGER_DEPTHS[type_name]
    elif type_name in _FLOAT_DEPTHS:
        depth = _FLOAT_DEPTHS[type_name]
    else:
        raise MaterialError(f"{path}: unsupported pixel type {type_name} (expected 8/16-bit unsigned, half or float)")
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
    """Write (H, W, C) (or (H, W)) values to `path` atomically (temp file + os.replace).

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
    extension = path.suffix.lower()
    if extension == ".exr":
        spec.attribute("compression", "zip")
    elif extension in (".tif", ".tiff"):
        spec.attribute("compression", "zip")
        spec.attribute("tiff:write_exif", 0)
    elif extension in (".jpg", ".jpeg"):
        spec.attribute("Compression", "jpeg:95")
    with atomic_path(path) as temp_name:
        image_output = oiio.ImageOutput.create(str(path))
        if image_output is None:
            raise MaterialError(f"{path}: cannot create a writer ({_oiio_message(None)})")
        ok = image_output.open(str(temp_name), spec) and image_output.write_image(pixels)
        ok = image_output.close() and ok
        if not ok:
            raise MaterialError(f"{path}: writing failed ({_oiio_message(image_output)})")


@contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside `path` to write to; on success it replaces `path` in one
    rename (with a new file's permissions, 0666 less the umask), on error it is removed, so
    `path` is never half-written. Creates the parent folder."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    descriptor, temp_name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=f".tmp{path.suffix}")
    os.close(descriptor)
    try:
        yield Path(temp_name)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(temp_name, 0o666 & ~umask)
        os.replace(temp_name, path)
    except BaseException:
        Path(temp_name).unlink(missing_ok=True)
        raise


def write_text_atomic(path: str | os.PathLike, text: str) -> None:
    """Write UTF-8 `text` to `path` atomically (`atomic_path`), flushed to disk first."""
    with atomic_path(path) as temp_name, open(temp_name, "w", encoding="utf-8") as handle:
        handle.write(text)
        handle.flush()
        os.fsync(handle.fileno())


def load_photo(path: str | os.PathLike, size: int, *, linearize: bool = True) -> torch.Tensor:
    """A photograph -> (3, size, size) float32 linear RGB.

    8/16-bit files are linearised with v^2.2 (the reference's convention; `linearize=False`
    keeps the stored values), float files are taken as linear. Grey images become 3 equal
    channels, alpha is dropped. The photo is centre-cropped to a square and resized with
    area averaging when shrinking (bilinear when enlarging). Raises MaterialError for
    files that are not images or smaller than 16 px on a side.
    """
    if not isinstance(size, int) or size < 1:
        raise ValueError(f"load_photo: size must be a positive int, got {size!r}")
    pixels, depth = read_image_and_depth(path)
    height, width, channels = pixels.shape
    if min(height, width) < MIN_PHOTO_SIDE:
        raise MaterialError(f"{path}: photo is {width}x{height} px; need at least {MIN_PHOTO_SIDE} px on each side")
    if channels in (1, 2):
        rgb = np.repeat(pixels[:, :, :1], 3, axis=2)
    elif channels in (3, 4):
        rgb = pixels[:, :, :3]
    else:
        raise MaterialError(f"{path}: photo has {channels} channels; expected grey, RGB or RGBA")
    if linearize and not is_float_depth(depth):
        rgb = np.power(rgb, PHOTO_GAMMA)
    photo = torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1)
    return resize(center_crop_square(photo), size).contiguous()
