"""`matview bench`: print the project's performance figures as JSON."""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
from pathlib import Path

from matview.cli.arguments import output_path

DESCRIPTION = """\
Measure the project's performance figures and print them as JSON, with the machine they were
measured on (CPU model, cores, torch version, device):

  network  paper U-Net forward time at 256² and achieved GFLOP/s next to the fp32 matmul
           rate measured in the same run; the embedded small-colocated network's forward
           for 10 replicates at 256² and 128²
  render   torch dome render time, GL live-relight frames per second
  capture  10 replicates × 20 steps capture time, end to end (256² fp32 and bf16, 128²)
  front    10-replicate capture time of each configuration of the quality-versus-time table
           (benchmarks/front_bench.py; its --commands print the evals that score them)
  data     data-pipeline samples per second
  train    training samples per second with 1 and 2 DDP processes
  app      explorer time to first preview and relight fps in a browser

Each measurement is guarded: one that fails is reported with its error ("status": "error"),
one whose benchmark module does not exist yet as "missing"; the others still run. The full
set takes long on a small CPU (about an hour on 2 busy cores, mostly the data pipeline;
network and capture together 2.5 min on 2 idle cores); --quick runs every measurement at small sizes in
seconds (for tests; not the figures to report).

The measurements belong to the repository, not to the installed package: the command runs
`python -m benchmarks` from the repository root (the working folder or one above it, the folder
above the matview package, or $MATVIEW_REPO) and says so when there is none."""


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "bench",
        help="print the project's performance figures as JSON",
        description=DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--only", default=None, metavar="NAME,...",
                        help="comma-separated subset of network,render,capture,data,train,app (default: all)")
    parser.add_argument("--quick", action="store_true", help="small sizes, seconds in total (for tests)")
    parser.add_argument("-o", "--output", type=output_path, default=None, metavar="BENCH.json",
                        help="also write the JSON to this file")
    parser.set_defaults(run=run)


#: the harness a repository holds (the measurements are no part of the installed package)
HARNESS = Path("benchmarks") / "harness.py"
#: the folder above the matview package: a source checkout's root
PACKAGE_PARENT = Path(__file__).resolve().parents[2]


def repository(start: Path | None = None) -> Path | None:
    """The matview repository to measure: $MATVIEW_REPO, else the working folder or one above
    it, else the folder above the imported matview package, whichever holds benchmarks/harness.py
    (None: matview is installed without its repository)."""
    candidates = [Path(os.environ["MATVIEW_REPO"])] if os.environ.get("MATVIEW_REPO") else []
    start = Path.cwd() if start is None else Path(start)
    candidates += [start, *start.resolve().parents, PACKAGE_PARENT]
    return next((folder for folder in candidates if (folder / HARNESS).is_file()), None)


def run(args: argparse.Namespace) -> int:
    # The measurements are the repository's `benchmarks` package, no part of matview: they run in
    # a child process from the repository's root (`python -m benchmarks`), so matview never
    # imports them (nor `training`, which they use), installed or not.
    root = repository()
    if root is None:
        raise ValueError("matview bench measures a matview source checkout and none was found: no "
                         f"{HARNESS} in the working folder, its parents or beside the matview package "
                         f"({PACKAGE_PARENT}); run it inside the repository or set MATVIEW_REPO to its folder")
    command = [sys.executable, "-m", "benchmarks"]
    if args.only is not None:
        command += ["--only", args.only]
    if args.quick:
        command.append("--quick")
    if args.output is not None:
        command += ["--output", str(Path(args.output).resolve())]
    environment = {**os.environ, "PYTHONPATH": os.pathsep.join([str(root), *filter(None, [os.environ.get("PYTHONPATH")])])}
    done = subprocess.run(command, cwd=root, env=environment, stdout=subprocess.PIPE, text=True, check=False)
    print(done.stdout, end="", flush=True)
    return done.returncode
