"""Material folders and importers: files in, `SVBRDF` out, and the MatFusion layout back out.

Layouts `load_material` recognises (how each file's values are read):

* **MatFusion layout**, a folder `{diffuse,specular,roughness,normals}.{png,exr,tif,tiff}`.
  diffuse/specular: 8- and 16-bit files (PNG, TIFF) are gamma-2.2 encoded (linear = v^2.2),
  half/float files (EXR, float TIFF) hold linear values; roughness: linear in every format
  (the first channel of an RGB file); normals: n·0.5+0.5 in every format, OpenGL.
* **Metal-rough sets**, a folder with a base colour, roughness and normal map (metallic is
  optional; without one the material is a dielectric, m = 0; a file's role is the last map
  word in its name, and other maps such as disp/ao/arm/height are ignored), named like ambientCG
  (`*_Color`, `*_Metalness`, `*_Roughness`, `*_NormalGL` / `*_NormalDX`), Poly Haven
  (`*_diff_*`, `*_metal_*`, `*_rough_*`, `*_nor_gl_*` / `*_nor_dx_*`) or generically
  (basecolor/albedo/color, metallic/metalness, roughness, normal); .jpg files are accepted
  too. Base colour is gamma 2.2 in 8/16-bit files, linear in float files; metallic and
  roughness are linear. Converted with the reference formula of
  `matview.core.maps.metal_rough_to_diffuse_specular` (diffuse = base·(1 - m),
  specular = base·m + 0.04, clipped to [0, 1]). The normal convention comes from the name
  (gl/dx); a name without a hint is read as OpenGL.
* **matview export presets** (`matview.core.export_presets`): a folder with `matview-material.json`,
  the manifest naming each file's role and packing (ORM: roughness G, metallic B; Unity's
  metallic-smoothness: metallic R, roughness 1 − A), the normal convention and the base colour
  encoding (sRGB, or linear in EXR files). The manifest wins over the file names.
* **INRIA 5-panel PNG** (Deschaintre et al. 2018), one image 5H wide: photo | normals |
  diffuse | roughness | specular. All four maps are stored linear (no gamma): Deschaintre's
  renderer uses the stored values directly and MatFusion's loader reads this set with
  `texture_gamma: 1.0`. The photo panel is ignored; roughness is its first channel.
* **Strip**, one image 4H wide: diffuse | specular | roughness | normals, as the MatFusion
  demo writes it (read like the MatFusion layout: gamma 2.2 for 8/16-bit diffuse/specular).

Normals are renormalised (z < 0 negated, as the reference renderer does) and albedos and
roughness clipped to [0, 1], so every loaded SVBRDF meets DESIGN §2.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
import torch

from matview.core.geometry import DISPLAY_GAMMA
from matview.core.io import (
    DECODE_MEMORY_VARIABLE,
    MaterialError,
    atomic_path,
    decode_budget,
    image_shape,
    image_size,
    is_float_depth,
    plain_file_name,
    read_image_and_depth,
    write_image,
)
from matview.core.maps import (
    SVBRDF,
    flip_normal_convention,
    metal_rough_to_diffuse_specular,
    normalize_normals,
)

NormalConvention = Literal["auto", "gl", "dx"]

MAP_GAMMA = DISPLAY_GAMMA
MATFUSION_PARTS = ("diffuse", "specular", "roughness", "normals")
MATFUSION_EXTENSIONS = (".png", ".exr", ".tif", ".tiff")
IMPORT_EXTENSIONS = (".exr", ".tif", ".tiff", ".png", ".jpg", ".jpeg")  # preferred first
SAVE_FORMATS = {"png": (".png", 8), "png16": (".png", 16), "exr": (".exr", "float"), "tiff": (".tiff", 16)}

# Metal-rough roles: a file's role is the last token of its name that is a role word.
ROLE_WORDS = {
    "base": ("basecolor", "basecolour", "albedo", "color", "colour", "diff"),
    "metallic": ("metallic", "metalness", "metal"),
    "roughness": ("roughness", "rough"),
    "normal": ("normal", "normals", "nor", "nrm", "normalgl", "normaldx", "norgl", "nordx"),
    # packed maps, read when there is no separate roughness (metallic) map
    "orm": ("orm", "arm", "occlusionroughnessmetallic"),  # R occlusion, G roughness, B metallic
    "metallic_smoothness": ("metallicsmoothness",),  # Unity: R metallic, A smoothness = 1 - roughness
}
# Words naming other kinds of map: a file whose last map word is one of these plays no role,
# so "rusty_metal_disp_2k" is a displacement map, not a metallic one.
OTHER_MAP_WORDS = (
    "disp", "displacement", "height", "bump", "ao", "ambientocclusion", "occlusion",
    "opacity", "alpha", "mask", "spec", "specular", "gloss", "glossiness", "emission", "emissive",
    "translucency", "transmission", "sss", "diffuse", "preview", "thumb", "thumbnail", "idmap", "cavity",
)
EXPORT_MANIFEST = "matview-material.json"  # written by matview.core.export_presets
# Roles a manifest may list that loading uses (displacement and normal_dx are not needed).
MANIFEST_ROLES = ("base", "roughness", "metallic", "normal", "orm", "metallic_smoothness")
GL_HINTS = ("gl", "opengl", "normalgl", "norgl")
DX_HINTS = ("dx", "directx", "normaldx", "nordx")


@dataclass(frozen=True)
class MaterialLayout:
    """What `detect_layout` found: the layout kind, the file for each role, and the
    normal convention of the files ("gl"/"dx")."""

    kind: Literal["matfusion", "metal-rough", "inria", "strip"]
    files: dict[str, Path] = field(default_factory=dict)
    normal_convention: Literal["gl", "dx"] = "gl"
    base_encoding: Literal["gamma", "srgb", "linear"] = "gamma"  # of 8/16-bit base colour files


def _tokens(path: Path) -> list[str]:
    return [token for token in re.split(r"[^a-z0-9]+", path.stem.lower()) if token]


def _role_of(path: Path) -> str | None:
    for token in reversed(_tokens(path)):
        if token in OTHER_MAP_WORDS:
            return None
        for role, words in ROLE_WORDS.items():
            if token in words:
                return role
    return None


def _convention_hint(path: Path) -> Literal["gl", "dx"] | None:
    tokens = set(_tokens(path))
    if tokens & set(DX_HINTS):
        return "dx"
    if tokens & set(GL_HINTS):
        return "gl"
    return None


def _image_files(folder: Path, extensions: tuple[str, ...]) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in extensions)


def _matfusion_files(folder: Path) -> dict[str, list[Path]]:
    found: dict[str, list[Path]] = {part: [] for part in MATFUSION_PARTS}
    for path in _image_files(folder, MATFUSION_EXTENSIONS):
        if path.stem.lower() in found:
            found[path.stem.lower()].append(path)
    return found


def _pick(role: str, candidates: list[Path], prefer: Literal["gl", "dx"] | None) -> Path:
    if prefer is not None and len(candidates) > 1:
        hinted = [p for p in candidates if _convention_hint(p) == prefer]
        candidates = hinted or candidates
    best_rank = min(IMPORT_EXTENSIONS.index(p.suffix.lower()) for p in candidates)
    best = [p for p in candidates if IMPORT_EXTENSIONS.index(p.suffix.lower()) == best_rank]
    if len(best) > 1:
        names = ", ".join(p.name for p in best)
        raise MaterialError(f"{best[0].parent}: several {role} maps ({names}); keep one")
    return best[0]


def detect_layout(path: str | os.PathLike, normal_convention: NormalConvention = "auto") -> MaterialLayout:
    """Find which layout `path` holds (see the module notes) and which file plays each role.

    Raises MaterialError for a missing path, a folder without recognisable maps (listing
    the names looked for), a set with a map missing, or an ambiguous choice of files.
    """
    path = Path(path)
    if not path.exists():
        raise MaterialError(f"{path}: no such file or folder")
    if path.is_file():
        return _detect_single_image(path)
    if (path / EXPORT_MANIFEST).is_file():
        return _manifest_layout(path / EXPORT_MANIFEST)

    matfusion = _matfusion_files(path)
    if all(matfusion.values()):
        files = {part: _pick(part, found, None) for part, found in matfusion.items()}
        return MaterialLayout("matfusion", files, "gl")

    roles: dict[str, list[Path]] = {role: [] for role in ROLE_WORDS}
    for candidate in _image_files(path, IMPORT_EXTENSIONS):
        role = _role_of(candidate)
        if role is not None:
            roles[role].append(candidate)
    if roles["base"]:
        if not roles["roughness"] and (roles["orm"] or roles["metallic_smoothness"]):
            roles["roughness"] = roles["orm"] or roles["metallic_smoothness"]  # a stand-in for the check below
        missing = [role for role in ("roughness", "normal") if not roles[role]]
        if missing:
            looked_for = "; ".join(f"{role}: names containing {'/'.join(ROLE_WORDS[role])}" for role in missing)
            raise MaterialError(f"{path}: metal-rough set without a {' or '.join(missing)} map (looked for {looked_for})")
        prefer = "gl" if normal_convention == "auto" else normal_convention  # GL first when both exist
        files = {role: _pick(role, found, prefer if role == "normal" else None) for role, found in roles.items() if found}
        if files["roughness"] in (files.get("orm"), files.get("metallic_smoothness")):
            del files["roughness"]
        if "roughness" in files and "metallic" in files:  # separate maps: the packed ones are not needed
            files.pop("orm", None), files.pop("metallic_smoothness", None)
        return MaterialLayout("metal-rough", files, _convention_hint(files["normal"]) or "gl")

    if any(matfusion.values()):
        missing = [part for part, found in matfusion.items() if not found]
        looked_for = ", ".join(f"{part}{{{','.join(MATFUSION_EXTENSIONS)}}}" for part in missing)
        raise MaterialError(f"{path}: MatFusion layout with {', '.join(missing)} missing (looked for {looked_for})")

    raise MaterialError(
        f"{path}: no recognisable material maps. Looked for the MatFusion layout "
        f"({'/'.join(MATFUSION_PARTS)} with extension {'/'.join(MATFUSION_EXTENSIONS)}) and for "
        f"metal-rough sets (a base colour named {'/'.join(ROLE_WORDS['base'])}, plus roughness and normal maps)"
    )


def _manifest_layout(manifest: Path) -> MaterialLayout:
    """The layout a matview export manifest describes (`matview.core.export_presets`)."""
    import json

    try:
        record = json.loads(manifest.read_text())
        for role, name in record["files"].items():  # files in the manifest's folder only: no '/', '..' or absolute paths
            if not isinstance(name, str) or plain_file_name(name) != name:
                raise MaterialError(f"{manifest}: the {role} file {name!r} is not a file name in the manifest's folder "
                                    "(no '/', '..' or absolute paths); refusing to read it")
        files = {role: manifest.parent / name for role, name in record["files"].items() if role in MANIFEST_ROLES}
        convention, encoding = record["normal_convention"], record["base_color_encoding"]
    except MaterialError:
        raise
    except (OSError, ValueError, KeyError, TypeError, AttributeError, RecursionError) as error:
        raise MaterialError(f"{manifest}: not a readable matview export manifest ({type(error).__name__}: {error})") from error
    if convention not in ("gl", "dx") or encoding not in ("srgb", "linear", "gamma"):
        raise MaterialError(f"{manifest}: normal_convention {convention!r} / base_color_encoding {encoding!r} "
                            "must be gl|dx / srgb|linear|gamma")
    has_roughness = "roughness" in files or "orm" in files or "metallic_smoothness" in files
    if "base" not in files or "normal" not in files or not has_roughness:
        raise MaterialError(f"{manifest}: lists {sorted(files)}; a material needs base, normal and roughness "
                            "(a roughness, orm or metallic_smoothness file)")
    missing = [path.name for path in files.values() if not path.is_file()]
    if missing:
        raise MaterialError(f"{manifest}: lists files that are not there: {', '.join(missing)}")
    return MaterialLayout("metal-rough", files, convention, encoding)


def _detect_single_image(path: Path) -> MaterialLayout:
    width, height = image_size(path)
    if width == 5 * height:
        return MaterialLayout("inria", {"image": path}, "gl")
    if width == 4 * height:
        return MaterialLayout("strip", {"image": path}, "gl")
    raise MaterialError(
        f"{path}: a {width}x{height} image is neither an INRIA 5-panel image (width 5 x height: "
        "photo | normals | diffuse | roughness | specular) nor a strip (width 4 x height: "
        "diffuse | specular | roughness | normals)"
    )


# --- decoding ------------------------------------------------------------------------


def _channels(pixels: np.ndarray, wanted: int, path: Path, what: str) -> np.ndarray:
    """(H, W, C) -> (wanted, H, W) tensor-ready array; RGB needs 3 or 4 channels, grey takes the first."""
    channels = pixels.shape[2]
    if wanted == 3 and channels not in (3, 4):
        raise MaterialError(f"{path}: {what} map has {channels} channel(s); expected 3 (RGB) or 4 (RGBA)")
    return np.ascontiguousarray(pixels[:, :, :wanted].transpose(2, 0, 1))


def _decode(pixels: np.ndarray, depth, role: str, path: Path, gamma_if_integer: bool) -> torch.Tensor:
    if role in ("diffuse", "specular", "base"):
        values = torch.from_numpy(_channels(pixels, 3, path, role))
        if gamma_if_integer and not is_float_depth(depth):
            values = values.clamp(min=0) ** MAP_GAMMA
        return values
    if role in ("roughness", "metallic"):
        return torch.from_numpy(_channels(pixels, 1, path, role))
    if role == "normals":
        return torch.from_numpy(_channels(pixels, 3, path, "normal")) * 2 - 1
    raise AssertionError(role)


def _check_same_size(arrays: dict[Path, np.ndarray]) -> None:
    sizes = {path: array.shape[:2] for path, array in arrays.items()}
    if len(set(sizes.values())) > 1:
        listing = ", ".join(f"{path.name} {w}x{h}" for path, (h, w) in sizes.items())
        folder = next(iter(arrays)).parent
        raise MaterialError(f"{folder}: maps differ in size ({listing}); all maps must have the same size")


def _assemble(diffuse, specular, roughness, normals, convention: str) -> SVBRDF:
    if convention == "dx":
        normals = flip_normal_convention(normals)
    return SVBRDF.from_parts(
        diffuse.clamp(0, 1), specular.clamp(0, 1), roughness.clamp(0, 1), normalize_normals(normals)
    )


def _load_matfusion(layout: MaterialLayout, convention: str) -> SVBRDF:
    read = {part: read_image_and_depth(layout.files[part]) for part in MATFUSION_PARTS}
    _check_same_size({layout.files[part]: pixels for part, (pixels, _) in read.items()})
    maps = {
        part: _decode(pixels, depth, part, layout.files[part], gamma_if_integer=True)
        for part, (pixels, depth) in read.items()
    }
    return _assemble(maps["diffuse"], maps["specular"], maps["roughness"], maps["normals"], convention)


def _load_metal_rough(layout: MaterialLayout, convention: str) -> SVBRDF:
    read = {role: read_image_and_depth(path) for role, path in layout.files.items()}
    _check_same_size({layout.files[role]: pixels for role, (pixels, _) in read.items()})

    def decode(role: str, as_role: str) -> torch.Tensor:
        pixels, depth = read[role]
        return _decode(pixels, depth, as_role, layout.files[role], gamma_if_integer=True)

    def channel(role: str, index: int) -> torch.Tensor:
        pixels, _ = read[role]
        if pixels.shape[2] <= index:
            raise MaterialError(f"{layout.files[role]}: a packed {role} map needs {index + 1} channels, has {pixels.shape[2]}")
        return torch.from_numpy(np.ascontiguousarray(pixels[None, :, :, index]))

    if layout.base_encoding == "srgb" and not is_float_depth(read["base"][1]):
        base = srgb_to_linear(torch.from_numpy(_channels(read["base"][0], 3, layout.files["base"], "base")))
    else:
        base = decode("base", "base").clamp(0, 1)
    if "metallic" in read:
        metallic = decode("metallic", "metallic")
    elif "orm" in read:
        metallic = channel("orm", 2)
    elif "metallic_smoothness" in read:
        metallic = channel("metallic_smoothness", 0)
    else:
        metallic = torch.zeros_like(base[:1])
    if "roughness" in read:
        roughness = decode("roughness", "roughness")
    elif "orm" in read:
        roughness = channel("orm", 1)
    else:
        roughness = 1.0 - channel("metallic_smoothness", 3)
    diffuse, specular = metal_rough_to_diffuse_specular(base.clamp(0, 1), metallic.clamp(0, 1))
    return _assemble(diffuse, specular, roughness, decode("normal", "normals"), convention)


def srgb_to_linear(encoded: torch.Tensor) -> torch.Tensor:
    """The inverse sRGB transfer function (IEC 61966-2-1) on values clamped to [0, 1]."""
    c = encoded.clamp(0, 1)
    return torch.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def _load_panels(layout: MaterialLayout, convention: str) -> SVBRDF:
    path = layout.files["image"]
    pixels, depth = read_image_and_depth(path)
    count = 5 if layout.kind == "inria" else 4
    side = pixels.shape[1] // count
    panels = [pixels[:, i * side : (i + 1) * side] for i in range(count)]
    if layout.kind == "inria":
        _, normals, diffuse, roughness, specular = panels
        gamma = False  # INRIA maps are stored linear
    else:
        diffuse, specular, roughness, normals = panels
        gamma = True
    if pixels.shape[2] not in (3, 4):
        raise MaterialError(f"{path}: {layout.kind} image has {pixels.shape[2]} channel(s); expected 3 (RGB) or 4 (RGBA)")
    return _assemble(
        _decode(diffuse, depth, "diffuse", path, gamma),
        _decode(specular, depth, "specular", path, gamma),
        _decode(roughness, depth, "roughness", path, gamma),
        _decode(normals, depth, "normals", path, gamma),
        convention,
    )


def load_material(
    path: str | os.PathLike, size: int | None = None, *, normal_convention: NormalConvention = "auto"
) -> SVBRDF:
    """Load a material folder or image (layouts in the module notes) -> SVBRDF (10, H, W).

    `size` resamples to size×size (area averaging when shrinking, bilinear when enlarging;
    the material must then be square). `normal_convention`: "auto" reads the MatFusion,
    INRIA and strip layouts as OpenGL and metal-rough normals by their file name (gl/dx,
    OpenGL when the name says neither); "gl" or "dx" states the convention of the files
    and overrides that. Raises MaterialError naming the file and the problem.
    """
    if normal_convention not in ("auto", "gl", "dx"):
        raise ValueError(f"normal_convention must be 'auto', 'gl' or 'dx', got {normal_convention!r}")
    layout = detect_layout(path, normal_convention)
    check_decode_memory(path, layout)
    convention = layout.normal_convention if normal_convention == "auto" else normal_convention
    if layout.kind == "matfusion":
        svbrdf = _load_matfusion(layout, convention)
    elif layout.kind == "metal-rough":
        svbrdf = _load_metal_rough(layout, convention)
    else:
        svbrdf = _load_panels(layout, convention)
    if size is not None:
        if not isinstance(size, int) or size < 1:
            raise ValueError(f"size must be a positive int, got {size!r}")
        height, width = svbrdf.size
        if height != width:
            raise MaterialError(
                f"{path}: material is {width}x{height}; resizing to {size}x{size} needs a square material "
                "(crop it first, or load without size)"
            )
        svbrdf = svbrdf.resized(size)
    return svbrdf


# Peak bytes of loading, per byte of the files' float32 pixels: measured 3.5x (a 32768x8192 strip)
# and 3.8x (four 4096² maps), so 4x, plus the SVBRDF itself (10 float32 channels).
DECODE_OVERHEAD = 4


def decode_memory(layout: MaterialLayout) -> int:
    """The bytes loading `layout` takes at its peak (estimated from the files' headers)."""
    shapes = {path: image_shape(path) for path in set(layout.files.values())}
    decoded = sum(width * height * channels * 4 for width, height, channels in shapes.values())
    width, height, _ = next(iter(shapes.values()))
    if layout.kind in ("inria", "strip"):
        width //= 5 if layout.kind == "inria" else 4
    return DECODE_OVERHEAD * decoded + width * height * 10 * 4


def check_decode_memory(path: str | os.PathLike, layout: MaterialLayout) -> None:
    """Refuse, before decoding, a material whose loading would take more than `decode_budget()`
    (the pixel limit bounds each image, not the memory a material's maps take together)."""
    need, budget = decode_memory(layout), decode_budget()
    if need > budget:
        sizes = ", ".join(f"{p.name} {w}x{h}x{c}" for p, (w, h, c) in ((p, image_shape(p)) for p in layout.files.values()))
        raise MaterialError(f"{path}: loading this material takes about {need / 2**30:.2f} GiB ({sizes}), past the "
                            f"budget of {budget / 2**30:.2f} GiB (half the available memory, at most 8 GiB; set "
                            f"{DECODE_MEMORY_VARIABLE}=BYTES to allow more); nothing was decoded")


# --- saving --------------------------------------------------------------------------


def foreign_files(folder: str | os.PathLike) -> list[str]:
    """Names in `folder` that are not MatFusion map files (sorted); only a folder without
    any may be replaced by `save_material`."""
    return sorted(
        entry.name for entry in Path(folder).iterdir()
        if not (entry.is_file() and entry.stem.lower() in MATFUSION_PARTS and entry.suffix.lower() in MATFUSION_EXTENSIONS)
    )


def check_replaceable(folder: str | os.PathLike) -> None:
    """MaterialError unless `folder` is absent or a folder of MatFusion map files only."""
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise MaterialError(f"{folder}: exists and is not a folder")
    foreign = foreign_files(folder) if folder.is_dir() else []
    if foreign:
        listed = ", ".join(foreign[:5]) + (f" and {len(foreign) - 5} more" if len(foreign) > 5 else "")
        raise MaterialError(
            f"{folder}: exists and holds files other than MatFusion maps ({listed}); refusing to replace it "
            "(choose a new folder or empty this one)"
        )


def _encoded_maps(svbrdf: SVBRDF, depth) -> dict[str, np.ndarray]:
    """name -> (H, W, C) values as stored in a file of `depth` (gamma for integer albedos)."""
    albedo_power = 1.0 if is_float_depth(depth) else 1.0 / MAP_GAMMA
    encoded = {
        "diffuse": svbrdf.diffuse.detach().cpu().clamp(0, 1) ** albedo_power,
        "specular": svbrdf.specular.detach().cpu().clamp(0, 1) ** albedo_power,
        "roughness": svbrdf.roughness.detach().cpu().clamp(0, 1),
        "normals": normalize_normals(svbrdf.normals.detach().cpu()) * 0.5 + 0.5,
    }
    return {name: values.permute(1, 2, 0).numpy() for name, values in encoded.items()}


def save_material(
    svbrdf: SVBRDF | torch.Tensor, folder: str | os.PathLike, format: str = "png"
) -> Path:
    """Write `svbrdf` (10, H, W) as a MatFusion-layout folder, atomically.

    `format`: "png" (8-bit), "png16" (16-bit PNG), "tiff" (16-bit TIFF) — diffuse/specular
    gamma-2.2 encoded, roughness linear — or "exr" (float, all linear). Normals are
    n·0.5+0.5 in every format; albedos and roughness are clipped to [0, 1] and normals
    renormalised. The maps are written to a temporary folder beside `folder`, which is then
    renamed into place; an existing `folder` is replaced only if it holds nothing but
    MatFusion map files (otherwise MaterialError). Returns the folder.
    """
    if format not in SAVE_FORMATS:
        raise ValueError(f"format must be one of {sorted(SAVE_FORMATS)}, got {format!r}")
    if not isinstance(svbrdf, SVBRDF):
        svbrdf = SVBRDF(torch.as_tensor(svbrdf))
    if svbrdf.tensor.dim() != 3:
        raise ValueError(f"save_material: expected one SVBRDF (10, H, W), got shape {tuple(svbrdf.tensor.shape)}")
    folder = Path(folder)
    check_replaceable(folder)
    extension, depth = SAVE_FORMATS[format]
    with atomic_path(folder, folder=True) as staging:
        for name, values in _encoded_maps(svbrdf, depth).items():
            write_image(staging / f"{name}{extension}", values, bits=depth)
    return folder


