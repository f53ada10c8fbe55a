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
    for old, new in MOVED.items():
        if name == old or name.startswith(old + "."):
            return new + name[len(old):]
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
        return importlib.import_module(new)

    def exec_module(self, module):
        # the import system set the old name's spec on the module: give it its own back
        module.__spec__ = importlib.util.find_spec(module.__name__)


def install() -> None:
    if not any(isinstance(f, _Finder) for f in sys.meta_path):
        sys.meta_path.append(_Finder())
