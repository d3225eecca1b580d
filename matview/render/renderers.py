"""One renderer interface over the torch GGX and the moderngl GGX (DESIGN §3, STYLE item 6).

`open_renderer("auto" | "gl" | "torch", size)` gives a renderer; every renderer has
`relight(svbrdfs (N, 10, H, W), lights (M, 3), camera_distance, *, exposure=1, clip=True)
-> (N, M, 3, H, W)` float32 linear tensors on the maps' device, image rows top to bottom,
chunked inside, and is a context manager (`close()` releases what it holds). The torch
renderer is the reference formulation; the GL one renders the same formulas on the GPU or
llvmpipe, within ~4e-4 per pixel (`tests/render/test_gl.py`), resampling maps to its `size`.
"""

from __future__ import annotations

from typing import Any, Protocol

import torch
from torch import Tensor

from matview.core.geometry import DEFAULT_CAMERA_DISTANCE
from matview.render.ggx import colocated, render

RENDERERS = ("auto", "gl", "torch")


class Renderer(Protocol):
    name: str

    def relight(self, svbrdfs: Tensor, lights: Tensor, camera_distance: float = DEFAULT_CAMERA_DISTANCE, *,
                exposure: float = 1.0, clip: bool = True) -> Tensor: ...

    def close(self) -> None: ...


class TorchRenderer:
    """`matview.render.ggx.render` behind the renderer interface, `chunk` lights per call."""

    name = "torch"

    def __init__(self, *, chunk: int = 16) -> None:
        self.chunk = int(chunk)

    def relight(self, svbrdfs: Tensor, lights: Tensor, camera_distance: float = DEFAULT_CAMERA_DISTANCE, *,
                exposure: float = 1.0, clip: bool = True) -> Tensor:
        """(N, 10, H, W) maps under (M, 3) point lights, camera at (0, 0, camera_distance): (N, M, 3, H, W)."""
        lights = torch.as_tensor(lights, dtype=svbrdfs.dtype, device=svbrdfs.device).reshape(-1, 3)
        camera = colocated(float(camera_distance)).to(svbrdfs.device)
        return torch.cat([render(svbrdfs[:, None], chunk[None], camera, exposure=exposure, clip=clip)
                          for chunk in lights.split(self.chunk)], dim=1)

    def close(self) -> None:
        pass

    def __enter__(self) -> TorchRenderer:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def open_renderer(kind: str = "auto", size: int = 256) -> Renderer:
    """A renderer: "torch" (`TorchRenderer`), "gl" (`matview.render.gl.GLRenderer(size)`;
    RuntimeError naming what to install when no OpenGL context can be made) or "auto" (GL
    when a context can be made, else torch). Its `name` says which it is."""
    if kind not in RENDERERS:
        raise ValueError(f"renderer must be one of {', '.join(RENDERERS)}, got {kind!r}")
    if kind == "torch":
        return TorchRenderer()
    try:
        from matview.render.gl import GLRenderer  # moderngl and EGL may be missing: then torch renders

        return GLRenderer(size)
    except (RuntimeError, ImportError):
        if kind == "gl":
            raise
        return TorchRenderer()
