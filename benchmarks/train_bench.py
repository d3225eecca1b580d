"""Training throughput (samples/s) of a config with 1 and 2 DDP processes on this machine.

    .venv/bin/python benchmarks/train_bench.py [--config backbone-small] [--steps 6] [--threads 2]

Each case runs `torchrun --nproc-per-node N -m training.train CONFIG` in a fresh run folder
with the same total CPU threads (split over the processes) and the same global batch, and
reads samples/s from the run's log, skipping the first `--warmup` steps. Prints JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

from training.configs import CONFIGS

REPO = Path(__file__).resolve().parents[1]


def measure(config: str, processes: int, *, steps: int, warmup: int, threads: int, batch_size: int | None,
            device: str) -> dict:
    per_process_threads = max(1, threads // processes)
    with tempfile.TemporaryDirectory() as run_dir:
        command = [
            sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc-per-node={processes}",
            "-m", "training.train", config, "--run-dir", run_dir, "--max-steps", str(steps),
            "--log-every", "1", "--checkpoint-every", str(steps), "--num-threads", str(per_process_threads),
            "--device", device, "--no-progress",
        ]
        if batch_size is not None:
            command += ["--batch-size", str(batch_size)]
        env = {**os.environ, "OMP_NUM_THREADS": str(per_process_threads)}
        subprocess.run(command, cwd=REPO, env=env, check=True, stdout=subprocess.DEVNULL)
        log = [json.loads(line) for line in (Path(run_dir) / "log.jsonl").read_text().splitlines()]
    timed = log[warmup:]
    if not timed:
        raise ValueError(f"--steps {steps} leaves no timed steps after --warmup {warmup}")
    step_batch = log[0]["samples"]  # log_every=1: one step's samples per line
    total_time = sum(step_batch / entry["samples_per_s"] for entry in timed)
    return {
        "processes": processes,
        "threads_per_process": per_process_threads,
        "batch_size": step_batch,
        "timed_steps": len(timed),
        "samples_per_s": len(timed) * step_batch / total_time,
    }


def run_all(quick: bool = False) -> list[dict]:
    """`matview bench`'s training figures: backbone-small with 1 and 2 processes (quick: the same
    config on a tiny network at 32², 3 steps; for tests)."""
    if not quick:
        return [measure("backbone-small", n, steps=6, warmup=2, threads=2, batch_size=None, device="cpu") for n in (1, 2)]
    values = CONFIGS["backbone-small"].to_dict()
    values.update(name="bench-quick", model_preset="tiny", batch_size=2, num_threads=1,
                  data={**values["data"], "resolution": 32, "num_workers": 0})
    with tempfile.TemporaryDirectory() as folder:
        config = Path(folder) / "bench-quick.json"
        config.write_text(json.dumps(values))
        return [measure(str(config), n, steps=3, warmup=1, threads=2, batch_size=2, device="cpu") for n in (1, 2)]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default="backbone-small", help="training config (default backbone-small: small preset, 128²)")
    parser.add_argument("--steps", type=int, default=6, help="optimiser steps per case")
    parser.add_argument("--warmup", type=int, default=2, help="first steps left out of the timing")
    parser.add_argument("--threads", type=int, default=2, help="CPU threads in total, split over the processes")
    parser.add_argument("--batch-size", type=int, default=None, help="global batch (default: the config's)")
    parser.add_argument("--device", default="cpu", help="cpu or cuda")
    parser.add_argument("--processes", default="1,2", help="comma-separated process counts")
    args = parser.parse_args(argv)
    load_before = os.getloadavg()[0]
    results = [
        measure(args.config, int(n), steps=args.steps, warmup=args.warmup, threads=args.threads,
                batch_size=args.batch_size, device=args.device)
        for n in args.processes.split(",")
    ]
    report = {"config": args.config, "device": args.device, "results": results,
              "load_average_1min": [load_before, os.getloadavg()[0]]}  # a shared CPU skews wall time
    print(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
