"""The capture geometry and the display transfer live in matview/core/geometry.py only, and
every GGX renderer answers the same interface (matview.render.renderers)."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import numpy as np
import pytest
import torch

from matview.core import geometry

ROOT = Path(__file__).resolve().parents[2]
HOME = ROOT / "matview" / "core" / "geometry.py"
# light position from angles: cos(elevation)·cos(azimuth) written out
ANGLES = re.compile(r"cos\(\w+\) \* (math\.|torch\.|np\.)?cos\(")
# a display transfer written out: clip/clamp, then a 1/gamma power, on one line (the sRGB
# curve of glTF export, ^(1/2.4), is another transfer)
TRANSFER = re.compile(r"(clip|clamp)\([^)]*\)[^#\n]*(\*\* ?\(|\.pow\()1(\.0)? ?/ ?([\w.]*gamma\w*|2\.2)", re.IGNORECASE)


def _sources():
    for folder in ("matview", "training", "benchmarks"):
        yield from (path for path in sorted((ROOT / folder).rglob("*.py")) if path != HOME)


def _gamma_context(parent) -> bool:
    """A keyword or parameter called gamma, or the default of a --gamma option."""
    if isinstance(parent, ast.keyword) and parent.arg == "default":
        call = getattr(parent, "parent", None)
        return bool(call.args) and isinstance(call.args[0], ast.Constant) and "gamma" in str(call.args[0].value)
    return isinstance(parent, (ast.keyword, ast.arg)) and "gamma" in str(getattr(parent, "arg", "")).lower()


def copies(path: Path) -> list[str]:
    source = path.read_text(encoding="utf-8")
    where = path.relative_to(ROOT)
    found = [f"{where}:{n} light position from angles" for n, line in enumerate(source.splitlines(), 1) if ANGLES.search(line)]
    found += [f"{where}:{n} display transfer" for n, line in enumerate(source.splitlines(), 1) if TRANSFER.search(line)]
    tree = ast.parse(source)
    for node in ast.walk(tree):
        for child in ast.iter_child_nodes(node):
            child.parent = node  # type: ignore[attr-defined]
    for node in ast.walk(tree):
        if not isinstance(node, ast.Constant) or isinstance(node.value, bool) or not isinstance(node.value, float):
            continue
        if node.value == geometry.DEFAULT_CAMERA_DISTANCE:
            found.append(f"{where}:{node.lineno} {node.value}")
        parent = getattr(node, "parent", None)
        named = isinstance(parent, ast.Assign) and any("GAMMA" in ast.unparse(t).upper() for t in parent.targets)
        if node.value == geometry.DISPLAY_GAMMA and (named or _gamma_context(parent)):
            found.append(f"{where}:{node.lineno} gamma {node.value}")
    return found


def test_geometry_and_display_constants_have_one_home():
    found = [place for path in _sources() for place in copies(path)]
    assert not found, "write these with matview.core.geometry (DEFAULT_CAMERA_DISTANCE, DISPLAY_GAMMA, " \
        "light_position, to_display):\n" + "\n".join(found)


def test_light_position_and_display_transfer():
    assert np.allclose(geometry.light_position(0.0, 90.0, 2.0), (0, 0, 2), atol=1e-9)
    assert np.allclose(geometry.light_position(90.0, 0.0, 3.0), (0, 3, 0), atol=1e-9)
    assert geometry.light_position(np.pi / 2, 0.0, degrees=False) == geometry.light_position(90.0, 0.0)
    linear = torch.tensor([-0.5, 0.25, 2.0])
    assert torch.equal(geometry.to_display(linear), linear.clamp(0, 1).pow(1 / 2.2))
    assert np.allclose(geometry.to_display(linear.numpy()), geometry.to_display(linear).numpy())


def test_the_renderers_share_one_interface():
    from matview.render import TorchRenderer, open_renderer, render
    from matview.render.ggx import colocated

    svbrdfs = torch.rand(2, 10, 8, 8)
    svbrdfs[:, 7:10] = torch.tensor([0.1, 0.0, 1.0]).view(1, 3, 1, 1)
    lights = torch.tensor([[0.0, 0.0, 2.0], [1.0, 0.5, 1.5], [-1.0, 0.0, 1.0]])
    with TorchRenderer(chunk=2) as renderer:
        images = renderer.relight(svbrdfs, lights, 2.0)
    assert images.shape == (2, 3, 3, 8, 8)
    assert torch.allclose(images[1, 2], render(svbrdfs[1], lights[2], colocated(2.0)))
    assert open_renderer("torch").name == "torch"
    with pytest.raises(ValueError, match="auto, gl, torch"):
        open_renderer("vulkan")
    try:
        gl = open_renderer("gl", 8)
    except (RuntimeError, ImportError):
        pytest.skip("no OpenGL context here")
    with gl:
        assert torch.allclose(gl.relight(svbrdfs, lights, 2.0), images, atol=2e-3)
