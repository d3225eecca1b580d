"""Model checkpoints: build, save, load and widen matview models.

A checkpoint is a folder `NAME/` holding `config.json` and `model.safetensors` (no pickles):

    {"format": "matview-checkpoint", "version": 1,
     "unet": {...UNetConfig...},
     "variant": NAME (one of `matview.core.variants.NAMES`),
     "schedule": {"name": "linear", "zero_snr": bool, "sampler_compat": None | "jax" | ..., ...},
     "provenance": {...}}

`load(name)` also finds the models embedded in the package (`matview/models/embedded/<name>/`,
listed by `available()`). A variant with k condition channels has a U-Net of 10 + k inputs,
fed `[x (10), cond (k)]` along channels like the reference.
"""

from __future__ import annotations

import dataclasses
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
from torch import nn

from matview.core import variants
from matview.core.variants import Variant
from matview.diffusion.network import PRESETS, UNet, UNetConfig
from matview.diffusion.schedule import sampling_mode
from matview.core.io import MaterialError, atomic_path, write_text_atomic

FORMAT = "matview-checkpoint"
VERSION = 1
CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"
SVBRDF_CHANNELS = 10
EMBEDDED_DIR = Path(__file__).resolve().parent / "embedded"
_CONFIG_KEYS = {"format", "version", "unet", "variant", "schedule", "provenance"}


class CheckpointError(MaterialError):
    """A checkpoint folder or file that cannot be read or does not fit the code (a ValueError)."""


def default_schedule() -> dict[str, Any]:
    """Schedule of our own models: linear betas, zero-terminal-SNR at training and sampling."""
    return {"name": "linear", "num_timesteps": 1000, "beta_start": 1e-4, "beta_end": 0.02,
            "zero_snr": True, "sampler_compat": None}


def compat_schedule() -> dict[str, Any]:
    """Schedule of the released checkpoints: trained with zero-SNR, sampled like the
    reference JAX Euler-ancestral (no zero-SNR, integer grid) — `sampler_compat="jax"`."""
    return {**default_schedule(), "sampler_compat": "jax"}


MIN_RESOLUTION = 32  # LPIPS (AlexNet) needs at least 31 px to rank
MAX_RESOLUTION = 4096
MAX_PROVENANCE_DEPTH = 64
_SCHEDULE_TYPES = {"name": str, "num_timesteps": int, "beta_start": float, "beta_end": float, "zero_snr": bool}


def _check_schedule(schedule: Any) -> None:
    """Every schedule field is used or refused: this matview samples the linear DDPM schedule
    of DESIGN §4 only, so other names, lengths or betas are errors, not silently ignored."""
    if not isinstance(schedule, dict):
        raise ValueError(f"schedule must be a JSON object, got {schedule!r}")
    known = default_schedule()
    unknown = sorted(set(schedule) - set(known))
    if unknown:
        raise ValueError(f"unknown schedule keys {unknown}; expected {sorted(known)}")
    for key, kind in _SCHEDULE_TYPES.items():
        value = schedule.get(key, known[key])
        well_typed = type(value) is kind or (kind is float and type(value) is int)
        if not well_typed or (key != "zero_snr" and value != known[key]):
            supported = "true or false" if kind is bool else repr(known[key])
            raise ValueError(f"schedule {key} {value!r} is not supported: this matview implements {supported} "
                             f"(the linear schedule of T = {known['num_timesteps']} steps)")
    sampling_mode(schedule)  # ValueError for an unknown sampler_compat


def recorded_resolution(provenance: dict[str, Any]) -> int | None:
    """The replicate size a checkpoint records: its provenance's top-level "resolution" (set at
    export), else the first "resolution" entry deeper in it (the training resolution)."""
    if isinstance(provenance.get("resolution"), int):
        return provenance["resolution"]
    for value in provenance.values():
        found = recorded_resolution(value) if isinstance(value, dict) else None
        if found is not None:
            return found
    return None


def _check_provenance(provenance: Any, unet: UNetConfig) -> None:
    if not isinstance(provenance, dict):
        raise ValueError(f"provenance must be a JSON object, got {provenance!r}")
    if _depth(provenance) > MAX_PROVENANCE_DEPTH:
        raise ValueError(f"provenance is nested more than {MAX_PROVENANCE_DEPTH} levels deep")
    if "resolution" in provenance and (isinstance(provenance["resolution"], bool) or not isinstance(provenance["resolution"], int)):
        raise ValueError(f"provenance resolution must be an integer (the replicate size), got {provenance['resolution']!r}")
    resolution = recorded_resolution(provenance)
    multiple = 2 ** (len(unet.widths) - 1)
    if resolution is not None and (isinstance(resolution, bool) or not MIN_RESOLUTION <= resolution <= MAX_RESOLUTION
                                   or resolution % multiple):
        raise ValueError(f"provenance resolution {resolution!r} must be an integer in {MIN_RESOLUTION}..{MAX_RESOLUTION} "
                         f"and a multiple of {multiple} for this network")


def _depth(value: Any) -> int:
    """Nesting depth of JSON data, counted without recursion."""
    deepest, stack = 0, [(value, 1)]
    while stack:
        item, depth = stack.pop()
        if isinstance(item, (dict, list)):
            deepest = max(deepest, depth)
            stack.extend((child, depth + 1) for child in (item.values() if isinstance(item, dict) else item))
    return deepest


@dataclass(frozen=True)
class CheckpointConfig:
    """The typed content of a checkpoint's config.json."""

    unet: UNetConfig
    variant: Variant
    schedule: dict[str, Any] = field(default_factory=default_schedule)
    provenance: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self):
        object.__setattr__(self, "variant", variants.get(self.variant))  # a name is parsed here
        k = self.variant.condition_channels
        _check_schedule(self.schedule)
        _check_provenance(self.provenance, self.unet)
        if self.unet.in_channels != SVBRDF_CHANNELS + k:
            raise ValueError(
                f"variant {self.variant.name!r} needs {SVBRDF_CHANNELS + k} U-Net input channels "
                f"({SVBRDF_CHANNELS} SVBRDF + {k} condition), but unet.in_channels is {self.unet.in_channels}"
            )
        if self.unet.out_channels != SVBRDF_CHANNELS:
            raise ValueError(f"unet.out_channels must be {SVBRDF_CHANNELS}, got {self.unet.out_channels}")

    @property
    def condition_channels(self) -> int:
        return self.variant.condition_channels

    def to_dict(self) -> dict[str, Any]:
        return {"format": FORMAT, "version": VERSION, "unet": self.unet.to_dict(),
                "variant": self.variant.name, "schedule": dict(self.schedule),
                "provenance": dict(self.provenance)}

    @classmethod
    def from_dict(cls, data: Any, source: str = CONFIG_FILE) -> CheckpointConfig:
        """Parse a config.json dict; raises CheckpointError naming `source` on any misfit."""
        if not isinstance(data, dict):
            raise CheckpointError(f"{source}: expected a JSON object")
        if data.get("format") != FORMAT:
            raise CheckpointError(f"{source}: not a matview checkpoint (format {data.get('format')!r}, expected {FORMAT!r})")
        if data.get("version") != VERSION:
            raise CheckpointError(
                f"{source}: checkpoint version {data.get('version')!r}; this matview reads version {VERSION}"
            )
        unknown = sorted(set(data) - _CONFIG_KEYS)
        if unknown:
            raise CheckpointError(f"{source}: unknown keys {unknown}; expected {sorted(_CONFIG_KEYS)}")
        for key in ("unet", "variant"):
            if key not in data:
                raise CheckpointError(f"{source}: missing key {key!r}")
        for key in ("schedule", "provenance"):
            if not isinstance(data.get(key, {}), dict):
                raise CheckpointError(f"{source}: {key!r} must be a JSON object")
        try:
            return cls(
                unet=UNetConfig.from_dict(data["unet"]),
                variant=data["variant"],
                schedule={**default_schedule(), **data.get("schedule", {})},
                provenance=dict(data.get("provenance", {})),
            )
        except (TypeError, ValueError) as error:
            raise CheckpointError(f"{source}: {error}") from None


class MatviewModel(nn.Module):
    """A U-Net plus what it was trained for.

    forward(x (B, 10, H, W) scaled noisy SVBRDF, t (B,) or scalar timesteps in 0…999,
    cond (B or 1, k, H, W) or None) -> (B, 10, H, W) network output (the v-prediction).
    """

    def __init__(self, unet: UNet, variant: Variant | str, *, schedule: dict[str, Any] | None = None,
                 provenance: dict[str, Any] | None = None):
        super().__init__()
        self.unet = unet
        self.variant = variants.get(variant)
        self.schedule = {**default_schedule(), **(schedule or {})}
        self.provenance = dict(provenance or {})
        _ = self.config  # raises if the variant does not fit the U-Net's input channels

    @property
    def config(self) -> CheckpointConfig:
        """What save() writes: the U-Net config, variant, schedule and provenance."""
        return CheckpointConfig(unet=self.unet.config, variant=self.variant,
                                schedule=self.schedule, provenance=self.provenance)

    @property
    def condition_channels(self) -> int:
        return self.variant.condition_channels

    def forward(self, x: torch.Tensor, t: torch.Tensor | float, cond: torch.Tensor | None = None) -> torch.Tensor:
        k = self.condition_channels
        if x.ndim != 4 or x.shape[1] != SVBRDF_CHANNELS:
            raise ValueError(f"{self.variant} model: x must be (B, {SVBRDF_CHANNELS}, H, W), got {tuple(x.shape)}")
        if k == 0:
            if cond is not None:
                raise ValueError("unconditional model: cond must be None")
            return self.unet(x, t)
        if cond is None:
            raise ValueError(f"{self.variant} model needs cond of shape (B, {k}, H, W)")
        if cond.ndim != 4 or cond.shape[1] != k or cond.shape[2:] != x.shape[2:] \
                or cond.shape[0] not in (1, x.shape[0]):
            raise ValueError(
                f"{self.variant} model: cond must be (B or 1, {k}, {x.shape[2]}, {x.shape[3]}) "
                f"for x {tuple(x.shape)}, got {tuple(cond.shape)}"
            )
        cond = cond.to(dtype=x.dtype).expand(x.shape[0], -1, -1, -1)
        return self.unet(torch.cat([x, cond], dim=1), t)

    def extra_repr(self) -> str:
        return f"variant={self.variant.name!r}, condition_channels={self.condition_channels}"


def build(preset: str | UNetConfig = "small", variant: Variant | str = variants.UNCONDITIONAL, **overrides: Any) -> MatviewModel:
    """A freshly initialised model: `preset` (a name in PRESETS or a UNetConfig) with
    in_channels set for `variant` and any UNetConfig field overridden."""
    variant = variants.get(variant)
    k = variant.condition_channels
    if isinstance(preset, str):
        if preset not in PRESETS:
            raise ValueError(f"unknown preset {preset!r}: expected one of {', '.join(PRESETS)}")
        preset = PRESETS[preset]
    config = preset.replace(in_channels=SVBRDF_CHANNELS + k, out_channels=SVBRDF_CHANNELS, **overrides)
    return MatviewModel(UNet(config), variant)


def widen_input(model: MatviewModel, variant: Variant | str) -> MatviewModel:
    """A conditional `variant` made from an unconditional backbone (DESIGN §5): a copy whose
    input conv gains the variant's condition channels with zero weights, so the new model's
    output equals the backbone's whatever the condition holds."""
    variant = variants.get(variant)
    k = variant.condition_channels
    if model.condition_channels != 0:
        raise ValueError(f"widen_input needs an unconditional backbone, got a {model.variant.name!r} model")
    if k == 0:
        raise ValueError("widen_input: the target variant must be conditional")
    config = model.unet.config.replace(in_channels=SVBRDF_CHANNELS + k)
    reference = next(model.parameters())
    with torch.device(reference.device):
        unet = UNet(config).to(reference.dtype)
    state = {name: tensor.detach().clone() for name, tensor in model.unet.state_dict().items()}
    old = state["conv_in.weight"]
    widened = old.new_zeros((old.shape[0], SVBRDF_CHANNELS + k, *old.shape[2:]))
    widened[:, :old.shape[1]] = old
    state["conv_in.weight"] = widened
    unet.load_state_dict(state)
    provenance = {"widened_from": {"variant": model.variant.name, "provenance": dict(model.provenance)},
                  "widened_to": variant.name}
    return MatviewModel(unet, variant, schedule=dict(model.schedule), provenance=provenance)


def read_safetensors(path: str | Path, device: str | torch.device = "cpu") -> dict[str, torch.Tensor]:
    """All tensors of a safetensors file; CheckpointError naming the path if it is missing,
    truncated or corrupt."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: weights file not found")
    try:
        return load_file(str(path), device=str(device))
    except (SafetensorError, OSError, ValueError) as error:
        raise CheckpointError(f"{path}: not a readable safetensors file (truncated or corrupt?): {error}") from None


def save(model: MatviewModel, path: str | Path, *, provenance: dict[str, Any] | None = None) -> Path:
    """Write `model` as the checkpoint folder `path` atomically (a temporary folder beside it,
    then a rename); an existing checkpoint there is replaced, any other non-empty folder is
    refused. `provenance` entries are added to the model's own. Returns the folder."""
    path = Path(path)
    if path.exists() and not _replaceable(path):
        raise CheckpointError(f"{path}: exists and is not a matview checkpoint folder; refusing to replace it")
    config = dataclasses.replace(model.config, provenance={**model.provenance, **(provenance or {})})
    state = {name: tensor.detach().to("cpu").contiguous() for name, tensor in model.unet.state_dict().items()}
    with atomic_path(path, folder=True) as staging:
        save_file(state, str(staging / WEIGHTS_FILE), metadata={"format": "pt", "matview": FORMAT})
        write_text_atomic(staging / CONFIG_FILE, json.dumps(config.to_dict(), indent=2) + "\n")
        with open(staging / WEIGHTS_FILE, "rb") as handle:
            os.fsync(handle.fileno())
    return path


def _replaceable(path: Path) -> bool:
    if not path.is_dir():
        return False
    if not any(path.iterdir()):
        return True
    try:
        return json.loads((path / CONFIG_FILE).read_text()).get("format") == FORMAT
    except (OSError, ValueError, AttributeError):
        return False


def available() -> list[str]:
    """Names of the models embedded in the package (for `load(name)`)."""
    if not EMBEDDED_DIR.is_dir():
        return []
    return sorted(p.name for p in EMBEDDED_DIR.iterdir() if (p / CONFIG_FILE).is_file())


def resolve(path_or_name: str | Path) -> Path:
    """The checkpoint folder for a path or an embedded model name."""
    path = Path(path_or_name)
    if path.is_dir():
        return path
    if isinstance(path_or_name, str) and path_or_name in available():
        return EMBEDDED_DIR / path_or_name
    names = ", ".join(available()) or "none"
    raise FileNotFoundError(f"{path}: no checkpoint folder there and no embedded model of that name (embedded: {names})")


def read_config(path_or_name: str | Path) -> CheckpointConfig:
    """The typed config.json of a checkpoint folder or embedded model."""
    folder = resolve(path_or_name)
    config_path = folder / CONFIG_FILE
    if not config_path.is_file():
        raise FileNotFoundError(f"{config_path}: not found (a matview checkpoint folder holds {CONFIG_FILE} and {WEIGHTS_FILE})")
    try:
        data = json.loads(config_path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise CheckpointError(f"{config_path}: not valid JSON ({error})") from None
    except RecursionError:
        raise CheckpointError(f"{config_path}: not a checkpoint config (JSON nested too deeply)") from None
    return CheckpointConfig.from_dict(data, source=str(config_path))


def load(path_or_name: str | Path, device: str | torch.device | None = None) -> MatviewModel:
    """The model in a checkpoint folder, or the embedded model of that name, in eval mode on
    `device` (default CPU)."""
    folder = resolve(path_or_name)
    config = read_config(folder)
    weights_path = folder / WEIGHTS_FILE
    device = torch.device(device or "cpu")
    tensors = read_safetensors(weights_path, device)
    with torch.device("meta"):
        unet = UNet(config.unet)
    expected = unet.state_dict()
    described = f"the network described in {folder / CONFIG_FILE}"
    missing = sorted(set(expected) - set(tensors))
    extra = sorted(set(tensors) - set(expected))
    if missing or extra:
        raise CheckpointError(
            f"{weights_path}: tensors do not fit {described}: "
            f"missing {missing[:5]}{' …' if len(missing) > 5 else ''} ({len(missing)}), "
            f"unexpected {extra[:5]}{' …' if len(extra) > 5 else ''} ({len(extra)})"
        )
    for key, tensor in expected.items():
        if tensors[key].shape != tensor.shape:
            raise CheckpointError(
                f"{weights_path}: {key} has shape {tuple(tensors[key].shape)}, "
                f"{described} implies {tuple(tensor.shape)}"
            )
        if not tensors[key].is_floating_point():
            raise CheckpointError(f"{weights_path}: {key} has dtype {tensors[key].dtype}, expected floating point")
    unet.load_state_dict({k: v.to(torch.float32) for k, v in tensors.items()}, assign=True)
    model = MatviewModel(unet, config.variant, schedule=config.schedule, provenance=config.provenance)
    return model.eval()
