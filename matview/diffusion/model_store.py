"""Installed models by name: add (import a release), describe, remove (`matview models`).

The folder and the lookup by name are `matview.diffusion.models.installed`; this module does
what needs the rest of the package (the importer, the checkpoint reader).
"""

from __future__ import annotations

import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from matview.diffusion.models import available, read_config
from matview.diffusion.models.checkpoint_format import CheckpointError, recorded_resolution
from matview.diffusion.models.installed import NAME_PATTERN, installed, models_dir, path_of
from matview.diffusion.network import UNet, count_parameters


def check_name(name: str) -> str:
    """`name` if it can name an installed model (letters, digits, `._+-`, not starting with a
    dot or dash, at most 64 characters, not an embedded model's name); ValueError otherwise."""
    if not isinstance(name, str) or not NAME_PATTERN.fullmatch(name):
        raise ValueError(f"model name {name!r}: use letters, digits and . _ + - (starting with a letter or digit, "
                         "at most 64 characters)")
    if name in available():
        raise ValueError(f"model name {name!r} is an embedded model's; choose another (--name)")
    return name


@dataclass(frozen=True)
class ModelInfo:
    """What `matview models list` shows of a model."""

    name: str
    where: str  # "installed" or "embedded"
    path: Path
    variant: str
    parameters: int
    resolution: int | None
    format: str | None
    archive: str | None
    sha256: str | None

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "where": self.where, "path": str(self.path), "variant": self.variant,
                "parameters": self.parameters, "resolution": self.resolution, "format": self.format,
                "archive": self.archive, "sha256": self.sha256}


def describe(name: str, *, folder: Path | None = None, where: str = "installed") -> ModelInfo:
    """The facts of a checkpoint (by installed name, or `folder`) from its config.json; the
    parameter count from the network it describes (no weights are read)."""
    folder = folder or path_of(name)
    if folder is None:
        raise FileNotFoundError(f"no installed model {name!r} in {models_dir()}")
    config = read_config(folder)
    with torch.device("meta"):
        parameters = count_parameters(UNet(config.unet))
    provenance = config.provenance
    return ModelInfo(name=name, where=where, path=folder, variant=config.variant.name, parameters=parameters,
                     resolution=recorded_resolution(provenance), format=provenance.get("format"),
                     archive=provenance.get("archive") or provenance.get("source_path"),
                     sha256=provenance.get("archive_sha256") or provenance.get("weights_sha256"))


def add(src: str | os.PathLike, name: str | None = None, *, variant: Any = None, compat: bool | None = None,
        replace: bool = False) -> Path:
    """Install the release `src` (an archive as downloaded, its unpacked folder, or a matview
    checkpoint folder) as `name` (default: the release's name, `flash_v1_jax.tar.lz4` →
    `flash_v1`); its folder. An installed model of that name is refused unless `replace`."""
    from matview.diffusion.release import release_model_name
    from matview.diffusion.weights_import import import_weights

    name = check_name(name or release_model_name(src))
    root = models_dir()
    dest = root / name
    if dest.exists() or dest.is_symlink():
        if not (replace and path_of(name) is not None):
            why = "an installed model" if path_of(name) is not None else "something that is not a matview checkpoint"
            raise CheckpointError(f"{dest}: {why} is already there; "
                                  + ("pass --replace to overwrite it or --name to install beside it"
                                     if path_of(name) is not None else "remove it or choose another --name"))
    root.mkdir(parents=True, exist_ok=True)
    return import_weights(src, dest, variant=variant, compat=compat, staging=root)


def remove(name: str) -> Path:
    """Delete the installed model `name`; its former folder. Embedded models and folders that
    are not matview checkpoints are refused."""
    if name in available():
        raise ValueError(f"{name!r} is an embedded model (part of the package); only installed models can be removed")
    folder = path_of(name)
    if folder is None:
        names = ", ".join(installed()) or "none"
        raise FileNotFoundError(f"no installed model {name!r} in {models_dir()} (installed: {names})")
    shutil.rmtree(folder)
    return folder
