"""What a capture with the authors' released network costs on this machine (README, "Paper quality").

A paper-size network (the released flash model's config: 256,069,770 parameters, swapped-head
attention) of random weights, captured through `matview.capture.capture` as the paper samples
(`photo_guidance=0`) at 256², one replicate, after an untimed warm-up. Each precision is timed at
1 and 3 steps; the difference per step is a replicate-step, the rest (conditions, ranking) the
fixed part. The 10 replicates × 20 steps figure printed last is an extrapolation (200
replicate-steps + the fixed part), not a measurement.

    OMP_NUM_THREADS=1 python benchmarks/paper_capture_timing.py [--threads 1]
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import torch

from matview.capture import capture
from matview.core import variants
from matview.diffusion.models import MatviewModel, compat_schedule
from matview.diffusion.network import UNet, count_parameters
from matview.diffusion.weights_import import unet_config_from_diffusers

ROOT = Path(__file__).resolve().parents[1]
PAPER_CONFIG = ROOT.parent / "shared" / "fixtures" / "unet_paper_config.json"
PHOTO = ROOT / "matview" / "samples" / "flash.png"


def paper_model() -> MatviewModel:
    """The released flash network's architecture with random weights (seed 0)."""
    config = unet_config_from_diffusers(json.loads(PAPER_CONFIG.read_text()))
    torch.manual_seed(0)
    return MatviewModel(UNet(config), variants.COLOCATED, schedule=compat_schedule()).eval()


def timed_capture(model: MatviewModel, steps: int, precision: str) -> tuple[float, float]:
    """(wall, CPU) seconds of one 1-replicate capture at 256²."""
    wall, cpu = time.perf_counter(), time.process_time()
    capture([PHOTO], variant=variants.COLOCATED, seeds=[0], steps=steps, model=model, resolution=256,
            photo_guidance=0, precision=precision, progress=False, device="cpu")
    return time.perf_counter() - wall, time.process_time() - cpu


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    parser.add_argument("--precisions", default="fp32,bf16")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    model = paper_model()
    print(f"paper network, {count_parameters(model.unet):,} parameters, {args.threads} thread(s)", flush=True)
    timed_capture(model, 1, "fp32")  # warm-up
    for precision in args.precisions.split(","):
        one, _ = timed_capture(model, 1, precision)
        three, cpu = timed_capture(model, 3, precision)
        step = (three - one) / 2
        fixed = one - step
        total = 200 * step + fixed
        print(f"{precision}: 1 step {one:.1f} s, 3 steps {three:.1f} s ({cpu:.1f} s CPU), load {os.getloadavg()[0]:.2f}; "
              f"per replicate-step {step:.2f} s, fixed {fixed:.1f} s; "
              f"10 replicates x 20 steps extrapolated {total:.0f} s ({total / 60:.1f} min)", flush=True)


if __name__ == "__main__":
    main()
