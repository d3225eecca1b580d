"""The batch source of the training loop: `TrainingBatches`.

Each training sample is drawn from the configured sources (procedural materials and/or
material folders, by weight), augmented (rotated/scaled crop, flip/quarter turn, 2–3
material mixtures, roughness diversification — `training.augment`), turned into model space
and, for conditional variants, given its rendered condition (`training.conditions`).

Data order is a pure function of (seed, rank, step): sample j of step s on rank r comes from
its own generator seeded with (seed, r, s·batch_size + j), so `batch_at(step)` is
reproducible, workers cannot reorder anything, and a resumed run (`load_state_dict`)
continues the same stream. Iterating uses a torch DataLoader with `num_workers` processes
(in-order), or the calling process when num_workers is 0. With `condition_device` the
conditions are instead rendered batched in the calling process on that device (e.g. "cuda",
where the natural variants' shadowed environment lighting is much faster than in CPU
workers); the stream is then still a function of (seed, rank, step), but a different one.
"""

from __future__ import annotations

import os
import signal
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass

import torch
from torch.utils.data import DataLoader, Dataset, Sampler

from matview.core import variants
from matview.core.variants import Variant
from matview.core.maps import from_model_space, to_model_space
from training.augment import Augmentations, mix_materials, mixture_count
from training.conditions import ConditionRenderer, ConditionSettings
from training.datasets import MaterialFolder
from training.photo_albedo import PhotoAlbedoMaterials
from training.procedural import ProceduralMaterials, material_seed

__all__ = ["TrainingBatches", "build_sources"]

PROCEDURAL = "procedural"
PHOTO_ALBEDO = "photo-albedo:"
PROCEDURAL_CROP_SCALE = (0.8, 1.0)  # procedural maps are made at the output size and tile


def build_sources(sources: Sequence, size: int, seed: int, folder_size: int, cache: bool) -> list:
    """Source specs → source objects. A spec is "procedural", "procedural:FAMILY,FAMILY",
    "photo-albedo:GLOB[;GLOB...]" (→ PhotoAlbedoMaterials at `folder_size`), a folder path
    (→ MaterialFolder at `folder_size`), a ProceduralMaterials, or any sized, indexable
    collection of (10, H, W) SVBRDFs."""
    built = []
    for spec in sources:
        if isinstance(spec, str) and (spec == PROCEDURAL or spec.startswith(PROCEDURAL + ":")):
            families = spec.split(":", 1)[1].split(",") if ":" in spec else None
            built.append(ProceduralMaterials(seed=seed, size=size, families=families))
        elif isinstance(spec, str) and spec.startswith(PHOTO_ALBEDO):
            built.append(PhotoAlbedoMaterials(spec[len(PHOTO_ALBEDO):].split(";"), folder_size, seed))
        elif isinstance(spec, (str, os.PathLike)):
            built.append(MaterialFolder(spec, folder_size, cache=cache))
        elif isinstance(spec, ProceduralMaterials) or (hasattr(spec, "__getitem__") and hasattr(spec, "__len__")):
            built.append(spec)
        else:
            raise ValueError(f"unknown data source {spec!r}: expected 'procedural', a folder path or a dataset")
    if not built:
        raise ValueError("no data sources: give at least one of 'procedural' or a material folder")
    for source in built:
        if not isinstance(source, ProceduralMaterials) and len(source) == 0:
            raise ValueError(f"data source {source!r} is empty")
    return built


@dataclass(frozen=True)
class _Plan:
    """Everything a worker needs to make sample number `index` (picklable)."""

    sources: tuple
    weights: torch.Tensor
    size: int
    stream_seed: int
    augment: Augmentations
    renderer: ConditionRenderer | None


class _SampleStream(Dataset):
    """Map-style view of the infinite sample stream: item i = (x0 (10,H,W), cond (k,H,W) | None)."""

    def __init__(self, plan: _Plan):
        self.plan = plan

    def __getitem__(self, index: int):
        plan = self.plan
        generator = torch.Generator().manual_seed(material_seed(plan.stream_seed, index))
        count = mixture_count(generator) if torch.rand((), generator=generator) < plan.augment.mixture_p else 1
        views = torch.stack([self._view(generator) for _ in range(count)])
        svbrdf = mix_materials(views, generator) if count > 1 else views[0]
        svbrdf = plan.augment.finish(svbrdf, generator)
        cond = None
        if plan.renderer is not None:
            cond = plan.renderer(svbrdf[None], generator).cond[0]
        return to_model_space(svbrdf), cond

    def _view(self, generator: torch.Generator) -> torch.Tensor:
        plan = self.plan
        source = plan.sources[int(torch.multinomial(plan.weights, 1, generator=generator))]
        if isinstance(source, ProceduralMaterials):
            material = source.sample(int(torch.randint(0, 2**62, (), generator=generator)))
            augment = Augmentations(PROCEDURAL_CROP_SCALE, plan.augment.rotate, plan.augment.dihedral)
            return augment.view(material, plan.size, generator, wrap=True)
        material = source[int(torch.randint(0, len(source), (), generator=generator))]
        return plan.augment.view(material, plan.size, generator, wrap=bool(getattr(source, "wrap", False)))


class _FromIndex(Sampler):
    def __init__(self, start: int):
        self.start = start

    def __iter__(self):
        index = self.start
        while True:
            yield index
            index += 1


def _collate(items):
    x0 = torch.stack([x for x, _ in items])
    conds = [c for _, c in items]
    return {"x0": x0, "cond": None if conds[0] is None else torch.stack(conds)}


def _worker_init(_):
    """A loader worker: one thread; it ignores SIGTERM and SIGINT, which torchrun sends to the
    whole process group on shutdown, so the training process can finish its step and write
    its checkpoint (the loader stops the worker when that process ends)."""
    torch.set_num_threads(1)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    signal.signal(signal.SIGINT, signal.SIG_IGN)


class TrainingBatches:
    """Infinite, resumable training batches {"x0": (B, 10, H, W) model space, "cond": (B, k, H, W) | None}.

    sources: "procedural" ("procedural:wood,tiles" for some families), material folder paths,
        or dataset objects; material_dirs: more folders, appended (the configs' spelling).
    weights: relative chance of drawing from each source (default: equal).
    size (alias resolution): output H = W; folders are cached at folder_size (default 2·size,
        so crops shrink rather than enlarge).
    batch_size: samples per batch on this process; variant: which condition to render.
    seed, rank, world_size: the stream is a function of (seed, rank, step); ranks differ.
    num_workers: DataLoader worker processes (0: make batches in the calling process).
    augment: Augmentations or a dict of its fields; conditions: ConditionSettings or a dict;
        envmap_dir: environment maps for the variants that need them (else procedural skies).
    cache_materials: keep folders in memory (False: read files on every access).
    condition_device: render conditions batched on this device in the calling process
        (None: per sample, in the workers).
    """

    def __init__(
        self,
        sources: Sequence = (PROCEDURAL,),
        weights: Sequence[float] | None = None,
        size: int | None = None,
        batch_size: int = 8,
        variant: Variant | str = variants.UNCONDITIONAL,
        seed: int = 0,
        rank: int = 0,
        world_size: int = 1,
        num_workers: int = 0,
        *,
        material_dirs: Sequence[str] = (),
        resolution: int | None = None,
        folder_size: int | None = None,
        augment: Augmentations | dict | None = None,
        conditions: ConditionSettings | dict | None = None,
        envmap_dir: str | None = None,
        cache_materials: bool = True,
        condition_device: str | torch.device | None = None,
    ):
        if size is not None and resolution is not None and size != resolution:
            raise ValueError(f"give size or resolution (the same thing), not both: {size} vs {resolution}")
        size = size if size is not None else resolution if resolution is not None else 128
        if not isinstance(size, int) or size < 8:
            raise ValueError(f"size must be an int >= 8, got {size!r}")
        if batch_size < 1 or num_workers < 0:
            raise ValueError(f"batch_size must be >= 1 and num_workers >= 0, got {batch_size}, {num_workers}")
        if not 0 <= rank < world_size:
            raise ValueError(f"rank must be in [0, world_size={world_size}), got {rank}")
        variant = variants.get(variant)
        specs = list(sources) + list(material_dirs)
        self.sources = build_sources(specs, size, seed, folder_size or 2 * size, cache_materials)
        weights = [1.0] * len(self.sources) if weights is None else list(weights)
        if len(weights) != len(self.sources) or any(w < 0 for w in weights) or sum(weights) <= 0:
            raise ValueError(f"weights must be {len(self.sources)} non-negative numbers with a positive sum, got {weights}")
        augment = augment if isinstance(augment, Augmentations) else Augmentations(**(augment or {}))
        if isinstance(conditions, dict) or conditions is None:
            settings = dict(conditions or {})
            if envmap_dir is not None:
                settings["envmap_dir"] = str(envmap_dir)
            conditions = ConditionSettings(**settings)
        self.size, self.batch_size, self.variant = size, batch_size, variant
        self.seed, self.rank, self.world_size, self.num_workers = int(seed), int(rank), int(world_size), num_workers
        self.augment, self.conditions = augment, conditions
        renderer = ConditionRenderer(variant, conditions) if variant.conditional else None
        self.condition_device = None if condition_device is None or renderer is None else torch.device(condition_device)
        self._batch_renderer = renderer if self.condition_device is not None else None
        stream_seed = material_seed(material_seed(self.seed, 0x7A11), self.rank)
        self._plan = _Plan(tuple(self.sources), torch.tensor(weights, dtype=torch.float), size, stream_seed,
                           augment, None if self._batch_renderer is not None else renderer)
        self._stream = _SampleStream(self._plan)
        self.step = 0
        self._iterator = None

    def batch_at(self, step: int) -> dict:
        """The batch of `step` (a pure function of seed, rank and step), made in this process."""
        first = step * self.batch_size
        return self._add_conditions(_collate([self._stream[first + j] for j in range(self.batch_size)]), step)

    def _add_conditions(self, batch: dict, step: int) -> dict:
        if self._batch_renderer is None:
            return batch
        generator = torch.Generator().manual_seed(material_seed(self._plan.stream_seed ^ 0xC0FFEE, step))
        svbrdfs = from_model_space(batch["x0"].to(self.condition_device))
        return {"x0": batch["x0"], "cond": self._batch_renderer(svbrdfs, generator).cond}

    def __iter__(self) -> Iterator[dict]:
        return self

    def __next__(self) -> dict:
        if self.num_workers == 0:
            batch = self.batch_at(self.step)
        else:
            if self._iterator is None:
                loader = DataLoader(
                    self._stream, batch_size=self.batch_size, sampler=_FromIndex(self.step * self.batch_size),
                    num_workers=self.num_workers, collate_fn=_collate, worker_init_fn=_worker_init,
                    prefetch_factor=2, persistent_workers=False,
                )
                self._iterator = iter(loader)
            batch = self._add_conditions(next(self._iterator), self.step)
        self.step += 1
        return batch

    def state_dict(self) -> dict:
        """Where the stream is: load it into a TrainingBatches of the same settings to continue."""
        return {"step": self.step, "seed": self.seed, "rank": self.rank, "batch_size": self.batch_size,
                "size": self.size, "variant": self.variant.name}

    def load_state_dict(self, state: dict) -> None:
        current = self.state_dict()
        for key in ("seed", "rank", "batch_size", "size", "variant"):
            if key in state and state[key] != current[key]:
                raise ValueError(
                    f"data state was saved with {key}={state[key]!r} but this pipeline has {key}={current[key]!r}; "
                    "resume with the same data settings"
                )
        self.close()
        self.step = int(state["step"])

    def close(self) -> None:
        """Stop the worker processes (they restart on the next batch)."""
        self._iterator = None

    def describe(self) -> dict:
        """The resolved settings, JSON-friendly."""
        names = [s.__class__.__name__ if not isinstance(s, MaterialFolder) else str(s.root) for s in self.sources]
        return {"sources": names, "weights": self._plan.weights.tolist(), "size": self.size,
                "batch_size": self.batch_size, "variant": self.variant.name, "seed": self.seed, "rank": self.rank,
                "world_size": self.world_size, "num_workers": self.num_workers,
                "augment": asdict(self.augment), "conditions": asdict(self.conditions)}
