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
    scored: bool = True  # False: timed only (its eval would take too long on this machine)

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


def _plain_finished(steps: int, finish_steps: int, what: str) -> Configuration:
    """Plain Euler-A `steps` at 128², the last `finish_steps` of them again at 256²."""
    return Configuration(f"euler-a{steps}-plain-f{finish_steps}-s256", 256,
                         {"resolution": 256, "sample_resolution": 128, "finish_steps": finish_steps,
                          "sampler": "euler_a", "steps": steps, "photo_guidance": 0, "precision": "auto"}, what)


# every configuration spells out its sampling, so the rows keep their meaning when the defaults change
PAPER = {"sampler": "euler_a", "steps": 20}
# (fp32: the table's rows were measured so; `precision auto` has since picked bf16 for guided captures on bf16 CPUs)
GUIDED = {**PAPER, "photo_guidance": 1, "photo_guidance_iterations": 32, "precision": "fp32"}  # the default before issue 30
FAST = {**GUIDED, "sampler": "dpmpp_2m", "steps": 8, "photo_guidance_iterations": 8}
CONFIGURATIONS: tuple[Configuration, ...] = (
    Configuration("default-128", 128, {"resolution": 128, **GUIDED}, "the default before: guided, Euler-A 20 steps, 32 iterations"),
    Configuration("plain-128", 128, {"resolution": 128, **PAPER, "photo_guidance": 0}, "the paper's sampling, Euler-A 20 steps"),
    Configuration("dpm8-it8-128", 128, {"resolution": 128, **FAST}, "DPM-Solver++(2M) 8 steps, 8 iterations"),
    Configuration("euler-a8-it8-128", 128, {"resolution": 128, **FAST, "sampler": "euler_a"},
                  "Euler-A 8 steps, 8 iterations (the default's sampling, at 128²)"),
    Configuration("default-c128-s256", 256, {"resolution": 128, **GUIDED}, "the default before at 128², enlarged to 256²"),
    Configuration("dpm8-it8-c128-s256", 256, {"resolution": 128, **FAST}, "8 steps, 8 iterations at 128², enlarged"),
    Configuration("dpm8-it8-r16-s256", 256, {"resolution": 256, "sample_resolution": 128, "refine_iterations": 16, **FAST},
                  "8 steps, 8 iterations at 128², refined at 256² (16 iterations)"),
    Configuration("dpm8-it8-r32-s256", 256, {"resolution": 256, "sample_resolution": 128, "refine_iterations": 32, **FAST},
                  "the same, refined with 32 iterations"),
    Configuration("dpm8-it8-r8-s256", 256, {"resolution": 256, "sample_resolution": 128, "refine_iterations": 8, **FAST},
                  "the same, refined with 8 iterations"),
    Configuration("dpm6-it8-r16-s256", 256, {"resolution": 256, "sample_resolution": 128, "refine_iterations": 16,
                                             **FAST, "steps": 6}, "6 steps, 8 iterations, refined 16"),
    Configuration("dpm8-it4-r16-s256", 256, {"resolution": 256, "sample_resolution": 128, "refine_iterations": 16,
                                             **FAST, "photo_guidance_iterations": 4}, "8 steps, 4 iterations, refined 16"),
    Configuration("dpm12-it8-r16-s256", 256, {"resolution": 256, "sample_resolution": 128, "refine_iterations": 16,
                                              **FAST, "steps": 12}, "12 steps, 8 iterations, refined 16"),
    Configuration("euler-a8-it8-r16-s256", 256, {"resolution": 256, "sample_resolution": 128, "refine_iterations": 16,
                                                 **FAST, "sampler": "euler_a"}, "Euler-A 8 steps, 8 iterations, refined 16 (the default since session 14)"),
    Configuration("heun4-it8-r16-s256", 256, {"resolution": 256, "sample_resolution": 128, "refine_iterations": 16,
                                              **FAST, "sampler": "heun", "steps": 4},
                  "Heun 4 steps (7 network calls), 8 iterations, refined 16"),
    Configuration("dpm8-it8-r16-s256-bf16", 256, {"resolution": 256, "sample_resolution": 128, "refine_iterations": 16,
                                                  "precision": "bf16", **FAST}, "the same, the network in bf16"),
    Configuration("dpm8-plain-256", 256, {"resolution": 256, "sample_resolution": 256, "sampler": "dpmpp_2m", "steps": 8, "photo_guidance": 0},
                  "plain DPM-Solver++(2M) 8 steps sampled at 256² (time only)", scored=False),
    Configuration("dpm8-plain-256-bf16", 256, {"resolution": 256, "sample_resolution": 256, "sampler": "dpmpp_2m", "steps": 8, "photo_guidance": 0,
                                               "precision": "bf16"}, "the same in bf16 (time only)", scored=False),
    Configuration("euler-a8-plain-256", 256, {"resolution": 256, "sample_resolution": 256, "sampler": "euler_a", "steps": 8,
                                              "photo_guidance": 0, "precision": "auto"},
                  "plain Euler-A 8 steps sampled at 256², precision auto (bf16 here), one replicate a network call (session 15)"),
    Configuration("euler-a8-plain-256-fp32", 256, {"resolution": 256, "sample_resolution": 256, "sampler": "euler_a", "steps": 8,
                                                   "photo_guidance": 0, "precision": "fp32"},
                  "the same in fp32"),
    Configuration("euler-a8-plain-c128-s256", 256, {"resolution": 256, "sample_resolution": 128, "finish_steps": 0,
                                                    "sampler": "euler_a", "steps": 8, "photo_guidance": 0, "precision": "auto"},
                  "plain Euler-A 8 steps at 128², enlarged to 256²"),
    _plain_finished(8, 3, "plain Euler-A 8 steps at 128², the last 3 again at 256² (the plain default at 256² in sessions 15-16)"),
    _plain_finished(8, 2, "the same, the last 2 steps again at 256² (session 17)"),
    _plain_finished(8, 1, "the same, the last step again at 256² (the plain default at 256² since session 17)"),
    _plain_finished(6, 2, "plain Euler-A 6 steps at 128², the last 2 again at 256² (session 17)"),
    Configuration("default", 256, {}, "the default capture as shipped (`matview capture PHOTO`: the row above with "
                  "--precision auto, bf16 here; its score: the bf16 row)", scored=False),
    Configuration("plain-256", 256, {"resolution": 256, "sample_resolution": 256, **PAPER, "photo_guidance": 0}, "plain Euler-A 20 steps at 256² (time only)", scored=False),
    Configuration("default-256", 256, {"resolution": 256, "sample_resolution": 256, **GUIDED}, "the default before, sampled at 256² (time only)", scored=False),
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
    from benchmarks.network_bench import matmul_rate

    chosen = [BY_NAME[name] for name in only] if only else list(CONFIGURATIONS)
    rates = [matmul_rate()["gflops"]]
    results = []
    for configuration in chosen:
        results.append(capture_seconds(configuration))
        rates.append(matmul_rate()["gflops"])
    # each time in GFLOP of this machine's fp32 matmul, at the rate measured around it
    for entry, before, after in zip(results, rates, rates[1:]):
        entry["matmul_gflops_per_s"] = round((before + after) / 2, 1)
        entry["matmul_gflop_equivalent"] = round(entry["seconds"] * entry["matmul_gflops_per_s"])
    return results


def eval_commands(folder: str = "out/eval30") -> list[str]:
    """The `matview eval` command line of each configuration whose quality the table shows."""
    base = ("matview eval ../shared/data/materials --variant colocated --limit 19 --num-seeds 4 --no-figures "
            "--baselines none")
    return [f"{base} {' '.join(c.eval_arguments())} -o {folder}/{c.name}.json" for c in CONFIGURATIONS if c.scored]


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


def table(eval_folder: str | Path, times: list[dict[str, Any]], *, reference: str = "default-128") -> str:
    """Markdown: configuration, size, seconds, time over the `reference` configuration's, the time
    in GFLOP of the fp32 matmul measured around it, dome LPIPS (its eval report's render-error
    pick, if complete), Pareto mark (★, among the scored rows of the same size)."""
    timed = {entry["configuration"]: entry for entry in times}
    rows = []
    for configuration in CONFIGURATIONS:
        if configuration.name not in timed:
            continue
        lpips = None
        report = Path(eval_folder) / f"{configuration.name}.json"
        if configuration.scored and report.is_file():
            data = json.loads(report.read_text())
            if data.get("complete"):
                lpips = data["aggregate"]["render_error"]["lpips_dome"]
        entry = timed[configuration.name]
        rows.append({"name": configuration.name, "size": configuration.size, "seconds": entry["seconds"],
                     "gflop": entry.get("matmul_gflop_equivalent"), "lpips": lpips, "what": configuration.what})
    front = pareto([row for row in rows if row["lpips"] is not None])
    base = timed[reference]["seconds"] if reference in timed else rows[0]["seconds"]
    lines = [f"| configuration | output | 10 replicates, s | × `{reference}` | fp32-matmul GFLOP in that time | "
             "dome LPIPS (render-error pick) | front |", "|---|---:|---:|---:|---:|---:|:---:|"]
    for row in rows:
        lpips = "—" if row["lpips"] is None else f"{row['lpips']:.4f}"
        gflop = "—" if row["gflop"] is None else f"{row['gflop']:,}"
        lines.append(f"| `{row['name']}`: {row['what']} | {row['size']}² | {row['seconds']:.1f} | "
                     f"{row['seconds'] / base:.3f} | {gflop} | {lpips} | {'★' if row['name'] in front else ''} |")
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
