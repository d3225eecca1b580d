"""The harness behind `matview bench`: run the project's performance measurements and collect
them as JSON.

The measurements are this package's modules (one per area, written by the owners of each
area), each exposing `run_all(quick=False) -> list[dict]`; this module only calls them, each
guarded, and adds the machine description. (`matview bench` is a thin command over it; the
library itself never imports this package.)

| name     | module                     | figures |
|----------|----------------------------|---------|
| network  | benchmarks.network_bench   | paper forward at 256² vs the fp32 matmul rate; embedded-model forward, 10 replicates |
| render   | benchmarks.render_bench    | torch dome render time, GL live-relight fps (and GL dome time) |
| capture  | benchmarks.capture_bench   | 10-replicate × 20-step capture time, end to end |
| front    | benchmarks.front_bench     | quality-versus-time table: 10-replicate capture time per configuration |
| production | benchmarks.production_bench | tiled capture at 512²-2048²: s/step, peak RSS; seams vs --tileable |
| data     | benchmarks.data_bench      | data-pipeline samples/s |
| train    | benchmarks.train_bench     | training samples/s with 1 and 2 DDP processes |
| app      | benchmarks.app_bench       | time to first preview, browser relight fps |

A module that is not there is reported as {"status": "missing"}; one that raises as
{"status": "error", "error": ...}; otherwise {"status": "ok", "seconds": ..., "results": [...]}.
`quick=True` runs every measurement at small sizes (seconds, for tests); its figures are not
the project's performance figures (see benchmarks/README.md).
"""

from __future__ import annotations

import importlib
import json
import os
import platform
import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any

import torch

from matview.core.io import write_text_atomic


@dataclass(frozen=True)
class Measurement:
    """One entry of `matview bench`: the module's `run_all(quick)` returns a dict or a list of dicts."""

    name: str
    module: str
    what: str
    run: Callable[[ModuleType, bool], Any] = lambda module, quick: module.run_all(quick=quick)


MEASUREMENTS: tuple[Measurement, ...] = (
    Measurement("network", "benchmarks.network_bench", "paper forward at 256² vs the fp32 matmul rate; small-model forwards"),
    Measurement("render", "benchmarks.render_bench", "torch dome render time, GL relight fps"),
    Measurement("capture", "benchmarks.capture_bench", "10-replicate capture time"),
    Measurement("data", "benchmarks.data_bench", "data-pipeline samples/s"),
    Measurement("train", "benchmarks.train_bench", "training samples/s, 1 and 2 DDP processes"),
    Measurement("app", "benchmarks.app_bench", "time to first preview, browser relight fps"),
    Measurement("front", "benchmarks.front_bench", "10-replicate capture time of each quality-versus-time configuration"),
    Measurement("production", "benchmarks.production_bench", "tiled capture at 512²-2048² (s/step, peak RSS); seam ratio "
                "ordinary vs tileable"),
)
NAMES = tuple(m.name for m in MEASUREMENTS)


def parse_only(text: str | None) -> tuple[str, ...]:
    """'--only' value → measurement names in table order (None or '' → all)."""
    if not text:
        return NAMES
    names = [name.strip() for name in text.split(",") if name.strip()]
    unknown = [name for name in names if name not in NAMES]
    if unknown:
        raise ValueError(f"unknown benchmarks {unknown}: expected any of {', '.join(NAMES)}")
    return tuple(name for name in NAMES if name in names)


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine() -> dict[str, Any]:
    """The machine the figures were measured on."""
    cuda = torch.cuda.is_available()
    try:
        available_cores = len(os.sched_getaffinity(0))
    except AttributeError:
        available_cores = os.cpu_count()
    return {
        "cpu": _cpu_model(),
        "cores": os.cpu_count(),
        "cores_available": available_cores,
        "torch_threads": torch.get_num_threads(),
        "load_average_1min": round(os.getloadavg()[0], 2) if hasattr(os, "getloadavg") else None,
        "platform": platform.platform(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "device": torch.cuda.get_device_name() if cuda else "cpu",
    }


def _import(module_name: str) -> ModuleType | None:
    try:
        return importlib.import_module(module_name)
    except ModuleNotFoundError as error:
        if error.name in (module_name, module_name.rsplit(".", 1)[0]):
            return None
        raise


def run_measurement(measurement: Measurement, quick: bool) -> dict[str, Any]:
    """One guarded measurement → {"status": "ok"|"missing"|"error", ...}."""
    entry: dict[str, Any] = {"module": measurement.module, "what": measurement.what}
    started = time.perf_counter()
    try:
        module = _import(measurement.module)
        if module is None:
            return {**entry, "status": "missing", "error": f"{measurement.module} does not exist yet"}
        results = measurement.run(module, quick)
        results = results if isinstance(results, list) else [results]
        json.dumps(results)  # a measurement must return JSON-ready figures
        return {**entry, "status": "ok", "seconds": round(time.perf_counter() - started, 3), "results": results}
    except Exception as error:  # noqa: BLE001 - every failure is reported, none stops the others
        return {**entry, "status": "error", "seconds": round(time.perf_counter() - started, 3),
                "error": f"{type(error).__name__}: {error}",
                "traceback": traceback.format_exc(limit=4)}


def run(only: Sequence[str] = NAMES, *, quick: bool = False, log: Callable[[str], None] | None = None,
        measurements: Sequence[Measurement] = MEASUREMENTS) -> dict[str, Any]:
    """Run the named measurements (in table order); returns the JSON-ready report."""
    report: dict[str, Any] = {"format": "matview-bench", "version": 1, "quick": quick, "machine": machine(),
                              "benchmarks": {}}
    for measurement in measurements:
        if measurement.name not in only:
            continue
        if log:
            log(f"bench: {measurement.name} ({measurement.module}) ...")
        entry = run_measurement(measurement, quick)
        report["benchmarks"][measurement.name] = entry
        if log:
            log(f"bench: {measurement.name}: {entry['status']}" + (f" ({entry['error']})" if "error" in entry else ""))
    report["missing"] = [name for name, entry in report["benchmarks"].items() if entry["status"] == "missing"]
    report["failed"] = [name for name, entry in report["benchmarks"].items() if entry["status"] == "error"]
    return report


def write_report(path: str | os.PathLike, report: dict[str, Any]) -> Path:
    """Write the report as JSON atomically (temp file in the same folder + os.replace)."""
    path = Path(path)
    write_text_atomic(path, json.dumps(report, indent=2) + "\n")
    return path


def main(argv: Sequence[str] | None = None) -> int:
    """`python -m benchmarks [--only NAME,...] [--quick] [-o BENCH.json]` (what `matview bench`
    runs from the repository): the report as JSON on stdout, progress on stderr."""
    import argparse
    import sys

    parser = argparse.ArgumentParser(prog="python -m benchmarks", description="the project's performance figures as JSON")
    parser.add_argument("--only", default=None, metavar="NAME,...", help=f"comma-separated subset of {','.join(NAMES)}")
    parser.add_argument("--quick", action="store_true", help="small sizes, seconds in total (for tests)")
    parser.add_argument("-o", "--output", default=None, metavar="BENCH.json", help="also write the JSON to this file")
    args = parser.parse_args(argv)
    try:
        only = parse_only(args.only)
    except ValueError as error:
        parser.error(str(error))
    report = run(only, quick=args.quick, log=lambda message: print(message, file=sys.stderr, flush=True))
    print(json.dumps(report, indent=2))
    if args.output is not None:
        write_report(args.output, report)
    return 0
