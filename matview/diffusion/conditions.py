"""Photos → the condition tensor each model variant is trained with (DESIGN §5, model space).

| variant          | photos                   | condition channels                              |
|------------------|--------------------------|-------------------------------------------------|
| unconditional    | none                     | none (the model gets cond=None)                 |
| colocated        | flash photo              | photo·2−1 (3), halfway map (3, raw unit vector) |
| natural          | photo                    | photo·2−1 (3)                                   |
| flash-no-flash   | flash photo, no-flash    | flash·2−1 (3), no-flash·2−1 (3)                 |

Photos are linear RGB (3, H, W) (`matview.io.load_photo` linearises 8-bit files with v^2.2)
and are clipped to [0, 1] before the ·2−1 map, like the reference's clipped renders.

Exposure: with `normalize_exposure=True` the photos are first divided by the reference's white
point (95th percentile of all channel values × 1.2; for a pair, the flash photo's, applied to
both). `matview.capture` does this for natural and flash/no-flash photos, because those models
are trained on white-point-normalised photos (`training/conditions.py`, like the reference's
loader); colocated photos are used as they are (that model is trained on raw unit-light
renders and normalised ones under random exposure). The default (False) is the plain layout.

Flash/no-flash order: the reference's mode (`RENDERED_OTHER_IMAGES`) concatenates its inputs
`['render', 'other_render']`; its training loader (`train_rendered_fnf.yml`, `flash_weight:
1.0`) makes `render` the flash-lit image of the primary view and `other_render` the second,
homography-aligned image of the pair. Hence flash first, no-flash second.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

DEFAULT_CAMERA_DISTANCE = 2.414

CONDITION_CHANNELS = {"unconditional": 0, "colocated": 6, "natural": 3, "flash-no-flash": 6}
PHOTO_ROLES: dict[str, tuple[str, ...]] = {
    "unconditional": (),
    "colocated": ("a flash photo (flash next to the lens)",),
    "natural": ("a photo under the ambient light",),
    "flash-no-flash": ("the flash photo", "the no-flash photo of the same view"),
}


def check_variant(variant: str) -> int:
    """The number of condition channels of `variant`; ValueError naming the choices otherwise."""
    if variant not in CONDITION_CHANNELS:
        raise ValueError(f"unknown variant {variant!r}: expected one of {', '.join(CONDITION_CHANNELS)}")
    return CONDITION_CHANNELS[variant]


def photos_needed(variant: str) -> int:
    """How many photos `variant` takes (0, 1 or 2)."""
    check_variant(variant)
    return len(PHOTO_ROLES[variant])


def check_photo_count(variant: str, count: int) -> None:
    """ValueError, saying what the variant wants, unless `count` photos fit `variant`."""
    wanted = photos_needed(variant)
    if count == wanted:
        return
    if wanted == 0:
        raise ValueError(f"the unconditional variant takes no photos, got {count}; use --variant colocated, natural or flash-no-flash")
    roles = " and ".join(PHOTO_ROLES[variant])
    hint = {
        "colocated": "; for a flash/no-flash pair use --variant flash-no-flash",
        "natural": "; for a flash/no-flash pair use --variant flash-no-flash",
        "flash-no-flash": "; for a single photo use --variant colocated (flash) or natural",
    }[variant]
    plural = "photo" if wanted == 1 else "photos"
    raise ValueError(f"the {variant} variant takes {wanted} {plural} ({roles}), got {count}{hint}")


def white_point(photo: Tensor) -> Tensor:
    """The reference's exposure white point of a linear photo (3, H, W): the 95th percentile
    of all its channel values × 1.2, a scalar tensor."""
    flat = photo.flatten().to(torch.float32)
    return torch.kthvalue(flat, (flat.numel() - 1) * 95 // 100 + 1).values * 1.2


def normalize_photo(photo: Tensor) -> Tensor:
    """A linear photo clipped to [0, 1], float32, (3, H, W)."""
    return photo.to(torch.float32).clamp(0.0, 1.0)


def _check_photos(photos: Sequence[Tensor]) -> list[Tensor]:
    checked = []
    for index, photo in enumerate(photos):
        if not isinstance(photo, Tensor) or photo.ndim != 3 or photo.shape[0] != 3:
            shape = tuple(photo.shape) if isinstance(photo, Tensor) else type(photo).__name__
            raise ValueError(f"photo {index + 1}: expected a linear RGB tensor (3, H, W), got {shape}")
        if not torch.isfinite(photo).all():
            raise ValueError(f"photo {index + 1}: contains NaN or infinite values")
        checked.append(photo.to(torch.float32))
    sizes = {tuple(photo.shape[1:]) for photo in checked}
    if len(sizes) > 1:
        raise ValueError(f"photos must have the same size, got {' and '.join(f'{w}x{h}' for h, w in sorted(sizes))}")
    return checked


def build_condition(
    variant: str,
    photos: Sequence[Tensor],
    *,
    camera_distance: float = DEFAULT_CAMERA_DISTANCE,
    normalize_exposure: bool = False,
) -> Tensor | None:
    """The model-space condition for `variant`: (k, H, W) float32, or None for unconditional.

    photos: linear RGB (3, H, W) tensors, as many as the variant takes (see `PHOTO_ROLES`).
    camera_distance: camera (and colocated flash) distance in units where the material spans
    [−1, 1]² (2.414 ≈ a 45° field of view); it shapes the colocated halfway map.
    normalize_exposure: divide the photos by the first photo's white point first (see the
    module doc; `matview.capture` sets it for natural and flash-no-flash).
    """
    check_variant(variant)
    photos = list(photos)
    check_photo_count(variant, len(photos))
    if variant == "unconditional":
        return None
    photos = _check_photos(photos)
    if normalize_exposure:
        white = white_point(photos[0])
        if white > 0:
            photos = [photo / white for photo in photos]
    photos = [normalize_photo(photo) for photo in photos]
    centered = [photo * 2.0 - 1.0 for photo in photos]
    if variant == "colocated":
        if not camera_distance > 0:
            raise ValueError(f"camera distance must be positive, got {camera_distance}")
        from matview.render import halfway_map

        height, width = photos[0].shape[1:]
        halfway = halfway_map(height, width, float(camera_distance), device=photos[0].device, dtype=torch.float32)
        centered.append(halfway)
    return torch.cat(centered, dim=0)
