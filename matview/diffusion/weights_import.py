"""Official MatFusion checkpoints in the diffusers-fork format -> matview checkpoints.

The authors released their PyTorch weights as a `UNet2DModel` folder of their diffusers fork
(`config.json` + `diffusion_pytorch_model.safetensors`, `Convnext*Block2D` blocks). This module
reads that config into a `UNetConfig`, renames every tensor onto our modules (one to one, same
shapes), and writes a matview checkpoint. In compat mode the network reproduces the released
quirks: swapped attention heads/tokens (`wrong_heads` in the config) and timesteps fed ×1/1000.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import torch

from matview.core import variants
from matview.core.variants import Variant
from matview.diffusion.network import COMPAT_TIMESTEP_SCALE, UNetConfig

CONFIG_FILE = "config.json"
WEIGHTS_FILE = "diffusion_pytorch_model.safetensors"

_DOWN_TYPES = {"ConvnextDownBlock2D": False, "ConvnextAttnDownBlock2D": True}
_UP_TYPES = {"ConvnextUpBlock2D": False, "ConvnextAttnUpBlock2D": True}
# Settings our network implements in exactly one way: key -> the value it must have.
_FIXED = {
    "_class_name": "UNet2DModel",
    "center_input_sample": False,
    "time_embedding_type": "positional",
    "flip_sin_to_cos": False,
    "freq_shift": 0,
    "mid_block_type": "ConvnextMidBlock2D",
    "downsample_type": "conv",
    "upsample_type": "conv",
    "class_embed_type": None,
    "num_class_embeds": None,
    "resnet_time_scale_shift": "default",
    "mid_block_scale_factor": 1,
}
# Keys of the fork's config that carry no information for us.
_IGNORED = {"_diffusers_version", "sample_size", "_name_or_path"}
_USED = {
    "in_channels", "out_channels", "block_out_channels", "down_block_types", "up_block_types",
    "layers_per_block", "add_attention", "attention_head_dim", "norm_num_groups", "norm_eps",
    "act_fn", "mid_act_fn", "convnext_channels_mult", "convnext_time_embedding_activation",
    "downsample_padding", "wrong_heads", "timestep_mult",
}


def unet_config_from_diffusers(config: dict[str, Any], *, compat: bool | None = None,
                               source: str = CONFIG_FILE) -> UNetConfig:
    """Our `UNetConfig` for the fork's `UNet2DModel` config dict.

    compat: None follows the config's `wrong_heads`; True/False forces swapped-head
    (released behaviour) or spatial attention. The network time scale is the config's
    `timestep_mult` when present, else 1/1000 (the released models; DESIGN §5).
    Raises ValueError naming `source` and the key when the config does not fit our network.
    """

    def fail(message: str) -> ValueError:
        return ValueError(f"{source}: {message}")

    unknown = sorted(set(config) - set(_FIXED) - _IGNORED - _USED)
    if unknown:
        raise fail(f"unknown keys {unknown}; matview cannot tell whether they change the network")
    for key, expected in _FIXED.items():
        if key in config and config[key] != expected:
            raise fail(f"{key}={config[key]!r} is not supported (matview implements {expected!r})")
    for key in ("in_channels", "out_channels", "block_out_channels", "down_block_types",
                "up_block_types", "layers_per_block"):
        if key not in config:
            raise fail(f"missing key {key!r}")

    # Types are checked, never coerced (bool("false") is True): the values go to UNetConfig as they
    # are, which checks them as it checks a matview config.json (capture's checks).
    for key in ("block_out_channels", "down_block_types", "up_block_types"):
        if not isinstance(config[key], list):
            raise fail(f"{key}={config[key]!r} must be a list")
    for key in ("down_block_types", "up_block_types"):
        if not all(isinstance(name, str) for name in config[key]):
            raise fail(f"{key}={config[key]!r} must be a list of block type names")
    for key in ("in_channels", "out_channels", "layers_per_block"):
        if isinstance(config[key], bool) or not isinstance(config[key], int):
            raise fail(f"{key}={config[key]!r} must be an integer")
    if not config["block_out_channels"] or not all(
            isinstance(width, int) and not isinstance(width, bool) for width in config["block_out_channels"]):
        raise fail(f"block_out_channels={config['block_out_channels']!r} must be a list of integers")
    for key in ("wrong_heads", "add_attention", "convnext_time_embedding_activation"):
        if key in config and not isinstance(config[key], bool):
            raise fail(f"{key}={config[key]!r} must be true or false")
    widths = list(config["block_out_channels"])
    down_types = list(config["down_block_types"])
    up_types = list(config["up_block_types"])
    if len(down_types) != len(widths) or len(up_types) != len(widths):
        raise fail(
            f"{len(widths)} block_out_channels but {len(down_types)} down_block_types and "
            f"{len(up_types)} up_block_types"
        )
    for kind, types, table in (("down", down_types, _DOWN_TYPES), ("up", up_types, _UP_TYPES)):
        for block_type in types:
            if block_type not in table:
                raise fail(
                    f"unknown {kind} block type {block_type!r}; matview maps {sorted(table)}"
                )
    attention_down = [i for i, name in enumerate(down_types) if _DOWN_TYPES[name]]
    attention_up = sorted(len(widths) - 1 - k for k, name in enumerate(up_types) if _UP_TYPES[name])
    if attention_down != attention_up:
        raise fail(
            f"attention in down levels {attention_down} but up levels {attention_up}; "
            "matview's U-Net uses the same attention levels on both paths"
        )
    wrong_heads = config.get("wrong_heads", False)
    layers = config["layers_per_block"]
    try:
        return UNetConfig(
            in_channels=config["in_channels"],
            out_channels=config["out_channels"],
            widths=tuple(widths),
            blocks_down=layers,
            blocks_up=layers + 1,
            attention_levels=tuple(attention_down),
            attention_heads=None,
            attention_head_dim=config.get("attention_head_dim", 8),
            mid_attention=config.get("add_attention", True),
            block="convnext",
            norm_groups=config.get("norm_num_groups", 32),
            norm_eps=config.get("norm_eps", 1e-5),
            # UNet2DModel's positional embedding: block_out_channels[0] sinusoid channels,
            # a 4× wider MLP.
            time_channels=widths[0],
            time_embed_dim=4 * widths[0],
            block_time_activation=config.get("convnext_time_embedding_activation", False),
            convnext_mult=config.get("convnext_channels_mult", 4),
            activation=config.get("act_fn", "silu"),
            mid_activation=config.get("mid_act_fn"),
            downsample_padding=config.get("downsample_padding", 1),
            compat_swapped_heads=wrong_heads if compat is None else bool(compat),
            timestep_scale=config.get("timestep_mult", COMPAT_TIMESTEP_SCALE),
        )
    except (ValueError, TypeError) as error:
        raise fail(str(error)) from None


_PATTERNS = [
    (r"conv_in\.(weight|bias)", "conv_in.{0}"),
    (r"time_embedding\.linear_([12])\.(weight|bias)", "time_embed.fc{0}.{1}"),
    (r"down_blocks\.(\d+)\.resnets\.(\d+)\.(\w+)\.(weight|bias)", "down.{0}.blocks.{1}.{2}.{3}"),
    (r"down_blocks\.(\d+)\.attentions\.(\d+)\.(\w+)\.(weight|bias)", "down.{0}.attentions.{1}.{2}.{3}"),
    (r"down_blocks\.(\d+)\.attentions\.(\d+)\.to_out\.0\.(weight|bias)", "down.{0}.attentions.{1}.to_out.{2}"),
    (r"down_blocks\.(\d+)\.downsamplers\.0\.conv\.(weight|bias)", "down.{0}.resample.conv.{1}"),
    (r"mid_block\.resnets\.([01])\.(\w+)\.(weight|bias)", "mid.block_{0}.{1}.{2}"),
    (r"mid_block\.attentions\.0\.(\w+)\.(weight|bias)", "mid.attention.{0}.{1}"),
    (r"mid_block\.attentions\.0\.to_out\.0\.(weight|bias)", "mid.attention.to_out.{0}"),
    (r"up_blocks\.(\d+)\.resnets\.(\d+)\.(\w+)\.(weight|bias)", "up.{0}.blocks.{1}.{2}.{3}"),
    (r"up_blocks\.(\d+)\.attentions\.(\d+)\.(\w+)\.(weight|bias)", "up.{0}.attentions.{1}.{2}.{3}"),
    (r"up_blocks\.(\d+)\.attentions\.(\d+)\.to_out\.0\.(weight|bias)", "up.{0}.attentions.{1}.to_out.{2}"),
    (r"up_blocks\.(\d+)\.upsamplers\.0\.conv\.(weight|bias)", "up.{0}.resample.conv.{1}"),
    (r"conv_norm_out\.(weight|bias)", "norm_out.{0}"),
    (r"conv_out\.(weight|bias)", "conv_out.{0}"),
]
_BLOCK_PARTS = {"conv1": "depthwise", "time_emb_proj": "time_proj", "norm1": "norm",
                "conv2": "expand", "conv3": "project", "conv_shortcut": "shortcut"}
_ATTENTION_PARTS = {"group_norm": "norm", "to_q": "to_q", "to_k": "to_k", "to_v": "to_v"}


def matview_key(official: str, levels: int) -> str:
    """Our state-dict key for an official one (`levels` = len(block_out_channels)).

    The fork numbers up blocks from the bottom (up_blocks.0 is the lowest resolution); ours
    are numbered by level like the encoder, so up_blocks.k is up.(levels-1-k).
    """
    for pattern, template in _PATTERNS:
        match = re.fullmatch(pattern, official)
        if not match:
            continue
        parts = list(match.groups())
        if "resnets" in pattern:
            table, index = _BLOCK_PARTS, len(parts) - 2
        elif "attentions" in pattern and "to_out" not in pattern:
            table, index = _ATTENTION_PARTS, len(parts) - 2
        else:
            table, index = None, None
        if table is not None:
            if parts[index] not in table:
                break
            parts[index] = table[parts[index]]
        if pattern.startswith("mid_block\\.resnets"):
            parts[0] = str(int(parts[0]) + 1)
        if pattern.startswith("up_blocks"):
            parts[0] = str(levels - 1 - int(parts[0]))
        return template.format(*parts)
    raise ValueError(f"unknown key {official!r} in the official checkpoint")


def convert_state_dict(official: dict[str, torch.Tensor], expected: dict[str, torch.Size | torch.Tensor],
                       levels: int, source: str = WEIGHTS_FILE) -> dict[str, torch.Tensor]:
    """Rename official tensors onto our keys and check they cover `expected` one to one with
    the same shapes (`expected`: our state dict, or key -> shape)."""
    converted: dict[str, torch.Tensor] = {}
    for key, tensor in official.items():
        try:
            ours = matview_key(key, levels)
        except ValueError as error:
            raise ValueError(f"{source}: {error}") from None
        if ours in converted:
            raise ValueError(f"{source}: two official keys map onto {ours!r}")
        converted[ours] = tensor
    expected_shapes = {k: tuple(v.shape if isinstance(v, torch.Tensor) else v) for k, v in expected.items()}
    missing = sorted(set(expected_shapes) - set(converted))
    extra = sorted(set(converted) - set(expected_shapes))
    if missing:
        raise ValueError(f"{source}: missing {len(missing)} tensors the config implies, e.g. {missing[:5]}")
    if extra:
        raise ValueError(f"{source}: {len(extra)} tensors the config does not imply, e.g. {extra[:5]}")
    for key, shape in expected_shapes.items():
        if tuple(converted[key].shape) != shape:
            raise ValueError(
                f"{source}: tensor for {key!r} has shape {tuple(converted[key].shape)}, "
                f"the config implies {shape}"
            )
    return converted


def read_official(src: str | Path, *, compat: bool | None = None) -> tuple[UNetConfig, dict[str, Any], dict[str, torch.Tensor]]:
    """(our config, the fork's config dict, our state dict) of an official checkpoint folder."""
    from matview.diffusion.network import UNet
    from matview.diffusion.models import read_config_json, read_safetensors

    src = Path(src)
    config_path, weights_path = src / CONFIG_FILE, src / WEIGHTS_FILE
    for path in (config_path, weights_path):
        if not path.is_file():
            raise FileNotFoundError(f"{path}: not found (an official checkpoint folder holds {CONFIG_FILE} and {WEIGHTS_FILE})")
    official_config = read_config_json(config_path)  # capture's reading: named errors, nesting refused
    if not isinstance(official_config, dict):
        raise ValueError(f"{config_path}: expected a JSON object")
    config = unet_config_from_diffusers(official_config, compat=compat, source=str(config_path))
    with torch.device("meta"):
        shapes = {k: v.shape for k, v in UNet(config).state_dict().items()}
    tensors = read_safetensors(weights_path)
    state = convert_state_dict(tensors, shapes, len(config.widths), source=str(weights_path))
    return config, official_config, state


# The released models by condition width; 6 channels is the flash model (colocated, not flash/no-flash).
VARIANT_BY_CONDITION = {v.condition_channels: v for v in (variants.UNCONDITIONAL, variants.NATURAL, variants.COLOCATED)}


def import_weights(src: str | Path, dest: str | Path, *, compat: bool | None = None,
                   variant: Variant | str | None = None) -> Path:
    """Convert the official checkpoint folder `src` into the matview checkpoint `dest`.

    variant: None infers it from the input width (10 unconditional, 13 natural, 16 colocated,
    which is the released flash model; pass "flash-no-flash" for a flash/no-flash model).
    """
    from matview.diffusion.network import UNet
    from matview.diffusion.models import MatviewModel, compat_schedule, save

    config, official_config, state = read_official(src, compat=compat)
    condition = config.in_channels - config.out_channels
    if variant is None:
        if condition not in VARIANT_BY_CONDITION:
            raise ValueError(
                f"{Path(src) / CONFIG_FILE}: in_channels={config.in_channels} matches no matview "
                "variant (10, 13 or 16 input channels)"
            )
        variant = VARIANT_BY_CONDITION[condition]
    unet = UNet(config)
    unet.load_state_dict(state)
    model = MatviewModel(unet, variant, schedule=compat_schedule())
    provenance = {
        "source": "official MatFusion checkpoint (diffusers-fork UNet2DModel)",
        "source_path": str(Path(src).resolve()),
        "diffusers_version": official_config.get("_diffusers_version"),
        "wrong_heads": bool(official_config.get("wrong_heads", False)),
        "compat_swapped_heads": config.compat_swapped_heads,
        "timestep_scale": config.timestep_scale,
    }
    return save(model, dest, provenance=provenance)
