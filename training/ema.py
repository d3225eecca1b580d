"""Exponential moving average of network weights, with its half-life measured in samples.

As in EDM2/Karras et al.: per step, `ema <- beta * ema + (1 - beta) * weights` with
beta = 0.5 ** (batch_size / half_life). While training is young the half-life is capped at
`rampup * samples_seen`, so a short run's average is not dominated by its random start.
"""

from __future__ import annotations

import torch
from torch import nn


class EMA:
    """A float32 shadow copy of a network's parameters and floating buffers.

    Args:
        network: the (unwrapped) network whose weights are averaged.
        half_life_samples: samples after which an old weight's share has halved.
        rampup: cap the half-life at rampup * samples seen so far (None: no cap).
    """

    def __init__(self, network: nn.Module, *, half_life_samples: float, rampup: float | None = 0.05):
        if half_life_samples <= 0:
            raise ValueError(f"half_life_samples must be > 0, got {half_life_samples}")
        if rampup is not None and rampup <= 0:
            raise ValueError(f"rampup must be > 0 or None, got {rampup}")
        self.half_life_samples = float(half_life_samples)
        self.rampup = rampup
        self.samples_seen = 0
        self.shadow = {name: value.detach().float().clone() for name, value in _averaged(network)}

    def decay(self, batch_size: int) -> float:
        """beta for a step of `batch_size` samples, given the samples seen before that step."""
        half_life = self.half_life_samples
        if self.rampup is not None:
            half_life = min(half_life, (self.samples_seen + batch_size) * self.rampup)
        return 0.5 ** (batch_size / max(half_life, 1e-8))

    @torch.no_grad()
    def update(self, network: nn.Module, *, batch_size: int) -> None:
        """Fold the network's current weights in after an optimiser step of `batch_size` samples."""
        beta = self.decay(batch_size)
        for name, value in _averaged(network):
            self.shadow[name].lerp_(value.detach().float(), 1.0 - beta)
        self.samples_seen += batch_size

    @torch.no_grad()
    def copy_to(self, network: nn.Module) -> None:
        """Write the averaged weights into `network` (same architecture)."""
        for name, value in _averaged(network):
            value.copy_(self.shadow[name].to(value.dtype))

    def state_dict(self) -> dict:
        return {
            "half_life_samples": self.half_life_samples,
            "rampup": self.rampup,
            "samples_seen": self.samples_seen,
            "shadow": dict(self.shadow),
        }

    def load_state_dict(self, state: dict) -> None:
        missing = set(self.shadow) ^ set(state["shadow"])
        if missing:
            raise ValueError(f"EMA state does not match the network; differing entries: {sorted(missing)[:5]}")
        self.half_life_samples = float(state["half_life_samples"])
        self.rampup = state["rampup"]
        self.samples_seen = int(state["samples_seen"])
        for name, value in state["shadow"].items():
            self.shadow[name].copy_(value)


def _averaged(network: nn.Module):
    """(name, tensor) for every parameter and floating-point buffer, in a stable order."""
    yield from network.named_parameters()
    for name, buffer in network.named_buffers():
        if buffer.is_floating_point():
            yield name, buffer
