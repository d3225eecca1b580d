"""Folders of material files as in-memory training datasets.

`MaterialFolder(root, size)` finds every material under `root` — MatFusion-layout folders,
metal-rough sets (ambientCG / Poly Haven naming) and single-image INRIA 5-panel or strip PNGs,
anything `matview.core.materials.load_material` reads — loads each once, centre-crops it to a
square, resamples it to the working resolution `size` (area averaging when shrinking) and keeps
it in memory as a float16 tensor (10 · size² · 2 bytes each: 1.3 MB at 256²; `cache=False`
reads the files on every access instead, for sets too large for memory). Items come back as
float32 (10, size, size) SVBRDFs. Folders that are not materials are searched (a few levels
deep); a material's own sub-folders (e.g. `photos/`) are not.
"""

from __future__ import annotations

import os
from pathlib import Path

import torch

from matview.core.io import MaterialError
from matview.core.maps import SVBRDF, center_crop_square
from matview.core.materials import detect_layout, load_material
from training.augment import unit_normals

__all__ = ["MaterialFolder", "find_materials"]

_PANEL_EXTENSIONS = (".png", ".exr", ".tif", ".tiff", ".jpg", ".jpeg")
_MAX_DEPTH = 4


def _is_material(path: Path) -> bool:
    try:
        detect_layout(path)
    except MaterialError:
        return False
    return True


def find_materials(root: str | os.PathLike) -> list[Path]:
    """Sorted paths of the materials under `root` (or [root] if it is one itself).

    Raises MaterialError if `root` does not exist or holds no material."""
    root = Path(root)
    if not root.exists():
        raise MaterialError(f"{root}: no such material folder")
    if _is_material(root):
        return [root]
    found: list[Path] = []

    def search(folder: Path, depth: int) -> None:
        for entry in sorted(folder.iterdir()):
            if entry.name.startswith("."):
                continue
            if entry.is_dir():
                if _is_material(entry):
                    found.append(entry)
                elif depth < _MAX_DEPTH:
                    search(entry, depth + 1)
            elif entry.suffix.lower() in _PANEL_EXTENSIONS and _is_material(entry):
                found.append(entry)

    if root.is_dir():
        search(root, 1)
    if not found:
        raise MaterialError(
            f"{root}: no materials found (looked for MatFusion-layout folders, metal-rough sets and "
            "INRIA 5-panel / strip images, up to 4 folders deep)"
        )
    return found


class MaterialFolder:
    """The materials under `root`, cached in memory at size × size.

    max_materials: keep only the first N (sorted by path). cache: keep the resized maps in memory
    (default) or load them from disk on each access. Item i is a float32 (10, size, size)
    SVBRDF; `names[i]` is its path relative to `root`. `wrap` is False: these maps do not tile."""

    wrap = False

    def __init__(self, root: str | os.PathLike, size: int = 256, *, max_materials: int | None = None, cache: bool = True):
        if not isinstance(size, int) or size < 8:
            raise ValueError(f"working size must be an int >= 8, got {size!r}")
        self.root = Path(root)
        self.size = size
        paths = find_materials(self.root)[:max_materials]
        self.paths = paths
        self.names = [str(p.relative_to(self.root)) if p != self.root else p.name for p in paths]
        self._maps = torch.stack([self._load(p) for p in paths]) if cache else None

    def _load(self, path: Path) -> torch.Tensor:
        svbrdf = load_material(path)
        square = SVBRDF(center_crop_square(svbrdf.tensor))
        return square.resized(self.size).tensor.to(torch.float16)

    def __len__(self) -> int:
        return len(self.paths)

    def __getitem__(self, index: int) -> torch.Tensor:
        if not -len(self) <= index < len(self):
            raise IndexError(f"material index {index} out of range for {len(self)} materials in {self.root}")
        maps = (self._maps[index] if self._maps is not None else self._load(self.paths[index])).float()
        return torch.cat([maps[:7], unit_normals(maps[7:10])])

    def __repr__(self) -> str:
        return f"MaterialFolder({str(self.root)!r}, size={self.size}, materials={len(self)})"
