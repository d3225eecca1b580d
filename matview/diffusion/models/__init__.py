"""Model checkpoints: build, save, load and widen matview models.

A checkpoint is a folder `NAME/` holding `config.json` and `model.safetensors` (no pickles):

    {"format": "matview-checkpoint", "version": 1,
     "unet": {...UNetConfig...},
     "variant": NAME (one of `matview.core.variants.NAMES`),
     "schedule": {"name": "linear", "zero_snr": bool, "sampler_compat": None | "jax" | ..., ...},
     "provenance": {...}}

The format itself (config.json's fields and checks, reading safetensors) lives in
`checkpoint_format.py`; this module builds, saves, loads and widens models, and keeps the
registry of the models embedded in the package (`embedded/<name>/`, listed by `available()`,
found by `load(name)`); `installed.py` keeps the models a user imported, by name, in a per-user
folder (`load(name)` finds those too; `model_names()` lists both). A variant with k condition channels has a U-Net of 10 + k inputs,
fed `[x (10), cond (k)]` along channels like the reference.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import save_file
from torch import nn

from matview.core import variants
from matview.core.variants import Variant
from matview.diffusion.network import PRESETS, UNet, UNetConfig
from matview.core.io import atomic_path, write_text_atomic
from matview.diffusion.models.checkpoint_format import (  # noqa: F401  (the format's names are this package's API too)
    CONFIG_FILE, FORMAT, MAX_PROVENANCE_DEPTH, MAX_RESOLUTION, MIN_RESOLUTION, SVBRDF_CHANNELS, VERSION, WEIGHTS_FILE,
    CheckpointConfig, CheckpointError, compat_schedule, default_schedule, read_safetensors, recorded_resolution,
)

EMBEDDED_DIR = Path(__file__).resolve().parent / "embedded"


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
    except (OSError, ValueError, AttributeError, RecursionError):
        return False


def available() -> list[str]:
    """Names of the models embedded in the package (for `load(name)`)."""
    if not EMBEDDED_DIR.is_dir():
        return []
    return sorted(p.name for p in EMBEDDED_DIR.iterdir() if (p / CONFIG_FILE).is_file())


def resolve(path_or_name: str | Path) -> Path:
    """The checkpoint folder for a path, an embedded model name or an installed model name
    (`installed.py`: `matview import-weights` / `matview models add`), in that order."""
    from matview.diffusion.models import installed

    path = Path(path_or_name)
    if path.is_dir():
        return path
    if isinstance(path_or_name, str) and path_or_name in available():
        return EMBEDDED_DIR / path_or_name
    if isinstance(path_or_name, str):
        found = installed.path_of(path_or_name)
        if found is not None:
            return found
    names = ", ".join(available()) or "none"
    mine = ", ".join(installed.installed()) or "none"
    raise FileNotFoundError(f"{path}: no checkpoint folder there and no embedded model of that name (embedded: {names}) "
                            f"nor an installed one (installed: {mine}, in {installed.models_dir()}; "
                            "`matview import-weights ARCHIVE` installs a released model)")


def model_names() -> list[str]:
    """Every model a name finds: the embedded ones, then the installed ones."""
    from matview.diffusion.models import installed

    return available() + [name for name in installed.installed() if name not in available()]


def read_config(path_or_name: str | Path) -> CheckpointConfig:
    """The typed config.json of a checkpoint folder or embedded model."""
    folder = resolve(path_or_name)
    config_path = folder / CONFIG_FILE
    if not config_path.is_file():
        raise FileNotFoundError(f"{config_path}: not found (a matview checkpoint folder holds {CONFIG_FILE} and {WEIGHTS_FILE})")
    return CheckpointConfig.from_dict(read_config_json(config_path), source=str(config_path))


MAX_CONFIG_DIGITS = 100  # no config field takes an integer of more digits


class _TooManyDigits(ValueError):
    pass


def _config_int(text: str) -> int:
    if len(text.lstrip("-")) > MAX_CONFIG_DIGITS:
        raise _TooManyDigits(len(text.lstrip("-")))
    return int(text)


def read_config_json(config_path: Path):
    """The parsed JSON of a config file (matview's or an official checkpoint's): CheckpointError
    naming the file for bytes that are not UTF-8 JSON, JSON nested too deeply to parse or an
    integer of more than `MAX_CONFIG_DIGITS` digits (Python refuses to read past 4300)."""
    try:
        return json.loads(config_path.read_text(encoding="utf-8"), parse_int=_config_int)
    except _TooManyDigits as error:
        raise CheckpointError(f"{config_path}: not a checkpoint config (an integer of more than {MAX_CONFIG_DIGITS} "
                              f"digits: {error.args[0]})") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise CheckpointError(f"{config_path}: not valid JSON ({error})") from None
    except RecursionError:
        raise CheckpointError(f"{config_path}: not a checkpoint config (JSON nested too deeply)") from None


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
