"""LPIPS (AlexNet, v0.1): reference values, batching, gradients, the bundled weights and `matview lpips`."""

from __future__ import annotations

import hashlib
import importlib.util
import io
import json
import pickle
from pathlib import Path

import numpy as np
import OpenImageIO as oiio
import pytest
import torch
from safetensors import safe_open

from matview.cli import main
from matview.capture.lpips import LPIPS, MIN_SIZE, lpips_distance, load_bundled_weights, model_on

ROOT = Path(__file__).resolve().parents[2]
LPIPS_DATA = ROOT / ".." / "shared" / "data" / "lpips"


def read_png(name: str) -> torch.Tensor:
    """8-bit sRGB PNG as (3, H, W) v/255, not linearised (how LPIPS' reference reads images)."""
    image = oiio.ImageInput.open(str(LPIPS_DATA / name))
    pixels = image.read_image(format="uint8")
    image.close()
    return torch.from_numpy(pixels.astype(np.float32) / 255).permute(2, 0, 1)


@pytest.fixture(scope="module")
def examples() -> dict[str, torch.Tensor]:
    return {name: read_png(f"{name}.png") for name in ("ex_ref", "ex_p0", "ex_p1")}


def test_reference_values_of_the_perceptual_similarity_examples(examples):
    with torch.no_grad():
        d0 = lpips_distance(examples["ex_ref"], examples["ex_p0"])
        d1 = lpips_distance(examples["ex_ref"], examples["ex_p1"])
    assert d0.shape == () and d1.shape == ()
    assert d0.item() == pytest.approx(0.7219, abs=5e-4)
    assert d1.item() == pytest.approx(0.1376, abs=5e-4)
    assert d0.item() == pytest.approx(0.721881, abs=2e-5)
    assert d1.item() == pytest.approx(0.137566, abs=2e-5)


def test_zero_for_identical_images_and_symmetric(examples):
    ref, p0 = examples["ex_ref"], examples["ex_p0"]
    with torch.no_grad():
        assert lpips_distance(ref, ref).item() == pytest.approx(0.0, abs=1e-7)
        assert lpips_distance(p0, ref).item() == pytest.approx(lpips_distance(ref, p0).item(), rel=1e-5)


def test_batches_over_broadcast_leading_dimensions(examples):
    ref, p0, p1 = examples["ex_ref"], examples["ex_p0"], examples["ex_p1"]
    candidates = torch.stack([torch.stack([p0, p1, ref]), torch.stack([p1, ref, p0])])  # (2, 3, 3, H, W)
    with torch.no_grad():
        batched = lpips_distance(ref, candidates)
        single = torch.tensor([[lpips_distance(ref, c).item() for c in row] for row in candidates])
    assert batched.shape == (2, 3)
    torch.testing.assert_close(batched, single, atol=1e-5, rtol=1e-5)


def test_differentiable_and_a_gradient_step_lowers_the_distance(examples):
    ref, p0 = examples["ex_ref"], examples["ex_p0"]
    moving = p0.clone().requires_grad_(True)
    distance = lpips_distance(ref, moving)
    distance.backward()
    assert moving.grad is not None and torch.isfinite(moving.grad).all() and moving.grad.abs().sum() > 0
    stepped = (moving - 0.5 * moving.grad / moving.grad.abs().max()).detach().clamp(0, 1)
    with torch.no_grad():
        assert lpips_distance(ref, stepped).item() < distance.item()
    assert not any(p.requires_grad for p in model_on("cpu").parameters())


def test_model_is_cached_per_device():
    assert model_on("cpu") is model_on(torch.device("cpu"))


def test_bundled_weights_have_the_alexnet_shapes():
    weights = load_bundled_weights()
    model = LPIPS(pretrained=False)
    expected = {key: value.shape for key, value in model.state_dict().items()}
    assert {key: value.shape for key, value in weights.items()} == expected
    assert all(value.dtype == torch.float32 for value in weights.values())
    assert all((weights[f"lins.{i}.weight"] >= 0).all() for i in range(5))  # LPIPS clamps its linear layers to >= 0


def test_random_weights_give_a_different_distance(examples):
    torch.manual_seed(0)
    with torch.no_grad():
        random = LPIPS(pretrained=False)(examples["ex_ref"][None], examples["ex_p1"][None]).item()
    assert abs(random - 0.137566) > 1e-3


@pytest.mark.parametrize(
    ("a_shape", "b_shape", "message"),
    [
        ((4, 64, 64), (4, 64, 64), "3, H, W"),
        ((3, 64, 64), (3, 64, 32), "same size"),
        ((3, 16, 64), (3, 16, 64), f"at least {MIN_SIZE}"),
    ],
)
def test_bad_shapes_raise_clear_errors(a_shape, b_shape, message):
    with pytest.raises(ValueError, match=message):
        lpips_distance(torch.rand(a_shape), torch.rand(b_shape))


def test_smallest_allowed_size_works():
    with torch.no_grad():
        assert torch.isfinite(lpips_distance(torch.rand(3, MIN_SIZE, MIN_SIZE), torch.rand(3, MIN_SIZE, MIN_SIZE)))


def load_converter():
    spec = importlib.util.spec_from_file_location("convert_lpips_weights", ROOT / "scripts" / "convert_lpips_weights.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_converter_unpickler_admits_numpy_arrays_only():
    converter = load_converter()
    arrays = {"Conv_0": {"kernel": np.arange(6, dtype=np.float32).reshape(1, 2, 3), "bias": np.zeros(3, np.float32)}}
    loaded = converter.NumpyOnlyUnpickler(io.BytesIO(pickle.dumps(arrays, protocol=3))).load()
    np.testing.assert_array_equal(loaded["Conv_0"]["kernel"], arrays["Conv_0"]["kernel"])

    class Payload:
        def __reduce__(self):
            return (print, ("executed",))

    with pytest.raises(pickle.UnpicklingError, match="builtins.print"):
        converter.NumpyOnlyUnpickler(io.BytesIO(pickle.dumps(Payload(), protocol=3))).load()


def write_png(path: Path, hwc: np.ndarray) -> None:
    output = oiio.ImageOutput.create(str(path))
    output.open(str(path), oiio.ImageSpec(hwc.shape[1], hwc.shape[0], hwc.shape[2], "uint8"))
    output.write_image(hwc)
    output.close()


def test_cli_prints_the_distance(capsys):
    assert main(["lpips", str(LPIPS_DATA / "ex_ref.png"), str(LPIPS_DATA / "ex_p1.png")]) == 0
    assert float(capsys.readouterr().out) == pytest.approx(0.137566, abs=2e-5)


def test_cli_refuses_different_sizes_unless_resize(tmp_path, capsys, examples):
    big = np.kron(examples["ex_p1"].permute(1, 2, 0).numpy(), np.ones((2, 2, 1)))  # 128x128, same content
    write_png(tmp_path / "big.png", np.round(big * 255).astype(np.uint8))
    ref = str(LPIPS_DATA / "ex_ref.png")
    assert main(["lpips", ref, str(tmp_path / "big.png")]) == 1
    error = capsys.readouterr().err
    assert "big.png is 128x128" in error and "--resize" in error
    assert main(["lpips", ref, str(tmp_path / "big.png"), "--resize"]) == 0
    assert float(capsys.readouterr().out) == pytest.approx(0.137566, abs=2e-5)  # area averaging undoes the 2x2 repeat


def test_cli_names_a_missing_file(tmp_path, capsys):
    missing = tmp_path / "nope.png"
    assert main(["lpips", str(LPIPS_DATA / "ex_ref.png"), str(missing)]) == 1
    assert "nope.png" in capsys.readouterr().err


def test_provenance_records_the_bundled_file_and_its_sources():
    weights = ROOT / "matview" / "weights" / "lpips_alex_v0.1.safetensors"
    provenance = (ROOT / "matview" / "weights" / "PROVENANCE.md").read_text()
    assert f"sha256 of the converted file: `{hashlib.sha256(weights.read_bytes()).hexdigest()}`" in provenance
    with safe_open(str(weights), "pt") as handle:
        sources = json.loads(handle.metadata()["provenance"])
    for source in (sources["linear_layers"], sources["backbone"]):
        artifact_sha = source.rsplit(" ", 1)[1]
        assert f"`{artifact_sha}`" in provenance
    assert "BSD 2-Clause" in provenance and "BSD 3-Clause" in provenance
