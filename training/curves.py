"""Training curves from run folders: `python -m training.curves RUN_DIR... -o curves.png [--table]`.

Plots each run's logged loss against the optimiser step (raw, and a moving average) into a
small PNG; `--table` prints a Markdown table of the smoothed loss at a few steps.
`--validation PNG` plots the runs' validation.jsonl (`training.validation`, written with
`--validate-every`) against the samples seen: per set the mean v-loss and the one-step (t = 999)
roughness and normal RMSE beside the constants'. The band around each point is ± the standard
error of its paired difference from the run's first point (materials as the unit): the noise
of "this changed since the start"; `--validation-table` prints those numbers.
"""

from __future__ import annotations

import argparse
import json
import math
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


VALIDATION_PANELS = (("v_loss_mean", "mean v-loss"), ("roughness", "roughness RMSE, x0 at t = 999"),
                     ("normals", "normal RMSE, x0 at t = 999"))


def read_validation(run_dir: Path) -> list[dict]:
    """The run's validation.jsonl entries (oldest first): {"step", "samples", "results"
    (per-material values, integer t keys), "summary" (`training.validation.summarise`)}."""
    from training.validation import summarise

    path = Path(run_dir) / "validation.jsonl"
    if not path.exists():
        return []
    out = []
    for line in path.read_text().splitlines():
        if not line.strip():
            continue
        entry = json.loads(line)
        results = {name: {**value, "t": {int(t): row for t, row in value["t"].items()}} if "t" in value else value
                   for name, value in entry["results"].items()}
        out.append({"step": entry["step"], "samples": entry["samples"], "results": results, "summary": summarise(results)})
    return out


def _per_material(result: dict, key: str) -> list[float]:
    if key == "v_loss_mean":
        rows = list(result["t"].values())
        return [sum(row["v_loss"][i] for row in rows) / len(rows) for i in range(result["count"])]
    return result["t"][999][key]


def curve_point(entry: dict, first: dict, set_name: str, key: str) -> tuple[float, float]:
    """(the set's mean `key` at this entry, the standard error of its paired difference from `first`)."""
    values, start = _per_material(entry["results"][set_name], key), _per_material(first["results"][set_name], key)
    differences = [v - s for v, s in zip(values, start)]
    mean = sum(differences) / len(differences)
    spread = sum((d - mean) ** 2 for d in differences) / max(len(differences) - 1, 1)
    return sum(values) / len(values), math.sqrt(spread / len(differences))


def plot_validation(run_dirs: list[Path], dest: Path, *, sets: tuple[str, ...] = ("eval-photo", "procedural")) -> Path:
    """A PNG: a row per set, a column per `VALIDATION_PANELS` entry; the constants dashed."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    curves = {Path(run): read_validation(Path(run)) for run in run_dirs}
    if not any(curves.values()):
        raise ValueError(f"{', '.join(map(str, run_dirs))}: no validation.jsonl entries to plot (train with --validate-every)")
    figure, axes = plt.subplots(len(sets), len(VALIDATION_PANELS), figsize=(10, 2.6 * len(sets)), dpi=80, squeeze=False)
    for row, set_name in enumerate(sets):
        for column, (key, title) in enumerate(VALIDATION_PANELS):
            axis = axes[row][column]
            for run, entries in curves.items():
                entries = [e for e in entries if set_name in e["summary"]]
                if not entries:
                    continue
                samples = [e["samples"] for e in entries]
                values, errors = zip(*(curve_point(e, entries[0], set_name, key) for e in entries))
                line, = axis.plot(samples, values, marker=".", label=run.name)
                axis.fill_between(samples, [v - e for v, e in zip(values, errors)], [v + e for v, e in zip(values, errors)],
                                  color=line.get_color(), alpha=0.2)
                if key != "v_loss_mean":
                    axis.axhline(entries[-1]["summary"][set_name]["constants"][key], color="grey", linestyle="--",
                                 linewidth=1, label="constant" if run == next(iter(curves)) else None)
            axis.set_title(f"{set_name}: {title}", fontsize=9)
            axis.grid(True, alpha=0.3)
            if row == len(sets) - 1:
                axis.set_xlabel("samples seen")
    axes[0][0].legend(fontsize=7)
    figure.tight_layout()
    dest = Path(dest)
    with atomic_path(dest) as temporary:
        figure.savefig(temporary, format="png")
    plt.close(figure)
    return dest


def validation_table(run_dirs: list[Path], *, set_name: str = "eval-photo") -> str:
    """Markdown: per run and validation, the set's mean v-loss and t = 999 map RMSEs, each ± the
    standard error of its paired difference from the run's first validation."""
    lines = [f"| run | step | samples | {set_name} mean v-loss | diffuse@999 | roughness@999 | normals@999 | "
             "plain samples, dome LPIPS (16 lights) |", "|---|---:|---:|---:|---:|---:|---:|---:|"]
    constants = None
    for run in run_dirs:
        entries = [e for e in read_validation(Path(run)) if set_name in e["results"]]
        for entry in entries:
            cells = [curve_point(entry, entries[0], set_name, key) for key in ("v_loss_mean", "diffuse", "roughness", "normals")]
            sampled = entry["summary"].get("eval-samples")
            lines.append(f"| {Path(run).name} | {entry['step']} | {entry['samples']} | "
                         + " | ".join(f"{value:.4f} ± {error:.4f}" for value, error in cells)
                         + (f" | {sampled['dome_lpips']:.4f} ± {sampled['dome_lpips_se']:.4f} |" if sampled else " | |"))
            constants = entry["summary"][set_name]["constants"]
    if constants:
        lines.append(f"| constants | | | | {constants['diffuse']:.4f} | {constants['roughness']:.4f} | {constants['normals']:.4f} | |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=Path, help="training run folders (with log.jsonl)")
    parser.add_argument("-o", "--output", type=Path, help="PNG to write")
    parser.add_argument("--window", type=int, default=20, help="moving-average window in log lines")
    parser.add_argument("--table", action="store_true", help="print a Markdown table of the smoothed loss")
    parser.add_argument("--validation", type=Path, default=None, metavar="PNG",
                        help="also plot the runs' validation curves (validation.jsonl) into this PNG")
    parser.add_argument("--validation-table", action="store_true",
                        help="print a Markdown table of the validation curve (eval-photo set)")
    args = parser.parse_args(argv)
    if args.output:
        plot(args.runs, args.output, window=args.window)
    if args.validation:
        plot_validation(args.runs, args.validation)
    if args.validation_table:
        print(validation_table(args.runs))
    if args.table or not (args.output or args.validation or args.validation_table):
        print(table(args.runs, window=args.window))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
