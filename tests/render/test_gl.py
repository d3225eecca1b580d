"""The moderngl renderer against the torch renderer, headless on EGL (Mesa llvmpipe works)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from matview import render as R
from matview.render.gl import GLRenderer
from tests.synthetic_materials import random_svbrdfs

FIXTURES = Path(__file__).resolve().parents[2] / ".." / "shared" / "fixtures" / "render" / "fixtures.npz"
SIZE = 32


def open_renderer(size: int) -> GLRenderer:
    try:
        return GLRenderer(size)
    except RuntimeError as error:  # no EGL: a failure to fix, not a skip
        pytest.fail(f"GLRenderer could not start: {error}")


@pytest.fixture(scope="module")
def gl():
    renderer = open_renderer(SIZE)
    yield renderer
    renderer.close()


def random_lights(count: int, seed: int) -> torch.Tensor:
    generator = torch.Generator().manual_seed(seed)
    lights = torch.rand(count, 3, generator=generator) * torch.tensor([4.0, 4.0, 2.5]) - torch.tensor([2.0, 2.0, -0.2])
    return lights


def torch_images(svbrdfs, lights, distance, gamma) -> np.ndarray:
    linear = R.render(svbrdfs[:, None], lights, R.colocated(distance))
    return R.to_display(linear, gamma).permute(0, 1, 3, 4, 2).numpy()


def as_uint8(values: np.ndarray) -> np.ndarray:
    return np.round(values * 255).astype(np.uint8)


def max_step(a: np.ndarray, b: np.ndarray) -> int:
    return int(np.abs(a.astype(np.int16) - b.astype(np.int16)).max())


@pytest.mark.parametrize("gamma", [None, 2.2])
def test_uint8_output_matches_torch_within_two_levels(gl, gamma):
    svbrdfs, lights = random_svbrdfs(3, SIZE, seed=0), random_lights(5, seed=1)
    images = gl.render(svbrdfs, lights, 2.0, gamma=gamma)
    assert images.shape == (3, 5, SIZE, SIZE, 3) and images.dtype == np.uint8
    assert max_step(images, as_uint8(torch_images(svbrdfs, lights, 2.0, gamma))) <= 2


def test_float_output_matches_torch(gl):
    svbrdfs, lights = random_svbrdfs(2, SIZE, seed=2), random_lights(3, seed=3)
    images = gl.render(svbrdfs.numpy(), lights.numpy(), 2.414, dtype=np.float32)
    expected = torch_images(svbrdfs, lights, 2.414, None)
    assert images.dtype == np.float32
    np.testing.assert_allclose(images, expected, rtol=2e-3, atol=2e-3)


def test_reference_fixture_including_its_edge_cases():
    data = np.load(FIXTURES)
    svbrdf = torch.from_numpy(data["svbrdf"]).permute(0, 3, 1, 2)
    svbrdf = torch.cat((svbrdf[:, :7], svbrdf[:, 7:] * 2 - 1), dim=1)
    with open_renderer(64) as renderer:
        for setup in range(6):
            light, camera = data["light_pos"][setup], data["camera_pos"][setup]
            images = renderer.render(svbrdf, light, float(camera[2]), dtype=np.float32)
            reference = np.clip(data["renders"][:, setup], 0, 1)
            assert np.abs(images[:, 0] - reference).max() <= 2 / 255, f"setup {setup}"


def test_many_lights_and_replicates_split_into_passes(monkeypatch):
    import matview.render.gl.renderer as module

    monkeypatch.setattr(module, "MAX_FRAMEBUFFER_PIXELS", 3 * 16 * 16)  # at most 3 tiles per pass
    svbrdfs, lights = random_svbrdfs(4, 16, seed=4), random_lights(5, seed=5)
    with open_renderer(16) as renderer:
        images = renderer.render(svbrdfs, lights, 2.0, gamma=2.2)
    assert images.shape == (4, 5, 16, 16, 3)
    assert max_step(images, as_uint8(torch_images(svbrdfs, lights, 2.0, 2.2))) <= 2


def test_live_path_matches_torch_and_render(gl):
    svbrdfs, light = random_svbrdfs(4, SIZE, seed=6), torch.tensor([0.7, -0.5, 1.2])
    gl.upload(svbrdfs)
    assert gl.uploaded_count == 4
    frame = gl.render_uploaded(light, camera_distance=2.0, exposure=1.5)
    assert frame.shape == (4, SIZE, SIZE, 3) and frame.dtype == np.uint8
    expected = R.to_display(R.render(svbrdfs, light, R.colocated(2.0), exposure=1.5), 2.2).permute(0, 2, 3, 1).numpy()
    assert max_step(frame, as_uint8(expected)) <= 2
    assert max_step(frame, gl.render(svbrdfs, light, 2.0, exposure=1.5, gamma=2.2)[:, 0]) <= 2
    linear = gl.render_uploaded(light, camera_distance=2.0, gamma=None)
    assert max_step(linear, as_uint8(R.render(svbrdfs, light, R.colocated(2.0)).permute(0, 2, 3, 1).numpy())) <= 2
    packed = gl.render_uploaded(light, camera_distance=2.0, exposure=1.5, as_bytes=True)
    assert [len(b) for b in packed] == [SIZE * SIZE * 3] * 4
    assert packed[2] == frame[2].tobytes()
    moved = gl.render_uploaded((-0.7, 0.5, 1.2), camera_distance=2.0, exposure=1.5)
    assert not np.array_equal(moved, frame)


def test_live_path_on_the_reference_edge_cases():
    data = np.load(FIXTURES)
    svbrdf = torch.from_numpy(data["svbrdf"]).permute(0, 3, 1, 2)
    svbrdf = torch.cat((svbrdf[:, :7], svbrdf[:, 7:] * 2 - 1), dim=1)  # out-of-range maps, flipped normals
    with open_renderer(64) as renderer:
        renderer.upload(svbrdf)
        for setup in (1, 4, 5):
            light, camera = data["light_pos"][setup], data["camera_pos"][setup]
            frame = renderer.render_uploaded(light, camera_distance=float(camera[2]), gamma=None)
            assert max_step(frame, as_uint8(np.clip(data["renders"][:, setup], 0, 1))) <= 2, f"setup {setup}"


def test_maps_of_another_size_are_area_resampled(gl):
    svbrdfs, lights = random_svbrdfs(1, 2 * SIZE, seed=7), random_lights(2, seed=8)
    images = gl.render(svbrdfs, lights, 2.0)
    shrunk = F.interpolate(svbrdfs, size=(SIZE, SIZE), mode="area")
    assert max_step(images, as_uint8(torch_images(shrunk, lights, 2.0, None))) <= 2


def test_bad_input_and_lifetime_errors():
    renderer = open_renderer(8)
    with pytest.raises(ValueError, match=r"\(N, 10, H, W\)"):
        renderer.render(torch.zeros(10, 8, 8), (0, 0, 1))
    with pytest.raises(ValueError, match=r"\(M, 3\)"):
        renderer.render(torch.zeros(1, 10, 8, 8), (0, 1))
    with pytest.raises(RuntimeError, match="upload"):
        renderer.render_uploaded((0, 0, 1))
    renderer.close()
    renderer.close()  # closing twice is harmless
    with pytest.raises(RuntimeError, match="closed"):
        renderer.render(torch.zeros(1, 10, 8, 8), (0, 0, 1))


def test_a_context_that_cannot_start_says_what_to_install():
    with pytest.raises(RuntimeError, match="libegl1 libegl-mesa0 libgl1-mesa-dri"):
        GLRenderer(8, backend="no-such-backend")
