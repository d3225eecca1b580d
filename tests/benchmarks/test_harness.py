"""matview bench (benchmarks.harness): guarded measurements, machine description, --quick figures."""

from __future__ import annotations

import json
import math

import pytest

from benchmarks import harness as bench
from matview.cli import main


def _numbers(value):
    if isinstance(value, bool):
        return
    if isinstance(value, (int, float)):
        yield value
    elif isinstance(value, dict):
        for item in value.values():
            yield from _numbers(item)
    elif isinstance(value, list):
        for item in value:
            yield from _numbers(item)


def test_failures_and_missing_modules_are_reported_not_raised():
    def works(module, quick):
        return {"benchmark": "fake", "quick": quick, "seconds": 0.5}

    def fails(module, quick):
        raise RuntimeError("GPU on fire")

    measurements = [
        bench.Measurement("ok", "json", "works", works),
        bench.Measurement("broken", "json", "fails", fails),
        bench.Measurement("absent", "benchmarks.no_such_bench", "missing", works),
        bench.Measurement("skipped", "json", "not asked for", works),
    ]
    report = bench.run(["ok", "broken", "absent"], quick=True, measurements=measurements)
    entries = report["benchmarks"]
    assert list(entries) == ["ok", "broken", "absent"]
    assert entries["ok"]["status"] == "ok"
    assert entries["ok"]["results"] == [{"benchmark": "fake", "quick": True, "seconds": 0.5}]
    assert entries["broken"]["status"] == "error"
    assert entries["broken"]["error"] == "RuntimeError: GPU on fire"
    assert entries["absent"]["status"] == "missing"
    assert report["missing"] == ["absent"] and report["failed"] == ["broken"]
    json.dumps(report)


def test_parse_only():
    assert bench.parse_only(None) == bench.NAMES
    assert bench.parse_only("capture,render") == ("render", "capture")
    with pytest.raises(ValueError, match="unknown benchmarks"):
        bench.parse_only("render,warp-drive")


def test_machine_description():
    machine = bench.machine()
    assert machine["cores"] >= 1 and machine["cpu"] and machine["torch"] and machine["device"]


# Figures each --quick measurement must report as positive numbers.
KEY_FIGURES = {
    "render": ("seconds", "fps"),
    "capture": ("seconds", "seconds_per_step"),
}


def test_quick_bench_cli_json(tmp_path, capsys):
    out = tmp_path / "bench.json"
    assert main(["bench", "--quick", "--only", ",".join(KEY_FIGURES), "-o", str(out)]) == 0
    printed = json.loads(capsys.readouterr().out)
    written = json.loads(out.read_text())
    assert printed == written
    assert written["quick"] is True
    assert set(written["machine"]) >= {"cpu", "cores", "torch", "device"}
    assert list(written["benchmarks"]) == list(KEY_FIGURES)
    for name, keys in KEY_FIGURES.items():
        entry = written["benchmarks"][name]
        assert entry["status"] == "ok", entry.get("error")
        assert entry["results"] and all(isinstance(result, dict) for result in entry["results"])
        found = {key: [r[key] for r in entry["results"] if key in r] for key in keys}
        for key, values in found.items():
            assert values, f"{name}: no {key!r} figure in {entry['results']}"
            assert all(isinstance(v, (int, float)) and v > 0 for v in values), (name, key, values)
        assert all(math.isfinite(number) for number in _numbers(entry["results"]))


def test_the_quality_time_front_marks_what_nothing_beats_and_evaluates_what_it_times():
    from benchmarks import front_bench

    rows = [{"name": "fast", "size": 256, "seconds": 1, "lpips": 0.3}, {"name": "good", "size": 256, "seconds": 2, "lpips": 0.2},
            {"name": "beaten", "size": 256, "seconds": 3, "lpips": 0.25}, {"name": "other-size", "size": 128, "seconds": 3, "lpips": 0.25}]
    assert front_bench.pareto(rows) == {"fast", "good", "other-size"}
    refined = front_bench.BY_NAME["dpm8-it8-r16-s256"]
    arguments = refined.eval_arguments()
    assert arguments[:2] == ["--size", "256"] and "--capture-size" not in arguments
    assert arguments[arguments.index("--sample-resolution") + 1] == "128"
    enlarged = front_bench.BY_NAME["default-c128-s256"].eval_arguments()
    assert enlarged[:4] == ["--size", "256", "--capture-size", "128"]
    commands = front_bench.eval_commands()
    assert all("-o out/eval30/" in command for command in commands)
    assert not any("default-256.json" in command for command in commands)  # timed only
    (quick,) = front_bench.run_all(quick=True)
    assert quick["configuration"] == "quick" and quick["seconds"] > 0
