"""The package's layering: matview imports neither training nor benchmarks, its import graph has
no circle, matview.core (the floor) imports nothing else of matview, and no layer of the data
flow (core → render → diffusion → capture → sessions → evaluation → app → cli) imports a later one."""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PACKAGE = ROOT / "matview"


def _modules() -> dict[str, Path]:
    found = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = path.relative_to(ROOT).with_suffix("").parts
        if parts[-1] == "__main__":
            continue
        found[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return found


def test_matview_never_imports_training_or_benchmarks():
    script = (
        "import importlib, json, sys\n"
        f"for name in {sorted(_modules())!r}:\n"
        "    importlib.import_module(name)\n"
        "print(json.dumps(sorted(m for m in sys.modules if m.split('.')[0] in ('training', 'benchmarks'))))\n"
    )
    out = subprocess.run([sys.executable, "-c", script], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    assert json.loads(out.stdout.splitlines()[-1]) == []


def _imports(modules: dict[str, Path]) -> dict[str, set[str]]:
    """Every matview module a module imports, at its top or inside a function."""

    def owner(name: str) -> str | None:
        while name and name not in modules:
            name = name.rpartition(".")[0]
        return name or None

    graph = {}
    for name, path in modules.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        edges = set()
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    parts = package.split(".")[: len(package.split(".")) - node.level + 1]
                    base = ".".join(parts + ([base] if base else []))
                targets = [base] + [f"{base}.{alias.name}" for alias in node.names]
            else:
                continue
            edges |= {owner(t) for t in targets if t.split(".")[0] == "matview"}
        graph[name] = edges - {None, name}
    return graph


def test_the_import_graph_has_no_circle():
    graph = _imports(_modules())
    circles = []
    state: dict[str, int] = {}  # 1: on the path, 2: done

    def visit(name: str, path: list[str]) -> None:
        state[name] = 1
        for target in sorted(graph[name]):
            if state.get(target) == 1:
                circles.append(path[path.index(target):] + [target])
            elif target not in state:
                visit(target, path + [target])
        state[name] = 2

    for name in sorted(graph):
        if name not in state:
            visit(name, [name])
    assert not circles, f"import circles: {circles}"


def test_core_is_the_floor():
    """matview.core imports nothing else of matview (the root package only for __version__)."""
    graph = _imports(_modules())
    upward = {name: sorted(t for t in targets if not t.startswith("matview.core") and t != "matview")  # __version__
              for name, targets in graph.items() if name.startswith("matview.core")}
    assert not any(upward.values()), upward


LAYERS = ("core", "render", "diffusion", "capture", "sessions", "evaluation", "app", "cli")  # the data flow, bottom up


def test_no_layer_imports_a_later_one():
    def layer(name: str) -> int | None:
        parts = name.split(".")
        return LAYERS.index(parts[1]) if len(parts) > 1 and parts[1] in LAYERS else None

    graph = _imports(_modules())
    folders = {path.name for path in PACKAGE.iterdir() if path.is_dir()  # (an old checkout's folders may hold only __pycache__)
               and any("__pycache__" not in f.parts for f in path.rglob("*") if f.is_file())}
    assert set(LAYERS) | {"samples", "weights"} >= folders, "a folder of matview that is no layer"
    upward = [(name, target) for name, targets in sorted(graph.items()) for target in sorted(targets)
              if layer(name) is not None and layer(target) is not None and layer(target) > layer(name)]
    assert not upward, f"imports against the data flow: {upward}"


def _runtime_imports(path: Path) -> set[str]:
    """Top-level package names `path` imports anywhere: import statements at the top or inside
    functions, and importlib.import_module / __import__ calls with a literal name."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            found |= {alias.name.split(".")[0] for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and not node.level and node.module:
            found.add(node.module.split(".")[0])
        elif isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant) \
                and isinstance(node.args[0].value, str):
            function = node.func.attr if isinstance(node.func, ast.Attribute) else getattr(node.func, "id", "")
            if function in ("import_module", "__import__"):
                found.add(node.args[0].value.split(".")[0])
    return found


def test_no_matview_module_imports_training_or_benchmarks_at_run_time():
    """Not at import time (above) and not when a function runs: no import statement inside a
    function, no import_module of them (`matview bench` runs the repository's harness in a child
    process instead)."""
    offenders = {name: sorted(_runtime_imports(path) & {"training", "benchmarks"}) for name, path in _modules().items()}
    assert not {name: found for name, found in offenders.items() if found}


def test_matview_bench_runs_the_harness_outside_the_process(tmp_path):
    """From the repository: the figures, with neither package imported into matview's process;
    an installed matview without the repository: an error that says so."""
    script = (
        "import json, os, sys\n"
        "import matview.cli.bench as bench\n"
        "from matview.cli import main\n"
        "code = main(['bench', '--quick', '--only', 'render', '-o', sys.argv[1]])\n"
        "imported = sorted(m for m in sys.modules if m.split('.')[0] in ('training', 'benchmarks'))\n"
        f"os.chdir({str(tmp_path)!r}); bench.PACKAGE_PARENT = bench.Path({str(tmp_path)!r})\n"
        "absent = main(['bench', '--quick'])\n"
        "print(json.dumps([code, absent, imported]))\n"
    )
    out = subprocess.run([sys.executable, "-c", script, str(tmp_path / "bench.json")], cwd=ROOT, capture_output=True,
                         text=True, timeout=600, env={k: v for k, v in __import__("os").environ.items() if k != "MATVIEW_REPO"})
    assert out.returncode == 0, out.stderr[-3000:]
    code, absent, imported = json.loads(out.stdout.splitlines()[-1])
    assert (code, absent, imported) == (0, 1, [])
    assert json.loads((tmp_path / "bench.json").read_text())["benchmarks"]["render"]["status"] == "ok"
    assert "matview bench: error: matview bench measures a matview source checkout" in out.stderr
