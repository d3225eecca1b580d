"""The SVBRDF type and pure map maths (torch only, no file I/O).

An SVBRDF is a float32 tensor of shape (..., 10, H, W) (DESIGN §2):

    channels 0-2  diffuse albedo, linear RGB in [0, 1]
    channels 3-5  specular albedo F0, linear RGB in [0, 1]
    channel  6    roughness r in [0, 1] (GGX alpha = r²)
    channels 7-9  unit tangent-space normal, OpenGL convention
                  (+x right, +y towards the image top, +z out of the surface), z > 0

The material is the plane z = 0 spanning [-1, 1]²; pixel (row i, col j) of an H×W map sits
at x = 2(j + 0.5)/W - 1, y = 1 - 2(i + 0.5)/H. Height fields use the same units, so a
height h(x, y) has normals ∝ (-∂h/∂x, -∂h/∂y, 1).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch

DIFFUSE = slice(0, 3)
SPECULAR = slice(3, 6)
ROUGHNESS = slice(6, 7)
NORMALS = slice(7, 10)
ALBEDOS_AND_ROUGHNESS = slice(0, 7)
NUM_CHANNELS = 10

DEFAULT_F0 = 0.04
"""Specular F0 of dielectrics used by the metal-rough conversion (the reference's 0.04)."""

Boundary = Literal["edge", "periodic"]


def _check_maps(tensor: torch.Tensor, channels: int, name: str) -> None:
    if not isinstance(tensor, torch.Tensor):
        raise ValueError(f"{name}: expected a torch.Tensor, got {type(tensor).__name__}")
    if tensor.dim() < 3 or tensor.shape[-3] != channels:
        raise ValueError(
            f"{name}: expected shape (..., {channels}, H, W), got {tuple(tensor.shape)}"
        )
    if not tensor.is_floating_point():
        raise ValueError(f"{name}: expected a floating-point tensor, got {tensor.dtype}")


@dataclass(frozen=True)
class SVBRDF:
    """A set of SVBRDF maps: a float32 tensor (..., 10, H, W) with named channel views.

    Other floating dtypes are converted to float32; anything else raises ValueError.
    Values are not range-checked (model estimates may stray); see `normalize_normals`
    and `from_model_space` for the clean-up the conventions require.
    """

    tensor: torch.Tensor

    def __post_init__(self) -> None:
        _check_maps(self.tensor, NUM_CHANNELS, "SVBRDF")
        if self.tensor.dtype != torch.float32:
            object.__setattr__(self, "tensor", self.tensor.float())

    @classmethod
    def from_parts(
        cls,
        diffuse: torch.Tensor,
        specular: torch.Tensor,
        roughness: torch.Tensor,
        normals: torch.Tensor,
    ) -> SVBRDF:
        """Stack diffuse (...,3,H,W), specular (...,3,H,W), roughness (...,1,H,W) and
        normals (...,3,H,W); leading dimensions broadcast, H and W must agree."""
        parts = {"diffuse": diffuse, "specular": specular, "roughness": roughness, "normals": normals}
        for (name, part), channels in zip(parts.items(), (3, 3, 1, 3)):
            _check_maps(part, channels, name)
        sizes = {name: tuple(part.shape[-2:]) for name, part in parts.items()}
        if len(set(sizes.values())) != 1:
            raise ValueError(f"SVBRDF.from_parts: maps differ in size (H, W): {sizes}")
        batch = torch.broadcast_shapes(*(part.shape[:-3] for part in parts.values()))
        expanded = [part.float().expand(*batch, *part.shape[-3:]) for part in parts.values()]
        return cls(torch.cat(expanded, dim=-3))

    @property
    def diffuse(self) -> torch.Tensor:
        """(..., 3, H, W) linear diffuse albedo."""
        return self.tensor[..., DIFFUSE, :, :]

    @property
    def specular(self) -> torch.Tensor:
        """(..., 3, H, W) linear specular albedo F0."""
        return self.tensor[..., SPECULAR, :, :]

    @property
    def roughness(self) -> torch.Tensor:
        """(..., 1, H, W) roughness r (GGX alpha = r²)."""
        return self.tensor[..., ROUGHNESS, :, :]

    @property
    def normals(self) -> torch.Tensor:
        """(..., 3, H, W) unit normals, OpenGL convention."""
        return self.tensor[..., NORMALS, :, :]

    @property
    def size(self) -> tuple[int, int]:
        """(H, W) of the maps."""
        return (int(self.tensor.shape[-2]), int(self.tensor.shape[-1]))

    @property
    def device(self) -> torch.device:
        return self.tensor.device

    def to(self, device: torch.device | str) -> SVBRDF:
        return SVBRDF(self.tensor.to(device))

    def resized(self, size: int | tuple[int, int]) -> SVBRDF:
        """Resample to `size` (area averaging when shrinking, bilinear when enlarging),
        then renormalise the normals."""
        maps = resize(self.tensor, size)
        return SVBRDF(
            torch.cat([maps[..., ALBEDOS_AND_ROUGHNESS, :, :], normalize_normals(maps[..., NORMALS, :, :])], dim=-3)
        )


def normalize_normals(normals: torch.Tensor, min_z: float = 1e-4) -> torch.Tensor:
    """(..., 3, H, W) -> unit normals with z > 0.

    Vectors with z < 0 are negated (as the reference renderer does, so renders do not
    change), z is then floored at `min_z`, and the result normalised; zero vectors
    become (0, 0, 1).
    """
    _check_maps(normals, 3, "normals")
    sign = torch.where(normals[..., 2:3, :, :] < 0, -1.0, 1.0).to(normals.dtype)
    flipped = normals * sign
    xy, z = flipped[..., 0:2, :, :], flipped[..., 2:3, :, :].clamp(min=min_z)
    return unit_vectors(torch.cat([xy, z], dim=-3))


def unit_vectors(vectors: torch.Tensor, dim: int = -3) -> torch.Tensor:
    """`vectors` / max(|vectors|, 1e-12) along `dim`, as `torch.nn.functional.normalize`, but by a
    plain sum of squares: its vector norm over a dimension that is not the innermost is ~35x
    slower on a CPU (measured: 30 ms against 0.8 ms for (10, 3, 128, 128), a quarter of a photo
    guidance iteration)."""
    return vectors * (vectors * vectors).sum(dim=dim, keepdim=True).clamp_min(1e-24).rsqrt()


def to_model_space(maps: torch.Tensor | SVBRDF) -> torch.Tensor:
    """(..., 10, H, W) SVBRDF -> model space: albedos and roughness 2v - 1, normals as is.

    This is the reference's "center" transform (the normal's file encoding n·0.5+0.5
    mapped by 2v - 1 is the unit vector itself).
    """
    tensor = maps.tensor if isinstance(maps, SVBRDF) else maps
    _check_maps(tensor, NUM_CHANNELS, "to_model_space")
    return torch.cat(
        [tensor[..., ALBEDOS_AND_ROUGHNESS, :, :] * 2 - 1, tensor[..., NORMALS, :, :]], dim=-3
    )


def from_model_space(x: torch.Tensor) -> torch.Tensor:
    """(..., 10, H, W) model-space tensor -> SVBRDF tensor satisfying the conventions:
    albedos and roughness (v + 1)/2 clamped to [0, 1]; normals renormalised with z > 0
    (see `normalize_normals`). Inverse of `to_model_space` on valid SVBRDFs."""
    _check_maps(x, NUM_CHANNELS, "from_model_space")
    values = ((x[..., ALBEDOS_AND_ROUGHNESS, :, :] + 1) / 2).clamp(0, 1)
    return torch.cat([values, normalize_normals(x[..., NORMALS, :, :])], dim=-3)


def total_variation(maps: torch.Tensor) -> torch.Tensor:
    """Mean absolute difference of horizontal and vertical neighbours, per map stack:
    (..., C, H, W) → (...)."""
    return ((maps[..., 1:, :] - maps[..., :-1, :]).abs().mean(dim=(-3, -2, -1))
            + (maps[..., :, 1:] - maps[..., :, :-1]).abs().mean(dim=(-3, -2, -1)))


def smooth_total_variation(maps: torch.Tensor, delta: float, *, wrap: bool = False) -> torch.Tensor:
    """`total_variation` with each absolute difference |d| replaced by the Charbonnier
    sqrt(d² + δ²) − δ: the same for steps well above δ, but a gradient that goes smoothly
    through 0 where neighbours are (nearly) equal instead of jumping from −1 to +1 (so float
    rounding cannot flip it). wrap: the last row and column neighbour the first (periodic
    maps). (..., C, H, W) → (...)."""
    def charbonnier(d: torch.Tensor) -> torch.Tensor:
        return ((d.square() + delta**2).sqrt() - delta).mean(dim=(-3, -2, -1))
    if wrap:
        return charbonnier(maps.roll(-1, dims=-2) - maps) + charbonnier(maps.roll(-1, dims=-1) - maps)
    return charbonnier(maps[..., 1:, :] - maps[..., :-1, :]) + charbonnier(maps[..., :, 1:] - maps[..., :, :-1])


def metal_rough_to_diffuse_specular(
    base: torch.Tensor, metallic: torch.Tensor, f0: float = DEFAULT_F0
) -> tuple[torch.Tensor, torch.Tensor]:
    """Linear base colour (...,3,H,W) and metallic (...,1,H,W) -> (diffuse, specular).

    The reference's conversion (MatFusion data loader): diffuse = base·(1 - m) and
    specular = base·m + f0. Note this is not glTF's lerp(f0, base, m): the reference adds
    f0 even to metals, so specular reaches 1 + f0 where base·m -> 1; nothing is clamped here
    (loaders clamp when they build an SVBRDF). `diffuse_specular_to_metal_rough` inverts it.
    """
    _check_maps(base, 3, "base colour")
    _check_maps(metallic, 1, "metallic")
    return base * (1 - metallic), base * metallic + f0


def diffuse_specular_to_metal_rough(
    diffuse: torch.Tensor, specular: torch.Tensor, f0: float = DEFAULT_F0
) -> tuple[torch.Tensor, torch.Tensor]:
    """(diffuse (...,3,H,W), specular (...,3,H,W)) -> (base colour (...,3,H,W), metallic (...,1,H,W)).

    Inverts the reference conversion of `metal_rough_to_diffuse_specular`:
    base = diffuse + specular - f0 and m = Σ_c(specular - f0) / Σ_c base (one metallic
    value per pixel from the channel sums). On that function's image (base in [0, 1],
    m in [0, 1]) this is exact; elsewhere (e.g. coloured or sub-f0 specular) it is the
    nearest reading, with m clamped to [0, 1] and base to [0, 1].
    """
    _check_maps(diffuse, 3, "diffuse")
    _check_maps(specular, 3, "specular")
    base = diffuse + specular - f0
    base_sum = base.sum(dim=-3, keepdim=True)
    metal_sum = (specular - f0).sum(dim=-3, keepdim=True)
    safe_sum = torch.where(base_sum > 1e-12, base_sum, torch.ones_like(base_sum))
    metallic = torch.where(base_sum > 1e-12, metal_sum / safe_sum, torch.zeros_like(base_sum))
    return base.clamp(0, 1), metallic.clamp(0, 1)


def flip_normal_convention(normals: torch.Tensor) -> torch.Tensor:
    """(..., 3, H, W) normals OpenGL <-> DirectX: negate y. Its own inverse."""
    _check_maps(normals, 3, "normals")
    return normals * torch.tensor([1.0, -1.0, 1.0], dtype=normals.dtype, device=normals.device).view(3, 1, 1)


# --- height <-> normals ------------------------------------------------------------------
#
# Both directions share one discrete operator on the pixel grid of the [-1, 1]² material
# (spacing 2/W in x, 2/H in y, y up = towards row 0): central differences
#     ∂h/∂x ≈ (h[i, j+1] - h[i, j-1]) / (2·(2/W)),   ∂h/∂y ≈ (h[i-1, j] - h[i+1, j]) / (2·(2/H)),
# with the image either wrapped ("periodic", for tileable maps) or edge-aware ("edge",
# the default, for ordinary crops: one-sided differences (h[1] - h[0])/Δ on the border
# rows/columns, no wrap-around). Integration is the least-squares (Poisson) solution for that
# operator by FFT; for "edge" the border slopes are halved, which turns the operator into
# central differences of the height mirrored about the border, and the FFT runs on the 2H×2W
# mirrored extension (a DCT-style Neumann solver). Hence
# height_from_normals(normals_from_height(h)) == h - mean(h) to float precision. Exception:
# with "periodic" and an even H or W, central differences cannot see the checkerboards
# (-1)^j, (-1)^i, (-1)^(i+j); those components are lost.


def _check_boundary(boundary: str) -> None:
    if boundary not in ("edge", "periodic"):
        raise ValueError(f"boundary must be 'edge' or 'periodic', got {boundary!r}")


def _gradient(height: torch.Tensor, boundary: Boundary) -> tuple[torch.Tensor, torch.Tensor]:
    """(..., H, W) -> (∂h/∂x, ∂h/∂y) with y up, both (..., H, W)."""
    h, w = height.shape[-2:]
    if boundary == "periodic":
        right, left = height.roll(-1, dims=-1), height.roll(1, dims=-1)
        above, below = height.roll(1, dims=-2), height.roll(-1, dims=-2)
    else:
        padded_x = torch.cat([height[..., :1], height, height[..., -1:]], dim=-1)
        padded_y = torch.cat([height[..., :1, :], height, height[..., -1:, :]], dim=-2)
        right, left = padded_x[..., 2:], padded_x[..., :-2]
        above, below = padded_y[..., :-2, :], padded_y[..., 2:, :]
    dh_dx, dh_dy = (right - left) * (w / 4.0), (above - below) * (h / 4.0)
    if boundary == "edge":
        dh_dx, dh_dy = _scale_border(dh_dx, dh_dy, 2.0)
    return dh_dx, dh_dy


def _scale_border(dh_dx: torch.Tensor, dh_dy: torch.Tensor, factor: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Scale ∂h/∂x on the first/last column and ∂h/∂y on the first/last row by `factor`.

    Doubling turns the mirrored central difference there, (h[1] - h[0])/(2Δ), into the
    one-sided difference (h[1] - h[0])/Δ; halving undoes it before integration.
    """
    dh_dx, dh_dy = dh_dx.clone(), dh_dy.clone()
    dh_dx[..., :, [0, -1]] *= factor
    dh_dy[..., [0, -1], :] *= factor
    return dh_dx, dh_dy


def normals_from_height(height: torch.Tensor, *, boundary: Boundary = "edge") -> torch.Tensor:
    """Height (..., 1, H, W), in units where the material spans [-1, 1]², -> unit normals
    (..., 3, H, W) ∝ (-∂h/∂x, -∂h/∂y, 1), OpenGL convention.

    Central differences; `boundary` "edge" (default) uses one-sided differences on the
    border rows/columns, "periodic" wraps around (tileable maps).
    Exact inverse of `height_from_normals` with the same `boundary` (see the module notes).
    """
    _check_maps(height, 1, "height")
    _check_boundary(boundary)
    dh_dx, dh_dy = _gradient(height[..., 0, :, :].double(), boundary)
    vector = torch.stack([-dh_dx, -dh_dy, torch.ones_like(dh_dx)], dim=-3)
    return unit_vectors(vector).to(height.dtype)


def _mirror(field: torch.Tensor, dim: int, odd: bool) -> torch.Tensor:
    flipped = field.flip(dim)
    return torch.cat([field, -flipped if odd else flipped], dim=dim)


def height_from_normals(
    normals: torch.Tensor, *, boundary: Boundary = "edge", min_z: float = 1e-3
) -> torch.Tensor:
    """Unit normals (..., 3, H, W), OpenGL convention -> zero-mean height (..., 1, H, W),
    in units where the material spans [-1, 1]².

    FFT Poisson integration of the gradient field ∂h/∂x = -nx/nz, ∂h/∂y = -ny/nz (y up; in
    image rows that is (-nx/nz, +ny/nz) per unit of column/row distance); nz is floored at
    `min_z`. Least squares for the central-difference operator of `normals_from_height`,
    whose exact inverse this is (up to the mean). `boundary`: "edge" (default) for
    ordinary, non-tileable maps, "periodic" for tileable ones.
    """
    _check_maps(normals, 3, "normals")
    _check_boundary(boundary)
    n = normals.double()
    nz = n[..., 2, :, :].clamp(min=min_z)
    gx, gy = -n[..., 0, :, :] / nz, -n[..., 1, :, :] / nz
    h, w = gx.shape[-2:]
    if boundary == "edge":
        gx, gy = _scale_border(gx, gy, 0.5)
        gx = _mirror(_mirror(gx, -1, odd=True), -2, odd=False)
        gy = _mirror(_mirror(gy, -1, odd=False), -2, odd=True)
    rows, cols = gx.shape[-2:]
    omega_x = 2 * torch.pi * torch.fft.fftfreq(cols, dtype=torch.float64, device=gx.device)
    omega_y = 2 * torch.pi * torch.fft.fftfreq(rows, dtype=torch.float64, device=gx.device)
    # Symbols of the central differences above: Dx -> i·sin(ωx)·W/2, Dy (y up) -> -i·sin(ωy)·H/2.
    symbol_x = (1j * torch.sin(omega_x) * (w / 2.0)).view(1, cols)
    symbol_y = (-1j * torch.sin(omega_y) * (h / 2.0)).view(rows, 1)
    denominator = symbol_x.abs() ** 2 + symbol_y.abs() ** 2
    numerator = symbol_x.conj() * torch.fft.fft2(gx) + symbol_y.conj() * torch.fft.fft2(gy)
    visible = denominator > 1e-9 * denominator.max()
    spectrum = torch.where(visible, numerator / torch.where(visible, denominator, 1.0), 0.0)
    height = torch.fft.ifft2(spectrum).real[..., :h, :w]
    height = height - height.mean(dim=(-2, -1), keepdim=True)
    return height.unsqueeze(-3).to(normals.dtype)


# --- resampling ------------------------------------------------------------------------


def _area_weights(n_in: int, n_out: int) -> torch.Tensor:
    """(n_out, n_in) exact area-averaging weights (each row sums to 1)."""
    scale = n_in / n_out
    starts = torch.arange(n_out, dtype=torch.float64).unsqueeze(1) * scale
    pixels = torch.arange(n_in, dtype=torch.float64).unsqueeze(0)
    overlap = (torch.minimum(pixels + 1, starts + scale) - torch.maximum(pixels, starts)).clamp(min=0)
    return overlap / scale


def _bilinear_weights(n_in: int, n_out: int) -> torch.Tensor:
    """(n_out, n_in) bilinear weights, pixel centres aligned (align_corners=False), edges clamped."""
    source = ((torch.arange(n_out, dtype=torch.float64) + 0.5) * (n_in / n_out) - 0.5).clamp(0, n_in - 1)
    lower = source.floor().long()
    upper = (lower + 1).clamp(max=n_in - 1)
    fraction = source - lower
    weights = torch.zeros(n_out, n_in, dtype=torch.float64)
    rows = torch.arange(n_out)
    weights.index_put_((rows, lower), 1 - fraction, accumulate=True)
    weights.index_put_((rows, upper), fraction, accumulate=True)
    return weights


def resample_weights(n_in: int, n_out: int) -> torch.Tensor:
    """(n_out, n_in) float64 weights of `resize` along one axis: resize(t) = R_h @ t @ R_w.T."""
    if n_out == n_in:
        return torch.eye(n_in, dtype=torch.float64)
    return _area_weights(n_in, n_out) if n_out < n_in else _bilinear_weights(n_in, n_out)


def resize(maps: torch.Tensor, size: int | tuple[int, int]) -> torch.Tensor:
    """(..., C, H, W) -> (..., C, h, w): exact area averaging along an axis that shrinks,
    bilinear along one that grows. `size` is an int (square) or (h, w). Works on any
    channels; renormalise normals afterwards (`SVBRDF.resized` does)."""
    if maps.dim() < 2:
        raise ValueError(f"resize: expected (..., H, W), got shape {tuple(maps.shape)}")
    out_h, out_w = (size, size) if isinstance(size, int) else size
    if out_h < 1 or out_w < 1:
        raise ValueError(f"resize: size must be positive, got {size}")
    in_h, in_w = maps.shape[-2:]
    if (out_h, out_w) == (in_h, in_w):
        return maps
    dtype = maps.dtype if maps.is_floating_point() else torch.float32
    rows = resample_weights(in_h, out_h).to(device=maps.device, dtype=dtype)
    cols = resample_weights(in_w, out_w).to(device=maps.device, dtype=dtype)
    return rows @ maps.to(dtype) @ cols.T


def center_crop_square(image: torch.Tensor) -> torch.Tensor:
    """(..., H, W) -> (..., S, S) with S = min(H, W), cut from the centre."""
    h, w = image.shape[-2:]
    side = min(h, w)
    top, left = (h - side) // 2, (w - side) // 2
    return image[..., top : top + side, left : left + side]
