"""How far lifted bones are from the truth, and what knowing the proportions would be worth.

    python benchmarks/bone_diagnosis.py --dictionary D.npz [--subject S8] [--frames 2000]
        [--data-root ../shared/data] [--out benchmarks/results/bone_diagnosis.json]

Lifts ground-truth 2D of one Human3.6M subject (four studio cameras, evenly spaced frames) from
the mean-shape start with the dictionary's recorded alpha/beta, then reports

* the lifted bones' relative length error (after scaling each pose to the true summed length)
  and their left/right asymmetry (Human3.6M skeletons are exactly symmetric);
* how far the proportions of each subject (S1 S5 S6 S7 S8 S9) are from the mean of the training
  subjects S1 S5 S6 S7, and how far the median of the lifted frames' proportions is from the
  subject's;
* oracles, PA-MPJPE in mm: every lifted bone direction kept and its length set from the
  subject's true proportions, from the training mean, or from the lifted frames' median; and
  every bone's depth sign set from the truth (lengths as lifted).

Writes ``.json`` and ``.md``. About 1 minute on 2 CPU cores.
"""

from __future__ import annotations

import argparse
import datetime
import platform
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks import _report
from benchmarks import reproduce as rep

SKELETON = "h36m17"
TRAIN = ("S1", "S5", "S6", "S7")


def _rebuild(bones_, parents):
    """``(F, 3, P)`` poses from ``(F, 3, P - 1)`` bone vectors (child order), root at 0."""
    F, _, nb = bones_.shape
    out = np.zeros((F, 3, nb + 1))
    kids = [j for j, p in enumerate(parents) if p >= 0]
    for b, j in sorted(enumerate(kids), key=lambda t: t[1]):
        out[:, :, j] = out[:, :, parents[j]] + bones_[:, :, b]
    return out


def main(argv=None) -> int:
    from sdm_jax import Dictionary, lift, metrics, protocols
    from sdm_jax.skeletons import (
        bone_lengths,
        bone_matrix,
        bone_proportions,
        get_skeleton,
        mirrored_bones,
    )

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--dictionary", type=Path, required=True)
    ap.add_argument("--subject", default="S8")
    ap.add_argument("--frames", type=int, default=2000)
    ap.add_argument("--data-root", type=Path, default=REPO.parent / "shared" / "data")
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" /
                    "bone_diagnosis.json")
    args = ap.parse_args(argv)
    if args.subject in TRAIN:
        raise SystemExit(f"--subject {args.subject} is one of the training subjects {TRAIN}")
    h36m = args.data_root / "h36m" / "positions_3d_10hz.npz"
    d = Dictionary.load(args.dictionary)
    ps = rep.build_set("h36m", args.data_root, stride=1, max_frames=args.frames,
                       subjects=[args.subject])
    x2d, gt, _ = protocols._to_dictionary_skeleton(ps, d)
    res = lift(x2d, d, init="mean", max_iter=rep.MAX_ITER, bone_prior=None, flip_average=False)
    sk = get_skeleton(SKELETON)
    D, mirror = bone_matrix(SKELETON), mirrored_bones(SKELETON)
    paired = mirror != np.arange(mirror.size)
    pred = np.asarray(res.pose3d_camera, np.float64)
    pred = pred - pred[:, :, sk.root:sk.root + 1]
    gt = gt - gt[:, :, sk.root:sk.root + 1]

    def pa(p):
        return float(np.mean(np.asarray(metrics.per_joint_pa_mpjpe(p, gt))))

    Bp, Bg = pred @ D, gt @ D
    Lp, Lg = np.linalg.norm(Bp, axis=1), np.linalg.norm(Bg, axis=1)
    s = Lg.sum(1, keepdims=True) / Lp.sum(1, keepdims=True)
    rel = np.abs(Lp * s - Lg) / Lg
    subjects = {}
    for subj in (*TRAIN, "S8", "S9"):
        g = protocols.build_h36m(h36m, subjects=[subj], max_frames=500).gt3d
        subjects[subj] = bone_proportions(g, SKELETON)
    train = np.mean([subjects[t] for t in TRAIN], axis=0)
    truth = bone_proportions(gt, SKELETON)
    lifted = bone_proportions(pred, SKELETON)

    def with_lengths(props):
        L = props[None] * Lp.sum(1, keepdims=True)
        return _rebuild(Bp / Lp[:, None] * L[:, None], sk.parents)

    signs = Bp.copy()
    signs[:, 2] = np.abs(Bp[:, 2]) * np.sign(Bg[:, 2])
    dev = lambda a, b: float(100 * np.mean(np.abs(a / b - 1)))
    names = [sk.joint_names[j] for j, p in enumerate(sk.parents) if p >= 0]
    doc = {
        "command": f"python benchmarks/bone_diagnosis.py --dictionary {args.dictionary} "
                   f"--subject {args.subject} --frames {args.frames}",
        "date": datetime.date.today().isoformat(), "commit": _report.short_rev(REPO),
        "machine": platform.processor() or platform.machine(), "frames": ps.num_frames,
        "dictionary": repr(d), "pa_mpjpe_mm": pa(pred),
        "bone_error_percent": {"mean": float(100 * rel.mean()),
                               "median_per_bone": dict(zip(names, np.round(
                                   100 * np.median(rel, 0), 2).tolist(), strict=True))},
        "asymmetry_percent": {      # over the left/right bones, relative to the pair's mean
            k: float(100 * np.mean((np.abs(L - L[:, mirror]) / (L + L[:, mirror]) * 2)[:, paired]))
            for k, L in (("lifted", Lp), ("truth", Lg))},
        "proportions_from_training_mean_percent": {
            k: {"mean": dev(v, train), "max": float(100 * np.max(np.abs(v / train - 1)))}
            for k, v in subjects.items()},
        "lifted_median_from_truth_percent": dev(lifted, truth),
        "oracles_pa_mpjpe_mm": {
            "true proportions, lifted directions": pa(with_lengths(truth)),
            "training-mean proportions, lifted directions": pa(with_lengths(train)),
            "lifted frames' median proportions, lifted directions": pa(with_lengths(lifted)),
            "true depth sign of every bone, lifted lengths": pa(_rebuild(signs, sk.parents)),
        },
        "bone_lengths_mm": {k: np.round(bone_lengths(
            protocols.build_h36m(h36m, subjects=[k], max_frames=1).gt3d, SKELETON)[0],
            1).tolist() for k in subjects},
    }
    _report.write(doc, args.out, markdown)
    return 0


def markdown(doc: dict) -> str:
    o = doc["oracles_pa_mpjpe_mm"]
    lines = ["# Lifted bones against the truth", "",
             (f"`{doc['command']}` ({doc['date']}, commit {doc['commit']}, {doc['machine']}), "
             f"{doc['frames']} frames, {doc['dictionary']}, mean-shape start."), "",
             f"* PA-MPJPE: {doc['pa_mpjpe_mm']:.2f} mm.",
             (f"* Bone length error (pose scaled to the true summed length): "
             f"{doc['bone_error_percent']['mean']:.1f} % on average."),
             (f"* Left/right asymmetry: {doc['asymmetry_percent']['lifted']:.1f} % lifted, "
             f"{doc['asymmetry_percent']['truth']:.1f} % in the truth."),
             (f"* Median of the lifted frames' proportions against the subject's: "
             f"{doc['lifted_median_from_truth_percent']:.1f} % per bone on average."), "",
             "| subject | proportions from the S1 S5 S6 S7 mean, mean % | max % |", "|---|---|---|"]
    for k, v in doc["proportions_from_training_mean_percent"].items():
        lines.append(f"| {k} | {v['mean']:.1f} | {v['max']:.1f} |")
    lines += ["", "| oracle | PA-MPJPE, mm |", "|---|---|"]
    lines += [f"| {k} | {v:.2f} |" for k, v in o.items()]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    raise SystemExit(main())
