"""Training curves from run folders: `python -m training.curves RUN_DIR... -o curves.png [--table]`.

Plots each run's logged loss against the optimiser step (raw, and a moving average) into a
small PNG; `--table` prints a Markdown table of the smoothed loss at a few steps.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from matview.core.io import atomic_path
from training.loop import read_log


def moving_average(values: list[float], window: int) -> list[float]:
    """Trailing mean over up to `window` values (same length as `values`)."""
    out, total = [], 0.0
    for i, value in enumerate(values):
        total += value
        if i >= window:
            total -= values[i - window]
        out.append(total / min(i + 1, window))
    return out


def plot(run_dirs: list[Path], dest: Path, *, window: int = 20) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    figure, axes = plt.subplots(figsize=(6.4, 3.6), dpi=80)
    for run_dir in run_dirs:
        log = read_log(run_dir)
        if not log:
            raise ValueError(f"{run_dir}: no log.jsonl entries to plot")
        steps = [e["step"] for e in log]
        losses = [e["loss"] for e in log]
        line, = axes.plot(steps, moving_average(losses, window), label=Path(run_dir).name)
        axes.plot(steps, losses, color=line.get_color(), alpha=0.2, linewidth=0.8)
    axes.set_xlabel("optimiser step")
    axes.set_ylabel("v-prediction MSE")
    axes.set_yscale("log")
    axes.grid(True, alpha=0.3)
    axes.legend()
    figure.tight_layout()
    dest = Path(dest)
    with atomic_path(dest) as temporary:
        figure.savefig(temporary, format="png")
    plt.close(figure)
    return dest


def table(run_dirs: list[Path], *, window: int = 20, rows: int = 6) -> str:
    lines = ["| run | step | samples | loss (moving avg.) |", "|---|---:|---:|---:|"]
    for run_dir in run_dirs:
        log = read_log(run_dir)
        smooth = moving_average([e["loss"] for e in log], window)
        picks = sorted({round(i * (len(log) - 1) / max(rows - 1, 1)) for i in range(rows)}) if log else []
        for i in picks:
            lines.append(f"| {Path(run_dir).name} | {log[i]['step']} | {log[i]['samples']} | {smooth[i]:.4f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=Path, help="training run folders (with log.jsonl)")
    parser.add_argument("-o", "--output", type=Path, help="PNG to write")
    parser.add_argument("--window", type=int, default=20, help="moving-average window in log lines")
    parser.add_argument("--table", action="store_true", help="print a Markdown table of the smoothed loss")
    args = parser.parse_args(argv)
    if args.output:
        plot(args.runs, args.output, window=args.window)
    if args.table or not args.output:
        print(table(args.runs, window=args.window))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
