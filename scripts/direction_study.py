"""Why the APDC is right more often on its validation scenes than on eval's probes: its first call
on probes drawn as eval draws Table II's, then with one thing changed at a time.

    python scripts/direction_study.py MODELS [--pairs lfw-dev-folds3-9] [--objects DIR] [--out FILE]
    python scripts/direction_study.py --write

MODELS is a folder with apdc.pt (train apdc's); ``--objects`` the folder that holds
``objects_train`` and ``objects_val`` (default: the folder above MODELS' point, where scripts/evaldoc/scaling.py
keeps them).  The probes are the pairs' second faces (folds 3-9 by default: the development
folds; fold 10 is not looked at), one each, seeded by the pair's place as eval seeds Table II's.

The ways, each one change from ``eval's probes``:

``eval's probes``             val objects, the folds' faces, levels uniform over 20-60%, raw pixels
``train objects``             the objects the APDC was trained on
``JPEG views``                each view JPEG-encoded at compose's quality (95) and decoded, as the
                              training views are stored
``validation people``         the faces of the APDC's validation people (lfw-train), aligned by
                              eval's path, several probes a face
``validation people, train objects, JPEG``  the three together: what the validation scenes are
``mirror read``               eval's probes, the APDC reading each view and its mirror (--apdc-mirror)

``--held-out-objects DIR`` adds two rows for the APDC of DIR, trained on the same scenes with
``train apdc --val-objects``: its own validation scenes (people and objects held out) and eval's
probes.  ``--ways`` measures only the ways it names and keeps the stored figures of the others.

Each gives the direction accuracy, by level and by true way out, the wrong calls by kind, and how
much longer the chosen direction's own way out is where it moved the wrong way; the validation
scenes' figures (from the checkpoint) are printed beside them.  The figures go to
``docs/direction-study.json`` (``--out`` for another file), and the table between the
``direction:study`` markers of docs/eval.md is written from it (``--write`` writes it again from
the stored figures alone).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
DATA = Path(os.environ.get("OCCGEN_SHARED_DATA", ROOT.parent / "shared" / "data"))

from occgen.core import imageio  # noqa: E402
from occgen.evaluation import active, aligned, direction, protocols  # noqa: E402
from occgen.evaluation.config import EvalConfig  # noqa: E402
from occgen.evaluation.probes import EVAL_STAGE, Objects, measure_of, probe_distribution  # noqa: E402
from occgen.inputs.objectpack import default_cache_dir  # noqa: E402
from occgen.models.device import cpu_description  # noqa: E402
from occgen.robot import ActivePolicy  # noqa: E402
from occgen.sim import camera  # noqa: E402
from scripts.docblock import replace_block  # noqa: E402

LEVELS = (0.2, 0.3, 0.4, 0.5, 0.6)


def probes_of(faces: list[np.ndarray], seeds: list[int], settings, objects, move_set, seed: int = 0) -> list:
    """One Table II probe of each face, seeded as eval seeds them (its place ``seeds[i]``)."""
    out = []
    for face, place in zip(faces, seeds):
        rng = np.random.default_rng([seed, EVAL_STAGE, int(place), 0])
        level = float(rng.uniform(0.2, 0.6))
        out.append((level, active.make_probe(face, level, rng, settings, objects, move_set)))
    return out


def scene_views(pairs: str):
    """Each scene's x_t (one row a sample), its label and person, in the pairs' order."""
    from occgen import formats

    seen, images, labels, people = set(), [], [], []
    for row in formats.iter_rows(pairs, ["sample_id", "identity", "label", "image"]):
        if row["sample_id"] in seen:
            continue
        seen.add(row["sample_id"])
        images.append(imageio.decode_rgb(row["image"]["bytes"]))
        labels.append(int(row["label"]))
        people.append(row["identity"])
    return np.stack(images), np.array(labels), np.array(people)


def one_thread_ms(run, count: int) -> float:
    """Milliseconds an item of ``run()`` (which handles ``count`` items), best of 3 on one thread."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        times = []
        for _ in range(3):
            t = time.perf_counter()
            run()
            times.append(time.perf_counter() - t)
        return round(1000 * min(times) / count, 3)
    finally:
        torch.set_num_threads(threads)


def stored_or_point(ap, args, name: str, render, results: Path) -> bool:
    """A study's ``--write``: its block of docs/eval.md written from the stored figures (True: done);
    else the point's folder must have been given."""
    if args.write:
        replace_block(DOC, name, render(json.loads(results.read_text())))
        return True
    if not args.point:
        ap.error("give the point's folder (or --write)")
    return False


def probe_setup(ck: dict, move_set, pairs_dir: Path, val_folder: str) -> tuple:
    """What the probes are drawn from, as eval draws Table II's for the APDC checkpoint ``ck``: the
    probe settings, the pairs of ``pairs_dir`` and each pair's aligned second face (a blank crop
    where no face was found)."""
    cfg = EvalConfig(protocol="lfw", pairs=str(pairs_dir / "pairs.txt"), images=val_folder, objects=val_folder)
    cfg = cfg.replace(occlusion_of=measure_of(cfg, ck)[0])
    settings, _ = probe_distribution(cfg, ck.get("scene_distribution"), move_set)
    pairs = protocols.read_pairs("lfw", cfg.pairs, str(pairs_dir / "lfw-deepfunneled"))
    faces = aligned.align_faces(pairs, False, workers=2, cache_dir=default_cache_dir())[0]
    blank = np.zeros((112, 112, 3), np.uint8)
    return settings, pairs, [faces[p.second.key] if faces[p.second.key] is not None else blank for p in pairs]


def probe_views(point: Path, ck: dict, move_set) -> dict:
    """The study probes of a scaling point's APDC ``ck``: one of each second face of folds 3-9, with
    the point's val objects (what eval probes) and with its train objects, each with its view from
    its own pose: {"val objects": (probes, views), "train objects": (...)}."""
    val_folder = str(point.parent / "objects_val")
    settings, pairs, fold_faces = probe_setup(ck, move_set, DATA / "lfw-dev-folds3-9", val_folder)
    out = {}
    for name, objects in (("val objects", Objects(val_folder, "val")),
                          ("train objects", Objects(str(point.parent / "objects_train"), "train"))):
        probes = probes_of(fold_faces, list(range(len(pairs))), settings, objects, move_set)
        out[name] = probes, np.stack([camera.view(p.scene, (0.0, 0.0), with_mask=False)[0] for _, p in probes])
    return out


def first_calls(session: active.Session, probes: list, jpeg: bool = False, tag: str = "s") -> np.ndarray:
    """The APDC's first call on each probe from its own pose."""
    def render(key):
        view = camera.view(probes[key[1]][1].scene, (0.0, 0.0), with_mask=False)[0]
        return imageio.decode_rgb(imageio.encode_jpeg(view, 95)) if jpeg else view
    return session.features([(tag, i) for i in range(len(probes))], render)[1].argmax(1)


def figures(probes: list, calls: np.ndarray, move_set) -> dict:
    labels = np.array([p.label for _, p in probes])
    placed = np.array([p.placed for _, p in probes])
    levels = np.array([lv for lv, _ in probes])
    distances = [p.distances for (_, p), kept in zip(probes, placed) if kept]
    labels, calls, levels = labels[placed], calls[placed], levels[placed]
    got = direction.from_confusion(direction.confusion(labels, calls, len(move_set)), move_set)
    got["other_ways_out"] = direction.other_ways_out(labels, calls, distances)
    got["by_level"] = {f"{100 * a:.0f}-{100 * b:.0f}%": float((calls == labels)[(levels >= a) & (levels < b)].mean())
                       for a, b in zip(LEVELS[:-1], LEVELS[1:]) if ((levels >= a) & (levels < b)).any()}
    got["probes"] = int(placed.sum())
    return got


RESULTS = ROOT / "docs" / "direction-study.json"
DOC = ROOT / "docs" / "eval.md"
KIND_WORDS = {"none_for_a_move": "none for a move", "opposite_side": "opposite side", "other_axis": "other axis"}


def table(results: dict) -> str:
    made = results["made"]
    lines = [f"*Generated by `python scripts/direction_study.py` on {made['time']}: the APDC of "
             f"`{made['models']}`, the second faces of {made['pairs']}, one probe each; {made['cpu']}.*", "",
             "| probes | direction right | 20-30% | 30-40% | 40-50% | 50-60% | wrong: "
             + " / ".join(KIND_WORDS.values()) + " | wrong moves whose own way out is within 1.25x / 1.5x |",
             "|---|---|---|---|---|---|---|---|"]
    for name, r in results["ways"].items():
        levels = " | ".join(f"{100 * r['by_level'][b]:.1f}%" if b in r.get("by_level", {}) else ""
                            for b in ("20-30%", "30-40%", "40-50%", "50-60%"))
        kinds = " / ".join(str(r["wrong_by_kind"][k]) for k in KIND_WORDS)
        other = r.get("other_ways_out") or {}
        near = " / ".join(f"{100 * v:.0f}%" for v in other["within"].values()) if other.get("calls") else ""
        lines.append(f"| {name} | {100 * r['accuracy']:.1f}% of {r.get('probes', r.get('calls'))} | {levels} | "
                     f"{kinds} | {near} |")
    return "\n".join(lines) + "\n"


def write(results: dict) -> None:
    replace_block(DOC, "direction:study", table(results))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("models", nargs="?")
    ap.add_argument("--write", action="store_true", help="write the docs' table from the stored figures only")
    ap.add_argument("--pairs", default=str(DATA / "lfw-dev-folds3-9"))
    ap.add_argument("--objects", default=None)
    ap.add_argument("--faces", default=str(DATA / "lfw-train"), help="the APDC's training face folder")
    ap.add_argument("--out", default=None)
    ap.add_argument("--ways", default=None, help="the ways to measure, comma-separated (default: all); the "
                                                 "stored figures of the others are kept")
    ap.add_argument("--held-out-objects", default=None, metavar="DIR",
                    help="models trained with train apdc --val-objects: two more rows")
    args = ap.parse_args()
    if args.write:
        write(json.loads(RESULTS.read_text()))
        return
    if not args.models:
        ap.error("give the models folder (or --write)")
    started = time.perf_counter()
    models = Path(args.models)
    objects_dir = Path(args.objects) if args.objects else models.parent.parent
    policy = ActivePolicy(str(models))
    ck, move_set = policy.checkpoint, policy.move_set
    session = policy.session
    val_folder = str(objects_dir / "objects_val")
    settings, pairs, fold_faces = probe_setup(ck, move_set, Path(args.pairs), val_folder)
    places = list(range(len(pairs)))
    # the APDC's validation people, aligned as eval aligns: several probes a face, as many as the folds'
    val_people = set(ck["metrics"]["val_identities"])
    people = [protocols.Pair(protocols.Face(f"{d.name}/{f.name}", str(f)), protocols.Face(f"{d.name}/{f.name}", str(f)),
                             True) for d in sorted(Path(args.faces).iterdir()) if d.name in val_people
              for f in sorted(d.iterdir())]
    val_faces_by_key = aligned.align_faces(people, False, workers=2, cache_dir=default_cache_dir())[0]
    val_faces = [v for v in val_faces_by_key.values() if v is not None]
    repeat = [val_faces[i % len(val_faces)] for i in range(len(pairs))]
    val_objects, train_objects = Objects(val_folder, "val"), Objects(str(objects_dir / "objects_train"), "train")
    ways = {
        "eval's probes": (fold_faces, val_objects, False, False),
        "train objects": (fold_faces, train_objects, False, False),
        "JPEG views": (fold_faces, val_objects, True, False),
        "validation people": (repeat, val_objects, False, False),
        "validation people, train objects, JPEG": (repeat, train_objects, True, False),
        "mirror read": (fold_faces, val_objects, False, True),
    }
    if args.ways is not None:
        ways = {name: ways[name] for name in args.ways.split(",") if name}
    validation = "the APDC's validation scenes"
    results = {"ways": {validation: direction.validation(ck["metrics"], move_set)}}
    if args.ways is not None and RESULTS.is_file():  # the other ways' stored figures, after this APDC's own
        results["ways"].update({k: v for k, v in json.loads(RESULTS.read_text())["ways"].items() if k != validation})
    for n, (name, (face_set, objects, jpeg, mirror)) in enumerate(ways.items()):
        session.apdc_mirror = mirror
        probes = probes_of(face_set, places, settings, objects, move_set)
        results["ways"][name] = r = figures(probes, first_calls(session, probes, jpeg, tag=f"w{n}"), move_set)
        print(f"{name}: {r['accuracy']:.3f} of {r['probes']}; by level "
              + ", ".join(f"{k} {v:.2f}" for k, v in r["by_level"].items()) + "; wrong by kind "
              + ", ".join(f"{k} {v}" for k, v in r["wrong_by_kind"].items()), flush=True)
    if args.held_out_objects:
        other = ActivePolicy(args.held_out_objects)
        label = f"`--val-objects {other.checkpoint['metrics']['val_objects_fraction']:g}`"
        results["ways"][f"{label}: its validation scenes"] = direction.validation(other.checkpoint["metrics"], move_set)
        probes = probes_of(fold_faces, places, settings, val_objects, move_set)
        results["ways"][f"{label}: eval's probes"] = r = figures(probes, first_calls(other.session, probes, tag="vo"),
                                                                  move_set)
        print(f"{label}: {r['accuracy']:.3f} of {r['probes']} on eval's probes", flush=True)
    v = results["ways"]["the APDC's validation scenes"]
    print(f"validation scenes: {v['accuracy']:.3f} of {v['calls']}; wrong by kind "
          + ", ".join(f"{k} {n}" for k, n in v["wrong_by_kind"].items()))
    results["made"] = {"cpu": cpu_description(), "minutes": round((time.perf_counter() - started) / 60, 1),
                       "models": _shown(models), "pairs": _shown(Path(args.pairs)), "faces": len(val_faces),
                       "time": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}
    print(f"{cpu_description()}, {results['made']['minutes']} min")
    out = Path(args.out) if args.out else RESULTS
    out.write_text(json.dumps(results, indent=1) + "\n")
    if out == RESULTS:
        write(results)


def _shown(path: Path) -> str:
    """A path as the docs show it: below the repository or the shared data, else as given."""
    path = path.resolve()
    for base in (ROOT, DATA.resolve()):
        if path.is_relative_to(base):
            return str(path.relative_to(base))
    return str(path)


if __name__ == "__main__":
    main()
