"""The authors' JAX/Flax checkpoints (`mode.json` + `checkpoint.msgpack`) -> matview's U-Net.

Read with `msgpack` alone: no jax, flax or pickle. Facts of the format (the reference's
`matfusion_jax/model.py`, `net/mine.py`, `net/resnet.py`, `config.py` and flax's
`serialization.py`):

- `checkpoint.msgpack` is flax's msgpack serialisation of the train state's state dict, a map
  with `step`, `params`, `opt_state` and `ema` (the released files are pruned to the ones
  inference needs). The reference evaluates the EMA weights (`ema`), so they are read when
  present, else `params`. An array is msgpack extension type 1 holding a msgpack
  `(shape, dtype name, C-order bytes)`; type 3 is a numpy scalar in the same encoding; an array
  above 2**30 bytes is a map `{"__msgpack_chunked_array__": True, "shape": {...}, "chunks": {...}}`.
- The parameter tree (`MyNoiseModel`): `linear_1`, `linear_2` (the time MLP), `down_blocks`
  (`conv_in`, `resnet_{level}_{block}`, `attention_{level}_{block}`, `downsample_{level}`;
  1-based), `mid_block` (`resnet_1`, `attention_1`, `resnet_2`) and `up_blocks` (numbered from
  the lowest resolution, then `conv_norm_out`, `conv_out`). A ConvNeXt block holds `conv_1`
  (depthwise 7x7), `conv_extra` (the time projection, a 1x1 conv), `norm_1`, `conv_2`, `conv_3`
  and `conv_shortcut` when its widths differ; an attention block `group_norm`, `query`, `key`,
  `value`, `proj_attn`. Conv kernels are (kh, kw, in, out), dense kernels (in, out), norms
  `scale` + `bias`.
- The network: every GroupNorm has 32 groups and flax's epsilon 1e-6; GELU is flax's
  (`nn.gelu`: the tanh approximation); the stride-2 downsampling conv pads SAME (one row and
  column on the bottom/right, like the diffusers fork's padding 0); attention levels are the
  two above the lowest (`use_self_attn`), 8 channels per head; the time embedding is a
  `timestep_channels`-wide sinusoid of t·`timestep_mult` into a `cond_mlp_outputs`-wide MLP.

The parameters are renamed to the diffusers fork's keys (the authors' own converter pairs
the two formats one to one) and then mapped and shape-checked by `weights_import`, so both
releases of a model give the same tensors.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import torch

from matview.core import variants
from matview.core.variants import Variant
from matview.diffusion.models.checkpoint_format import CheckpointError
from matview.diffusion.network import UNetConfig

MODE_FILE = "mode.json"
CHECKPOINT_FILE = "checkpoint.msgpack"
FLAX_NORM_GROUPS = 32
FLAX_NORM_EPS = 1e-6
FLAX_HEAD_CHANNELS = 8
FLAX_CONVNEXT_MULT = 4
# msgpack's per-object limit; flax chunks arrays above 2**30 bytes, so no leaf is larger.
MAX_BUFFER = 2**31 - 1
_EXT_NDARRAY, _EXT_COMPLEX, _EXT_NPSCALAR = 1, 2, 3
_CHUNKED = "__msgpack_chunked_array__"
_DTYPES = {
    "float32": torch.float32, "float16": torch.float16, "bfloat16": torch.bfloat16, "float64": torch.float64,
    "int8": torch.int8, "uint8": torch.uint8, "int16": torch.int16, "int32": torch.int32, "int64": torch.int64,
    "uint16": torch.uint16, "uint32": torch.uint32, "uint64": torch.uint64, "bool": torch.bool,
}
# `MyNoiseModel`'s fields, with the reference's defaults.
_NOISE_MODEL_DEFAULTS: dict[str, Any] = {
    "inputs": None, "channels": None, "cond_mlp_inputs": 128, "cond_mlp_outputs": 512, "activation": "silu",
    "mid_activation": None, "cond_activation": True, "block": "convnext",
    "features": [128, 256, 512, 512, 1024, 1024], "layers_per": 2, "mid_attn": True, "layer_attn": True,
    "wrong_heads": False,
}
_FLAX_ACTIVATIONS = {"silu": "silu", "relu": "relu", "gelu": "gelu_tanh"}


class _Skipped:
    """Stands in for an array while a checkpoint's layout is scanned."""


def _ext_skip(code: int, data: bytes) -> Any:
    return _Skipped


def _ext_tensor(code: int, data: bytes) -> Any:
    import msgpack

    if code in (_EXT_NDARRAY, _EXT_NPSCALAR):
        shape, dtype_name, buffer = msgpack.unpackb(data, raw=True)
        name = dtype_name.decode("ascii") if isinstance(dtype_name, bytes) else str(dtype_name)
        if name not in _DTYPES:
            raise ValueError(f"array of dtype {name!r}, which matview does not read")
        dtype = _DTYPES[name]
        shape = tuple(int(v) for v in shape)
        count = 1
        for v in shape:
            count *= v
        if len(buffer) != count * torch.empty((), dtype=dtype).element_size():
            raise ValueError(f"array of shape {shape} {name} holds {len(buffer)} bytes")
        tensor = torch.frombuffer(bytearray(buffer), dtype=dtype) if buffer else torch.empty(0, dtype=dtype)
        return tensor.reshape(shape)
    if code == _EXT_COMPLEX:
        real, imag = msgpack.unpackb(data)
        return complex(real, imag)
    raise ValueError(f"unknown msgpack extension type {code}")


def _unpacker(handle, ext_hook):
    import msgpack

    return msgpack.Unpacker(handle, raw=False, ext_hook=ext_hook, strict_map_key=False,
                            max_buffer_size=MAX_BUFFER)


def read_flax_params(path: str | Path) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """(flat parameters "down_blocks/resnet_1_1/conv_1/kernel" -> tensor, facts) of a flax
    `checkpoint.msgpack`: the `ema` tree when it holds parameters, else `params` (a bare
    parameter tree is read as it is). facts: "tree" (which was read), "keys" (the top-level
    keys) and "step" when recorded.

    Streams the file twice: once for its layout (arrays skipped), once for the chosen tree
    only, so an unpruned training checkpoint does not cost its optimiser state in memory.
    CheckpointError naming the file when it is truncated, corrupt or holds no parameters.
    """
    import msgpack

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: not found")

    def corrupt(error: Exception) -> CheckpointError:
        return CheckpointError(f"{path}: not a readable flax checkpoint (truncated or corrupt?): "
                               f"{type(error).__name__}: {error}")

    errors = (msgpack.exceptions.UnpackException, msgpack.exceptions.ExtraData, ValueError, TypeError,
              RecursionError, OverflowError)
    try:
        with open(path, "rb") as handle:
            unpacker = _unpacker(handle, _ext_skip)
            try:
                entries = unpacker.read_map_header()
            except msgpack.exceptions.UnexpectedTypeException:
                raise CheckpointError(f"{path}: not a flax checkpoint (its top is not a map)") from None
            layout = {}
            for _ in range(entries):
                key = unpacker.unpack()
                layout[key] = unpacker.unpack()
            _check_end(unpacker, path)
    except CheckpointError:
        raise
    except errors as error:
        raise corrupt(error) from None

    def holds_parameters(tree: Any) -> bool:
        return isinstance(tree, dict) and any(isinstance(v, dict) for v in tree.values())

    if holds_parameters(layout.get("ema")):
        chosen = "ema"
    elif holds_parameters(layout.get("params")):
        chosen = "params"
    elif "down_blocks" in layout:
        chosen = None
    else:
        raise CheckpointError(f"{path}: no parameters: expected an 'ema' or 'params' tree (a flax train state), "
                              f"found keys {sorted(map(str, layout))}")
    facts: dict[str, Any] = {"tree": chosen or "(root)", "keys": sorted(map(str, layout))}
    try:
        with open(path, "rb") as handle:
            unpacker = _unpacker(handle, _ext_tensor)
            unpacker.read_map_header()
            tree: Any = None
            for _ in range(entries):
                key = unpacker.unpack()
                if chosen is None or key == chosen:
                    value = unpacker.unpack()
                    if chosen is None:
                        tree = tree if tree is not None else {}
                        tree[key] = value
                    else:
                        tree = value
                elif key == "step":
                    step = unpacker.unpack()
                    if isinstance(step, torch.Tensor) and step.numel() == 1:
                        facts["step"] = int(step.item())
                    elif isinstance(step, int):
                        facts["step"] = step
                else:
                    unpacker.skip()
    except errors as error:
        raise corrupt(error) from None
    flat: dict[str, torch.Tensor] = {}
    _flatten(tree, (), flat, path)
    return flat, facts


def _check_end(unpacker, path: Path) -> None:
    import msgpack

    try:
        unpacker.skip()
    except msgpack.exceptions.OutOfData:
        return
    raise CheckpointError(f"{path}: not a flax checkpoint (data after its state map)")


def _flatten(tree: Any, prefix: tuple[str, ...], out: dict[str, torch.Tensor], path: Path) -> None:
    stack = [(tree, prefix)]
    while stack:
        node, at = stack.pop()
        if isinstance(node, dict) and _CHUNKED in node:
            node = _unchunk(node, at, path)
        if isinstance(node, torch.Tensor):
            out["/".join(at)] = node
        elif isinstance(node, dict):
            stack.extend((value, at + (str(key),)) for key, value in node.items())
        else:
            raise CheckpointError(f"{path}: parameter {'/'.join(at) or '(root)'} is {type(node).__name__}, not an array")


def _unchunk(node: dict, at: tuple[str, ...], path: Path) -> torch.Tensor:
    try:
        shape = tuple(int(node["shape"][str(i)]) for i in range(len(node["shape"])))
        chunks = [node["chunks"][str(i)] for i in range(len(node["chunks"]))]
        return torch.cat([chunk.reshape(-1) for chunk in chunks]).reshape(shape)
    except (KeyError, TypeError, AttributeError, RuntimeError) as error:
        raise CheckpointError(f"{path}: chunked array {'/'.join(at)} is malformed ({error})") from None


_BLOCK_PARTS = {"conv_1": "conv1", "conv_extra": "time_emb_proj", "norm_1": "norm1", "conv_2": "conv2",
                "conv_3": "conv3", "conv_shortcut": "conv_shortcut"}
_ATTENTION_PARTS = {"group_norm": "group_norm", "query": "to_q", "key": "to_k", "value": "to_v",
                    "proj_attn": "to_out.0"}
_LEAVES = {"kernel": "weight", "scale": "weight", "bias": "bias"}
_MID = {"resnet_1": "resnets.0", "resnet_2": "resnets.1", "attention_1": "attentions.0"}
_LINEAR_PARTS = ("time_emb_proj", "to_q", "to_k", "to_v", "to_out.0", "linear_1", "linear_2")


def official_key(flax_path: str) -> str:
    """The diffusers fork's state-dict key of a flax parameter path (the pairing of the
    authors' converter): "down_blocks/resnet_2_1/conv_extra/kernel" ->
    "down_blocks.1.resnets.0.time_emb_proj.weight". ValueError for a path of no such pairing."""
    parts = flax_path.split("/")
    unknown = ValueError(f"unknown parameter {flax_path!r} in the flax checkpoint")
    if not parts or parts[-1] not in _LEAVES:
        raise unknown
    leaf = _LEAVES[parts[-1]]
    body = parts[:-1]
    if len(body) == 1 and body[0] in ("linear_1", "linear_2"):
        return f"time_embedding.{body[0]}.{leaf}"
    if len(body) == 2 and body[0] == "down_blocks" and body[1] == "conv_in":
        return f"conv_in.{leaf}"
    if len(body) == 2 and body[0] == "up_blocks" and body[1] in ("conv_norm_out", "conv_out"):
        return f"{body[1]}.{leaf}"
    if len(body) == 3 and body[0] == "mid_block" and body[1] in _MID:
        table = _BLOCK_PARTS if body[1].startswith("resnet") else _ATTENTION_PARTS
        if body[2] in table:
            return f"mid_block.{_MID[body[1]]}.{table[body[2]]}.{leaf}"
        raise unknown
    if len(body) >= 2 and body[0] in ("down_blocks", "up_blocks"):
        side = body[0]
        match = re.fullmatch(r"(resnet|attention)_(\d+)_(\d+)", body[1])
        if match and len(body) == 3:
            level, block = int(match.group(2)) - 1, int(match.group(3)) - 1
            if level < 0 or block < 0:
                raise unknown
            if match.group(1) == "resnet" and body[2] in _BLOCK_PARTS:
                return f"{side}.{level}.resnets.{block}.{_BLOCK_PARTS[body[2]]}.{leaf}"
            if match.group(1) == "attention" and body[2] in _ATTENTION_PARTS:
                return f"{side}.{level}.attentions.{block}.{_ATTENTION_PARTS[body[2]]}.{leaf}"
            raise unknown
        resample = "downsample" if side == "down_blocks" else "upsample"
        match = re.fullmatch(rf"{resample}_(\d+)", body[1])
        if match and len(body) == 3 and body[2] == "conv" and int(match.group(1)) >= 1:
            return f"{side}.{int(match.group(1)) - 1}.{resample}rs.0.conv.{leaf}"
    raise unknown


def official_tensor(official: str, flax_path: str, tensor: torch.Tensor) -> torch.Tensor:
    """A flax parameter in the fork's layout: conv kernels (kh, kw, in, out) -> (out, in, kh, kw),
    dense kernels (in, out) -> (out, in), the time projection's 1x1 conv kernel -> a Linear
    weight; norms and biases as they are. Float32."""
    if not tensor.is_floating_point():
        raise ValueError(f"parameter {flax_path!r} has dtype {tensor.dtype}, expected floating point")
    tensor = tensor.to(torch.float32)
    if not flax_path.endswith("/kernel"):
        if tensor.ndim != 1:
            raise ValueError(f"parameter {flax_path!r} has shape {tuple(tensor.shape)}, expected a vector")
        return tensor
    linear = any(official.endswith(f"{part}.weight") for part in _LINEAR_PARTS)
    if linear:
        if tensor.ndim == 4 and tensor.shape[0] == tensor.shape[1] == 1:
            tensor = tensor[0, 0]
        if tensor.ndim != 2:
            raise ValueError(f"parameter {flax_path!r} has shape {tuple(tensor.shape)}, expected a dense kernel (in, out)")
        return tensor.t().contiguous()
    if tensor.ndim != 4:
        raise ValueError(f"parameter {flax_path!r} has shape {tuple(tensor.shape)}, expected a conv kernel (kh, kw, in, out)")
    return tensor.permute(3, 2, 0, 1).contiguous()


def official_state_dict(flat: dict[str, torch.Tensor], source: str = CHECKPOINT_FILE) -> dict[str, torch.Tensor]:
    """The flax parameters under the diffusers fork's keys and layouts (`official_key`,
    `official_tensor`); ValueError naming `source` and the parameter on a misfit. `flat` is
    emptied on the way (each array is dropped once converted, so the ~1 GB paper checkpoints
    are not held twice)."""
    out: dict[str, torch.Tensor] = {}
    for flax_path in list(flat):
        tensor = flat.pop(flax_path)
        try:
            key = official_key(flax_path)
            out[key] = official_tensor(key, flax_path, tensor)
        except ValueError as error:
            raise ValueError(f"{source}: {error}") from None
    return out


def read_mode(path: str | Path) -> dict[str, Any]:
    """The JSON object of a JAX release's mode.json; CheckpointError naming the file otherwise."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: not found (a JAX release folder holds {MODE_FILE} and {CHECKPOINT_FILE})")
    from matview.diffusion.models import read_config_json

    mode = read_config_json(path)
    if not isinstance(mode, dict):
        raise CheckpointError(f"{path}: expected a JSON object")
    return mode


def variant_from_mode(mode: dict[str, Any], source: str = MODE_FILE) -> Variant:
    """The matview variant of a reference mode, from its `inputs` (the condition images in
    channel order); ValueError for a mode no matview variant takes."""
    inputs = mode.get("inputs")
    if not isinstance(inputs, list) or not all(isinstance(name, str) for name in inputs):
        raise ValueError(f"{source}: 'inputs' must be a list of input names, got {inputs!r}")
    variant = variants.from_reference_inputs(inputs)
    if variant is None:
        known = "; ".join(f"{list(v.reference_inputs)} ({v.name})" for v in variants.VARIANTS.values())
        raise ValueError(f"{source}: mode {mode.get('name', '?')!r} takes inputs {inputs}, which no matview "
                         f"variant takes (matview reads {known})")
    return variant


def unet_config_from_mode(mode: dict[str, Any], *, compat: bool | None = None, source: str = MODE_FILE) -> UNetConfig:
    """Our `UNetConfig` for the reference mode dict of a JAX release (its `noise_model`).

    compat: None follows the mode's `wrong_heads`; True/False forces swapped-head (released
    behaviour) or spatial attention. Raises ValueError naming `source` and the key when the
    mode does not describe a network matview implements."""

    def fail(message: str) -> ValueError:
        return ValueError(f"{source}: {message}")

    noise_model = mode.get("noise_model")
    if not isinstance(noise_model, dict):
        raise fail("missing the 'noise_model' object (the network's settings)")
    unknown = sorted(set(noise_model) - set(_NOISE_MODEL_DEFAULTS))
    if unknown:
        raise fail(f"unknown noise_model keys {unknown}; matview cannot tell whether they change the network")
    settings = {**_NOISE_MODEL_DEFAULTS, **noise_model}
    for key in ("inputs", "channels"):
        if not isinstance(settings[key], int) or isinstance(settings[key], bool):
            raise fail(f"noise_model.{key} must be an integer, got {settings[key]!r}")
    if settings["block"] != "convnext":
        raise fail(f"noise_model.block={settings['block']!r} is not supported (matview maps the ConvNeXt "
                   "network of the released models)")
    condition = mode.get("condition", "direct" if settings["inputs"] else "none")
    if condition not in ("direct", "none"):
        raise fail(f"condition={condition!r} is not supported (matview reads direct conditioning, the released "
                   "models'; 'clip' and 'control' models need parts matview does not have)")
    if mode.get("control_model"):
        raise fail("the mode has a control_model (a ControlNet-style model), which matview does not implement")
    if mode.get("svbrdf_geo", "normals") != "normals":
        raise fail(f"svbrdf_geo={mode.get('svbrdf_geo')!r} is not supported (matview's models output normals)")
    if "input_channels" in mode and condition == "direct" and mode["input_channels"] != settings["inputs"]:
        raise fail(f"input_channels={mode['input_channels']!r} but noise_model.inputs={settings['inputs']!r}")
    if "channels" in mode and mode["channels"] != settings["channels"]:
        raise fail(f"channels={mode['channels']!r} but noise_model.channels={settings['channels']!r}")
    timestep_channels = mode.get("timestep_channels", settings["cond_mlp_inputs"])
    if timestep_channels != settings["cond_mlp_inputs"]:
        raise fail(f"timestep_channels={timestep_channels!r} but noise_model.cond_mlp_inputs="
                   f"{settings['cond_mlp_inputs']!r} (extra embedding channels are a conditioning matview lacks)")
    for key in ("activation", "mid_activation"):
        value = settings[key]
        if value is not None and value not in _FLAX_ACTIVATIONS:
            raise fail(f"noise_model.{key}={value!r} is not supported (matview implements {sorted(_FLAX_ACTIVATIONS)})")
    for key in ("cond_activation", "mid_attn", "layer_attn", "wrong_heads"):
        if not isinstance(settings[key], bool):
            raise fail(f"noise_model.{key} must be true or false, got {settings[key]!r}")
    features = settings["features"]
    if not isinstance(features, list) or not features or not all(isinstance(v, int) and not isinstance(v, bool) for v in features):
        raise fail(f"noise_model.features must be a list of widths, got {features!r}")
    levels = len(features)
    attention = [i for i in range(levels) if settings["layer_attn"] and i in range(levels)[-3:-1]]
    multiplier = mode.get("timestep_mult", 1)
    if isinstance(multiplier, bool) or not isinstance(multiplier, (int, float)):
        raise fail(f"timestep_mult must be a number, got {multiplier!r}")
    mid = settings["mid_activation"] or settings["activation"]
    try:
        return UNetConfig(
            in_channels=settings["channels"] + (settings["inputs"] if condition == "direct" else 0),
            out_channels=settings["channels"],
            widths=tuple(features),
            blocks_down=int(settings["layers_per"]),
            blocks_up=int(settings["layers_per"]) + 1,
            attention_levels=tuple(attention),
            attention_heads=None,
            attention_head_dim=FLAX_HEAD_CHANNELS,
            mid_attention=settings["mid_attn"],
            block="convnext",
            norm_groups=FLAX_NORM_GROUPS,
            norm_eps=FLAX_NORM_EPS,
            time_channels=int(timestep_channels),
            time_embed_dim=int(settings["cond_mlp_outputs"]),
            block_time_activation=settings["cond_activation"],
            convnext_mult=FLAX_CONVNEXT_MULT,
            activation=_FLAX_ACTIVATIONS[settings["activation"]],
            mid_activation=_FLAX_ACTIVATIONS[mid],
            downsample_padding=0,
            compat_swapped_heads=settings["wrong_heads"] if compat is None else bool(compat),
            timestep_scale=float(multiplier),
        )
    except (TypeError, ValueError) as error:
        raise fail(str(error)) from None
