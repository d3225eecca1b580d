"""Capture: photo(s) in, ranked replicates out (DESIGN §1, §7).

`conditions` (photos → the model's condition tensor), `lpips` and `ranking` (render error:
each replicate re-rendered under the capture lighting, LPIPS against the photo),
`photo_guidance` (the optional photo-consistency step while sampling), `baselines`
(non-diffusion estimates scored like replicates), `uncertainty` (the replicates' spread),
`output` (the capture folder), `runtime` (device, memory planning, precision), and `pipeline`,
the capture itself, whose API is this package's: `capture(photo, ...)`.
"""

from matview.capture.pipeline import (
    DEFAULT_MODELS,
    DEFAULT_RESOLUTION,
    PRECISIONS,
    RANKING_FILE,
    CaptureResult,
    auto_batch_size,
    autocast_dtype,
    capture,
    check_capture_output,
    check_photos,
    default_resolution,
    load_photos,
    resolve_model,
    seed_folder_name,
    write_capture,
)

__all__ = [
    "DEFAULT_MODELS", "DEFAULT_RESOLUTION", "PRECISIONS", "RANKING_FILE", "CaptureResult", "auto_batch_size",
    "autocast_dtype", "capture", "check_capture_output", "check_photos", "default_resolution", "load_photos", "resolve_model", "seed_folder_name",
    "write_capture",
]
