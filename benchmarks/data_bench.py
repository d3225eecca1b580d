"""Training-data throughput (samples/s) of `training.pipeline.TrainingBatches` on this machine.

    .venv/bin/python benchmarks/data_bench.py [--size 128] [--batch-size 8] [--batches 6]
        [--workers 0,2] [--variants NAME,...] (default: every variant)
        [--materials DIR] [--envmaps DIR] [--threads 1]

For each variant and worker count it times `--batches` batches after one warm-up batch and
reports samples/s, plus the procedural generator alone (one thread). With --materials the
sources are procedural + that folder (equal weights); natural variants use --envmaps when given
(procedural skies otherwise). --threads sets torch's threads in this process (workers always use
one); on a shared, busy machine one thread is much faster than two for these small ops. Prints JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import torch

from matview.core import variants

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared" / "data"


def procedural_rate(size: int, count: int = 24) -> dict:
    """Procedural SVBRDFs per second on one thread, generator only."""
    from training.procedural import ProceduralMaterials

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        materials = ProceduralMaterials(seed=0, size=size)
        materials.sample(0)
        start = time.perf_counter()
        for index in range(1, count + 1):
            materials.sample(index)
        elapsed = time.perf_counter() - start
    finally:
        torch.set_num_threads(threads)
    return {"size": size, "samples_per_s": count / elapsed}


def pipeline_rate(*, variant: str, size: int, batch_size: int, batches: int, workers: int,
                  materials: str | None, envmaps: str | None) -> dict:
    """samples/s of TrainingBatches after one warm-up batch."""
    from training.pipeline import TrainingBatches

    sources = ["procedural"] + ([materials] if materials else [])
    pipeline = TrainingBatches(sources, size=size, batch_size=batch_size, variant=variant, num_workers=workers,
                               envmap_dir=envmaps if variants.get(variant).needs_envmap else None)
    try:
        next(pipeline)
        start = time.perf_counter()
        for _ in range(batches):
            next(pipeline)
        elapsed = time.perf_counter() - start
    finally:
        pipeline.close()
    return {"variant": variant, "workers": workers, "sources": len(sources),
            "samples_per_s": batches * batch_size / elapsed}


def measure(size: int = 128, batch_size: int = 8, batches: int = 6, workers=(0, 2),
            variant_names=variants.NAMES,
            materials: str | None = None, envmaps: str | None = None) -> dict:
    """All the figures as one JSON-safe dict."""
    results = [
        pipeline_rate(variant=variant, size=size, batch_size=batch_size, batches=batches, workers=n,
                      materials=materials, envmaps=envmaps)
        for variant in variant_names for n in workers
    ]
    return {"size": size, "batch_size": batch_size, "cpu_count": os.cpu_count(), "threads": torch.get_num_threads(),
            "load_average": os.getloadavg()[0],
            "procedural_one_thread": procedural_rate(size), "pipeline": results}


def run_all(quick: bool = False) -> list[dict]:
    """`matview bench`'s data figures at the defaults (quick: one colocated batch of 2 at 32²,
    no workers; for tests)."""
    if quick:
        return [measure(size=32, batch_size=2, batches=1, workers=(0,), variant_names=(variants.COLOCATED.name,))]
    return [measure()]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=int, default=128, help="output resolution (default 128)")
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--batches", type=int, default=6, help="timed batches per case (after one warm-up)")
    parser.add_argument("--workers", default="0,2", help="comma-separated DataLoader worker counts")
    parser.add_argument("--variants", default=",".join(variants.NAMES))
    parser.add_argument("--materials", default=None, help="material folder to add as a source "
                        f"(e.g. {SHARED / 'materials'})")
    parser.add_argument("--envmaps", default=None, help=f"environment map folder (e.g. {SHARED / 'envmaps'})")
    parser.add_argument("--threads", type=int, default=1, help="torch threads of this process (default 1)")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    figures = measure(args.size, args.batch_size, args.batches, [int(n) for n in args.workers.split(",")],
                      args.variants.split(","), args.materials, args.envmaps)
    print(json.dumps(figures, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
