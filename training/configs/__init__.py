"""Shipped training configs: one typed TrainingConfig per name (`python -m training.train --list`).

The small configs train the embedded models on a CPU at 128²; the paper configs are the
MatFusion recipe (DESIGN §6) for GPUs. Run folders default to `runs/<name>` under the current
folder. This project's own training reads materials from `../shared/data/materials` relative to
the repository root (DEFAULT_MATERIALS, DEFAULT_ENVMAPS); elsewhere pass
`--data material_dirs='["DIR"]'` (and `--data envmap_dir=DIR`).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from matview.core import variants
from matview.core.variants import Variant

REPO_ROOT = Path(__file__).resolve().parents[2]
#: this project's own training data (not part of the package): ../shared/data/materials
DEFAULT_MATERIALS = str(REPO_ROOT.parent / "shared" / "data" / "materials")
#: and environment maps for the natural and flash/no-flash conditions: ../shared/data/envmaps
DEFAULT_ENVMAPS = str(REPO_ROOT.parent / "shared" / "data" / "envmaps")
#: the material sets of DEFAULT_MATERIALS the small configs train on (materialgan-* is the eval set)
HELD_IN_MATERIALS = ("pypbr-rocks", "pypbr-tiles")
#: real metal-rough sets for training (CC0; ../shared/data/cc0-materials, provenance in its TSV)
DEFAULT_CC0_MATERIALS = str(REPO_ROOT.parent / "shared" / "data" / "cc0-materials")
#: flash photos whose albedos the v2 configs train on: the 49 henzler-0*.jpg; the 29
#: henzler-2*.jpg stay out, as real photos for testing outside the evaluation set
DEFAULT_ALBEDO_PHOTOS = str(REPO_ROOT.parent / "shared" / "data" / "photos" / "henzler-0*.jpg")


def _help(text: str, default: Any = dataclasses.MISSING, **kwargs):
    if default is dataclasses.MISSING:
        return field(metadata={"help": text}, **kwargs)
    return field(default=default, metadata={"help": text}, **kwargs)


@dataclass(frozen=True)
class TrainingConfig:
    """Everything a training run needs, and the one place its defaults live:
    `training.loop.training_loop(config)` reads these fields, `python -m training.train` makes
    an option of each scalar one (its help is the field's), and the shipped configs below
    override what they change. Timesteps are drawn uniformly from the model's training
    schedule (0..T-1); only rank 0 logs and saves; SIGTERM or Ctrl-C stops after the current
    step with a checkpoint."""

    name: str = _help("config name (training_loop without a config: the run folder's name)")
    description: str = _help("what this config trains", "")
    run_dir: str = _help("run folder (run.json, log.jsonl, checkpoints); an existing run resumes; "
                         "default runs/<name>", "")
    model_preset: str = _help("network preset (matview.diffusion.network.PRESETS); run.json records the resolved "
                              "network, which a resumed run or an export rebuilds whatever the presets say by then",
                              "small")
    unet_overrides: dict = _help("UNetConfig fields to override in the preset", None, compare=False)
    variant: str = _help(" | ".join(variants.NAMES) + " (matview.core.variants)", variants.UNCONDITIONAL.name)
    init_from: str | None = _help("start a fresh run from these weights: a matview model name/folder or a training "
                                  "run folder (its EMA); a backbone is widened to the variant's conditioning "
                                  "(zero-initialised new input channels)", None)
    data: dict = _help("training batches: keyword arguments for training.pipeline.TrainingBatches (batch_size, "
                       "seed, rank, world_size and variant are added; \"class_name\": \"pkg.mod.Class\" picks another "
                       "class with that protocol), or (in Python) a callable taking those four keywords and returning "
                       "an iterator of {\"x0\": (b,10,H,W) model space, \"cond\": (b,k,H,W) or None} with "
                       "state_dict()/load_state_dict()", None, compare=False)
    batch_size: int = _help("samples per optimiser step, over all processes (split evenly)", 8)
    lr: float = _help("peak AdamW learning rate", 1e-4)
    warmup_steps: int = _help("steps of linear lr warm-up", 100)
    weight_decay: float = _help("AdamW weight decay", 0.0)
    adam_betas: tuple = _help("AdamW betas", (0.9, 0.999))
    ema_half_life_samples: float = _help("EMA half-life in training samples", 10_000)
    ema_rampup: float | None = _help("cap the EMA half-life at this fraction of samples seen (none: off)", 0.05)
    grad_clip: float | None = _help("clip the global gradient norm to this (none: off; the norm is still logged)", 1.0)
    max_steps: int = _help("optimiser steps to train to (a resumed run stops there too)", 10_000)
    checkpoint_every: int = _help("steps between checkpoints (one is also written at max_steps)", 50)
    keep_checkpoints: int = _help("newest checkpoints kept", 2)
    log_every: int = _help("steps between log lines (mean loss, lr, grad norm, samples/s)", 5)
    seed: int = _help("seed of initialisation, data order, timesteps and noise", 0)
    device: str = _help("auto | cpu | cuda (under torchrun each process takes its local GPU)", "auto")
    precision: str = _help("fp32 | bf16 (autocast of the forward pass) | auto (bf16 on GPUs and on CPUs with "
                           "native bf16, fp32 elsewhere: training.loop.resolve_precision)", "fp32")
    num_threads: int | None = _help("torch CPU threads per process (none: torch default)", None)
    loss: dict = _help("the objective: training.losses.LossSettings fields (map_weights, render_weight, "
                       "render_lights, render_alpha_power); empty: the paper's plain v-loss", None, compare=False)
    validate_every: int = _help("steps between validations of the EMA weights (training.validation, written to "
                                "validation.jsonl; 0: off)", 0)
    validation: dict = _help("validation settings: size (default the training resolution), count, sets "
                             "(training.validation.build_sets)", None, compare=False)

    def __post_init__(self):
        self.parsed_variant  # noqa: B018  ValueError naming the choices; kept as the name (JSON, the command line)
        if not self.run_dir:
            object.__setattr__(self, "run_dir", str(Path("runs") / self.name))
        if not callable(self.data):
            object.__setattr__(self, "data", dict(self.data or {}))
        object.__setattr__(self, "unet_overrides", dict(self.unet_overrides or {}))
        object.__setattr__(self, "loss", dict(self.loss or {}))
        object.__setattr__(self, "validation", dict(self.validation or {}))
        if self.validate_every < 0:
            raise ValueError(f"validate_every must be >= 0, got {self.validate_every}")
        object.__setattr__(self, "adam_betas", tuple(self.adam_betas))

    @property
    def parsed_variant(self) -> Variant:
        """`variant` parsed: the field keeps the name (JSON, the command line); the training code
        is passed this `Variant`."""
        return variants.get(self.variant)

    def to_dict(self) -> dict:
        """JSON-friendly fields (a callable `data` as its dotted name)."""
        out = dataclasses.asdict(dataclasses.replace(self, data=None))
        out["data"] = self.data if not callable(self.data) else f"{self.data.__module__}.{self.data.__qualname__}"
        out["adam_betas"] = list(self.adam_betas)
        return out

    @classmethod
    def from_dict(cls, values: dict) -> TrainingConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"unknown TrainingConfig keys {unknown}; known keys: {sorted(known)}")
        if "name" not in values:
            raise ValueError("a TrainingConfig needs a 'name'")
        return cls(**values)


def _small_data(variant: Variant) -> dict:
    """Procedural materials (3/5) and the two pypbr sets (1/5 each) at 64², one loader worker.

    The materialgan-* materials of ../shared/data/materials are held out: they are the
    evaluation set (`matview eval`). Folders are cached at 256² so that crops vary."""
    data = {"resolution": 64, "folder_size": 256, "material_dirs": [str(Path(DEFAULT_MATERIALS) / name) for name in HELD_IN_MATERIALS],
            "weights": [3, 1, 1], "num_workers": 1}
    if variant.needs_envmap:
        data.update(envmap_dir=DEFAULT_ENVMAPS, conditions={"env_samples": 8})
    return data


def _v2_data(variant: Variant) -> dict:
    """128² crops of procedural materials (3), the pypbr sets (1 each), the 37 CC0 sets (4) and
    synthetic materials on real albedos (3: the training flash photos with the falloff divided
    out and the CC0 basecolors, under albedo-correlated specular, roughness and normals;
    `training.photo_albedo`), folders cached at 256². materialgan-* stays out (the eval set)."""
    albedos = f"{DEFAULT_ALBEDO_PHOTOS};{Path(DEFAULT_CC0_MATERIALS) / '*' / 'basecolor.png'}"
    data = {"resolution": 128, "folder_size": 256, "sources": ["procedural", "photo-albedo:" + albedos],
            "material_dirs": [str(Path(DEFAULT_MATERIALS) / name) for name in HELD_IN_MATERIALS] + [DEFAULT_CC0_MATERIALS],
            "weights": [3, 3, 1, 1, 4], "num_workers": 1}
    if variant.needs_envmap:
        data.update(envmap_dir=DEFAULT_ENVMAPS, conditions={"env_samples": 8})
    return data


def _continue_data(variant: Variant) -> dict:
    """128² crops (the capture's size) of procedural materials (3), the pypbr sets (1 each) and the
    37 CC0 sets (2), folders cached at 256²: the embedded model's own sources plus real texture
    sets; no synthetic photo albedos. materialgan-* stays out (the eval set)."""
    data = {"resolution": 128, "folder_size": 256, "sources": ["procedural"],
            "material_dirs": [str(Path(DEFAULT_MATERIALS) / name) for name in HELD_IN_MATERIALS] + [DEFAULT_CC0_MATERIALS],
            "weights": [3, 1, 1, 2], "num_workers": 1}
    if variant.needs_envmap:
        data.update(envmap_dir=DEFAULT_ENVMAPS, conditions={"env_samples": 8})
    return data


def _paper_data(variant: Variant) -> dict:
    """The user's INRIA set and CC0 crops at 256² (folders relative to the current folder)."""
    data = {"resolution": 256, "sources": [], "material_dirs": ["data/inria", "data/cc0"], "num_workers": 8}
    if variant.needs_envmap:
        data.update(envmap_dir="data/envmaps")
    return data


# The shipped small models: the small preset with pinned widths 32-64-96-128 and attention only in
# the middle (the preset itself has changed since), so these commands keep reproducing them.
# One thread per process: they run as `torchrun --nproc-per-node 2` on a 2-core machine.
_SMALL = dict(model_preset="small", unet_overrides={"widths": [32, 64, 96, 128], "attention_levels": []}, batch_size=16, lr=3e-4, warmup_steps=100, num_threads=1, device="cpu",
              ema_half_life_samples=10_000, checkpoint_every=50, log_every=5)
# Model v2 for CPUs (benchmarks/README.md "Model v2 architecture"): a 2×2 space-to-depth stem,
# so level 0 runs at half the resolution, widths 48-64-96-128, ConvNeXt expansion 2, attention
# only in the middle; 9.5 GFLOP per forward at 256² (v1: 37). Level 0 keeps at least one channel
# per SVBRDF value of a patch (2·2·10 = 40 ≤ 48): session 5's 4×4 stem into 48 channels (160
# values per patch) could not carry the per-pixel noise, so its low-noise loss stayed at 0.81
# (v1: 0.065) and its samples were noise. Trained from scratch at 128².
V2_UNET = {"widths": [48, 64, 96, 128], "attention_levels": [], "patch_size": 2, "convnext_mult": 2}
_V2 = dict(_SMALL, unet_overrides=V2_UNET, warmup_steps=200)
# DESIGN §6: AdamW lr 2e-5 with linear warm-up, batch 32, EMA; backbone 50 epochs, finetunes 19,
# over the INRIA set (199,068) + 16 crops of 1,877 CC0 maps (30,032): 229,100 samples per epoch.
_PAPER = dict(model_preset="paper", batch_size=32, lr=2e-5, warmup_steps=5_000, device="cuda",
              precision="bf16", ema_half_life_samples=500_000, ema_rampup=0.05, checkpoint_every=2_000,
              log_every=50)
_PAPER_EPOCH_STEPS = 229_100 // 32


def _configs() -> list[TrainingConfig]:
    small_backbone = "small-unconditional"
    paper_backbone = "runs/backbone-paper"
    out = [
        TrainingConfig(name="backbone-small", variant=variants.UNCONDITIONAL.name, data=_small_data(variants.UNCONDITIONAL),
                       max_steps=20_000, description="unconditional small backbone at 128² on a CPU "
                       "(procedural + material-folder SVBRDFs); embedded as small-unconditional", **_SMALL),
    ]
    for variant in variants.CONDITIONAL:
        out.append(TrainingConfig(
            name=f"{variant}-small", variant=variant.name, init_from=small_backbone, data=_small_data(variant),
            max_steps=20_000, description=f"{variant} small model finetuned from the embedded "
            f"{small_backbone} backbone; embedded as small-{variant}", **_SMALL))
    for variant in variants.CONDITIONAL:
        out.append(TrainingConfig(
            name=f"{variant}-small-128", variant=variant.name, init_from=f"small-{variant}", data=_v2_data(variant),
            max_steps=200_000, description=f"the embedded small-{variant} continued at 128² (the capture "
            f"size) on the v2 data: procedural + pypbr + CC0 + photo albedos; embedded as small-{variant}",
            **dict(_SMALL, lr=1e-4, warmup_steps=50)))
    for variant in variants.CONDITIONAL:
        out.append(TrainingConfig(
            name=f"{variant}-small-continue", variant=variant.name, init_from=f"small-{variant}",
            data=_continue_data(variant), max_steps=1_000_000, validate_every=250,
            loss={"render_weight": 1.0, "map_weights": {"normals": 4.0}}, validation={"samples": True},
            precision="auto",
            description=f"the embedded small-{variant} continued at 128², the size captures sample at (a "
            "network trained at 64² over-predicts roughness at 128²: training/README.md), on procedural + "
            "pypbr + CC0 data, with the rendering loss (weight 1) and the normals' v-error weighted 4, bf16 where "
            "the CPU has it; its EMA "
            f"keeps the embedded weights as its start (no ramp-up), validated every 250 steps; embedded as small-{variant}",
            **dict(_SMALL, lr=1e-4, warmup_steps=50, ema_rampup=None)))
    for variant in variants.CONDITIONAL:
        out.append(TrainingConfig(
            name=f"{variant}-v2", variant=variant.name, data=_v2_data(variant), max_steps=200_000,
            description=f"{variant} model v2 (space-to-depth stem) from scratch at 128² on a CPU, "
            f"procedural + pypbr + CC0 + photo albedos; embedded as v2-{variant}", **_V2))
    out.append(TrainingConfig(
        name="backbone-paper", variant=variants.UNCONDITIONAL.name, data=_paper_data(variants.UNCONDITIONAL),
        max_steps=50 * _PAPER_EPOCH_STEPS, description="the paper's backbone (DESIGN §5-6) at 256² on GPUs: "
        "50 epochs, ~255 h on 4 A40s in the paper", **_PAPER))
    for variant in variants.CONDITIONAL:
        out.append(TrainingConfig(
            name=f"{variant}-paper", variant=variant.name, init_from=paper_backbone, data=_paper_data(variant),
            max_steps=19 * _PAPER_EPOCH_STEPS, description=f"the paper's {variant} finetune: 19 epochs "
            "from backbone-paper's EMA, on GPUs", **_PAPER))
    return out


CONFIGS: dict[str, TrainingConfig] = {config.name: config for config in _configs()}


def resolve_config(name_or_path: str, *, overrides: dict | None = None,
                   data_overrides: dict | None = None) -> TrainingConfig:
    """A shipped config by name, or a JSON file's, with field and data overrides applied."""
    if name_or_path in CONFIGS:
        config = CONFIGS[name_or_path]
    elif name_or_path.endswith(".json") or Path(name_or_path).is_file():
        path = Path(name_or_path)
        try:
            values = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as error:
            raise ValueError(f"{path}: cannot read the config JSON ({error})") from error
        if not isinstance(values, dict):
            raise ValueError(f"{path}: a config JSON must be an object of TrainingConfig fields")
        config = TrainingConfig.from_dict(values)
    else:
        raise ValueError(f"unknown config {name_or_path!r}: not a shipped name ({', '.join(CONFIGS)}) nor a JSON file")
    changes = dict(overrides or {})
    if "name" in changes or not changes.get("run_dir", True):
        raise ValueError("overrides cannot change the config name or clear run_dir")
    if data_overrides:
        changes["data"] = {**config.data, **data_overrides}
    return dataclasses.replace(config, **changes) if changes else config
