"""Production captures for `matview bench --only production` (issue 16): tiled diffusion at large
sizes (seconds per sampler step and peak memory) and the seam metric of ordinary against
`--tileable` captures.

    .venv/bin/python -m benchmarks.production_bench [--quick] [--sizes 512,1024,2048]
    .venv/bin/python -m benchmarks.production_bench --native-seam wood --sizes 1024

Each large capture runs in a subprocess of its own so that its peak resident memory (the
child's maximum RSS) is its own. Steps are few (the cost per step is what scales; a capture is
`steps` times it, plus ranking); the seam figures use real sampling (20 steps). Prints JSON.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

_CHILD = """
import json, sys, time
import torch
from matview.capture import capture
photo, resolution, seeds, steps, model, tile = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4]), sys.argv[5], int(sys.argv[6])
max_memory, photo_guidance = float(sys.argv[7]), float(sys.argv[8])
times = []
start = time.perf_counter()
result = capture(photo, num_seeds=seeds, steps=steps, resolution=resolution, model=model, progress=False,
                 tile=tile or None, callback=lambda event: times.append(time.perf_counter()),
                 max_memory=max_memory * 2**30 if max_memory else None, photo_guidance=photo_guidance)
total = time.perf_counter() - start
# this process's own peak (VmHWM): ru_maxrss would keep the spawning process's high-water mark across exec
peak_kib = next(int(line.split()[1]) for line in open("/proc/self/status") if line.startswith("VmHWM"))
per_step = (times[-1] - times[0]) / max(1, len(times) - 1) if len(times) > 1 else None
print(json.dumps({"seconds": total, "seconds_per_step": per_step, "first_step_seconds": times[0] - start,
                  "tile": result.settings["tile"], "batch_size": result.settings["batch_size"], "peak_rss_mib": peak_kib / 1024}))
"""


def _photo(folder: Path) -> Path:
    from benchmarks.capture_bench import _photo_file

    return _photo_file(folder, 256)


def large_capture(resolution: int, *, num_seeds: int = 10, steps: int = 2, model: str = "small-colocated",
                  tile: int = 0, photo: Path | None = None, max_memory_gib: float = 0.0,
                  photo_guidance: float = 0.0) -> dict:
    """One tiled capture of `num_seeds` replicates at `resolution`² in a subprocess: seconds,
    seconds per sampler step (between step callbacks), replicates per sampler batch, peak RSS
    of that process. max_memory_gib: the capture's budget (0: its default, half the available
    memory); photo_guidance 0: plain sampling, the cost that scales with the size."""
    with tempfile.TemporaryDirectory() as folder:
        photo = photo or _photo(Path(folder))
        done = subprocess.run([sys.executable, "-c", _CHILD, str(photo), str(resolution), str(num_seeds), str(steps),
                               model, str(tile), str(max_memory_gib), str(photo_guidance)], capture_output=True, text=True, cwd=REPO)
    if done.returncode != 0:
        raise RuntimeError(f"capture at {resolution}² failed: {done.stderr.strip()[-2000:]}")
    figures = json.loads(done.stdout.strip().splitlines()[-1])
    return {"name": f"tiled capture {resolution}²", "resolution": resolution, "replicates": num_seeds,
            "steps": steps, "model": model, "max_memory_gib": max_memory_gib or None,
            "photo_guidance": photo_guidance, **figures}


def seam_figures(*, num_seeds: int = 4, steps: int = 20, resolution: int | None = None,
                 model: str = "small-colocated", photo: str | Path | None = None) -> dict:
    """The seam metric per map (mean over replicates) of an ordinary and a tileable capture, and
    their mean render error (LPIPS against the photo as taken: what tiling costs in fidelity)."""
    from matview.capture import capture
    from matview.capture.tileable import seam_ratios

    with tempfile.TemporaryDirectory() as folder:
        photo = photo or _photo(Path(folder))
        out = {"name": "seam ratio, ordinary vs tileable", "replicates": num_seeds, "steps": steps, "model": model,
               "photo": str(photo)}
        for label, tileable in (("ordinary", False), ("tileable", True)):
            start = time.perf_counter()
            result = capture(photo, num_seeds=num_seeds, steps=steps, resolution=resolution, model=model,
                             tileable=tileable, progress=False)
            ratios = [seam_ratios(replicate) for replicate in result.replicates]
            out[label] = {name: sum(r[name] for r in ratios) / len(ratios) for name in ratios[0]}
            out[f"{label}_render_error"] = float(result.render_errors.nanmean())   # vs the photo as taken
            out[f"{label}_seconds"] = time.perf_counter() - start
    return out


def native_seam(*, resolution: int = 1024, family: str = "stone", num_seeds: int = 1, seed: int = 7,
                model: str | None = None, keep: str | Path | None = None) -> dict:
    """The default tileable capture's seam ratio per map and replicate on a photo taken at the
    capture's own size (no enlargement): a procedural `family` material rendered at 5/4 of
    `resolution`² and cropped to its central `resolution`², so that neither the material nor the
    photo tiles, photographed under the paper's flash; with the seam ratio of the photo itself
    taken as a diffuse map and of the reference maps, against which the capture's are judged.
    keep: a folder to write the photo and the capture into (`matview.capture` output)."""
    import torch

    from matview.capture import capture
    from matview.capture.tileable import seam_ratios
    from matview.core.geometry import DEFAULT_CAMERA_DISTANCE, to_display
    from matview.core.io import write_image
    from matview.render import render_colocated
    from training.procedural import ProceduralMaterials

    margin = resolution // 8
    maps = ProceduralMaterials(seed=seed, size=resolution * 5 // 4, families=(family,)).sample(0)
    maps = maps[:, margin : margin + resolution, margin : margin + resolution]
    linear = render_colocated(maps, DEFAULT_CAMERA_DISTANCE).clamp(0, 1)
    out = {"name": f"native {resolution}² tileable seam", "family": family, "material_seed": seed,
           "photo_as_diffuse": seam_ratios(torch.cat([linear, maps[3:]], 0)[None])["diffuse"],
           "reference_maps": seam_ratios(maps[None])}
    display = to_display(linear).clamp(0, 1).permute(1, 2, 0)
    with tempfile.TemporaryDirectory() as folder:
        photo = Path(folder) / f"photo-{family}.png"
        write_image(photo, display)
        start = time.perf_counter()
        result = capture(photo, tileable=True, resolution=resolution, num_seeds=num_seeds, progress=False,
                         **({} if model is None else {"model": model}))
        out["seconds"] = time.perf_counter() - start
        if keep is not None:
            from matview.capture.output import write_capture

            write_capture(result, keep)
            write_image(Path(keep) / photo.name, display)
    out["seam_ratios"] = [seam_ratios(replicate) for replicate in result.replicates]
    return out


def run_all(quick: bool = False, sizes: tuple[int, ...] = (512, 1024, 2048)) -> list[dict]:
    if quick:
        import torch

        from matview.diffusion import models

        with tempfile.TemporaryDirectory() as folder:
            torch.manual_seed(0)
            tiny = str(models.save(models.build("tiny", "colocated"), Path(folder) / "tiny-colocated"))
            return [large_capture(64, num_seeds=2, steps=2, model=tiny, tile=32),
                    seam_figures(num_seeds=1, steps=2, resolution=32, model=tiny)]
    # one sampler step (a capture costs `steps` times it, plus the ranking) under a stated budget
    figures = [large_capture(size, num_seeds=10, steps=1, max_memory_gib=4.5) for size in sizes]
    photo = REPO.parent / "shared" / "data" / "photos" / "henzler-2001.jpg"
    figures.append(seam_figures(photo=photo if photo.is_file() else None))
    return figures


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--sizes", default="512,1024,2048")
    parser.add_argument("--native-seam", metavar="FAMILY", help="only the tileable seam on a native photo of a "
                        "procedural FAMILY material (stone, wood, ...) at the largest of --sizes")
    parser.add_argument("--num-seeds", type=int, default=1, help="replicates of --native-seam")
    parser.add_argument("--keep", metavar="DIR", help="write --native-seam's photo and capture into DIR")
    args = parser.parse_args(argv)
    sizes = tuple(int(s) for s in args.sizes.split(","))
    if args.native_seam:
        print(json.dumps(native_seam(resolution=max(sizes), family=args.native_seam,
                                     num_seeds=args.num_seeds, keep=args.keep), indent=2))
        return 0
    print(json.dumps(run_all(args.quick, sizes), indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
