"""`matview compare-evals BASELINE.json CANDIDATE.json`: a paired comparison of two eval reports."""

from __future__ import annotations

import argparse
from pathlib import Path


def register(subparsers: argparse._SubParsersAction) -> None:
    from matview.evaluation.evaluate import METRICS, SELECTIONS, BASELINES

    parser = subparsers.add_parser(
        "compare-evals",
        help="paired comparison of two `matview eval` reports (per-material differences, bootstrap interval)",
        description="Compare two eval reports of the same materials and seeds material by material: the mean "
                    "difference of one metric of one method, its 95%% bootstrap interval over the materials, and "
                    "on how many materials the candidate is lower (better).",
    )
    parser.add_argument("baseline", type=Path, help="the first eval report (JSON)")
    parser.add_argument("candidate", type=Path, help="the second eval report (JSON)")
    parser.add_argument("--method", default="render_error", choices=list(SELECTIONS) + list(BASELINES),
                        help="selection or baseline to compare (default render_error)")
    parser.add_argument("--metric", default="lpips_dome", choices=METRICS, help="metric (default lpips_dome)")
    parser.add_argument("--candidate-method", default=None,
                        help="the candidate's method when it differs (e.g. photo: the model against the baseline)")
    parser.add_argument("--noise", action="store_true",
                        help="also print each report's seed noise: its seeds split in halves, the render-error picks "
                             "of the halves compared per material (how far two evals of one model differ by seeds alone)")
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from matview.evaluation.compare import compare_reports, load_report

    baseline, candidate = load_report(args.baseline), load_report(args.candidate)
    if args.candidate_method:
        candidate = {**candidate, "materials": [
            {**entry, "methods": {args.method: entry["methods"][args.candidate_method]}}
            for entry in candidate["materials"] if args.candidate_method in entry.get("methods", {})]}
    result = compare_reports(baseline, candidate, method=args.method, metric=args.metric,
                             labels=(str(args.baseline), str(args.candidate)))
    print(result.table(args.baseline.stem, args.candidate.stem))
    if args.noise:
        from matview.evaluation.compare import seed_split_noise

        for path, report in ((args.baseline, baseline), (args.candidate, candidate)):
            noise = seed_split_noise(report, metric=args.metric)
            print(f"seed noise of {path.stem}: {noise.seeds_per_half} seeds against {noise.seeds_per_half} other seeds, "
                  f"{args.metric} of the render-error picks differs by sd {noise.sd:.4f} per material, "
                  f"{noise.se:.4f} over the {noise.count} materials' mean (mean {noise.mean:+.4f})")
    return 0
