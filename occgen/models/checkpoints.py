"""Checkpoints: what ``train`` writes and every later user (render's frozen APDC, eval) reads.

A checkpoint is a ``torch.save`` of plain data: the kind of model, the checkpoint format version,
the config, the class names (the move set's labels, :mod:`occgen.sim.moves`), the recognizer id and
feature map (APDC), the weights and the validation metrics.  :func:`load_checkpoint` says why
when one does not fit.  It is read with ``weights_only``: loading one runs no code from it.
"""

from __future__ import annotations

import io
import json
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from .. import storage
from ..core import userfiles
from ..core.errors import InputError, OccgenError, first_line
from ..formats import folder_fingerprint
from ..formats import schema as schemas
from ..sim import moves

if TYPE_CHECKING:
    from .networks import APDC, MovementRegressor

CHECKPOINT_VERSION = 1
#: pairs schema versions whose models this occgen loads: versions 3 and 4 only slimmed the rows and
#: added columns, so what a model reads (x_t, x_t+1, the ratio, the labels) means what it meant in
#: version 2
PAIRS_VERSIONS = (2, 3, 4)


class CheckpointError(OccgenError, ValueError):
    """A checkpoint is missing, of the wrong kind, or does not fit what it is used with."""


def _torch():
    try:
        import torch
    except ImportError:
        raise ImportError("training needs PyTorch: pip install 'occgen[train]'") from None
    return torch


def data_fingerprint(*folders: str) -> list[str]:
    """The fingerprint of each of ``folders`` (:func:`occgen.formats.folder_fingerprint`): what a
    checkpoint was trained from."""
    return [folder_fingerprint(f) for f in folders]


def is_current(path: str, kind: str, config: dict, *folders: str) -> bool:
    """Whether ``path`` is a ``kind`` checkpoint trained with ``config`` on the data now in ``folders``."""
    try:
        ck = load_checkpoint(path, kind)
    except CheckpointError:
        return False
    return ck["config"] == json.loads(json.dumps(config)) and ck.get("inputs") == data_fingerprint(*folders)


def save_checkpoint(path: str, kind: str, model, config: dict, metrics: dict,
                    class_names: tuple[str, ...] = moves.AXIS.names, **extra) -> None:
    """Write a checkpoint of ``kind``: ``model``'s weights and plain data (``class_names``: the
    move set's label names, the APDC's classes), whole or not at all."""
    torch = _torch()
    plain = json.loads(json.dumps({"config": config, "metrics": metrics, **extra}))  # loadable with weights_only
    payload = {"kind": kind, "checkpoint_version": CHECKPOINT_VERSION, "class_names": list(class_names),
               "schema_version": schemas.load("pairs").version, "state_dict": model.state_dict(), **plain}
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    buffer = io.BytesIO()
    torch.save(payload, buffer)
    storage.write_whole(path, buffer.getvalue())  # whole or not at all, never through a symlink


def checkpoint_file(location: str | None, kind: str) -> str | None:
    """A checkpoint given as the file, or as the folder (or prefix) that ``occgen train`` wrote it
    into (``DIR`` is ``DIR/apdc.pt`` or ``DIR/mr.pt``): the same in every option that takes one."""
    if not location:
        return location
    location = str(location)
    if location.endswith(".pt") or not storage.folder(location).exists():
        return location
    return str(storage.join(location, f"{kind}.pt"))


def load_checkpoint(path: str, kind: str, *, recognizer_id: str | None = None) -> dict:
    """Read a checkpoint of ``kind`` (``apdc`` or ``mr``) and check that it fits."""
    torch = _torch()
    try:
        data = storage.read_member(path, "checkpoint")
    except (FileNotFoundError, storage.NotFound):
        raise CheckpointError(f"{path}: no such checkpoint") from None
    except userfiles.UnsafeFile as e:
        raise CheckpointError(str(e)) from None
    try:
        ck = torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - recorded, not fatal
        raise CheckpointError(f"{path}: not an occgen checkpoint ({type(e).__name__}: {first_line(e)})") from None
    if not isinstance(ck, dict) or "kind" not in ck:
        raise CheckpointError(f"{path}: not an occgen checkpoint")
    if ck["kind"] != kind:
        raise CheckpointError(f"{path} is a {ck['kind']} checkpoint, not {kind}")
    if ck.get("checkpoint_version") != CHECKPOINT_VERSION:
        raise CheckpointError(f"{path} has checkpoint format {ck.get('checkpoint_version')}, "
                              f"this occgen reads {CHECKPOINT_VERSION}")
    if ck.get("schema_version") not in PAIRS_VERSIONS:
        raise CheckpointError(f"{path} was trained on pairs of schema version {ck.get('schema_version')}, "
                              f"this occgen reads models of versions {', '.join(map(str, PAIRS_VERSIONS))}")
    try:
        moves.of_names(ck.get("class_names", []))
    except ValueError:
        raise CheckpointError(f"{path} has classes {ck.get('class_names')}, which no move set of this occgen has "
                              f"({'; '.join(', '.join(s.names) for s in moves.MOVE_SETS.values())})") from None
    if recognizer_id is not None:
        check_recognizer(ck, path, recognizer_id)
    return ck


def check_recognizer(ck: dict, path: str, recognizer_id: str) -> None:
    """Refuse checkpoint ``ck`` (read from ``path``) unless it was trained on ``recognizer_id``'s features."""
    if ck.get("recognizer_id") != recognizer_id:
        raise CheckpointError(f"{path} was trained on features of {ck.get('recognizer_id')}, "
                              f"not {recognizer_id}")


def load_apdc(path: str, recognizer_id: str | None = None) -> tuple[APDC, dict]:
    ck = load_checkpoint(path, "apdc", recognizer_id=recognizer_id)
    return apdc_model(ck), ck


def apdc_model(ck: dict) -> APDC:
    """The APDC of a checkpoint read with :func:`load_checkpoint`, in eval mode."""
    from .networks import APDC

    model = APDC(int(np.prod(ck["input_shape"])), ck["config"]["hidden"], classes=len(ck["class_names"]))
    model.load_state_dict(ck["state_dict"])
    return model.eval()


def load_mr(path: str) -> tuple[MovementRegressor, dict]:
    ck = load_checkpoint(path, "mr")
    c = ck["config"]
    from .networks import MovementRegressor

    name = c.get("backbone", "small_cnn")  # checkpoints from before backbones had names
    try:
        model = MovementRegressor(size=c["size"], width=c["width"], backbone=name)
    except InputError as e:
        raise CheckpointError(f"{path} was trained with backbone {name!r}, which is not available here: "
                              f"{e}; install or register it") from None
    model.load_state_dict(ck["state_dict"])
    return model.eval(), ck


def move_set_of(ck: dict) -> moves.MoveSet:
    """The move set a checkpoint's classes are (axis for one written before sets existed)."""
    return moves.of_names(ck.get("class_names", moves.AXIS.names))
