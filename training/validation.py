"""Deterministic validation: what a model has learned, the same number every time it is asked.

    python -m training.validation small-colocated runs/my-run [--size 128] [--json out.json]

For each validation set and each timestep of `TIMESTEPS` the model denoises fixed inputs with
fixed noise (a function of the set, the material's index and nothing else), so two models, two
checkpoints of a run, or a run resumed on another machine get numbers that differ only because
their weights do. Reported per set and t:

* the v-loss (what training minimises, by noise level);
* the x0 estimate's RMSE per map (diffuse, specular, roughness on [0, 1]; normals on their
  n·0.5+0.5 encoding, as `matview eval` scores them), beside the naive constants' RMSE
  (`matview eval`'s baselines: diffuse = the photo, specular 0.04, roughness 0.5, flat normals).
  t = 999 is the one-step estimate the sampler starts from (the eval's "first-step x0").

Sets (`SET_NAMES`; all at one size, default 128², the capture's):

* `procedural`, `pypbr`, `cc0`, `photo-albedo`: training-family materials drawn with a seed no
  training run uses (`HELD_OUT_SEED`) through the training pipeline itself (augmentations and the
  training condition renderer, random exposure and sensor noise included);
* `eval-photo`: the evaluation set's references (`materialgan-*`) with their real flash photo
  `photos/00.png` as the condition, built as `matview capture` builds it;
* `eval-render`: the same references rendered under the flash at the capture's camera distance,
  without noise: the training family's geometry on the evaluation set's materials.

Noise: the values are deterministic; what they carry of sampling noise is the choice of
materials. Each result keeps its per-material values, so `compare` gives a paired difference
between two models on the same inputs with its standard error (materials as the unit).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import Tensor

from matview.capture.baselines import BASELINE_ROUGHNESS, BASELINE_SPECULAR
from matview.capture.conditions import build_condition
from matview.core import variants
from matview.core.geometry import DEFAULT_CAMERA_DISTANCE
from matview.core.io import load_photo, write_text_atomic
from matview.core.maps import from_model_space, to_model_space
from matview.core.materials import load_material
from matview.core.variants import Variant
from matview.diffusion.denoiser import noisy_input, training_alphas_cumprod, v_target
from matview.render import render_colocated

__all__ = ["SET_NAMES", "TIMESTEPS", "ValidationSet", "build_sets", "compare", "validate"]

TIMESTEPS = (999, 750, 500, 250, 100)
HELD_OUT_SEED = 918_273  # no training config uses it
FAMILY_SETS = ("procedural", "pypbr", "cc0", "photo-albedo")
EVAL_SETS = ("eval-photo", "eval-render")
SET_NAMES = FAMILY_SETS + EVAL_SETS
MAPS = ("diffuse", "specular", "roughness", "normals")
_MAP_CHANNELS = {"diffuse": slice(0, 3), "specular": slice(3, 6), "roughness": slice(6, 7), "normals": slice(7, 10)}
_MAP_SCALE = {"diffuse": 1.0, "specular": 1.0, "roughness": 1.0, "normals": 0.5}


@dataclass(frozen=True)
class ValidationSet:
    """name; x0: (N, 10, S, S) model-space references; cond: (N, k, S, S); photos: (N, 3, S, S)
    the linear photos the conditions were made from (for the photo-as-diffuse constant)."""

    name: str
    x0: Tensor
    cond: Tensor
    photos: Tensor

    def noise(self) -> Tensor:
        """(N, 10, S, S) standard normal noise, material i's a function of (set name, i) only."""
        seed = sum(ord(c) * 131**k for k, c in enumerate(self.name)) % 2**31
        return torch.stack([torch.randn(self.x0.shape[1:], generator=torch.Generator().manual_seed(seed + i))
                            for i in range(self.x0.shape[0])])


def _family_set(name: str, variant: Variant, size: int, count: int) -> ValidationSet:
    from training.configs import DEFAULT_ALBEDO_PHOTOS, DEFAULT_CC0_MATERIALS, DEFAULT_MATERIALS, HELD_IN_MATERIALS
    from training.pipeline import TrainingBatches

    sources = {
        "procedural": dict(sources=["procedural"]),
        "pypbr": dict(sources=[], material_dirs=[str(Path(DEFAULT_MATERIALS) / m) for m in HELD_IN_MATERIALS]),
        "cc0": dict(sources=[], material_dirs=[DEFAULT_CC0_MATERIALS]),
        "photo-albedo": dict(sources=[f"photo-albedo:{DEFAULT_ALBEDO_PHOTOS};{Path(DEFAULT_CC0_MATERIALS) / '*' / 'basecolor.png'}"]),
    }[name]
    batches = TrainingBatches(**sources, resolution=size, folder_size=256, batch_size=count, seed=HELD_OUT_SEED,
                              variant=variant)
    batch = batches.batch_at(0)
    photos = (batch["cond"][:, 0:3] + 1) / 2
    return ValidationSet(name, batch["x0"], batch["cond"], photos)


def _eval_set(name: str, variant: Variant, size: int, dataset: Path) -> ValidationSet:
    folders = sorted(p for p in dataset.iterdir() if p.is_dir() and p.name.startswith("materialgan-"))
    if not folders:
        raise FileNotFoundError(f"{dataset}: no materialgan-* material folders (the evaluation set)")
    references = torch.stack([load_material(folder, size).tensor for folder in folders])
    if name == "eval-photo":
        photos = torch.stack([load_photo(folder / "photos" / "00.png", size) for folder in folders])
    else:
        photos = render_colocated(references, DEFAULT_CAMERA_DISTANCE).clamp(0, 1)
    cond = torch.stack([build_condition(variant, [photo], camera_distance=DEFAULT_CAMERA_DISTANCE) for photo in photos])
    return ValidationSet(name, to_model_space(references), cond, photos)


def build_sets(variant: Variant | str = variants.COLOCATED, *, size: int = 128, count: int = 16,
               names: Sequence[str] = SET_NAMES, dataset: str | Path | None = None) -> list[ValidationSet]:
    """The named validation sets at size² (`count` materials per training-family set; the
    evaluation sets hold all 19). The evaluation sets exist for the colocated variant only."""
    from training.configs import DEFAULT_MATERIALS

    variant = variants.get(variant)
    unknown = sorted(set(names) - set(SET_NAMES))
    if unknown:
        raise ValueError(f"unknown validation sets {unknown}; known: {', '.join(SET_NAMES)}")
    sets = []
    for name in names:
        if name in FAMILY_SETS:
            sets.append(_family_set(name, variant, size, count))
        elif variant.has_flash and variant.photos_needed == 1:  # the evaluation sets' photos are flash photos
            sets.append(_eval_set(name, variant, size, Path(dataset or DEFAULT_MATERIALS)))
    return sets


def _per_material_rmse(estimate: Tensor, reference: Tensor, name: str) -> Tensor:
    channels = _MAP_CHANNELS[name]
    return (estimate[:, channels] - reference[:, channels]).square().mean(dim=(1, 2, 3)).sqrt() * _MAP_SCALE[name]


def _constants(references: Tensor, photos: Tensor) -> Tensor:
    """(N, 10, S, S): the eval's naive estimates: diffuse = photo, specular 0.04, roughness 0.5, flat."""
    constants = torch.empty_like(references)
    constants[:, 0:3] = photos.clamp(0, 1)
    constants[:, 3:6] = BASELINE_SPECULAR
    constants[:, 6:7] = BASELINE_ROUGHNESS
    constants[:, 7:10] = torch.tensor([0.0, 0.0, 1.0]).reshape(1, 3, 1, 1)
    return constants


CONDITIONS = ("as-is", "zero", "swap")


def ablated(vset: ValidationSet, condition: str) -> ValidationSet:
    """The set with its conditions as they are, zeroed, or each material given the next one's
    (`swap`): what the model makes of the maps without, or with the wrong, photo."""
    if condition not in CONDITIONS:
        raise ValueError(f"unknown condition ablation {condition!r}; known: {', '.join(CONDITIONS)}")
    if condition == "zero":
        return ValidationSet(vset.name, vset.x0, torch.zeros_like(vset.cond), vset.photos)
    if condition == "swap":
        return ValidationSet(vset.name, vset.x0, vset.cond.roll(1, 0), vset.photos.roll(1, 0))
    return vset


@torch.no_grad()
def validate(model, sets: Sequence[ValidationSet], timesteps: Sequence[int] = TIMESTEPS, *, chunk: int = 8) -> dict:
    """{set: {"count", "constants": {map: [per material]}, "t": {t: {"v_loss": [...], map: [...]}}}}
    (per-material values; `summarise` averages them). The model is put in eval mode."""
    model.eval()
    alphas_cumprod = training_alphas_cumprod(model)
    results = {}
    for vset in sets:
        references = from_model_space(vset.x0)
        noise = vset.noise()
        constants = _constants(references, vset.photos)
        entry = {"count": int(vset.x0.shape[0]),
                 "constants": {name: _per_material_rmse(constants, references, name).tolist() for name in MAPS},
                 "t": {}}
        for t in timesteps:
            alpha_bar = alphas_cumprod[int(t)].to(torch.float32)
            losses, estimates = [], []
            for start in range(0, vset.x0.shape[0], chunk):
                x0, eps = vset.x0[start:start + chunk], noise[start:start + chunk]
                cond = vset.cond[start:start + chunk]
                y = noisy_input(x0, eps, alpha_bar)
                v = model(y, torch.full((x0.shape[0],), float(t)), cond).float()
                losses.append((v - v_target(x0, eps, alpha_bar)).square().mean(dim=(1, 2, 3)))
                estimates.append(from_model_space(alpha_bar.sqrt() * y - (1 - alpha_bar).sqrt() * v))
            estimate = torch.cat(estimates)
            row = {"v_loss": torch.cat(losses).tolist()}
            row.update({name: _per_material_rmse(estimate, references, name).tolist() for name in MAPS})
            row["roughness_mean"] = estimate[:, 6].mean(dim=(1, 2)).tolist()
            entry["t"][int(t)] = row
        entry["reference_roughness_mean"] = references[:, 6].mean(dim=(1, 2)).tolist()
        results[vset.name] = entry
    return results


SAMPLE_SET = "eval-samples"


def sampled_dome_scores(model, vset: ValidationSet, *, seeds: int = 2, steps: int = 8, lights: int = 16) -> dict:
    """What plain sampling makes of the photos: for each material of an evaluation set (real
    photos), `matview.capture` with photo guidance 0 (seeds 0..seeds−1, `steps` Euler-A steps),
    its render-error pick scored by LPIPS over `lights` dome lights (linear renders, as `matview
    eval` scores; the 128-light eval is the arbiter, this is its cheap, deterministic shadow).
    → {"count", "dome_lpips": [per material], "seeds", "steps", "lights"}."""
    from matview.capture import capture
    from matview.evaluation.evaluate import DomeScorer

    scores = []
    for photo, x0 in zip(vset.photos, vset.x0):
        result = capture([photo], variant=variants.COLOCATED, model=model, num_seeds=seeds, steps=steps,
                         photo_guidance=0, progress=False, device="cpu", resolution=photo.shape[-1], batch_size=seeds)
        pick = result.replicates[int(torch.argmin(result.ranks))]
        scores.append(float(DomeScorer(from_model_space(x0), num_lights=lights)(pick[None])[0]))
    return {"count": len(scores), "dome_lpips": scores, "seeds": seeds, "steps": steps, "lights": lights}


def _mean(values: Sequence[float]) -> float:
    return sum(values) / len(values)


def _standard_error(values: Sequence[float]) -> float:
    if len(values) < 2:
        return math.nan
    mean = _mean(values)
    return math.sqrt(sum((v - mean) ** 2 for v in values) / (len(values) - 1) / len(values))


def summarise(result: dict) -> dict:
    """Per set: the means of `validate`'s per-material values (same nesting), plus "v_loss_mean"
    (over the timesteps) and "v_loss_mean_se" (its standard error over the materials); the
    sampled set (`SAMPLE_SET`) as its mean dome LPIPS and standard error."""
    out = {}
    for name, entry in result.items():
        if name == SAMPLE_SET:
            out[name] = {"count": entry["count"], "dome_lpips": _mean(entry["dome_lpips"]),
                         "dome_lpips_se": _standard_error(entry["dome_lpips"])}
            continue
        per_t = {t: {key: _mean(values) for key, values in row.items()} for t, row in entry["t"].items()}
        per_material = [_mean([row["v_loss"][i] for row in entry["t"].values()]) for i in range(entry["count"])]
        out[name] = {"count": entry["count"], "constants": {k: _mean(v) for k, v in entry["constants"].items()},
                     "t": per_t, "v_loss_mean": _mean(per_material), "v_loss_mean_se": _standard_error(per_material)}
    return out


def compare(baseline: dict, candidate: dict, set_name: str, t: int, key: str) -> dict:
    """Paired difference candidate − baseline of one per-material value (`validate` results of
    the same sets): {"mean", "se", "better" (materials where the candidate is lower), "count"}."""
    a = baseline[set_name]["t"][t][key] if key != "v_loss_mean" else _per_material_v_loss(baseline[set_name])
    b = candidate[set_name]["t"][t][key] if key != "v_loss_mean" else _per_material_v_loss(candidate[set_name])
    if len(a) != len(b):
        raise ValueError(f"{set_name}: the results hold {len(a)} and {len(b)} materials; compare runs of the same sets")
    differences = [y - x for x, y in zip(a, b)]
    return {"mean": _mean(differences), "se": _standard_error(differences),
            "better": sum(d < 0 for d in differences), "count": len(differences)}


def _per_material_v_loss(entry: dict) -> list[float]:
    rows = list(entry["t"].values())
    return [_mean([row["v_loss"][i] for row in rows]) for i in range(entry["count"])]


def format_table(label: str, summary: dict) -> str:
    """A Markdown table of one model's summary: a row per (set, t), the constants' row per set."""
    lines = [f"**{label}**", "", "| set | t | v-loss | diffuse | specular | roughness | normals | roughness mean |",
             "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for name, entry in summary.items():
        if name == SAMPLE_SET:
            lines.append(f"| {name} | plain samples | dome LPIPS {entry['dome_lpips']:.4f} ± {entry['dome_lpips_se']:.4f} | | | | | |")
            continue
        constants = entry["constants"]
        lines.append(f"| {name} | constants | | {constants['diffuse']:.4f} | {constants['specular']:.4f} | "
                     f"{constants['roughness']:.4f} | {constants['normals']:.4f} | {BASELINE_ROUGHNESS:.3f} |")
        for t, row in entry["t"].items():
            lines.append(f"| {name} | {t} | {row['v_loss']:.4f} | {row['diffuse']:.4f} | {row['specular']:.4f} | "
                         f"{row['roughness']:.4f} | {row['normals']:.4f} | {row['roughness_mean']:.3f} |")
        lines.append(f"| {name} | mean v-loss | {entry['v_loss_mean']:.4f} ± {entry['v_loss_mean_se']:.4f} | | | | | |")
    return "\n".join(lines)


def load_model(source: str, *, weights: str = "ema"):
    """An embedded model name, a model folder, or a training run folder: its newest checkpoint's
    EMA (`weights="ema"`) or raw network weights (`"raw"`). Sets `model.description`."""
    from matview.diffusion import models
    from training import checkpoint
    from training.loop import _ema_model

    path = Path(source)
    if path.is_dir() and checkpoint.latest_checkpoint(path) is not None:
        model, _, state, checkpoint_path = _ema_model(path)
        if weights == "raw":
            model.load_state_dict(state["network"])
        model.description = f"{source} ({'EMA' if weights == 'ema' else 'raw weights'}, {checkpoint_path.name})"
        return model
    model = models.load(source)
    model.description = source
    return model


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m training.validation", description=__doc__.split("\n\n")[0])
    parser.add_argument("models", nargs="+", help="embedded model names, model folders or training run folders (EMA)")
    parser.add_argument("--size", type=int, default=128, help="validation size (default 128, the capture's)")
    parser.add_argument("--count", type=int, default=16, help="materials per training-family set (default 16)")
    parser.add_argument("--sets", default=",".join(SET_NAMES), help=f"comma-separated subset of {','.join(SET_NAMES)}")
    parser.add_argument("--weights", choices=("ema", "raw"), default="ema",
                        help="for run folders: the EMA (default) or the raw network weights of the newest checkpoint")
    parser.add_argument("--samples", action="store_true",
                        help="also sample the eval-photo set plainly (2 seeds × 8 steps) and score the render-error "
                             "picks by LPIPS over 16 dome lights (the eval's cheap shadow; ~2 min at 128² on one thread)")
    parser.add_argument("--condition", choices=CONDITIONS, default="as-is",
                        help="feed the conditions as they are (default), zeroed, or each material another's "
                             "(swap): does the model use its photo?")
    parser.add_argument("--json", type=Path, default=None, help="write the per-material results here")
    args = parser.parse_args(argv)
    try:
        loaded = [load_model(source, weights=args.weights) for source in args.models]
        sets = build_sets(loaded[0].variant, size=args.size, count=args.count,
                          names=[s.strip() for s in args.sets.split(",") if s.strip()])
        sets = [ablated(vset, args.condition) for vset in sets]
        results = {model.description: validate(model, sets) for model in loaded}
        if args.samples:
            photo_set = next((vset for vset in sets if vset.name == "eval-photo"), None)
            if photo_set is None:
                raise ValueError("--samples needs the eval-photo set (a colocated model and --sets with eval-photo)")
            for model in loaded:
                results[model.description][SAMPLE_SET] = sampled_dome_scores(model, photo_set)
    except (ValueError, FileNotFoundError, KeyError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    for label, result in results.items():
        print(format_table(label, summarise(result)) + "\n")
    if len(results) > 1:
        first_label, first = next(iter(results.items()))
        print(f"paired differences against {first_label} (mean ± standard error over materials; lower is better)")
        for label, result in list(results.items())[1:]:
            for name in result:
                if name == SAMPLE_SET:
                    differences = [b - a for a, b in zip(first[name]["dome_lpips"], result[name]["dome_lpips"])]
                    print(f"  {label} {name}: dome LPIPS {_mean(differences):+.4f} ± {_standard_error(differences):.4f} "
                          f"({sum(d < 0 for d in differences)}/{len(differences)} better)")
                    continue
                cells = [f"v-loss {_fmt(compare(first, result, name, 0, 'v_loss_mean'))}"]
                for key in ("diffuse", "roughness", "normals"):
                    cells.append(f"{key}@999 {_fmt(compare(first, result, name, 999, key))}")
                print(f"  {label} {name}: " + "; ".join(cells))
    if args.json is not None:
        write_text_atomic(args.json, json.dumps({"size": args.size, "count": args.count, "results": results}) + "\n")
    return 0


def _fmt(difference: dict) -> str:
    return f"{difference['mean']:+.4f} ± {difference['se']:.4f} ({difference['better']}/{difference['count']} better)"


if __name__ == "__main__":
    raise SystemExit(main())
