"""Tiled diffusion: sample maps larger than the network's training size (MultiDiffusion-style).

At every sampler step `TiledDenoiser` runs the denoiser on overlapping windows of `window`²
pixels that cover the full-resolution state, each with the condition cropped from the
full-resolution condition (so a window's halfway map is the geometry of that part of the
photo, not a centred one), and blends the windows' x0 estimates with weights that fall off
linearly over the `overlap` pixels next to a window's inner edges (borders of the image keep
full weight). The sampler itself runs unchanged on the full state (Bar-Tal et al. 2023,
"MultiDiffusion": the blended estimate is the least-squares fit to all windows' estimates).
With `wrap=True` the state is a torus (tileable captures, `matview.capture.tileable`): windows also
straddle the right and bottom edges and continue at the left and top, and every window fades
at both ends, so no edge of the maps is special.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor
from torch.nn import functional as F

Denoiser = Callable[[Tensor, Tensor, "Tensor | None"], Tensor]


def window_starts(size: int, window: int, overlap: int) -> list[int]:
    """Offsets of windows of `window` covering 0..size with at least `overlap` shared pixels
    between neighbours, spread evenly, the first at 0 and the last ending at `size`."""
    if window >= size:
        return [0]
    if not 0 <= overlap < window:
        raise ValueError(f"overlap must be in 0..{window - 1} for windows of {window}, got {overlap}")
    stride = window - overlap
    count = -(-(size - window) // stride) + 1
    return [round(i * (size - window) / (count - 1)) for i in range(count)]


def wrapped_window_starts(size: int, window: int, overlap: int) -> list[int]:
    """Offsets in 0..size-1 of windows of `window` around a circle of `size` pixels (a window
    past the end continues at 0), neighbours sharing at least `overlap` pixels, spread evenly."""
    if not 0 <= overlap < window:
        raise ValueError(f"overlap must be in 0..{window - 1} for windows of {window}, got {overlap}")
    count = -(-size // (window - overlap))
    return [round(i * size / count) for i in range(count)]


def ramp(length: int, overlap: int, fade_start: bool, fade_end: bool) -> Tensor:
    """(length,) weights: 1 inside, rising linearly over `overlap` pixels at a faded end
    (from 1/(overlap+1), never 0, so every pixel has weight)."""
    weights = torch.ones(length, dtype=torch.float64)
    if overlap > 0:
        edge = torch.arange(1, overlap + 1, dtype=torch.float64) / (overlap + 1)
        if fade_start:
            weights[:overlap] = torch.minimum(weights[:overlap], edge)
        if fade_end:
            weights[-overlap:] = torch.minimum(weights[-overlap:], edge.flip(0))
    return weights


class TiledDenoiser:
    """``denoiser(x, sigma, cond) -> x0`` over windows: x (N, C, H, W) of any size ≥ window,
    cond (1 or N, k, H, W) | None at the same size. `batch_size` windows go through the
    denoiser at a time (default: all of one replicate's windows)."""

    def __init__(self, denoiser: Denoiser, window: int, overlap: int | None = None, batch_size: int | None = None,
                 wrap: bool = False):
        if window < 8:
            raise ValueError(f"window must be at least 8 pixels, got {window}")
        self.denoiser = denoiser
        self.window = int(window)
        self.overlap = self.window // 4 if overlap is None else int(overlap)
        if not 0 <= self.overlap < self.window:
            raise ValueError(f"overlap must be in 0..{self.window - 1}, got {self.overlap}")
        self.batch_size = batch_size
        self.wrap = bool(wrap)

    def windows(self, height: int, width: int) -> list[tuple[int, int, Tensor]]:
        """[(top, left, weight (window, window) float64)] covering height × width (with `wrap`, a
        window may run past the bottom or right edge and continue at the top or left)."""
        if self.wrap:
            rows = wrapped_window_starts(height, self.window, self.overlap)
            columns = wrapped_window_starts(width, self.window, self.overlap)
            weight = ramp(self.window, self.overlap, True, True)
            return [(top, left, weight[:, None] * weight[None, :]) for top in rows for left in columns]
        rows, columns = window_starts(height, self.window, self.overlap), window_starts(width, self.window, self.overlap)
        out = []
        for top in rows:
            vertical = ramp(self.window, self.overlap, top > 0, top + self.window < height)
            for left in columns:
                horizontal = ramp(self.window, self.overlap, left > 0, left + self.window < width)
                out.append((top, left, vertical[:, None] * horizontal[None, :]))
        return out

    def __call__(self, x: Tensor, sigma: Tensor | float, cond: Tensor | None = None) -> Tensor:
        n, _, height, width = x.shape
        if height <= self.window and width <= self.window and not self.wrap:
            return self.denoiser(x, sigma, cond)
        if height < self.window or width < self.window:
            raise ValueError(f"tiled sampling needs maps at least the window ({self.window}²), got {height}×{width}")
        sigma = torch.as_tensor(sigma, dtype=torch.float32, device=x.device).flatten().expand(n)
        windows = self.windows(height, width)
        w = self.window
        if self.wrap:  # windows past the edges read the torus: pad right and bottom with its start
            x = F.pad(x, (0, w, 0, w), mode="circular")
            cond = None if cond is None else F.pad(cond, (0, w, 0, w), mode="circular")
        total = torch.zeros_like(x, dtype=torch.float32)
        weight_sum = torch.zeros((1, 1, *x.shape[-2:]), dtype=torch.float32, device=x.device)
        per_call = self.batch_size or len(windows)
        for start in range(0, len(windows), per_call):
            chunk = windows[start:start + per_call]
            crops = torch.cat([x[:, :, top:top + w, left:left + w] for top, left, _ in chunk])
            crop_cond = None
            if cond is not None:
                crop_cond = torch.cat([cond[:, :, top:top + w, left:left + w].expand(n, -1, -1, -1) for top, left, _ in chunk])
            estimates = self.denoiser(crops, sigma.repeat(len(chunk)), crop_cond).float()
            for index, (top, left, weight) in enumerate(chunk):
                weight = weight.to(device=x.device, dtype=torch.float32)
                total[:, :, top:top + w, left:left + w] += estimates[index * n:(index + 1) * n] * weight
                weight_sum[:, :, top:top + w, left:left + w] += weight
        if self.wrap:
            total, weight_sum = _fold_torus(total, height, width), _fold_torus(weight_sum, height, width)
        return (total / weight_sum).to(x.dtype)


def _fold_torus(padded: Tensor, height: int, width: int) -> Tensor:
    """(..., height + p, width + p) accumulated over a circularly padded torus -> (..., height,
    width): the padding's sums added back onto the rows and columns they wrap to."""
    out = padded[..., :height, :width].clone()
    right, bottom = padded.shape[-1] - width, padded.shape[-2] - height
    out[..., :, :right] += padded[..., :height, width:]
    out[..., :bottom, :] += padded[..., height:, :width]
    out[..., :bottom, :right] += padded[..., height:, width:]
    return out
