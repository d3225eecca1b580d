"""Make the bundled demo material and its synthetic flash photo (matview/samples/).

    .venv/bin/python scripts/make_samples.py                 # writes matview/samples/{material/,flash.png}
    .venv/bin/python scripts/make_samples.py --environment-photos   # natural.png, pair-flash.png, pair-no-flash.png
    .venv/bin/python scripts/make_samples.py --contact-sheet /tmp/sheet.png [--seed 0 --count 24]

The material is procedural (`training.procedural`, seed/index below), 256², saved in the
MatFusion layout. flash.png is its colocated flash render (DESIGN §3, camera and flash at
d = 2.414) with a touch of sensor noise (the training pipeline's Poisson + Gaussian model),
gamma 2.2, 8-bit: the stand-in "phone photo" the README's capture demo starts from.
--environment-photos renders the same material under the CC0 "courtyard" environment map of
../shared/data/envmaps/blender-studiolights with the training pipeline's condition renderer
(`training.conditions.ConditionRenderer`: shadows, ambient occlusion, white point, sensor noise):
natural.png (natural variant) and pair-flash.png + pair-no-flash.png (flash/no-flash variant).
--contact-sheet instead writes a grid of procedural samples (each: a side-lit render, the
flash render, and diffuse / specular / roughness / normals) to look at.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from matview.core.io import write_image  # noqa: E402
from matview.core.materials import save_material  # noqa: E402
from matview.render import render, render_colocated  # noqa: E402
from training.conditions import sensor_noise  # noqa: E402
from training.procedural import ProceduralMaterials  # noqa: E402

SAMPLES = REPO / "matview" / "samples"
DEMO_SEED, DEMO_INDEX, DEMO_SIZE = 2024, 13, 256
CAMERA_DISTANCE = 2.414
NOISE_SEED = 7


def display(linear: torch.Tensor) -> torch.Tensor:
    return linear.clamp(0, 1) ** (1 / 2.2)


def write_rgb(path: Path, chw: torch.Tensor) -> None:
    write_image(path, chw.permute(1, 2, 0).contiguous(), bits=8)


def make_demo(out: Path) -> None:
    material = ProceduralMaterials(seed=DEMO_SEED, size=DEMO_SIZE).sample(DEMO_INDEX)
    save_material(material, out / "material")
    flash = render_colocated(material, CAMERA_DISTANCE)
    noisy = sensor_noise(flash[None], torch.Generator().manual_seed(NOISE_SEED))[0].clamp(0, 1)
    write_rgb(out / "flash.png", display(noisy))
    print(f"wrote {out / 'material'} and {out / 'flash.png'}")


ENVIRONMENT = REPO.parent / "shared" / "data" / "envmaps" / "blender-studiolights" / "courtyard.exr"
ENVIRONMENT_SEED = 11


def make_environment_photos(out: Path) -> None:
    import tempfile

    from matview.core import variants
    from matview.core.geometry import DEFAULT_CAMERA_DISTANCE
    from matview.core.materials import load_material
    from training.conditions import ConditionRenderer, ConditionSettings

    material = load_material(out / "material").tensor[None]
    with tempfile.TemporaryDirectory() as folder:
        (Path(folder) / ENVIRONMENT.name).symlink_to(ENVIRONMENT)
        settings = ConditionSettings(envmap_dir=folder, env_samples=256, occlusion_range=(0.7, 0.7),
                                     natural_distance_range=(DEFAULT_CAMERA_DISTANCE, DEFAULT_CAMERA_DISTANCE),
                                     flash_ratio_range=(0.5, 0.5))
        natural = ConditionRenderer(variants.NATURAL, settings)(material, torch.Generator().manual_seed(ENVIRONMENT_SEED))
        pair = ConditionRenderer(variants.FLASH_NO_FLASH, settings)(material, torch.Generator().manual_seed(ENVIRONMENT_SEED))
    write_rgb(out / "natural.png", display(natural.photos[0, 0]))
    write_rgb(out / "pair-flash.png", display(pair.photos[0, 0]))
    write_rgb(out / "pair-no-flash.png", display(pair.photos[0, 1]))
    print(f"wrote {out / 'natural.png'}, {out / 'pair-flash.png'} and {out / 'pair-no-flash.png'}")


def tile(material: torch.Tensor) -> torch.Tensor:
    """(3, S, 2S + S/2·2...) one contact-sheet cell: side-lit render | flash render | the four maps."""
    camera = torch.tensor([0.0, 0.0, CAMERA_DISTANCE])
    side = render(material, torch.tensor([1.5, 1.0, 1.8]), camera)
    flash = render_colocated(material, CAMERA_DISTANCE)
    half = lambda x: torch.nn.functional.avg_pool2d(x[None], 2)[0]
    maps = torch.cat([
        torch.cat([half(display(material[0:3])), half(display(material[3:6]))], 2),
        torch.cat([half(material[6:7].expand(3, -1, -1)), half(material[7:10] * 0.5 + 0.5)], 2),
    ], 1)
    cell = torch.cat([display(side), display(flash), maps], 2)
    return torch.nn.functional.pad(cell, (4, 4, 4, 4), value=1.0)


def contact_sheet(path: Path, seed: int, count: int, size: int, columns: int = 3) -> None:
    materials = ProceduralMaterials(seed=seed, size=size)
    cells = [tile(materials.sample(index)) for index in range(count)]
    blank = torch.ones_like(cells[0])
    rows = [torch.cat((cells[i:i + columns] + [blank] * columns)[:columns], 2) for i in range(0, count, columns)]
    write_rgb(path, torch.cat(rows, 1))
    families = [materials.family(index) for index in range(count)]
    print(f"wrote {path}: seed {seed}, indices 0..{count - 1} ({', '.join(families)})")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=SAMPLES, help="output folder (default matview/samples)")
    parser.add_argument("--contact-sheet", type=Path, default=None, metavar="PNG",
                        help="write a grid of procedural samples to PNG instead of the demo files")
    parser.add_argument("--environment-photos", action="store_true",
                        help="write natural.png, pair-flash.png and pair-no-flash.png (needs ../shared/data/envmaps)")
    parser.add_argument("--seed", type=int, default=0, help="contact sheet: generator seed")
    parser.add_argument("--count", type=int, default=24, help="contact sheet: number of samples")
    parser.add_argument("--size", type=int, default=192, help="contact sheet: sample resolution")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    if args.contact_sheet is not None:
        contact_sheet(args.contact_sheet, args.seed, args.count, args.size)
    elif args.environment_photos:
        make_environment_photos(args.out)
    else:
        make_demo(args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
