"""Official MatFusion checkpoints -> matview checkpoints.

The authors released each model twice: as a `UNet2DModel` folder of their diffusers fork
(`config.json` + `diffusion_pytorch_model.safetensors`, `Convnext*Block2D` blocks) and as the
JAX/Flax checkpoint their own notebooks load (`mode.json` + `checkpoint.msgpack`,
`flax_import`), each packed as a `.tar.lz4` (`release`). This module reads the fork's config
into a `UNetConfig`, renames every tensor onto our modules (one to one, same shapes; the flax
parameters are first renamed to the fork's keys), infers the variant and writes a matview
checkpoint. In compat mode the network reproduces the released quirks: swapped attention
heads/tokens (`wrong_heads`) and timesteps fed ×1/1000.

The two formats describe the same network up to two details of the JAX code that the fork
does not copy, and each import reproduces its own: flax's GroupNorm epsilon (1e-6, the fork
1e-5) and flax's GELU (the tanh approximation, the fork's exact). Both give the same tensors.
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


def _release_resolution(value: Any, config: UNetConfig) -> int | None:
    """The replicate size to record: an integer the checkpoint format accepts for `config`."""
    from matview.diffusion.models import MAX_RESOLUTION, MIN_RESOLUTION

    multiple = 2 ** (len(config.widths) - 1) * config.patch_size
    if isinstance(value, int) and not isinstance(value, bool) and MIN_RESOLUTION <= value <= MAX_RESOLUTION \
            and value % multiple == 0:
        return value
    return None


# The resolution the reference's JAX model is built and evaluated at (`Model(256, mode)`,
# `Model.from_checkpoint(..., resolution=256)`, the datasets' `resolution: 256`); mode.json has none.
JAX_RESOLUTION = 256


def read_release_checkpoint(found, *, compat: bool | None = None) -> tuple[UNetConfig, dict[str, torch.Tensor], dict[str, Any]]:
    """(our config, our state dict, facts) of a checkpoint `release.opened` found.

    facts: "format", "declared" (the Variant the checkpoint's own config states, JAX only),
    "resolution" and format details for the provenance."""
    from matview.diffusion import flax_import
    from matview.diffusion.network import UNet

    if found.format == "diffusers":
        config, official_config, state = read_official(found.folder, compat=compat)
        return config, state, {
            "format": "diffusers", "declared": None,
            "resolution": _release_resolution(official_config.get("sample_size"), config),
            "diffusers_version": official_config.get("_diffusers_version"),
            "wrong_heads": bool(official_config.get("wrong_heads", False)),
        }
    if found.format != "jax":
        raise ValueError(f"{found.folder}: not an official checkpoint ({found.format})")
    mode_path = found.folder / flax_import.MODE_FILE
    checkpoint_path = found.folder / flax_import.CHECKPOINT_FILE
    mode = flax_import.read_mode(mode_path)
    config = flax_import.unet_config_from_mode(mode, compat=compat, source=str(mode_path))
    declared = flax_import.variant_from_mode(mode, source=str(mode_path))
    flat, facts = flax_import.read_flax_params(checkpoint_path)
    official = flax_import.official_state_dict(flat, source=str(checkpoint_path))
    with torch.device("meta"):
        shapes = {k: v.shape for k, v in UNet(config).state_dict().items()}
    state = convert_state_dict(official, shapes, len(config.widths), source=str(checkpoint_path))
    return config, state, {
        "format": "jax", "declared": declared, "resolution": _release_resolution(JAX_RESOLUTION, config),
        "mode": mode.get("name"), "inputs": list(mode.get("inputs", [])), "params_tree": facts["tree"],
        "step": facts.get("step"), "wrong_heads": bool(mode["noise_model"].get("wrong_heads", False)),
    }


def resolve_variant(config: UNetConfig, *, declared: Variant | None, named: Variant | None,
                    requested: Variant | None, source: str) -> tuple[Variant, str]:
    """(the variant, what said so) of an official checkpoint.

    declared: what the checkpoint's own config says (the JAX mode's inputs); named: what the
    release's file name says (`flash_v1_…`); requested: --variant. The checkpoint's config
    decides where it speaks; a request or a name that contradicts it, or the network's input
    width, is an error (a wrong-variant checkpoint). Otherwise the request, then the name, then
    the input width (16 channels: colocated, the released flash model)."""
    condition = config.in_channels - config.out_channels
    fitting = [v for v in variants.VARIANTS.values() if v.condition_channels == condition]
    if not fitting:
        widths = sorted({config.out_channels + v.condition_channels for v in variants.VARIANTS.values()})
        raise ValueError(f"{source}: in_channels={config.in_channels} matches no matview variant "
                         f"({', '.join(map(str, widths))} input channels)")

    def describe(variant: Variant) -> str:
        return f"a {variant.name} model ({variant.condition_channels} condition channels)"

    if declared is not None:
        if declared.condition_channels != condition:
            raise ValueError(f"{source}: its inputs make it {describe(declared)} but the network takes "
                             f"{condition} condition channels")
        inputs = list(declared.reference_inputs)
        if requested is not None and requested != declared:
            raise ValueError(f"{source}: wrong variant: the checkpoint is {describe(declared)} (its mode's inputs "
                             f"{inputs}), not a {requested.name} model as --variant says; drop --variant or "
                             f"import a {requested.name} release")
        if named is not None and named != declared and requested is None:
            raise ValueError(f"{source}: wrong variant: the release's file name says {named.name} but its mode.json "
                             f"makes it {describe(declared)} (inputs {inputs}); pass --variant {declared.name} to "
                             "import it as its mode says")
        return declared, "the checkpoint's mode.json"
    if requested is not None and named is not None and requested != named:
        raise ValueError(f"{source}: wrong variant: the release's file name says {named.name} but --variant says "
                         f"{requested.name}; rename the file or drop --variant")
    for candidate, who in ((requested, "--variant"), (named, "the release's file name")):
        if candidate is None:
            continue
        if candidate.condition_channels != condition:
            raise ValueError(
                f"{source}: wrong variant: {who} says {candidate.name}, but the network takes {condition} condition "
                f"channels (in_channels={config.in_channels}), so it is not {describe(candidate)}; "
                f"it fits {' or '.join(v.name for v in fitting)}"
            )
        return candidate, who
    return fitting[0], f"the input width ({config.in_channels} channels)"


def import_weights(src: str | Path, dest: str | Path, *, compat: bool | None = None,
                   variant: Variant | str | None = None, staging: str | Path | None = None) -> Path:
    """Convert the official checkpoint `src` into the matview checkpoint folder `dest`.

    src: a release file as downloaded (`flash_v1_jax.tar.lz4`, `…_diffusers.tar.lz4`,
    `.tar.gz`, `.tar`) or the folder it unpacks to (either format, found inside), or a matview
    checkpoint folder (copied). An archive is streamed into a temporary folder under `staging`
    (default: beside `dest`). variant: None infers it (`resolve_variant`: the JAX mode's inputs,
    else the release's name, else the input width). The provenance records the format, the
    archive's name and sha256, the variant's source and the resolution (the diffusers config's
    sample_size; 256 for the JAX release, the reference's).
    """
    from matview.diffusion import release
    from matview.diffusion.models import MatviewModel, compat_schedule, load, save
    from matview.diffusion.network import UNet

    dest = Path(dest)
    requested = None if variant is None else variants.get(variant)
    named = variants.from_release_name(Path(src).name)
    with release.opened(src, staging=dest.parent if staging is None else staging) as found:
        if found.format == "matview":
            model = load(found.folder)
            if requested is not None and requested != model.variant:
                raise ValueError(f"{found.folder}: wrong variant: the checkpoint is a {model.variant.name} model, "
                                 f"not {requested.name}")
            return save(model, dest, provenance={"installed_from": str(found.source.resolve())})
        source = f"{found.source}" + ("" if found.member == "." else f" ({found.member})")
        config, state, facts = read_release_checkpoint(found, compat=compat)
        chosen, said_by = resolve_variant(config, declared=facts["declared"], named=named, requested=requested,
                                          source=source)
        with torch.device("meta"):
            unet = UNet(config)
        unet.load_state_dict(state, assign=True)
        model = MatviewModel(unet, chosen, schedule=compat_schedule())
        provenance = {
            "source": ("official MatFusion checkpoint (diffusers-fork UNet2DModel)" if facts["format"] == "diffusers"
                       else "official MatFusion checkpoint (JAX/Flax mode.json + checkpoint.msgpack)"),
            "format": facts["format"],
            "source_path": str(found.source.resolve()),
            "archive": found.source.name if found.sha256 else None,
            "archive_sha256": found.sha256,
            "weights_sha256": None if found.sha256 else release.file_sha256(found.folder / (
                release.DIFFUSERS_WEIGHTS if facts["format"] == "diffusers" else release.JAX_CHECKPOINT)),
            "member": found.member,
            "variant_from": said_by,
            "wrong_heads": facts["wrong_heads"],
            "compat_swapped_heads": config.compat_swapped_heads,
            "timestep_scale": config.timestep_scale,
        }
        for key in ("diffusers_version", "mode", "inputs", "params_tree", "step"):
            if key in facts:
                provenance[key] = facts[key]
        if facts["resolution"] is not None:
            provenance["resolution"] = facts["resolution"]
        return save(model, dest, provenance=provenance)
