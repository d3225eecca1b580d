"""CaptureSettings (matview.core.settings) is the one home of the capture defaults: the API,
the CLI options, the explorer and eval read them from it, and no other module spells one out."""

from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
from pathlib import Path

import pytest

from matview.core import settings as settings_module
from matview.core import variants
from matview.core.settings import CAPTURE, EVALUATION, EXPLORER, FIELDS, RANKINGS, CaptureSettings

ROOT = Path(__file__).resolve().parents[2]
HOME = ROOT / "matview" / "core" / "settings.py"
SAMPLER_REGISTRY = ROOT / "matview" / "diffusion" / "samplers.py"
# The settings whose defaults differed between entry points or were spelled out in several (issue
# 28): a parameter, class field or option of that name may not default to a literal that is
# (any) / equals (a value) the capture's own; lower-level functions with other meanings of the
# name (Adam steps, a DB column's default for old records) have other values and pass.
WATCHED = {"num_seeds": any, "sampler": any, "steps": CAPTURE.steps, "photo_guidance": CAPTURE.photo_guidance,
           "ranking": any, "precision": any}


def _sources():
    """The package (benchmarks/ pin the settings they measure, as measurement parameters)."""
    yield from sorted((ROOT / "matview").rglob("*.py"))


def _watched(name: str, node) -> bool:
    if name not in WATCHED or not isinstance(node, ast.Constant) or node.value is None:
        return False
    return WATCHED[name] is any or node.value == WATCHED[name]


def duplicated_defaults(path: Path) -> list[str]:
    """Places in `path` that spell out a capture default instead of reading CaptureSettings:
    a parameter or class field named like a watched setting with a literal default, an
    argparse option of one with a literal default, the ranking names as a literal tuple or
    list, the default sampler's name."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    found = []
    where = path.relative_to(ROOT)
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            args = node.args
            positional = args.posonlyargs + args.args
            pairs = list(zip(positional[len(positional) - len(args.defaults):], args.defaults))
            pairs += [(a, d) for a, d in zip(args.kwonlyargs, args.kw_defaults) if d is not None]
            found += [f"{where}:{d.lineno} {node.name}({a.arg}=…)" for a, d in pairs if _watched(a.arg, d)]
        elif isinstance(node, ast.ClassDef):
            for item in node.body:
                if isinstance(item, ast.AnnAssign) and isinstance(item.target, ast.Name) \
                        and _watched(item.target.id, item.value):
                    found.append(f"{where}:{item.lineno} {node.name}.{item.target.id}")
        elif isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant) \
                and isinstance(node.args[0].value, str) and node.args[0].value.startswith("--"):
            name = node.args[0].value[2:].replace("-", "_")
            default = next((k.value for k in node.keywords if k.arg == "default"), None)
            if default is not None and _watched(name, default):
                found.append(f"{where}:{node.lineno} option {node.args[0].value}")
        elif isinstance(node, (ast.Tuple, ast.List)) and all(isinstance(e, ast.Constant) for e in node.elts) \
                and [e.value for e in node.elts] == list(RANKINGS):
            found.append(f"{where}:{node.lineno} the ranking names")
        elif isinstance(node, ast.Constant) and node.value == CAPTURE.sampler and path != SAMPLER_REGISTRY:
            found.append(f"{where}:{node.lineno} {CAPTURE.sampler!r}")
    return found


def test_no_module_spells_out_a_capture_default():
    found = [place for path in _sources() if path != HOME for place in duplicated_defaults(path)]
    assert not found, "capture defaults outside matview/core/settings.py (read CaptureSettings / CAPTURE instead):\n" \
        + "\n".join(found)


def test_the_check_finds_what_it_looks_for(tmp_path):
    sample = ROOT / "matview" / "_sample_for_the_check.py"  # (never written: the check reads a path under ROOT)
    source = ("def capture(photo, *, steps=8, num_seeds=10): ...\n"
              "class Settings:\n    sampler: str = 'euler_a'\n"
              "parser.add_argument('--steps', default=8)\n"
              "RANKERS = ('render_error', 'consensus', 'learned')\n")
    original = Path.read_text
    try:
        Path.read_text = lambda self, *a, **k: source if self == sample else original(self, *a, **k)
        found = duplicated_defaults(sample)
    finally:
        Path.read_text = original
    assert len(found) == 6, found


def test_entry_points_that_differ_say_so_by_name():
    differing = {name: {f: getattr(named, f) for f in FIELDS if getattr(named, f) != getattr(CAPTURE, f)}
                 for name, named in (("EXPLORER", EXPLORER), ("EVALUATION", EVALUATION))}
    assert differing == {"EXPLORER": {"num_seeds": 4}, "EVALUATION": {"photo_guidance": 0.0, "steps": 20, "flash_geometry": "paper"}}


def test_capture_signature_and_record_come_from_the_settings():
    from matview.capture import capture
    from matview.evaluation.evaluate import EvalSettings

    parameters = inspect.signature(capture).parameters
    assert all(parameters[name].default == getattr(CAPTURE, name) for name in FIELDS)
    evaluation = EvalSettings()
    assert evaluation.capture_settings() == EVALUATION
    assert {f.name: f.default for f in dataclasses.fields(EvalSettings) if f.name in EvalSettings.CAPTURE_FIELDS} \
        == {name: getattr(EVALUATION, name) for name in EvalSettings.CAPTURE_FIELDS}
    record = CAPTURE.replace(seeds=(3, 1), ranking="learned", ranker=Path("r.json"), photo_guidance=0.0).to_dict()
    assert record["variant"] == "colocated" and record["seeds"] == [3, 1] and record["ranker"] == "r.json"
    assert record["photo_guidance_iterations"] is None and record["photo_guidance_warm_start"] is None
    assert CAPTURE.replace(ranker="r.json").to_dict()["ranker"] is None  # no effect without the learned ranking
    assert set(record) == set(FIELDS)


def test_settings_are_checked_on_construction():
    assert CaptureSettings(variant="natural").variant is variants.NATURAL
    for bad, match in ((dict(num_seeds=0), "num_seeds"), (dict(seeds=(1, 1)), "distinct"), (dict(ranking="x"), "ranking"),
                       (dict(variant="sunlight"), "unknown variant"), (dict(camera_distance=-1.0), "camera distance"),
                       (dict(precision="fp8"), "precision"), (dict(photo_guidance_iterations=0), "iterations"),
                       (dict(variant="unconditional"), "photo guidance needs a photo")):
        with pytest.raises(ValueError, match=match):
            CaptureSettings(**bad)
    with pytest.raises(TypeError, match="unknown capture setting"):
        CAPTURE.replace(stepz=3)


def test_cli_options_are_made_from_the_fields():
    from matview.cli.capture import add_capture_options, capture_settings, camera_distance_of

    parser = argparse.ArgumentParser()
    add_capture_options(parser)
    args = parser.parse_args([])
    assert capture_settings(args, camera_distance_of(args)) == CAPTURE
    args = parser.parse_args(["--steps", "3", "--no-fit-exposure", "--max-memory", "2", "--ranking", "consensus",
                              "--seeds", "4,5"])
    chosen = capture_settings(args, camera_distance_of(args))
    assert (chosen.steps, chosen.max_memory, chosen.ranking, chosen.seeds) == (3, 2 * 2**30, "consensus", (4, 5))
    flags = {action.dest for action in parser._actions}
    assert set(FIELDS) <= flags
    help_text = parser.format_help()
    assert settings_module.setting_help("tileable")[:40] in " ".join(help_text.split())


def test_explorer_settings_are_capture_settings(tmp_path):
    from matview.app import ENVIRONMENT
    from matview.app.state import CAPTURE_TRAITS, SAVED_SETTINGS, ExplorerState

    state = ExplorerState(sampler=lambda *a, **k: None, workdir=tmp_path, save_settings=False, restore=False)
    assert state.capture_settings() == EXPLORER.replace(seeds=(0, 1, 2, 3), photo_guidance_iterations=EXPLORER.iterations)
    assert set(CAPTURE_TRAITS) <= set(FIELDS) and set(SAVED_SETTINGS) & set(FIELDS) <= set(CAPTURE_TRAITS)
    assert {name for name, _ in ENVIRONMENT.values()} & set(FIELDS) <= set(CAPTURE_TRAITS)
