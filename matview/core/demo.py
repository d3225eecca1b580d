"""The bundled demo sample (`matview/samples/`, synthetic, see its README): the photos each
variant takes (each variant's `sample_photos`), the known material they were rendered from,
and a one-material evaluation set.

    from matview.core import demo
    demo.photos("flash-no-flash")   # [.../pair-flash.png, .../pair-no-flash.png]
    demo.material()                 # (10, 256, 256) SVBRDF the photos show

Importing this module loads nothing heavy (the explorer finds its default photo here).
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import TYPE_CHECKING

from matview.core import variants
from matview.core.variants import Variant

if TYPE_CHECKING:
    from torch import Tensor

SAMPLES = Path(__file__).resolve().parents[1] / "samples"
MATERIAL_FOLDER = SAMPLES / "material"
#: the bundled photo names per variant name, in the order `capture` takes them (derived from the
#: variants' `sample_photos`; the variants without any are left out)
PHOTOS: dict[str, tuple[str, ...]] = {v.name: v.sample_photos for v in variants.VARIANTS.values() if v.sample_photos}
DATASET_MATERIAL = "demo-brick"


def photos(variant: Variant | str = variants.COLOCATED) -> list[Path]:
    """The bundled photo paths for a conditional `variant` (a Variant or its name): its
    `sample_photos` in `matview/samples/`. ValueError naming the variants that have some."""
    name = variant.name if isinstance(variant, Variant) else variant
    found = variant if isinstance(variant, Variant) else variants.VARIANTS.get(name)
    if found is None or not found.sample_photos:
        raise ValueError(f"no bundled photos for variant {name!r}: expected one of {', '.join(PHOTOS)}")
    return [SAMPLES / file for file in found.sample_photos]


def material(size: int | None = None) -> Tensor:
    """The (10, H, W) SVBRDF every bundled photo was rendered from (256², or `size`²)."""
    from matview.core.materials import load_material

    return load_material(MATERIAL_FOLDER, size).tensor


def dataset(folder: str | os.PathLike) -> Path:
    """Write a one-material evaluation set into `folder` (for `matview.evaluation.evaluate.evaluate`): the
    demo material in the MatFusion layout with the flash photo as its `photos/00.png`; returns
    `folder`. Rewrites the files when they are already there."""
    target = Path(folder) / DATASET_MATERIAL
    (target / "photos").mkdir(parents=True, exist_ok=True)
    for source in sorted(MATERIAL_FOLDER.glob("*.png")):
        shutil.copyfile(source, target / source.name)
    shutil.copyfile(photos(variants.COLOCATED)[0], target / "photos" / "00.png")
    return Path(folder)
