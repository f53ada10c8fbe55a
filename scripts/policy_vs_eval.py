"""The robot's policy against eval's Table II, pair for pair, on an LFW pair list.

    python scripts/policy_vs_eval.py MODELS [--pairs ../shared/data/lfw-dev-fold10/pairs.txt]
        [--images ../shared/data/lfw-dev-fold10/lfw-deepfunneled] [--objects OBJECTS_VAL] [--step 8]
        [--onnx EXPORT]

Draws Table II's probes as ``occgen eval`` draws them (the same seed, spread, occluder settings and
faces), runs eval's full method and its closed loop (three rounds, the APDC's fitted rule) on them,
then plays each probe through the policy (``occgen.robot``: the checkpoints, or with ``--onnx`` their
ONNX export) from its first view, as a robot would, and prints how many probes end with the camera
where eval put it (within 1e-5 camera units), for each method.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
DATA = ROOT.parent / "shared" / "data" / "lfw-dev-fold10"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("models")
    ap.add_argument("--pairs", default=str(DATA / "pairs.txt"))
    ap.add_argument("--images", default=str(DATA / "lfw-deepfunneled"))
    ap.add_argument("--objects", default=None, help="default: MODELS/objects_val (a demo's folder)")
    ap.add_argument("--step", type=float, default=8.0)
    ap.add_argument("--onnx", default=None)
    args = ap.parse_args()

    from occgen.evaluation import active, protocols
    from occgen.evaluation.aligned import align_faces
    from occgen.evaluation.config import EvalConfig
    from occgen.evaluation.probes import Objects, draw_probes, measure_of, probe_distribution
    from occgen.models.device import cpu_description
    from occgen.robot import ActivePolicy
    from occgen.robot.onnx import OnnxPolicy
    from occgen.robot.simulate import play
    from occgen.sim import camera

    started = time.perf_counter()
    objects_dir = args.objects or str(Path(args.models) / "objects_val")
    policy = ActivePolicy(args.models)
    ck = policy.checkpoint
    cfg = EvalConfig(protocol="lfw", pairs=args.pairs, images=args.images, objects=objects_dir)
    cfg = cfg.replace(occlusion_of=measure_of(cfg, ck)[0])
    settings, _ = probe_distribution(cfg, ck.get("scene_distribution"), policy.move_set)
    pairs = protocols.read_pairs("lfw", args.pairs, args.images)
    faces = align_faces(pairs, cfg.centre_fallback)[0]
    index = np.arange(len(pairs))
    probes, _ = draw_probes(pairs, index, faces, cfg.seed, settings, Objects(objects_dir, cfg.object_split),
                            policy.move_set, lambda i, rng: float(rng.uniform(*cfg.spread)), 0)
    session = policy.session
    step = args.step
    want = {"full method": active.run_apdc_mr(session, probes, "t2", step, max_travel=10 * step).offsets,
            "closed loop, 3 rounds": active.run_apdc_mr(session, probes, "t2", step, max_travel=10 * step, rounds=3,
                                                        rule=ck.get("loop_rule")).offsets}
    runner = OnnxPolicy(args.onnx) if args.onnx else policy
    agree = {}
    for name, rounds in (("full method", 1), ("closed loop, 3 rounds", 3)):
        got = np.stack([play(runner, lambda off, p=p: camera.view(p.scene, tuple(off), with_mask=False)[0], step,
                             rounds)[0] for p in probes])
        agree[name] = int((np.abs(got - want[name]).max(1) <= 1e-5).sum())
    print(f"CPU: {cpu_description()}; {len(probes)} probes of {args.pairs}; step {step:g}; "
          f"policy: {'ONNX export ' + args.onnx if args.onnx else 'the checkpoints'}; "
          f"{time.perf_counter() - started:.0f} s")
    for name, n in agree.items():
        print(f"{name}: the policy ends where eval does on {n} of {len(probes)} probes")


if __name__ == "__main__":
    main()
