"""The evaluation's references and inputs: the material folders of a dataset, and each one's
input photo(s): the folder's real flash photo `photos/00.png` where the variant's one input is a
flash photo, else the reference rendered under the variant's lighting."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from matview.core import variants
from matview.core.geometry import auto_exposure
from matview.core.io import MaterialError, load_photo
from matview.core.maps import SVBRDF
from matview.core.materials import detect_layout
from matview.core.variants import Variant
from matview.render import render_colocated
from matview.render.envlight import render_environment

INPUT_PHOTO = Path("photos") / "00.png"
ENV_SAMPLES = 64


def find_materials(dataset: str | os.PathLike) -> list[Path]:
    """The material folders of `dataset` (sorted by name), or [dataset] if it is one itself.
    MaterialError if there are none."""
    dataset = Path(dataset)
    if not dataset.is_dir():
        raise MaterialError(f"{dataset}: not a folder; expected a folder of material folders (MatFusion layout)")

    def is_material(folder: Path) -> bool:
        try:
            detect_layout(folder)
        except MaterialError:
            return False
        return True

    if is_material(dataset):
        return [dataset]
    found = sorted(child for child in dataset.iterdir() if child.is_dir() and is_material(child))
    if not found:
        raise MaterialError(f"{dataset}: no material folders inside (each needs diffuse/specular/roughness/normals maps or a metal-rough set)")
    return found


def render_inputs(reference: Tensor, variant: Variant | str, *, camera_distance: float, envmap: Any = None) -> list[Tensor]:
    """The input photo(s) rendered from a reference (10, H, W) under the variant's lighting,
    linear (3, H, W) each: colocated — the flash at the camera, clipped; natural — direct
    light of `envmap` (an `EnvironmentMap`) with self-shadowing, exposed to the reference's
    95th-percentile white point; flash-no-flash — [the flash render, the natural render]."""
    variant = variants.get(variant)
    if not variant.conditional:
        raise ValueError("the unconditional variant takes no input photo; evaluate a conditional variant")
    flash = render_colocated(reference, float(camera_distance)).clamp(0.0, 1.0)
    if not variant.needs_envmap:
        return [flash]
    if envmap is None:
        raise ValueError(f"rendering the {variant} variant's input needs an environment map (--envmap FILE.exr)")
    generator = torch.Generator().manual_seed(0)
    natural = render_environment(reference, envmap, num_samples=ENV_SAMPLES, camera_distance=camera_distance, generator=generator)
    natural = (natural * auto_exposure(natural)[..., None, None, None]).clamp(0.0, 1.0)
    return [flash, natural] if variant.has_flash else [natural]


def material_inputs(
    folder: Path, reference: Tensor, variant: Variant | str, *, size: int, camera_distance: float, envmap: Any = None
) -> tuple[list[Tensor], str]:
    """(linear input photos at size², "photo" or "rendered"): the real `photos/00.png` (a flash
    photo) for a variant whose one input is a flash photo (colocated) when the folder has one,
    else `render_inputs`."""
    photo_path = folder / INPUT_PHOTO
    variant = variants.get(variant)
    if variant.has_flash and variant.photos_needed == 1 and photo_path.is_file():  # a flash photo is the whole input
        return [load_photo(photo_path, size)], "photo"
    return render_inputs(reference, variant, camera_distance=camera_distance, envmap=envmap), "rendered"



def downsampled(maps: Tensor, size: int) -> Tensor:
    """(..., 10, H, W) SVBRDF maps area-averaged to size² (normals renormalised); as is at H = size."""
    if maps.shape[-1] == size and maps.shape[-2] == size:
        return maps
    return SVBRDF(maps).resized(size).tensor
