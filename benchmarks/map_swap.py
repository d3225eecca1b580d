"""Which map costs a model's plain samples their score: the rank-1 replicate of a plain capture
of each evaluation material, scored by dome LPIPS as it is and with one map swapped for a
constant, a flat plane or the reference's.

    python -m benchmarks.map_swap MODEL OUT.json [--seeds 4] [--steps 20] [--size 128] [--limit 19]

MODEL: an embedded model name or a model folder. The capture is `matview capture`'s with photo
guidance 0 (the paper's sampling) on each `materialgan-*` folder's real `photos/00.png`.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from matview.capture import capture
from matview.core.io import load_photo, write_text_atomic
from matview.core.materials import load_material
from matview.evaluation.evaluate import DomeScorer, find_materials

DATASET = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "materials"
FLAT = torch.tensor([0.0, 0.0, 1.0]).reshape(3, 1, 1)


def swapped(replicate: torch.Tensor, reference: torch.Tensor) -> dict[str, torch.Tensor]:
    """(10, H, W) replicate → {label: the replicate with one map replaced}."""
    def replace(channels: slice, value) -> torch.Tensor:
        out = replicate.clone()
        out[channels] = value
        return out

    diffuse_only = replace(slice(3, 6), 0.04)
    diffuse_only[6] = 0.5
    diffuse_only[7:10] = FLAT
    return {
        "none": replicate,
        "normals flat": replace(slice(7, 10), FLAT),
        "normals reference": replace(slice(7, 10), reference[7:10]),
        "roughness 0.5": replace(slice(6, 7), 0.5),
        "roughness reference": replace(slice(6, 7), reference[6:7]),
        "specular 0.04": replace(slice(3, 6), 0.04),
        "diffuse only": diffuse_only,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.map_swap", description=__doc__.split("\n\n")[0])
    parser.add_argument("model", help="embedded model name or model folder")
    parser.add_argument("output", type=Path, help="JSON file for the per-material scores")
    parser.add_argument("--seeds", type=int, default=4)
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--size", type=int, default=128)
    parser.add_argument("--limit", type=int, default=19)
    parser.add_argument("--dataset", type=Path, default=DATASET)
    args = parser.parse_args(argv)
    rows = []
    for folder in [f for f in find_materials(args.dataset) if f.name.startswith("materialgan-")][: args.limit]:
        reference = load_material(folder, args.size).tensor
        photo = load_photo(folder / "photos" / "00.png", args.size)
        result = capture([photo], variant="colocated", model=args.model, num_seeds=args.seeds, steps=args.steps,
                         photo_guidance=0, progress=False, device="cpu", resolution=args.size)
        variants = swapped(result.replicates[int(torch.argmin(result.ranks))], reference)
        scores = DomeScorer(reference, num_lights=128, gamma=1.0)(torch.stack(list(variants.values())))
        rows.append({"name": folder.name, **{label: float(score) for label, score in zip(variants, scores)}})
        print(json.dumps(rows[-1]), flush=True)
    means = {label: sum(row[label] for row in rows) / len(rows) for label in rows[0] if label != "name"}
    write_text_atomic(args.output, json.dumps({"model": args.model, "rows": rows, "means": means}, indent=1) + "\n")
    print(" | ".join(f"{label} {value:.4f}" for label, value in means.items()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
