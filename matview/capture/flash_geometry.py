"""The flash geometry of a photo: what a phone's flash photo assumes, estimated from the photo (issue 26).

The paper's capture (DESIGN §3) assumes a 45° field of view, the flash exactly at the lens and a
light without distance falloff: a white flat Lambertian material then shades as cos θ, where θ
is the angle at the surface between the normal and the flash (~0.86 in the corners at d = 2.414).
A phone sees 65–80° (the cropped square somewhat less), its flash has 1/r² falloff and sits a
centimetre or so beside the lens, and its lens and flash beam add a radial gain. Each of these
darkens the photo towards its edges, and a capture that assumes the paper's geometry reads the
darkening as albedo: a hotspot baked into the diffuse map.

`FlashGeometry` holds an explicit, small description of the light a photo was taken under:

- `camera_distance` d: the camera at (0, 0, d) in units where the material spans [−1, 1]²
  (field of view 2·atan(1/d) across the square);
- `light_offset` (lx, ly): the flash at (lx, ly, d), beside the lens;
- `falloff`: the light's 1/r² falloff (a real flash), or none (the paper's unit light);
- `vignette` v: a smooth radial gain exp(v·ρ²), ρ² = x² + y² on the material (v < 0 darkens the
  corners: lens vignetting, the flash's beam pattern); 1 in the centre.

With falloff the flash's power is set so that a white Lambertian material right under the flash
shades to 1 (light_power = d²), as under the paper's unit light: albedos keep the brightness
convention of DESIGN §3 and only the shape of the shading changes. `FlashGeometry.paper(d)` is
the paper's geometry, and everything below is then exactly what it was before (`render` is
`render_colocated`, `reshade` the identity).

`estimate(photo, camera_distance=d)` fits (lx, ly) and v (and d itself when none is given) to the
photo's low-pass luminance (`FIT_GRID` blocks a side), taken as albedo × `shading` with the
albedo's own variation an outlier: log luminance = c + log shading(d, lx, ly) + v·ρ², a grid
search over the offset (`OFFSET_RANGE`) and, without a given d, the field of view (`FOV_RANGE`),
with c and v solved in closed form for each (weighted least squares, a small ridge on v, v
within `VIGNETTE_RANGE`), three rounds of robust (Cauchy) reweighting so texture and the
specular highlight pull it less, saturated blocks left out, then a finer grid around the best.
Where the paper's light explains the photo as well (`PAPER_TOLERANCE`) the paper's geometry is
returned, so a render in the paper's geometry stays as it is. ~0.05 s at 256² on one CPU core.

Limits, measured (tests/capture/test_flash_geometry.py, benchmarks/README.md): on a textured diffuse
material the fitted shading matches the true one within ~1 %; the field of view and the radial
gain both darken the corners, so without a given d the fit may trade one for the other (the
shading stays right, the fov does not); a broad specular sheen or a large-scale albedo pattern
looks like falloff, and the fit takes part of it for light.

How a capture uses it (`matview.capture.capture`, setting `flash_geometry`, default "paper"; with "estimate":
d as set by --camera-distance / --fov, the flash fitted; "estimate-fov" also fits d or takes it
from the EXIF focal length; "paper" is the old behaviour): the render-error ranking and photo
guidance render under the estimated light (`render`), so neither pushes the falloff into the
diffuse map. With `reshade_condition` the network is also conditioned on the photo re-shaded
into the paper's geometry (`reshade`: photo × shading_paper / shading, the estimated falloff and
vignette divided out, the paper's cos θ pattern multiplied in); it is off by default because on
the evaluation photos it made the dome LPIPS worse (the fit mistakes highlights and texture for
falloff, and the re-shading then spreads a highlight over the photo). The capture records the
estimate (`to_dict`) in its settings ("flash").
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from matview.core.geometry import DEFAULT_CAMERA_DISTANCE, distance_to_fov
from matview.core.maps import resize
from matview.core.settings import FLASH_GEOMETRIES
from matview.render.ggx import pixel_positions, render

#: the low-pass the fit works on: FIT_GRID x FIT_GRID block means of the photo's luminance
FIT_GRID = 24
#: the fields of view (degrees, across the square) the fit searches
FOV_RANGE = (20.0, 90.0)
#: the flash's offset from the lens the fit searches, in half-widths of the material, each axis
OFFSET_RANGE = 0.6
#: the radial gain's coefficient is kept within this range (exp(v·ρ²): 0.14–1.65 in the corners)
VIGNETTE_RANGE = (-1.0, 0.25)
#: ridge on the radial gain's coefficient (per unit weight): it takes what the geometry leaves
VIGNETTE_RIDGE = 0.002
#: photo values at or above this (any channel) are clipped: such blocks are left out of the fit
SATURATED = 0.99
#: Cauchy reweighting rounds and scale (in robust standard deviations of the log residual)
ROBUST_ROUNDS = 3
ROBUST_SCALE = 2.0
#: the network's input keeps at most this gain from the re-shading (corners of a dark photo)
MAX_RESHADE_GAIN = 4.0
#: the paper's geometry is kept when it fits the photo's log low-pass within this (mean squared) of the best fit
PAPER_TOLERANCE = 1e-4
MODES = FLASH_GEOMETRIES
#: `fitted_gain`: the block grid of its low-pass, the blocks' floor (darker ones are left out), its ridge
GAIN_CELLS = 16
GAIN_FLOOR = 1e-3
GAIN_RIDGE = 1e-3
#: the gain stays within 1/4…4 (where blocks are left out the quadratic extrapolates: unbounded, it
#: reached 1e-10 in a corner of henzler-0234 and the fit's gradient there overflowed)
GAIN_LOG_RANGE = math.log(4.0)
#: the diagonal of the 35 mm film frame (mm): EXIF's 35 mm-equivalent focal length refers to it
FILM_DIAGONAL = math.hypot(36.0, 24.0)


@dataclass(frozen=True)
class FlashGeometry:
    """The camera and flash of a photo (module doc). Frozen; `to_dict` / `from_dict` round-trip."""

    camera_distance: float = DEFAULT_CAMERA_DISTANCE
    light_offset: tuple[float, float] = (0.0, 0.0)
    falloff: bool = False
    vignette: float = 0.0
    source: str = "paper"  # how it was found: paper, fitted (all), given (distance given, flash fitted), exif
    #: the light beyond this geometry is fitted per replicate as a smooth gain (`fitted_gain`): re-renders
    #: compared with the photo are taken times it, so the maps need not carry the photo's extra falloff
    fitted_gain: bool = False

    def __post_init__(self) -> None:
        if not (isinstance(self.camera_distance, (int, float)) and 0 < self.camera_distance < math.inf):
            raise ValueError(f"camera distance must be a positive finite number, got {self.camera_distance!r}")
        offset = tuple(float(v) for v in self.light_offset)
        if len(offset) != 2 or not all(math.isfinite(v) for v in offset):
            raise ValueError(f"light offset must be two finite numbers (x, y), got {self.light_offset!r}")
        if not math.isfinite(self.vignette):
            raise ValueError(f"vignette must be finite, got {self.vignette!r}")
        object.__setattr__(self, "camera_distance", float(self.camera_distance))
        object.__setattr__(self, "light_offset", offset)
        object.__setattr__(self, "falloff", bool(self.falloff))
        object.__setattr__(self, "vignette", float(self.vignette))
        object.__setattr__(self, "fitted_gain", bool(self.fitted_gain))

    @classmethod
    def paper(cls, camera_distance: float = DEFAULT_CAMERA_DISTANCE) -> FlashGeometry:
        """The paper's geometry: flash at the lens, no falloff, no vignette (DESIGN §3)."""
        return cls(float(camera_distance))

    @property
    def is_paper(self) -> bool:
        """Whether the geometry (not `fitted_gain`) is the paper's: then `render` is `render_colocated`."""
        return not self.falloff and self.light_offset == (0.0, 0.0) and self.vignette == 0.0

    @property
    def fov(self) -> float:
        """Full field of view across the square, degrees."""
        return distance_to_fov(self.camera_distance)

    @property
    def light_position(self) -> tuple[float, float, float]:
        return (self.light_offset[0], self.light_offset[1], self.camera_distance)

    def gain(self, height: int, width: int, *, positions: Tensor | None = None, device=None,
             dtype: torch.dtype = torch.float32) -> Tensor:
        """(H, W) the radial gain exp(v·ρ²) at the pixels (or given surface points (3, H, W))."""
        points = pixel_positions(height, width, device=device, dtype=dtype) if positions is None else positions
        return torch.exp(self.vignette * (points[0].square() + points[1].square()))

    def render(self, svbrdf: Tensor, *, clip: bool = True, positions: Tensor | None = None) -> Tensor:
        """The flash photo of SVBRDFs (..., 10, H, W) under this geometry → (..., 3, H, W) linear:
        the GGX render of DESIGN §3 with the light at `light_position`, the camera at
        (0, 0, d), 1/r² falloff at power d² when `falloff`, times the radial gain. For the paper's
        geometry it is `render_colocated(svbrdf, d)`."""
        camera = torch.tensor([0.0, 0.0, self.camera_distance], dtype=svbrdf.dtype, device=svbrdf.device)
        light = torch.tensor(self.light_position, dtype=svbrdf.dtype, device=svbrdf.device)
        if self.is_paper:
            return render(svbrdf, light, camera, clip=clip, positions=positions)
        image = render(svbrdf, light, camera, clip=False, falloff=self.falloff,
                       light_power=self.camera_distance**2, positions=positions)
        if self.vignette != 0.0:
            height, width = svbrdf.shape[-2:]
            image = image * self.gain(height, width, positions=None if positions is None else positions.to(image),
                                      device=image.device, dtype=image.dtype)
        return image.clamp(0.0, 1.0) if clip else image

    def shading(self, height: int, width: int, *, device=None, dtype: torch.dtype = torch.float32) -> Tensor:
        """(H, W) the luminance of a white Lambertian flat material under this geometry, unclipped."""
        points = pixel_positions(height, width, device=device, dtype=dtype)
        lx, ly, lz = self.light_position
        squared = (points[0] - lx).square() + (points[1] - ly).square() + lz * lz
        cosine = lz / squared.sqrt()
        shading = cosine * (lz * lz / squared) if self.falloff else cosine
        return shading * self.gain(height, width, positions=points)

    def reshade(self, photo: Tensor) -> Tensor:
        """The photo (..., 3, H, W) as the paper's geometry at the same camera distance would show
        it: photo × shading_paper / shading (the identity for the paper's geometry), the gain
        capped at MAX_RESHADE_GAIN. What the network is conditioned on."""
        if self.is_paper:
            return photo
        height, width = photo.shape[-2:]
        ratio = (FlashGeometry.paper(self.camera_distance).shading(height, width, device=photo.device)
                 / self.shading(height, width, device=photo.device).clamp_min(1e-6))
        return photo * ratio.clamp(max=MAX_RESHADE_GAIN).to(photo.dtype)

    def to_dict(self) -> dict:
        """JSON values, what a capture records (with the field of view, for reading)."""
        return {"source": self.source, "camera_distance": round(self.camera_distance, 6),
                "fov": round(self.fov, 3), "light_offset": [round(v, 6) for v in self.light_offset],
                "falloff": self.falloff, "vignette": round(self.vignette, 6), "fitted_gain": self.fitted_gain}

    @classmethod
    def from_dict(cls, data: dict) -> FlashGeometry:
        return cls(float(data["camera_distance"]), tuple(data.get("light_offset", (0.0, 0.0))),
                   bool(data.get("falloff", False)), float(data.get("vignette", 0.0)), str(data.get("source", "given")),
                   bool(data.get("fitted_gain", False)))

    def compared(self, renders: Tensor, photo: Tensor) -> Tensor:
        """Renders (N, 3, H, W) under this geometry, unclipped, as they are compared with the photo
        (3, H, W): times `fitted_gain`'s gain (not differentiated: it is the light's, not the maps')
        when this geometry fits one, clipped to [0, 1]."""
        if self.fitted_gain:
            renders = renders * fitted_gain(renders.detach(), photo)
        return renders.clamp(0.0, 1.0)


def fitted_gain(renders: Tensor, photo: Tensor, *, cells: int = GAIN_CELLS) -> Tensor:
    """(N, 1, H, W) the smooth gain exp(q(x, y)), q a quadratic in the pixel coordinates (x, y in
    [−1, 1]) with q(0, 0) = 0, that takes each render's low-pass luminance (N, 3, H, W, linear) to
    the photo's (3, H, W; or one per render, (N, 3, H, W)): least squares on the log of `cells` ×
    `cells` block means, blocks that are black or partly saturated left out. The light a photo has beyond the assumed flash (a
    phone's falloff, vignette and offset flash is smooth and nearly log-quadratic) and the maps
    should not carry; q's constant term (the exposure) is fitted but not applied, so the maps keep
    the photo's brightness at the centre, where the flash points."""
    photos = photo.expand(len(renders), -1, -1, -1) if photo.ndim == 4 else photo[None].expand(len(renders), -1, -1, -1)
    # one replicate at a time: batched reductions would round differently with the batch's size
    return torch.cat([_fitted_gain(render[None], one[None], cells) for render, one in zip(renders, photos)])


def _fitted_gain(render: Tensor, photo: Tensor, cells: int) -> Tensor:
    """`fitted_gain` of one render (1, 3, H, W) and its photo (1, 3, H, W) → (1, 1, H, W)."""
    height, width = render.shape[-2:]
    block = max(1, min(height, width) // cells)
    render_grid = F.avg_pool2d(render.mean(dim=-3, keepdim=True), block)  # channel means: a ratio needs no weights
    render_blocks = render_grid.flatten()
    photo_blocks = F.avg_pool2d(photo.mean(dim=-3, keepdim=True), block).flatten()
    saturated = F.avg_pool2d((photo >= SATURATED).any(dim=-3, keepdim=True).to(render.dtype), block).flatten()
    usable = (render_blocks > GAIN_FLOOR) & (photo_blocks > GAIN_FLOOR) & (saturated == 0)
    target = photo_blocks.clamp_min(GAIN_FLOOR).log() - render_blocks.clamp_min(GAIN_FLOOR).log()
    design = _quadratic_basis(*render_grid.shape[-2:], render.dtype, render.device).flatten(1).T  # (blocks, 6)
    weighted = design * usable[:, None].to(render.dtype)
    normal = weighted.T @ design + GAIN_RIDGE * torch.eye(design.shape[1], dtype=render.dtype, device=render.device)
    coefficients = torch.linalg.solve(normal, weighted.T @ target)  # (6,): 1, x, y, x², y², xy
    basis = _quadratic_basis(height, width, render.dtype, render.device)
    exponent = (coefficients[1:, None, None] * basis[1:]).sum(dim=0)
    return torch.exp(exponent.clamp(-GAIN_LOG_RANGE, GAIN_LOG_RANGE))[None, None]


@functools.lru_cache(maxsize=8)
def _quadratic_basis(height: int, width: int, dtype: torch.dtype, device: torch.device) -> Tensor:
    """(6, H, W) 1, x, y, x², y², xy at the pixel centres, x and y in [−1, 1] (cached: a guided
    capture asks for the same one every iteration; read only, and an ordinary tensor even when
    first asked for under inference mode)."""
    with torch.inference_mode(False):
        y = (torch.arange(height, dtype=dtype, device=device) + 0.5) / height * 2 - 1
        x = (torch.arange(width, dtype=dtype, device=device) + 0.5) / width * 2 - 1
        y, x = torch.meshgrid(y, x, indexing="ij")
        return torch.stack([torch.ones_like(x), x, y, x * x, y * y, x * y])


def _luminance(photo: Tensor) -> Tensor:
    return 0.2126 * photo[0] + 0.7152 * photo[1] + 0.0722 * photo[2]


def _log_shading(points: Tensor, distances: Tensor, offsets: Tensor) -> Tensor:
    """log of the falloff shading (lz/r)³ (1 right under the flash) for every (distance, offset)
    pair: points (2, P), distances (D,), offsets (O, 2) → (D, O, P)."""
    lz = distances[:, None, None]
    squared = ((points[0][None, None] - offsets[None, :, 0:1]).square()
               + (points[1][None, None] - offsets[None, :, 1:2]).square() + lz.square())
    return 3 * torch.log(lz) - 1.5 * torch.log(squared)


def _solve(target: Tensor, log_shading: Tensor, rho2: Tensor, weights: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Per candidate, the weighted least-squares (c, v) of target ≈ log_shading + c + v·ρ² with a
    ridge on v, v within VIGNETTE_RANGE: (cost, c, v), each of the candidates' shape."""
    residual = target - log_shading  # (..., P)
    total = weights.sum()
    s_w, s_r = total, (weights * rho2).sum()
    s_rr = (weights * rho2 * rho2).sum() + VIGNETTE_RIDGE * total
    b_1 = (residual * weights).sum(-1)
    b_r = (residual * weights * rho2).sum(-1)
    determinant = s_w * s_rr - s_r * s_r
    v = ((s_w * b_r - s_r * b_1) / determinant).clamp(*VIGNETTE_RANGE)
    c = (b_1 - v * s_r) / s_w
    fitted = residual - c[..., None] - v[..., None] * rho2
    cost = (weights * fitted.square()).sum(-1) / total + VIGNETTE_RIDGE * v.square()
    return cost, c, v


@torch.no_grad()
def estimate(photo: Tensor, *, camera_distance: float | None = None, grid: int = FIT_GRID) -> FlashGeometry:
    """The flash geometry of a linear flash photo (3, H, W) of a flat material (module doc):
    camera distance (unless given), flash offset and radial gain, with falloff. A photo with
    too little to fit (nearly all saturated or black) gets the paper's geometry."""
    if photo.ndim != 3 or photo.shape[0] != 3:
        raise ValueError(f"flash geometry: expected a linear RGB photo (3, H, W), got {tuple(photo.shape)}")
    photo = photo.detach().to(torch.float32).cpu()
    grid = min(grid, photo.shape[-1], photo.shape[-2])
    low = resize(_luminance(photo)[None], grid)[0]
    saturated = resize((photo >= SATURATED).any(dim=0).float()[None], grid)[0] > 0
    valid = (~saturated) & (low > 1e-4)
    if valid.sum() < grid * grid // 4:
        return FlashGeometry.paper(DEFAULT_CAMERA_DISTANCE if camera_distance is None else camera_distance)
    points = pixel_positions(grid, grid)[:2].flatten(1)
    rho2 = points.square().sum(0)
    target = torch.log(low.clamp_min(1e-4)).flatten()
    base = valid.flatten().float()
    if camera_distance is None:
        fovs = torch.linspace(FOV_RANGE[0], FOV_RANGE[1], 15)
        distances = 1.0 / torch.tan(torch.deg2rad(fovs) / 2)
    else:
        distances = torch.tensor([float(camera_distance)])
    steps = torch.linspace(-OFFSET_RANGE, OFFSET_RANGE, 9)
    offsets = torch.cartesian_prod(steps, steps)
    log_shading = _log_shading(points, distances, offsets)
    weights = base
    for _ in range(ROBUST_ROUNDS):
        _, distance, offset, c, v = _search(target, log_shading, rho2, weights, distances, offsets)
        shading = _log_shading(points, torch.tensor([distance]), torch.tensor([offset]))[0, 0]
        residual = target - shading - c - v * rho2
        inliers = residual[base > 0]
        spread = 1.4826 * (inliers - inliers.median()).abs().median().clamp_min(1e-3)
        weights = base / (1 + (residual / (ROBUST_SCALE * spread)).square())
    # refine on a finer grid around the best candidate (a step either way)
    if camera_distance is None:
        fov = distance_to_fov(distance)
        span = (FOV_RANGE[1] - FOV_RANGE[0]) / 14
        fine_fovs = torch.linspace(max(FOV_RANGE[0], fov - span), min(FOV_RANGE[1], fov + span), 9)
        distances = 1.0 / torch.tan(torch.deg2rad(fine_fovs) / 2)
    step = 2 * OFFSET_RANGE / 8
    fine = torch.linspace(-step, step, 9)
    offsets = torch.cartesian_prod(fine + offset[0], fine + offset[1]).clamp(-OFFSET_RANGE, OFFSET_RANGE)
    cost, distance, offset, c, v = _search(target, _log_shading(points, distances, offsets), rho2, weights,
                                           distances, offsets)
    if camera_distance is not None:
        distance = float(camera_distance)  # as given, not its float32 rounding
    # the paper's light (no falloff, at the lens, no gain) where it explains the photo as well:
    # a render in the paper's geometry is left as it is
    paper = FlashGeometry.paper(DEFAULT_CAMERA_DISTANCE if camera_distance is None else camera_distance)
    residual = target - torch.log(paper.shading(grid, grid).flatten())
    mean = (weights * residual).sum() / weights.sum()
    if float((weights * (residual - mean).square()).sum() / weights.sum()) <= cost + PAPER_TOLERANCE:
        return paper
    # rounded as recorded (`to_dict`), so a capture's record gives back its geometry exactly
    if camera_distance is None:
        distance = round(distance, 6)
    return FlashGeometry(distance, (round(offset[0], 6), round(offset[1], 6)), True, round(v, 6),
                         "fitted" if camera_distance is None else "given")


def _search(target, log_shading, rho2, weights, distances, offsets):
    """The best (cost, distance, (lx, ly), c, v) over the grid of distances × offsets (`_log_shading`)."""
    cost, c, v = _solve(target, log_shading, rho2, weights)
    index = int(torch.argmin(cost))
    i, j = divmod(index, len(offsets))
    return float(cost[i, j]), float(distances[i]), (float(offsets[j, 0]), float(offsets[j, 1])), float(c[i, j]), float(v[i, j])


def exif_camera_distance(focal_35mm: float, record: dict) -> float | None:
    """The camera distance of the framed square of a photo whose EXIF says `focal_35mm` (35 mm
    equivalent focal length, which refers to the frame's diagonal): record is the framing's record
    (`matview.core.framing.FramedPhoto.record`, the photo's size and crop); None for a rectified
    photo (its square is not a part of the image plane)."""
    if not focal_35mm or record.get("corners") is not None or "size" not in record:
        return None
    width, height = record["size"]
    crop = record.get("crop")
    side = min(crop[2], crop[3]) if crop else min(width, height)
    # tan(half the square's fov) = tan(half the diagonal fov) · side / diagonal, and d = 1 / that
    return 2.0 * focal_35mm * math.hypot(width, height) / (FILM_DIAGONAL * side)


def resolve(mode: str, photo: Tensor | None, camera_distance: float, *, exif_distance: float | None = None) -> FlashGeometry:
    """The geometry a capture uses (setting `flash_geometry`): "paper" → `FlashGeometry.paper`;
    "fitted-gain" → the paper's, with the light beyond it fitted per replicate (`fitted_gain`);
    "estimate" → the flash fitted to `photo` at `camera_distance`; "estimate-fov" → also the
    distance: `exif_distance` when given (the photo's EXIF focal length), else fitted."""
    if mode not in MODES:
        raise ValueError(f"unknown flash geometry {mode!r}: expected one of {', '.join(MODES)}")
    if mode == "fitted-gain":
        return FlashGeometry(camera_distance, fitted_gain=True)
    if mode == "paper" or photo is None:
        return FlashGeometry.paper(camera_distance)
    if mode == "estimate-fov":
        if exif_distance is not None:
            geometry = estimate(photo, camera_distance=exif_distance)
            return FlashGeometry(geometry.camera_distance, geometry.light_offset, geometry.falloff,
                                 geometry.vignette, "exif")
        return estimate(photo)
    return estimate(photo, camera_distance=camera_distance)


__all__ = ["FlashGeometry", "MODES", "estimate", "exif_camera_distance", "fitted_gain", "resolve"]
