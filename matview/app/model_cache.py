"""Models the explorer keeps loaded between runs (`ModelCache`), and the import of the capture
pipeline that a page starts before its first Sample (`import_capture`)."""

from __future__ import annotations

import os
import threading
from typing import Any, Callable


def import_capture() -> None:
    """Import torch and the capture pipeline (seconds on a busy CPU) so the first Sample does not wait for it."""
    import matview.capture  # noqa: F401
    import matview.capture.ranking  # noqa: F401


class ModelCache:
    """Models the explorer has loaded, by (name or path or None for the embedded default,
    variant): a Sample does not load the model again (0.1–0.4 s) and the first one finds the
    network's kernels already prepared (`warm_up`)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._loaded: dict[tuple[str | None, str], tuple[Any, str]] = {}

    def get(self, model: Any, variant: Any, warn: Callable[[str], None]) -> tuple[Any, str | None]:
        """(the model to sample with, its label for the session database; None: capture's)."""
        if model is not None and not isinstance(model, (str, os.PathLike)):
            return model, None  # a loaded model: as given
        from matview.capture.pipeline import resolve_model

        key = (None if model is None else str(model), variant.name)
        with self._lock:
            if key not in self._loaded:
                self._loaded[key] = resolve_model(model, variant, warn)
            return self._loaded[key]

    def warm_up(self, model: Any, variant: Any, settings: Any, device: str | None,
                warn: Callable[[str], None]) -> None:
        """Load the model and run its network once at the size of the first preview's calls
        (settings: the run's `CaptureSettings`, whose sizes decide it)."""
        import torch

        from matview.capture.pipeline import PREVIEW_CHUNKS, capture_sizes, resolve_device

        network, _ = self.get(model, variant, warn)
        device = resolve_device(device or None)
        network = network.to(device)
        _, size = capture_sizes(settings, network)
        channels = getattr(network, "condition_channels", 0)
        x = torch.zeros(PREVIEW_CHUNKS[0], 10, size, size, device=device)
        cond = torch.zeros(1, channels, size, size, device=device) if channels else None
        with torch.inference_mode():
            network(x, torch.zeros(PREVIEW_CHUNKS[0], device=device), cond)
