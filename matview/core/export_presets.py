"""Export presets: an SVBRDF as the texture set an engine, a library or a DCC tool expects.

`export_preset(svbrdf, folder, name, preset)` writes one folder per material: the preset's
texture files, named and packed the way its target does, plus `matview-material.json` (the
manifest: which file plays which role, how it is packed, the normal convention, the base
colour encoding, the displacement's range and the physical size), so that
`matview.core.materials.load_material` reads every preset back exactly.

| preset    | base colour        | roughness / metallic                  | normal          | displacement  |
|-----------|--------------------|---------------------------------------|-----------------|---------------|
| gltf      | `_baseColor` sRGB  | `_occlusionRoughnessMetallic` (ORM)   | `_normal` GL    | `_displacement` |
| polyhaven | `_diff_1k` sRGB    | `_rough_1k`, `_metal_1k`              | `_nor_gl_1k` GL | `_disp_1k`    |
| ambientcg | `_1K-PNG_Color`    | `_Roughness`, `_Metalness`            | `_NormalGL` + `_NormalDX` | `_Displacement` |
| unreal    | `T_NAME_BC` sRGB   | `T_NAME_ORM` (R occlusion = 1, G roughness, B metallic) | `T_NAME_N` DirectX | `T_NAME_H` |
| unity     | `_Albedo` sRGB     | `_MetallicSmoothness` (R metallic, A smoothness = 1 − roughness) | `_Normal` GL | `_Height` |
| blender   | `_BaseColor` sRGB  | `_Roughness`, `_Metallic`             | `_Normal` GL    | `_Displacement` |

Base colour and metallic come from `matview.core.maps.diffuse_specular_to_metal_rough` (see
`matview.core.export`); roughness is GGX alpha = r², the perceptual roughness of glTF, Unreal,
Blender and Poly Haven (Unity's smoothness is 1 − r). Displacement is the height integrated
from the normals (`matview.core.maps.height_from_normals`), shifted to start at 0 and divided by its
range (a tilt from a mean slope of the normals removed), which the manifest records in material units (the material spans 2) and, given a
physical size, in metres. The gltf preset also writes `NAME.gltf` (the quad `physical_size`
metres wide when given, else 2 units); the 16-bit and EXR formats keep more precision (EXR:
linear base colour, as EXR holds linear values; glTF allows PNG only).
"""

from __future__ import annotations

import json
import math
import os
import re
from dataclasses import dataclass
from pathlib import Path

import torch

from matview.core.export import _check_svbrdf, check_export_name, gltf_document, linear_to_srgb
from matview.core.io import MaterialError, atomic_path, write_image, write_text_atomic
from matview.core.maps import SVBRDF, diffuse_specular_to_metal_rough, flip_normal_convention, height_from_normals, normalize_normals
from matview.core.materials import EXPORT_MANIFEST as MANIFEST  # the manifest load_material looks for

FORMATS = {"png": (".png", 8), "png16": (".png", 16), "exr": (".exr", "half")}


@dataclass(frozen=True)
class Preset:
    """A target's texture set: file stems per role (NAME, RES and FORMAT filled in) and packing.

    roles: base, roughness, metallic, normal (normal_convention), normal_dx (always DirectX),
    orm (R occlusion = 1, G roughness, B metallic), metallic_smoothness (RGBA: R metallic,
    A 1 − roughness), displacement.
    """

    name: str
    stems: dict[str, str]
    normal_convention: str = "gl"
    description: str = ""


PRESETS = {
    preset.name: preset
    for preset in (
        Preset("gltf", {"base": "{name}_baseColor", "orm": "{name}_occlusionRoughnessMetallic", "normal": "{name}_normal",
                        "displacement": "{name}_displacement"}, "gl", "glTF 2.0 (.gltf + PNG textures)"),
        Preset("polyhaven", {"base": "{name}_diff_{res}", "roughness": "{name}_rough_{res}", "metallic": "{name}_metal_{res}",
                             "normal": "{name}_nor_gl_{res}", "displacement": "{name}_disp_{res}"}, "gl",
               "Poly Haven's names"),
        Preset("ambientcg", {"base": "{name}_{RES}-{FORMAT}_Color", "roughness": "{name}_{RES}-{FORMAT}_Roughness",
                             "metallic": "{name}_{RES}-{FORMAT}_Metalness", "normal": "{name}_{RES}-{FORMAT}_NormalGL",
                             "normal_dx": "{name}_{RES}-{FORMAT}_NormalDX",
                             "displacement": "{name}_{RES}-{FORMAT}_Displacement"}, "gl", "ambientCG's names"),
        Preset("unreal", {"base": "T_{name}_BC", "orm": "T_{name}_ORM", "normal": "T_{name}_N", "displacement": "T_{name}_H"},
               "dx", "Unreal Engine: packed ORM, DirectX normals"),
        Preset("unity", {"base": "{name}_Albedo", "metallic_smoothness": "{name}_MetallicSmoothness", "normal": "{name}_Normal",
                         "displacement": "{name}_Height"}, "gl", "Unity (URP/built-in Lit): metallic + smoothness in alpha"),
        Preset("blender", {"base": "{name}_BaseColor", "roughness": "{name}_Roughness", "metallic": "{name}_Metallic",
                           "normal": "{name}_Normal", "displacement": "{name}_Displacement"}, "gl",
               "Blender's Principled BSDF (Node Wrangler's names)"),
    )
}


def resolution_label(size: tuple[int, int], upper: bool = False) -> str:
    """Poly Haven / ambientCG resolution tag of maps of `size` (H, W): 1k, 2k, … or e.g. 512px."""
    side = max(size)
    label = f"{side // 1024}k" if side % 1024 == 0 else f"{side}px"
    return label.upper() if upper else label


def displacement_map(svbrdf: SVBRDF, *, tileable: bool = False) -> tuple[torch.Tensor, float]:
    """(height (1, H, W) in [0, 1], its range in material units): the normals integrated
    (`height_from_normals`), shifted to start at 0 and divided by the range."""
    height = height_from_normals(normalize_normals(svbrdf.normals), boundary="periodic" if tileable else "edge").float()
    if not tileable:
        height = height - _best_plane(height)  # a mean slope of the normals integrates to a tilt
    low, high = float(height.min()), float(height.max())
    extent = high - low
    return ((height - low) / extent if extent > 0 else torch.zeros_like(height)), extent


def _best_plane(height: torch.Tensor) -> torch.Tensor:
    """The least-squares plane a + b·x + c·y through height (1, H, W), as (1, H, W)."""
    _, rows, columns = height.shape
    y, x = torch.meshgrid(torch.linspace(-1, 1, rows, dtype=torch.float64), torch.linspace(-1, 1, columns, dtype=torch.float64),
                          indexing="ij")
    design = torch.stack([torch.ones_like(x), x, y], dim=-1).reshape(-1, 3)
    coefficients = torch.linalg.lstsq(design, height.double().reshape(-1, 1)).solution
    return (design @ coefficients).reshape(1, rows, columns).to(height.dtype)


def export_preset(
    svbrdf: torch.Tensor | SVBRDF,
    folder: str | os.PathLike,
    name: str,
    preset: str,
    *,
    format: str = "png",
    physical_size: float | None = None,
    tileable: bool = False,
) -> dict[str, Path]:
    """Write `svbrdf` (10, H, W) as `preset`'s texture set in `folder` (created), files named
    after `name`, and the manifest; returns {role: path} (plus "gltf" and "manifest").

    format: png (8-bit), png16 or exr (half float); physical_size: the material's width in
    metres, recorded in the manifest (and the glTF quad); tileable: integrate the
    displacement with wrap-around (for maps that tile)."""
    if preset not in PRESETS:
        raise ValueError(f"unknown export preset {preset!r}; presets: {', '.join(PRESETS)}")
    if format not in FORMATS:
        raise ValueError(f"unknown export format {format!r}; formats: {', '.join(FORMATS)}")
    if preset == "gltf" and format == "exr":
        raise ValueError("the gltf preset writes PNG textures (glTF 2.0 allows PNG and JPEG only); use png or png16")
    if physical_size is not None and not (0 < physical_size < math.inf):
        raise ValueError(f"physical size must be a positive number of metres, got {physical_size}")
    spec = PRESETS[preset]
    maps = _check_svbrdf(svbrdf)
    check_export_name(name)
    folder = Path(folder)
    check_export_folder(folder, name)
    suffix, bits = FORMATS[format]
    fill = dict(name=name, res=resolution_label(maps.size), RES=resolution_label(maps.size, upper=True),
                FORMAT="EXR" if format == "exr" else "PNG")
    textures = _textures(maps, spec, linear_base=format == "exr", tileable=tileable)
    height_range = textures.pop("_height_range")
    files = {role: stem.format(**fill) + suffix for role, stem in spec.stems.items()}
    if preset == "gltf":
        files["gltf"] = f"{name}.gltf"
    files["manifest"] = MANIFEST
    with atomic_path(folder, folder=True) as staging:  # the folder, earlier export and all, replaced in one step
        _write_export(staging, files, textures, bits, _manifest(preset, name, files, spec, format, maps, height_range,
                                                                  physical_size))
    return {role: folder / file for role, file in files.items()}


def _manifest(preset: str, name: str, files: dict[str, str], spec: Preset, format: str, maps: SVBRDF,
              height_range: float, physical_size: float | None) -> dict:
    manifest = {
        "generator": "matview",
        "preset": preset,
        "name": name,
        "files": {role: file for role, file in files.items() if role in spec.stems},
        "normal_convention": spec.normal_convention,
        "base_color_encoding": "linear" if format == "exr" else "srgb",
        "size": list(maps.size),
        "displacement_range": height_range,
        "displacement_range_unit": "material units (the material spans 2)",
    }
    if physical_size is not None:
        manifest["physical_size_m"] = float(physical_size)
        manifest["displacement_range_m"] = height_range * float(physical_size) / 2.0
    if preset == "gltf":
        document = gltf_document(name, {"baseColor": files["base"], "metallicRoughness": files["orm"],
                                        "normal": files["normal"]}, maps.size)
        if physical_size is not None:
            document["nodes"][0]["scale"] = [physical_size / 2.0] * 3  # the quad is 2 units on its longer side
        manifest["_gltf"] = document
    return manifest


def _write_export(folder: Path, files: dict[str, str], textures: dict, bits, manifest: dict) -> None:
    """The textures, the glTF document (if any) and the manifest, last, into `folder`."""
    for role, file in files.items():
        if role in textures:
            write_image(folder / file, textures[role].permute(1, 2, 0).detach().cpu().numpy(), bits=bits)
    document = manifest.pop("_gltf", None)
    if document is not None:
        write_text_atomic(folder / files["gltf"], json.dumps(document, indent=2) + "\n")
    write_text_atomic(folder / files["manifest"], json.dumps(manifest, indent=2) + "\n")


def _textures(maps: SVBRDF, spec: Preset, *, linear_base: bool, tileable: bool) -> dict:
    """{role: (C, H, W) values as stored} for the roles of `spec` (+ "_height_range")."""
    base, metallic = diffuse_specular_to_metal_rough(maps.diffuse.clamp(0, 1), maps.specular.clamp(0, 1))
    roughness = maps.roughness.clamp(0, 1)
    normals_gl = normalize_normals(maps.normals)
    encode_normal = lambda normals: normals * 0.5 + 0.5  # noqa: E731
    height, height_range = displacement_map(maps, tileable=tileable) if "displacement" in spec.stems else (None, 0.0)
    textures = {
        "base": base if linear_base else linear_to_srgb(base),
        "roughness": roughness,
        "metallic": metallic,
        "normal": encode_normal(normals_gl if spec.normal_convention == "gl" else flip_normal_convention(normals_gl)),
        "normal_dx": encode_normal(flip_normal_convention(normals_gl)),
        "orm": torch.cat([torch.ones_like(roughness), roughness, metallic]),
        "metallic_smoothness": torch.cat([metallic, metallic, metallic, 1.0 - roughness]),
        "displacement": height,
        "_height_range": height_range,
    }
    return {role: textures[role] for role in [*spec.stems, "_height_range"]}


def check_export_folder(folder: Path, name: str) -> None:
    """Refuse, before anything is written, a folder that an export of `name` would take files of
    the user's with: a file, a folder holding anything but an earlier matview export (its manifest,
    the files that lists and matview's temporaries), or an earlier export of another material (one
    material per folder). An earlier export of `name` is replaced whole."""
    if not folder.exists():
        return
    if not folder.is_dir():
        raise MaterialError(f"{folder}: exists and is not a folder; choose another output folder (-o)")
    entries = {entry.name for entry in folder.iterdir() if not _TEMPORARY.match(entry.name)}
    manifest = folder / MANIFEST
    owner, listed = None, set()
    if MANIFEST in entries:
        try:
            record = json.loads(manifest.read_text(encoding="utf-8"))
            owner, listed = record["name"], set(record["files"].values())
            if not (record.get("generator") == "matview" and isinstance(owner, str)
                    and all(isinstance(file, str) for file in listed)):
                raise ValueError("not written by matview")
        except (OSError, ValueError, KeyError, TypeError, AttributeError, RecursionError) as error:
            raise MaterialError(f"{manifest}: exists and is not a matview manifest ({error}); refusing to replace "
                                "the folder: choose another output folder (-o)") from None
        if owner != name:
            raise MaterialError(f"{folder} holds the exported material {owner!r}; export {name!r} to another folder")
        if owner:
            listed |= {f"{owner}.gltf"}
    foreign = sorted(entries - listed - {MANIFEST})
    if foreign:
        shown = ", ".join(foreign[:5]) + (f" and {len(foreign) - 5} more" if len(foreign) > 5 else "")
        raise MaterialError(f"{folder}: holds files that are not an earlier matview export ({shown}); an export "
                            "replaces its folder as a whole: choose an empty or new folder (-o)")


_TEMPORARY = re.compile(r"^\..+\.(tmp|old)-\d+-")
