"""The models a capture samples with when none is named: each variant's embedded default
(`DEFAULT_MODELS`, in `embedded/`), how a given model, name or path becomes the network of a
variant (`resolve_model`; the unconditional backbone of guidance: `resolve_null_model`), and the
replicate size a model captures at by default (`default_resolution`)."""

from __future__ import annotations

import os
import warnings
from collections.abc import Callable
from typing import Any

import torch

from matview.core import variants
from matview.core.variants import Variant
from matview.diffusion import models
from matview.diffusion.models import recorded_resolution

DEFAULT_MODELS = {name: f"small-{name}" for name in variants.NAMES}
DEFAULT_RESOLUTION = 256


def resolve_model(model: Any, variant: Variant, warn: Callable[[str], None] | None = None) -> tuple[Any, str]:
    """(MatviewModel for `variant`, a label for it): the given one, one loaded by name/path,
    the embedded default, or (no embedded default yet) an untrained small preset with a warning
    (to `warn`, else `warnings.warn`)."""
    label = str(model) if isinstance(model, (str, os.PathLike)) else "given model"
    if model is None:
        label = DEFAULT_MODELS[variant.name]
        name = DEFAULT_MODELS[variant.name]
        if name in models.available():
            model = models.load(name)
        else:
            message = (f"no embedded {variant} model ({name!r}) is installed: using a freshly built, UNTRAINED "
                       "'small' network, whose replicates are noise-like; pass model=NAME|PATH (--model) for real results")
            if warn is not None:
                warn(message)
            else:
                warnings.warn(message, stacklevel=3)
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(0)
                model = models.build("small", variant)
            label = "untrained small preset"
    elif isinstance(model, (str, os.PathLike)):
        model = models.load(model)
    model_variant = getattr(model, "variant", None)
    if model_variant != variant:
        takes = ""
        if isinstance(model_variant, variants.Variant):
            wanted = " and ".join(variant.photo_roles) or "no photo"
            given = " and ".join(model_variant.photo_roles) or "no photo"
            takes = f" ({label} takes {given}; this capture gives {wanted})"
        model_variant = getattr(model_variant, "name", model_variant)
        raise ValueError(
            f"the model is a {model_variant!r} model but the capture asks for variant {variant.name!r}{takes}; "
            f"pass --variant {model_variant} or a {variant} model"
        )
    return model.eval(), label


def resolve_null_model(model: Any):
    """The unconditional backbone for guidance: the given model, a name/path, or the embedded one."""
    if model is None:
        name = DEFAULT_MODELS[variants.UNCONDITIONAL.name]
        if name not in models.available():
            raise ValueError(f"guidance needs an unconditional backbone: no embedded {name!r}; pass null_model=NAME|PATH (--null-model)")
        model = name
    if isinstance(model, (str, os.PathLike)):
        model = models.load(model)
    if getattr(getattr(model, "variant", None), "conditional", True):
        found = getattr(model, "variant", None)
        raise ValueError(f"the guidance null model must be unconditional, got a {getattr(found, 'name', found)!r} model")
    return model.eval()


def default_resolution(model: Any) -> int:
    """The replicate size captures with `model` default to: the resolution its provenance
    records (`models.recorded_resolution`: set at export, else the training resolution),
    else DEFAULT_RESOLUTION."""
    return recorded_resolution(getattr(model, "provenance", {}) or {}) or DEFAULT_RESOLUTION
