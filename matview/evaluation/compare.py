"""Paired comparison of two `matview eval` reports: the same materials and seeds scored twice,
one metric of one selection, per-material differences and a bootstrap interval of their mean.

    matview compare-evals BASELINE.json CANDIDATE.json [--method render_error] [--metric lpips_dome]

Each material is a pair (its baseline and candidate scores), so material-to-material spread
(much larger than the differences between models) cancels; the interval is the 2.5–97.5 %
percentile range of the mean difference over `BOOTSTRAP_RESAMPLES` resamples of the materials
(fixed seed: the same reports give the same interval).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import torch

from matview.core.io import MaterialError

__all__ = ["PairedComparison", "compare_reports", "load_report"]

BOOTSTRAP_RESAMPLES = 10_000
BOOTSTRAP_SEED = 0


@dataclass(frozen=True)
class PairedComparison:
    """names: the materials both reports scored; baseline, candidate: their scores; mean:
    mean candidate − baseline; interval: its 95 % bootstrap interval; better: materials where
    the candidate scores lower (lower is better for every eval metric)."""

    method: str
    metric: str
    names: list[str]
    baseline: list[float]
    candidate: list[float]
    mean: float
    interval: tuple[float, float]
    better: int

    def table(self, baseline_label: str = "baseline", candidate_label: str = "candidate") -> str:
        lines = [f"| material | {baseline_label} | {candidate_label} | difference |", "|---|---:|---:|---:|"]
        for name, a, b in zip(self.names, self.baseline, self.candidate):
            lines.append(f"| {name} | {a:.4f} | {b:.4f} | {b - a:+.4f} |")
        mean_a, mean_b = sum(self.baseline) / len(self.baseline), sum(self.candidate) / len(self.candidate)
        lines.append(f"| **mean** ({len(self.names)}) | {mean_a:.4f} | {mean_b:.4f} | **{self.mean:+.4f}** |")
        low, high = self.interval
        lines += ["", f"{self.method} {self.metric}: candidate − baseline {self.mean:+.4f}, 95 % bootstrap interval "
                  f"[{low:+.4f}, {high:+.4f}]; the candidate is lower on {self.better} of {len(self.names)} materials."]
        return "\n".join(lines)


def load_report(path: str | Path) -> dict:
    """An eval report's JSON; MaterialError naming the file when it is not one."""
    path = Path(path)
    try:
        report = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError, RecursionError) as error:  # ValueError: also an integer of more than 4300 digits
        raise MaterialError(f"{path}: cannot read an eval report ({type(error).__name__}: {str(error)[:200]})") from None
    if not isinstance(report, dict) or not isinstance(report.get("materials"), list):
        raise MaterialError(f"{path}: not a matview eval report (no 'materials' list)")
    return report


def _scores(report: dict, method: str, metric: str, path: str) -> dict[str, float]:
    scores = {}
    for entry in report["materials"]:
        row = entry.get("methods", {}).get(method)
        if row is not None and metric in row:
            scores[entry["name"]] = float(row[metric])
    if not scores:
        raise ValueError(f"{path}: no material has {method} {metric}")
    return scores


def compare_reports(baseline: dict, candidate: dict, *, method: str = "render_error", metric: str = "lpips_dome",
                    labels: tuple[str, str] = ("baseline", "candidate")) -> PairedComparison:
    """The paired comparison over the materials both reports scored (ValueError if none)."""
    a, b = _scores(baseline, method, metric, labels[0]), _scores(candidate, method, metric, labels[1])
    names = [name for name in a if name in b]
    if not names:
        raise ValueError(f"{labels[0]} and {labels[1]} share no scored material")
    seeds = [report.get("settings", {}).get("num_seeds") for report in (baseline, candidate)]
    if None not in seeds and seeds[0] != seeds[1]:
        raise ValueError(f"{labels[0]} sampled {seeds[0]} seeds per material and {labels[1]} {seeds[1]}: "
                         "a paired comparison needs the same seeds")
    differences = torch.tensor([b[name] - a[name] for name in names], dtype=torch.float64)
    generator = torch.Generator().manual_seed(BOOTSTRAP_SEED)
    picks = torch.randint(0, len(names), (BOOTSTRAP_RESAMPLES, len(names)), generator=generator)
    means = differences[picks].mean(dim=1)
    interval = (float(means.quantile(0.025)), float(means.quantile(0.975)))
    return PairedComparison(method, metric, names, [a[n] for n in names], [b[n] for n in names],
                            float(differences.mean()), interval, int((differences < 0).sum()))


@dataclass(frozen=True)
class SeedNoise:
    """How much two evals of one model differ by their seeds alone: the report's seeds split
    in two halves, each half's render-error pick scored; per material the difference of the two
    picks' `metric`. sd: its standard deviation over materials (a single material's noise);
    se: the standard error of the mean over `count` materials (an eval's noise)."""

    metric: str
    seeds_per_half: int
    count: int
    mean: float
    sd: float
    se: float


def seed_split_noise(report: dict, *, metric: str = "lpips_dome") -> SeedNoise:
    """The seed noise of an eval report's render-error selection (ValueError under 2 seeds)."""
    differences, half = [], None
    for entry in report["materials"]:
        replicates = sorted(entry.get("replicates", []), key=lambda replicate: replicate["seed"])
        if len(replicates) < 2:
            continue
        half = len(replicates) // 2
        picks = [min(part, key=lambda replicate: replicate["render_error"])[metric]
                 for part in (replicates[:half], replicates[half:2 * half])]
        differences.append(picks[1] - picks[0])
    if len(differences) < 2:
        raise ValueError("the seed noise needs a report of at least 2 materials with 2 or more seeds each")
    values = torch.tensor(differences, dtype=torch.float64)
    sd = float(values.std())
    return SeedNoise(metric, half, len(differences), float(values.mean()), sd, sd / len(differences) ** 0.5)
