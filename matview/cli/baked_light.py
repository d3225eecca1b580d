"""`matview baked-light CAPTURE_OR_MAP...`: how much flash lighting diffuse maps carry (no reference needed)."""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path

from matview.cli.arguments import number, positive_distance

DESCRIPTION = """\
Print, per diffuse map, two measures of lighting baked into it (matview.capture.baked_light),
both on its low-pass luminance (16 x 16 block means):
  centre/edge  mean luminance near the centre over that in the border band: ~1 for a
               stationary material, > 1 for a flash hotspot left in the albedo
  flash r      correlation with the flash's shading pattern (a white flat material under the
               colocated flash at the camera distance, with 1/r² falloff): ~0 for a
               stationary material, 1 for a map that is the flash pattern times a constant

Each PATH is
  a capture folder (matview capture -o OUT: ranking.json and seed-NNNN/): every replicate, in
      rank order (--best: the rank-1 replicate only);
  a material folder (diffuse.png, ... as matview reads materials): its diffuse map;
  an image file: its centre square, linearised as capture loads a photo (v^2.2 for 8/16-bit)
      and as diffuse maps are stored, clipped to [0, 1]; a photo given this way is measured as
      its own diffuse map, the naive estimate ("photo as diffuse").
With several maps a summary follows (median and quartiles, and how many meet issue 26's goal:
a centre/edge ratio within 15 % of 1 and a correlation below 0.2).

examples:
  matview baked-light out/photo                       # a capture's replicates
  matview baked-light ../shared/data/materials/materialgan-*
  matview baked-light ../shared/data/photos/henzler-*.jpg --summary-only"""


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "baked-light",
        help="print how much flash lighting diffuse maps carry: centre/edge ratio, flash-shading correlation",
        description=DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("paths", nargs="+", type=Path, metavar="PATH", help="capture folder, material folder or image")
    geometry = parser.add_mutually_exclusive_group()
    geometry.add_argument("--camera-distance", type=positive_distance, default=None, metavar="D",
                          help="the flash pattern's camera distance in half-widths of the material (default: the "
                          "capture default, a 45° field of view)")
    geometry.add_argument("--fov", type=number(0.01, 179), default=None, metavar="DEG",
                          help="the camera's field of view instead of --camera-distance")
    parser.add_argument("--best", action="store_true", help="captures: only the rank-1 replicate")
    parser.add_argument("--summary-only", action="store_true", help="print the summary, not every map")
    parser.add_argument("--json", action="store_true", help="print JSON: {rows: [...], summary: {...}}")
    parser.set_defaults(run=run)


def camera_distance(args: argparse.Namespace) -> float:
    from matview.core.geometry import fov_to_distance
    from matview.core.settings import CAPTURE

    if args.fov is not None:
        return fov_to_distance(args.fov)
    return CAPTURE.camera_distance if args.camera_distance is None else args.camera_distance


def diffuse_maps(path: Path, *, best: bool = False, size: int = 256):
    """[(label, seed or None, rank or None, diffuse (3, H, W) linear)] of one PATH (see DESCRIPTION)."""
    from matview.capture import RANKING_FILE, seed_folder_name
    from matview.capture.baselines import photo_as_diffuse
    from matview.core.io import MaterialError, load_photo
    from matview.core.materials import load_material

    if path.is_dir() and (path / RANKING_FILE).is_file():
        try:
            rows = json.loads((path / RANKING_FILE).read_text(encoding="utf-8"))
            rows = sorted(rows, key=lambda row: row["rank"])
        except (OSError, ValueError, KeyError, TypeError) as error:
            raise MaterialError(f"{path / RANKING_FILE}: not a matview ranking ({error})") from None
        found = []
        for row in rows[:1] if best else rows:
            folder = path / seed_folder_name(row["seed"])
            found.append((str(folder), int(row["seed"]), int(row["rank"]), load_material(folder).diffuse))
        return found
    if path.is_dir():
        return [(str(path), None, None, load_material(path).diffuse)]
    if not path.exists():
        raise MaterialError(f"{path}: no such file or folder")
    return [(str(path), None, None, photo_as_diffuse(load_photo(path, size))[0:3])]


def measure(paths: list[Path], distance: float, *, best: bool = False) -> list[dict]:
    """One row per diffuse map: {"path", "seed", "rank", "centre_edge_ratio", "flash_correlation"}."""
    from matview.capture.baked_light import baked_light_row

    rows = []
    for path in paths:
        for label, seed, rank, diffuse in diffuse_maps(path, best=best):
            rows.append({"path": label, "seed": seed, "rank": rank, **baked_light_row(diffuse, distance)})
    return rows


def summary(rows: list[dict]) -> dict:
    """{measure: {"median", "q1", "q3", "min", "max"}} and "count" of `rows`."""
    from matview.capture.baked_light import MEASURES, looks_unlit

    out: dict = {"count": len(rows), "within_goal": sum(looks_unlit(row) for row in rows)}
    for name in MEASURES:
        values = sorted(row[name] for row in rows)
        q1, _, q3 = statistics.quantiles(values, n=4, method="inclusive") if len(values) > 1 else (values[0],) * 3
        out[name] = {"median": statistics.median(values), "q1": q1, "q3": q3, "min": values[0], "max": values[-1]}
    return out


def run(args: argparse.Namespace) -> int:
    from matview.capture.baked_light import GOAL_CORRELATION, GOAL_RATIO_TOLERANCE

    distance = camera_distance(args)
    rows = measure(args.paths, distance, best=args.best)
    if not rows:
        raise ValueError("no diffuse maps found in the given paths")
    if args.json:
        print(json.dumps({"camera_distance": distance, "rows": rows, "summary": summary(rows)}, indent=1))
        return 0
    if not args.summary_only:
        width = max(len(row["path"]) for row in rows)
        print(f"{'map':<{width}}  rank  centre/edge  flash r")
        for row in rows:
            rank = "" if row["rank"] is None else row["rank"]
            print(f"{row['path']:<{width}}  {rank:>4}  {row['centre_edge_ratio']:>11.3f}  {row['flash_correlation']:>7.3f}")
    if len(rows) > 1 or args.summary_only:
        stats = summary(rows)
        print(f"{stats['count']} maps, camera distance {distance:.3f}: median [quartiles]")
        for name, label in (("centre_edge_ratio", "centre/edge"), ("flash_correlation", "flash r")):
            entry = stats[name]
            print(f"  {label:<11}  {entry['median']:.3f}  [{entry['q1']:.3f}, {entry['q3']:.3f}]  "
                  f"(min {entry['min']:.3f}, max {entry['max']:.3f})")
        print(f"  within the goal (centre/edge within {GOAL_RATIO_TOLERANCE:.0%} of 1, flash r below "
              f"{GOAL_CORRELATION:g}): {stats['within_goal']} of {stats['count']}")
    return 0
