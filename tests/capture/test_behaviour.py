"""Variant behaviour lives on the variant (matview.capture.behaviour): no module asks which
variant it holds, and capture and training build the condition with the same function."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest
import torch

from matview.capture.behaviour import behaviour
from matview.core import variants

ROOT = Path(__file__).resolve().parents[2]
HOMES = {ROOT / "matview" / "core" / "variants.py", ROOT / "matview" / "capture" / "behaviour.py"}
CONSTANTS = {"UNCONDITIONAL", "COLOCATED", "NATURAL", "FLASH_NO_FLASH"}


def _is_identity(node, about_a_variant: bool) -> bool:
    """`variants.COLOCATED`, a bare COLOCATED, or a variant's name as a string compared with
    something called variant (`--light colocated` is a light, not a variant)."""
    if isinstance(node, ast.Attribute) and node.attr in CONSTANTS:
        return True
    if isinstance(node, ast.Name) and node.id in CONSTANTS:
        return True
    return about_a_variant and isinstance(node, ast.Constant) and node.value in variants.NAMES


def identity_branches(path: Path) -> list[str]:
    """Comparisons of something with a particular variant (==, !=, is, in) in `path`."""
    found = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Compare):
            operands = [node.left, *node.comparators]
            elements = [e for o in operands if isinstance(o, (ast.Tuple, ast.List, ast.Set)) for e in o.elts]
            about_a_variant = any("variant" in ast.unparse(o) for o in operands)
            if any(_is_identity(o, about_a_variant) for o in operands + elements):
                found.append(f"{path.relative_to(ROOT)}:{node.lineno}")
    return found


def test_no_module_branches_on_which_variant_it_holds():
    found = [place for folder in ("matview", "training", "benchmarks") for path in sorted((ROOT / folder).rglob("*.py"))
             if path not in HOMES for place in identity_branches(path)]
    assert not found, "branches on a variant's identity (ask the Variant, or register behaviour in " \
        "matview/capture/behaviour.py):\n" + "\n".join(found)


#: the registries allowed to key a table by particular variants: training's own photo drawing per
#: variant (`simulate`, which matview may not import, so it cannot live in matview/capture/behaviour.py)
REGISTRIES = {ROOT / "training" / "conditions.py"}


def per_variant_tables(path: Path) -> list[str]:
    """Dict literals in `path` keyed by particular variants (`variants.COLOCATED` or its `.name`)."""
    found = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Dict):
            keys = [k.value if isinstance(k, ast.Attribute) and k.attr == "name" else k for k in node.keys if k]
            if any(_is_identity(key, False) for key in keys):
                found.append(f"{path.relative_to(ROOT)}:{node.lineno}")
    return found


def test_per_variant_data_lives_with_the_variant():
    found = [place for folder in ("matview", "training", "benchmarks") for path in sorted((ROOT / folder).rglob("*.py"))
             if path not in HOMES | REGISTRIES for place in per_variant_tables(path)]
    assert not found, "tables keyed by particular variants (a field of matview.core.variants.Variant, or behaviour " \
        "registered in matview/capture/behaviour.py):\n" + "\n".join(found)
    assert per_variant_tables(ROOT / "training" / "conditions.py")  # the check sees such tables


@pytest.mark.parametrize("variant", variants.CONDITIONAL, ids=str)
def test_one_condition_layout_for_capture_and_training(variant):
    from matview.capture.conditions import build_condition

    photos = torch.rand(variant.photos_needed, 3, 8, 8)
    batched = behaviour(variant).condition(photos[None].expand(2, -1, -1, -1, -1), torch.tensor([2.0, 2.0]))
    single = build_condition(variant, list(photos), camera_distance=2.0)
    assert single.shape == (variant.condition_channels, 8, 8)
    assert torch.allclose(batched[0], single, atol=1e-6) and torch.allclose(batched[1], single, atol=1e-6)


def test_every_variant_has_a_behaviour_and_names_are_not_taken():
    assert all(behaviour(v).variant is v for v in variants.VARIANTS.values())
    assert behaviour(variants.UNCONDITIONAL).condition(torch.zeros(0, 3, 4, 4), 2.0) is None
    assert len({behaviour(v).title for v in variants.CONDITIONAL}) == len(variants.CONDITIONAL)
    with pytest.raises(TypeError, match="variants.get"):
        behaviour("colocated")
