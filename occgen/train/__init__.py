"""``train apdc`` and ``train mr``: fit the direction classifier and the movement regressor.

Both hold people out: the validation identities are drawn from the sorted identities with the
run's seed, and no person is on both sides.  Every random choice (the split, initial weights,
batch order, dropout) comes from the seed, so a run reproduces on the same kind of machine.  Both
run where ``--device`` says, in ``--precision`` (bf16 mixed precision by default where the device
computes it natively, else float32).

A checkpoint (:mod:`occgen.models.checkpoints`) records the config, the class names (the move set of the
training data, :mod:`occgen.sim.moves`), the weights and the validation metrics.
"""

from ..models.checkpoints import (
    CheckpointError,
    apdc_model,
    data_fingerprint,
    is_current,
    load_apdc,
    load_checkpoint,
    load_mr,
    save_checkpoint,
)
from .apdc import OCCLUDER_SETTINGS, ApdcConfig, load_features, scene_distribution, train_apdc
from .loop import TrainError, split_identities
from .mr import MrConfig, load_pairs, mr_figures, train_mr

__all__ = ["ApdcConfig", "CheckpointError", "MrConfig", "OCCLUDER_SETTINGS", "TrainError", "apdc_model",
           "data_fingerprint", "is_current", "load_apdc", "load_checkpoint", "load_features", "load_mr", "load_pairs",
           "mr_figures", "save_checkpoint", "scene_distribution", "split_identities", "train_apdc", "train_mr"]
