"""Defaults that the API, the CLI and the explorer share, in a module that imports nothing heavy
(the explorer reads them before torch is loaded). The capture settings' defaults live in
`matview.core.settings.CaptureSettings`; this module names the photo-guidance ones and holds
the measured cost of photo guidance."""

from __future__ import annotations

from matview.core.settings import CAPTURE, DEFAULT_PHOTO_GUIDANCE_ITERATIONS

# Photo guidance (matview.capture.photo_guidance): the strength `capture`, `matview capture` and the
# explorer use unless told otherwise (0: the paper's plain sampling), the Adam iterations of its
# photo-consistency step per sampler step, whether each sampler step's guidance starts where the
# previous one ended, and whether the photo's brightness is fitted (guidance and ranking) rather
# than taken as the assumed flash's. Their home is `matview.core.settings.CaptureSettings`;
# these names are kept for the code and notebooks that read them.
DEFAULT_PHOTO_GUIDANCE = CAPTURE.photo_guidance
DEFAULT_PHOTO_GUIDANCE_WARM_START = CAPTURE.photo_guidance_warm_start
DEFAULT_FIT_EXPOSURE = CAPTURE.fit_exposure
# Sampling time with photo guidance relative to plain sampling, by iterations per sampler step
# (small models on this project's 2-core CPU; matview.capture.photo_guidance, benchmarks/README.md).
MEASURED_TIME_FACTORS = {0: 1.0, 8: 1.6, 32: 3.5}


def time_factor(strength: float, iterations: int = DEFAULT_PHOTO_GUIDANCE_ITERATIONS) -> float:
    """About how many times plain sampling's time a capture with photo guidance `strength` and
    `iterations` takes (1 when the strength is 0): MEASURED_TIME_FACTORS, linear between and
    beyond its points."""
    if not strength:
        return 1.0
    points = sorted(MEASURED_TIME_FACTORS.items())
    for (x0, y0), (x1, y1) in zip(points, points[1:]):
        if iterations <= x1 or (x1, y1) == points[-1]:
            return y0 + (y1 - y0) * (iterations - x0) / (x1 - x0)
    raise AssertionError("unreachable")
