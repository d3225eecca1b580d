"""matview: photo of a flat material in, relightable SVBRDF out.

The packages follow the data flow, each importing only the ones before it:

    core/       variants, geometry, maps, io, materials, export, export_presets, demo (torch-light floor)
    render/     the torch GGX (`matview.render`), envlight, gl/ (moderngl)
    diffusion/  network, schedule, denoiser, samplers, tiled, models/ (checkpoints), weights_import
    capture/    conditions, lpips, ranking, photo_guidance, baselines, uncertainty, the
                pipeline itself (`matview.capture.capture`) and batch (many photos)
    sessions/   the session database of the explorer's picks (`SessionDB`)
    evaluation/ evaluate (the paper's metrics), figures
    app/        the explorer (state and its parts, view and its panels, ...), plots
    cli/        the `matview` command, one module per subcommand

`matview.capture(...)` is the main entry point; submodules are imported lazily so
`import matview` stays cheap. The flat module paths of earlier versions (`matview.maps`,
`matview.io`, `matview.models`, `matview.evaluate`, ...) still import, with a
DeprecationWarning naming the new home: they name the same module objects as their new homes
(`_MOVED`); they go in matview `MOVED_PATHS_REMOVED_IN`.
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.util
import sys
import warnings

from matview.core.version import __version__  # noqa: E402  (importlib.metadata)

#: the version whose release drops the earlier module paths below
MOVED_PATHS_REMOVED_IN = "0.3.0"
#: earlier module paths → their homes since the package was laid out as the data flow
_MOVED = {
    "matview.maps": "matview.core.maps",
    "matview.io": "matview.core.io",
    "matview.materials": "matview.core.materials",
    "matview.defaults": "matview.core.defaults",
    "matview.export": "matview.core.export",
    "matview.export_presets": "matview.core.export_presets",
    "matview.demo": "matview.core.demo",
    "matview.envlight": "matview.render.envlight",
    "matview.gl": "matview.render.gl",
    "matview.models": "matview.diffusion.models",
    "matview.weights_import": "matview.diffusion.weights_import",
    "matview.diffusion.conditions": "matview.capture.conditions",
    "matview.lpips": "matview.capture.lpips",
    "matview.ranking": "matview.capture.ranking",
    "matview.photo_guidance": "matview.capture.photo_guidance",
    "matview.baselines": "matview.capture.baselines",
    "matview.uncertainty": "matview.capture.uncertainty",
    "matview.tileable": "matview.capture.tileable",
    "matview.batch": "matview.capture.batch",
    "matview.selection": "matview.capture.selection",
    "matview.evaluate": "matview.evaluation.evaluate",
    "matview.figures": "matview.evaluation.figures",
    "matview.session": "matview.sessions.database",
    "matview.app.session": "matview.sessions.database",  # its own package since issue 28
    "matview.plots": "matview.app.plots",
    "matview.commands": "matview.cli",
}


class _MovedModules(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """Imports an earlier path (or a submodule of one) as the module at its new home: the same
    object, so attributes set on either are seen by both."""

    def find_spec(self, fullname, path=None, target=None):
        old = next((name for name in _MOVED if fullname == name or fullname.startswith(name + ".")), None)
        if old is None:
            return None
        return importlib.util.spec_from_loader(fullname, self)

    def create_module(self, spec):
        old = next(name for name in _MOVED if spec.name == name or spec.name.startswith(name + "."))
        home = _MOVED[old] + spec.name[len(old):]
        warnings.warn(f"{spec.name} is {home} since matview 0.1: import that; the old path goes in matview "
                      f"{MOVED_PATHS_REMOVED_IN}", DeprecationWarning, stacklevel=2)
        module = importlib.import_module(home)
        self._spec = module.__spec__  # the import system sets the alias's spec on it next
        return module

    def exec_module(self, module):
        module.__spec__ = self._spec  # already executed at its new home; keep that home's spec


if not any(isinstance(finder, _MovedModules) for finder in sys.meta_path):
    sys.meta_path.insert(0, _MovedModules())


def capture(*args, **kwargs):
    """Photo(s) in, ranked replicates out: see `matview.capture.capture`."""
    return importlib.import_module("matview.capture").capture(*args, **kwargs)


def __getattr__(name: str):
    if name in {"core", "render", "diffusion", "capture", "sessions", "evaluation", "app", "cli"} or f"matview.{name}" in _MOVED:
        return importlib.import_module(f"matview.{name}")
    raise AttributeError(f"module 'matview' has no attribute {name!r}")
