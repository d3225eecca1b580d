"""Capture performance for `matview bench`: 10 replicates × 20 Euler-A steps at 256², end to end.

    .venv/bin/python -m benchmarks.capture_bench [--preset small-colocated] [--seeds 10] [--steps 20] [--resolution 256]

End to end = `matview.capture.capture` on a photo file: loading and resizing the photo, the
condition, sampling every replicate, converting to maps and ranking by render error (LPIPS).
`preset` is an installed model (default the embedded small-colocated, what `matview capture`
runs) or a network preset, built fresh (untrained: weights do not change the cost).
Goal: ≤ 10 s with the small model at 256². Prints JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import torch

from matview.core.settings import PRECISIONS
from matview.diffusion.network import PRESETS

GOAL_SECONDS = 10.0


def _photo_file(folder: Path, size: int) -> Path:
    from matview.core.io import write_image
    from matview.core.geometry import DEFAULT_CAMERA_DISTANCE, to_display
    from matview.render import render_colocated

    from benchmarks.render_bench import synthetic_svbrdfs

    photo = to_display(render_colocated(synthetic_svbrdfs(1, size)[0], DEFAULT_CAMERA_DISTANCE))
    path = folder / "photo.png"
    write_image(path, photo.permute(1, 2, 0))
    return path


def capture_time(
    *,
    preset: str = "small-colocated",
    variant: str = "colocated",
    num_seeds: int = 10,
    steps: int = 20,
    resolution: int = 256,
    sampler: str = "euler_a",
    device: str | None = None,
    threads: int | None = None,
    warmup: bool = True,
    precision: str = "auto",
) -> dict:
    """Seconds for one capture of `num_seeds` replicates × `steps` steps at `resolution`², split
    into sampling (first to last sampler step) and the rest (photo, maps, ranking)."""
    from matview.diffusion import models
    from matview.capture import capture

    if threads is not None:
        torch.set_num_threads(threads)
    device = device or ("cuda" if torch.cuda.is_available() else "cpu")
    torch.manual_seed(0)
    model = models.build(preset, variant) if preset in PRESETS else models.load(preset)
    variant = model.variant.name
    with tempfile.TemporaryDirectory() as folder:
        photo = _photo_file(Path(folder), resolution)
        settings = dict(variant=variant, model=model, resolution=resolution, sampler=sampler, device=device, progress=False,
                        precision=precision)
        if warmup:  # first-call costs (LPIPS weights, allocator, kernels) are not per capture
            capture(photo, num_seeds=1, steps=1, **settings)
        step_times: list[float] = []

        def on_step(event: dict) -> None:
            if device.startswith("cuda"):
                torch.cuda.synchronize()
            step_times.append(time.perf_counter())

        if device.startswith("cuda"):
            torch.cuda.synchronize()
        start, cpu_start = time.perf_counter(), time.process_time()
        result = capture(photo, num_seeds=num_seeds, steps=steps, callback=on_step, **settings)
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        total, cpu_total = time.perf_counter() - start, time.process_time() - cpu_start
    # callbacks fire after each step's network call: steps 2..N span N-1 step intervals
    per_step = (step_times[-1] - step_times[0]) / max(len(step_times) - 1, 1)
    return {
        "benchmark": "capture_end_to_end",
        "preset": preset,
        "variant": variant,
        "replicates": num_seeds,
        "steps": steps,
        "sampler": sampler,
        "resolution": resolution,
        "batch_size": result.settings["batch_size"],
        "device": str(result.settings["device"]),
        "precision": result.settings["precision"],
        "device_name": torch.cuda.get_device_name() if device.startswith("cuda") else "cpu",
        "threads": torch.get_num_threads(),
        "parameters": sum(p.numel() for p in model.parameters()),
        "seconds": round(total, 3),
        # CPU time of all threads: on a busy machine wall time overstates the cost; this / threads
        # is roughly the wall time the same run takes on an idle one
        "cpu_seconds": round(cpu_total, 3),
        "load_average_1min": round(os.getloadavg()[0], 2),
        "seconds_per_step": round(per_step, 4),
        "seconds_outside_sampling": round(total - per_step * len(step_times), 3),
        "goal_seconds": GOAL_SECONDS,
        "meets_goal": total <= GOAL_SECONDS,
    }


def run_all(quick: bool = False) -> list[dict]:
    """The capture benchmark at its default settings (10 × 20 Euler-A steps, 256², the embedded
    small-colocated model) in float32 and bf16 autocast, and at 128², the embedded models'
    default replicate size. quick: a tiny network, 2 × 2 steps at 32² (seconds; for tests)."""
    if quick:
        return [capture_time(preset="tiny", num_seeds=2, steps=2, resolution=32)]
    return [capture_time(), capture_time(precision="bf16"), capture_time(resolution=128)]


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="small-colocated", help="installed model or network preset")
    parser.add_argument("--variant", default="colocated")
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--resolution", type=int, default=256)
    parser.add_argument("--sampler", default="euler_a")
    parser.add_argument("--device", default=None)
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--precision", default="auto", choices=PRECISIONS)
    args = parser.parse_args()
    print(json.dumps(capture_time(preset=args.preset, variant=args.variant, num_seeds=args.seeds, steps=args.steps,
                                  resolution=args.resolution, sampler=args.sampler, device=args.device,
                                  threads=args.threads, precision=args.precision), indent=2))
