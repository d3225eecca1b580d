"""The matview checkpoint format: config.json (typed as `CheckpointConfig`, every field
checked) beside model.safetensors (no pickles). `matview.diffusion.models` builds, saves and
loads models in it and keeps the registry of the embedded ones."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file

from matview.core import variants
from matview.core.io import MaterialError
from matview.core.variants import Variant
from matview.diffusion.network import UNetConfig
from matview.diffusion.schedule import sampling_mode

FORMAT = "matview-checkpoint"
VERSION = 1
CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"
SVBRDF_CHANNELS = 10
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
