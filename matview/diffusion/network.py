"""The MatFusion U-Net (DESIGN §5): a typed config, presets, and the network.

`UNet(config)(x, t)` maps x (B, in_channels, H, W) and timesteps t ((B,) or scalar, in
0…999 timestep units) to (B, out_channels, H, W). The network sees `t * timestep_scale`.

Layout: an optional space-to-depth stem (`patch_size` p > 1: pixel-unshuffle, so level 0 runs
at H/p with p² times the input channels, and a pixel-shuffle after the head); `conv_in`; per
level i (resolution H/(p·2^i), width widths[i]) `blocks_down` blocks, each
followed by self-attention when i is in `attention_levels`, then a stride-2 downsample except
at the last level; a middle of block → attention → block; per level from the bottom up
`blocks_up` blocks on [x, skip] concatenations, then a nearest ×2 upsample except at level 0;
the head GroupNorm → activation → 3×3 conv. Skips are conv_in's output, every down block's
output and every downsample's output, consumed in reverse order.

Compat mode (`compat_swapped_heads`) reproduces the released MatFusion checkpoints, whose
attention swapped the head and token axes: at every pixel the C channels are split into
groups of the head size, and each group attends over the pixel's other groups. No
information moves between pixels. Our own models use ordinary spatial attention.

Activations are kept channels-last inside the network (1×1 convolutions become matrix
products over (B·H·W, C)); the output is returned contiguous.
"""

from __future__ import annotations

import contextlib

import ctypes
import ctypes.util
import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn
from torch.nn import functional as F

BLOCK_TYPES = ("convnext", "resnet")
# "gelu_tanh": GELU's tanh approximation, which flax's nn.gelu computes (the JAX release's mid blocks).
ACTIVATIONS = ("silu", "gelu", "relu", "gelu_tanh")
# The released checkpoints feed the network t/1000 (DESIGN §5).
COMPAT_TIMESTEP_SCALE = 1.0 / 1000.0


@dataclass(frozen=True)
class UNetConfig:
    """Hyper-parameters of `UNet`. Defaults are the paper model (DESIGN §5).

    Attention size: set exactly one of `attention_heads` (heads per layer) or
    `attention_head_dim` (channels per head; the released models use 8).
    """

    in_channels: int = 10
    out_channels: int = 10
    widths: tuple[int, ...] = (128, 256, 512, 512, 1024, 1024)
    blocks_down: int = 2
    blocks_up: int = 3
    attention_levels: tuple[int, ...] = (3, 4)
    attention_heads: int | None = 8
    attention_head_dim: int | None = None
    mid_attention: bool = True
    block: str = "convnext"
    norm_groups: int = 32
    norm_eps: float = 1e-5
    time_channels: int = 128
    time_embed_dim: int = 512
    time_max_period: float = 10000.0
    block_time_activation: bool = False
    convnext_mult: int = 4
    activation: str = "silu"
    mid_activation: str | None = "gelu"
    downsample_padding: int = 0
    compat_swapped_heads: bool = False
    timestep_scale: float = 1.0
    patch_size: int = 1

    def __post_init__(self):
        for name, (low, high) in _INTEGER_BOUNDS.items():
            value = getattr(self, name)
            if not (value is None and name in ("attention_heads", "attention_head_dim")):
                _check_integer(name, value, low, high)
        for name in ("norm_eps", "time_max_period", "timestep_scale"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 < value < math.inf:
                raise ValueError(f"UNetConfig.{name} must be a positive finite number, got {value!r}")
        for name in ("mid_attention", "block_time_activation", "compat_swapped_heads"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"UNetConfig.{name} must be true or false, got {getattr(self, name)!r}")
        for name, (length, low, high) in _LIST_BOUNDS.items():
            values = getattr(self, name)
            if not isinstance(values, (list, tuple)) or not length[0] <= len(values) <= length[1]:
                raise ValueError(f"UNetConfig.{name} must be a list of {length[0]}..{length[1]} integers, got {values!r}")
            for value in values:
                _check_integer(name, value, low, high)
        object.__setattr__(self, "widths", tuple(int(w) for w in self.widths))
        object.__setattr__(self, "attention_levels", tuple(int(i) for i in self.attention_levels))
        levels = len(self.widths)
        if len(set(self.attention_levels)) != len(self.attention_levels):
            raise ValueError(f"UNetConfig.attention_levels must not repeat a level, got {list(self.attention_levels)}")
        if any(width % self.norm_groups for width in self.widths):
            raise ValueError(f"UNetConfig.norm_groups={self.norm_groups} does not divide every width {list(self.widths)}")
        if self.blocks_down < 1 or self.blocks_up != self.blocks_down + 1:
            raise ValueError(
                f"UNetConfig needs blocks_up == blocks_down + 1 >= 2 (each decoder level consumes "
                f"one skip per block), got blocks_down={self.blocks_down}, blocks_up={self.blocks_up}"
            )
        bad_levels = [i for i in self.attention_levels if not 0 <= i < levels]
        if bad_levels:
            raise ValueError(
                f"UNetConfig.attention_levels {bad_levels} out of range for {levels} levels"
            )
        if (self.attention_heads is None) == (self.attention_head_dim is None):
            raise ValueError(
                "UNetConfig: set exactly one of attention_heads and attention_head_dim, got "
                f"attention_heads={self.attention_heads}, attention_head_dim={self.attention_head_dim}"
            )
        if self.block not in BLOCK_TYPES:
            raise ValueError(f"UNetConfig.block must be one of {BLOCK_TYPES}, got {self.block!r}")
        for name in ("activation", "mid_activation"):
            value = getattr(self, name)
            if value not in ACTIVATIONS and not (name == "mid_activation" and value is None):
                raise ValueError(f"UNetConfig.{name} must be one of {ACTIVATIONS}, got {value!r}")
        if self.downsample_padding not in (0, 1):
            raise ValueError(
                "UNetConfig.downsample_padding must be 0 (pad right/bottom by one, as released) "
                f"or 1 (symmetric), got {self.downsample_padding}"
            )
        if self.patch_size not in (1, 2, 4):
            raise ValueError(f"UNetConfig.patch_size must be 1, 2 or 4, got {self.patch_size}")
        if self.time_channels <= 0 or self.time_channels % 2:
            raise ValueError(f"UNetConfig.time_channels must be even and positive, got {self.time_channels}")
        for i in self.attention_levels:
            self.heads_for(self.widths[i])
        if self.mid_attention:
            self.heads_for(self.widths[-1])

    def heads_for(self, channels: int) -> int:
        """Number of attention heads for a layer of `channels` channels."""
        if self.attention_heads is not None:
            heads = self.attention_heads
        else:
            heads = channels // self.attention_head_dim
        if heads <= 0 or channels % heads:
            raise ValueError(
                f"UNetConfig: attention over {channels} channels cannot be split into heads "
                f"(attention_heads={self.attention_heads}, attention_head_dim={self.attention_head_dim})"
            )
        return heads

    @property
    def size_multiple(self) -> int:
        """Input height and width must be multiples of this: the patch size times the
        downsampling of every level below the first."""
        return self.patch_size * 2 ** (len(self.widths) - 1)

    def to_dict(self) -> dict[str, Any]:
        """JSON-safe dict (tuples become lists)."""
        return {
            field.name: list(value) if isinstance(value, tuple) else value
            for field in dataclasses.fields(self)
            for value in [getattr(self, field.name)]
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> UNetConfig:
        """Inverse of `to_dict`; missing keys take their defaults, unknown keys are an error."""
        if not isinstance(data, dict):
            raise ValueError(f"UNetConfig.from_dict expects a dict, got {type(data).__name__}")
        known = {field.name for field in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(
                f"unknown UNetConfig keys {unknown}; this version of matview knows {sorted(known)}"
            )
        return cls(**data)

    def replace(self, **changes: Any) -> UNetConfig:
        return dataclasses.replace(self, **changes)


# Bounds of UNetConfig's integer fields (inclusive): wide enough for any model worth
# training, narrow enough that a hostile config.json cannot make building one hang.
_INTEGER_BOUNDS = {
    "in_channels": (1, 64), "out_channels": (1, 64), "blocks_down": (1, 8), "blocks_up": (2, 9),
    "attention_heads": (1, 256), "attention_head_dim": (1, 4096), "norm_groups": (1, 4096),
    "time_channels": (2, 4096), "time_embed_dim": (1, 8192), "convnext_mult": (1, 16), "downsample_padding": (0, 1),
    "patch_size": (1, 4),
}
_LIST_BOUNDS = {"widths": ((1, 8), 1, 4096), "attention_levels": ((0, 8), 0, 7)}  # (length), value range


def _check_integer(name: str, value: Any, low: int, high: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
        raise ValueError(f"UNetConfig.{name} must be an integer in {low}..{high}, got {value!r}")


PRESETS: dict[str, UNetConfig] = {
    # The paper model (DESIGN §5): 256,069,770 parameters with 16 input channels. The
    # released weights use 8-channel heads instead (attention_head_dim=8; see weights_import).
    "paper": UNetConfig(),
    # CPU-trainable models for 128² (benchmarks/network_bench.py train): 4 levels, 128² → 16²,
    # the paper's blocks; attention at 32² and 16² (small) or only 16² (tiny) and in the middle.
    "small": UNetConfig(
        widths=(32, 64, 128, 128), attention_levels=(2, 3), attention_heads=4,
        norm_groups=8, time_channels=32, time_embed_dim=128,
    ),
    "tiny": UNetConfig(
        widths=(16, 32, 64, 64), attention_levels=(3,), attention_heads=2,
        norm_groups=8, time_channels=16, time_embed_dim=64,
    ),
}


def _activation(name: str):
    if name == "gelu_tanh":
        return _gelu_tanh
    return {"silu": F.silu, "gelu": F.gelu, "relu": F.relu}[name]


def _gelu_tanh(x: torch.Tensor) -> torch.Tensor:
    return F.gelu(x, approximate="tanh")


def _activate_(x: torch.Tensor, name: str) -> torch.Tensor:
    """Activation, in place when no gradient is recorded."""
    if torch.is_grad_enabled():
        return _activation(name)(x)
    if name == "silu":
        return F.silu(x, inplace=True)
    if name == "relu":
        return F.relu(x, inplace=True)
    return _activation(name)(x)


def _channels_last(x: torch.Tensor) -> torch.Tensor:
    return x.contiguous(memory_format=torch.channels_last)


def _onednn_linear_available() -> bool:
    try:
        torch.ops.mkldnn._linear_pointwise.binary  # noqa: B018 (probe)
    except (AttributeError, RuntimeError):
        return False
    return torch.backends.mkldnn.is_available()


# oneDNN's matmul runs the tall-skinny (pixels × channels) products of this network faster
# than the BLAS sgemm behind F.linear on CPU; it has no autograd, so it serves inference only.
ONEDNN_LINEAR = _onednn_linear_available()


def linear(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None,
           residual: torch.Tensor | None = None) -> torch.Tensor:
    """x (..., I) @ weight (O, I).T + bias (+ residual (..., O)) -> (..., O), contiguous."""
    if ONEDNN_LINEAR and not torch.is_grad_enabled() and x.device.type == "cpu" and x.dtype == torch.float32:
        flat = x.reshape(-1, x.shape[-1])
        if residual is None:
            out = torch.ops.mkldnn._linear_pointwise(flat, weight, bias, "none", [], "")
        else:
            out = torch.ops.mkldnn._linear_pointwise.binary(
                flat, residual.reshape(flat.shape[0], -1), weight, bias, "add")
        return out.view(*x.shape[:-1], weight.shape[0])
    out = F.linear(x, weight, bias)
    if residual is not None:
        out += residual
    return out


def pointwise(x: torch.Tensor, conv: nn.Conv2d, residual: torch.Tensor | None = None) -> torch.Tensor:
    """1×1 `conv` of x (B, C, H, W) as one matrix product over channels-last pixels, plus
    `residual` (B, O, H, W) if given. Returns channels-last (B, O, H, W)."""
    out = linear(x.permute(0, 2, 3, 1), conv.weight.flatten(1), conv.bias,
                 None if residual is None else residual.permute(0, 2, 3, 1))
    return out.permute(0, 3, 1, 2)


def group_norm(config: UNetConfig, channels: int) -> nn.GroupNorm:
    """GroupNorm(norm_groups, channels), with a clear error when the groups do not divide."""
    if channels % config.norm_groups:
        raise ValueError(
            f"UNetConfig.norm_groups={config.norm_groups} does not divide a GroupNorm over "
            f"{channels} channels; choose norm_groups dividing every width and skip concatenation"
        )
    return nn.GroupNorm(config.norm_groups, channels, eps=config.norm_eps)


def _group_norm(x: torch.Tensor, norm: nn.GroupNorm) -> torch.Tensor:
    return F.group_norm(x, norm.num_groups, norm.weight, norm.bias, norm.eps)


class ConvNextBlock(nn.Module):
    """ConvNeXt block (DESIGN §5), x (B, in, H, W), temb (B, E) -> (B, out, H, W):
    depthwise 7×7 → + Linear(temb) → GroupNorm → 1×1 to mult·out → act → 1×1 to out,
    plus x (through a 1×1 conv when in != out)."""

    def __init__(self, in_channels: int, out_channels: int, config: UNetConfig, activation: str):
        super().__init__()
        self.activation = activation
        self.time_activation = config.block_time_activation
        self.depthwise = nn.Conv2d(in_channels, in_channels, 7, padding=3, groups=in_channels)
        self.time_proj = nn.Linear(config.time_embed_dim, in_channels)
        self.norm = group_norm(config, in_channels)
        self.expand = nn.Conv2d(in_channels, config.convnext_mult * out_channels, 1)
        self.project = nn.Conv2d(config.convnext_mult * out_channels, out_channels, 1)
        self.shortcut = nn.Conv2d(in_channels, out_channels, 1) if in_channels != out_channels else None

    def forward(self, x: torch.Tensor, temb: torch.Tensor) -> torch.Tensor:
        h = self.depthwise(x)
        if self.time_activation:
            temb = _activation(self.activation)(temb)
        h += self.time_proj(temb)[:, :, None, None]
        h = _group_norm(h, self.norm)
        h = _activate_(pointwise(h, self.expand), self.activation)
        skip = x if self.shortcut is None else pointwise(x, self.shortcut)
        return pointwise(h, self.project, residual=skip)


class ResNetBlock(nn.Module):
    """The paper's ResNet ablation block, x (B, in, H, W), temb (B, E) -> (B, out, H, W):
    3×3 conv → + Linear(temb) → GroupNorm → act → 3×3 conv → GroupNorm → + x (1×1 conv when
    in != out) → act."""

    def __init__(self, in_channels: int, out_channels: int, config: UNetConfig, activation: str):
        super().__init__()
        self.activation = activation
        self.time_activation = config.block_time_activation
        self.conv_1 = nn.Conv2d(in_channels, out_channels, 3, padding=1, bias=False)
        self.time_proj = nn.Linear(config.time_embed_dim, out_channels)
        self.norm_1 = group_norm(config, out_channels)
        self.conv_2 = nn.Conv2d(out_channels, out_channels, 3, padding=1, bias=False)
        self.norm_2 = group_norm(config, out_channels)
        self.shortcut = nn.Conv2d(in_channels, out_channels, 1) if in_channels != out_channels else None

    def forward(self, x: torch.Tensor, temb: torch.Tensor) -> torch.Tensor:
        h = self.conv_1(x)
        if self.time_activation:
            temb = _activation(self.activation)(temb)
        h += self.time_proj(temb)[:, :, None, None]
        h = _activate_(_group_norm(h, self.norm_1), self.activation)
        h = _group_norm(self.conv_2(h), self.norm_2)
        h += x if self.shortcut is None else pointwise(x, self.shortcut)
        return _activate_(h, self.activation)


class SelfAttention(nn.Module):
    """GroupNorm → multi-head self-attention → output projection, plus x; (B, C, H, W) in/out.

    `swapped_heads` emulates the released checkpoints: per pixel, the heads are the tokens
    (each head_dim-channel group attends over the pixel's groups, scores scaled by 1/d)."""

    def __init__(self, channels: int, config: UNetConfig):
        super().__init__()
        self.heads = config.heads_for(channels)
        self.swapped_heads = config.compat_swapped_heads
        self.norm = group_norm(config, channels)
        self.to_q = nn.Linear(channels, channels)
        self.to_k = nn.Linear(channels, channels)
        self.to_v = nn.Linear(channels, channels)
        self.to_out = nn.Linear(channels, channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, c, h, w = x.shape
        tokens = _group_norm(x, self.norm).permute(0, 2, 3, 1).reshape(b, h * w, c)
        q, k, v = (linear(tokens, proj.weight, proj.bias).view(b, h * w, self.heads, c // self.heads)
                   for proj in (self.to_q, self.to_k, self.to_v))
        if self.swapped_heads:
            # (B, pixels, heads, d): SDPA attends over the heads axis, per pixel. The released
            # models scale q and k each by d^-1/2 and the scores again by d^-1/2: 1/d in all.
            out = F.scaled_dot_product_attention(q, k, v, scale=1.0 / q.shape[-1])
        else:
            out = F.scaled_dot_product_attention(
                q.transpose(1, 2), k.transpose(1, 2), v.transpose(1, 2)
            ).transpose(1, 2)
        out = linear(out.reshape(b, h, w, c), self.to_out.weight, self.to_out.bias, residual=x.permute(0, 2, 3, 1))
        return out.permute(0, 3, 1, 2)


@contextlib.contextmanager
def circular_padding(network: nn.Module):
    """Within the block, every padded convolution of `network` wraps around (circular padding):
    the network then maps a periodic input to a periodic output, the same under any circular
    shift of its input (sizes divisible by its total downsampling), so its maps tile."""
    convs = [m for m in network.modules() if isinstance(m, nn.Conv2d)]
    before = [conv.padding_mode for conv in convs]
    try:
        for conv in convs:
            conv.padding_mode = "circular"
        yield network
    finally:
        for conv, mode in zip(convs, before):
            conv.padding_mode = mode


class Downsample(nn.Module):
    """Stride-2 3×3 conv; padding 0 pads right/bottom by one first (the released models)."""

    def __init__(self, channels: int, padding: int):
        super().__init__()
        self.padding = padding
        self.conv = nn.Conv2d(channels, channels, 3, stride=2, padding=padding)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.padding == 0:
            x = F.pad(x, (0, 1, 0, 1), mode="circular" if self.conv.padding_mode == "circular" else "constant")
        return self.conv(x)


def _fold_taps(kernel: torch.Tensor, dim: int) -> torch.Tensor:
    """3 taps of a 3×3 kernel along `dim` -> 2 taps per output parity, stacked parity-first:
    parity 0 (even outputs) sees input offsets (-1, 0) with taps (k0, k1 + k2); parity 1 sees
    offsets (0, +1) with taps (k0 + k1, k2). Returns (2, *kernel.shape with 2 taps at dim)."""
    k0, k1, k2 = kernel.unbind(dim)
    return torch.stack([torch.stack([k0, k1 + k2], dim), torch.stack([k0 + k1, k2], dim)])


def subpixel_kernel(weight: torch.Tensor) -> torch.Tensor:
    """(O, I, 3, 3) conv weight -> (4·O, I, 2, 2): the four 2×2 kernels that compute the 3×3
    conv of a nearest-×2 upsampled image from the original, output parity (a, b) in block
    2a + b."""
    rows = _fold_taps(weight, 2)                                 # (2a, O, I, 2, 3)
    both = _fold_taps(rows, 4)                                   # (2b, 2a, O, I, 2, 2)
    return both.transpose(0, 1).reshape(4 * weight.shape[0], weight.shape[1], 2, 2)


class Upsample(nn.Module):
    """Nearest ×2 upsampling followed by a 3×3 conv, computed without the upsampled image.

    Every output pixel of parity (a, b) sees a 2×2 neighbourhood of the input, so the 3×3
    conv over the ×2 image is one 2×2 conv over the input with 4× the output channels (4/9 of
    the multiply-adds), whose parity blocks are then interleaved. `reference=True` runs the
    literal interpolate + conv instead. Without autograd the folded kernel is cached until
    the weight changes."""

    def __init__(self, channels: int):
        super().__init__()
        self.conv = nn.Conv2d(channels, channels, 3, padding=1)
        self.reference = False
        self._cache: tuple[Any, torch.Tensor, torch.Tensor] | None = None

    def _kernel(self) -> tuple[torch.Tensor, torch.Tensor]:
        weight, bias = self.conv.weight, self.conv.bias
        if torch.is_grad_enabled() and weight.requires_grad:
            return subpixel_kernel(weight), bias.repeat(4)
        try:
            key = (weight.data_ptr(), weight._version, bias.data_ptr(), bias._version, weight.dtype)
        except RuntimeError:  # inference tensors have no version counter
            return subpixel_kernel(weight), bias.repeat(4)
        if self._cache is None or self._cache[0] != key:
            self._cache = (key, subpixel_kernel(weight.detach()), bias.detach().repeat(4))
        return self._cache[1], self._cache[2]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.reference:
            return self.conv(F.interpolate(x, scale_factor=2.0, mode="nearest"))
        b, _, h, w = x.shape
        out_channels = self.conv.out_channels
        kernel, bias = self._kernel()
        # (B, 4·O, H+1, W+1): block (a, b) at position (i + a, j + b) is output (2i + a, 2j + b)
        if self.conv.padding_mode == "circular":
            y = F.conv2d(_channels_last(F.pad(x, (1, 1, 1, 1), mode="circular")), kernel, bias).permute(0, 2, 3, 1)
        else:
            y = F.conv2d(_channels_last(x), kernel, bias, padding=1).permute(0, 2, 3, 1)
        y = y.reshape(b, h + 1, w + 1, 2, 2, out_channels)
        if torch.is_grad_enabled():
            # slices and a stack: cheap to differentiate (an as_strided backward is not)
            parts = torch.stack([y[:, a:a + h, bb:bb + w, a, bb] for a in (0, 1) for bb in (0, 1)], 3)
            out = parts.view(b, h, w, 2, 2, out_channels).permute(0, 1, 3, 2, 4, 5)
        else:
            # one gather: output (2i + a, 2j + b) is y[i + a, j + b, a, b]
            sb, sh, sw, sa, sbb, so = y.stride()
            out = y.as_strided((b, h, 2, w, 2, out_channels), (sb, sh, sh + sa, sw, sw + sbb, so))
        return out.reshape(b, 2 * h, 2 * w, out_channels).permute(0, 3, 1, 2)


def timestep_embedding(t: torch.Tensor, channels: int, max_period: float) -> torch.Tensor:
    """Sinusoidal embedding (B,) -> (B, channels): [sin(t·f_k) | cos(t·f_k)],
    f_k = max_period^(-k/half), k = 0…half-1."""
    half = channels // 2
    exponent = torch.arange(half, dtype=torch.float32, device=t.device) * (-math.log(max_period) / half)
    args = t.float()[:, None] * torch.exp(exponent)[None]
    return torch.cat([torch.sin(args), torch.cos(args)], dim=1)


class TimeEmbedding(nn.Module):
    """(B,) network times -> (B, time_embed_dim): sinusoid → Linear → act → Linear."""

    def __init__(self, config: UNetConfig):
        super().__init__()
        self.channels = config.time_channels
        self.max_period = config.time_max_period
        self.activation = config.activation
        self.fc1 = nn.Linear(config.time_channels, config.time_embed_dim)
        self.fc2 = nn.Linear(config.time_embed_dim, config.time_embed_dim)

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        emb = timestep_embedding(t, self.channels, self.max_period).to(self.fc1.weight.dtype)
        return self.fc2(_activation(self.activation)(self.fc1(emb)))


class Level(nn.Module):
    """One resolution level of the encoder or decoder: blocks, optional attention after each
    block, and an optional resampler."""

    def __init__(self, blocks: list[nn.Module], attentions: list[nn.Module], resample: nn.Module | None):
        super().__init__()
        self.blocks = nn.ModuleList(blocks)
        self.attentions = nn.ModuleList(attentions)
        self.resample = resample


class MidBlock(nn.Module):
    def __init__(self, channels: int, config: UNetConfig):
        super().__init__()
        block = BLOCKS[config.block]
        activation = config.mid_activation or config.activation
        self.block_1 = block(channels, channels, config, activation)
        self.attention = SelfAttention(channels, config) if config.mid_attention else None
        self.block_2 = block(channels, channels, config, activation)

    def forward(self, x: torch.Tensor, temb: torch.Tensor) -> torch.Tensor:
        x = self.block_1(x, temb)
        if self.attention is not None:
            x = self.attention(x)
        return self.block_2(x, temb)


BLOCKS = {"convnext": ConvNextBlock, "resnet": ResNetBlock}


class UNet(nn.Module):
    """The U-Net of `config`: forward(x (B, C_in, H, W), t (B,) or scalar timesteps in 0…999)
    -> (B, C_out, H, W). H and W must be divisible by 2^(levels-1)."""

    def __init__(self, config: UNetConfig):
        super().__init__()
        self.config = config
        widths = config.widths
        levels = len(widths)
        block = BLOCKS[config.block]

        patch_pixels = config.patch_size ** 2
        self.conv_in = nn.Conv2d(config.in_channels * patch_pixels, widths[0], 3, padding=1)
        self.time_embed = TimeEmbedding(config)
        skips = [widths[0]]
        channels = widths[0]
        self.down = nn.ModuleList()
        for i, width in enumerate(widths):
            blocks, attentions = [], []
            for _ in range(config.blocks_down):
                blocks.append(block(channels, width, config, config.activation))
                channels = width
                if i in config.attention_levels:
                    attentions.append(SelfAttention(width, config))
                skips.append(width)
            resample = None
            if i != levels - 1:
                resample = Downsample(width, config.downsample_padding)
                skips.append(width)
            self.down.append(Level(blocks, attentions, resample))

        self.mid = MidBlock(channels, config)

        up = []
        for i in reversed(range(levels)):
            width = widths[i]
            blocks, attentions = [], []
            for _ in range(config.blocks_up):
                blocks.append(block(channels + skips.pop(), width, config, config.activation))
                channels = width
                if i in config.attention_levels:
                    attentions.append(SelfAttention(width, config))
            up.append(Level(blocks, attentions, Upsample(width) if i != 0 else None))
        # up[i] is level i, like down[i]; the decoder runs it from the last level to the first.
        self.up = nn.ModuleList(reversed(up))

        self.norm_out = group_norm(config, widths[0])
        self.conv_out = nn.Conv2d(widths[0], config.out_channels * patch_pixels, 3, padding=1)

    def network_time(self, t: torch.Tensor | float, batch: int, device: torch.device) -> torch.Tensor:
        """Timesteps (scalar or (B,)) -> (B,) float32 values the embedding sees (t · scale)."""
        t = torch.as_tensor(t, device=device)
        if not t.is_floating_point():
            t = t.to(torch.float32)
        if t.ndim == 0:
            t = t.expand(batch)
        if t.shape != (batch,):
            raise ValueError(f"UNet: timesteps must be a scalar or shape ({batch},), got {tuple(t.shape)}")
        return (t * self.config.timestep_scale).to(torch.float32)

    def forward(self, x: torch.Tensor, t: torch.Tensor | float) -> torch.Tensor:
        config = self.config
        if x.ndim != 4 or x.shape[1] != config.in_channels:
            raise ValueError(
                f"UNet: expected input (B, {config.in_channels}, H, W), got {tuple(x.shape)}"
            )
        factor = config.size_multiple
        if x.shape[2] % factor or x.shape[3] % factor:
            raise ValueError(
                f"UNet: height and width must be multiples of {factor}, got {tuple(x.shape[2:])}"
            )
        temb = self.time_embed(self.network_time(t, x.shape[0], x.device))
        if config.patch_size > 1:
            x = F.pixel_unshuffle(x, config.patch_size)
        x = self.conv_in(_channels_last(x))
        skips = [x]
        for level in self.down:
            for j, block in enumerate(level.blocks):
                x = block(x, temb)
                if level.attentions:
                    x = level.attentions[j](x)
                skips.append(x)
            if level.resample is not None:
                x = level.resample(x)
                skips.append(x)
        x = self.mid(x, temb)
        for level in reversed(self.up):
            for j, block in enumerate(level.blocks):
                x = block(torch.cat([x, skips.pop()], dim=1), temb)
                if level.attentions:
                    x = level.attentions[j](x)
            if level.resample is not None:
                x = level.resample(x)
        x = self.conv_out(_activate_(_group_norm(x, self.norm_out), config.activation))
        if config.patch_size > 1:
            x = F.pixel_shuffle(x, config.patch_size)
        return x.contiguous()


def keep_large_allocations() -> bool:
    """Make glibc's malloc keep freed large blocks for reuse instead of returning them to the
    OS (process-wide; RSS then stays at its peak). On CPU, activations above 32 MB (every
    level-0 tensor at 256²) are otherwise mmap-ed fresh each time and pay a page fault per
    4 KiB on first touch, which makes memory-bound ops several times slower. Returns False
    where the C library has no `mallopt` (not glibc)."""
    name = ctypes.util.find_library("c")
    try:
        mallopt = ctypes.CDLL(name).mallopt
    except (OSError, AttributeError, TypeError):
        return False
    m_trim_threshold, m_mmap_threshold = -1, -3
    return bool(mallopt(m_mmap_threshold, 1 << 30)) and bool(mallopt(m_trim_threshold, (1 << 31) - 1))


def release_free_memory() -> bool:
    """Hand the heap's free pages back to the OS (glibc's `malloc_trim(0)`), e.g. between a
    capture's sampling and its ranking, whose allocations differ in size: under
    `keep_large_allocations` the sampler's freed blocks would otherwise stay resident beside
    the ranking's. Returns False where the C library has no `malloc_trim`."""
    try:
        return bool(ctypes.CDLL(ctypes.util.find_library("c")).malloc_trim(0))
    except (OSError, AttributeError, TypeError):
        return False


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())
