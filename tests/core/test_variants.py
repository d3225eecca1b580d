"""The Variant table (matview.core.variants) and the rule that it is the only place listing the
variant names."""

import re
from pathlib import Path

import pytest

from matview.core import variants
from matview.core.variants import Variant

ROOT = Path(__file__).resolve().parents[2]
NAME = r"(unconditional|colocated|natural|flash-no-flash)"
QUOTED = re.compile(rf"""["']{NAME}["']""")
# prose lists: "colocated, natural or flash-no-flash", "a | b", "a,b" (variant names side by side)
PROSE = re.compile(rf"\b{NAME}\b(?:\s*,\s*|\s+or\s+|\s*\|\s*|\s*/\s*){NAME}\b")


def test_the_table():
    assert list(variants.VARIANTS) == ["unconditional", "colocated", "natural", "flash-no-flash"]
    assert [v.condition_channels for v in variants.VARIANTS.values()] == [0, 6, 3, 6]
    assert [v.photos_needed for v in variants.VARIANTS.values()] == [0, 1, 1, 2]
    assert [v.name for v in variants.VARIANTS.values() if v.has_flash] == ["colocated", "flash-no-flash"]
    assert [v.name for v in variants.VARIANTS.values() if v.normalizes_exposure] == ["natural", "flash-no-flash"]
    assert [v.name for v in variants.VARIANTS.values() if v.needs_envmap] == ["natural", "flash-no-flash"]
    assert variants.CONDITIONAL_NAMES == ("colocated", "natural", "flash-no-flash")
    assert variants.get("natural") is variants.NATURAL and variants.get(variants.NATURAL) is variants.NATURAL
    assert str(variants.COLOCATED) == "colocated"
    with pytest.raises(ValueError, match="unknown variant 'sunlight': expected one of unconditional, colocated"):
        variants.get("sunlight")
    with pytest.raises(ValueError, match="eval needs a conditional variant"):
        variants.conditional("unconditional", "eval")
    with pytest.raises(AttributeError):
        variants.COLOCATED.name = "x"  # frozen
    assert isinstance(variants.COLOCATED, Variant)


def _listings(text: str) -> list[str]:
    """Lines that spell out two or more variant names: quoted names within three lines of
    another quoted name, or names side by side in prose."""
    lines = text.splitlines()
    found = []
    for number, line in enumerate(lines):
        window = " ".join(lines[max(0, number - 2): number + 1])
        if len(set(QUOTED.findall(window))) >= 2 and QUOTED.search(line) or PROSE.search(line):
            found.append(f"{number + 1}: {line.strip()}")
    return found


def test_no_variant_name_list_outside_the_variants_module():
    own = ROOT / "matview" / "core" / "variants.py"
    offenders = {}
    for folder in ("matview", "training", "benchmarks", "scripts"):
        for path in sorted((ROOT / folder).rglob("*.py")):
            if path != own:
                found = _listings(path.read_text(encoding="utf-8"))
                if found:
                    offenders[str(path.relative_to(ROOT))] = found
    assert not offenders, f"variant names listed outside matview/core/variants.py (use its table): {offenders}"


def test_the_listing_check_sees_lists():
    assert _listings('VARIANTS = ("colocated", "natural", "flash-no-flash")')
    assert _listings('x = {\n  "colocated": 1,\n  "natural": 2,\n}')
    assert _listings("needs a conditional variant (colocated, natural or flash-no-flash)")
    assert not _listings('default="colocated"  # a flash photo')


#: where a variant's name is parsed (issue 28): the entry points, public functions and records that
#: take `Variant | str` (the command line, the explorer's settings, config and checkpoint files, the
#: API); everything inside is passed the `Variant`
ENTRY_POINTS = {
    "matview/app/settings.py": {"ExplorerSettings.parsed_variant"},
    "matview/capture/baselines.py": {"flat_material", "optimise"},
    "matview/capture/conditions.py": {"build_condition"},
    "matview/capture/pipeline.py": {"check_photos", "load_photos"},
    "matview/capture/ranking.py": {"capture_lighting_renders"},
    "matview/capture/selection.py": {"replicate_features"},
    "matview/cli/capture_batch.py": {"run"},
    "matview/cli/eval.py": {"run"},
    "matview/cli/import_weights.py": {"run"},
    "matview/cli/models.py": {"run_add"},
    "matview/core/settings.py": {"CaptureSettings.__post_init__"},
    "matview/diffusion/models/__init__.py": {"MatviewModel.__init__", "build", "widen_input"},
    "matview/diffusion/models/checkpoint_format.py": {"CheckpointConfig.__post_init__"},
    "matview/diffusion/weights_import.py": {"import_weights"},
    "matview/evaluation/dataset.py": {"render_inputs", "material_inputs"},  # (the evaluation notebook's)
    "training/conditions.py": {"ConditionRenderer.__post_init__"},
    "training/configs/__init__.py": {"TrainingConfig.parsed_variant"},
    "training/loop.py": {"_make_batches"},  # a data spec of the config file may name a variant
    "training/pipeline.py": {"TrainingBatches.__init__"},
    "training/validation.py": {"build_sets"},
}


def test_variant_names_are_parsed_at_the_entry_points_only():
    import ast

    found: dict[str, set[str]] = {}
    for folder in ("matview", "training"):
        for path in sorted((ROOT / folder).rglob("*.py")):
            def visit(node, scope, path=path):
                for child in ast.iter_child_nodes(node):
                    if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                        visit(child, [*scope, child.name])
                        continue
                    if (isinstance(child, ast.Call) and isinstance(child.func, ast.Attribute) and child.func.attr == "get"
                            and isinstance(child.func.value, ast.Name) and child.func.value.id == "variants"):
                        found.setdefault(path.relative_to(ROOT).as_posix(), set()).add(".".join(scope))
                    visit(child, scope)

            visit(ast.parse(path.read_text(encoding="utf-8")), [])
    inside = {path: sorted(places - ENTRY_POINTS.get(path, set())) for path, places in found.items()
              if places - ENTRY_POINTS.get(path, set())}
    assert not inside, f"variants.get() inside the code (pass the Variant parsed at the entry point): {inside}"
