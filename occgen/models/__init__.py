"""The networks and what runs them: the frozen recognizers (:mod:`.recognizers`), the APDC and the
MR (:mod:`.networks`), checkpoints (:mod:`.checkpoints`), the APDC inside render
(:mod:`.inference`), devices and precision (:mod:`.device`).

The names of :mod:`.networks` are reached here too (``occgen.models.register_backbone``), imported
on first use: :mod:`.networks` loads PyTorch."""

_NETWORKS = {"APDC", "SmallCNN", "LeanCNN", "PatchCNN", "MovementRegressor", "BACKBONES", "register_backbone",
             "backbone_names", "make_backbone"}


def __getattr__(name: str):
    if name in _NETWORKS:
        from . import networks

        return getattr(networks, name)
    raise AttributeError(f"module 'occgen.models' has no attribute {name!r}")
