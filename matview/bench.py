"""`matview bench`: run the project's performance measurements and collect them as JSON.

The measurements live in the `benchmarks` package (one module per area, written by the owners
of each area); this module only calls them, each guarded, and adds the machine description:

| name     | module                     | figures |
|----------|----------------------------|---------|
| network  | benchmarks.network_bench   | paper forward at 256² vs the fp32 matmul rate; embedded-model forward, 10 replicates |
| render   | benchmarks.render_bench    | torch dome render time, GL live-relight fps (and GL dome time) |
| capture  | benchmarks.capture_bench   | 10-replicate × 20-step capture time, end to end |
| production | benchmarks.production_bench | tiled capture at 512²-2048²: s/step, peak RSS; seams vs --tileable |
| data     | benchmarks.data_bench      | data-pipeline samples/s |
| train    | benchmarks.train_bench     | training samples/s with 1 and 2 DDP processes |
| app      | benchmarks.app_bench       | time to first preview, browser relight fps |

A module that is not there is reported as {"status": "missing"}; one that raises as
{"status": "error", "error": ...}; otherwise {"status": "ok", "seconds": ..., "results": [...]}.
`quick=True` runs every measurement at small sizes (seconds, for tests); its figures are not
the project's performance figures. Modules without a known entry point are called through
`run_all(quick=...)` (the convention for new benchmark modules; see benchmarks/README.md).
"""

from __future__ import annotations

import importlib
import inspect
import json
import os
import platform
import sys
import tempfile
import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any

import torch

REPO_ROOT = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class Measurement:
    """One entry of `matview bench`: `run(module, quick)` returns a dict or a list of dicts."""

    name: str
    module: str
    what: str
    run: Callable[[ModuleType, bool], Any]


def _run_all(module: ModuleType, quick: bool) -> Any:
    """The convention for benchmark modules: `run_all(quick: bool = False) -> list[dict]`."""
    run_all = getattr(module, "run_all", None)
    if run_all is None:
        raise AttributeError(f"{module.__name__} has no run_all(quick=False) entry point")
    if "quick" in inspect.signature(run_all).parameters:
        return run_all(quick=quick)
    if quick:
        raise TypeError(f"{module.__name__}.run_all() takes no quick=... argument, so it has no quick mode")
    return run_all()


def _supports_quick(module: ModuleType) -> bool:
    run_all = getattr(module, "run_all", None)
    return run_all is not None and "quick" in inspect.signature(run_all).parameters


def _render(module: ModuleType, quick: bool) -> Any:
    if not quick or _supports_quick(module):
        return _run_all(module, quick)
    return [module.torch_dome_time(size=32, num_lights=8, repeats=1),
            module.gl_relight_fps(num_replicates=2, size=32, frames=10)]


def _capture(module: ModuleType, quick: bool) -> Any:
    if not quick or _supports_quick(module):
        return _run_all(module, quick)
    return [module.capture_time(preset="tiny", num_seeds=2, steps=2, resolution=32)]


def _network(module: ModuleType, quick: bool) -> Any:
    if hasattr(module, "run_all"):
        return _run_all(module, quick)
    if quick:
        return [module.paper_forward(size=32, repeats=1), module.forward_rate("tiny", size=32, batch=2, repeats=1)]
    return [module.paper_forward(size=256, repeats=2), module.forward_rate("small-colocated", size=256, batch=10),
            module.forward_rate("small-colocated", size=128, batch=10)]


def _data(module: ModuleType, quick: bool) -> Any:
    if hasattr(module, "run_all"):
        return _run_all(module, quick)
    if quick:
        return [module.measure(size=32, batch_size=2, batches=1, workers=(0,), variants=("colocated",))]
    return [module.measure()]


def _train(module: ModuleType, quick: bool) -> Any:
    if _supports_quick(module) or hasattr(module, "run_all"):
        return _run_all(module, quick)
    if not quick:
        return [module.measure("backbone-small", n, steps=6, warmup=2, threads=2, batch_size=None, device="cpu")
                for n in (1, 2)]
    from training.configs import CONFIGS

    values = CONFIGS["backbone-small"].to_dict()
    values.update(name="bench-quick", model_preset="tiny", batch_size=2, num_threads=1,
                  data={**values["data"], "resolution": 32, "num_workers": 0})
    with tempfile.TemporaryDirectory() as folder:
        config = Path(folder) / "bench-quick.json"
        config.write_text(json.dumps(values))
        return [module.measure(str(config), n, steps=3, warmup=1, threads=2, batch_size=2, device="cpu") for n in (1, 2)]


def _app(module: ModuleType, quick: bool) -> Any:
    if _supports_quick(module) or hasattr(module, "run_all"):
        return _run_all(module, quick)
    if quick:
        return [module.measure(preset="tiny", seeds=2, resolution=32, steps=2, drag_seconds=1.0)]
    return [module.measure()]


MEASUREMENTS: tuple[Measurement, ...] = (
    Measurement("network", "benchmarks.network_bench", "paper forward at 256² vs the fp32 matmul rate; small-model forwards", _network),
    Measurement("render", "benchmarks.render_bench", "torch dome render time, GL relight fps", _render),
    Measurement("capture", "benchmarks.capture_bench", "10-replicate capture time", _capture),
    Measurement("data", "benchmarks.data_bench", "data-pipeline samples/s", _data),
    Measurement("train", "benchmarks.train_bench", "training samples/s, 1 and 2 DDP processes", _train),
    Measurement("app", "benchmarks.app_bench", "time to first preview, browser relight fps", _app),
    Measurement("production", "benchmarks.production_bench", "tiled capture at 512²-2048² (s/step, peak RSS); seam ratio "
                "ordinary vs tileable", _run_all),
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
    if str(REPO_ROOT) not in sys.path and (REPO_ROOT / "benchmarks" / "__init__.py").is_file():
        sys.path.insert(0, str(REPO_ROOT))  # a source checkout whose benchmarks package is not installed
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
    from matview.io import write_text_atomic

    path = Path(path)
    write_text_atomic(path, json.dumps(report, indent=2) + "\n")
    return path
