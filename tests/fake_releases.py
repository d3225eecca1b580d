"""Tiny fake MatFusion releases in both official formats, built here (never downloaded).

Written from the format facts (the reference's `scripts/convert_to_diffusers.py`,
`matfusion_jax/net/resnet.py`, `net/mine.py`, `model.py`, `config.py` and flax's
`serialization.py`), in the direction opposite to matview's importer: the diffusers fork's
state dict (key names and shapes of `UNet2DModel` with `Convnext*Block2D` blocks, checked
against the fixtures' key lists) is turned into the flax parameter tree of `MyNoiseModel` and
serialised the way `flax.serialization.msgpack_serialize` does.
"""

from __future__ import annotations

import io
import json
import tarfile
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import torch

# A network both formats can hold: the JAX code fixes 32 norm groups, a 128-channel timestep
# sinusoid and a 512-wide time MLP, which the fork builds from block_out_channels[0] (x4).
TINY_FEATURES = [128, 128]
TINY_LAYERS = 1


def diffusers_config(in_channels: int = 16, features: list[int] = TINY_FEATURES, layers: int = TINY_LAYERS,
                     attention: list[int] | None = None) -> dict[str, Any]:
    """The fork's config.json as the authors' converter writes it for a CONVNEXT_V1 mode
    (attention on the two levels above the lowest, `use_self_attn`)."""
    levels = len(features)
    attention = [i for i in range(levels) if i in range(levels)[-3:-1]] if attention is None else attention
    return {
        "_class_name": "UNet2DModel", "_diffusers_version": "0.20.0.dev0", "act_fn": "silu", "add_attention": True,
        "attention_head_dim": 8, "block_out_channels": list(features), "center_input_sample": False,
        "class_embed_type": None, "convnext_channels_mult": 4, "convnext_time_embedding_activation": False,
        "down_block_types": ["ConvnextAttnDownBlock2D" if i in attention else "ConvnextDownBlock2D" for i in range(levels)],
        "downsample_padding": 0, "downsample_type": "conv", "flip_sin_to_cos": False, "freq_shift": 0,
        "in_channels": in_channels, "layers_per_block": layers, "mid_act_fn": "gelu", "mid_block_scale_factor": 1,
        "mid_block_type": "ConvnextMidBlock2D", "norm_eps": 1e-05, "norm_num_groups": 32, "num_class_embeds": None,
        "out_channels": 10, "resnet_time_scale_shift": "default", "sample_size": 256, "time_embedding_type": "positional",
        "up_block_types": ["ConvnextAttnUpBlock2D" if i in attention else "ConvnextUpBlock2D" for i in reversed(range(levels))],
        "upsample_type": "conv", "wrong_heads": True,
    }


def jax_mode(inputs: list[str], name: str, features: list[int] = TINY_FEATURES, layers: int = TINY_LAYERS) -> dict[str, Any]:
    """A mode.json as `config.py` builds a CONVNEXT_V1 direct-conditioning mode (input widths:
    3 per image name)."""
    count = 3 * len(inputs)
    return {
        "svbrdf_geo": "normals", "lr": 2e-05, "lr_warmup": 10000, "batch_size": 32, "use_ema": True,
        "ema_decay": 0.9999, "ema_warmup": 0.9999, "timestep_mult": 0.001,
        "noise_model": {"block": "convnext", "inputs": count, "channels": 10, "cond_mlp_inputs": 128,
                        "mid_activation": "gelu", "wrong_heads": True, "cond_activation": False,
                        "features": list(features), "layers_per": layers},
        "control_model": None, "opt": "adamw", "timestep_channels": 128,
        "condition": "direct" if inputs else "none", "inputs": list(inputs), "input_channels": count,
        "channels": 10, "zero_snr": True, "name": name,
    }


def diffusers_shapes(config: dict[str, Any]) -> dict[str, tuple[int, ...]]:
    """Every state-dict key of the fork's UNet2DModel for `config`, with its shape, in
    state-dict order."""
    widths = config["block_out_channels"]
    levels, layers = len(widths), config["layers_per_block"]
    embed, mult = 4 * widths[0], config.get("convnext_channels_mult", 4)
    shapes: dict[str, tuple[int, ...]] = {}

    def conv(name, out, inp, k, groups=1):
        shapes[f"{name}.weight"] = (out, inp // groups, k, k)
        shapes[f"{name}.bias"] = (out,)

    def linear(name, out, inp):
        shapes[f"{name}.weight"] = (out, inp)
        shapes[f"{name}.bias"] = (out,)

    def norm(name, channels):
        shapes[f"{name}.weight"] = (channels,)
        shapes[f"{name}.bias"] = (channels,)

    def block(name, inp, out):
        conv(f"{name}.conv1", inp, inp, 7, groups=inp)
        linear(f"{name}.time_emb_proj", inp, embed)
        norm(f"{name}.norm1", inp)
        conv(f"{name}.conv2", out * mult, inp, 1)
        conv(f"{name}.conv3", out, out * mult, 1)
        if inp != out:
            conv(f"{name}.conv_shortcut", out, inp, 1)

    def attention(name, channels):
        norm(f"{name}.group_norm", channels)
        for part in ("to_q", "to_k", "to_v", "to_out.0"):
            linear(f"{name}.{part}", channels, channels)

    conv("conv_in", widths[0], config["in_channels"], 3)
    linear("time_embedding.linear_1", embed, widths[0])
    linear("time_embedding.linear_2", embed, embed)
    for i, kind in enumerate(config["down_block_types"]):
        for j in range(layers):
            block(f"down_blocks.{i}.resnets.{j}", widths[i - 1] if j == 0 and i > 0 else widths[i], widths[i])
        if "Attn" in kind:
            for j in range(layers):
                attention(f"down_blocks.{i}.attentions.{j}", widths[i])
        if i < levels - 1:
            conv(f"down_blocks.{i}.downsamplers.0.conv", widths[i], widths[i], 3)
    for k, kind in enumerate(config["up_block_types"]):
        level = levels - 1 - k
        previous = widths[-1] if k == 0 else widths[level + 1]
        skip_last = widths[max(level - 1, 0)]
        for j in range(layers + 1):
            inp = (previous if j == 0 else widths[level]) + (skip_last if j == layers else widths[level])
            block(f"up_blocks.{k}.resnets.{j}", inp, widths[level])
        if "Attn" in kind:
            for j in range(layers + 1):
                attention(f"up_blocks.{k}.attentions.{j}", widths[level])
        if k < levels - 1:
            conv(f"up_blocks.{k}.upsamplers.0.conv", widths[level], widths[level], 3)
    block("mid_block.resnets.0", widths[-1], widths[-1])
    attention("mid_block.attentions.0", widths[-1])
    block("mid_block.resnets.1", widths[-1], widths[-1])
    norm("conv_norm_out", widths[0])
    conv("conv_out", config["out_channels"], widths[0], 3)
    return shapes


def random_tensors(shapes: dict[str, tuple[int, ...]], seed: int) -> dict[str, torch.Tensor]:
    """Random weights of a plausible scale (norm scales near 1) for `shapes`."""
    generator = torch.Generator().manual_seed(seed)
    tensors = {}
    for name, shape in shapes.items():
        fan_in = max(1, int(np.prod(shape[1:]))) if len(shape) > 1 else 1
        value = torch.randn(shape, generator=generator) / fan_in ** 0.5
        if name.endswith("weight") and len(shape) == 1:
            value = 1 + 0.1 * value
        elif len(shape) == 1:
            value = 0.1 * value
        tensors[name] = value
    return tensors


_BLOCK = {"conv1": "conv_1", "time_emb_proj": "conv_extra", "norm1": "norm_1", "conv2": "conv_2", "conv3": "conv_3",
          "conv_shortcut": "conv_shortcut"}
_ATTENTION = {"group_norm": "group_norm", "to_q": "query", "to_k": "key", "to_v": "value", "to_out.0": "proj_attn"}


def _flax_location(key: str) -> tuple[list[str], str]:
    """(module path, diffusers part) of a fork key in the flax tree."""
    parts = key.split(".")
    body, leaf = parts[:-1], parts[-1]
    joined = ".".join(body)
    if body[0] == "time_embedding":
        return [body[1]], joined
    if joined == "conv_in":
        return ["down_blocks", "conv_in"], joined
    if joined in ("conv_norm_out", "conv_out"):
        return ["up_blocks", joined], joined
    if body[0] == "mid_block":
        module = {"resnets.0": "resnet_1", "resnets.1": "resnet_2", "attentions.0": "attention_1"}[".".join(body[1:3])]
        part = ".".join(body[3:])
        return ["mid_block", module, (_BLOCK if module.startswith("resnet") else _ATTENTION)[part]], part
    side, level, kind = body[0], int(body[1]), body[2]
    if kind in ("downsamplers", "upsamplers"):
        return [side, f"{kind[:-2]}_{level + 1}", "conv"], "conv"
    block, part = int(body[3]), ".".join(body[4:])
    if kind == "resnets":
        return [side, f"resnet_{level + 1}_{block + 1}", _BLOCK[part]], part
    return [side, f"attention_{level + 1}_{block + 1}", _ATTENTION[part]], part


def flax_tree(tensors: dict[str, torch.Tensor]) -> dict[str, Any]:
    """The flax parameter tree (nested dicts of float32 numpy arrays, flax layouts) holding the
    fork's `tensors`: conv kernels (kh, kw, in, out), dense kernels (in, out), the time
    projection as a 1x1 conv kernel, norms as `scale`."""
    tree: dict[str, Any] = {}
    for key, tensor in tensors.items():
        path, part = _flax_location(key)
        value = tensor.detach().numpy().astype(np.float32)
        leaf = key.rsplit(".", 1)[1]
        if leaf == "weight" and value.ndim == 1:
            leaf = "scale"
        elif leaf == "weight":
            leaf = "kernel"
            if part == "time_emb_proj":
                value = value.T[None, None]
            elif value.ndim == 2:
                value = value.T
            else:
                value = value.transpose(2, 3, 1, 0)
        node = tree
        for name in path:
            node = node.setdefault(name, {})
        node[leaf] = np.ascontiguousarray(value)
    return tree


def _ext(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        payload = msgpack.packb((value.shape, value.dtype.name, value.tobytes("C")), use_bin_type=True)
        return msgpack.ExtType(1, payload)
    raise TypeError(f"cannot serialise {type(value).__name__}")


def flax_msgpack(state: dict[str, Any]) -> bytes:
    """`state` serialised as flax's msgpack_serialize does (arrays as extension type 1)."""
    return msgpack.packb(state, default=_ext, strict_types=True)


def write_diffusers(folder: Path, config: dict[str, Any], tensors: dict[str, torch.Tensor]) -> Path:
    from safetensors.torch import save_file

    folder.mkdir(parents=True, exist_ok=True)
    (folder / "config.json").write_text(json.dumps(config, indent=2))
    save_file({k: v.contiguous() for k, v in tensors.items()}, str(folder / "diffusion_pytorch_model.safetensors"))
    return folder


def write_jax(folder: Path, mode: dict[str, Any], tensors: dict[str, torch.Tensor], *,
              params: dict[str, torch.Tensor] | None = None, step: int = 123_456) -> Path:
    """A pruned JAX release folder: `ema` holds `tensors`; `params` (other weights) only when
    given, as an unpruned checkpoint has."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "mode.json").write_text(json.dumps(mode, indent=2))
    state: dict[str, Any] = {"step": np.array(step, dtype=np.int32)}
    if params is not None:
        state["params"] = flax_tree(params)
        state["opt_state"] = {"0": {"count": np.array(5, dtype=np.int32)}}
    state["ema"] = flax_tree(tensors)
    (folder / "checkpoint.msgpack").write_bytes(flax_msgpack(state))
    return folder


def pack(folder: Path, archive: Path, compression: str) -> Path:
    """`folder` as a tar archive (compression "lz4", "gz" or "" for a plain tar) holding it as
    its one top folder, the way `tar -c NAME | lz4` packs a release."""
    def write(fileobj):
        with tarfile.open(fileobj=fileobj, mode="w|") as tar:
            tar.add(folder, arcname=folder.name)

    if compression == "lz4":
        import lz4.frame

        with lz4.frame.open(archive, "wb") as handle:
            write(handle)
    elif compression == "gz":
        import gzip

        with gzip.open(archive, "wb") as handle:
            write(handle)
    else:
        with open(archive, "wb") as handle:
            write(handle)
    return archive


def evil_archive(archive: Path, kind: str) -> Path:
    """A plain tar holding a real checkpoint file name under an unsafe member of `kind`:
    "parent" (../), "absolute" (/…), "symlink" or "hardlink"."""
    with tarfile.open(archive, "w") as tar:
        def add(name: str, data: bytes = b"{}", **fields) -> None:
            info = tarfile.TarInfo(name)
            info.size = len(data) if not fields else 0
            for key, value in fields.items():
                setattr(info, key, value)
            tar.addfile(info, io.BytesIO(data) if not fields else None)

        if kind == "parent":
            add("flash_v1_jax/../../escaped/mode.json")
        elif kind == "absolute":
            add(str(archive.parent.resolve() / "escaped" / "mode.json"))
        elif kind == "symlink":
            add("flash_v1_jax/mode.json", type=tarfile.SYMTYPE, linkname="/etc/passwd")
        elif kind == "hardlink":
            add("flash_v1_jax/checkpoint.msgpack", b"x")
            add("flash_v1_jax/mode.json", type=tarfile.LNKTYPE, linkname="flash_v1_jax/checkpoint.msgpack")
        else:
            raise ValueError(kind)
    return archive
