"""Pixels for the explorer's cards: SVBRDF maps and renders as display images, and PNG/JPEG bytes."""

from __future__ import annotations

import base64
import io

import numpy as np

from matview.core.geometry import to_display as display_transfer


def to_display(linear: np.ndarray) -> np.ndarray:
    """(..., 3) linear values in [0, 1] -> (..., 3) uint8 encoded with the display transfer
    (`matview.core.geometry.to_display`: clip, gamma 2.2), for numpy pixels."""
    return (display_transfer(np.asarray(linear)) * 255.0 + 0.5).astype(np.uint8)


def map_image(maps: np.ndarray, part: str) -> np.ndarray:
    """(10, H, W) SVBRDF -> (H, W, 3) uint8 image of one map, encoded as in the MatFusion layout:
    albedos gamma 2.2, roughness linear grey, normals n·0.5 + 0.5."""
    if part == "diffuse":
        return to_display(np.moveaxis(maps[0:3], 0, -1))
    if part == "specular":
        return to_display(np.moveaxis(maps[3:6], 0, -1))
    if part == "roughness":
        grey = np.clip(maps[6], 0.0, 1.0)
        return (np.repeat(grey[..., None], 3, axis=-1) * 255.0 + 0.5).astype(np.uint8)
    if part == "normals":
        return (np.clip(np.moveaxis(maps[7:10], 0, -1) * 0.5 + 0.5, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    raise ValueError(f"unknown map {part!r}; expected diffuse, specular, roughness or normals")


PLACEHOLDER_LEVEL = 64  # the grey of a card before its first sampler step
PICKED_FRAME = np.array([26, 143, 79], dtype=np.uint8)  # the frame around the picked card's image


def placeholder(size: int, level: int = PLACEHOLDER_LEVEL) -> np.ndarray:
    """(size, size, 3) uint8 flat grey: a card before its first sampler step."""
    return np.full((size, size, 3), level, dtype=np.uint8)


def encode(image: np.ndarray, fmt: str | None = None) -> tuple[bytes, str]:
    """(H, W, 3) uint8 -> (bytes, format). Small images go as PNG (lossless, cheap), large ones
    as JPEG (faster to encode and send while the light moves)."""
    from PIL import Image

    height, width = image.shape[:2]
    fmt = fmt or ("png" if height * width <= 128 * 128 else "jpeg")
    buffer = io.BytesIO()
    picture = Image.fromarray(np.ascontiguousarray(image[..., :3]))
    if fmt == "png":
        picture.save(buffer, format="PNG", compress_level=1)
    elif fmt == "jpeg":
        picture.save(buffer, format="JPEG", quality=90)
    else:
        raise ValueError(f"unknown image format {fmt!r}; expected png or jpeg")
    return buffer.getvalue(), fmt


def data_url(image: np.ndarray, fmt: str | None = None) -> bytes:
    """(H, W, 3) uint8 -> b"data:image/...;base64,..." for an `ipywidgets.Image(format="url")`.
    Chromium shows data URLs without the blob fetch that `format="png"` images go through, which
    keeps up better when many card images change at once."""
    data, fmt = encode(image, fmt)
    return b"data:image/" + fmt.encode() + b";base64," + base64.b64encode(data)


def decode_data_url(url: bytes | str) -> np.ndarray:
    """Inverse of `data_url`: the (H, W, 3) uint8 pixels."""
    from PIL import Image

    text = url.decode() if isinstance(url, (bytes, bytearray, memoryview)) else url
    if not text.startswith("data:image/") or ";base64," not in text:
        raise ValueError(f"not a base64 image data URL: {text[:40]!r}")
    payload = base64.b64decode(text.split(";base64,", 1)[1])
    return np.asarray(Image.open(io.BytesIO(payload)).convert("RGB"))


CORNER_COLOUR = np.array([255, 64, 160], dtype=np.uint8)  # the clicked corners and their outline on the photo


def draw_corners(image: np.ndarray, points, *, radius: int = 3, closed: bool = False) -> np.ndarray:
    """A copy of `image` (H, W, 3) uint8 with `points` ((x, y) in its pixels, x from the left
    edge) marked by squares of side 2·radius + 1 and joined by lines in CORNER_COLOUR, the last
    back to the first when `closed` (the four corners of a rectification)."""
    out = np.array(image, copy=True)
    height, width = out.shape[:2]
    points = [(float(x), float(y)) for x, y in points]
    segments = list(zip(points, points[1:] + points[:1] if closed else points[1:]))
    for (x0, y0), (x1, y1) in segments:
        count = int(max(abs(x1 - x0), abs(y1 - y0))) + 2
        xs = np.clip(np.linspace(x0, x1, count).astype(int), 0, width - 1)
        ys = np.clip(np.linspace(y0, y1, count).astype(int), 0, height - 1)
        out[ys, xs] = CORNER_COLOUR
    for x, y in points:
        col, row = int(np.clip(x, 0, width - 1)), int(np.clip(y, 0, height - 1))
        out[max(0, row - radius) : row + radius + 1, max(0, col - radius) : col + radius + 1] = CORNER_COLOUR
    return out
