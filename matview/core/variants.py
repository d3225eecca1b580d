"""The model variants (DESIGN §5): what each is conditioned on, in one table.

A `Variant` is parsed once where a name comes in (the CLI, `capture`, the explorer's state,
a checkpoint's config.json, the training config) and passed on as the object; the code below
those entry points asks it questions (`variant.condition_channels`, `variant.has_flash`, …)
instead of comparing names. This is the only module that spells the variant names out
(`tests/core/test_variants.py` checks that).

| variant        | photos                   | condition channels                               |
|----------------|--------------------------|--------------------------------------------------|
| unconditional  | none                     | none (the model gets cond=None)                  |
| colocated      | flash photo              | photo·2−1 (3), halfway map (3, raw unit vector)  |
| natural        | photo                    | photo·2−1 (3)                                    |
| flash-no-flash | flash photo, no-flash    | flash·2−1 (3), no-flash·2−1 (3)                  |

The authors' released checkpoints carry the same facts in their own words: the file names of
the MatFusion release (`unconditional_v1_*`, `flash_v1_*`, `env_v1_*`, `fnf_v1_*`: each
variant's `release_name`) and the `inputs` list of the JAX release's mode.json
(`reference_inputs`). `from_release_name` and `from_reference_inputs` read them back. The
bundled demo photos of each variant (`matview/samples/`) are its `sample_photos`.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Variant:
    """One model variant.

    name: as on the command line and in config.json. condition_channels: k, the U-Net has
    10 + k inputs. photo_roles: what each photo is, in the order capture takes them.
    has_flash: a photo is lit by a flash at the camera (colocated render, flash baselines).
    needs_envmap: its photos are environment-lit (training renders them from HDR maps; eval
    needs --envmap to render the input). normalizes_exposure: its models train on
    white-point-normalised photos, so capture normalises its photos the same way
    (`matview.core.geometry.white_point`; the colocated model trains on raw unit-light renders
    as well as normalised ones, so its photos are used as they are). release_name: the prefix
    of the authors' released checkpoint files for this variant (`flash_v1_jax.tar.lz4`, …).
    reference_inputs: the reference's names of the condition images, in channel order (the
    `inputs` of its mode.json). sample_photos: the file names of the bundled demo photos of
    this variant in `matview/samples/` (synthetic renders of its demo material), in the order
    capture takes them; none for the unconditional variant (`matview.core.demo.photos`).
    """

    name: str
    condition_channels: int
    photo_roles: tuple[str, ...]
    has_flash: bool
    needs_envmap: bool
    normalizes_exposure: bool
    release_name: str = ""
    reference_inputs: tuple[str, ...] = ()
    sample_photos: tuple[str, ...] = ()

    def __str__(self) -> str:
        return self.name

    @property
    def conditional(self) -> bool:
        """Whether the variant takes photos (every one but unconditional)."""
        return self.condition_channels > 0

    @property
    def photos_needed(self) -> int:
        """How many photos the variant takes (0, 1 or 2)."""
        return len(self.photo_roles)

    def check_photo_count(self, count: int) -> None:
        """ValueError, saying what the variant wants, unless `count` photos fit it."""
        wanted = self.photos_needed
        if count == wanted:
            return
        if wanted == 0:
            raise ValueError(f"the {self.name} variant takes no photos, got {count}; use --variant {_alternatives(CONDITIONAL)}")
        roles = " and ".join(self.photo_roles)
        if wanted == 1:
            pairs = [v for v in CONDITIONAL if v.photos_needed == 2]
            hint = f"; for a flash/no-flash pair use --variant {_alternatives(pairs)}"
        else:
            singles = [f"{v.name} (flash)" if v.has_flash else v.name for v in CONDITIONAL if v.photos_needed == 1]
            hint = f"; for a single photo use --variant {' or '.join(singles)}"
        plural = "photo" if wanted == 1 else "photos"
        raise ValueError(f"the {self.name} variant takes {wanted} {plural} ({roles}), got {count}{hint}")


UNCONDITIONAL = Variant("unconditional", 0, (), has_flash=False, needs_envmap=False, normalizes_exposure=False,
                        release_name="unconditional", reference_inputs=())
COLOCATED = Variant("colocated", 6, ("a flash photo (flash next to the lens)",),
                    has_flash=True, needs_envmap=False, normalizes_exposure=False,
                    release_name="flash", reference_inputs=("rast_flash", "rast_halfway"),
                    sample_photos=("flash.png",))
NATURAL = Variant("natural", 3, ("a photo under the ambient light",),
                  has_flash=False, needs_envmap=True, normalizes_exposure=True,
                  release_name="env", reference_inputs=("render",), sample_photos=("natural.png",))
FLASH_NO_FLASH = Variant("flash-no-flash", 6, ("the flash photo", "the no-flash photo of the same view"),
                         has_flash=True, needs_envmap=True, normalizes_exposure=True,
                         release_name="fnf", reference_inputs=("render", "other_render"),
                         sample_photos=("pair-flash.png", "pair-no-flash.png"))

#: every variant by name, unconditional first
VARIANTS: dict[str, Variant] = {v.name: v for v in (UNCONDITIONAL, COLOCATED, NATURAL, FLASH_NO_FLASH)}
#: the variants that take photos (what capture, eval, the explorer and sessions offer)
CONDITIONAL: tuple[Variant, ...] = tuple(v for v in VARIANTS.values() if v.conditional)
#: names, for argparse choices and traitlets enums
NAMES: tuple[str, ...] = tuple(VARIANTS)
CONDITIONAL_NAMES: tuple[str, ...] = tuple(v.name for v in CONDITIONAL)


def _alternatives(variants) -> str:
    names = [v.name for v in variants]
    return names[0] if len(names) == 1 else f"{', '.join(names[:-1])} or {names[-1]}"


def get(variant: Variant | str) -> Variant:
    """The Variant of a name (a Variant is returned as it is); ValueError naming the choices."""
    if isinstance(variant, Variant):
        return variant
    found = VARIANTS.get(variant) if isinstance(variant, str) else None
    if found is None:
        raise ValueError(f"unknown variant {variant!r}: expected one of {', '.join(VARIANTS)}")
    return found


def conditional(variant: Variant | str, what: str) -> Variant:
    """`get(variant)`, refusing the unconditional variant: ValueError "`what` needs a conditional
    variant (colocated, natural or flash-no-flash)"."""
    variant = get(variant)
    if not variant.conditional:
        raise ValueError(f"{what} needs a conditional variant ({_alternatives(CONDITIONAL)})")
    return variant


# The release's own spelling of the backbone's file (`unconditonal_v1_jax.tar.lz4` in the authors' table).
_RELEASE_ALIASES = {"unconditonal": UNCONDITIONAL, "backbone": UNCONDITIONAL}


def from_release_name(name: str) -> Variant | None:
    """The variant a release file or folder name announces (`flash_v1_jax.tar.lz4` → colocated,
    `env_v1_diffusers` → natural, `fnf_…` → flash-no-flash, `unconditional_…` → unconditional),
    None when its first word is none of those."""
    word = name.strip().lower().replace("-", "_").split("_", 1)[0]
    for variant in VARIANTS.values():
        if word == variant.release_name:
            return variant
    return _RELEASE_ALIASES.get(word)


def from_reference_inputs(inputs: list[str] | tuple[str, ...]) -> Variant | None:
    """The variant whose condition is the reference mode's `inputs` list, None for a mode with
    no matview variant (e.g. a rendered image with a halfway map)."""
    wanted = tuple(inputs)
    for variant in VARIANTS.values():
        if variant.reference_inputs == wanted:
            return variant
    return None
