"""Renderer performance figures for `matview bench`: each function returns a JSON-ready dict.

Run on its own with `python -m benchmarks.render_bench` (from the repository root).
"""

from __future__ import annotations

import json
import math
import statistics
import time

import torch


def synthetic_svbrdfs(count: int, size: int, seed: int = 0) -> torch.Tensor:
    """(count, 10, size, size) smooth random materials (the content does not change the cost)."""
    generator = torch.Generator().manual_seed(seed)
    coarse = torch.rand(count, 10, 8, 8, generator=generator)
    maps = torch.nn.functional.interpolate(coarse, size=(size, size), mode="bicubic", align_corners=False).clamp(0, 1)
    normal = maps[:, 7:10] * 2 - 1
    normal[:, 2] = normal[:, 2].abs() + 0.5
    maps[:, 7:10] = normal / normal.norm(dim=1, keepdim=True)
    maps[:, 6] = maps[:, 6] * 0.8 + 0.1
    return maps


def torch_dome_time(size: int = 256, num_lights: int = 128, repeats: int = 3, threads: int | None = None) -> dict:
    """Seconds (wall and CPU) for the torch renderer to render one size² material under the
    evaluation dome (no autograd, CPU), median of `repeats` runs after one warm-up."""
    from matview.render import render_dome

    previous = torch.get_num_threads()
    if threads is not None:
        torch.set_num_threads(threads)
    try:
        svbrdf = synthetic_svbrdfs(1, size)[0]
        times, cpu_times = [], []
        with torch.no_grad():
            render_dome(svbrdf, num_lights=num_lights)
            for _ in range(repeats):
                start, cpu_start = time.perf_counter(), time.process_time()
                render_dome(svbrdf, num_lights=num_lights)
                times.append(time.perf_counter() - start)
                cpu_times.append(time.process_time() - cpu_start)
        used_threads = torch.get_num_threads()
    finally:
        torch.set_num_threads(previous)
    seconds = statistics.median(times)
    return {
        "benchmark": "torch_dome_render",
        "size": size,
        "lights": num_lights,
        "seconds": round(seconds, 4),
        "ms_per_light": round(1000 * seconds / num_lights, 3),
        "cpu_seconds": round(statistics.median(cpu_times), 4),  # summed over threads; robust to a busy machine
        "torch_threads": used_threads,
        "device": "cpu",
    }


def gl_relight_fps(num_replicates: int = 10, size: int = 256, frames: int = 120) -> dict:
    """Frames per second of the GL live path: `num_replicates` size² materials uploaded once,
    relit by a light circling the material, each frame rendered and read back as uint8 RGB."""
    from matview.render.gl import GLRenderer

    svbrdfs = synthetic_svbrdfs(num_replicates, size)
    with GLRenderer(size) as renderer:
        renderer.upload(svbrdfs)
        renderer.render_uploaded((0.0, 0.0, 2.0))  # warm-up: shader compile, first allocation
        frame_times = []
        cpu_start = time.process_time()
        for frame in range(frames):
            angle = 2 * math.pi * frame / frames
            light = (math.cos(angle), math.sin(angle), 1.5)
            start = time.perf_counter()
            renderer.render_uploaded(light)
            frame_times.append(time.perf_counter() - start)
        cpu_seconds = time.process_time() - cpu_start
        info = renderer.info
    total = sum(frame_times)
    return {
        "benchmark": "gl_live_relight",
        "replicates": num_replicates,
        "size": size,
        "frames": frames,
        "fps": round(frames / total, 1),
        "median_frame_ms": round(1000 * statistics.median(frame_times), 2),
        # CPU time of all threads (llvmpipe's included): on an idle machine with C cores the
        # frame rate is at most C / cpu_s_per_frame.
        "cpu_ms_per_frame": round(1000 * cpu_seconds / frames, 2),
        "gl_renderer": info["GL_RENDERER"],
    }


def gl_dome_time(size: int = 256, num_lights: int = 128) -> dict:
    """Seconds for the GL renderer to render one size² material under the dome (float32 readback)."""
    import numpy as np

    from matview.render.gl import GLRenderer
    from matview.render import dome_lights

    svbrdf = synthetic_svbrdfs(1, size)
    lights = dome_lights(num_lights).numpy()
    with GLRenderer(size) as renderer:
        renderer.render(svbrdf, lights[:2], 2.41, dtype=np.float32)
        start = time.perf_counter()
        renderer.render(svbrdf, lights, 2.41, dtype=np.float32)
        seconds = time.perf_counter() - start
        info = renderer.info
    return {"benchmark": "gl_dome_render", "size": size, "lights": num_lights, "seconds": round(seconds, 4), "gl_renderer": info["GL_RENDERER"]}


def run_all(quick: bool = False) -> list[dict]:
    """Every renderer benchmark at its default settings (quick: the torch dome and the GL relight
    at 32², seconds; for tests)."""
    if quick:
        return [torch_dome_time(size=32, num_lights=8, repeats=1), gl_relight_fps(num_replicates=2, size=32, frames=10)]
    return [torch_dome_time(), gl_relight_fps(), gl_dome_time()]


if __name__ == "__main__":
    print(json.dumps(run_all(), indent=2))
