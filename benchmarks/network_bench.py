"""U-Net speed on this machine's CPU: the paper forward, small-model forwards and training rates.

    python benchmarks/network_bench.py paper [--size 256] [--repeats 2] [--compat]
    python benchmarks/network_bench.py forward [--presets small-colocated,small,tiny] [--size 256] [--batch 10]
    python benchmarks/network_bench.py train [--presets small,tiny] [--size 128] [--batch 8]
    python benchmarks/network_bench.py flops
    python benchmarks/network_bench.py candidates [--presets v1,p2-32,p4-64-128,p4-64-96-m2,p4-48-96-m2,p2-48-64-m2]

Each prints a JSON dict. The paper forward is timed with the fp32 matmul rate measured right
before and after every forward, so the achieved fraction of the machine's matmul rate stays
meaningful on a shared CPU. That rate is the better of two kernel libraries doing the same
multiply-adds: torch.mm (BLAS sgemm) and a 1×1 convolution (oneDNN, which runs the network's
convolutions and, on AMD CPUs, can beat MKL's sgemm). FLOPs are counted with torch's FlopCounterMode:
"nominal" for the reference formulation (nearest ×2 then 3×3 conv), "executed" for what our
network runs (the upsample conv as four 2×2 convs, 4/9 of the multiply-adds).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from contextlib import contextmanager

import torch
from torch.utils.flop_counter import FlopCounterMode

from matview.diffusion.network import PRESETS, UNet, UNetConfig, Upsample, count_parameters, keep_large_allocations


@contextmanager
def threads(count: int | None):
    """Run with `count` intra-op threads (None: leave as is)."""
    before = torch.get_num_threads()
    if count:
        torch.set_num_threads(count)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def sgemm_rate(n: int = 2048, repeats: int = 3) -> dict:
    """fp32 n×n×n torch.mm (BLAS sgemm) rate, best of `repeats` runs: {"gflops": per wall
    second, "gflops_per_cpu_s": per second of this process's CPU time}."""
    a, b = torch.randn(n, n), torch.randn(n, n)
    return _best_rate(lambda: a @ b, 2 * n**3, repeats)


def conv1x1_rate(n: int = 2048, repeats: int = 3) -> dict:
    """The same n×n×n multiply-adds as a channels-last 1×1 convolution (n pixels, n → n
    channels; oneDNN on CPU): {"gflops", "gflops_per_cpu_s"}."""
    x = torch.randn(1, n, 32, n // 32).contiguous(memory_format=torch.channels_last)
    weight = torch.randn(n, n, 1, 1).contiguous(memory_format=torch.channels_last)
    with torch.no_grad():
        return _best_rate(lambda: torch.nn.functional.conv2d(x, weight), 2 * n**3, repeats)


def matmul_rate(n: int = 2048, repeats: int = 3) -> dict:
    """This machine's fp32 matmul rate: the better of sgemm and the 1×1 convolution.
    {"gflops", "gflops_per_cpu_s", "sgemm_gflops", "conv1x1_gflops"}."""
    sgemm, conv = sgemm_rate(n, repeats), conv1x1_rate(n, repeats)
    best = max(sgemm, conv, key=lambda rate: rate["gflops"])
    return {**best, "sgemm_gflops": sgemm["gflops"], "conv1x1_gflops": conv["gflops"]}


def _best_rate(fn, flop: int, repeats: int) -> dict:
    fn()
    runs = [_timed(fn) for _ in range(repeats)]
    return {"gflops": flop / 1e9 / min(w for w, _ in runs), "gflops_per_cpu_s": flop / 1e9 / min(c for _, c in runs)}


def _timed(fn) -> tuple[float, float]:
    """(wall seconds, CPU seconds of this process) of fn()."""
    wall, cpu = time.perf_counter(), time.process_time()
    fn()
    return time.perf_counter() - wall, time.process_time() - cpu


def _seconds(fn) -> float:
    return _timed(fn)[0]


def forward_flops(config: UNetConfig, size: int, batch: int = 1, *, reference: bool = True) -> int:
    """FLOPs of one forward (counted on the meta device; elementwise ops not counted)."""
    with torch.device("meta"):
        net = UNet(config)
        for module in net.modules():
            if isinstance(module, Upsample):
                module.reference = reference
        x = torch.empty(batch, config.in_channels, size, size)
        with FlopCounterMode(display=False) as counter, torch.no_grad():
            net(x, torch.full((batch,), 500.0))
    return counter.get_total_flops()


def paper_forward(size: int = 256, repeats: int = 2, *, num_threads: int | None = 2,
                  compat: bool = False, seed: int = 0) -> dict:
    """Time the paper preset (16 inputs), batch 1, fp32, no_grad, channels-last.

    Returns the forward seconds, the matmul rate (`matmul_rate`) measured around each forward,
    the FLOP counts and the achieved fractions (nominal and executed FLOP/s over that rate).
    """
    keep_large_allocations()
    load_before = os.getloadavg()[0]
    config = PRESETS["paper"].replace(in_channels=16, compat_swapped_heads=compat)
    nominal = forward_flops(config, size, reference=True)
    executed = forward_flops(config, size, reference=False)
    torch.manual_seed(seed)
    with threads(num_threads), torch.no_grad():
        net = UNet(config).eval().to(memory_format=torch.channels_last)
        x = torch.randn(1, 16, size, size).contiguous(memory_format=torch.channels_last)
        t = torch.tensor([500.0])
        first = _seconds(lambda: net(x, t))
        rates, runs = [matmul_rate()], []
        for _ in range(repeats):
            runs.append(_timed(lambda: net(x, t)))
            rates.append(matmul_rate())
    seconds = [wall for wall, _ in runs]
    # matmul rate around each forward (mean of the runs before and after it)
    around = [(a["gflops"] + b["gflops"]) / 2 for a, b in zip(rates, rates[1:])]
    around_cpu = [(a["gflops_per_cpu_s"] + b["gflops_per_cpu_s"]) / 2 for a, b in zip(rates, rates[1:])]
    return {
        "preset": "paper", "size": size, "batch": 1, "dtype": "float32", "channels_last": True,
        "compat_swapped_heads": compat, "threads": num_threads or torch.get_num_threads(),
        "load_average_before": load_before, "load_average_after": os.getloadavg()[0],
        "parameters": count_parameters(net),
        "nominal_gflop": nominal / 1e9, "executed_gflop": executed / 1e9,
        "first_forward_s": first,
        "forward_s": seconds, "forward_cpu_s": [cpu for _, cpu in runs], "best_forward_s": min(seconds),
        "matmul_gflops": [r["gflops"] for r in rates],
        "matmul_gflops_per_cpu_s": [r["gflops_per_cpu_s"] for r in rates],
        "sgemm_gflops": [r["sgemm_gflops"] for r in rates],
        "conv1x1_gflops": [r["conv1x1_gflops"] for r in rates],
        "nominal_gflops": [nominal / s / 1e9 for s in seconds],
        "nominal_fraction_of_matmul": [nominal / s / 1e9 / r for s, r in zip(seconds, around)],
        "executed_fraction_of_matmul": [executed / s / 1e9 / r for s, r in zip(seconds, around)],
        # the same ratio per CPU second: insensitive to how much of the machine others take
        "nominal_fraction_of_matmul_cpu": [nominal / c / 1e9 / r for (_, c), r in zip(runs, around_cpu)],
    }


_COLOCATED_SMALL = PRESETS["small"].replace(in_channels=16, widths=(32, 64, 96, 128), attention_levels=())
#: the model v2 architecture candidates (benchmarks/README.md "Model v2 architecture"), colocated:
#: v1 is today's embedded small network; the others add a space-to-depth stem of 2 or 4.
CANDIDATES = {
    "v1": _COLOCATED_SMALL,
    "p2-32": _COLOCATED_SMALL.replace(patch_size=2),
    "p4-64-128": _COLOCATED_SMALL.replace(patch_size=4, widths=(64, 128, 192, 256)),
    "p4-64-96-m2": _COLOCATED_SMALL.replace(patch_size=4, widths=(64, 96, 128, 192), convnext_mult=2),
    "p4-48-96-m2": _COLOCATED_SMALL.replace(patch_size=4, widths=(48, 96, 128, 192), convnext_mult=2),  # session 5's run
    "p2-48-64-m2": _COLOCATED_SMALL.replace(patch_size=2, widths=(48, 64, 96, 128), convnext_mult=2),  # V2_UNET now
}


def model_config(name: str) -> UNetConfig:
    """A network preset's or v2 candidate's config, or an installed matview model's (e.g.
    "small-colocated")."""
    if name in PRESETS:
        return PRESETS[name]
    if name in CANDIDATES:
        return CANDIDATES[name]
    from matview.diffusion import models

    return models.load(name).unet.config


def forward_rate(name: str, size: int = 256, batch: int = 10, repeats: int = 2,
                 num_threads: int | None = 2, seed: int = 0) -> dict:
    """Inference forward of a preset or installed model (`model_config`) at `size`², `batch`
    replicates, fp32, no_grad, channels-last: seconds (best of `repeats` after a warm-up),
    GFLOP and GFLOP/s, and what one 20-step sampling of the batch costs at that rate."""
    keep_large_allocations()
    config = model_config(name)
    flop = forward_flops(config, size, batch, reference=False)
    torch.manual_seed(seed)
    with threads(num_threads), torch.no_grad():
        net = UNet(config).eval().to(memory_format=torch.channels_last)
        x = torch.randn(batch, config.in_channels, size, size).contiguous(memory_format=torch.channels_last)
        t = torch.full((batch,), 500.0)
        net(x, t)
        runs = [_timed(lambda: net(x, t)) for _ in range(repeats)]
        rate = matmul_rate()
    best = min(wall for wall, _ in runs)
    return {
        "model": name, "widths": list(config.widths), "attention_levels": list(config.attention_levels),
        "mid_attention": config.mid_attention, "parameters": count_parameters(net), "size": size, "batch": batch,
        "threads": num_threads or torch.get_num_threads(), "load_average": os.getloadavg()[0],
        "forward_s": [wall for wall, _ in runs], "forward_cpu_s": [cpu for _, cpu in runs],
        "gflop": flop / 1e9, "gflops": flop / 1e9 / best, "matmul_gflops": rate["gflops"],
        "fraction_of_matmul": flop / 1e9 / best / rate["gflops"],
        "twenty_steps_s": 20 * best,
    }


def training_rate(config: UNetConfig, size: int = 128, batch: int = 8, steps: int = 3,
                  num_threads: int | None = 2, seed: int = 0) -> dict:
    """Training samples/s of `config`: forward + MSE loss + backward + AdamW step, fp32,
    channels-last, after one warm-up step."""
    keep_large_allocations()
    torch.manual_seed(seed)
    with threads(num_threads):
        net = UNet(config).train().to(memory_format=torch.channels_last)
        optimiser = torch.optim.AdamW(net.parameters(), lr=1e-4)
        x = torch.randn(batch, config.in_channels, size, size).contiguous(memory_format=torch.channels_last)
        target = torch.randn(batch, config.out_channels, size, size)
        t = torch.randint(0, 1000, (batch,)).float()

        def step():
            optimiser.zero_grad(set_to_none=True)
            loss = torch.nn.functional.mse_loss(net(x, t), target)
            loss.backward()
            optimiser.step()

        step()
        rate = matmul_rate()
        runs = [_timed(step) for _ in range(steps)]
    return {
        "widths": list(config.widths), "attention_levels": list(config.attention_levels),
        "block": config.block, "parameters": count_parameters(net), "size": size, "batch": batch,
        "threads": num_threads or torch.get_num_threads(), "load_average": os.getloadavg()[0],
        "step_s": [wall for wall, _ in runs], "step_cpu_s": [cpu for _, cpu in runs],
        "samples_per_s": batch / min(wall for wall, _ in runs),
        # what the step would take with the cores to itself: CPU seconds / threads
        "samples_per_s_if_unshared": batch * (num_threads or torch.get_num_threads()) / min(c for _, c in runs),
        "matmul_gflops": rate["gflops"], "matmul_gflops_per_cpu_s": rate["gflops_per_cpu_s"],
        "gflop_per_sample_forward": forward_flops(config, size) / 1e9,
    }


def run_all(quick: bool = False) -> list[dict]:
    """`matview bench`'s network figures: the paper forward at 256² and the embedded
    small-colocated network's forward for 10 replicates at 256² and 128² (quick: 32², a tiny
    network; seconds, for tests)."""
    if quick:
        return [paper_forward(size=32, repeats=1), forward_rate("tiny", size=32, batch=2, repeats=1)]
    return [paper_forward(size=256, repeats=2), forward_rate("small-colocated", size=256, batch=10),
            forward_rate("small-colocated", size=128, batch=10)]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("what", choices=("paper", "forward", "train", "flops", "candidates"))
    parser.add_argument("--size", type=int, default=None)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--compat", action="store_true", help="time the released swapped-head attention")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--presets", default=None,
                        help="comma-separated presets or installed models (forward: small-colocated,small,tiny; "
                        "train: small,tiny)")
    parser.add_argument("--batch", type=int, default=None, help="forward: 10; train: 8")
    parser.add_argument("--steps", type=int, default=3)
    args = parser.parse_args(argv)
    if args.what == "paper":
        result = paper_forward(args.size or 256, args.repeats, num_threads=args.threads, compat=args.compat)
    elif args.what == "forward":
        names = (args.presets or "small-colocated,small,tiny").split(",")
        result = {name: forward_rate(name, args.size or 256, args.batch or 10, args.repeats, args.threads)
                  for name in names}
    elif args.what == "train":
        result = {name: training_rate(model_config(name), args.size or 128, args.batch or 8, args.steps, args.threads)
                  for name in (args.presets or "small,tiny").split(",")}
    elif args.what == "candidates":
        result = {name: {"forward_256": forward_rate(name, 256, 10, args.repeats, args.threads),
                         "train_128_one_thread": training_rate(model_config(name), 128, 8, args.steps, 1)}
                  for name in (args.presets or ",".join(CANDIDATES)).split(",")}
    else:
        size = args.size or 256
        result = {
            f"{name}_{'released' if compat else 'spatial'}": {
                "nominal_gflop": forward_flops(config, size) / 1e9,
                "executed_gflop": forward_flops(config, size, reference=False) / 1e9,
            }
            for name, compat in (("paper", False), ("paper", True))
            for config in [PRESETS[name].replace(in_channels=16, compat_swapped_heads=compat)]
        }
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
