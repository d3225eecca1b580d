"""Framing a photo before capture: a crop, a perspective rectification, a white balance (issue 26).

A phone photo usually shows more than the material, at an angle, under a colour cast. Three
capture settings (`matview.core.settings.CaptureSettings`) fix that before the photo is
centre-cropped and resized to the model's resolution:

- `crop = (x, y, w, h)`: the rectangle to keep, in the photo's pixels (x from the left, y from
  the top) or, when all four values are at most 1, in fractions of its width and height
  (`0.25, 0, 0.5, 1`: the middle half of the width). A crop that is not square is then
  centre-cropped to a square, as a whole photo is.
- `corners = (x1, y1, ..., x4, y4)`: the four corners of a square patch of the material as it
  appears in the photo (pixels or fractions as for the crop, any order): the photo is warped
  by the homography that takes them to a square (`homography`, `rectify`), so a material
  photographed at an angle is seen face on. The explorer takes them as four clicks.
- `white_balance = (x, y, w, h)` (a grey or white patch, pixels or fractions of the whole photo
  as for the crop, wherever it is: a grey card beside the material works) or `"auto"` (grey
  world: the per-channel medians of the framed photo's low-pass, `LOW_PASS` x `LOW_PASS` block
  means, so a flash hotspot or clipped highlight does not tint the rest): per-channel gains on
  the linear photo that make the patch grey, keeping its mean (`gains_from_means`: a patch of
  linear means (0.2, 0.4, 0.6) gives gains (2, 1, 2/3)).

Everything here works on linear (3, H, W) float tensors (`frame_photo`; files go through
`matview.core.io`, which reads only the rows a frame needs). Parsing and validation
(`parse_box`, `check_box`, `pixel_box`, ...) import nothing heavy: `CaptureSettings` checks
its fields with them before torch is loaded. Errors are ValueErrors that name the setting, its
value and, once a photo is known, the photo's size.
"""

from __future__ import annotations

import math
import numbers
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

#: grey world's low-pass: the framed photo's LOW_PASS x LOW_PASS block means
LOW_PASS = 16
#: the smallest side of a crop, a rectified quadrilateral or a photo (pixels)
MIN_SIDE = 16
#: the largest side of the intermediate square a rectification warps to before the final resize
MAX_WARP_SIDE = 4096
#: white balance refuses a patch whose channel mean is below this (black in that channel)
MIN_PATCH_MEAN = 1e-4
AUTO = "auto"


def _numbers(value: Any, count: int, what: str, example: str) -> tuple[float, ...]:
    if isinstance(value, str):
        value = parse_numbers(value, count, what, example)
    try:
        values = tuple(value)
    except TypeError:
        raise ValueError(f"{what} must be {count} numbers like {example}, got {value!r}") from None
    if len(values) != count or not all(isinstance(v, numbers.Real) and not isinstance(v, bool) for v in values):
        raise ValueError(f"{what} must be {count} numbers like {example}, got {_show(value)}")
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"{what} must be finite numbers, got {_show(values)}")
    return tuple(float(v) if not float(v).is_integer() else int(v) for v in values)


def parse_numbers(text: str, count: int, what: str, example: str) -> tuple[float, ...]:
    """`count` comma-separated numbers of `text` (ValueError naming `what` and an example)."""
    parts = [part.strip() for part in str(text).split(",")]
    try:
        values = [float(part) for part in parts]
    except ValueError:
        values = []
    if len(values) != count:
        raise ValueError(f"{what} wants {count} comma-separated numbers like {example}, got {text!r}")
    return tuple(int(v) if v.is_integer() else v for v in values)


def _show(values: Any) -> str:
    try:
        return ",".join(f"{v:g}" for v in values)
    except (TypeError, ValueError):
        return repr(values)


def is_fraction(values: tuple[float, ...]) -> bool:
    """Whether `values` are fractions of the photo (all at most 1) rather than pixels."""
    return all(abs(v) <= 1 for v in values)


def _check_units(values: tuple[float, ...], what: str) -> None:
    if not is_fraction(values):
        odd = [v for v in values if not float(v).is_integer()]
        if odd:
            raise ValueError(f"{what} {_show(values)}: {odd[0]:g} is not a whole pixel; give all values in pixels "
                             "or all as fractions of the photo (0..1)")


def check_box(value: Any, what: str = "crop") -> tuple[float, ...]:
    """A rectangle (x, y, w, h) as a tuple, in pixels or fractions (see the module doc): x, y >= 0,
    w, h > 0, fractions within the photo. ValueError naming `what` and the value."""
    box = _numbers(value, 4, what, "X,Y,W,H (e.g. 100,50,400,400 or 0.25,0.1,0.5,0.5)")
    _check_units(box, what)
    x, y, w, h = box
    if x < 0 or y < 0 or w <= 0 or h <= 0:
        raise ValueError(f"{what} {_show(box)}: X and Y must be >= 0 and W and H > 0 (X,Y: the top-left corner; "
                         "W,H: the size)")
    if is_fraction(box) and (x + w > 1 + 1e-9 or y + h > 1 + 1e-9):
        raise ValueError(f"{what} {_show(box)} (fractions of the photo) reaches past the photo: X+W = {x + w:g}, "
                         f"Y+H = {y + h:g}; both must be at most 1")
    return box


def check_corners(value: Any) -> tuple[float, ...]:
    """Four corners (x1, y1, ..., x4, y4) as a tuple, none negative: fractions of the photo when
    all are at most 1, else pixels (points between pixels too: 70.5 is the middle of column 70)."""
    corners = _numbers(value, 8, "corners", "X1,Y1,X2,Y2,X3,Y3,X4,Y4 (the four corners of a square patch)")
    if any(v < 0 for v in corners):
        raise ValueError(f"corners {_show(corners)}: coordinates must be >= 0 (pixels or fractions from the top-left)")
    return corners


def check_white_balance(value: Any) -> str | tuple[float, ...]:
    """`"auto"` or a grey patch (x, y, w, h) (`check_box`)."""
    if isinstance(value, str) and value.strip().lower() == AUTO:
        return AUTO
    return check_box(value, "white balance patch")


def pixel_box(box: tuple[float, ...], width: int, height: int, what: str = "crop",
              photo: str | os.PathLike | None = None) -> tuple[int, int, int, int]:
    """`box` (`check_box`) in whole pixels of a `width` x `height` photo: fractions are scaled
    and rounded. ValueError naming the value and the photo's size if it reaches past the photo
    or is smaller than MIN_SIDE pixels a side (a grey patch may be as small as 1 pixel)."""
    box = check_box(box, what)
    name = f"{photo}: " if photo is not None else ""
    unit = "fractions" if is_fraction(box) else "pixels"
    if is_fraction(box):
        x, y = round(box[0] * width), round(box[1] * height)
        w, h = round((box[0] + box[2]) * width) - x, round((box[1] + box[3]) * height) - y
    else:
        x, y, w, h = (int(v) for v in box)
        if x + w > width or y + h > height:
            raise ValueError(f"{name}{what} {_show(box)} (pixels) reaches past the photo, which is {width}x{height} px: "
                             f"X+W = {x + w} (at most {width}), Y+H = {y + h} (at most {height})")
    smallest = 1 if what.startswith("white") else MIN_SIDE
    if w < smallest or h < smallest:
        raise ValueError(f"{name}{what} {_show(box)} ({unit}) is {w}x{h} px of the {width}x{height} px photo; it must "
                         f"be at least {smallest} px on each side")
    return x, y, w, h


def pixel_corners(corners: tuple[float, ...], width: int, height: int,
                  photo: str | os.PathLike | None = None) -> list[tuple[float, float]]:
    """The corners in pixels of a `width` x `height` photo, ordered top-left, top-right,
    bottom-right, bottom-left (`order_corners`); ValueError if one lies outside the photo, or
    they do not outline a convex quadrilateral at least MIN_SIDE pixels across."""
    corners = check_corners(corners)
    name = f"{photo}: " if photo is not None else ""
    scale = (width, height) if is_fraction(corners) else (1, 1)
    points = [(corners[i] * scale[0], corners[i + 1] * scale[1]) for i in range(0, 8, 2)]
    for x, y in points:
        if x > width or y > height:
            raise ValueError(f"{name}corner ({x:g}, {y:g}) lies outside the photo, which is {width}x{height} px")
    ordered = order_corners(points)
    sides = [math.dist(ordered[i], ordered[(i + 1) % 4]) for i in range(4)]
    if min(sides) < MIN_SIDE:
        raise ValueError(f"{name}corners {_show(corners)}: a side of the quadrilateral is {min(sides):.1f} px; the "
                         f"corners must be at least {MIN_SIDE} px apart")
    return ordered


def order_corners(points) -> list[tuple[float, float]]:
    """Four (x, y) image points (y down) in the order top-left, top-right, bottom-right,
    bottom-left: clockwise on screen around their centroid, from the one nearest the top-left.
    ValueError if they are not the corners of a convex quadrilateral."""
    points = [(float(x), float(y)) for x, y in points]
    if len(points) != 4:
        raise ValueError(f"need 4 corners, got {len(points)}")
    cx, cy = sum(p[0] for p in points) / 4, sum(p[1] for p in points) / 4
    ordered = sorted(points, key=lambda p: math.atan2(p[1] - cy, p[0] - cx))
    start = min(range(4), key=lambda i: ordered[i][0] + ordered[i][1])
    ordered = ordered[start:] + ordered[:start]
    crosses = []
    for i in range(4):
        (ax, ay), (bx, by), (qx, qy) = ordered[i], ordered[(i + 1) % 4], ordered[(i + 2) % 4]
        crosses.append((bx - ax) * (qy - by) - (by - ay) * (qx - bx))
    if not all(c > 0 for c in crosses):
        shown = ", ".join(f"({x:g}, {y:g})" for x, y in points)
        raise ValueError(f"corners {shown} do not outline a convex quadrilateral (three in a line, or one inside the "
                         "others): click the four corners of a square patch of the material")
    return ordered


# ---- the maths, on tensors ---------------------------------------------------------------------


def homography(source, target):
    """(3, 3) float64 tensor H with target ~ H @ [source, 1] for four point pairs ((4, 2) each,
    any array-like): the direct linear transform, h33 = 1."""
    import torch

    src = torch.as_tensor(source, dtype=torch.float64).reshape(4, 2)
    dst = torch.as_tensor(target, dtype=torch.float64).reshape(4, 2)
    rows, rhs = [], []
    for (x, y), (u, v) in zip(src.tolist(), dst.tolist()):
        rows.append([x, y, 1, 0, 0, 0, -u * x, -u * y])
        rows.append([0, 0, 0, x, y, 1, -v * x, -v * y])
        rhs += [u, v]
    h = torch.linalg.solve(torch.tensor(rows, dtype=torch.float64), torch.tensor(rhs, dtype=torch.float64))
    return torch.cat([h, h.new_ones(1)]).reshape(3, 3)


def warp_points(h, points):
    """(N, 2) points through homography `h` (3, 3): (N, 2) float64."""
    import torch

    points = torch.as_tensor(points, dtype=torch.float64).reshape(-1, 2)
    mapped = torch.cat([points, points.new_ones(len(points), 1)], dim=1) @ torch.as_tensor(h, dtype=torch.float64).T
    return mapped[:, :2] / mapped[:, 2:]


def rectify(image, corners, side: int):
    """(3, side, side): `image` (C, H, W) warped so the quadrilateral `corners` (4 (x, y)
    points in its pixel coordinates, x from 0 at the left edge to W at the right one; ordered
    top-left, top-right, bottom-right, bottom-left) fills the square. Bilinear; the output
    pixel centres map through the homography from the unit square to the corners."""
    import torch
    import torch.nn.functional as F

    channels, height, width = image.shape
    h = homography([(0, 0), (1, 0), (1, 1), (0, 1)], corners)
    steps = (torch.arange(side, dtype=torch.float64) + 0.5) / side
    v, u = torch.meshgrid(steps, steps, indexing="ij")
    xy = warp_points(h, torch.stack([u.flatten(), v.flatten()], dim=1))
    grid = torch.stack([2 * xy[:, 0] / width - 1, 2 * xy[:, 1] / height - 1], dim=1).reshape(1, side, side, 2)
    warped = F.grid_sample(image[None].to(torch.float32), grid.to(torch.float32), mode="bilinear",
                           padding_mode="border", align_corners=False)
    return warped[0]


def gains_from_means(means, what: str = "white balance patch"):
    """(3,) float32 gains that make linear channel means `means` grey, keeping their average:
    gain_c = mean(means) / means_c. ValueError if a channel is black."""
    import torch

    means = torch.as_tensor(means, dtype=torch.float64).reshape(3)
    if not bool(torch.isfinite(means).all()) or float(means.min()) < MIN_PATCH_MEAN:
        channel = ("red", "green", "blue")[int(means.argmin())]
        raise ValueError(f"{what} is black in the {channel} channel (linear means {_show(means.tolist())}): choose a "
                         "grey or white patch")
    return (means.mean() / means).to(torch.float32)


def grey_world_gains(photo, low_pass: int = LOW_PASS):
    """(3,) gains of grey world on a linear (3, H, W) photo: the per-channel medians of its
    `low_pass` x `low_pass` block means (`matview.core.maps.resize`), made grey."""
    import torch

    from matview.core.maps import resize

    photo = torch.as_tensor(photo, dtype=torch.float32)
    low = resize(photo, min(low_pass, *photo.shape[-2:])) if min(photo.shape[-2:]) > low_pass else photo
    return gains_from_means(low.flatten(1).median(dim=1).values, "the photo (automatic white balance)")


# ---- photos --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Framing:
    """A capture's framing: crop, corners and white balance as `CaptureSettings` holds them
    (None: not asked for). `Framing.of(settings)` reads them from a CaptureSettings."""

    crop: tuple[float, ...] | None = None
    corners: tuple[float, ...] | None = None
    white_balance: str | tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        if self.crop is not None:
            set_(self, "crop", check_box(self.crop, "crop"))
        if self.corners is not None:
            set_(self, "corners", check_corners(self.corners))
        if self.white_balance is not None:
            set_(self, "white_balance", check_white_balance(self.white_balance))
        if self.crop is not None and self.corners is not None:
            raise ValueError("give a crop or four corners, not both (the corners frame the material themselves)")

    @classmethod
    def of(cls, settings: Any) -> Framing:
        return cls(getattr(settings, "crop", None), getattr(settings, "corners", None),
                   getattr(settings, "white_balance", None))

    def __bool__(self) -> bool:
        return self.crop is not None or self.corners is not None or self.white_balance is not None


@dataclass
class FramedPhoto:
    """photo: linear (3, S, S) float32; record: what was done in pixels of the photo
    ({"size": [W, H], "crop": [x, y, w, h] | None, "corners": [[x, y] x 4] | None,
    "white_balance_gains": [r, g, b] | None})."""

    photo: Any
    record: dict = field(default_factory=dict)


def frame_photo(source, size: int, framing: Framing | None = None, *, gains=None) -> FramedPhoto:
    """The photo `source` (a path or a linear (3, H, W) tensor) framed (`Framing`) and resized
    to (3, size, size): crop or rectification, then the centre square, then area resampling,
    then the white balance's gains (given `gains` override it: a flash-no-flash pair shares the
    flash photo's). Files are read through `matview.core.io` (only the rows a frame needs;
    MaterialError for unreadable files); bad framing is a ValueError naming the value and the
    photo's size."""
    import torch

    from matview.core import io
    from matview.core.maps import center_crop_square, resize

    framing = framing or Framing()
    is_file = isinstance(source, (str, os.PathLike))
    name = Path(source) if is_file else None
    if is_file:
        width, height = io.image_size(source)
    else:
        source = torch.as_tensor(source).to(torch.float32)
        height, width = source.shape[-2:]
    record: dict = {"size": [int(width), int(height)], "crop": None, "corners": None, "white_balance_gains": None}

    def region(box: tuple[int, int, int, int], max_side: int | None = None):
        x, y, w, h = box
        if is_file:
            return io.read_photo_region(source, box, max_side=max_side)
        part = source[:, y : y + h, x : x + w]
        if max_side is not None and max(w, h) > max_side:
            part = resize(part, (max(1, round(h * max_side / max(w, h))), max(1, round(w * max_side / max(w, h)))))
        return part

    if framing.corners is not None:
        quad = pixel_corners(framing.corners, width, height, name)
        record["corners"] = [[round(x, 3), round(y, 3)] for x, y in quad]
        left, top = max(0, math.floor(min(x for x, _ in quad))), max(0, math.floor(min(y for _, y in quad)))
        right, bottom = min(width, math.ceil(max(x for x, _ in quad))), min(height, math.ceil(max(y for _, y in quad)))
        limit = min(MAX_WARP_SIDE, max(4 * size, 1024))
        part = region((left, top, right - left, bottom - top), max_side=limit)
        sx, sy = part.shape[-1] / (right - left), part.shape[-2] / (bottom - top)
        local = [((x - left) * sx, (y - top) * sy) for x, y in quad]
        longest = max(math.dist(local[i], local[(i + 1) % 4]) for i in range(4))
        side = int(min(limit, max(size, round(longest))))
        photo = resize(rectify(part, local, side), size)
    elif framing.crop is not None:
        box = pixel_box(framing.crop, width, height, "crop", name)
        record["crop"] = list(box)
        if is_file:
            photo = io.load_photo(source, size, region=box)
        else:
            photo = resize(center_crop_square(region(box)), size)
    else:
        photo = io.load_photo(source, size) if is_file else resize(center_crop_square(source), size)

    if gains is None and framing.white_balance is not None:
        if framing.white_balance == AUTO:
            gains = grey_world_gains(photo)
        else:
            patch = pixel_box(framing.white_balance, width, height, "white balance patch", name)
            gains = gains_from_means(region(patch, max_side=512).flatten(1).mean(dim=1),
                                     f"white balance patch {_show(framing.white_balance)}")
    if gains is not None:
        gains = torch.as_tensor(gains, dtype=torch.float32).reshape(3)
        photo = photo * gains[:, None, None]
        record["white_balance_gains"] = [round(float(g), 6) for g in gains]
    return FramedPhoto(photo.contiguous(), record)
