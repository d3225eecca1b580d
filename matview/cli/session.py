"""`matview session stats [DB]`: how the manual picks agree with the render-error ranking;
`matview session fit-ranker DB... -o ranker.json`: a learned ranker from the picks."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from matview.sessions import DEFAULT_FILENAME, AgreementStats, SessionDB
from matview.cli.arguments import output_path

STATS_DESCRIPTION = f"""\
Print how often the replicate you picked by hand was the one the render-error ranking put
first (rank 1), and the mean rank of your picks, per capture variant and overall. "chance
rank-1" is the rate that picking at random would give (the mean of 1 / number of replicates).
DB defaults to ./{DEFAULT_FILENAME}, where a session database is kept by default (the working folder)."""


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "session",
        help="inspect the session database of manual picks",
        description="Inspect a matview session database (the manual picks recorded by the explorer).",
    )
    actions = parser.add_subparsers(dest="action", metavar="ACTION", required=True)
    stats = actions.add_parser(
        "stats",
        help="agreement of the manual picks with the render-error ranking",
        description=STATS_DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    stats.add_argument("db", nargs="?", type=Path, default=Path(DEFAULT_FILENAME), metavar="DB", help="session database file")
    stats.add_argument("--json", action="store_true", help="print JSON instead of a table")
    stats.add_argument("--ranker", type=Path, default=None, metavar="RANKER.json",
                       help="also count how often this learned ranker's first choice was your pick")
    stats.set_defaults(run=run_stats)
    fit = actions.add_parser(
        "fit-ranker",
        help="fit a ranker on the recorded picks (for capture --ranking learned --ranker FILE)",
        description="Fit a pairwise ranker (logistic regression on the differences of the replicates' "
                    "features, matview.capture.selection) to the standing picks of one or more session databases, "
                    "and write it as JSON with the provenance of its training data. Captures recorded "
                    "before replicate features were kept (session schema 4) are skipped.",
    )
    fit.add_argument("dbs", nargs="+", type=Path, metavar="DB", help="session database file(s)")
    fit.add_argument("-o", "--out", type=output_path, required=True, metavar="RANKER.json", help="where to write the ranker")
    fit.add_argument("--l2", type=float, default=0.01, help="ridge penalty on the (standardised) weights (default 0.01)")
    fit.set_defaults(run=run_fit_ranker)


def run_stats(args: argparse.Namespace) -> int:
    from matview.capture.selection import PairwiseRanker, ranker_agreement  # torch: only when stats run

    learned = None if args.ranker is None else PairwiseRanker.load(args.ranker)
    with SessionDB(args.db, readonly=True) as db:
        stats = db.stats()
        agreement = ranker_agreement(db.ranker_groups(), learned)
    if args.json:
        print(json.dumps({**stats.to_dict(), "rankers": agreement}, indent=2))
        return 0
    rows = [(variant, s) for variant, s in stats.by_variant.items()] + [("all", stats.overall)]
    print(format_table(rows))
    print(format_agreement(agreement))
    return 0


def format_agreement(agreement: dict[str, dict[str, int]]) -> str:
    """One line: how often each ranker's first choice was the pick (picks with features only)."""
    parts = [f"{name} {row['agree']}/{row['count']}" for name, row in agreement.items()]
    return "ranker's first choice = your pick (picks recorded with features): " + ", ".join(parts)


def run_fit_ranker(args: argparse.Namespace) -> int:
    import hashlib

    from matview.capture.selection import PairwiseRanker

    if not (args.l2 >= 0 and args.l2 < float("inf")):
        raise ValueError(f"--l2 must be a finite number >= 0, got {args.l2}")
    groups, sources = [], []
    for path in args.dbs:
        with SessionDB(path, create=False, readonly=True) as db:
            found = db.ranker_groups()
        groups += found
        sources.append({"path": str(path), "sha256": hashlib.sha256(path.read_bytes()).hexdigest(), "picks": len(found)})
    usable = [g for g in groups if len(next(iter(g[0].values()), [])) >= 2]
    if not usable:
        raise ValueError(f"no picks with replicate features in {', '.join(map(str, args.dbs))}: pick among "
                         "replicates in the explorer first (captures recorded before session schema 4 have no features)")
    names = sorted(set.intersection(*(set(table) for table, _ in usable)))
    ranker = PairwiseRanker.fit(usable, features=names, l2=args.l2, provenance={"trained_on": "picks", "databases": sources})
    ranker.save(args.out)
    weights = sorted(zip(ranker.features, ranker.weights), key=lambda item: -abs(item[1]))
    print(f"wrote {args.out}: {len(usable)} picks, weights " + ", ".join(f"{n} {w:+.2f}" for n, w in weights[:5]))
    return 0


def format_table(rows: list[tuple[str, AgreementStats]]) -> str:
    header = ("variant", "picks", "rank-1 rate", "mean rank", "chance rank-1")
    cells = [header] + [
        (name, str(s.count), _percent(s.rank1_rate), "-" if s.mean_rank is None else f"{s.mean_rank:.2f}", _percent(s.chance_rank1_rate))
        for name, s in rows
    ]
    widths = [max(len(row[i]) for row in cells) for i in range(len(header))]
    lines = ["  ".join(cell.ljust(w) if i == 0 else cell.rjust(w) for i, (cell, w) in enumerate(zip(row, widths))) for row in cells]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(line.rstrip() for line in lines)


def _percent(rate: float | None) -> str:
    return "-" if rate is None else f"{100 * rate:.1f}%"
