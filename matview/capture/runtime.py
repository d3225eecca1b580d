"""Where and how a capture runs: the device (`resolve_device`), memory planning (the replicates
per sampler batch, `auto_batch_size`; a tiled capture's batches and windows per network call,
`plan_tiled_batches`) and precision (the network's autocast type, `autocast_dtype`, and the
network under it, `_AutocastModel`)."""

from __future__ import annotations

import functools
import os
from typing import Any

import torch
from torch import Tensor

from matview.capture.photo_guidance import GUIDANCE_BYTES_PER_PIXEL, GUIDANCE_PIXELS
from matview.core.settings import PRECISIONS

MAX_WINDOWS_PER_CALL = 256  # tiled diffusion: windows (times replicates) per network call, memory permitting


def resolve_device(device: str | torch.device | None) -> torch.device:
    """The device capture runs on: the given one, else cuda when available, else cpu."""
    return torch.device(device if device is not None else ("cuda" if torch.cuda.is_available() else "cpu"))


def activation_bytes(model: Any, size: int) -> int:
    """Rough bytes of network activations for one size² input: 40 live feature maps of the
    widest full-resolution level."""
    config = model.unet.config if hasattr(model, "unet") else None
    widths = config.widths if config else (128,)
    top = size // (config.patch_size if config else 1)
    return 40 * max(widths[0] * top**2, widths[-1] * (top // 2 ** (len(widths) - 1)) ** 2) * 4


def available_memory(device: torch.device) -> int:
    """Bytes free on `device` (CUDA: the allocator's view; CPU: available physical pages)."""
    if device.type == "cuda":
        return torch.cuda.mem_get_info(device)[0]
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return 8 << 30


def auto_batch_size(model: Any, resolution: int, num_seeds: int, device: torch.device) -> int:
    """Replicates per sampler batch: all of them unless the activations would not fit in
    about a quarter of the free memory (`activation_bytes` per replicate)."""
    return max(1, min(num_seeds, int(available_memory(device) // 4 // activation_bytes(model, resolution))))


# Full-resolution stacks of 10 maps a tiled capture holds per replicate while it samples (the
# state, the x0 estimate, the sampler's step and noise, the windows' blend sum and result, the
# condition's crops; measured, benchmarks/README.md), and what photo guidance adds
TILED_STATE_STACKS = 8
GUIDED_STATE_STACKS = 3


def plan_tiled_batches(model: Any, resolution: int, window: int, num_seeds: int, device: torch.device, *,
                       batch_size: int | None = None, guided: bool = False, memory: int | None = None) -> tuple[int, int]:
    """(replicates per sampler batch, windows per replicate per network call) of a tiled capture
    that fits in `memory` bytes (default: half the available memory): the finished replicates
    (one full-resolution map stack each, kept for the ranking), a batch's full-resolution maps
    (TILED_STATE_STACKS, + GUIDED_STATE_STACKS and one guidance chunk when guided) and the
    network's windows (`activation_bytes`), at least one replicate and one window a replicate
    per call. A given batch_size is kept and only the windows per call fit to it."""
    per_window = activation_bytes(model, window)
    stack = 10 * resolution**2 * 4
    per_replicate = (TILED_STATE_STACKS + (GUIDED_STATE_STACKS if guided else 0)) * stack
    budget = (available_memory(device) // 2 if memory is None else int(memory)) - num_seeds * stack
    if guided:
        budget -= GUIDANCE_PIXELS * GUIDANCE_BYTES_PER_PIXEL
    if batch_size is None:
        batch_size = max(1, min(num_seeds, budget // (per_replicate + per_window)))
    windows = (budget - batch_size * per_replicate) // (batch_size * per_window)
    return int(batch_size), int(max(1, min(windows, MAX_WINDOWS_PER_CALL // batch_size)))


def runs_per_item(photo_guidance: float, device: torch.device) -> bool:
    """Whether the network runs one replicate a call (`_AutocastModel` per_item): always for a
    guided capture (its replicates then do not depend on the batch), and on a CPU for every
    capture: one 256² replicate a call is faster there than a batch of 10 (measured on this
    project's Zen 4 CPU, one thread, interleaved: 2.3× in fp32, 1.6× in bf16; at 128² 1.7× and
    1.2×; at 64² the same), as the activations of one replicate stay in cache."""
    return bool(photo_guidance) or device.type == "cpu"


def autocast_dtype(precision: str, device: torch.device, *, per_item: bool = False) -> torch.dtype | None:
    """The network's autocast type: "auto" is bf16 on CUDA, and on a CPU with bf16 instructions
    (`cpu_has_bf16`) when the network runs one replicate a call (`per_item`, `runs_per_item`),
    float32 (None) elsewhere. On the CPU, batched bf16 calls would round differently from single
    ones by a bf16 step now and then, so the replicates would depend on the batch; measured, the
    default guided capture in bf16 scores as in float32 (benchmarks/README.md, "Quality versus
    time": dome LPIPS −0.0006 [−0.0019, +0.0003]) in ~0.9 of the time."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")
    if precision == "bf16":
        return torch.bfloat16
    if precision == "auto" and (device.type == "cuda" or (device.type == "cpu" and per_item and cpu_has_bf16())):
        return torch.bfloat16
    return None


@functools.cache
def cpu_has_bf16() -> bool:
    """Whether this CPU has bf16 instructions oneDNN uses (AVX-512 BF16, AMX)."""
    try:
        return bool(torch.backends.mkldnn.is_available() and torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        return False


class _AutocastModel:
    """The network under autocast to `dtype` (None: as is); the sampler's arithmetic stays float32.

    per_item: run the network on one batch item at a time. Batched convolutions round
    differently from single ones (~1e-6), and photo guidance's Adam steps amplify that to
    visible differences (measured before: up to 57/255 in diffuse and 40/255 in specular between
    a seed captured alone and in a batch of 3, `photo_guidance`); one item a call gives each
    replicate the same arithmetic whatever the batch, the preview's chunks or the tiled windows
    a call holds. On this CPU it costs nothing (6 guided 128² replicates: 7.1-7.8 s one at a
    time, 7.3-8.1 s in one batch)."""

    def __init__(self, model: Any, device: torch.device, dtype: torch.dtype | None, *, per_item: bool = False) -> None:
        self.model, self.device, self.dtype, self.per_item = model, device, dtype, per_item

    def __call__(self, y: Tensor, t: Tensor, cond: Tensor | None) -> Tensor:
        if not self.per_item or len(y) == 1:
            return self._network(y, t, cond)
        t = torch.as_tensor(t, device=y.device).expand(len(y))
        per_item_cond = cond is not None and cond.shape[0] == len(y)
        return torch.cat([self._network(y[i : i + 1], t[i : i + 1], cond[i : i + 1] if per_item_cond else cond)
                          for i in range(len(y))])

    def _network(self, y: Tensor, t: Tensor, cond: Tensor | None) -> Tensor:
        if self.dtype is not None:
            with torch.autocast(self.device.type, dtype=self.dtype):
                return self.model(y, t, cond).float()
        return self.model(y, t, cond)
