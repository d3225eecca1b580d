"""LPIPS v0.1 with the AlexNet backbone (Zhang et al. 2018), in plain torch.

The weights ship with the package (`matview/weights/lpips_alex_v0.1.safetensors`, made by
`scripts/convert_lpips_weights.py`; sources and licences in `matview/weights/PROVENANCE.md`).
Images are (..., 3, H, W) in [0, 1]; they are mapped to [-1, 1], then shifted and scaled
per channel as LPIPS does before AlexNet. The distance is the sum over the five ReLU layers of
the spatially averaged, linearly weighted squared difference of channel-normalised features.
"""

from __future__ import annotations

from collections.abc import Iterator
from importlib import resources

import torch
from safetensors.torch import load
from torch import nn
from torch.nn import functional as F

WEIGHTS_FILE = "lpips_alex_v0.1.safetensors"
CHANNELS = (64, 192, 384, 256, 256)
MIN_SIZE = 31  # smallest side AlexNet's 11x11/4 conv and two 3x3/2 max-pools leave non-empty
# LPIPS' ScalingLayer: inputs in [-1, 1] become (x - shift) / scale.
SHIFT = (-0.030, -0.088, -0.188)
SCALE = (0.458, 0.448, 0.450)


class LPIPS(nn.Module):
    """LPIPS(AlexNet, v0.1). `forward(a, b)`: (N, 3, H, W) in [0, 1] each -> (N,) distances.

    The parameters are frozen (requires_grad False); gradients flow to the inputs.
    Built with `pretrained=False` it has random weights (for shape checks only).
    """

    def __init__(self, pretrained: bool = True):
        super().__init__()
        self.convs = nn.ModuleList(
            [
                nn.Conv2d(3, 64, 11, stride=4, padding=2),
                nn.Conv2d(64, 192, 5, padding=2),
                nn.Conv2d(192, 384, 3, padding=1),
                nn.Conv2d(384, 256, 3, padding=1),
                nn.Conv2d(256, 256, 3, padding=1),
            ]
        )
        self.lins = nn.ModuleList([nn.Conv2d(c, 1, 1, bias=False) for c in CHANNELS])
        self.register_buffer("shift", torch.tensor(SHIFT).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("scale", torch.tensor(SCALE).view(1, 3, 1, 1), persistent=False)
        if pretrained:
            self.load_state_dict(load_bundled_weights())
        self.requires_grad_(False)
        self.eval()

    def features(self, x: torch.Tensor) -> list[torch.Tensor]:
        """The five AlexNet ReLU activations of (N, 3, H, W) network input."""
        return list(self._layers(x))

    def _layers(self, x: torch.Tensor) -> Iterator[torch.Tensor]:
        """The activations one layer at a time (each can be freed before the next is made)."""
        for i, conv in enumerate(self.convs):
            if i in (1, 2):
                x = F.max_pool2d(x, kernel_size=3, stride=2)
            x = conv(x).relu_()
            yield x

    def forward(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        check_images(a, "a")
        check_images(b, "b")
        if a.shape != b.shape:
            raise ValueError(f"LPIPS needs images of the same shape, got {tuple(a.shape)} and {tuple(b.shape)}")
        x = (torch.cat([a, b]) * 2 - 1 - self.shift) / self.scale
        total = 0
        for lin, feature in zip(self.lins, self._layers(x)):
            total = total + _layer_distance(lin, feature)
            del feature
        return total


# Most feature values (channels × rows × width, per image) normalised and compared at once: a
# band of rows, so that a 2048² pair holds one layer's activations, not four copies of them
BAND_VALUES = 1 << 22


def _layer_distance(lin: nn.Conv2d, feature: torch.Tensor) -> torch.Tensor:
    """One layer's term of the distance: (2N, C, h, w) activations of [a; b] -> (N,), the
    spatial mean of the weighted squared difference of channel-normalised features."""
    first, second = feature.chunk(2)
    channels, height, width = feature.shape[1:]
    rows = max(1, BAND_VALUES // (channels * width))
    total = 0
    for top in range(0, height, rows):
        band_a, band_b = (unit_channels(part[:, :, top : top + rows]) for part in (first, second))
        total = total + lin((band_a - band_b).square()).sum(dim=(1, 2, 3))
    return total / (height * width)


def unit_channels(feature: torch.Tensor) -> torch.Tensor:
    """(N, C, h, w) activations scaled to unit length over channels (LPIPS' normalisation)."""
    return feature / (feature.square().sum(dim=1, keepdim=True).sqrt() + 1e-10)


def load_bundled_weights() -> dict[str, torch.Tensor]:
    data = resources.files("matview.weights").joinpath(WEIGHTS_FILE).read_bytes()
    return load(data)


def check_images(x: torch.Tensor, name: str) -> None:
    if not isinstance(x, torch.Tensor):
        raise ValueError(f"LPIPS input {name} must be a torch tensor, got {type(x).__name__}")
    if x.ndim < 3 or x.shape[-3] != 3:
        raise ValueError(f"LPIPS input {name} must have shape (..., 3, H, W), got {tuple(x.shape)}")
    if min(x.shape[-2:]) < MIN_SIZE:
        raise ValueError(f"LPIPS input {name} is {x.shape[-1]}x{x.shape[-2]} px; AlexNet needs at least {MIN_SIZE}x{MIN_SIZE}")


_models: dict[torch.device, LPIPS] = {}


def model_on(device: torch.device | str) -> LPIPS:
    """The bundled LPIPS model on `device`, built once per device."""
    device = torch.device(device)
    if device.type == "cuda" and device.index is None:
        device = torch.device("cuda", torch.cuda.current_device())
    if device not in _models:
        _models[device] = LPIPS().to(device)
    return _models[device]


def lpips_distance(a: torch.Tensor, b: torch.Tensor, *, device: torch.device | str | None = None) -> torch.Tensor:
    """LPIPS(AlexNet, v0.1) of images a, b: (..., 3, H, W) in [0, 1] -> (...) float32.

    Leading dimensions broadcast against each other. `device` defaults to a's device; the
    result lives there. Works under `torch.no_grad()` and differentiably (gradients reach a, b).
    """
    check_images(a, "a")
    check_images(b, "b")
    if a.shape[-2:] != b.shape[-2:]:
        raise ValueError(f"LPIPS needs images of the same size, got {a.shape[-1]}x{a.shape[-2]} and {b.shape[-1]}x{b.shape[-2]}")
    device = torch.device(device) if device is not None else a.device
    a, b = torch.broadcast_tensors(a.to(device, torch.float32), b.to(device, torch.float32))
    batch = a.shape[:-3]
    distances = model_on(device)(a.reshape(-1, *a.shape[-3:]), b.reshape(-1, *b.shape[-3:]))
    return distances.reshape(batch)
