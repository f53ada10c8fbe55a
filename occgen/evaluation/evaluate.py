"""``occgen eval``: the paper's Table I (accuracy against occlusion) and Table II (accuracy after
each active-perception policy), written as report.json, report.md, a plot and a preview sheet."""

from __future__ import annotations

import json
import time
import warnings
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Callable

import numpy as np

from .. import imageio, output, storage
from ..storage import NotFound
from ..objectpack import default_cache_dir
from ..progress import Progress, plan
from ..checkpoints import (CheckpointError, apdc_model, check_recognizer, checkpoint_file, load_checkpoint, load_mr,
                           move_set_of)
from .. import moves
from ..compose import load_objects
from ..scene import SceneSettings, recorded
from ..config import Config, seed_setting, setting
from ..device import device_setting, precision_setting, resolve
from ..errors import ConfigError, OccgenWarning
from ..faces.align import NoFace, canonical_with_path
from . import active, misses, paper, protocols, statistics
from . import report as reporting
from . import verification
from .verification import squared_distance

EVAL_STAGE = 3
@dataclass(frozen=True)
class EvalConfig(Config):
    takes_urls = frozenset({"pairs", "objects", "images", "apdc", "mr", "compare_mr"})
    protocol: str = setting(help="lfw: pairs.txt; cplfw: 'Name_N.jpg label' list; bin: an insightface .bin.",
                            kind="str", choices=("lfw", "cplfw", "bin"))
    pairs: str = setting(help="The pair list (pairs.txt, pairs_CPLFW.txt or the .bin file).", kind="path",
                         metavar="FILE")
    objects: str = setting(help="An objects folder with val-split objects, the probes' occluders.", kind="path",
                           metavar="DIR")
    images: str | None = setting(None, "Folder of the protocol's photos (lfw, cplfw); unaligned photos are aligned "
                                       "with dlib.", kind="path", metavar="DIR")
    recognizer: str | None = setting(None, "dlib (dlib's ResNet), sface (SFace, an ArcFace-family network; the "
                                           "sface extra) or onnx:PATH (an ArcFace-style ONNX model). All run "
                                           "offline. Default: the one the APDC checkpoint was trained on, else "
                                           "dlib.", kind="str", nonempty=True)
    apdc: str | None = setting(None, "APDC checkpoint (occgen train apdc).", kind="path", metavar="FILE")
    mr: str | None = setting(None, "MR checkpoint (occgen train mr).", kind="path", metavar="FILE")
    compare_mr: str | None = setting(None, "A second MR, evaluated on the same probes beside --mr (row "
                                           "apdc_mr_compare): say, one trained on trials along the label beside "
                                           "one trained on the APDC's trials.", kind="path", metavar="FILE")
    seed: int = seed_setting("Seed of the probes' occlusions (the same for every method).")
    steps: tuple[float, ...] = setting((4.0, 8.0, 12.0), "Step sizes of Table II, comma-separated: the fixed move of "
                                       "the APDC-only policies and the trial move of APDC + MR, in camera units. One "
                                       "Table II per step (the methods' order depends on it).", kind="floats", min=0,
                                       max=1000, min_open=True, aliases=("--step",))
    levels: tuple[float, ...] = setting((0.0, 0.3, 0.4, 0.5, 0.6), "Table I occlusion levels, comma-separated "
                                        "fractions.", kind="floats", min=0, max=1, max_open=True)
    occlusion_of: str | None = setting(None, "What the occlusion levels are fractions of: image (the whole "
                                              "112x112 crop: the measure under which Table I takes the paper's "
                                              "shape) or region (the face region). Default: the measure the APDC's "
                                              "training scenes were composed under, else image; a measure other "
                                              "than the APDC's is warned about. The probes' occluder sizes follow "
                                              "the APDC's training scenes when they were composed under the same "
                                              "measure, else compose's defaults for it.",
                                       kind="str", choices=("region", "image"))
    spread: tuple[float, float] = setting((0.2, 0.6), "Table II occlusion range a:b.", kind="range", min=0, max=1,
                                          min_open=True, max_open=True)
    apdc_steps: tuple[int, ...] = setting((1, 2, 3), "Step counts of the APDC-only policies.", kind="record",
                                          cli=False)
    gain: tuple[float, float] | None = setting(None, "Range a:b of the probes' parallax gain (default: the APDC's "
                                                     "training scenes', else compose's default).", kind="range",
                                               min=0, max=1000, min_open=True)
    scale: tuple[float, float] | None = setting(None, "Range a:b of the probes' occluder extent (default: as --gain).",
                                                kind="range", min=0, max=10, min_open=True)
    mr_rounds: int = setting(3, "Rounds of the closed-loop policy apdc_mr_k (beyond the paper): after the full "
                                "method's two moves the APDC is asked again, up to this many rounds; 1 leaves it "
                                "out.", kind="int", min=1, max=10)
    occluders: tuple[int, int] = setting((1, 1), "Objects per probe, N or a range A-B, each from its own edge; their "
                                                 "union brings the face to the probe's level (as compose "
                                                 "--occluders).", kind="counts", min=1, max=3)
    mirror: bool = setting(False, "Add the mirrored image's embedding to each embedding.", kind="bool")
    centre_fallback: bool = setting(False, "When neither dlib detector finds a face, assume it at the photo's "
                                           "centre (for protocols whose photos are centred: LFW, CPLFW).",
                                    kind="bool")
    object_split: str = setting("val", "Split of the occluding objects.", kind="str", choices=("train", "val"),
                                option="--split", aliases=("--object-split",))
    max_pairs: int | None = setting(None, "Use N pairs (at least 20): half matched, half mismatched, taken evenly "
                                          "from the protocol's 10 folds.", kind="int", min=20, metavar="N")
    threshold: str = setting("auto", "How each pair is called same or different: auto (the 10-fold protocol: each "
                                     "fold's threshold chosen on the other nine), a number (one fixed threshold on "
                                     "the squared distance of unit embeddings, 0 to 4, as a deployed robot uses "
                                     "one) or train (the one threshold train apdc chose on its training scenes, "
                                     "read from the APDC checkpoint).", kind="str", metavar="auto|VALUE|train")
    device: str = device_setting("the evaluation (the recognizer, the APDC and the MR)")
    precision: str = precision_setting("the recognizer (dlib; the APDC and the MR run in fp32)")
    recognizer_options: dict = setting(help="ONNX: how to feed the model (see occgen.recognizers).", kind="dict",
                                       cli=False, factory=dict)

    def check(self) -> None:
        steps = self.apdc_steps
        if isinstance(steps, (str, bytes)) or not hasattr(steps, "__iter__") or not tuple(steps) or \
                any(isinstance(k, bool) or not isinstance(k, int) or not 1 <= k <= 100 for k in steps):
            raise ConfigError("apdc_steps", steps, "must be step counts from 1 to 100")
        object.__setattr__(self, "apdc_steps", tuple(steps))
        if not isinstance(self.threshold, str):
            raise ConfigError("threshold", self.threshold, "must be auto, train or a number from 0 to 4")
        if self.threshold not in ("auto", "train"):
            try:
                value = float(self.threshold)
            except ValueError:
                raise ConfigError("threshold", self.threshold, "must be auto, train or a number from 0 to 4") from None
            if not 0 <= value <= 4:
                raise ConfigError("threshold", self.threshold, "must be from 0 to 4 (a squared distance of unit "
                                                               "embeddings)")
        if self.threshold == "train" and not self.apdc:
            raise ConfigError("threshold", self.threshold, "needs --apdc: the threshold is the APDC checkpoint's")


class _Objects:
    """Val objects decoded on first use, from their pack in the cache folder."""

    def __init__(self, folder: str, split: str, cache_dir: str | None = None):
        self.bank = load_objects(folder, split)
        self.bank.open_pack(cache_dir)

    def __len__(self) -> int:
        return len(self.bank)

    @lru_cache(maxsize=4096)
    def __getitem__(self, j: int) -> np.ndarray:
        return imageio.decode_any(self.bank.png(j))


def _aligned(face: protocols.Face, centre_fallback: bool) -> tuple[np.ndarray | None, str]:
    """The face's canonical crop and how it was found, or (None, why not)."""
    try:
        return canonical_with_path(imageio.decode_rgb(face.read()), centre_fallback)
    except NoFace:
        return None, "not_found"
    except (imageio.BadImage, OSError, NotFound):  # a missing photo is counted; a store that fails stops the run
        return None, "unreadable"


def _load_models(cfg: EvalConfig, rec, ck: dict | None):
    """The APDC (of checkpoint ``ck``, read from ``cfg.apdc``) and the MRs, and how each model was
    made (for the report: its file, training seed and precision, its features' precision)."""
    apdc = mr = None
    feature_map = trained_on = loop_rule = None
    if ck is not None:
        check_recognizer(ck, cfg.apdc, rec.id)
        apdc = apdc_model(ck)
        feature_map = ck["feature_map"]
        trained_on = ck.get("scene_distribution")
        loop_rule = ck.get("loop_rule")
        if feature_map not in rec.map_names() or list(rec.map_shape(feature_map)) != list(ck["input_shape"]):
            raise CheckpointError(f"{cfg.apdc} reads map {feature_map} {ck['input_shape']}, which {rec.id} does not give")
    checkpoints = {"apdc": (cfg.apdc, ck)}
    compare = None
    if cfg.mr:
        mr, mr_ck = load_mr(cfg.mr)
        checkpoints["mr"] = (cfg.mr, mr_ck)
    if cfg.compare_mr:
        compare, compare_ck = load_mr(cfg.compare_mr)
        checkpoints["compare_mr"] = (cfg.compare_mr, compare_ck)
    records = {kind: {"file": Path(path).name, "seed": (c.get("config") or {}).get("seed"),
                      "precision": (c.get("metrics") or {}).get("precision"),
                      "features_precision": (c.get("metrics") or {}).get("features_precision")}
               for kind, (path, c) in checkpoints.items() if c is not None}
    return apdc, mr, compare, feature_map, trained_on, loop_rule, records


def recognizer_spec(cfg: EvalConfig, apdc_checkpoint: dict | None = None) -> str:
    """The recognizer the evaluation runs: ``--recognizer``, else the APDC checkpoint's (read from
    ``cfg.apdc`` unless given), else the default."""
    from ..recognizers import DEFAULT

    if cfg.recognizer:
        return cfg.recognizer
    if cfg.apdc:
        return (apdc_checkpoint or load_checkpoint(cfg.apdc, "apdc")).get("recognizer") or DEFAULT
    return DEFAULT


def recognizer_options(cfg: EvalConfig, apdc_checkpoint: dict | None) -> dict:
    """How to feed the recognizer: the options given, else, when eval runs the APDC's own
    recognizer, the options it was embedded with (as its checkpoint records them)."""
    given = {k: v for k, v in cfg.recognizer_options.items() if v is not None}
    if given or cfg.recognizer or apdc_checkpoint is None:
        return dict(cfg.recognizer_options)
    return dict(apdc_checkpoint.get("recognizer_options") or {})


#: the compose settings the probes' occluders are drawn with (their measure is eval's own)
PROBE_SETTINGS = ("gain", "scale", "across", "soften", "tolerance", "max_rescales", "max_redraws")


#: the measure when neither the option nor an APDC says (compose's default too)
DEFAULT_MEASURE = "image"


def measure_of(cfg: EvalConfig, apdc_checkpoint: dict | None) -> tuple[str, str | None]:
    """The occlusion measure of the evaluation and a warning, or None: ``--occlusion-of`` when
    given, else the measure of the APDC's training scenes (as its checkpoint records them; scenes
    composed before the choice existed measured the face region), else :data:`DEFAULT_MEASURE`.
    A measure given that differs from the APDC's training scenes' is used, with a warning: the
    models then meet occluders of other sizes than they were trained on."""
    trained = None  # unknown without an APDC, or when its scenes folder was gone as it was trained
    if apdc_checkpoint is not None and apdc_checkpoint.get("scene_distribution"):
        trained = recorded(apdc_checkpoint["scene_distribution"], "occlusion_of")
    if cfg.occlusion_of is None:
        return trained or DEFAULT_MEASURE, None
    if trained is not None and trained != cfg.occlusion_of:
        return cfg.occlusion_of, (f"--occlusion-of {cfg.occlusion_of} differs from the measure the APDC's training "
                                  f"scenes were composed under ({trained}): the probes' occluders are sized for "
                                  f"{cfg.occlusion_of}, not as the models were trained")
    return cfg.occlusion_of, None


def probe_distribution(cfg: EvalConfig, trained_on: dict | None,
                       move_set: moves.MoveSet = moves.AXIS) -> tuple[SceneSettings, dict]:
    """The occluder settings of the probes: the APDC's training scenes' (``trained_on``, from its
    checkpoint), with ``gain`` and ``scale`` of the config put over them, else compose's
    defaults, and eval's own measure and ``occluders``; and, for the report, every value used and
    where it came from."""
    import dataclasses

    from ..compose import SCALES, ComposeConfig

    measure = cfg.occlusion_of or DEFAULT_MEASURE  # a config not yet resolved by measure_of
    same_measure = recorded(trained_on, "occlusion_of") == measure
    base = {k: v for k, v in (trained_on or {}).items() if k in PROBE_SETTINGS} if same_measure else {}
    given = {k: getattr(cfg, k) for k in ("gain", "scale") if getattr(cfg, k) is not None}
    defaults = {f.name: f.default for f in dataclasses.fields(ComposeConfig) if f.name in PROBE_SETTINGS}
    defaults["scale"] = SCALES[measure]
    used = {k: tuple(v) if isinstance(v, list) else v for k, v in {**defaults, **base, **given}.items()}
    settings = SceneSettings(**used, occlusion_of=measure, moves=move_set.name, occluders=cfg.occluders)
    used["occluders"] = cfg.occluders
    given = {**given, **({"occluders": cfg.occluders} if cfg.occluders != (1, 1) else {})}
    source = {k: "option" if k in given else "the APDC's training scenes" if k in base else "compose's default"
              for k in used}
    return settings, {"values": json.loads(json.dumps(used)), "source": source}


def evaluate(cfg: EvalConfig, out_dir: str, log: Callable[[str], None] = lambda s: None,
             progress: Progress | None = None, overwrite: bool = False,
             cache_dir: str | None = None) -> dict:
    """Run the evaluation; write the report files into ``out_dir`` and return the report.

    ``out_dir`` is locked for the run and must be apart from the inputs.  A report there that a
    different config made is refused unless ``overwrite``; one made by the same config is made again.
    Neither the report folder nor the cache folder (``cache_dir``, for the object pack) may be or
    hold an input: the pair list, the photos, the objects, the checkpoints' folders.  ``progress``
    (:mod:`occgen.progress`) is planned in pairs as the faces are aligned.
    """
    cfg = cfg.replace(apdc=checkpoint_file(cfg.apdc, "apdc"), mr=checkpoint_file(cfg.mr, "mr"),
                      compare_mr=checkpoint_file(cfg.compare_mr, "mr"))  # a file, or the folder train wrote
    output.check_apart(out_dir, [cfg.pairs, cfg.images, cfg.objects])
    for model in (cfg.apdc, cfg.mr, cfg.compare_mr):  # the report never lands among or above the checkpoints
        if model:
            output.check_apart_from_checkpoint(out_dir, model)
    cache = str(cache_dir or default_cache_dir())
    output.check_apart(cache, [cfg.pairs, cfg.images, cfg.objects])

    def make(folder: Path) -> dict:
        report = _evaluate(cfg, folder, log, progress, cache)
        files = {k: str(storage.join(out_dir, Path(v).name)) for k, v in report["files"].items()}
        if files != report["files"]:  # made in a staging folder: the report names where its files land
            report["files"] = files
            storage.write_whole(folder / "report.json", (json.dumps(report, indent=2) + "\n").encode())
        return report

    return output.write_files(out_dir, "report.json", make, config=cfg.to_dict(), overwrite=overwrite,
                              what="report of a different evaluation")


def threshold_of(cfg: EvalConfig, apdc_checkpoint: dict | None) -> tuple[float | None, dict]:
    """The fixed threshold ``cfg.threshold`` asks for (None: the 10-fold protocol chooses one per
    fold), and what the report says of it."""
    if cfg.threshold == "auto":
        return None, {"kind": "auto", "rule": "each fold's threshold is the most accurate on the other nine folds"}
    if cfg.threshold == "train":

        chosen = (apdc_checkpoint or {}).get("verification_threshold") or {}
        if chosen.get("value") is None:
            raise CheckpointError(f"{cfg.apdc} records no verification threshold ("
                                  + (chosen.get("why") or "it was trained before train apdc chose one")
                                  + "); train it again, or pass --threshold auto or a number")
        return float(chosen["value"]), {"kind": "train", **chosen}
    return float(cfg.threshold), {"kind": "fixed", "value": float(cfg.threshold)}


def _bins(spread: tuple[float, float], width: float = 0.1) -> np.ndarray:
    """Bin edges over Table II's spread, ``width`` apart (the last bin takes what is left)."""
    lo, hi = spread
    edges = list(np.round(np.arange(lo, hi - 1e-9, width), 6)) + [hi]
    return np.asarray(edges, np.float64)


def _breakdown(groups: np.ndarray, names: list[str], per_pair: dict[str, np.ndarray]) -> dict:
    """Each method's accuracy in each group of pairs (``groups``: a group index per pair), with
    the group's pair count; an empty group's accuracy is None."""
    counts = [int((groups == g).sum()) for g in range(len(names))]
    return {"groups": names, "pairs": counts,
            "accuracy": {m: [float(np.mean(v[groups == g])) if counts[g] else None for g in range(len(names))]
                         for m, v in per_pair.items()}}


def _evaluate(cfg: EvalConfig, out: Path, log, progress, cache_dir: str | None = None) -> dict:
    from .. import recognizers

    started = time.perf_counter()
    pairs = protocols.read_pairs(cfg.protocol, cfg.pairs, cfg.images)
    skipped = list(getattr(pairs, "skipped", []))
    pair_warnings = list(getattr(pairs, "warnings", []))
    for reason in skipped:
        log(f"skipped: {reason}")
    for line in pair_warnings:
        warnings.warn(line, OccgenWarning)
    index = np.arange(len(pairs))  # each pair's place in the protocol's list: its probes' seed
    if cfg.max_pairs and cfg.max_pairs < len(pairs):
        index = statistics.balanced_subset(np.array([p.same for p in pairs]), cfg.max_pairs)
        pairs = [pairs[i] for i in index]
    placement = resolve(cfg.device, cfg.precision)
    apdc_checkpoint = load_checkpoint(cfg.apdc, "apdc") if cfg.apdc else None  # read once
    asked = cfg  # the config as given, which the report records
    measure, measure_warning = measure_of(cfg, apdc_checkpoint)
    cfg = cfg.replace(occlusion_of=measure)
    if measure_warning:
        warnings.warn(measure_warning, OccgenWarning)
        pair_warnings.append(measure_warning)
    # the moves: the APDC's classes (the way out of each probe is the shortest over them)
    move_set = move_set_of(apdc_checkpoint) if apdc_checkpoint else moves.AXIS
    labels_of = move_set.names
    fixed, threshold_info = threshold_of(cfg, apdc_checkpoint)
    rec = recognizers.load(recognizer_spec(cfg, apdc_checkpoint), placement=placement,
                           **recognizer_options(cfg, apdc_checkpoint))
    for note in rec.notes:
        log(f"{rec.id}: {note}")
    apdc, mr, compare_mr, feature_map, trained_on, loop_rule, models = _load_models(cfg, rec, apdc_checkpoint)
    objects = _Objects(cfg.objects, cfg.object_split, cache_dir)
    settings, distribution = probe_distribution(cfg, trained_on, move_set)
    session = active.Session(rec, feature_map, apdc, mr, cfg.mirror, device=placement.device, move_set=move_set)

    # the faces, aligned once each
    faces: dict[str, np.ndarray | None] = {}
    how_found: dict[str, str] = {}
    alignment: dict[str, int] = {}
    bar = plan(progress, len(pairs), "pair", "align")
    for p in pairs:
        for f in (p.first, p.second):
            if f.key not in faces:
                faces[f.key], how_found[f.key] = _aligned(f, cfg.centre_fallback)
                alignment[how_found[f.key]] = alignment.get(how_found[f.key], 0) + 1
        bar.advance(1)
    bar.close()
    valid = np.array([faces[p.first.key] is not None and faces[p.second.key] is not None for p in pairs])
    if not valid.any():
        raise protocols.ProtocolError("no pair has both faces found; check --images")
    same = np.array([p.same for p in pairs])
    blank = np.zeros((112, 112, 3), np.uint8)

    def aligned(key: tuple) -> np.ndarray:  # key: (role, face key); a face not found embeds as blank
        face = faces[key[1]]
        return face if face is not None else blank

    first_emb = session.features([("first", p.first.key) for p in pairs], aligned)[0]

    def probes_at(level_of: Callable[[int, np.random.Generator], float], tag: int) -> tuple[list, np.ndarray]:
        probes, levels = [], []
        for i, p in enumerate(pairs):
            rng = np.random.default_rng([cfg.seed, EVAL_STAGE, int(index[i]), tag])
            face = faces[p.second.key] if faces[p.second.key] is not None else blank
            levels.append(level_of(i, rng))
            probes.append(active.make_probe(face, levels[-1], rng, settings, objects, move_set))
        return probes, np.asarray(levels)

    figures = paper.figures(cfg.protocol)
    # the per-pair table (report/pairs.parquet): one row per pair, columns added as methods are scored
    failure = ["" if valid[i] else "; ".join(f"{role} face {how_found[f.key].replace('_', ' ')}"
                                             for role, f in (("first", p.first), ("second", p.second))
                                             if faces[f.key] is None) for i, p in enumerate(pairs)]
    columns: dict[str, object] = {"pair": index.astype(np.int64), "fold": verification.fold_of(len(pairs)),
                                  "first": [p.first.key for p in pairs], "second": [p.second.key for p in pairs],
                                  "same": same, "failure": failure}
    curves: dict[str, dict] = {}

    def accuracy(emb: np.ndarray, prefix: str) -> tuple[dict, np.ndarray]:
        dist = squared_distance(first_emb, emb)
        r = verification.verify(dist, same, valid, fixed=fixed)
        roc = verification.roc_figures(dist, same, valid)
        curves[prefix] = dict(roc.pop("curve"), auc=roc["auc"], impostors=roc["impostors"])  # for roc.png
        columns[f"{prefix}_distance"] = np.where(valid, dist, np.nan)
        columns[f"{prefix}_threshold"] = r["threshold"]
        columns[f"{prefix}_correct"] = r["right"]
        return {"mean": r["mean"], "std": r["std"], "ci95": list(statistics.wilson_interval(r["right"])),
                "fold_thresholds": r["thresholds"], "roc": roc}, r["right"]

    # Table I: the probe occluded at each level, no movement
    table1, achieved, unplaced = {}, {}, {}
    for li, level in enumerate(cfg.levels):
        probes, _ = probes_at(lambda i, rng, level=level: level, li + 1)
        key, prefix = f"{level:g}", reporting.level_prefix(level)
        table1[key] = accuracy(active.final_embeddings(session, probes, ("t1", li), active.stay(len(probes))),
                               prefix)[0]
        columns[f"{prefix}_occlusion"] = np.array([q.occlusion for q in probes])
        table1[key]["paper"] = (figures["table1"].get(key) if figures else None)
        achieved[key] = float(np.mean([q.occlusion for q in probes if q.placed] or [0.0]))
        unplaced[key] = sum(not q.placed for q in probes)
        log(f"table I  occlusion {level:.0%}: {table1[key]['mean']:.4f} +- {table1[key]['std']:.4f}")

    # Table II: occlusion spread over cfg.spread, then each policy at each step (one embedding cache)
    probes, drawn = probes_at(lambda i, rng: float(rng.uniform(*cfg.spread)), 0)
    unplaced["table2"] = sum(not q.placed for q in probes)
    n = len(probes)
    labels = np.array([q.label for q in probes])
    columns.update(t2_level=drawn, t2_occlusion=np.array([q.occlusion for q in probes]),
                   t2_placed=np.array([q.placed for q in probes]), t2_way_out=[labels_of[k] for k in labels],
                   t2_needed=np.array([q.needed for q in probes]))
    chosen = None
    if apdc is not None:
        _, flat = session.features([active._key("t2", i, (0.0, 0.0)) for i in range(n)], active._view(probes))
        chosen = session.directions(flat)
        columns["t2_apdc_choice"] = [labels_of[k] for k in chosen]
    fixed_outcomes = {"baseline": active.stay(n), "oracle": active.run_oracle(probes, move_set)}
    clean_row, clean_right = accuracy(session.features([("clean", p.second.key) for p in pairs], aligned)[0],
                                      "t2_clean")
    table2, final, pairwise, right_by_step = {}, {}, {}, {}
    missed = {"method": "apdc_mr", "causes": list(misses.CAUSES), "steps": {}}
    for step in cfg.steps:
        outcomes = {"baseline": fixed_outcomes["baseline"]}
        if apdc is not None:
            for k in cfg.apdc_steps:
                outcomes[f"apdc_{k}"] = active.run_apdc(session, probes, "t2", k, step)
            if mr is not None:
                outcomes["apdc_mr"] = active.run_apdc_mr(session, probes, "t2", step, max_travel=10 * step)
                if cfg.mr_rounds > 1:
                    outcomes[f"apdc_mr_{cfg.mr_rounds}"] = active.run_apdc_mr(
                        session, probes, "t2", step, max_travel=10 * step, rounds=cfg.mr_rounds, rule=loop_rule)
                if compare_mr is not None:
                    outcomes["apdc_mr_compare"] = active.run_apdc_mr(session, probes, "t2", step,
                                                                     max_travel=10 * step, mr=compare_mr)
        outcomes["oracle"] = fixed_outcomes["oracle"]
        rows, right = {}, {}
        for name, o in outcomes.items():
            prefix = reporting.method_prefix(step, name)
            rows[name], right[name] = accuracy(active.final_embeddings(session, probes, "t2", o), prefix)
            rows[name].update(moves=float(o.moves[valid].mean()), travel=float(o.travel[valid].mean()))
            columns[f"{prefix}_moves"], columns[f"{prefix}_travel"] = o.moves.astype(np.int64), o.travel
        rows["clean"], right["clean"] = dict(clean_row, moves=0.0, travel=0.0), clean_right
        base, clean = rows["baseline"]["mean"], rows["clean"]["mean"]
        for name, row in rows.items():
            row["gap_recovered"] = float((row["mean"] - base) / (clean - base)) if clean - base > 1e-9 else None
            row["p_vs_baseline"] = statistics.mcnemar_exact(right[name], right["baseline"])
            row["p_vs_apdc_1"] = statistics.mcnemar_exact(right[name], right["apdc_1"]) if "apdc_1" in right else None
            row["paper"] = figures["table2"].get(name) if figures else None
            row["paper_gap_recovered"] = figures["gap_recovered"].get(name) if figures else None
        table2[f"{step:g}"] = rows
        if "apdc_mr" in outcomes and chosen is not None:
            missed["steps"][f"{step:g}"] = misses.breakdown(right["apdc_mr"], right["oracle"], chosen, labels,
                                                            outcomes["apdc_mr"].travel, columns["t2_needed"])
        pairwise[f"{step:g}"] = statistics.pairwise(right)
        right_by_step[f"{step:g}"] = right
        if not final:
            final = {"step": f"{step:g}", "outcomes": outcomes}  # the preview shows the first step
        log(f"table II step {step:g}: " + ", ".join(f"{k} {v['mean']:.4f}" for k, v in rows.items()))

    # Table II broken down by the probe's occlusion level and by its true way out
    edges = _bins(cfg.spread)
    level_names = [f"{100 * a:g}-{100 * b:g}%" for a, b in zip(edges[:-1], edges[1:])]
    level_group = np.clip(np.digitize(drawn, edges[1:-1]), 0, len(level_names) - 1)
    way_out_names = [name for k, name in enumerate(labels_of) if (labels == k).any()]
    way_out_group = np.array([way_out_names.index(labels_of[k]) for k in labels])
    by_level = {"bins": level_names, "of": "the level each probe was drawn at (t2_level)", "steps": {}}
    by_way_out = {"directions": way_out_names, "steps": {}}
    for step, right in right_by_step.items():
        by_level["steps"][step] = _breakdown(level_group, level_names, right)
        by_way_out["steps"][step] = _breakdown(way_out_group, way_out_names, right)
    direction_accuracy = confusion = None
    if chosen is not None:
        hit = {"apdc": chosen == labels}
        by_level["apdc_direction_accuracy"] = _breakdown(level_group, level_names, hit)["accuracy"]["apdc"]
        by_way_out["apdc_direction_accuracy"] = _breakdown(way_out_group, way_out_names, hit)["accuracy"]["apdc"]
        direction_accuracy = float(hit["apdc"].mean())
        matrix = np.zeros((len(labels_of), len(labels_of)), np.int64)
        np.add.at(matrix, (labels, chosen), 1)
        confusion = {"labels": list(labels_of), "matrix": matrix.tolist(),
                     "rows": "the true shortest way out", "columns": "the APDC's choice"}
    report = {
        "protocol": cfg.protocol, "pairs": len(pairs), "pairs_failed": int((~valid).sum()),
        "failed_pairs": [int(index[i]) for i in range(len(pairs)) if not valid[i]][:100],
        "lines_skipped": len(skipped), "skipped": skipped[:100],
        "pair_warnings": pair_warnings,
        "occlusion_of": cfg.occlusion_of, "recognizer": rec.id, "recognizer_notes": list(rec.notes),
        "feature_map": feature_map, "device": placement.kind, "precision": rec.precision, "seed": cfg.seed,
        "threshold": threshold_info, "models": models,
        "table1": table1, "table1_achieved_occlusion": achieved, "table2": table2,
        "table2_mean_occlusion": float(np.mean([q.occlusion for q in probes if q.placed] or [0.0])),
        "table2_by_level": by_level, "table2_by_way_out": by_way_out,
        "probes_not_placed": unplaced, "probe_distribution": distribution, "alignment": alignment,
        "apdc_direction_accuracy": direction_accuracy, "apdc_confusion": confusion, "pairwise": pairwise,
        "table2_misses": missed if missed["steps"] else None,
        "closed_loop_rule": loop_rule if cfg.mr_rounds > 1 and mr is not None else None,
        "views_embedded": session.computed, "views_reused": session.reused,
        "paper": figures, "config": asked.to_dict(), "seconds": round(time.perf_counter() - started, 2),
    }
    reporting.write_all(report, out, pairs=pairs, faces=faces, probes=probes, final=final, columns=columns,
                        curves=curves)
    return report

