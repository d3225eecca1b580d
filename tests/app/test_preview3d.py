"""The pyvista 3D preview, offscreen: geometry from the normals, texture orientation, light."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from matview.app.preview3d import preview_mesh, render_preview
from matview.core.maps import height_from_normals, normals_from_height

SIZE = 32
BACKGROUND = 31  # round(0.12 * 255)


def flat(diffuse=0.8, specular=0.04, roughness=0.6) -> np.ndarray:
    maps = np.zeros((10, SIZE, SIZE), np.float32)
    maps[0:3], maps[3:6], maps[6], maps[9] = diffuse, specular, roughness, 1.0
    return maps


def bumpy(amplitude=0.15) -> np.ndarray:
    j, i = np.meshgrid(np.arange(SIZE), np.arange(SIZE))
    x, y = 2 * (j + 0.5) / SIZE - 1, 1 - 2 * (i + 0.5) / SIZE
    height = torch.tensor(amplitude * np.exp(-(x**2 + y**2) / 0.1), dtype=torch.float32)[None]
    maps = flat()
    maps[7:10] = normals_from_height(height).numpy()
    return maps


def test_mesh_vertices_sit_on_the_pixel_grid_at_the_integrated_height():
    maps = bumpy()
    mesh = preview_mesh(maps, height_scale=2.0)
    points = np.asarray(mesh.points).reshape(SIZE, SIZE, 3)
    assert points[0, 0, 0] == pytest.approx(-1 + 1 / SIZE) and points[0, 0, 1] == pytest.approx(1 - 1 / SIZE)
    assert points[-1, -1, 0] == pytest.approx(1 - 1 / SIZE) and points[-1, -1, 1] == pytest.approx(-1 + 1 / SIZE)
    expected = 2.0 * height_from_normals(torch.from_numpy(maps[7:10]))[0].numpy()
    np.testing.assert_allclose(points[..., 2], expected, atol=1e-6)
    assert points[..., 2].max() - points[..., 2].min() == pytest.approx(2 * 0.15, rel=0.1)  # the bump's height
    assert mesh.n_cells == 2 * (SIZE - 1) ** 2
    noisy = flat()
    noisy[7:10] = np.random.default_rng(0).normal(size=(3, SIZE, SIZE)) * [[[0.5]], [[0.5]], [[0.0]]] + [[[0]], [[0]], [[1]]]
    noisy[7:10] /= np.linalg.norm(noisy[7:10], axis=0)
    relief = np.ptp(np.asarray(preview_mesh(noisy, height_scale=10.0).points)[:, 2])
    assert relief == pytest.approx(0.5)                                # spikes are capped at max_relief
    uv = np.asarray(mesh.active_texture_coordinates).reshape(SIZE, SIZE, 2)
    assert uv[0, 0, 1] > 0.9 and uv[-1, 0, 1] < 0.1            # image row 0 is the top (v = 1)


def test_lambertian_under_an_overhead_light_matches_the_reference_shading():
    image = render_preview(flat(diffuse=0.5, specular=0.0, roughness=1.0), camera="top", light=(0, 0, 50),
                           size=(64, 64))
    assert image.shape == (64, 64, 3) and image.dtype == np.uint8
    # DESIGN §3: radiance = diffuse · n·l (no 1/π) with n·l ≈ 1, gamma 2.2 on display, as the cards
    assert image[32, 32].astype(float) == pytest.approx([255 * 0.5 ** (1 / 2.2)] * 3, abs=3)


def test_the_card_renderer_still_works_after_a_preview():
    """Defect 1 of issue 15: after a 3D preview the card renderer could no longer create
    textures ("cannot create texture"), so every card broke after the first pick."""
    from matview.render.gl import GLRenderer

    maps = flat(diffuse=0.5, specular=0.0, roughness=1.0)[None]
    with GLRenderer(SIZE) as cards:
        cards.upload(maps)
        before = cards.render_uploaded((0.0, 0.0, 3.0))
        render_preview(maps[0], size=(48, 48))
        cards.upload(maps)                                     # creates textures again
        np.testing.assert_array_equal(cards.render_uploaded((0.0, 0.0, 3.0)), before)
        render_preview(maps[0], size=(48, 48), tiles=3)        # and the other way round
        np.testing.assert_array_equal(cards.render_uploaded((0.0, 0.0, 3.0)), before)


def test_tiling_repeats_the_material_three_times_a_side():
    maps = flat()
    maps[0:3, :, : SIZE // 2] = np.array([0.8, 0.05, 0.05])[:, None, None]   # left half red
    image = render_preview(maps, camera="top", light=(0, 0, 3), size=(96, 96), tiles=3).astype(float)
    row = image[48, :, 0] - image[48, :, 1]
    red = row > 40
    assert 5 <= np.count_nonzero(np.diff(red.astype(int)) != 0) <= 6     # three red bands, not one


def test_texture_orientation_and_light_direction():
    maps = flat()
    maps[0:3, : SIZE // 2] = np.array([0.8, 0.05, 0.05])[:, None, None]   # top half red
    image = render_preview(maps, camera="top", light=(0, 0, 3), size=(96, 96)).astype(float)
    top, bottom = image[10:40, 30:66], image[56:86, 30:66]
    assert top[..., 0].mean() > 2 * top[..., 1].mean()
    assert abs(bottom[..., 0].mean() - bottom[..., 1].mean()) < 10
    left_lit = render_preview(flat(), camera="top", light=(-2, 0, 0.5), size=(96, 96)).astype(float)
    assert left_lit[:, 10:40].mean() > left_lit[:, 56:86].mean() + 10


def test_displacement_shows_in_a_side_view():
    flat_side = render_preview(flat(), camera="side", light=(0, -3, 1), size=(96, 96))
    bump_side = render_preview(bumpy(), camera="side", light=(0, -3, 1), size=(96, 96), height_scale=2.0)
    above = lambda image: int((np.abs(image[:44].astype(int) - BACKGROUND).max(axis=-1) > 20).sum())  # noqa: E731
    assert above(flat_side) == 0 and above(bump_side) > 20


def test_bad_input_is_refused():
    with pytest.raises(ValueError, match=r"\(10, H, W\)"):
        render_preview(np.zeros((9, 8, 8), np.float32))
    with pytest.raises(ValueError, match="camera"):
        render_preview(flat(), camera="fisheye")
    with pytest.raises(ValueError, match="light"):
        render_preview(flat(), light=(1, 2))
    assert math.isfinite(float(render_preview(flat(), size=(32, 32)).mean()))
