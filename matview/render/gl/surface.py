"""The material as a displaced 3D surface, rendered with moderngl: the GGX of `ggx.glsl` under
one point light, seen by an orbiting perspective camera, optionally tiled 3×3.

`SurfaceRenderer` owns its own standalone context (EGL), like `GLRenderer`, so the two never
share or clobber GL state; the explorer's 3D view and `matview.app.preview3d.render_preview`
use it instead of a second GL library in the kernel.
"""

from __future__ import annotations

import math
import threading

import numpy as np

from matview.core.geometry import DISPLAY_GAMMA, light_position
from matview.render.gl.renderer import EGL_HINT, _resampled, _shader, _texture_layers

VIEW_FOV_DEGREES = 40.0


def look_at(eye, target=(0.0, 0.0, 0.0), up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """(4, 4) float64 view matrix (OpenGL convention: the camera looks down its -z)."""
    eye, target, up = (np.asarray(v, dtype=np.float64) for v in (eye, target, up))
    forward = target - eye
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, up)
    if np.linalg.norm(right) < 1e-9:  # looking along `up`: any perpendicular will do
        right = np.cross(forward, (0.0, 1.0, 0.0) if abs(forward[1]) < 0.9 else (1.0, 0.0, 0.0))
    right /= np.linalg.norm(right)
    true_up = np.cross(right, forward)
    view = np.eye(4)
    view[0, :3], view[1, :3], view[2, :3] = right, true_up, -forward
    view[:3, 3] = -view[:3, :3] @ eye
    return view


def perspective(fov_degrees: float, aspect: float, near: float = 0.05, far: float = 50.0) -> np.ndarray:
    """(4, 4) float64 OpenGL projection matrix; `fov_degrees` is the vertical field of view."""
    f = 1.0 / math.tan(math.radians(fov_degrees) / 2.0)
    projection = np.zeros((4, 4))
    projection[0, 0], projection[1, 1] = f / aspect, f
    projection[2, 2], projection[2, 3] = (far + near) / (near - far), 2.0 * far * near / (near - far)
    projection[3, 2] = -1.0
    return projection


def orbit_camera(azimuth: float, elevation: float, distance: float) -> tuple[float, float, float]:
    """Camera position at `distance` from the origin; degrees, azimuth from +x towards +y,
    elevation above the material plane."""
    return light_position(azimuth, elevation, distance)


class SurfaceRenderer:
    """Renders (10, H, W) maps as the plane [-1, 1]² displaced by `heights` (side, side).

    `size` is (width, height) in pixels. `set_material(maps, heights)` uploads a material (the
    maps resampled to `texture_size`); `render(light, eye, ...)` draws it. Every method makes the
    renderer's own context current and holds a lock, so any thread may call it.
    """

    def __init__(self, size: tuple[int, int] = (320, 240), *, texture_size: int = 256, backend: str | None = "egl"):
        import moderngl

        width, height = (int(v) for v in size)
        if width < 1 or height < 1:
            raise ValueError(f"size must be positive (width, height), got {size}")
        self.size, self.texture_size = (width, height), int(texture_size)
        self._lock = threading.RLock()
        try:
            self._ctx = moderngl.create_context(standalone=True, require=330, **({"backend": backend} if backend else {}))
        except Exception as error:
            raise RuntimeError(f"could not create a {backend or 'default'} OpenGL context ({error}). {EGL_HINT}") from error
        with self._ctx:
            header = "#version 330 core\n"
            vertex = header + _shader("surface.vert.glsl")
            fragment = header + _shader("ggx.glsl") + _shader("surface.frag.glsl")
            self._program = self._ctx.program(vertex_shader=vertex, fragment_shader=fragment)
            self._program["maps"].value = 0
            self._program["height"].value = 1
            self._vao = self._ctx.vertex_array(self._program, [])
            self._color = self._ctx.renderbuffer((width, height), 4, dtype="f1")
            self._depth = self._ctx.depth_renderbuffer((width, height))
            self._fbo = self._ctx.framebuffer(color_attachments=[self._color], depth_attachment=self._depth)
        self._maps = self._height = None
        self._side = 0

    def set_material(self, maps, heights: np.ndarray) -> None:
        """Upload (10, H, W) maps and the (side, side) surface height (material units, row 0 at the top)."""
        heights = np.ascontiguousarray(heights, dtype=np.float32)
        if heights.ndim != 2 or heights.shape[0] != heights.shape[1] or heights.shape[0] < 2:
            raise ValueError(f"heights must be a square (side, side) array with side >= 2, got {heights.shape}")
        layers = _texture_layers(_resampled(np.asarray(maps, dtype=np.float32)[None], self.texture_size))
        with self._lock:
            self._check_open()
            with self._ctx:
                self._release_material()
                self._maps = self._ctx.texture_array((self.texture_size, self.texture_size, 3), 4, data=layers, dtype="f4")
                self._height = self._ctx.texture(heights.shape[::-1], 1, data=heights, dtype="f4")
                for texture in (self._maps, self._height):
                    texture.repeat_x = texture.repeat_y = False
        self._side = heights.shape[0]

    def render(self, light, eye, *, target=(0.0, 0.0, 0.0), up=(0.0, 0.0, 1.0), fov: float = VIEW_FOV_DEGREES,
               tiles: int = 1, height_scale: float = 1.0, exposure: float = 1.0, gamma: float = DISPLAY_GAMMA,
               background=(0.12, 0.12, 0.12)) -> np.ndarray:
        """(height, width, 3) uint8, top row first: the material under a point light at `light` (3,)
        seen from `eye` (3,) looking at `target`, `tiles` × `tiles` copies spanning [-1, 1]²."""
        if tiles < 1:
            raise ValueError(f"tiles must be at least 1, got {tiles}")
        light = np.asarray(light, dtype=np.float64).reshape(-1)
        if light.shape != (3,):
            raise ValueError(f"light must be a position (x, y, z), got shape {light.shape}")
        width, height = self.size
        matrix = perspective(fov, width / height) @ look_at(eye, target, up)
        with self._lock:
            self._check_open()
            if self._maps is None:
                raise RuntimeError("call set_material(maps, heights) before render()")
            with self._ctx:
                self._fbo.use()
                self._ctx.viewport = (0, 0, width, height)
                self._ctx.enable(self._ctx.DEPTH_TEST)
                self._fbo.clear(*[float(v) for v in background], 1.0, depth=1.0)
                self._maps.use(location=0)
                self._height.use(location=1)
                program = self._program
                program["side"].value = self._side
                program["tiles"].value = int(tiles)
                program["height_scale"].value = float(height_scale)
                program["view_projection"].write(matrix.T.astype("f4").tobytes())
                program["light_pos"].value = tuple(float(v) for v in light)
                program["camera_pos"].value = tuple(float(v) for v in eye)
                program["exposure"].value = float(exposure)
                program["inv_gamma"].value = 1.0 / float(gamma)
                self._vao.render(mode=self._ctx.TRIANGLES, vertices=6 * (self._side - 1) ** 2, instances=tiles * tiles)
                raw = self._fbo.read(components=3, dtype="f1")
        return np.frombuffer(raw, dtype=np.uint8).reshape(height, width, 3)[::-1].copy()

    def _release_material(self) -> None:
        for texture in (self._maps, self._height):
            if texture is not None:
                texture.release()
        self._maps = self._height = None

    def _check_open(self) -> None:
        if self._ctx is None:
            raise RuntimeError("this SurfaceRenderer is closed")

    def close(self) -> None:
        """Release every GL object and the context; further calls raise RuntimeError."""
        with self._lock:
            if self._ctx is None:
                return
            with self._ctx:
                self._release_material()
                for resource in (self._fbo, self._color, self._depth, self._vao, self._program):
                    resource.release()
            self._ctx.release()
            self._ctx = None

    def __enter__(self) -> "SurfaceRenderer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

