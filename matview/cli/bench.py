"""`matview bench`: print the project's performance figures as JSON."""

from __future__ import annotations

import argparse
import json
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
  data     data-pipeline samples per second
  train    training samples per second with 1 and 2 DDP processes
  app      explorer time to first preview and relight fps in a browser

Each measurement is guarded: one that fails is reported with its error ("status": "error"),
one whose benchmark module does not exist yet as "missing"; the others still run. The full
set takes long on a small CPU (about an hour on 2 busy cores, mostly the data pipeline;
network and capture together 2.5 min on 2 idle cores); --quick runs every measurement at small sizes in
seconds (for tests; not the figures to report)."""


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


def run(args: argparse.Namespace) -> int:
    # The measurements and their harness are the `benchmarks` package, shipped beside the library
    # but no part of it: imported here, when the command runs, so no matview module depends on it.
    from benchmarks import harness

    report = harness.run(harness.parse_only(args.only), quick=args.quick,
                         log=lambda message: print(message, file=sys.stderr, flush=True))
    print(json.dumps(report, indent=2))
    if args.output is not None:
        harness.write_report(args.output, report)
    return 0
