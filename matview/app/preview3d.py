"""3D preview of a material: the plane [-1, 1]² displaced by the height integrated from the
normal map, shaded with the cards' GGX under one point light (moderngl, `matview.render.gl.surface`),
rendered to an image. `preview_mesh` gives the same surface as a pyvista mesh for export or VTK.

The renders go through moderngl with a context of their own: a second GL library in the kernel
(VTK's EGL window) terminated the EGL display the card renderer relies on.
"""

from __future__ import annotations

import threading

import numpy as np
import torch

MAX_MESH_SIDE = 128
MAX_RELIEF = 0.5  # in the units where the material spans [-1, 1]²
_RENDER_LOCK = threading.Lock()
CAMERAS = {
    "oblique": ((0.0, -2.6, 2.2), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0)),
    "top": ((0.0, 0.0, 3.5), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0)),
    "side": ((0.0, -4.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 1.0)),
}


def _maps_tensor(maps) -> torch.Tensor:
    tensor = getattr(maps, "tensor", maps)
    tensor = torch.as_tensor(np.asarray(tensor) if not isinstance(tensor, torch.Tensor) else tensor)
    if tensor.ndim != 3 or tensor.shape[0] != 10:
        raise ValueError(f"a material preview needs maps of shape (10, H, W), got {tuple(tensor.shape)}")
    return tensor.detach().to("cpu", torch.float32)


def surface_heights(maps, *, height_scale: float = 1.0, max_relief: float | None = MAX_RELIEF,
                    max_side: int = MAX_MESH_SIDE) -> np.ndarray:
    """(side, side) float32 height of the material surface, row 0 at the top: `height_scale` ·
    height_from_normals(normals) (maps larger than `max_side` are area-averaged first). A relief
    (max - min) above `max_relief` is scaled down to it: noisy normals (an early or untrained
    estimate) integrate to spikes that would hide the material."""
    from matview.core.maps import height_from_normals, normalize_normals, resize

    tensor = _maps_tensor(maps)
    if max(tensor.shape[-2:]) > max_side:
        tensor = resize(tensor, max_side)
    height = height_from_normals(normalize_normals(tensor[7:10]))[0].numpy() * float(height_scale)
    relief = float(height.max() - height.min())
    if max_relief is not None and relief > max_relief:
        height = height * (max_relief / relief)
    return height.astype(np.float32)


def preview_mesh(maps, *, height_scale: float = 1.0, max_relief: float | None = MAX_RELIEF,
                 max_side: int = MAX_MESH_SIDE):
    """pyvista PolyData of the material: one vertex per map pixel (maps larger than `max_side`
    are area-averaged first) at x = 2(j + 0.5)/W - 1, y = 1 - 2(i + 0.5)/H and z =
    `surface_heights(...)`, with texture coordinates (0..1, v up)."""
    import pyvista as pv

    height = surface_heights(maps, height_scale=height_scale, max_relief=max_relief, max_side=max_side)
    rows, cols = height.shape
    x = 2.0 * (np.arange(cols) + 0.5) / cols - 1.0
    y = 1.0 - 2.0 * (np.arange(rows) + 0.5) / rows
    xx, yy = np.meshgrid(x, y)
    points = np.stack([xx.ravel(), yy.ravel(), height.ravel()], axis=1)
    index = np.arange(rows * cols).reshape(rows, cols)
    a, b, c, d = index[:-1, :-1], index[:-1, 1:], index[1:, 1:], index[1:, :-1]
    three = np.full(a.size, 3)
    triangles = np.concatenate([np.stack([three, a.ravel(), d.ravel(), c.ravel()], axis=1),
                                np.stack([three, a.ravel(), c.ravel(), b.ravel()], axis=1)])
    mesh = pv.PolyData(points, faces=triangles.ravel())
    u = (np.arange(cols) + 0.5) / cols
    v = 1.0 - (np.arange(rows) + 0.5) / rows
    uu, vv = np.meshgrid(u, v)
    mesh.active_texture_coordinates = np.stack([uu.ravel(), vv.ravel()], axis=1).astype(np.float32)
    return mesh


def render_preview(maps, *, light=(1.5, -1.0, 2.0), size: tuple[int, int] = (320, 240), camera="oblique",
                   height_scale: float = 1.0, tiles: int = 1, exposure: float = 1.0,
                   background=(0.12, 0.12, 0.12)) -> np.ndarray:
    """(H, W, 3) uint8 image of `maps` (10, H', W') as a displaced surface seen from `camera`
    ("oblique", "top", "side", or an (eye, target, up) triple of 3-vectors), lit by one point
    light at `light` (3,) with the cards' GGX (DESIGN §3), gamma 2.2. `size` is (width, height)
    in pixels; `tiles` = 3 repeats the material 3×3 over [-1, 1]². Calls are serialised and use
    one renderer per size, so any thread may make them."""
    if isinstance(camera, str):
        if camera not in CAMERAS:
            raise ValueError(f"unknown camera {camera!r}; expected one of {', '.join(CAMERAS)} or (eye, target, up)")
        eye, target, up = CAMERAS[camera]
    else:
        eye, target, up = camera
    light = np.asarray(light, dtype=np.float64).reshape(-1)
    if light.shape != (3,):
        raise ValueError(f"light must be a position (x, y, z), got shape {light.shape}")
    tensor = _maps_tensor(maps)
    heights = surface_heights(tensor, height_scale=height_scale)
    with _RENDER_LOCK:
        renderer = _surface_renderer(tuple(int(v) for v in size))
        renderer.set_material(tensor.numpy(), heights)
        fov = 40.0 if camera != "top" else 2 * np.degrees(np.arctan(1.0 / 3.5))
        return renderer.render(light, eye, target=target, up=up, fov=fov, tiles=tiles,
                               exposure=exposure, background=background)


_RENDERERS: dict = {}


def _surface_renderer(size: tuple[int, int]):
    """One `SurfaceRenderer` per image size, kept for later previews (call under _RENDER_LOCK)."""
    from matview.render.gl.surface import SurfaceRenderer

    if size not in _RENDERERS:
        _RENDERERS[size] = SurfaceRenderer(size)
    return _RENDERERS[size]
