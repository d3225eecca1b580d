"""matview.core.demo: the bundled photos per variant exist, match what `capture` takes, and the
one-material dataset is what `matview.evaluation.evaluate` reads."""

from __future__ import annotations

import pytest

from matview.core import demo
from matview.core import variants
from matview.evaluation.evaluate import INPUT_PHOTO, find_materials


def test_every_conditional_variant_has_bundled_photos():
    for variant in variants.VARIANTS.values():
        roles = variant.photo_roles
        if not roles:
            continue
        paths = demo.photos(variant)
        assert len(paths) == len(roles) and all(path.is_file() for path in paths)
        assert paths == [demo.SAMPLES / name for name in variant.sample_photos]   # the variant's own table
        assert demo.photos(variant.name) == paths
    with pytest.raises(ValueError, match="no bundled photos"):
        demo.photos("unconditional")
    with pytest.raises(ValueError, match="no bundled photos for variant 'unconditional': expected one of colocated"):
        demo.photos(variants.UNCONDITIONAL)
    assert list(demo.PHOTOS) == list(variants.CONDITIONAL_NAMES)


def test_material_and_dataset(tmp_path):
    assert tuple(demo.material(64).shape) == (10, 64, 64)
    folder = demo.dataset(tmp_path / "set")
    (material,) = find_materials(folder)
    assert (material / INPUT_PHOTO).read_bytes() == demo.photos()[0].read_bytes()
    assert demo.dataset(tmp_path / "set") == folder                      # rewriting is fine
