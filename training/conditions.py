"""Training-time condition rendering: SVBRDF batches → the photos each variant is conditioned
on, and their model-space condition tensor (the variant's one layout,
`matview.capture.behaviour`, which `matview.capture.conditions.build_condition` uses too).

Colocated (DESIGN §6, the reference's rasterised loader): the GGX renderer of DESIGN §3 with
the flash at the camera, camera distance d ~ Gamma(shape 2, scale 2) (units where the
exemplar spans 2) clamped to `distance_range`, plus the halfway map for that d. Exposure: with
probability `normalise_probability` the render is first normalised to the reference white
point (95th percentile × 1.2, like phone auto-exposure), otherwise it keeps the reference's
unit light; either way it is then scaled by a log-uniform `exposure_range` factor and clipped.

Natural: direct lighting by a randomly chosen, randomly rotated HDR environment map
(`matview.render.envlight.render_environment`, importance-sampled distant lights), with height-field
self-shadowing and a horizon-based ambient occlusion of the height field. The paper
path-traces height-field geometry with Blender Cycles instead; what this models and leaves
out:
  modelled  — direct sky/sun light on the GGX BRDF, cast shadows of the relief (the height
              integrated from the normals) for each sampled light direction, and darkening of
              creases by ambient occlusion (a stand-in for the occluded sky light that few
              light samples resolve poorly);
  left out  — interreflections between surface parts (colour bleeding, light filling
              creases), parallax/silhouettes of the displaced geometry (normals shade a flat
              plane), soft-shadow penumbrae beyond the sample count, the 35 mm lens (a pinhole
              at distance d), depth of field and motion blur.
Environment maps come from a folder given in the settings (`envmap_dir`, e.g.
../shared/data/envmaps for this project); without one, procedural skies (sun + sky gradient +
ground bounce) are used, so the package never needs ../shared.

Phone flash (colocated, off unless `phone_probability` > 0): a share of the photos is rendered
with the flash beside the lens, 1/r² falloff and a radial vignette gain
(`matview.capture.flash_geometry.FlashGeometry`) and, with `phone_reshade`, re-shaded by the
geometry estimated from the photo, as `matview capture --reshade-condition` re-shades its photos
(the network then learns the residual that estimate leaves); without it the network learns to
read phone photos as they are, which is what capture feeds it by default (issue 26).

Flash/no-flash: the no-flash photo is the natural render; the flash photo adds a colocated
flash render, each first normalised to its own white point, with
log(flash/environment) ~ U[log 1/50, log 3/2]. Both photos share one exposure (the flash
photo's white point), as the reference does for its pairs.

All photos get sensor noise (Poisson shot noise + Gaussian read noise, the reference's
Sony A7S2 noise profile from ELD, 14-bit) and are clipped to [0, 1].
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import torch

from matview.core import variants
from matview.core.geometry import light_position, white_point
from matview.core.variants import Variant
from matview.render.envlight import EnvironmentMap, ambient_occlusion_map, render_environment, surface_height
from matview.core.io import MaterialError
from matview.render import render_colocated
from matview.capture.behaviour import behaviour
from matview.capture.flash_geometry import FlashGeometry, estimate

__all__ = [
    "ConditionRenderer",
    "ConditionSettings",
    "Conditions",
    "load_environment_maps",
    "procedural_environment",
    "sample_camera_distance",
    "sensor_noise",
    "white_point",
]

ENVMAP_EXTENSIONS = (".exr", ".hdr")

# ELD (Wei et al. 2020) noise profile of the Sony A7S2 used by the reference loader.
_SENSOR = {"k_min": 0.09391607086816033, "k_max": 6.010628535562261, "g_bias": 1.218237123334061,
           "g_sigma": 0.26751211630129734, "g_slope": 0.5407496082896145, "saturation": 2.0**14 - 1}


@dataclass(frozen=True)
class ConditionSettings:
    """How condition photos are rendered (defaults follow DESIGN §6; see the module notes)."""

    distance_gamma: tuple[float, float] = (2.0, 2.0)  # colocated camera distance ~ Gamma(shape, scale)
    distance_range: tuple[float, float] = (1.0, 12.0)  # clamp: 90° to 9.5° field of view
    exposure_range: tuple[float, float] = (0.5, 1.5)  # log-uniform exposure multiplier
    normalise_probability: float = 0.5  # colocated: chance of white-point normalising first
    natural_distance_range: tuple[float, float] = (2.0, 4.0)  # environment-lit variants' camera
    flash_ratio_range: tuple[float, float] = (1 / 50, 3 / 2)  # flash / environment, log-uniform
    env_samples: int = 16  # light directions per natural render
    shadows: bool = True
    occlusion_range: tuple[float, float] = (0.5, 1.0)  # strength of the ambient occlusion
    noise: bool = True
    envmap_dir: str | None = None
    # colocated: the chance that a photo is taken as a phone takes it (`matview.capture.flash_geometry`):
    # the flash beside the lens (offset up to phone_offset, uniform in a disc), 1/r² falloff and a
    # radial vignette gain in phone_vignette_range; then, with phone_reshade, re-shaded by the
    # geometry estimated from it, as `matview capture --reshade-condition` does. 0 (the default):
    # the paper's flash only
    phone_probability: float = 0.0
    phone_offset: float = 0.3
    phone_vignette_range: tuple[float, float] = (-0.6, 0.0)
    phone_reshade: bool = False

    def __post_init__(self):
        pairs = ("distance_gamma", "distance_range", "exposure_range", "natural_distance_range",
                 "flash_ratio_range", "occlusion_range")
        for name in pairs:
            low, high = getattr(self, name)
            if not (0 <= low <= high) or (name != "occlusion_range" and low <= 0):
                raise ValueError(f"{name} must be a pair 0 < low <= high, got {getattr(self, name)}")
        if not 0 <= self.phone_probability <= 1:
            raise ValueError(f"phone_probability must be in [0, 1], got {self.phone_probability}")
        if not self.phone_offset >= 0 or not self.phone_vignette_range[0] <= self.phone_vignette_range[1]:
            raise ValueError(f"phone_offset must be >= 0 and phone_vignette_range a pair low <= high, got "
                             f"{self.phone_offset}, {self.phone_vignette_range}")
        if not 0 <= self.normalise_probability <= 1:
            raise ValueError(f"normalise_probability must be in [0, 1], got {self.normalise_probability}")
        if self.env_samples < 1:
            raise ValueError(f"env_samples must be >= 1, got {self.env_samples}")


@dataclass
class Conditions:
    """cond: (B, k, H, W) model-space condition (None when unconditional); photos: (B, n, 3, H, W)
    the linear photos it was made from (n = 1, or 2 for flash/no-flash: flash first); distance:
    (B,) camera distance of each sample."""

    cond: torch.Tensor | None
    photos: torch.Tensor | None
    distance: torch.Tensor | None


def _uniform(generator: torch.Generator, count: int, low: float, high: float) -> torch.Tensor:
    return low + (high - low) * torch.rand(count, generator=generator, dtype=torch.float64)


def _log_uniform(generator: torch.Generator, count: int, low: float, high: float) -> torch.Tensor:
    return torch.exp(_uniform(generator, count, math.log(low), math.log(high)))


def sample_camera_distance(generator: torch.Generator, count: int, settings: ConditionSettings = ConditionSettings()) -> torch.Tensor:
    """(count,) float32 colocated camera distances: Gamma(shape, scale) clamped to distance_range."""
    shape, scale = settings.distance_gamma
    seed = int(torch.randint(0, 2**62, (), generator=generator))
    gamma = torch.distributions.Gamma(torch.full((count,), shape, dtype=torch.float64), torch.full((count,), 1 / scale, dtype=torch.float64))
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        draws = gamma.sample()
    return draws.clamp(*settings.distance_range).float()


def _device_generator(generator: torch.Generator, device: torch.device) -> torch.Generator:
    seed = int(torch.randint(0, 2**62, (), generator=generator))
    return torch.Generator(device=device).manual_seed(seed)


def sensor_noise(images: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    """Poisson shot noise + Gaussian read noise of a 14-bit sensor (ELD Sony A7S2 profile, a new
    gain per image), on linear (B, 3, H, W) images in [0, 1]; returns the noisy images (unclipped)."""
    count = images.shape[0]
    log_k = _uniform(generator, count, math.log(_SENSOR["k_min"]), math.log(_SENSOR["k_max"]))
    log_g = _SENSOR["g_bias"] + _SENSOR["g_sigma"] * torch.randn(count, generator=generator, dtype=torch.float64) + log_k * _SENSOR["g_slope"]
    k = log_k.exp().float().to(images.device)[:, None, None, None]
    g = log_g.exp().float().to(images.device)[:, None, None, None]
    saturation = _SENSOR["saturation"]
    noise_generator = _device_generator(generator, images.device)
    electrons = torch.poisson((images.clamp_min(0) * saturation / k).float(), generator=noise_generator) * k
    read = electrons + g * torch.randn(images.shape, generator=noise_generator, device=images.device)
    return read.round() / saturation


# --- environment maps ------------------------------------------------------------------------


@lru_cache(maxsize=8)
def _load_folder(folder: str) -> tuple[EnvironmentMap, ...]:
    paths = sorted(p for p in Path(folder).rglob("*") if p.suffix.lower() in ENVMAP_EXTENSIONS)
    if not paths:
        raise MaterialError(f"{folder}: no environment maps (looked for {'/'.join(ENVMAP_EXTENSIONS)} files)")
    return tuple(EnvironmentMap.load(p) for p in paths)


def load_environment_maps(folder: str | os.PathLike) -> tuple[EnvironmentMap, ...]:
    """Every .exr/.hdr equirectangular map under `folder` (loaded once per process)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise MaterialError(f"{folder}: no such environment map folder")
    return _load_folder(str(folder.resolve()))


def procedural_environment(generator: torch.Generator, rows: int = 32) -> EnvironmentMap:
    """A random outdoor/indoor-like sky: a sun disc (or none), a sky gradient and a ground bounce.
    (3, rows, 2·rows) radiance; the fallback when no environment map folder is configured."""
    theta = (torch.arange(rows) + 0.5) / rows * math.pi  # from the zenith
    phi = (torch.arange(2 * rows) + 0.5) / (2 * rows) * 2 * math.pi
    cos_t = torch.cos(theta)[:, None].expand(rows, 2 * rows)
    zenith = torch.tensor([0.35, 0.55, 1.0]) * float(_uniform(generator, 1, 0.2, 1.0))
    horizon = torch.tensor([1.0, 0.95, 0.9]) * float(_uniform(generator, 1, 0.5, 1.5))
    t = cos_t.clamp_min(0) ** 0.5
    sky = horizon[:, None, None] * (1 - t) + zenith[:, None, None] * t
    ground = torch.tensor([0.3, 0.27, 0.22])[:, None, None] * float(_uniform(generator, 1, 0.05, 0.4))
    radiance = torch.where(cos_t[None] > 0, sky, ground.expand(3, rows, 2 * rows))
    if float(_uniform(generator, 1, 0, 1)) < 0.8:  # a sun (or one bright lamp)
        elevation = float(_uniform(generator, 1, math.radians(10), math.radians(85)))
        azimuth = float(_uniform(generator, 1, 0, 2 * math.pi))
        size = float(_uniform(generator, 1, math.radians(2), math.radians(12)))
        d_sun = torch.tensor(light_position(azimuth, elevation, degrees=False))
        dirs = torch.stack([torch.sin(theta)[:, None] * torch.cos(phi)[None], torch.sin(theta)[:, None] * torch.sin(phi)[None], cos_t])
        angle = torch.arccos((dirs * d_sun[:, None, None]).sum(0).clamp(-1, 1))
        disc = torch.exp(-0.5 * (angle / size) ** 2)
        colour = torch.tensor([1.0, 0.9, 0.75]) ** float(_uniform(generator, 1, 0, 2))
        strength = float(_log_uniform(generator, 1, 5, 200))
        radiance = radiance + colour[:, None, None] * strength * disc[None]
    return EnvironmentMap(radiance)


# --- the renderer ----------------------------------------------------------------------------


@dataclass
class ConditionRenderer:
    """Renders the condition photos of `variant` for SVBRDF batches.

    renderer(svbrdfs (B, 10, H, W), generator) → Conditions. Works on any device (the
    environment light directions are drawn on the CPU from `generator`)."""

    variant: Variant
    settings: ConditionSettings = field(default_factory=ConditionSettings)

    def __post_init__(self):
        self.variant = variants.get(self.variant)  # a name is parsed here
        self.channels = self.variant.condition_channels
        self._envmaps = None
        if self.variant.needs_envmap and self.settings.envmap_dir is not None:
            self._envmaps = load_environment_maps(self.settings.envmap_dir)

    def __call__(self, svbrdfs: torch.Tensor, generator: torch.Generator) -> Conditions:
        if svbrdfs.dim() != 4 or svbrdfs.shape[1] != 10:
            raise ValueError(f"condition rendering expects (B, 10, H, W) SVBRDFs, got {tuple(svbrdfs.shape)}")
        if not self.variant.conditional:
            return Conditions(None, None, None)
        photos, distance = _SIMULATE[self.variant.name](self, svbrdfs, generator)  # (B, n, 3, H, W), (B,)
        condition_distance = distance.to(svbrdfs.device) if self.variant.has_flash else distance
        return Conditions(behaviour(self.variant).condition(photos, condition_distance), photos, distance)

    def _flash_photos(self, svbrdfs: torch.Tensor, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
        photo, distance = self.colocated(svbrdfs, generator)
        return photo[:, None], distance

    def _environment_photos(self, svbrdfs: torch.Tensor, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
        distance = _uniform(generator, svbrdfs.shape[0], *self.settings.natural_distance_range).float()
        environment = self.natural(svbrdfs, distance, generator)
        photo = self._finish(environment / white_point(environment).clamp_min(1e-8)[:, None, None, None], generator)
        return photo[:, None], distance

    def _pair_photos(self, svbrdfs: torch.Tensor, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
        distance = _uniform(generator, svbrdfs.shape[0], *self.settings.natural_distance_range).float()
        environment = self.natural(svbrdfs, distance, generator)
        flash = render_colocated(svbrdfs, distance.to(svbrdfs.device), clip=False)
        ratio = _log_uniform(generator, svbrdfs.shape[0], *self.settings.flash_ratio_range).float().to(svbrdfs.device)
        environment = environment / white_point(environment).clamp_min(1e-8)[:, None, None, None]
        flash = flash / white_point(flash).clamp_min(1e-8)[:, None, None, None]
        flash_photo = environment + ratio[:, None, None, None] * flash
        exposure = 1 / white_point(flash_photo).clamp_min(1e-8)[:, None, None, None]
        pair = torch.stack([flash_photo * exposure, environment * exposure], 1)  # (B, 2, 3, H, W)
        return self._finish(pair.flatten(0, 1), generator).unflatten(0, (-1, 2)), distance

    def _finish(self, photos: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        photos = photos.clamp(0, 1)
        if self.settings.noise:
            photos = sensor_noise(photos, generator)
        return photos.clamp(0, 1)

    def colocated(self, svbrdfs: torch.Tensor, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
        """Flash photos (B, 3, H, W) in [0, 1] and their camera distances (B,)."""
        count = svbrdfs.shape[0]
        distance = sample_camera_distance(generator, count, self.settings)
        raw = render_colocated(svbrdfs, distance.to(svbrdfs.device), clip=False)
        if self.settings.phone_probability > 0:
            raw = self._phone_flash(svbrdfs, raw, distance, generator)
        normalise = torch.rand(count, generator=generator) < self.settings.normalise_probability
        scale = torch.where(normalise.to(raw.device), 1 / white_point(raw).clamp_min(1e-8), torch.ones(count, device=raw.device))
        scale = scale * _log_uniform(generator, count, *self.settings.exposure_range).float().to(raw.device)
        return self._finish(raw * scale[:, None, None, None], generator), distance

    def _phone_flash(self, svbrdfs: torch.Tensor, raw: torch.Tensor, distance: torch.Tensor,
                     generator: torch.Generator) -> torch.Tensor:
        """`raw` with a `phone_probability` share of its photos rendered as a phone takes them
        (ConditionSettings.phone_*), re-shaded by their estimated geometry with phone_reshade."""
        count = svbrdfs.shape[0]
        chosen = torch.rand(count, generator=generator) < self.settings.phone_probability
        radius = self.settings.phone_offset * torch.rand(count, generator=generator, dtype=torch.float64).sqrt()
        angle = 2 * math.pi * torch.rand(count, generator=generator, dtype=torch.float64)
        vignette = _uniform(generator, count, *self.settings.phone_vignette_range)
        raw = raw.clone()
        for index in torch.nonzero(chosen).flatten().tolist():
            geometry = FlashGeometry(float(distance[index]), (float(radius[index] * torch.cos(angle[index])),
                                                              float(radius[index] * torch.sin(angle[index]))),
                                     True, float(vignette[index]), "training")
            photo = geometry.render(svbrdfs[index], clip=False)
            if self.settings.phone_reshade:
                photo = estimate(photo.clamp(0, 1), camera_distance=geometry.camera_distance).reshade(photo)
            raw[index] = photo
        return raw

    def _environment(self, generator: torch.Generator) -> EnvironmentMap:
        if self._envmaps is None:
            return procedural_environment(generator)
        return self._envmaps[int(torch.randint(0, len(self._envmaps), (), generator=generator))]

    def natural(self, svbrdfs: torch.Tensor, distance: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        """Linear, unnormalised environment-lit renders (B, 3, H, W) with shadows and AO."""
        low, high = self.settings.occlusion_range
        renders = []
        for index in range(svbrdfs.shape[0]):
            envmap = self._environment(generator)
            rotation = float(_uniform(generator, 1, 0, 2 * math.pi))
            material = svbrdfs[index : index + 1]
            image = render_environment(
                material, envmap, num_samples=self.settings.env_samples, rotation=rotation,
                camera_distance=float(distance[index]), shadows=self.settings.shadows, generator=generator,
            )
            strength = float(_uniform(generator, 1, low, high))
            if strength > 0:
                occlusion = ambient_occlusion_map(surface_height(material), num_directions=8, max_steps=16)
                image = image * (1 - strength + strength * occlusion)
            renders.append(image)
        return torch.cat(renders)



# How training draws each variant's photos (its own random exposure, lighting and noise); the
# condition is then the variant's own layout, `matview.capture.behaviour` (shared with capture).
_SIMULATE = {
    variants.COLOCATED.name: ConditionRenderer._flash_photos,
    variants.NATURAL.name: ConditionRenderer._environment_photos,
    variants.FLASH_NO_FLASH.name: ConditionRenderer._pair_photos,
}
