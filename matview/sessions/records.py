"""What the session database holds, as Python values, and the checks of what it is asked to
record: `Replicate`, `InputRecord`, `CaptureRecord`, `PickRecord`, the agreement statistics
(`AgreementStats`, `SessionStats`), and the checks of a capture's photos, settings and replicates
(ValueError naming the value) before anything is written."""

from __future__ import annotations

import hashlib
import math
import numbers
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

from matview.core import variants
from matview.core.variants import Variant

#: the variants a capture may record (stored by name)
VARIANTS = variants.CONDITIONAL_NAMES
MAX_FEATURE = 1e12  # a replicate feature's largest magnitude (render errors, distances: far below it)


@dataclass(frozen=True)
class Replicate:
    """One candidate of a capture: its seed, its render error, its rank (1 = best) and its
    features for the rankers ({name: value}, `matview.capture.selection`; None when not recorded)."""

    seed: int
    render_error: float
    rank: int
    features: Mapping[str, float] | None = None


@dataclass(frozen=True)
class InputRecord:
    path: str
    sha256: str


@dataclass(frozen=True)
class CaptureRecord:
    id: int
    session_id: int
    created_at: str
    variant: str
    model_id: str
    steps: int
    camera_distance: float
    photo_guidance: float  # 0: the paper's plain sampling
    inputs: tuple[InputRecord, ...]
    replicates: tuple[Replicate, ...]  # ordered by rank


@dataclass(frozen=True)
class PickRecord:
    id: int
    capture_id: int
    seed: int
    rank: int
    render_error: float
    picked_at: str
    withdrawn_at: str | None = None  # un-picked, or replaced by a later pick


@dataclass(frozen=True)
class AgreementStats:
    """How the user's picks agree with the render-error ranking.

    count: number of picks; rank1_rate: fraction of picks that were rank 1; mean_rank: mean
    rank of the picked replicates; chance_rank1_rate: the rank-1 rate picking at random would
    give (mean of 1/replicates). Rates and means are None when count is 0.
    """

    count: int
    rank1_rate: float | None
    mean_rank: float | None
    chance_rank1_rate: float | None

    @classmethod
    def of(cls, picks: Sequence[tuple[int, int]]) -> AgreementStats:
        """From (rank picked, number of replicates) pairs."""
        if not picks:
            return cls(0, None, None, None)
        n = len(picks)
        return cls(
            count=n,
            rank1_rate=sum(rank == 1 for rank, _ in picks) / n,
            mean_rank=sum(rank for rank, _ in picks) / n,
            chance_rank1_rate=sum(1 / replicates for _, replicates in picks) / n,
        )


@dataclass(frozen=True)
class SessionStats:
    overall: AgreementStats
    by_variant: dict[str, AgreementStats]

    def to_dict(self) -> dict:
        return {"overall": asdict(self.overall), "by_variant": {v: asdict(s) for v, s in self.by_variant.items()}}


def check_inputs(inputs: Sequence[str | Path]) -> list[Path]:
    if isinstance(inputs, (str, Path)):
        inputs = [inputs]
    paths = [Path(p) for p in inputs]
    if not 1 <= len(paths) <= 2:
        raise ValueError(f"a capture has one or two input photos, got {len(paths)}")
    return paths


def read_input(path: Path) -> tuple[str, str, bytes]:
    if not path.is_file():
        raise FileNotFoundError(f"{path}: input photo not found")
    data = path.read_bytes()
    return str(path.resolve()), hashlib.sha256(data).hexdigest(), data


def check_settings(variant: Variant | str, model_id: str, steps: int, camera_distance: float, photo_guidance: float) -> str:
    """The variant's name, once every setting is checked."""
    name = variant.name if isinstance(variant, Variant) else variant
    if name not in VARIANTS:
        raise ValueError(f"variant must be one of {', '.join(VARIANTS)}, got {name!r}")
    if not isinstance(model_id, str) or not model_id:
        raise ValueError(f"model_id must be a non-empty string, got {model_id!r}")
    if not isinstance(steps, numbers.Integral) or steps < 1:
        raise ValueError(f"steps must be a positive integer, got {steps!r}")
    if not isinstance(camera_distance, numbers.Real) or not math.isfinite(camera_distance) or camera_distance <= 0:
        raise ValueError(f"camera_distance must be a positive number, got {camera_distance!r}")
    if not isinstance(photo_guidance, numbers.Real) or not math.isfinite(photo_guidance) or photo_guidance < 0:
        raise ValueError(f"photo_guidance must be a finite number >= 0 (0: off), got {photo_guidance!r}")
    return name


def number_problem(value, bound: float) -> str | None:
    """None for a real number (not a bool) that is finite and within ±bound; else what is expected."""
    expected = "a finite number" + (f" within ±{bound:g}" if bound < math.inf else "")
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        return expected
    try:
        number = float(value)
    except OverflowError:
        return expected
    return None if math.isfinite(number) and abs(number) <= bound else expected


def shown(value) -> str:
    text = repr(value)
    return text if len(text) <= 40 else f"{text[:32]}… ({len(text)} characters)"


def check_replicates(replicates: Iterable[Replicate | Mapping]) -> list[Replicate]:
    checked = []
    for entry in replicates:
        if isinstance(entry, Mapping):
            missing = {"seed", "render_error", "rank"} - entry.keys()
            if missing:
                raise ValueError(f"replicate {dict(entry)!r} lacks {', '.join(sorted(missing))}")
            entry = Replicate(entry["seed"], entry["render_error"], entry["rank"], entry.get("features"))
        if not all(isinstance(v, numbers.Integral) for v in (entry.seed, entry.rank)) or not -(2**63) <= entry.seed < 2**63:
            raise ValueError(f"replicate seed and rank must be integers (seed within 64 bits), got {entry!r}")
        if number_problem(entry.render_error, math.inf) is not None:
            raise ValueError(f"replicate render_error must be a finite number, got {entry!r}")
        features = entry.features
        if features is not None:
            if not isinstance(features, Mapping) or not all(
                    isinstance(k, str) and number_problem(v, MAX_FEATURE) is None for k, v in features.items()):
                raise ValueError(f"replicate features must map names to finite numbers within ±{MAX_FEATURE:g}, "
                                 f"got {shown(features)}")
            features = {k: float(v) for k, v in features.items()}
        checked.append(Replicate(int(entry.seed), float(entry.render_error), int(entry.rank), features))
    if not checked:
        raise ValueError("a capture needs at least one replicate")
    seeds = [r.seed for r in checked]
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"replicate seeds must be distinct, got {seeds}")
    ranks = sorted(r.rank for r in checked)
    if ranks != list(range(1, len(checked) + 1)):
        raise ValueError(f"replicate ranks must be 1..{len(checked)} once each, got {ranks}")
    return checked
