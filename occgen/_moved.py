"""The import paths of the modules that moved into rooms (0.1: ``occgen.compose`` is now
``occgen.stages.compose``, and so on), kept for one release: importing an old path gives the
module at its new place, with a :class:`DeprecationWarning` naming it.  ``occgen`` installs the
finder on import."""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.util
import sys
import warnings

#: old module -> new module; a package's old name also covers its submodules
MOVED = {
    "occgen.config": "occgen.core.config", "occgen.errors": "occgen.core.errors",
    "occgen.registry": "occgen.core.registry", "occgen.progress": "occgen.core.progress",
    "occgen.stopping": "occgen.core.stopping", "occgen.faults": "occgen.core.faults",
    "occgen.schema": "occgen.formats.schema", "occgen.card": "occgen.formats.card",
    "occgen.summary": "occgen.formats.summary", "occgen.dataset": "occgen.formats.dataset",
    "occgen.stage": "occgen.runtime.stage", "occgen.output": "occgen.runtime.output",
    "occgen.engine": "occgen.runtime.engine", "occgen.worker_signals": "occgen.runtime.worker_preload",
    "occgen.moves": "occgen.sim.moves", "occgen.scene": "occgen.sim.scene", "occgen.camera": "occgen.sim.camera",
    "occgen.placement": "occgen.sim.placement", "occgen.template": "occgen.sim.template",
    "occgen.coco": "occgen.inputs.coco", "occgen.objects": "occgen.inputs.objects",
    "occgen.objectpack": "occgen.inputs.objectpack", "occgen.imageio": "occgen.core.imageio",
    "occgen.userfiles": "occgen.core.userfiles", "occgen.rle": "occgen.inputs.rle",
    "occgen.faces": "occgen.inputs.faces", "occgen.recognizers": "occgen.models.recognizers",
    "occgen.extract": "occgen.stages.extract", "occgen.compose": "occgen.stages.compose",
    "occgen.render": "occgen.stages.render", "occgen.embed": "occgen.stages.embed",
    "occgen.export": "occgen.stages.export", "occgen.preview": "occgen.stages.preview",
    "occgen.checkpoints": "occgen.models.checkpoints", "occgen.inference": "occgen.models.inference",
    "occgen.device": "occgen.models.device", "occgen.evaluation.policy": "occgen.models.policy",
}
# ``occgen.models`` was the networks' module and is now their room: it gives their names itself.


def new_name(name: str) -> str | None:
    """Where the module once imported as ``name`` lives now, or None when it did not move."""
    if not name.startswith("occgen."):
        return None
    parts = name.split(".")
    for k in range(len(parts), 1, -1):
        head = ".".join(parts[:k])
        if head in MOVED:
            return MOVED[head] + name[len(head):]
    return None


class _Finder(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    def find_spec(self, name, path=None, target=None):
        if new_name(name) is None:
            return None
        return importlib.util.spec_from_loader(name, self)

    def create_module(self, spec):
        new = new_name(spec.name)
        warnings.warn(f"{spec.name} has moved to {new}; the old name goes in the next release",
                      DeprecationWarning, stacklevel=2)
        module = importlib.import_module(new)
        spec.loader_state = module.__spec__  # the module's own, which the import system replaces next
        return module

    def exec_module(self, module):
        # the import system set the old name's spec on the module: give it its own back
        module.__spec__ = module.__spec__.loader_state


def install() -> None:
    """First among the finders: a submodule of a moved package (``occgen.faces.folder``) would
    otherwise be found by the path finder in the package's new folder and loaded a second time,
    under its old name."""
    if not any(isinstance(f, _Finder) for f in sys.meta_path):
        sys.meta_path.insert(0, _Finder())
