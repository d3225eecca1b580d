"""Offscreen 3D preview of a material with pyvista (VTK, EGL): the plane [-1, 1]² displaced by
the height integrated from the normal map, shaded with VTK's PBR model (base colour, ORM and
normal textures from the maps) under one point light, rendered to an image.
"""

from __future__ import annotations

import os
import threading

import numpy as np
import torch

os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")  # headless: no X display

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


def preview_mesh(maps, *, height_scale: float = 1.0, max_relief: float | None = MAX_RELIEF,
                 max_side: int = MAX_MESH_SIDE):
    """pyvista PolyData of the material: one vertex per map pixel (maps larger than `max_side`
    are area-averaged first) at x = 2(j + 0.5)/W - 1, y = 1 - 2(i + 0.5)/H and
    z = height_scale · height_from_normals(normals), with texture coordinates (0..1, v up).
    A relief (max z - min z) above `max_relief` is scaled down to it: noisy normals (an early
    or untrained estimate) integrate to spikes that would hide the material."""
    import pyvista as pv

    from matview.maps import height_from_normals, normalize_normals, resize

    tensor = _maps_tensor(maps)
    if max(tensor.shape[-2:]) > max_side:
        tensor = resize(tensor, max_side)
    normals = normalize_normals(tensor[7:10])
    height = height_from_normals(normals)[0].numpy() * float(height_scale)
    relief = float(height.max() - height.min())
    if max_relief is not None and relief > max_relief:
        height = height * (max_relief / relief)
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


def _texture(image: np.ndarray, srgb: bool = False):
    """(H, W, 3) uint8, row 0 at the top of the material -> a VTK texture."""
    import pyvista as pv

    texture = pv.Texture(np.ascontiguousarray(image))
    texture.interpolate = True
    if srgb:
        texture.UseSRGBColorSpaceOn()
    return texture


def _material_textures(tensor: torch.Tensor):
    """Base colour (sRGB-ish gamma 2.2), ORM (occlusion 1, roughness, metallic) and tangent-space
    normal textures, from the reference conversion `diffuse_specular_to_metal_rough`."""
    from matview.maps import diffuse_specular_to_metal_rough

    base, metallic = diffuse_specular_to_metal_rough(tensor[0:3], tensor[3:6])
    to8 = lambda v: (np.clip(v, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)  # noqa: E731
    base_image = to8(np.moveaxis(base.numpy(), 0, -1) ** (1 / 2.2))
    orm = np.stack([np.ones_like(tensor[6].numpy()), tensor[6].numpy(), metallic[0].numpy()], axis=-1)
    normal_image = to8(np.moveaxis(tensor[7:10].numpy(), 0, -1) * 0.5 + 0.5)
    return _texture(base_image, srgb=True), _texture(to8(orm)), _texture(normal_image)


def render_preview(maps, *, light=(1.5, -1.0, 2.0), size: tuple[int, int] = (320, 240), camera: str = "oblique",
                   height_scale: float = 1.0, light_intensity: float = np.pi, normal_map: bool = True,
                   background=(0.12, 0.12, 0.12)) -> np.ndarray:
    """(H, W, 3) uint8 image of `maps` (10, H', W') as a displaced surface seen from `camera`
    ("oblique", "top" or "side"), lit by one point light at `light` (3,) and nothing else.
    `size` is (width, height) in pixels. The default intensity π matches the reference shading
    (DESIGN §3 has no 1/π on the diffuse term; VTK's PBR has). Rendered offscreen (EGL);
    calls are serialised, so any thread may make them."""
    import pyvista as pv
    import vtk

    if camera not in CAMERAS:
        raise ValueError(f"unknown camera {camera!r}; expected one of {', '.join(CAMERAS)}")
    light = np.asarray(light, dtype=np.float64).reshape(-1)
    if light.shape != (3,):
        raise ValueError(f"light must be a position (x, y, z), got shape {light.shape}")
    tensor = _maps_tensor(maps)
    with _RENDER_LOCK:
        mesh = preview_mesh(tensor, height_scale=height_scale)
        mesh = mesh.compute_normals(cell_normals=False, point_normals=True, auto_orient_normals=False, split_vertices=False)
        plotter = pv.Plotter(off_screen=True, window_size=tuple(int(v) for v in size), lighting="none")
        try:
            plotter.set_background(background)
            base, orm, normal = _material_textures(resize_for_textures(tensor))
            if normal_map:
                tangents = vtk.vtkPolyDataTangents()
                tangents.SetInputData(mesh)
                tangents.Update()
                mesh = pv.wrap(tangents.GetOutput())
            actor = plotter.add_mesh(mesh, pbr=True, metallic=1.0, roughness=1.0, color="white",
                                     smooth_shading=True, scalars=None)
            prop = actor.GetProperty()
            prop.SetBaseColorTexture(base)
            prop.SetORMTexture(orm)
            if normal_map:
                prop.SetNormalTexture(normal)
            point = pv.Light(position=tuple(light), focal_point=(0.0, 0.0, 0.0), light_type="scene light",
                             intensity=light_intensity, positional=True, cone_angle=180.0)
            plotter.add_light(point)
            position, focal, up = CAMERAS[camera]
            plotter.camera_position = [position, focal, up]
            plotter.camera.view_angle = 40.0 if camera != "top" else 2 * np.degrees(np.arctan(1.0 / 3.5))
            return np.asarray(plotter.screenshot(return_img=True))[..., :3].copy()
        finally:
            plotter.close()


def resize_for_textures(tensor: torch.Tensor, max_side: int = 1024) -> torch.Tensor:
    """Textures keep the maps' detail up to `max_side` pixels a side."""
    from matview.maps import resize

    return resize(tensor, max_side) if max(tensor.shape[-2:]) > max_side else tensor
