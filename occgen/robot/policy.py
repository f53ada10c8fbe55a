"""The trained policy on a robot: from a camera frame to a move (``occgen act``, the library's
:class:`ActivePolicy`).

A robot that sees a face asks :meth:`ActivePolicy.decide` with the camera's frame. The policy
finds the face and aligns it as the pipeline aligns photos (dlib's detector, its five landmarks, the
112x112 template), embeds it with the recognizer the APDC was trained on, and reads the APDC: the
move (none, or one of the checkpoint's moves, in the image's terms: ``left`` is the camera moving
left), its probability, and whether the closed loop's fitted rule would stop here. After the
trial move, :meth:`ActivePolicy.after_trial` reads the frame before and the frame after it with
the MR: how far to go in all, in units of the trial move.  A signed MR (``train mr --signed``) may
say to go back past the start (a negative move), or that the trial's axis does not clear the face
(``ask_again``): the robot then asks :meth:`Policy.decide` again from where the trial left it,
with ``off_axis_of`` the trial's move, and makes a second trial. It is eval's computation, not a
second implementation: the same embedding and networks (:class:`occgen.evaluation.active.Session`) and the
same decision (:func:`occgen.models.policy.loop_direction`, :func:`~occgen.models.policy.move_after_trial`),
so what Table II measures is what the robot runs.

A frame without a face gets an answer that says so (``face: false`` and why), not an exception.
The face's box, how it was found and the checkpoint's verification threshold are in every answer,
for the robot's log.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from .. import storage
from ..core import imageio
from ..core.errors import InputError
from ..evaluation.active import Session
from ..inputs.faces import align
from ..models import policy, recognizers
from ..models.checkpoints import (
    CheckpointError,
    apdc_model,
    check_recognizer,
    checkpoint_file,
    load_checkpoint,
    load_mr,
    move_set_of,
)
from ..models.device import resolve
from ..sim import template


@dataclass
class Decision:
    """What the APDC makes of one frame."""

    face: bool
    why: str | None = None  # when no face was found
    box: list[int] | None = None  # the face's (left, top, right, bottom) in the frame
    found_by: str | None = None  # aligned (the frame was the crop), hog, cnn or centre
    move: str | None = None  # none, or one of the checkpoint's moves
    probability: float | None = None  # of that move
    probabilities: dict[str, float] = field(default_factory=dict)
    stop: bool = True  # the closed loop's rule would stop here (the move is none)
    first_round: bool = True
    log_threshold: float | None = None  # the rule's, used after the first round
    verification_threshold: float | None = None  # the squared distance a robot verifies by

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class Distance:
    """What the MR makes of a trial move."""

    face: bool
    why: str | None = None
    # the trial move over the move that clears the face, as the MR reads it (a signed MR's: negative
    # where its fitted rule trusts that the way is back)
    ratio: float | None = None
    # the whole move along the trial's direction, in trial moves from where the camera started (at
    # least 1: the trial is made; a signed MR's negative ratio makes it negative: back past the start)
    move: float | None = None
    remaining: float | None = None  # what is left to move, in trial moves (negative: back)
    off_axis: float | None = None  # a signed MR's probability that the trial's axis does not clear the face
    ask_again: bool = False  # the trial's axis does not clear: stay, and decide again off that axis
    boxes: list | None = None

    def to_dict(self) -> dict:
        return asdict(self)


class Policy:
    """What every runtime of the policy shares: the face found and aligned, the decision and the
    distance made from the networks' answers.  A runtime gives :meth:`log_probabilities` (the
    APDC's log-softmax for aligned crops) and :meth:`ratios` (the MR's for two batches of them),
    and sets ``move_set``, ``loop_rule``, ``trial_rule``, ``verification_threshold`` and ``upsample``."""

    move_set = None
    loop_rule: dict | None = None
    trial_rule: dict | None = None  # a signed MR's (occgen.models.policy.fit_trial_rule)
    verification_threshold: float | None = None
    upsample = 1

    def log_probabilities(self, crops: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def ratios(self, before: np.ndarray, after: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    # ---------------------------------------------------------------------------------- the face

    def aligned(self, frame) -> tuple[np.ndarray | None, dict]:
        """The frame's face as the pipeline's 112x112 crop, and where it was (or None, and why not).
        ``frame`` is an RGB array (H, W, 3) or an image file's bytes."""
        rgb = _rgb(frame)
        w, h = template.size()
        if rgb.shape[:2] == (h, w):
            return rgb, {"box": [0, 0, w, h], "found_by": "aligned"}
        try:
            box, points, how = align.find_face(rgb, self.upsample)
        except align.NoFace as e:
            return None, {"why": str(e)}
        return align.warp_to_template(rgb, align.five_points(points)), {"box": list(box), "found_by": how}

    # ----------------------------------------------------------------------------------- deciding

    def decide(self, frame, first_round: bool = True, off_axis_of: str | None = None) -> Decision:
        """The move from ``frame``: the APDC's pick and its probability; ``stop`` when it is none
        (after the first round of a closed loop, also when the APDC's probability of none is not
        below the rule's threshold, as Table II's closed loop decides).  ``off_axis_of`` (a move,
        after a signed MR's ``ask_again``) limits the pick to the moves off that move's axis."""
        crop, where = self.aligned(frame)
        common = dict(first_round=first_round, verification_threshold=self.verification_threshold,
                      log_threshold=(self.loop_rule or {}).get("log_threshold"))
        if crop is None:
            return Decision(face=False, why=where["why"], **common)
        logp = self.log_probabilities(crop[None])
        names = self.move_set.names
        if off_axis_of is not None:
            if off_axis_of not in names[1:]:
                raise InputError(f"off_axis_of is one of the moves {', '.join(names[1:])}; not {off_axis_of!r}")
            k = int(policy.off_axis_direction(logp, [names.index(off_axis_of)], self.move_set.opposite_labels)[0])
        else:
            k = int(policy.loop_direction(logp, self.loop_rule, first_round)[0])
        probs = np.exp(logp[0].astype(np.float64))
        return Decision(face=True, box=where["box"], found_by=where["found_by"], move=names[k],
                        probability=float(probs[k]), probabilities={n: float(p) for n, p in zip(names, probs)},
                        stop=k == 0, **common)

    def after_trial(self, frame, frame_after, may_ask_again: bool = True) -> Distance:
        """How far to go in all, in units of the trial move just made, from the frame before it and
        the frame after (the full method's move: ``1 / ratio``, at least 1, at most
        :data:`~occgen.models.policy.MAX_MOVE_IN_TRIALS`; with a signed MR, negative to go back
        past the start, or ``ask_again`` where the trial's axis does not clear the face, unless
        ``may_ask_again`` is False: after a second trial, as eval's full method asks once)."""
        crops, boxes = [], []
        for f in (frame, frame_after):
            crop, where = self.aligned(f)
            if crop is None:
                return Distance(face=False, why=where["why"])
            crops.append(crop)
            boxes.append(where["box"])
        out = np.asarray(self.ratios(crops[0][None], crops[1][None]), np.float64)
        ratio, ask_again = policy.read_trial(out, self.trial_rule)
        ratio, off_axis = float(ratio[0]), float(out[0, 1]) if out.ndim == 2 else None
        if may_ask_again and ask_again is not None and bool(ask_again[0]):
            return Distance(face=True, ratio=ratio, move=1.0, remaining=0.0, off_axis=off_axis, ask_again=True,
                            boxes=boxes)
        move = float(policy.move_after_trial(1.0, ratio, float(policy.MAX_MOVE_IN_TRIALS)))
        return Distance(face=True, ratio=ratio, move=move, remaining=move - 1.0, off_axis=off_axis, boxes=boxes)


def check_upsample(upsample) -> int:
    if isinstance(upsample, bool) or not isinstance(upsample, int) or not 0 <= upsample <= 3:
        raise InputError(f"upsample is how many times the face detector doubles the frame, 0 to 3; not {upsample!r}")
    return upsample


class ActivePolicy(Policy):
    """The APDC and the MR that ``occgen train`` wrote, on their recognizer, as one policy, in
    PyTorch (:class:`occgen.robot.onnx.OnnxPolicy` runs the same exported to ONNX, without it).

    ``apdc`` and ``mr`` are the checkpoints, or the folder ``occgen train`` wrote them into (give
    the same folder as both); ``device`` and ``precision`` as everywhere (``auto``: a GPU when
    PyTorch sees one, bf16 where the hardware computes it).  ``upsample`` is how many times the face
    detector doubles the frame first: 1, as the pipeline aligns photos, finds faces from about 40
    pixels; 0 finds them from about 80 and is four times faster on a VGA frame."""

    def __init__(self, apdc: str, mr: str | None = None, *, device: str = "cpu", precision: str = "fp32",
                 upsample: int = 1):
        self.upsample = check_upsample(upsample)
        self.apdc_path = checkpoint_file(apdc, "apdc")
        self.mr_path = checkpoint_file(mr if mr is not None else apdc, "mr")
        ck = load_checkpoint(self.apdc_path, "apdc")
        self.checkpoint = ck
        placement = resolve(device, precision)
        self.recognizer = recognizers.load(ck.get("recognizer") or recognizers.DEFAULT, placement=placement,
                                           **dict(ck.get("recognizer_options") or {}))
        check_recognizer(ck, self.apdc_path, self.recognizer.id)
        self.feature_map = ck["feature_map"]
        if list(self.recognizer.map_shape(self.feature_map)) != list(ck["input_shape"]):
            raise CheckpointError(f"{self.apdc_path} reads map {self.feature_map} {ck['input_shape']}, which "
                                  f"{self.recognizer.id} does not give")
        self.move_set = move_set_of(ck)
        self.loop_rule = ck.get("loop_rule")
        self.verification_threshold = (ck.get("verification_threshold") or {}).get("value")
        mr_model = None
        if self.mr_path and _exists(self.mr_path):
            mr_model, self.mr_checkpoint = load_mr(self.mr_path)
            self.trial_rule = mr_model.trial_rule
        self.session = Session(self.recognizer, self.feature_map, apdc_model(ck, self.apdc_path), mr_model,
                               device=placement.device, move_set=self.move_set)

    def log_probabilities(self, crops: np.ndarray) -> np.ndarray:
        return self.session.read(crops)[1]

    def ratios(self, before: np.ndarray, after: np.ndarray) -> np.ndarray:
        if self.session.mr is None:
            raise InputError(f"no MR: {self.mr_path or 'no checkpoint'} was not found; give the MR checkpoint")
        return self.session.ratios(before, after)


def _rgb(frame) -> np.ndarray:
    if isinstance(frame, (bytes, bytearray, memoryview)):
        return imageio.decode_rgb(bytes(frame))
    rgb = np.asarray(frame)
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise InputError(f"a frame is an RGB image, uint8 (H, W, 3), or an image file's bytes; not {rgb.dtype} "
                         f"{rgb.shape}")
    return np.ascontiguousarray(rgb)


def _exists(path: str) -> bool:
    head, name = storage.split(path)
    return storage.folder(head).entry(name) is not None
