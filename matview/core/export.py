"""Export an SVBRDF as a glTF 2.0 metal-rough material or a MaterialX standard_surface.

Both formats use the same three PNG textures, written beside the document as
`STEM_baseColor.png`, `STEM_metallicRoughness.png` and `STEM_normal.png`:

- baseColor: sRGB-encoded 8-bit RGB (the IEC 61966-2-1 curve, which glTF and MaterialX's
  `srgb_texture` decode; not the gamma 2.2 of MatFusion-layout files).
- metallicRoughness: linear 8-bit, roughness in G and metallic in B (glTF's packing; R is 255
  so the file also reads as an occlusion-roughness-metallic map with no occlusion). Our
  roughness r (GGX alpha = r²) is glTF's and standard_surface's roughness as is.
- normal: the unit tangent-space normal encoded n·0.5+0.5, OpenGL convention (+y towards the
  image top), which is glTF's convention and MaterialX `normalmap`'s.

Diffuse/specular -> metal-rough uses `matview.core.maps.diffuse_specular_to_metal_rough`, the
inverse of the reference's loader conversion (diffuse = base·(1 − m), specular = base·m + 0.04):
base = diffuse + specular − 0.04 and m = Σ_c(specular − 0.04) / Σ_c base per pixel, both
clamped to [0, 1]. A glTF viewer then renders diffuse base·(1 − m) and F0 lerp(0.04, base, m):
exact for dielectrics with F0 = 0.04 and for the reference's metal-rough sets up to its
+0.04 on metals; coloured dielectric specular is folded into a partly metallic base.

The glTF file holds the material on a quad the shape of the maps (2 units on its longer side,
centred, in the x-y plane facing +z, y up, with explicit tangents +x), its buffer embedded as a
data URI. Every file is written atomically (temp file in the same folder + os.replace),
textures first, so a document on disk always has its textures.
"""

from __future__ import annotations

import base64
import json
import os
import re
from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np
import torch

from matview.core.version import __version__
from matview.core.io import MaterialError, check_plain_name, write_image, write_text_atomic
from matview.core.maps import SVBRDF, diffuse_specular_to_metal_rough, normalize_normals

TEXTURES = ("baseColor", "metallicRoughness", "normal")
GL_FLOAT, GL_UNSIGNED_SHORT = 5126, 5123
GL_ARRAY_BUFFER, GL_ELEMENT_ARRAY_BUFFER = 34962, 34963
GL_LINEAR, GL_LINEAR_MIPMAP_LINEAR, GL_REPEAT = 9729, 9987, 10497


def linear_to_srgb(linear: torch.Tensor) -> torch.Tensor:
    """The sRGB transfer function (IEC 61966-2-1) on values clamped to [0, 1]."""
    c = linear.clamp(0, 1)
    return torch.where(c <= 0.0031308, 12.92 * c, 1.055 * c.clamp(min=0.0031308) ** (1 / 2.4) - 0.055)


def metal_rough_textures(svbrdf: torch.Tensor | SVBRDF) -> dict[str, torch.Tensor]:
    """(10, H, W) SVBRDF -> {"baseColor": sRGB (3,H,W), "metallicRoughness": (3,H,W), "normal": (3,H,W)},
    each in [0, 1] as stored in the PNGs."""
    maps = _check_svbrdf(svbrdf)
    base, metallic = diffuse_specular_to_metal_rough(maps.diffuse.clamp(0, 1), maps.specular.clamp(0, 1))
    roughness = maps.roughness.clamp(0, 1)
    return {
        "baseColor": linear_to_srgb(base),
        "metallicRoughness": torch.cat([torch.ones_like(roughness), roughness, metallic]),
        "normal": normalize_normals(maps.normals) * 0.5 + 0.5,
    }


def write_textures(svbrdf: torch.Tensor | SVBRDF, folder: str | os.PathLike, stem: str) -> dict[str, Path]:
    """Write the three textures as `folder/STEM_<kind>.png`; returns {kind: path}."""
    folder = Path(folder)
    paths = {}
    for kind, chw in metal_rough_textures(svbrdf).items():
        paths[kind] = folder / f"{stem}_{kind}.png"
        write_image(paths[kind], chw.permute(1, 2, 0).detach().cpu().numpy(), bits=8)
    return paths


def export_gltf(svbrdf: torch.Tensor | SVBRDF, path: str | os.PathLike) -> Path:
    """Write `path` (.gltf JSON) and its textures beside it; returns `path`."""
    path = _check_target(path, ".gltf")
    maps = _check_svbrdf(svbrdf)
    textures = write_textures(maps, path.parent, path.stem)
    document = gltf_document(path.stem, {kind: p.name for kind, p in textures.items()}, maps.size)
    write_text_atomic(path, json.dumps(document, indent=2) + "\n")
    return path


def export_materialx(svbrdf: torch.Tensor | SVBRDF, path: str | os.PathLike) -> Path:
    """Write `path` (.mtlx, a standard_surface material) and its textures beside it; returns `path`."""
    path = _check_target(path, ".mtlx")
    textures = write_textures(svbrdf, path.parent, path.stem)
    write_text_atomic(path, materialx_document(path.stem, {kind: p.name for kind, p in textures.items()}))
    return path


def export_material(svbrdf: torch.Tensor | SVBRDF, folder: str | os.PathLike, name: str = "material") -> dict[str, Path]:
    """Both formats sharing one set of textures: `folder/NAME.gltf`, `folder/NAME.mtlx`.
    Returns {"gltf", "mtlx", "baseColor", "metallicRoughness", "normal"} paths."""
    maps = _check_svbrdf(svbrdf)
    gltf = _check_target(Path(folder) / f"{check_export_name(name)}.gltf", ".gltf")
    textures = write_textures(maps, gltf.parent, name)
    names = {kind: p.name for kind, p in textures.items()}
    write_text_atomic(gltf, json.dumps(gltf_document(name, names, maps.size), indent=2) + "\n")
    mtlx = gltf.with_suffix(".mtlx")
    write_text_atomic(mtlx, materialx_document(name, names))
    return {"gltf": gltf, "mtlx": mtlx, **textures}


def gltf_document(name: str, texture_uris: dict[str, str], size: tuple[int, int]) -> dict:
    """The glTF 2.0 JSON for a quad of maps of `size` (H, W) with the metal-rough material."""
    height, width = size
    half_x, half_y = width / max(height, width), height / max(height, width)
    # Corners top-left, top-right, bottom-left, bottom-right; UV origin is the image's top-left.
    positions = np.array([[-half_x, half_y, 0], [half_x, half_y, 0], [-half_x, -half_y, 0], [half_x, -half_y, 0]], np.float32)
    normals = np.tile(np.array([0, 0, 1], np.float32), (4, 1))
    tangents = np.tile(np.array([1, 0, 0, 1], np.float32), (4, 1))  # bitangent = cross(n, t)·w = +y
    texcoords = np.array([[0, 0], [1, 0], [0, 1], [1, 1]], np.float32)
    indices = np.array([2, 3, 1, 2, 1, 0], np.uint16)  # counter-clockwise seen from +z
    arrays = [positions, normals, tangents, texcoords, indices]
    blob, views, offset = b"", [], 0
    for array in arrays:
        data = array.tobytes()
        target = GL_ELEMENT_ARRAY_BUFFER if array is indices else GL_ARRAY_BUFFER
        views.append({"buffer": 0, "byteOffset": offset, "byteLength": len(data), "target": target})
        blob += data
        offset += len(data)
    accessors = [
        {"bufferView": 0, "componentType": GL_FLOAT, "count": 4, "type": "VEC3",
         "min": positions.min(axis=0).tolist(), "max": positions.max(axis=0).tolist()},
        {"bufferView": 1, "componentType": GL_FLOAT, "count": 4, "type": "VEC3"},
        {"bufferView": 2, "componentType": GL_FLOAT, "count": 4, "type": "VEC4"},
        {"bufferView": 3, "componentType": GL_FLOAT, "count": 4, "type": "VEC2"},
        {"bufferView": 4, "componentType": GL_UNSIGNED_SHORT, "count": 6, "type": "SCALAR"},
    ]
    return {
        "asset": {"version": "2.0", "generator": f"matview {__version__}"},
        "scene": 0,
        "scenes": [{"nodes": [0]}],
        "nodes": [{"mesh": 0, "name": name}],
        "meshes": [{
            "name": name,
            "primitives": [{
                "attributes": {"POSITION": 0, "NORMAL": 1, "TANGENT": 2, "TEXCOORD_0": 3},
                "indices": 4,
                "material": 0,
            }],
        }],
        "materials": [{
            "name": name,
            "pbrMetallicRoughness": {
                "baseColorTexture": {"index": 0},
                "metallicRoughnessTexture": {"index": 1},
                "metallicFactor": 1.0,
                "roughnessFactor": 1.0,
            },
            "normalTexture": {"index": 2},
        }],
        "textures": [{"sampler": 0, "source": i} for i in range(len(TEXTURES))],
        "images": [{"uri": texture_uris[kind], "mimeType": "image/png"} for kind in TEXTURES],
        "samplers": [{"magFilter": GL_LINEAR, "minFilter": GL_LINEAR_MIPMAP_LINEAR, "wrapS": GL_REPEAT, "wrapT": GL_REPEAT}],
        "buffers": [{"byteLength": len(blob), "uri": "data:application/octet-stream;base64," + base64.b64encode(blob).decode()}],
        "bufferViews": views,
        "accessors": accessors,
    }


def materialx_document(name: str, texture_uris: dict[str, str]) -> str:
    """A MaterialX 1.38 document: a standard_surface fed by the three textures via a nodegraph."""
    ident = re.sub(r"[^A-Za-z0-9_]", "_", name)
    base, mr, normal = (quoteattr(texture_uris[kind]) for kind in TEXTURES)
    return f"""<?xml version="1.0" encoding="UTF-8"?>
<!-- {_xml_comment(name)}: SVBRDF exported by matview {__version__} (metal-rough, see matview.core.export) -->
<materialx version="1.38" colorspace="lin_rec709">
  <nodegraph name="NG_{ident}">
    <image name="base_color_image" type="color3">
      <input name="file" type="filename" value={base} colorspace="srgb_texture" />
    </image>
    <image name="metallic_roughness_image" type="vector3">
      <input name="file" type="filename" value={mr} />
    </image>
    <separate3 name="metallic_roughness_channels" type="multioutput">
      <input name="in" type="vector3" nodename="metallic_roughness_image" />
    </separate3>
    <image name="normal_image" type="vector3">
      <input name="file" type="filename" value={normal} />
    </image>
    <normalmap name="normal_map" type="vector3">
      <input name="in" type="vector3" nodename="normal_image" />
    </normalmap>
    <output name="base_color_out" type="color3" nodename="base_color_image" />
    <output name="roughness_out" type="float" nodename="metallic_roughness_channels" output="outy" />
    <output name="metalness_out" type="float" nodename="metallic_roughness_channels" output="outz" />
    <output name="normal_out" type="vector3" nodename="normal_map" />
  </nodegraph>
  <standard_surface name="SR_{ident}" type="surfaceshader">
    <input name="base" type="float" value="1.0" />
    <input name="base_color" type="color3" nodegraph="NG_{ident}" output="base_color_out" />
    <input name="metalness" type="float" nodegraph="NG_{ident}" output="metalness_out" />
    <input name="specular" type="float" value="1.0" />
    <input name="specular_IOR" type="float" value="1.5" />
    <input name="specular_roughness" type="float" nodegraph="NG_{ident}" output="roughness_out" />
    <input name="normal" type="vector3" nodegraph="NG_{ident}" output="normal_out" />
  </standard_surface>
  <surfacematerial name="M_{ident}" type="material">
    <input name="surfaceshader" type="surfaceshader" nodename="SR_{ident}" />
  </surfacematerial>
</materialx>
"""


def _xml_comment(text: str) -> str:
    return text.replace("--", "- -")


def _check_svbrdf(svbrdf: torch.Tensor | SVBRDF) -> SVBRDF:
    maps = svbrdf if isinstance(svbrdf, SVBRDF) else SVBRDF(svbrdf)
    if maps.tensor.dim() != 3:
        raise ValueError(f"export: expected one SVBRDF of shape (10, H, W), got {tuple(maps.tensor.shape)}")
    if not torch.isfinite(maps.tensor).all():
        raise ValueError("export: the SVBRDF has NaN/Inf values")
    return maps


def check_export_name(name: str, what: str = "export name") -> str:
    """Refuse (MaterialError naming `what` and the value) a material name that is not a plain
    file name of letters, digits, '_', '-' and '.' (`matview.core.io.check_plain_name`): no
    separators, '..' or leading '.', so the files it names stay in the export's folder."""
    check_plain_name(name, what)
    if not re.fullmatch(r"[A-Za-z0-9_.-]+", name):
        raise MaterialError(f"{what} {name!r}: use letters, digits, '_', '-' and '.' (it names the exported files)")
    return name


def _check_target(path: str | os.PathLike, suffix: str) -> Path:
    path = Path(path)
    if path.suffix.lower() != suffix:
        raise ValueError(f"{path}: expected a file name ending in {suffix}")
    if not re.fullmatch(r"[A-Za-z0-9_.-]+", path.stem):
        raise ValueError(f"{path}: use letters, digits, '_', '-' and '.' in the name (it also names the textures)")
    path.parent.mkdir(parents=True, exist_ok=True)
    return path
