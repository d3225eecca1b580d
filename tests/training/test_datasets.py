from pathlib import Path

import numpy as np
import pytest
import torch

from matview.core.io import MaterialError, write_image
from matview.core.materials import save_material
from training.datasets import MaterialFolder, find_materials
from training.procedural import ProceduralMaterials

SHARED = Path(__file__).resolve().parents[2] / ".." / "shared"
SHARED_MATERIALS = SHARED / "data" / "materials"


def check_valid(maps: torch.Tensor, size: int) -> None:
    assert maps.shape == (10, size, size) and maps.dtype == torch.float32
    assert maps[:7].min() >= 0 and maps[:7].max() <= 1
    assert torch.allclose(maps[7:10].norm(dim=0), torch.ones(1), atol=1e-4)
    assert maps[9].min() > 0


def test_shared_materials_load_as_is():
    folder = MaterialFolder(SHARED_MATERIALS, 32)
    expected = sorted(p.name for p in SHARED_MATERIALS.iterdir() if p.is_dir())
    assert folder.names == expected  # all 21: MatFusion layout (materialgan-*) and metal-rough (pypbr-*)
    for index in range(len(folder)):
        check_valid(folder[index], 32)
    assert len({tuple(folder[i][:3].mean((1, 2)).tolist()) for i in range(len(folder))}) == len(folder)


@pytest.fixture(scope="module")
def reference():
    """(10, 64, 64) procedural material used to write each layout."""
    return ProceduralMaterials(seed=1, size=64).sample(3)


def write_metal_rough(folder: Path, svbrdf: torch.Tensor) -> None:
    """An ambientCG-style set of a dielectric: base colour = diffuse, metalness 0."""
    folder.mkdir(parents=True)
    hwc = lambda t: t.permute(1, 2, 0).numpy()
    write_image(folder / "Rock_Color.png", hwc(svbrdf[0:3] ** (1 / 2.2)))
    write_image(folder / "Rock_Metalness.png", np.zeros((64, 64, 1), np.float32))
    write_image(folder / "Rock_Roughness.png", hwc(svbrdf[6:7]))
    normals_dx = svbrdf[7:10] * torch.tensor([1.0, -1.0, 1.0])[:, None, None]
    write_image(folder / "Rock_NormalDX.png", hwc(normals_dx * 0.5 + 0.5))


def write_inria(path: Path, svbrdf: torch.Tensor) -> None:
    """photo | normals | diffuse | roughness | specular, all stored linear."""
    panels = [svbrdf[0:3], svbrdf[7:10] * 0.5 + 0.5, svbrdf[0:3], svbrdf[6:7].expand(3, -1, -1), svbrdf[3:6]]
    path.parent.mkdir(parents=True, exist_ok=True)
    write_image(path, torch.cat(panels, 2).permute(1, 2, 0))


def test_every_layout_is_found_and_read(tmp_path, reference):
    save_material(reference, tmp_path / "a-matfusion")
    write_metal_rough(tmp_path / "nested" / "b-metal-rough", reference)
    write_inria(tmp_path / "nested" / "deeper" / "c-inria.png", reference)
    (tmp_path / "notes").mkdir()
    (tmp_path / "notes" / "readme.txt").write_text("not a material")
    write_image(tmp_path / "photo.png", np.zeros((16, 20, 3), np.float32))  # not a panel image

    assert [p.name for p in find_materials(tmp_path)] == ["a-matfusion", "b-metal-rough", "c-inria.png"]
    folder = MaterialFolder(tmp_path, 64)
    assert folder.names == ["a-matfusion", "nested/b-metal-rough", "nested/deeper/c-inria.png"]
    for index in range(3):
        maps = folder[index]
        check_valid(maps, 64)
        # the 8-bit files (gamma or linear) and float16 cache keep the maps to ~1/100
        assert (maps[0:3] - reference[0:3]).abs().max() < 0.02, folder.names[index]
        assert (maps[6] - reference[6]).abs().max() < 0.01, folder.names[index]
        assert (maps[7:10] - reference[7:10]).abs().max() < 0.02, folder.names[index]
    assert (folder[1][3:6] - 0.04).abs().max() < 1e-3  # metal-rough dielectric: reference 0.04 F0


def test_material_folder_itself_and_resizing(tmp_path, reference):
    save_material(reference, tmp_path / "one")
    folder = MaterialFolder(tmp_path / "one", 32)
    assert len(folder) == 1 and folder.names == ["one"]
    check_valid(folder[0], 32)
    # area averaging: the 32² diffuse is the 2x2 mean of the 64² one (up to 8-bit + gamma rounding)
    expected = torch.nn.functional.avg_pool2d(reference[None, 0:3], 2)[0]
    assert (folder[0][0:3] - expected).abs().max() < 0.02


def test_non_square_materials_are_centre_cropped(tmp_path, reference):
    wide = torch.cat([reference[:, :, :16] * 0 + reference[:, :, :1], reference, reference[:, :, -16:]], 2)
    wide[7:10] = torch.nn.functional.normalize(wide[7:10], dim=0)
    save_material(wide, tmp_path / "wide")
    maps = MaterialFolder(tmp_path, 64)[0]
    assert (maps[0:3] - reference[0:3]).abs().max() < 0.02


def test_empty_or_missing_folders_raise(tmp_path):
    with pytest.raises(MaterialError, match="no materials found"):
        MaterialFolder(tmp_path, 32)
    with pytest.raises(MaterialError, match="no such material folder"):
        MaterialFolder(tmp_path / "missing", 32)
    with pytest.raises(ValueError, match="working size"):
        MaterialFolder(tmp_path, 4)


def test_uncached_folder_reads_the_same_maps(tmp_path, reference):
    save_material(reference, tmp_path / "a")
    save_material(reference.flip(-1) * torch.tensor([1.0] * 7 + [-1.0, 1.0, 1.0])[:, None, None], tmp_path / "b")
    cached, lazy = MaterialFolder(tmp_path, 32), MaterialFolder(tmp_path, 32, cache=False)
    assert len(lazy) == 2 and lazy._maps is None
    for index in range(2):
        assert torch.equal(cached[index], lazy[index])
