"""Rendering: the stateless torch GGX of DESIGN §3 (`matview.render.ggx`, whose API is this
package's), equirectangular environment lighting (`envlight`) and the moderngl renderers
(`gl`: the headless GGX of the explorer and eval, the displaced-surface 3D view); `renderers`:
one interface over both GGX renderers (`open_renderer("auto" | "gl" | "torch")`)."""

from matview.core.geometry import (  # the capture geometry's constants, where renderer users look
    DEFAULT_CAMERA_DISTANCE,
    DISPLAY_GAMMA,
    DOME_RADIUS,
    auto_exposure,
    distance_to_fov,
    fov_to_distance,
    to_display,
)
from matview.render.ggx import (
    BAND_ELEMENTS,
    DOME_SOBOL_SEED,
    colocated,
    dome_angles,
    dome_lights,
    halfway_map,
    pixel_positions,
    render,
    render_colocated,
    render_dome,
    shade,
)
from matview.render.renderers import RENDERERS, TorchRenderer, open_renderer

__all__ = [
    "BAND_ELEMENTS", "DEFAULT_CAMERA_DISTANCE", "DISPLAY_GAMMA", "DOME_RADIUS", "DOME_SOBOL_SEED", "auto_exposure",
    "colocated", "distance_to_fov", "dome_angles", "dome_lights", "fov_to_distance", "halfway_map",
    "pixel_positions", "render", "render_colocated", "render_dome", "shade", "to_display",
    "RENDERERS", "TorchRenderer", "open_renderer",
]
