import pytest
import torch

from matview.core.maps import normals_from_height
from training.procedural import FAMILIES, ProceduralMaterials, material_seed

SIZE = 48


@pytest.fixture(scope="module")
def per_family():
    """16 samples of each family at 48²: {family: (16, 10, 48, 48)}."""
    return {family: ProceduralMaterials(11, SIZE, families=[family]).batch(range(16)) for family in FAMILIES}


def test_deterministic_per_seed_and_index():
    a = ProceduralMaterials(seed=3, size=SIZE)
    b = ProceduralMaterials(seed=3, size=SIZE)
    later = a.sample(7)
    assert torch.equal(b.sample(5), a.sample(5))  # order of calls does not matter
    assert torch.equal(b.sample(7), later)
    assert torch.equal(a.batch([5, 7])[1], later)
    assert not torch.equal(a.sample(8), later)
    assert not torch.equal(ProceduralMaterials(seed=4, size=SIZE).sample(7), later)


def test_material_seed_mixes_both_inputs():
    seeds = {material_seed(s, i) for s in range(20) for i in range(50)}
    assert len(seeds) == 1000
    assert all(0 <= s < 2**63 for s in seeds)


def test_value_ranges_and_unit_normals(per_family):
    for family, maps in per_family.items():
        assert maps.shape == (16, 10, SIZE, SIZE) and maps.dtype == torch.float32
        assert torch.isfinite(maps).all(), family
        albedos, roughness, normals = maps[:, 0:6], maps[:, 6], maps[:, 7:10]
        assert albedos.min() >= 0 and albedos.max() <= 1, family
        assert roughness.min() >= 0.02 and roughness.max() <= 1, family
        assert torch.allclose(normals.norm(dim=1), torch.ones(1), atol=1e-5), family
        assert normals[:, 2].min() > 0, family


def test_normals_come_from_the_height_field():
    materials = ProceduralMaterials(seed=2, size=SIZE)
    for index in range(6):
        height = materials.height(index)
        expected = normals_from_height(height, boundary="periodic")
        assert torch.allclose(materials.sample(index)[7:10], expected, atol=1e-6)
        assert height.std() > 0  # every material has some relief


def test_materials_tile_seamlessly():
    materials = ProceduralMaterials(seed=5, size=64)
    maps = materials.batch(range(12))
    wrap = (maps[..., 0] - maps[..., -1]).abs().mean() + (maps[..., 0, :] - maps[..., -1, :]).abs().mean()
    inside = (maps[..., 1:] - maps[..., :-1]).abs().mean() + (maps[..., 1:, :] - maps[..., :-1, :]).abs().mean()
    assert wrap < 1.5 * inside


def test_dielectric_and_metallic_specular(per_family):
    metal = per_family["metal"]
    # metals: coloured, bright F0 and (nearly) no diffuse where not rusted/dirty
    assert metal[:, 3:6].mean() > 0.3
    assert metal[:, 0:3].median() < 0.05
    for family in ("stone", "wood", "fabric", "cells"):
        specular = per_family[family][:, 3:6]
        assert 0.03 <= specular.min() and specular.max() <= 0.07, family  # grey dielectric F0
        assert torch.allclose(specular[:, 0], specular[:, 1]) and torch.allclose(specular[:, 1], specular[:, 2])


def _features(maps):
    diffuse, specular, roughness, normals = maps[:, 0:3], maps[:, 3:6], maps[:, 6:7], maps[:, 7:10]
    luminance = diffuse.mean(1)
    detail = (luminance[:, 1:] - luminance[:, :-1]).abs().mean((1, 2)) / (luminance.mean((1, 2)) + 1e-3)
    return torch.stack(
        [
            diffuse.mean((1, 2, 3)),
            diffuse.std((2, 3)).mean(1),
            specular.mean((1, 2, 3)),
            roughness.mean((1, 2, 3)),
            roughness.std((1, 2, 3)),
            normals[:, :2].std((2, 3)).mean(1),
            detail,
            (diffuse.amax(1) - diffuse.amin(1)).mean((1, 2)),
        ],
        1,
    )


def test_families_have_different_statistics(per_family):
    assert torch.stack([per_family["fabric"][:, 6].mean((1, 2))]).median() > 0.6  # fabrics are rough
    features = torch.cat([_features(maps) for maps in per_family.values()])
    labels = torch.arange(len(FAMILIES)).repeat_interleave(16)
    features = (features - features.mean(0)) / features.std(0)
    train = torch.arange(len(labels)) % 2 == 0
    centroids = torch.stack([features[train & (labels == k)].mean(0) for k in range(len(FAMILIES))])
    predicted = torch.cdist(features[~train], centroids).argmin(1)
    accuracy = (predicted == labels[~train]).float().mean()
    assert accuracy > 2 / len(FAMILIES)  # chance is 1/8: the families are told apart by their maps


def test_samples_are_diverse(per_family):
    for family, maps in per_family.items():
        flat = maps.flatten(1)
        distance = torch.cdist(flat, flat, p=1) / flat.shape[1]
        off_diagonal = distance[~torch.eye(len(maps), dtype=torch.bool)]
        assert off_diagonal.min() > 0.005, family  # no two samples (nearly) alike
        assert off_diagonal.mean() > 0.04, family


def test_bad_arguments_raise():
    with pytest.raises(ValueError, match="unknown procedural families"):
        ProceduralMaterials(0, SIZE, families=["lava"])
    with pytest.raises(ValueError, match="at least 8"):
        ProceduralMaterials(0, 4)


def test_same_material_at_any_resolution():
    small = ProceduralMaterials(seed=1, size=32).batch(range(8))
    large = torch.nn.functional.avg_pool2d(ProceduralMaterials(seed=1, size=64).batch(range(8)), 2)
    same = (small[:, :7] - large[:, :7]).abs().mean((1, 2, 3))
    other = (small[:, :7] - large.roll(1, 0)[:, :7]).abs().mean((1, 2, 3))
    assert (same < 0.05).all() and (same < other / 3).all()  # only pixel-scale detail differs
