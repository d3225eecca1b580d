"""Held-out v-loss per noise level: how well models denoise the same batches at t = 50 … 950.

The training loss averages over t, and a model can look fine there while failing at low noise,
where the fine detail a sample ends with is decided (session 5's 4×4-stem network: 0.81 at
t = 100 against v1's 0.065, and its samples were noise). This compares models on fixed
batches and fixed noise, so the numbers of two runs or two architectures are comparable:

    python -m training.loss_by_noise colocated-v2 small-colocated /work/runs/colocated-v2-p2

Models: embedded model names, model folders or training run folders (their EMA weights).
The batches come from the named training config's data with a seed of its own (12345), so
they are not the ones the run trained on in its first steps.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

from training.validation import load_model  # noqa: F401  (the CLI's model loader)

TIMESTEPS = (50, 100, 250, 500, 750, 950)
HELD_OUT_SEED = 12345


def fixed_batches(config_name: str, *, batches: int = 4, batch_size: int = 8, size: int | None = None,
                  seed: int = HELD_OUT_SEED) -> list[dict]:
    """`batches` batches {"x0": (B, 10, S, S), "cond": (B, k, S, S) | None} of a config's data."""
    from training.configs import resolve_config
    from training.loop import _make_batches

    config = resolve_config(config_name)
    data = dict(config.data)
    data.update(num_workers=0, batch_size=batch_size, seed=seed)
    if size is not None:
        data.pop("size", None)
        data["resolution"] = size
    stream = iter(_make_batches(data, variant=config.parsed_variant))
    return [next(stream) for _ in range(batches)]


@torch.no_grad()
def loss_by_noise(model, batches: list[dict], timesteps=TIMESTEPS) -> dict[int, float]:
    """{t: mean v-loss over `batches` with every sample at timestep t}; the noise is a
    function of (batch index, t), the same for every model."""
    from matview.diffusion.denoiser import v_loss

    model.eval()
    losses = {}
    for t in timesteps:
        total = 0.0
        for index, batch in enumerate(batches):
            x0 = batch["x0"]
            generator = torch.Generator().manual_seed(1_000 * index + int(t))
            noise = torch.randn(x0.shape, generator=generator)
            steps = torch.full((x0.shape[0],), int(t), dtype=torch.int64)
            total += float(v_loss(model, x0, batch["cond"], steps, noise))
        losses[int(t)] = total / len(batches)
    return losses


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m training.loss_by_noise", description=__doc__.split("\n\n")[0])
    parser.add_argument("config", help="training config whose data to draw the batches from (e.g. colocated-v2)")
    parser.add_argument("models", nargs="+", help="embedded model names, model folders or run folders")
    parser.add_argument("--batches", type=int, default=4)
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--size", type=int, default=None, help="crop size (default: the config's)")
    parser.add_argument("--json", type=Path, default=None, help="also write the table here")
    args = parser.parse_args(argv)
    try:
        batches = fixed_batches(args.config, batches=args.batches, batch_size=args.batch_size, size=args.size)
        rows = {}
        for source in args.models:
            model = load_model(source)
            rows[model.description] = loss_by_noise(model, batches)
    except (ValueError, FileNotFoundError, KeyError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    print("model".ljust(60) + "".join(f"t={t:<7d}" for t in TIMESTEPS))
    for name, losses in rows.items():
        print(name[:59].ljust(60) + "".join(f"{losses[t]:<9.4f}" for t in TIMESTEPS))
    if args.json is not None:
        args.json.write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
