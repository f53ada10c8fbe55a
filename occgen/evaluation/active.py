"""Probes occluded by the simulator, and the movement policies of the paper's Table II.

A probe is the second face of a verification pair with val-split objects slid over it, one from
each of one or more edges (:mod:`occgen.sim.scene`, as compose draws them), at a parallax gain drawn
like compose's.  Its way out is the shortest over the evaluation's move set (the APDC's); the
probes themselves do not depend on the move set, so two sets are compared on the same probes.  Every policy moves
the simulated camera and re-renders the probe from its scene with :func:`occgen.sim.camera.view`;
a view's embedding is computed once and reused by every policy that reaches the same offset.

Policies (camera units; ``step`` is the fixed move of the APDC-only policies and the trial move
of the full method):

``baseline``  no movement.
``apdc_k``    up to k fixed steps in the direction the APDC picks, stopping when it says none.
``apdc_mr``   the APDC picks a direction, the camera makes a trial move of ``step``, the MR gives
              the ratio from (x_t, x_t+1) and the camera moves the rest of ``step / ratio``:
              two moves in all (one when the APDC says none or the ratio is 1).  With a signed MR
              (``train mr --signed``, beyond the paper) a negative ratio sends the camera back
              past its start, and where the MR says the trial's axis does not clear, the APDC is
              asked again from the trial's view, off that axis, for a second trial and move
              (``axis_retry``).
``apdc_mr_k`` beyond the paper: the same, then the APDC is asked again from where the camera
              stands, up to k rounds in all (a closed loop).
``oracle``    the true direction and the exact needed distance: a ceiling for any policy.
``clean``     the face without occlusion.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

from ..models import policy
from ..models.recognizers import normalise, run_checked
from ..sim import camera, moves, template
from ..sim import scene as scenes
from ..sim.camera import Scene
from ..sim.moves import MoveSet
from ..sim.scene import SceneSettings


def _mirrored(images: np.ndarray) -> np.ndarray:
    """Crops (N, H, W, 3) mirrored left to right."""
    return np.ascontiguousarray(images[:, :, ::-1])


def _view_name(key) -> str:
    """A view's cache key as words, for an error that names it."""
    return "view " + "/".join(str(k) for k in key) if isinstance(key, tuple) else f"view {key}"

#: the sides a probe's occluders come from, whatever the move set: the paper's edges
PROBE_SIDES = moves.AXIS.sides


@dataclass(frozen=True)
class Probe:
    scene: Scene
    label: int  # the move that clears it (0 when the level is 0, or when it could not be placed)
    needed: float  # the exact needed distance along the label's direction
    occlusion: float  # occlusion (of the face region or of the crop, as the config says) at the starting pose
    placed: bool = True  # False: no object reached the level after every redraw (counted, reported)
    occluders: int = 0  # objects placed on it
    face: str | None = None  # the key of the face it occludes: its views without an occluder are that face's
    distances: tuple[float, ...] = ()  # the needed move along each occluding move, in label order


#: sides and objects drawn for a probe before it counts as not placed
PROBE_REDRAWS = 20


def make_probe(face: np.ndarray, level: float, rng: np.random.Generator, settings: SceneSettings,
               objects, move_set: MoveSet = moves.AXIS) -> Probe:
    """``face`` occluded to ``level`` by objects of ``objects`` (a list of RGBA arrays), drawn with
    ``settings`` (its ``occluders`` says how many); labelled with the shortest way out over
    ``move_set``.

    A probe no drawn object can bring to ``level`` is drawn again, sides and objects, from the same
    stream, as compose redraws its samples; one that still fails is returned with ``placed``
    False (and no occluder), for the report to count, never passed off as an occluded probe."""
    gain = float(rng.uniform(*settings.gain))
    if level <= 0:
        return Probe(Scene(face, None, 0.0, 0.0, gain), 0, 0.0, 0.0)
    drawn = scenes.draw_scene(rng, settings, face, gain, draw_target=lambda r: level,
                              draw_move=lambda r: r.integers(1, len(PROBE_SIDES) + 1), sides_of=moves.AXIS,
                              move_set=move_set, n_objects=len(objects), get_object=objects.__getitem__,
                              tries=PROBE_REDRAWS, as_stored=False)
    if drawn is None:
        return Probe(Scene(face, None, 0.0, 0.0, gain), 0, 0.0, 0.0, placed=False)
    _, mask = camera.view(drawn.view)
    drawn.view.release()  # thousands of probes wait for their views: each keeps its 8-bit occluder only
    return Probe(drawn.view, drawn.label, drawn.distances[drawn.label - 1],
                 template.occlusion(mask, settings.occlusion_of), occluders=len(drawn.placed),
                 distances=tuple(float(d) for d in drawn.distances))


#: scenes whose float layers a session keeps (a few hundred megabytes at most)
LAYERS_KEPT = 256

#: pairs of views the MR reads at once
MR_BATCH = 256


class Session:
    """The networks and the embedding cache of one evaluation."""

    def __init__(self, recognizer, feature_map: str | None, apdc=None, mr=None, flip: bool = False,
                 device: str = "cpu", move_set: MoveSet = moves.AXIS, apdc_mirror: bool = False,
                 axis_retry: bool = True):
        self.rec, self.feature_map, self.flip, self.device = recognizer, feature_map, flip, device
        self.axis_retry = axis_retry  # a signed MR's "this axis does not clear" asks the APDC again
        self.move_set = move_set  # the APDC's classes
        self.apdc = apdc.to(device) if apdc is not None else None
        self.mr = mr.to(device) if mr is not None else None
        self.apdc_mirror = apdc_mirror
        self._cache: dict = {}  # a view's key -> (unit embedding, the APDC's log-probabilities or None)
        self._layers: OrderedDict = OrderedDict()  # the scenes whose float layers are kept, the latest last
        self._mirror_read: set = set()  # the views whose cached read is the mirrored one (apdc_mirror)
        self.computed = 0  # views embedded (cache misses)
        self.reused = 0

    def read(self, images: np.ndarray, names=None, mirrored: bool | None = None
             ) -> tuple[np.ndarray, np.ndarray | None]:
        """The unit embeddings of aligned crops ``images`` and the APDC's log-probabilities over
        the moves for each (None without an APDC).  With ``apdc_mirror`` (or ``mirrored``) the
        APDC reads each crop and its mirror (left and right swapped back), and the two are averaged
        in probability: one more forward pass of the recognizer, no move."""
        maps = (self.feature_map,) if self.feature_map and self.apdc is not None else ()
        emb, m = run_checked(self.rec, images, maps, names)
        if self.flip:
            emb = normalise(emb) + normalise(run_checked(self.rec, _mirrored(images), (), names)[0])
        if not maps:
            return normalise(emb), None
        logp = self.log_probabilities(m[self.feature_map].reshape(len(images), -1))
        if self.apdc_mirror if mirrored is None else mirrored:
            logp = self._with_mirror(images, logp, names)
        return normalise(emb), logp

    def _with_mirror(self, images: np.ndarray, logp: np.ndarray, names=None) -> np.ndarray:
        """``logp`` (the APDC's read of ``images``) averaged in probability with its read of their
        mirrors, left and right swapped back."""
        _, fm = run_checked(self.rec, _mirrored(images), (self.feature_map,), names)
        seen = self.log_probabilities(fm[self.feature_map].reshape(len(images), -1))
        return np.logaddexp(logp, seen[:, self.move_set.mirror_labels]) - np.log(2.0)

    def features(self, keys: list, render, reads: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
        """Embeddings (and, with ``reads``, the APDC's log-probabilities, or None without one) of
        the views named by ``keys``; ``render(key)`` draws a view that is not cached yet.  A view
        is embedded once, whichever method asks for it first; the cache keeps its embedding and
        the APDC's read of it, not the recognizer's map (tens of kilobytes a view, gigabytes over
        thousands of pairs).  The APDC's read comes with the embedding's forward pass; with
        ``apdc_mirror``, the mirror's pass is made only for the views the APDC is asked about
        (``reads``), once each."""
        missing = [k for k in dict.fromkeys(keys) if k not in self._cache]
        self.reused += len(keys) - len(missing)
        for start in range(0, len(missing), 64):
            chunk = missing[start:start + 64]
            emb, logp = self.read(np.stack([render(k) for k in chunk]), [_view_name(k) for k in chunk],
                                  mirrored=reads and self.apdc_mirror)
            for i, k in enumerate(chunk):
                self._cache[k] = (emb[i], None if logp is None else logp[i])
                if reads and self.apdc_mirror:
                    self._mirror_read.add(k)
            self.computed += len(chunk)
        emb = np.stack([self._cache[k][0] for k in keys])
        if not reads or self.feature_map is None or self.apdc is None:
            return emb, None
        if self.apdc_mirror:
            late = [k for k in dict.fromkeys(keys) if k not in self._mirror_read]  # embedded before it was asked
            for start in range(0, len(late), 64):
                chunk = late[start:start + 64]
                plain = np.stack([self._cache[k][1] for k in chunk])
                both = self._with_mirror(np.stack([render(k) for k in chunk]), plain, [_view_name(k) for k in chunk])
                for i, k in enumerate(chunk):
                    self._cache[k] = (self._cache[k][0], both[i])
                    self._mirror_read.add(k)
        return emb, np.stack([self._cache[k][1] for k in keys])

    def keep_layers(self, scene: Scene) -> None:
        """Keep the float layers of the scene just rendered, and of the :data:`LAYERS_KEPT` scenes
        rendered before it: a method renders each probe a few times in a row, and thousands of
        probes' layers would take gigabytes (the oldest are let go, and computed again if needed)."""
        key = id(scene)
        if key in self._layers:
            self._layers.move_to_end(key)
            return
        self._layers[key] = scene
        if len(self._layers) > LAYERS_KEPT:
            self._layers.popitem(last=False)[1].release()

    def log_probabilities(self, flat: np.ndarray) -> np.ndarray:
        """The APDC's log-softmax over the moves, (N, moves) (in logs: a confident softmax saturates)."""
        import torch

        with torch.no_grad():
            return torch.log_softmax(self.apdc(torch.from_numpy(flat).to(self.device)).float(), 1).cpu().numpy()

    def ratios(self, x_t: np.ndarray, x_next: np.ndarray, mr=None) -> np.ndarray:
        """The MR's ratio for each pair of views, in batches of :data:`MR_BATCH` (the MR's
        activations for thousands of pairs at once would take gigabytes): (N,), or (N, 2) for a
        signed MR (:func:`occgen.models.policy.read_trial`)."""
        import torch

        mr = (mr or self.mr).to(self.device)
        out = []
        with torch.no_grad():
            for start in range(0, len(x_t), MR_BATCH):
                part = slice(start, start + MR_BATCH)
                out.append(mr.predict(torch.from_numpy(x_t[part]).to(self.device),
                                      torch.from_numpy(x_next[part]).to(self.device)).cpu().numpy())
        return np.concatenate(out).astype(np.float64) if out else np.zeros((0, 2) if mr.signed else 0)


def face_key(key: str) -> tuple:
    """The cache key of a face's own, unoccluded view: shared by the pair's first face, the clean
    probe, Table I's level 0 and every probe with no occluder, so that each is embedded once."""
    return ("face", key)


def _key(probes: list[Probe], tag, i: int, offset) -> tuple:
    """The cache key of probe ``i``'s view at camera ``offset``: its face's when it has no occluder."""
    if probes[i].scene.occluder is None and probes[i].face is not None:
        return face_key(probes[i].face)
    return (tag, i, round(float(offset[0]), 6), round(float(offset[1]), 6))


def _view(probes: list[Probe], session: Session):
    faces = {q.face: q.scene.face for q in probes if q.face is not None}

    def render(key):
        if key[0] == "face":
            return faces[key[1]]
        _, i, dx, dy = key
        view = camera.view(probes[i].scene, (dx, dy), with_mask=False)[0]
        session.keep_layers(probes[i].scene)
        return view
    return render


@dataclass
class Outcome:
    offsets: np.ndarray  # (n, 2) final camera offsets
    moves: np.ndarray
    travel: np.ndarray


def stay(n: int) -> Outcome:
    """No movement."""
    return Outcome(np.zeros((n, 2)), np.zeros(n), np.zeros(n))


def run_apdc(session: Session, probes: list[Probe], tag, steps: int, step: float) -> Outcome:
    n = len(probes)
    off, moves, travel = np.zeros((n, 2)), np.zeros(n), np.zeros(n)
    vectors = session.move_set.vectors
    active = np.ones(n, bool)
    render = _view(probes, session)
    for _ in range(steps):
        idx = np.flatnonzero(active)
        if not len(idx):
            break
        d = session.features([_key(probes, tag, i, off[i]) for i in idx], render)[1].argmax(1)
        active[idx[d == 0]] = False
        go, dirs = idx[d != 0], d[d != 0]
        off[go] += vectors[dirs] * step
        moves[go] += 1
        travel[go] += step
    return Outcome(off, moves, travel)


def run_apdc_mr(session: Session, probes: list[Probe], tag, step: float, max_travel: float,
                rounds: int = 1, mr=None, rule: dict | None = None) -> Outcome:
    """The full method: the APDC's direction, a trial move of ``step``, the MR's ratio, the rest of
    ``step / ratio``.  With ``rounds`` > 1 the loop closes: from where the camera ends up the APDC
    is asked again, and the method repeats until it says none or ``rounds`` are done
    (``max_travel`` bounds each round's move).  ``mr`` replaces the session's regressor.

    ``rule`` (the stopping rule of the APDC's checkpoint, :func:`occgen.models.policy.fit_loop_rule`)
    governs the rounds after the first: one moves only where the APDC's probability of none is
    below ``exp(rule["log_threshold"])``, and, with ``accept_only_if_none_rises``, a move after which that
    probability has not risen is undone (the camera goes back, which counts as a move and as
    travel) and the probe stops there."""
    n = len(probes)
    off, moves, travel = np.zeros((n, 2)), np.zeros(n), np.zeros(n)
    render = _view(probes, session)
    active = np.arange(n)
    for round_ in range(rounds):
        if not len(active):
            break
        _, logp = session.features([_key(probes, tag, i, off[i]) for i in active], render)
        d = policy.loop_direction(logp, rule, first_round=round_ == 0)
        ruled = round_ > 0 and rule is not None
        go, dirs = active[d != 0], d[d != 0]
        if not len(go):
            break
        before, none_before = off[go].copy(), logp[d != 0, 0]
        done_moves, done_travel = _trial_and_move(session, probes, tag, render, go, dirs, off, step, max_travel, mr)
        moves[go] += done_moves
        travel[go] += done_travel
        if ruled and rule.get("accept_only_if_none_rises"):
            _, after = session.features([_key(probes, tag, i, off[i]) for i in go], render)
            back = after[:, 0] <= none_before
            travel[go[back]] += np.linalg.norm(off[go[back]] - before[back], axis=1)
            off[go[back]] = before[back]
            moves[go[back]] += 1
            go = go[~back]
        active = go
    return Outcome(off, moves, travel)


def _trial_and_move(session: Session, probes: list[Probe], tag, render, go: np.ndarray, dirs: np.ndarray,
                    off: np.ndarray, step: float, max_travel: float, mr=None) -> tuple[np.ndarray, np.ndarray]:
    """From ``off[go]``, a trial of ``step`` along ``dirs``, the MR's read of it and the rest of the
    move; ``off`` is moved in place, and the moves and travel of each are returned.  Where a signed
    MR says the trial's axis does not clear (and the session's ``axis_retry``), the APDC is asked
    again from the trial's view, off that axis, and a second trial and move are made from there."""
    vectors = session.move_set.vectors
    rule = getattr(mr if mr is not None else getattr(session, "mr", None), "trial_rule", None)  # a signed MR's

    def trial(rows, ways):  # the whole move after a trial from off[rows] along ways, and whether to ask again
        x_t = np.stack([render(_key(probes, tag, i, off[i])) for i in rows])
        x_next = np.stack([render(_key(probes, tag, i, off[i] + vectors[k] * step)) for i, k in zip(rows, ways)])
        ratio, ask_again = policy.read_trial(session.ratios(x_t, x_next, mr), rule)
        return policy.move_after_trial(step, ratio, max_travel), ask_again

    total, ask_again = trial(go, dirs)
    made = 1 + (np.abs(total - step) > 1e-9)
    travel = policy.travel_after_trial(step, total)
    again = ask_again if ask_again is not None and session.axis_retry else np.zeros(len(go), bool)
    off[go[~again]] += vectors[dirs[~again]] * total[~again, None]
    if again.any():
        at, first = go[again], dirs[again]
        off[at] += vectors[first] * step  # the camera stays where the trial left it
        _, logp = session.features([_key(probes, tag, i, off[i]) for i in at], render)
        second = policy.off_axis_direction(logp, first, session.move_set.opposite_labels)
        total = trial(at, second)[0]
        off[at] += vectors[second] * total[:, None]
        made[again] = 2 + (np.abs(total - step) > 1e-9)
        travel[again] = step + policy.travel_after_trial(step, total)
    return made, travel


def run_oracle(probes: list[Probe], move_set: MoveSet = moves.AXIS) -> Outcome:
    """The true way out (over ``move_set``, the probes' labels) and the exact needed distance."""
    labels = np.array([p.label for p in probes], np.int64)
    needed = np.array([p.needed for p in probes])
    return Outcome(move_set.vectors[labels] * needed[:, None], (needed > 0).astype(float), needed)


def directions_at_start(session: Session, probes: list[Probe], tag) -> np.ndarray:
    """The APDC's pick for every probe from its own pose (offset 0), its views cached under ``tag``."""
    return session.features([_key(probes, tag, i, (0.0, 0.0)) for i in range(len(probes))], _view(probes, session))[1].argmax(1)


def final_embeddings(session: Session, probes: list[Probe], tag, outcome: Outcome) -> np.ndarray:
    keys = [_key(probes, tag, i, outcome.offsets[i]) for i in range(len(probes))]
    return session.features(keys, _view(probes, session), reads=False)[0]
