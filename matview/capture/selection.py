"""Choosing among a capture's replicates beyond render error (issue 17).

The paper picks the replicate with the lowest render error under the capture lighting, which
favours replicates that bake the highlight into the albedo. Here each replicate gets a few
features (`replicate_features`) and three rankers choose from them:

- `render_error`: the paper's (lowest LPIPS under the capture lighting);
- `consensus`: the medoid, the replicate closest to all others (what most replicates agree on);
- `learned`: a pairwise logistic model on feature differences (`PairwiseRanker`), fitted on
  picks: a person's recorded picks, or, with none yet, the oracle picks of an evaluation set
  under leave-one-material-out cross-validation (`cross_validate`).

Rankers file: JSON (`PairwiseRanker.save`), never a pickle.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from matview.capture.ranking import capture_lighting_renders, check_replicates, display_mse
from matview.core import variants
from matview.core.geometry import DEFAULT_CAMERA_DISTANCE
from matview.core.io import write_text_atomic
from matview.core.maps import SVBRDF, to_model_space
from matview.core.settings import RANKINGS
from matview.core.variants import Variant
from matview.render import render_colocated

RANKERS = RANKINGS  # matview.core.settings: the names capture, the CLI and the explorer offer
FEATURES = ("render_error", "render_mse", "consensus_distance", "highlight_leak", "denoise_change",
            "diffuse_mean", "diffuse_std", "specular_mean", "roughness_mean", "roughness_std", "normal_tilt")
RANKER_FORMAT = "matview-ranker"
DENOISE_SIGMA = 0.5  # the middle noise level of the denoising-consistency feature (model units)
# Most pixels (replicates × H × W) of full-resolution intermediates (renders, model-space maps,
# noise, the re-denoised maps) held at once: one 1024² replicate, or all of a 10-replicate 256²
# capture (whole-capture intermediates held ~2 GiB more at 10 × 1024², ~6 GiB at 10 × 2048²)
FEATURE_PIXELS = 1 << 20

def _luminance(rgb: Tensor) -> Tensor:
    """(..., 3, H, W) -> (..., H, W), Rec. 709 weights."""
    return 0.2126 * rgb[..., 0, :, :] + 0.7152 * rgb[..., 1, :, :] + 0.0722 * rgb[..., 2, :, :]


def _correlation(a: Tensor, b: Tensor) -> Tensor:
    """Pearson correlation over the last two dims: (N, H, W) × (H, W) -> (N,)."""
    a = a.flatten(-2) - a.flatten(-2).mean(-1, keepdim=True)
    b = b.flatten() - b.flatten().mean()
    return (a * b).sum(-1) / (a.norm(dim=-1) * b.norm()).clamp_min(1e-12)


def flash_pattern(height: int, width: int, camera_distance: float = DEFAULT_CAMERA_DISTANCE) -> Tensor:
    """(H, W): a flat grey material's colocated render, the falloff and highlight a flash photo
    carries whatever the material; albedo that follows it is light baked into the albedo."""
    flat = torch.zeros(10, height, width)
    flat[0:3], flat[3:6], flat[6], flat[9] = 0.5, 0.04, 0.3, 1.0
    return _luminance(render_colocated(flat, float(camera_distance), clip=False))


@torch.no_grad()
def replicate_features(
    replicates: Tensor,
    photos: Sequence[Tensor],
    variant: Variant | str,
    *,
    render_errors: Tensor,
    camera_distance: float = DEFAULT_CAMERA_DISTANCE,
    denoiser: Callable[..., Tensor] | None = None,
    condition: Tensor | None = None,
    seed: int = 0,
    max_pixels: int = FEATURE_PIXELS,
    flash: Any = None,
) -> dict[str, list[float]]:
    """Per replicate, each of FEATURES (lower is not always better; rankers decide):

    replicates (N, 10, H, W) SVBRDF maps; photos the capture's linear (3, H, W) photos;
    render_errors (N,) their LPIPS under the capture lighting. `denoise_change` (the mean
    change when the replicate is re-noised to DENOISE_SIGMA and denoised by the capture's
    model: the model's own consistency) needs `denoiser(x, sigma, cond)` and the capture's
    model-space `condition` (k, H, W); without them it is 0. Deterministic for a `seed`.
    max_pixels: work on at most this many pixels (replicates × H × W, at least one replicate
    or one row of all of them) at a time, to bound memory at large sizes; the features do not
    depend on it beyond rounding. flash: the capture's flash geometry for the render features
    (`matview.capture.flash_geometry`; default the paper's at camera_distance).
    """
    variant = variants.get(variant)
    check_replicates(replicates)
    n, (height, width) = replicates.shape[0], replicates.shape[-2:]
    pattern = flash_pattern(height, width, camera_distance).to(replicates.device) if variant.has_flash else None
    per_call = max(1, max_pixels // (height * width))
    parts = [_replicate_features(replicates[start : start + per_call].float(), start, photos, variant,
                                 camera_distance=camera_distance, pattern=pattern, denoiser=denoiser,
                                 condition=condition, seed=seed, flash=flash)
             for start in range(0, n, per_call)]
    out = {name: torch.cat([part[name] for part in parts]) for name in parts[0]}
    out["render_error"] = torch.as_tensor(render_errors, dtype=torch.float32).cpu()
    out["consensus_distance"] = _mean_distance_to_the_others(replicates, max_pixels)
    return {name: [float(v) for v in out[name]] for name in FEATURES}


def _replicate_features(maps: Tensor, first: int, photos: Sequence[Tensor], variant: Variant, *,
                        camera_distance: float, pattern: Tensor | None, denoiser: Callable[..., Tensor] | None,
                        condition: Tensor | None, seed: int, flash: Any = None) -> dict[str, Tensor]:
    """The features of replicates first, first + 1, ... ((k, 10, H, W) float32 maps) that need
    no other replicate: {name: (k,) tensor}. pattern: `flash_pattern` (H, W) for flash variants."""
    k = maps.shape[0]
    out: dict[str, Tensor] = {}
    if variant.conditional:
        renders, photo = capture_lighting_renders(maps, photos, variant, camera_distance=camera_distance, flash=flash)
        out["render_mse"] = display_mse(renders, photo).cpu()
        del renders
    else:
        out["render_mse"] = torch.zeros(k)
    out["highlight_leak"] = torch.zeros(k) if pattern is None else _correlation(_luminance(maps[:, 0:3]), pattern).cpu()
    if denoiser is not None:  # at the size the model sampled (the condition's) when the capture refined it larger
        sampled = maps if condition is None or condition.shape[-2:] == maps.shape[-2:] else SVBRDF(maps).resized(
            tuple(condition.shape[-2:])).tensor
        clean = to_model_space(sampled)
        noise = torch.stack([torch.randn(clean.shape[1:], generator=torch.Generator().manual_seed(seed * 1_000_003 + index))
                             for index in range(first, first + k)]).to(clean.device)
        cond = None if condition is None else condition[None].to(clean.device).expand(k, -1, -1, -1)
        sigma = torch.full((k,), DENOISE_SIGMA, device=clean.device)
        denoised = denoiser(clean + DENOISE_SIGMA * noise, sigma, cond).float()
        out["denoise_change"] = (denoised - clean).abs().mean(dim=(1, 2, 3)).cpu()
    else:
        out["denoise_change"] = torch.zeros(k)
    diffuse, specular = _luminance(maps[:, 0:3]), _luminance(maps[:, 3:6])
    out["diffuse_mean"], out["diffuse_std"] = diffuse.mean((1, 2)).cpu(), diffuse.std((1, 2)).cpu()
    out["specular_mean"] = specular.mean((1, 2)).cpu()
    out["roughness_mean"], out["roughness_std"] = maps[:, 6].mean((1, 2)).cpu(), maps[:, 6].std((1, 2)).cpu()
    out["normal_tilt"] = (1 - maps[:, 9].clamp(-1, 1)).mean((1, 2)).cpu()
    return out


def _mean_distance_to_the_others(replicates: Tensor, max_pixels: int) -> Tensor:
    """(N,): each replicate's mean per-value L1 distance in model space to the other N − 1
    ((N, 10, H, W) SVBRDF maps), summed over bands of rows of about max_pixels pixels in all."""
    n, _, height, width = replicates.shape
    rows = max(1, max_pixels // (n * width))
    distances = torch.zeros(n, n, dtype=torch.float64)
    for top in range(0, height, rows):
        band = to_model_space(replicates[:, :, top : top + rows].float()).flatten(1)
        distances += torch.cdist(band, band, p=1).double().cpu()
    return (distances.sum(1) / replicates[0].numel() / max(1, n - 1)).float()

def _matrix(features: Mapping[str, Sequence[float]], names: Sequence[str]) -> Tensor:
    """(N, F) float64 from {name: N values}; a missing feature is an error naming it."""
    missing = [name for name in names if name not in features]
    if missing:
        raise ValueError(f"replicate features lack {missing}; have {sorted(features)}")
    return torch.tensor([list(features[name]) for name in names], dtype=torch.float64).T


@dataclass
class PairwiseRanker:
    """score = w · (f − mean) / std per replicate; the highest score is the pick. Fitted by
    logistic regression on the differences between the picked replicate's standardised
    features and each other replicate's (no intercept: P(a over b) = σ(w·(z_a − z_b)))."""

    features: tuple[str, ...]
    mean: list[float]
    std: list[float]
    weights: list[float]
    provenance: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def fit(cls, groups: Sequence[tuple[Mapping[str, Sequence[float]], int]], *, features: Sequence[str] = FEATURES,
            l2: float = 0.01, provenance: dict[str, Any] | None = None) -> PairwiseRanker:
        """groups: [(features of one capture's replicates, index of the picked one)], ≥ 1 with
        ≥ 2 replicates. l2: ridge penalty on the weights (the features are standardised)."""
        names = tuple(features)
        usable = [(_matrix(f, names), int(p)) for f, p in groups]
        usable = [(m, p) for m, p in usable if m.shape[0] >= 2]
        if not usable:
            raise ValueError("fitting a ranker needs at least one capture with 2 or more replicates and a pick")
        for matrix, picked in usable:
            if not 0 <= picked < matrix.shape[0]:
                raise ValueError(f"pick index {picked} is outside the capture's {matrix.shape[0]} replicates")
        everything = torch.cat([m for m, _ in usable])
        mean, std = everything.mean(0), everything.std(0).clamp_min(1e-9)
        differences = torch.cat([((m[p] - m) / std)[torch.arange(m.shape[0]) != p] for m, p in usable])
        weights = torch.zeros(len(names), dtype=torch.float64, requires_grad=True)
        optimiser = torch.optim.LBFGS([weights], max_iter=200, line_search_fn="strong_wolfe")

        def loss() -> Tensor:
            optimiser.zero_grad()
            value = torch.nn.functional.softplus(-(differences @ weights)).mean() + l2 * weights.square().sum()
            value.backward()
            return value

        with torch.enable_grad():
            optimiser.step(loss)
        if not all(torch.isfinite(t).all() for t in (mean, std, weights.detach())):
            raise ValueError("fitting the ranker gave values that are not finite (features of extreme magnitude?); "
                             "nothing was written")
        return cls(features=names, mean=mean.tolist(), std=std.tolist(), weights=weights.detach().tolist(),
                   provenance=dict(provenance or {}, captures=len(usable), pairs=int(differences.shape[0]), l2=l2))

    def scores(self, features: Mapping[str, Sequence[float]]) -> Tensor:
        """(N,) float64 scores of one capture's replicates (higher: preferred)."""
        z = (_matrix(features, self.features) - torch.tensor(self.mean, dtype=torch.float64)) / torch.tensor(self.std, dtype=torch.float64)
        return z @ torch.tensor(self.weights, dtype=torch.float64)

    def to_dict(self) -> dict[str, Any]:
        return {"format": RANKER_FORMAT, "version": 1, "features": list(self.features), "mean": self.mean,
                "std": self.std, "weights": self.weights, "provenance": self.provenance}

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        write_text_atomic(path, json.dumps(self.to_dict(), indent=2) + "\n")
        return path

    @classmethod
    def load(cls, path: str | Path) -> PairwiseRanker:
        path = Path(path)
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, ValueError, RecursionError) as error:  # ValueError: also an integer of more than 4300 digits
            raise ValueError(f"{path}: cannot read a ranker JSON ({type(error).__name__}: {str(error)[:200]})") from None
        if not isinstance(data, dict) or data.get("format") != RANKER_FORMAT:
            raise ValueError(f"{path}: not a matview ranker (expected \"format\": \"{RANKER_FORMAT}\")")
        names = data.get("features")
        columns = [data.get(key) for key in ("mean", "std", "weights")]
        if (not isinstance(names, list) or not all(isinstance(n, str) for n in names)
                or not all(isinstance(c, list) and len(c) == len(names)
                           and all(isinstance(v, (int, float)) and math.isfinite(v) for v in c) for c in columns)):
            raise ValueError(f"{path}: a ranker needs 'features' (names) and finite 'mean', 'std', 'weights' of the same length")
        if any(v <= 0 for v in data["std"]):
            raise ValueError(f"{path}: a ranker's 'std' values must be positive")
        return cls(features=tuple(names), mean=[float(v) for v in data["mean"]], std=[float(v) for v in data["std"]],
                   weights=[float(v) for v in data["weights"]], provenance=dict(data.get("provenance") or {}))


def pick(features: Mapping[str, Sequence[float]], ranker: str = "render_error",
         learned: PairwiseRanker | None = None) -> int:
    """Index of the replicate `ranker` chooses among one capture's (features per replicate)."""
    return int(torch.argmin(torch.nan_to_num(ranking_keys(features, ranker, learned), nan=math.inf)))


def ranking_keys(features: Mapping[str, Sequence[float]], ranker: str = "render_error",
                 learned: PairwiseRanker | None = None) -> Tensor:
    """(N,) float64, lower = preferred, for `matview.capture.ranking.ranks`: the render error, the
    distance to the other replicates, or minus the learned score."""
    if ranker == "render_error":
        return torch.tensor(features["render_error"], dtype=torch.float64)
    if ranker == "consensus":
        return torch.tensor(features["consensus_distance"], dtype=torch.float64)
    if ranker == "learned":
        if learned is None:
            raise ValueError("the learned ranker needs a fitted PairwiseRanker (--ranker ranker.json)")
        return -learned.scores(features)
    raise ValueError(f"unknown ranker {ranker!r}: expected one of {', '.join(RANKERS)}")


def resolve_ranker(ranking: str, ranker: str | Path | PairwiseRanker | None) -> PairwiseRanker | None:
    """Check a capture's ranking choice before any work: the learned ranking needs a ranker
    (a PairwiseRanker or its JSON file); the others take none."""
    if ranking not in RANKERS:
        raise ValueError(f"unknown ranking {ranking!r}: expected one of {', '.join(RANKERS)}")
    if ranking != "learned":
        if ranker is not None:
            raise ValueError(f"a ranker file is for --ranking learned, not {ranking}")
        return None
    if ranker is None:
        raise ValueError("--ranking learned needs --ranker RANKER.json (made by matview session fit-ranker)")
    return ranker if isinstance(ranker, PairwiseRanker) else PairwiseRanker.load(ranker)


def ranker_agreement(groups: Sequence[tuple[Mapping[str, Sequence[float]], int]],
                     learned: PairwiseRanker | None = None) -> dict[str, dict[str, int]]:
    """How often each ranker's first choice is the replicate the user picked, over `groups`
    ([(features per replicate, picked index)], e.g. `SessionDB.ranker_groups()`): {ranker:
    {"agree", "count"}}; "learned" only with a `learned` ranker."""
    out = {}
    for name in RANKERS:
        if name == "learned" and learned is None:
            continue
        usable = [(table, picked) for table, picked in groups
                  if all(f in table for f in ({"render_error": ("render_error",), "consensus": ("consensus_distance",),
                                               "learned": learned.features if learned else ()}[name]))]
        out[name] = {"agree": sum(pick(table, name, learned) == picked for table, picked in usable), "count": len(usable)}
    return out


def cross_validate(materials: Sequence[dict[str, Any]], *, metric: str = "lpips_dome",
                   features: Sequence[str] = FEATURES, l2: float = 0.01) -> dict[str, Any]:
    """Leave-one-material-out evidence for the rankers on eval report entries (each with
    "name" and "replicates": [{metric, "features": {...}}, ...]): the learned ranker is fitted
    on the oracle picks (lowest `metric`) of every other material and picks on the held-out one.

    Returns {"rankers": {name: {metric, "oracle_hits", "gap_closed"}}, "per_material": [...],
    "folds": [{"held_out", "trained_on"}]}; gap_closed = (render error − ranker) / (render
    error − oracle), the share of the gap to the oracle closed (1: the oracle, 0: no better)."""
    entries = [m for m in materials if m.get("replicates") and all("features" in r for r in m["replicates"])]
    if len(entries) < 2:
        raise ValueError("cross-validation needs at least 2 materials whose replicates carry features")

    def oracle_index(entry) -> int:
        return min(range(len(entry["replicates"])), key=lambda i: entry["replicates"][i][metric])

    def feature_table(entry) -> dict[str, list[float]]:  # every recorded feature: the fixed rankers need theirs
        return {name: [r["features"][name] for r in entry["replicates"]] for name in entry["replicates"][0]["features"]}

    rows, folds = [], []
    for held_out, entry in enumerate(entries):
        training = [(feature_table(e), oracle_index(e)) for i, e in enumerate(entries) if i != held_out]
        folds.append({"held_out": entry["name"], "trained_on": [e["name"] for i, e in enumerate(entries) if i != held_out]})
        ranker = PairwiseRanker.fit(training, features=features, l2=l2)
        table, values = feature_table(entry), [r[metric] for r in entry["replicates"]]
        row = {"name": entry["name"], "oracle": values[oracle_index(entry)]}
        for name in RANKERS:
            chosen = pick(table, name, ranker)
            row[name] = values[chosen]
            row[f"{name}_is_oracle"] = chosen == oracle_index(entry)
        rows.append(row)
    summary = {}
    mean_oracle = sum(r["oracle"] for r in rows) / len(rows)
    mean_render_error = sum(r["render_error"] for r in rows) / len(rows)
    for name in RANKERS:
        mean = sum(r[name] for r in rows) / len(rows)
        gap = mean_render_error - mean_oracle
        summary[name] = {metric: mean, "oracle_hits": sum(r[f"{name}_is_oracle"] for r in rows),
                         "gap_closed": (mean_render_error - mean) / gap if gap > 0 else None}
    summary["oracle"] = {metric: mean_oracle, "oracle_hits": len(rows), "gap_closed": 1.0}
    return {"metric": metric, "materials": len(rows), "rankers": summary, "per_material": rows, "folds": folds,
            "features": list(features), "l2": l2}
