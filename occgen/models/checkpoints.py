"""Checkpoints: what ``train`` writes and every later user (render's frozen APDC, eval) reads.

A checkpoint is a ``torch.save`` of plain data: the kind of model, the checkpoint format version,
the config, the class names (the move set's labels, :mod:`occgen.sim.moves`), the recognizer id and
feature map (APDC), the weights and the validation metrics.  :func:`load_checkpoint` says why
when one does not fit.  It is read with ``weights_only``: loading one runs no code from it.
"""

from __future__ import annotations

import io
import json
import math
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from .. import storage
from ..core import userfiles
from ..core.config import SEED_MAX, check_field, setting
from ..core.errors import ConfigError, InputError, OccgenError, first_line
from ..formats import folder_fingerprint
from ..formats import schema as schemas
from ..sim import moves, scene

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
    return checked(ck, path, kind, recognizer_id=recognizer_id)


def checked(ck, path: str, kind: str, *, recognizer_id: str | None = None) -> dict:
    """Checkpoint ``ck`` as read from ``path``, once it is a ``kind`` checkpoint this occgen reads
    and every field a later user reads has its type and range (:func:`check_fields`)."""
    if not isinstance(ck, dict) or "kind" not in ck:
        raise CheckpointError(f"{path}: not an occgen checkpoint")
    if ck["kind"] != kind:
        raise CheckpointError(f"{path} is a {_word(ck['kind'])} checkpoint, not {kind}")
    if ck.get("checkpoint_version") != CHECKPOINT_VERSION:
        raise CheckpointError(f"{path} has checkpoint format {_shown(ck.get('checkpoint_version'))}, "
                              f"this occgen reads {CHECKPOINT_VERSION}")
    if ck.get("schema_version") not in PAIRS_VERSIONS:
        raise CheckpointError(f"{path} was trained on pairs of schema version {_shown(ck.get('schema_version'))}, "
                              f"this occgen reads models of versions {', '.join(map(str, PAIRS_VERSIONS))}")
    try:
        moves.of_names(ck.get("class_names", []))
    except (TypeError, ValueError):
        raise CheckpointError(f"{path} has classes {_shown(ck.get('class_names'))}, which no move set of this "
                              f"occgen has ({'; '.join(', '.join(s.names) for s in moves.MOVE_SETS.values())})") from None
    check_fields(ck, path)
    if recognizer_id is not None:
        check_recognizer(ck, path, recognizer_id)
    return ck


# ------------------------------------------------------------------------------ the fields checked
# A checkpoint passed between people is as untrusted as a photo: every field a later user reads is
# checked here against its type and range, and the weights against the network the config describes
# (their shapes, and that they are finite), before anything the config sizes is allocated.

#: the most inputs an APDC reads (the flattened map) and the most weights of its first layer
APDC_MAX_INPUTS = 2 ** 20
APDC_MAX_WEIGHTS = 2 ** 28
_ANY = dict(kind="record")
_RATE = dict(kind="float", min=0, max=1)
#: every field read from a checkpoint, by kind of checkpoint: (where, name) -> what it admits
#: (``required``: it must be there; the rest may be absent or None)
FIELDS = {
    "common": {("", "config"): dict(kind="dict", required=True), ("", "metrics"): dict(kind="dict"),
               ("", "state_dict"): dict(kind="dict", required=True), ("", "inputs"): dict(kind="names"),
               ("config", "seed"): dict(kind="int", min=0, max=SEED_MAX)},
    "apdc": {("", "input_shape"): dict(kind="counts_list", required=True),
             ("", "feature_map"): dict(kind="str", nonempty=True, required=True),
             ("", "recognizer"): dict(kind="str", nonempty=True, required=True),
             ("", "recognizer_id"): dict(kind="str", nonempty=True, required=True),
             ("", "recognizer_precision"): dict(kind="str", choices=("fp32", "bf16", "model")),
             ("", "recognizer_options"): dict(kind="options"),
             ("", "scene_distribution"): dict(kind="dict"), ("", "loop_rule"): dict(kind="dict"),
             ("", "verification_threshold"): dict(kind="dict"),
             ("config", "hidden"): dict(kind="int", min=1, max=65536, required=True),
             ("loop_rule", "log_threshold"): dict(kind="float", max=0, required=True),
             ("loop_rule", "keep_rate"): _RATE, ("loop_rule", "false_move_rate"): _RATE,
             ("loop_rule", "miss_rate"): _RATE, ("loop_rule", "accept_only_if_none_rises"): dict(kind="bool"),
             ("verification_threshold", "value"): dict(kind="float", min=0, max=4),
             **{("scene_distribution", name): bounds for name, bounds in scene.BOUNDS.items()}},
    "mr": {("config", "size"): dict(kind="int", min=16, max=512, required=True),
           ("config", "width"): dict(kind="int", min=4, max=1024, required=True),
           ("config", "backbone"): dict(kind="str", nonempty=True), ("config", "signed"): dict(kind="bool"),
           ("", "trial_rule"): dict(kind="dict"),
           ("trial_rule", "back_below"): dict(kind="float", min=-1, max=0, required=True),
           ("trial_rule", "off_axis_above"): dict(kind="float", min=0, max=1, required=True)},
}


def _word(value) -> str:
    """A short plain name as it is (``apdc``), anything else as :func:`_shown` shows it."""
    if isinstance(value, str) and value.isidentifier() and len(value) <= 40:
        return value
    return _shown(value)


def _shown(value, limit: int = 60) -> str:
    text = " ".join(repr(value).split())  # one line, whatever the value (a tensor's repr has several)
    return text if len(text) <= limit else text[:limit] + "..."


def _check_value(path: str, name: str, value, admits: dict):
    kind = admits["kind"]
    if kind == "counts_list":  # a shape: a list of 1 to 4 whole numbers, each at least 1
        if not isinstance(value, (list, tuple)) or not 1 <= len(value) <= 4 or not all(
                isinstance(v, int) and not isinstance(v, bool) and 1 <= v <= APDC_MAX_INPUTS for v in value):
            raise CheckpointError(f"{path}: field {name} must be a list of 1 to 4 whole numbers, each at least 1 "
                                  f"(got {_shown(value)})")
        if math.prod(value) > APDC_MAX_INPUTS:
            raise CheckpointError(f"{path}: field {name} {list(value)} has {math.prod(value):,} values, more than "
                                  f"the {APDC_MAX_INPUTS:,} an APDC reads")
        return list(value)
    if kind == "options":  # how to feed a recognizer: names to plain values
        if not isinstance(value, dict) or not all(isinstance(k, str) for k in value) or not all(
                v is None or isinstance(v, (bool, str)) or (isinstance(v, (int, float)) and math.isfinite(v))
                for v in value.values()):
            raise CheckpointError(f"{path}: field {name} must map names to plain values (got {_shown(value)})")
        return value
    meta = setting(kind=kind, **{k: v for k, v in admits.items() if k not in ("kind", "required")}).metadata
    try:
        return check_field(name, value, meta, None)
    except ConfigError as e:
        raise CheckpointError(f"{path}: field {name} {e.reason} (got {_shown(value)})") from None


def check_fields(ck: dict, path: str) -> None:
    """Refuse checkpoint ``ck`` (read from ``path``) in one line naming the field, unless every field
    of :data:`FIELDS` that a later user reads has its type and range."""
    for (where, name), admits in {**FIELDS["common"], **FIELDS.get(ck["kind"], {})}.items():
        holder = ck if not where else ck.get(where)
        if holder is None:  # an optional block that is not there
            continue
        shown = f"{where}.{name}" if where else name
        value = holder.get(name)
        if value is None:
            if admits.get("required"):
                raise CheckpointError(f"{path}: field {shown} is missing")
            continue
        _check_value(path, shown, value, admits)  # checked, never rewritten: the checkpoint stays as it was saved


def check_weights(model, ck: dict, path: str):
    """``model`` (built on the meta device, so that nothing is allocated) with ``ck``'s weights, once
    they are the tensors it has, of its shapes, and finite: the network, in eval mode."""
    torch = _torch()
    state = ck["state_dict"]
    expected = model.state_dict()
    if not all(isinstance(k, str) for k in state) or set(state) != set(expected):
        missing, extra = sorted(set(expected) - set(state)), sorted(map(str, set(state) - set(expected)))
        raise CheckpointError(f"{path}: its weights are not the network its config describes (missing "
                              f"{_shown(missing)}, unexpected {_shown(extra)})")
    for name, want in expected.items():
        got = state[name]
        if not isinstance(got, torch.Tensor) or tuple(got.shape) != tuple(want.shape):
            shape = tuple(got.shape) if isinstance(got, torch.Tensor) else type(got).__name__
            raise CheckpointError(f"{path}: weight {name} is {shape}, the network its config describes has "
                                  f"{tuple(want.shape)}")
        if got.dtype != want.dtype:
            raise CheckpointError(f"{path}: weight {name} is {got.dtype}, the network has {want.dtype}")
        if got.is_floating_point() and not bool(torch.isfinite(got).all()):
            raise CheckpointError(f"{path}: weight {name} holds NaN or inf: not a trained model")
    model.load_state_dict(state, assign=True)
    return model.eval()


def check_recognizer(ck: dict, path: str, recognizer_id: str) -> None:
    """Refuse checkpoint ``ck`` (read from ``path``) unless it was trained on ``recognizer_id``'s features."""
    if ck.get("recognizer_id") != recognizer_id:
        raise CheckpointError(f"{path} was trained on features of {ck.get('recognizer_id')}, "
                              f"not {recognizer_id}")


def load_apdc(path: str, recognizer_id: str | None = None) -> tuple[APDC, dict]:
    ck = load_checkpoint(path, "apdc", recognizer_id=recognizer_id)
    return apdc_model(ck, path), ck


def apdc_model(ck: dict, path: str = "the APDC checkpoint") -> APDC:
    """The APDC of a checkpoint read with :func:`load_checkpoint`, in eval mode."""
    from .networks import APDC

    inputs, hidden = int(np.prod(ck["input_shape"])), ck["config"]["hidden"]
    if inputs * hidden > APDC_MAX_WEIGHTS:
        raise CheckpointError(f"{path}: config.hidden {hidden} over {inputs:,} inputs makes {inputs * hidden:,} "
                              f"weights, more than the {APDC_MAX_WEIGHTS:,} an APDC has")
    with _torch().device("meta"):
        model = APDC(inputs, hidden, classes=len(ck["class_names"]))
    return check_weights(model, ck, path)


def load_mr(path: str) -> tuple[MovementRegressor, dict]:
    ck = load_checkpoint(path, "mr")
    return mr_model(ck, path), ck


def mr_model(ck: dict, path: str = "the MR checkpoint") -> MovementRegressor:
    """The MR of a checkpoint read with :func:`load_checkpoint`, in eval mode."""
    c = ck["config"]
    from .networks import MovementRegressor

    name = c.get("backbone") or "small_cnn"  # checkpoints from before backbones had names
    try:
        with _torch().device("meta"):
            model = MovementRegressor(size=c["size"], width=c["width"], backbone=name, signed=bool(c.get("signed")))
    except InputError as e:
        raise CheckpointError(f"{path} was trained with backbone {name!r}, which is not available here: "
                              f"{e}; install or register it") from None
    model = check_weights(model, ck, path)
    model.trial_rule = ck.get("trial_rule")  # a signed MR's fitted rule (occgen.models.policy.fit_trial_rule)
    return model


def move_set_of(ck: dict) -> moves.MoveSet:
    """The move set a checkpoint's classes are (axis for one written before sets existed)."""
    return moves.of_names(ck.get("class_names", moves.AXIS.names))
