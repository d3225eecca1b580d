"""Quality versus time (issue 30): capture configurations timed side by side, joined with their scores.

    .venv/bin/python -m benchmarks.front_bench --commands            # the matview eval command per configuration
    .venv/bin/python -m benchmarks.front_bench [--only A,B] [-o times.json]   # 10-replicate capture times
    .venv/bin/python -m benchmarks.front_bench --table EVAL_FOLDER --times times.json   # Markdown, Pareto front marked

A configuration is a name and the `CaptureSettings` changes it makes; its quality is `matview eval
../shared/data/materials --variant colocated --limit 19 --num-seeds 4 --baselines none` with those
settings (`--commands` prints them, reports EVAL_FOLDER/NAME.json), dome LPIPS of the render-error
pick, scored at the configuration's output size (256² configurations also at 128²: the default
captured at 128² and scored at 256² enlarges its replicates bilinearly, `--capture-size 128`). Its
time is `matview.capture.capture` of 10 replicates on a photo file, end to end, measured here in one
run for every configuration, so that their ratios compare on a shared machine. The Pareto front:
configurations no other is both faster than and better than, at the same output size.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch


@dataclass(frozen=True)
class Configuration:
    """A row of the table: `changes` to the capture's settings; `size` the maps' size it writes."""

    name: str
    size: int
    changes: dict[str, Any] = field(default_factory=dict)
    what: str = ""

    def eval_arguments(self) -> list[str]:
        """The `matview eval` options that sample as this configuration does, scored at its size."""
        changes = dict(self.changes)
        arguments = ["--size", str(self.size)]
        if "resolution" in changes and changes["resolution"] != self.size:
            arguments = ["--size", str(self.size), "--capture-size", str(changes["resolution"])]
        changes.pop("resolution", None)
        for name, value in changes.items():
            option = f"--{name.replace('_', '-')}"
            arguments += [option if value else f"--no-{option[2:]}"] if isinstance(value, bool) else [option, str(value)]
        return arguments


GUIDED = {"photo_guidance": 1}
FAST = {"sampler": "dpmpp_2m", "steps": 8, "photo_guidance_iterations": 8, **GUIDED}
CONFIGURATIONS: tuple[Configuration, ...] = (
    Configuration("default-128", 128, {"resolution": 128, **GUIDED}, "today's default: guided, Euler-A 20 steps, 32 iterations"),
    Configuration("plain-128", 128, {"resolution": 128, "photo_guidance": 0}, "the paper's sampling, Euler-A 20 steps"),
    Configuration("dpm8-it8-128", 128, {"resolution": 128, **FAST}, "DPM-Solver++(2M) 8 steps, 8 iterations"),
    Configuration("default-c128-s256", 256, {"resolution": 128, **GUIDED}, "today's default at 128², enlarged to 256²"),
    Configuration("dpm8-it8-c128-s256", 256, {"resolution": 128, **FAST}, "8 steps, 8 iterations at 128², enlarged"),
    Configuration("dpm8-it8-r16-s256", 256, {"resolution": 256, "sample_resolution": 128, "refine_iterations": 16, **FAST},
                  "8 steps, 8 iterations at 128², refined at 256² (16 iterations)"),
    Configuration("default-256", 256, {"resolution": 256, **GUIDED}, "today's default sampled at 256² (time only)"),
)
BY_NAME = {configuration.name: configuration for configuration in CONFIGURATIONS}


def capture_seconds(configuration: Configuration, *, num_seeds: int = 10, photo_size: int = 512,
                    model: Any = None) -> dict[str, Any]:
    """Wall and CPU seconds of one capture of `num_seeds` replicates with the configuration (after a
    1-replicate 1-step warm-up), on a synthetic flash photo file."""
    from matview.capture import capture
    from benchmarks.capture_bench import _photo_file

    with tempfile.TemporaryDirectory() as folder:
        photo = _photo_file(Path(folder), photo_size)
        settings = dict(device="cpu", progress=False, **configuration.changes)
        capture(photo, model=model, num_seeds=1, **{**settings, "steps": 1})
        start, cpu = time.perf_counter(), time.process_time()
        result = capture(photo, model=model, num_seeds=num_seeds, **settings)
        seconds, cpu_seconds = time.perf_counter() - start, time.process_time() - cpu
    return {"benchmark": "quality_time_front", "configuration": configuration.name, "size": configuration.size,
            "replicates": num_seeds, "seconds": round(seconds, 2), "cpu_seconds": round(cpu_seconds, 2),
            "threads": torch.get_num_threads(), "precision": result.settings["precision"]}


def run_all(quick: bool = False, only: list[str] | None = None) -> list[dict]:
    """Every configuration's capture time (quick: the tiny network, 2 replicates, for tests)."""
    if quick:
        from matview.diffusion import models

        torch.manual_seed(0)
        tiny = models.build("tiny", "colocated")
        quick_configuration = Configuration("quick", 64, {"resolution": 64, "sample_resolution": 32, "steps": 2,
                                                          "photo_guidance_iterations": 2, "refine_iterations": 2})
        return [capture_seconds(quick_configuration, num_seeds=2, photo_size=64, model=tiny)]
    chosen = [BY_NAME[name] for name in only] if only else list(CONFIGURATIONS)
    return [capture_seconds(configuration) for configuration in chosen]


def eval_commands(folder: str = "out/eval30") -> list[str]:
    """The `matview eval` command line of each configuration whose quality the table shows."""
    base = ("matview eval ../shared/data/materials --variant colocated --limit 19 --num-seeds 4 --no-figures "
            "--baselines none")
    return [f"{base} {' '.join(c.eval_arguments())} -o {folder}/{c.name}.json" for c in CONFIGURATIONS
            if not c.name.endswith("-256")]


def pareto(rows: list[dict[str, Any]]) -> set[str]:
    """Names of the rows (with "seconds" and "lpips") that no other row of the same size beats on
    both (faster and at least as good, or as fast and better)."""
    front = set()
    for row in rows:
        beaten = any(other is not row and other["size"] == row["size"] and other["seconds"] <= row["seconds"]
                     and other["lpips"] <= row["lpips"] and (other["seconds"], other["lpips"]) != (row["seconds"], row["lpips"])
                     for other in rows)
        if not beaten:
            front.add(row["name"])
    return front


def table(eval_folder: str | Path, times: list[dict[str, Any]]) -> str:
    """Markdown: configuration, size, seconds (and relative to the first), dome LPIPS, Pareto mark."""
    seconds = {entry["configuration"]: entry["seconds"] for entry in times}
    rows = []
    for configuration in CONFIGURATIONS:
        report = Path(eval_folder) / f"{configuration.name}.json"
        if configuration.name not in seconds:
            continue
        lpips = None
        if report.is_file():
            data = json.loads(report.read_text())
            if data.get("complete"):
                lpips = data["aggregate"]["render_error"]["lpips_dome"]
        rows.append({"name": configuration.name, "size": configuration.size, "seconds": seconds[configuration.name],
                     "lpips": lpips, "what": configuration.what})
    scored = [row for row in rows if row["lpips"] is not None]
    front = pareto(scored)
    reference = rows[0]["seconds"] if rows else 1.0
    lines = ["| configuration | output | 10 replicates, s | × the first row | dome LPIPS (render-error pick) | front |",
             "|---|---:|---:|---:|---:|:---:|"]
    for row in rows:
        lpips = "—" if row["lpips"] is None else f"{row['lpips']:.4f}"
        lines.append(f"| `{row['name']}`: {row['what']} | {row['size']}² | {row['seconds']:.1f} | "
                     f"{row['seconds'] / reference:.2f} | {lpips} | {'★' if row['name'] in front else ''} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", default=None, help="comma-separated configuration names (default: all)")
    parser.add_argument("--commands", action="store_true", help="print the eval command of each configuration")
    parser.add_argument("--table", metavar="EVAL_FOLDER", help="join the eval reports there with --times")
    parser.add_argument("--times", metavar="TIMES.json", help="what this module printed (a JSON list)")
    parser.add_argument("-o", "--output", default=None, help="write the times here too")
    args = parser.parse_args(argv)
    if args.commands:
        print("\n".join(eval_commands()))
        return 0
    if args.table:
        print(table(args.table, json.loads(Path(args.times).read_text())))
        return 0
    only = [name.strip() for name in args.only.split(",")] if args.only else None
    unknown = [name for name in only or [] if name not in BY_NAME]
    if unknown:
        parser.error(f"unknown configurations {unknown}: expected any of {', '.join(BY_NAME)}")
    results = []
    for entry in run_all(only=only):
        print(json.dumps(entry), flush=True)
        results.append(entry)
    if args.output:
        Path(args.output).write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
