"""`matview export MATERIAL --preset P -o DIR`: a material as the texture set a tool expects."""

from __future__ import annotations

import argparse
from pathlib import Path

from matview.cli.arguments import number, output_path

DESCRIPTION = """\
Write a material (a capture's seed folder, a MatFusion-layout folder, a metal-rough set, or an
INRIA/strip image) as the texture set of an engine, library or DCC tool:

  gltf       NAME.gltf + NAME_baseColor, NAME_occlusionRoughnessMetallic (packed), NAME_normal (OpenGL)
  polyhaven  NAME_diff_1k, NAME_rough_1k, NAME_metal_1k, NAME_nor_gl_1k, NAME_disp_1k
  ambientcg  NAME_1K-PNG_Color, _Roughness, _Metalness, _NormalGL, _NormalDX, _Displacement
  unreal     T_NAME_BC, T_NAME_ORM (occlusion, roughness, metallic), T_NAME_N (DirectX), T_NAME_H
  unity      NAME_Albedo, NAME_MetallicSmoothness (metallic R, smoothness A), NAME_Normal (OpenGL), NAME_Height
  blender    NAME_BaseColor, NAME_Roughness, NAME_Metallic, NAME_Normal (OpenGL), NAME_Displacement

Base colour is sRGB in PNGs (linear in EXR); displacement is the height integrated from the
normals, scaled to [0, 1], its range recorded in DIR/matview-material.json, the manifest that
lets `matview render` / `load_material` read the folder back. One material per folder.

Examples:
  matview export capture/seed-0003 --preset polyhaven --name oak -o exports/oak
  matview export capture/seed-0003 --preset unreal --format png16 --physical-size 0.5 -o exports/oak-ue"""


def register(subparsers: argparse._SubParsersAction) -> None:
    from matview.core.export_presets import FORMATS, PRESETS

    parser = subparsers.add_parser("export", help="write a material as glTF, Poly Haven, ambientCG, Unreal, Unity "
                                   "or Blender textures", description=DESCRIPTION,
                                   formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("material", type=Path, help="material folder or image")
    parser.add_argument("--preset", required=True, choices=list(PRESETS), help="naming and packing of the target")
    parser.add_argument("-o", "--output", type=output_path, default=None, metavar="DIR",
                        help="folder to write (default: NAME-PRESET beside the current folder)")
    parser.add_argument("--name", type=_export_name, default=None,
                        help="material name in the file names: letters, digits, '_', '-', '.', no separators "
                        "(default: the material's folder name)")
    parser.add_argument("--format", default="png", choices=list(FORMATS), help="png (8-bit, default), png16 or exr (half float)")
    parser.add_argument("--physical-size", type=number(1e-6, 1e6), default=None, metavar="METRES",
                        help="the material's width in metres, recorded in the manifest and the glTF quad")
    parser.add_argument("--tileable", action="store_true", help="integrate the displacement with wrap-around (maps that tile)")
    parser.set_defaults(run=run)


def _export_name(text: str) -> str:
    """An argparse type: a name for the exported files that keeps them in -o (`check_export_name`)."""
    from matview.core.export import check_export_name
    from matview.core.io import MaterialError

    try:
        return check_export_name(text, "--name")
    except MaterialError as error:
        raise argparse.ArgumentTypeError(str(error)) from None


def default_name(material: Path) -> str:
    """A file-name-safe material name from its path (letters, digits, '_', '-')."""
    import re

    stem = material.name if material.is_dir() else material.stem
    return re.sub(r"[^A-Za-z0-9_-]+", "_", stem).strip("_")[:100] or "material"


def run(args: argparse.Namespace) -> int:
    from matview.core.export_presets import export_preset
    from matview.core.materials import load_material

    material = load_material(args.material)
    name = args.name or default_name(args.material.resolve())
    folder = args.output if args.output is not None else Path(f"{name}-{args.preset}")
    paths = export_preset(material, folder, name, args.preset, format=args.format, physical_size=args.physical_size,
                          tileable=args.tileable)
    print(f"wrote {args.preset} export of {args.material} to {folder}/: " + ", ".join(sorted(p.name for p in paths.values())))
    return 0
