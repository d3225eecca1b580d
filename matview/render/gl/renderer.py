"""Headless moderngl GGX renderer: the formulas of `matview.render` in GLSL (`ggx.glsl`).

`GLRenderer` owns a standalone OpenGL 3.3 context (EGL by default, which Mesa's llvmpipe
provides without a display). `render` uploads replicates' maps as float32 into a texture array
(`relight.frag.glsl`) and relights them into an off-screen framebuffer read back as numpy
arrays; the live path (`upload` + `render_uploaded`, `live.frag.glsl`) keeps packed maps on
the GPU and reads back 8-bit frames.
"""

from __future__ import annotations

import threading
from importlib import resources

import numpy as np
import torch

from matview.core.geometry import DEFAULT_CAMERA_DISTANCE, DISPLAY_GAMMA
from matview.core.maps import resize

EGL_HINT = (
    "matview's GL renderer needs an OpenGL 3.3 context through EGL. Install Mesa's EGL and "
    "drivers (Debian/Ubuntu: apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri), "
    "or use the torch renderer (--backend torch)."
)
# Largest framebuffer `render` allocates at once, in pixels (64 MiB as RGBA float32).
MAX_FRAMEBUFFER_PIXELS = 1 << 22
MAX_ENV_LIGHTS = 32  # as in live.frag.glsl


def _shader(name: str) -> str:
    return resources.files("matview.render.gl").joinpath(name).read_text(encoding="utf-8")


def _program_sources(fragment: str) -> tuple[str, str]:
    header = "#version 330 core\n"
    return header + _shader("fullscreen.vert.glsl"), header + _shader("ggx.glsl") + _shader("packed.glsl") + _shader(fragment)


def _resampled(svbrdfs, size: int) -> torch.Tensor:
    """(N, 10, H, W) torch/numpy → (N, 10, S, S) float32 CPU tensor (`maps.resize`: area when
    shrinking, bilinear when enlarging)."""
    maps = svbrdfs if isinstance(svbrdfs, torch.Tensor) else torch.as_tensor(np.asarray(svbrdfs))
    if maps.dim() != 4 or maps.shape[1] != 10:
        raise ValueError(f"svbrdfs must have shape (N, 10, H, W), got {tuple(maps.shape)}")
    return resize(maps.detach().to("cpu", torch.float32), size)


def _texture_layers(maps: torch.Tensor) -> np.ndarray:
    """(N, 10, S, S) → texture-array layers (3N, S, S, 4) float32, three per replicate:
    (diffuse.rgb, roughness), (specular.rgb, 0), (normal.xyz, 0)."""
    zeros = torch.zeros_like(maps[:, :1])
    layers = torch.stack(
        (
            torch.cat((maps[:, 0:3], maps[:, 6:7]), dim=1),
            torch.cat((maps[:, 3:6], zeros), dim=1),
            torch.cat((maps[:, 7:10], zeros), dim=1),
        ),
        dim=1,
    )  # (N, 3, 4, S, S)
    return np.ascontiguousarray(layers.flatten(0, 1).permute(0, 2, 3, 1).numpy())


def _unorm(values: np.ndarray, bits: int) -> np.ndarray:
    return np.round(np.clip(values, 0.0, 1.0) * (2**bits - 1)).astype(np.uint32)


def _pack_11_11_10(rgb: np.ndarray) -> np.ndarray:
    return _unorm(rgb[:, 0], 11) | (_unorm(rgb[:, 1], 11) << 11) | (_unorm(rgb[:, 2], 10) << 22)


def _packed_texels(maps: torch.Tensor) -> np.ndarray:
    """(N, 10, S, S) → (N·S, S, 4) uint32, one texel per pixel for live.frag.glsl: diffuse and
    specular 11/11/10-bit, normal x, y 16-bit (after normalising and flipping to z ≥ 0),
    roughness as float32 bits; replicates stacked by rows."""
    normal = maps[:, 7:10] / maps[:, 7:10].norm(dim=1, keepdim=True).clamp_min(1e-12)
    normal = torch.where(normal[:, 2:3] < 0, -normal, normal).numpy()
    values = maps.numpy()
    texels = np.stack(
        (
            _pack_11_11_10(values[:, 0:3]),
            _pack_11_11_10(values[:, 3:6]),
            _unorm(normal[:, 0] * 0.5 + 0.5, 16) | (_unorm(normal[:, 1] * 0.5 + 0.5, 16) << 16),
            np.ascontiguousarray(values[:, 6]).view(np.uint32),
        ),
        axis=-1,
    )  # (N, S, S, 4)
    return np.ascontiguousarray(texels.reshape(-1, texels.shape[2], 4))


def packed_texels(svbrdfs) -> np.ndarray:
    """(N, 10, S, S) maps (numpy or torch) → (N·S, S, 4) uint32 texels of the live path's packing
    (what `GLRenderer.upload` sends to the GPU; a browser canvas takes the same bytes)."""
    return _packed_texels(torch.as_tensor(np.asarray(svbrdfs, dtype=np.float32)))


def _camera(distance: float) -> tuple[float, float, float]:
    if not distance > 0:
        raise ValueError(f"camera distance must be positive, got {distance}")
    return (0.0, 0.0, float(distance))


def _light(light) -> tuple[float, float, float]:
    position = np.asarray(light, dtype=np.float64)
    if position.shape != (3,):
        raise ValueError(f"a light position must have shape (3,), got {position.shape}")
    return tuple(float(v) for v in position)


class GLRenderer:
    """Off-screen GGX relighting of N replicates under point lights.

    size: the output tile size S (maps of another size are resampled: area when shrinking,
    bilinear when enlarging). backend: moderngl's standalone backend ("egl" works headless;
    None picks moderngl's default). Use as a context manager or call `close()`. Every method
    makes the context current and holds a lock, so a renderer may be shared between threads.

    Three ways to render: `relight(svbrdfs, lights)`, the renderer interface every renderer
    has (`matview.render.renderers`: tensors (N, M, 3, S, S), like the torch renderer);
    `render(svbrdfs, lights)` uploads, renders N×M images and returns them as numpy arrays;
    for live relighting, `upload(svbrdfs)` once and then `render_uploaded(light)` per frame.
    """

    name = "gl"

    def __init__(self, size: int = 256, *, backend: str | None = "egl"):
        import moderngl

        if size < 1:
            raise ValueError(f"render size must be positive, got {size}")
        self.size = int(size)
        self._lock = threading.RLock()
        try:
            options = {"backend": backend} if backend else {}
            self._ctx = moderngl.create_context(standalone=True, require=330, **options)
        except Exception as error:  # glcontext raises several types: missing library, no display, ...
            raise RuntimeError(f"could not create a {backend or 'default'} OpenGL context ({error}). {EGL_HINT}") from error
        with self._ctx:
            limits = self._ctx.info
            self._max_layers = int(limits["GL_MAX_ARRAY_TEXTURE_LAYERS"])
            self._max_side = int(min(limits["GL_MAX_RENDERBUFFER_SIZE"], *limits["GL_MAX_VIEWPORT_DIMS"]))
            self._programs = {}
            for name, fragment, sampler in (("relight", "relight.frag.glsl", "maps"), ("live", "live.frag.glsl", "packed_maps")):
                vertex_source, fragment_source = _program_sources(fragment)
                program = self._ctx.program(vertex_shader=vertex_source, fragment_shader=fragment_source)
                program[sampler].value = 0
                self._programs[name] = (program, self._ctx.vertex_array(program, []))
        self._live = None  # (packed maps texture, framebuffer, renderbuffer, count) of `upload`

    # -- lifetime -------------------------------------------------------------------------
    def close(self) -> None:
        """Release every GL object and the context; further calls raise RuntimeError."""
        with self._lock:
            if self._ctx is None:
                return
            with self._ctx:
                self._release_live()
                for program, vao in self._programs.values():
                    vao.release()
                    program.release()
            self._ctx.release()
            self._ctx = None

    def __enter__(self) -> "GLRenderer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def info(self) -> dict:
        """The GL vendor, renderer and version strings."""
        self._check_open()
        return {key: self._ctx.info[key] for key in ("GL_VENDOR", "GL_RENDERER", "GL_VERSION")}

    def _check_open(self) -> None:
        if self._ctx is None:
            raise RuntimeError("this GLRenderer is closed")

    # -- drawing ----------------------------------------------------------------------------
    def _maps_texture(self, svbrdfs):
        layers = _texture_layers(_resampled(svbrdfs, self.size))
        if layers.shape[0] > self._max_layers:
            raise ValueError(f"at most {self._max_layers // 3} replicates fit one upload, got {layers.shape[0] // 3}")
        texture = self._ctx.texture_array((self.size, self.size, layers.shape[0]), 4, data=layers, dtype="f4")
        return texture, layers.shape[0] // 3

    def _draw(self, name, light, camera_distance, exposure, gamma, viewport, **uniforms) -> None:
        program, vao = self._programs[name]
        uniforms.update(
            size=self.size,
            light_pos=_light(light),
            camera_pos=_camera(camera_distance),
            exposure=float(exposure),
            inv_gamma=0.0 if gamma is None else 1.0 / float(gamma),
        )
        for key, value in uniforms.items():
            program[key].value = value
        self._ctx.viewport = viewport
        vao.render(mode=self._ctx.TRIANGLES, vertices=3)

    def render(
        self,
        svbrdfs,
        lights,
        camera_distance: float = DEFAULT_CAMERA_DISTANCE,
        *,
        exposure: float = 1.0,
        gamma: float | None = None,
        dtype=np.uint8,
        clip: bool = True,
    ) -> np.ndarray:
        """Render every replicate under every light: (N, M, S, S, 3), image rows top to bottom.

        svbrdfs: (N, 10, H, W) torch tensor or numpy array (DESIGN §2 layout); lights: (M, 3)
        or (3,) positions; the camera sits at (0, 0, camera_distance). gamma=None keeps linear
        values, 2.2 encodes for display. dtype: np.uint8 (round(v·255), always clipped) or
        np.float32 (clipped to [0, 1] unless clip=False and gamma is None).
        """
        dtype = np.dtype(dtype)
        if dtype not in (np.dtype(np.uint8), np.dtype(np.float32)):
            raise ValueError(f"dtype must be uint8 or float32, got {dtype}")
        lights = np.asarray(lights.detach().cpu() if isinstance(lights, torch.Tensor) else lights, dtype=np.float64)
        if lights.ndim == 1:
            lights = lights[None]
        if lights.ndim != 2 or lights.shape[1] != 3 or len(lights) == 0:
            raise ValueError(f"lights must have shape (M, 3) with M >= 1, got {lights.shape}")
        with self._lock:
            self._check_open()
            with self._ctx:
                texture, count = self._maps_texture(svbrdfs)
                try:
                    texture.use(location=0)
                    return self._render_all(count, lights, camera_distance, exposure, gamma, dtype, clip)
                finally:
                    texture.release()

    def relight(self, svbrdfs, lights, camera_distance: float = DEFAULT_CAMERA_DISTANCE, *, exposure: float = 1.0,
                clip: bool = True) -> torch.Tensor:
        """The renderer interface (`matview.render.renderers`): (N, 10, H, W) maps under (M, 3)
        lights → (N, M, 3, S, S) float32 linear tensor on the maps' device, like `TorchRenderer`."""
        device = svbrdfs.device if isinstance(svbrdfs, torch.Tensor) else torch.device("cpu")
        maps = svbrdfs.detach().cpu() if isinstance(svbrdfs, torch.Tensor) else svbrdfs
        images = self.render(maps, lights, camera_distance, exposure=exposure, dtype=np.float32, clip=clip)
        return torch.from_numpy(images).permute(0, 1, 4, 2, 3).to(device)

    def _render_all(self, count, lights, camera_distance, exposure, gamma, dtype, clip) -> np.ndarray:
        size = self.size
        tiles_per_side = max(1, self._max_side // size)
        per_pass = max(1, MAX_FRAMEBUFFER_PIXELS // (size * size))
        replicates_per_pass = min(count, tiles_per_side, per_pass)
        lights_per_pass = max(1, min(len(lights), tiles_per_side, per_pass // replicates_per_pass))
        gl_dtype = "f4" if dtype == np.float32 else "f1"
        color = self._ctx.renderbuffer((lights_per_pass * size, replicates_per_pass * size), 4, dtype=gl_dtype)
        fbo = self._ctx.framebuffer(color_attachments=[color])
        images = np.empty((count, len(lights), size, size, 3), dtype=dtype)
        try:
            fbo.use()
            for first in range(0, count, replicates_per_pass):
                replicates = min(replicates_per_pass, count - first)
                for start in range(0, len(lights), lights_per_pass):
                    chunk = lights[start : start + lights_per_pass]
                    for column, light in enumerate(chunk):
                        viewport = (column * size, 0, size, replicates * size)
                        self._draw(
                            "relight", light, camera_distance, exposure, gamma, viewport,
                            origin=(column * size, 0), first_replicate=first, clip_output=bool(clip),
                        )
                    viewport = (0, 0, len(chunk) * size, replicates * size)
                    raw = fbo.read(viewport=viewport, components=4, dtype=gl_dtype)
                    atlas = np.frombuffer(raw, dtype=dtype).reshape(replicates, size, len(chunk), size, 4)
                    images[first : first + replicates, start : start + len(chunk)] = atlas[..., :3].transpose(0, 2, 1, 3, 4)
        finally:
            fbo.release()
            color.release()
        return images

    # -- live relighting --------------------------------------------------------------------
    def upload(self, svbrdfs) -> None:
        """Keep (N, 10, H, W) replicates on the GPU for `render_uploaded` (replaces earlier ones).

        The live path packs each pixel's maps into one 128-bit texel (albedos 11/11/10-bit,
        normal x, y 16-bit, roughness float) so a frame costs one texture fetch per pixel; its
        8-bit frames agree with `render` within 1-2 levels.
        """
        maps = _resampled(svbrdfs, self.size)
        count = maps.shape[0]
        if count * self.size > self._max_side:
            raise ValueError(f"at most {self._max_side // self.size} replicates of {self.size}² fit one live frame, got {count}")
        texels = _packed_texels(maps)
        with self._lock:
            self._check_open()
            with self._ctx:
                texture = self._ctx.texture((self.size, count * self.size), 4, data=texels, dtype="u4")
                self._release_live()
                color = self._ctx.renderbuffer((self.size, count * self.size), 4, dtype="f1")
                fbo = self._ctx.framebuffer(color_attachments=[color])
                self._live = (texture, fbo, color, count)

    @property
    def uploaded_count(self) -> int:
        """How many replicates `upload` holds (0 before the first upload)."""
        return 0 if self._live is None else self._live[3]

    def render_uploaded(
        self,
        light,
        *,
        camera_distance: float = DEFAULT_CAMERA_DISTANCE,
        exposure: float = 1.0,
        gamma: float | None = DISPLAY_GAMMA,
        as_bytes: bool = False,
        environment=None,
    ):
        """One frame of the uploaded replicates under `light` (3,): (N, S, S, 3) uint8, top row
        first, gamma-encoded for display by default; with as_bytes, a list of N packed RGB
        byte strings (S·S·3 each, same row order). `environment` = (directions (K, 3) unit,
        weights (K, 3)), K <= MAX_ENV_LIGHTS, lights with the sum of K distant lights instead
        (`light` is then ignored): Σ_k weight_k · shading(direction_k)."""
        env = self._environment_uniforms(environment)
        with self._lock:
            self._check_open()
            if self._live is None:
                raise RuntimeError("call upload(svbrdfs) before render_uploaded(light)")
            texture, fbo, _, count = self._live
            with self._ctx:
                texture.use(location=0)
                fbo.use()
                program = self._programs["live"][0]
                program["env_count"].value = env[0]
                if env[0]:
                    program["env_directions"].write(env[1])
                    program["env_weights"].write(env[2])
                self._draw("live", light, camera_distance, exposure, gamma, (0, 0, self.size, count * self.size))
                raw = fbo.read(components=3, dtype="f1")
        if as_bytes:
            stride = self.size * self.size * 3
            return [raw[k * stride : (k + 1) * stride] for k in range(count)]
        return np.frombuffer(raw, dtype=np.uint8).reshape(count, self.size, self.size, 3)

    @staticmethod
    def _environment_uniforms(environment) -> tuple[int, bytes, bytes]:
        if environment is None:
            return 0, b"", b""
        directions, weights = (np.asarray(a, dtype=np.float32) for a in environment)
        if directions.ndim != 2 or directions.shape[1] != 3 or weights.shape != directions.shape:
            raise ValueError(f"environment lights need directions and weights of shape (K, 3), got "
                             f"{directions.shape} and {weights.shape}")
        if not 1 <= len(directions) <= MAX_ENV_LIGHTS:
            raise ValueError(f"1 to {MAX_ENV_LIGHTS} environment lights, got {len(directions)}")
        directions = directions / np.maximum(np.linalg.norm(directions, axis=1, keepdims=True), 1e-12)
        pad = np.zeros((MAX_ENV_LIGHTS - len(directions), 3), np.float32)
        return len(directions), np.concatenate([directions, pad]).tobytes(), np.concatenate([weights, pad]).tobytes()

    def _release_live(self) -> None:
        if self._live is not None:
            for resource in self._live[:3]:
                resource.release()
            self._live = None
