"""occgen: training and evaluation data for active perception in face recognition under occlusion."""

import os as _os

# The data path's matrix products are small (a 112-pixel face crop); OpenBLAS's threads only slow
# them down and fight with the worker processes.  Set before NumPy loads;
# an explicit setting in the environment wins.
_os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
# OpenCV refuses to decode any image above this many pixels, whatever its format (occgen reads
# JPEG, PNG, WebP, GIF and BMP sizes from the header first, with the same limit: imageio.MAX_PIXELS).
_os.environ.setdefault("OPENCV_IO_MAX_IMAGE_PIXELS", "100000000")

__version__ = "0.1.0"

from . import _moved

_moved.install()

#: the public surface: the stages' configs and :func:`run`, the readers, the errors.  Imported on
#: first use, so that ``import occgen`` stays light (PyTorch loads only with the names that need it).
_PUBLIC = {
    "ExtractConfig": "stages.extract", "ComposeConfig": "stages.compose", "RenderConfig": "stages.render",
    "Realism": "stages.render", "EmbedConfig": "stages.embed", "ApdcConfig": "train", "MrConfig": "train",
    "EvalConfig": "evaluation.evaluate", "run": "api", "run_demo": "demo", "load_apdc": "train", "load_mr": "train",
    "read_manifest": "formats", "read_table": "formats", "iter_rows": "formats", "verify": "formats",
    "describe": "formats.summary",
    "ShardDataset": "formats.dataset", "ShardIterableDataset": "formats.dataset",
    "RowGroupShuffleSampler": "formats.dataset", "collate": "formats.dataset",
    "LanceExportDataset": "formats.dataset", "ActivePolicy": "robot.policy", "OnnxPolicy": "robot.onnx",
    "OccgenError": "core.errors", "ConfigError": "core.errors", "InputError": "core.errors",
}
__all__ = sorted(_PUBLIC) + ["__version__"]


def __getattr__(name: str):
    if name in _PUBLIC:
        import importlib

        value = getattr(importlib.import_module(f".{_PUBLIC[name]}", __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'occgen' has no attribute {name!r}")
