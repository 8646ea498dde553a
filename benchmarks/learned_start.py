"""The learned start camera against the mean-shape start on Human3.6M (``init="learned"``).

For each dictionary (the reproduction's 3D-learned one, and any given with ``--dictionary``), a
start network is trained on virtual views of the training subjects' 3D poses
(:func:`sdm_jax.finetune.fit_start`, its defaults: 4 views per pose, pinhole cameras 4-7 m away,
no calibration), then the test frames are lifted from the mean-shape camera, from the predicted
camera and (a diagnostic no test-time method has) from the true camera. Reported: PA-MPJPE and
N-MPJPE action averages, outer iterations per frame, the median camera error of each start,
and the same on the test poses seen by random virtual cameras (cameras no model saw).

    python benchmarks/learned_start.py --data-root ../shared/data          # S9, 2,000 frames
    python benchmarks/learned_start.py --data-root ../shared/data --train-subjects S1 S5 S6 S7 \\
        --test-subjects S8 --stem learned_start_s8                          # the validation run

Settings are chosen on S8 with S1, S5, S6, S7 for training (the second command), never on S9.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from sdm_jax.recipes import TUNED


def _log(msg):
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)


def rows_for(name, dic, data, test, vtest, train_subjects, alpha, beta, fit_options):
    """Train ``dic``'s start network and lift ``test`` (and ``vtest``) from each start."""
    from sdm_jax.camera import camera_angle_deg
    from sdm_jax.finetune import fit_start, to_dictionary_skeleton, true_cameras
    from sdm_jax.lift import learned_cameras, mean_shape, mean_shape_cameras
    from sdm_jax.protocols import evaluate

    t = time.perf_counter()
    ds, info = fit_start(dic, data, protocol="h36m", subjects=train_subjects, **fit_options)
    _log(f"{name}: start network trained on {info['views']} views in "
         f"{time.perf_counter() - t:.0f} s")
    out = []
    for label, ps in (("studio cameras", test), ("virtual cameras", vtest)):
        x2d, gt = to_dictionary_skeleton(ps, ds)
        w = np.ones((len(x2d), x2d.shape[2]))
        truth = true_cameras(gt, ds)
        starts = {"mean shape": ("mean", mean_shape_cameras(x2d, w, mean_shape(ds))),
                  "learned": ("learned", learned_cameras(x2d, w, ds.camera_start)),
                  "true camera": (truth, truth)}
        for start, (init, R) in starts.items():
            t = time.perf_counter()
            r = evaluate(ps, ds, alpha=alpha, beta=beta, init=init,
                         lift_options={"bone_prior": None, "flip_average": False})
            row = {"dictionary": name, "test": label, "start": start,
                   "pa_mpjpe_mm": r["action_average"]["pa_mpjpe_mm"],
                   "n_mpjpe_mm": r["action_average"]["n_mpjpe_mm"],
                   "mean_iterations": r["mean_iterations"],
                   "camera_error_deg": float(np.median(camera_angle_deg(R, truth))),
                   "frames": r["frames"], "wall_s": round(time.perf_counter() - t, 1)}
            out.append(row)
            _log(f"{name}, {label}, {start}: PA {row['pa_mpjpe_mm']:.2f} N "
                 f"{row['n_mpjpe_mm']:.2f} mm, {row['mean_iterations']:.1f} its, camera "
                 f"{row['camera_error_deg']:.1f} deg")
    return out, info


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data-root", type=Path, default=REPO.parent / "shared" / "data")
    ap.add_argument("--cache", type=Path, default=REPO / "benchmarks" / "cache")
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results")
    ap.add_argument("--stem", default="learned_start")
    ap.add_argument("--dictionary", nargs="+", default=[], metavar="NAME=PATH",
                    help="more dictionaries to compare (for example a fine-tuned one)")
    ap.add_argument("--train-subjects", nargs="+", default=None,
                    help="the start network's training subjects (default: the recipe's, S1 S5 "
                         "S6 S7 S8)")
    ap.add_argument("--test-subjects", nargs="+", default=None,
                    help="default: the reproduction's test set (S9)")
    ap.add_argument("--test-frames", type=int, default=2000)
    ap.add_argument("--virtual-test-seed", type=int, default=12345)
    ap.add_argument("--quick", action="store_true",
                    help="a K = 16 dictionary of 40 learning steps, 12 test frames, a 50-step "
                         "start network: checks the plumbing only (stem suffix _quick)")
    args = ap.parse_args(argv)

    import benchmarks.reproduce as rep
    from sdm_jax import Dictionary
    from sdm_jax.protocols import build_virtual

    machine = rep.machine_info()
    s = rep.SETTINGS["h36m"]
    data = args.data_root / s["train_file"]
    K = 16 if args.quick else s["K"]
    D, info, skeleton, desc = rep.training_set("h36m", args.data_root, s["train_every"], False)
    learn = {**rep.LEARN, **s.get("learn", {}), **({"steps": 40} if args.quick else {})}
    fit_options = {"steps": 50} if args.quick else {}
    if args.quick:
        args.test_frames, args.stem = 12, args.stem + "_quick"
    base, _ = rep.learn_or_load("h36m", D, info, skeleton, desc, method="sdm", K=K, Kv=K,
                                learn=learn, cache=args.cache)
    dicts = {"3D-learned (reproduction)": base}
    for spec in args.dictionary:
        name, _, path = spec.partition("=")
        dicts[name] = Dictionary.load(path)
    test = rep.build_set("h36m", args.data_root, stride=1, max_frames=args.test_frames,
                         subjects=args.test_subjects)
    vtest = build_virtual("h36m", data, subjects=args.test_subjects or ["S9"], views_per_pose=1,
                          seed=args.virtual_test_seed, max_frames=test.num_frames)
    alpha, beta = TUNED["h36m"]
    rows, infos = [], {}
    for name, dic in dicts.items():
        r, infos[name] = rows_for(name, dic, data, test, vtest, args.train_subjects, alpha,
                                  beta, fit_options)
        rows += r
    doc = {"command": "python benchmarks/learned_start.py " + " ".join(argv or sys.argv[1:]),
           "date": machine["date"], "commit": machine["git_commit"],
           "machine": f"{machine['cpu_count']}-core {machine['machine']} CPU",
           "alpha": alpha, "beta": beta, "test": f"{test.num_frames} frames of "
           f"{' '.join(args.test_subjects or ['S9'])}", "start_networks": infos, "rows": rows}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / f"{args.stem}.json").write_text(json.dumps(doc, indent=1))
    lines = [f"# Learned start camera, Human3.6M {doc['test']}", "",
             (f"Command: `{doc['command']}`; commit {doc['commit']}, {doc['date']}, "
             f"{doc['machine']}; alpha {alpha:g}, beta {beta:g}. Action averages in mm; "
             "iterations are outer iterations per frame; camera error is the median angle "
             "to the true camera."), "",
             "| dictionary | 2D from | start | PA-MPJPE | N-MPJPE | iterations | camera error |",
             "|---|---|---|---|---|---|---|"]
    lines += [f"| {r['dictionary']} | {r['test']} | {r['start']} | {r['pa_mpjpe_mm']:.1f} | "
              f"{r['n_mpjpe_mm']:.1f} | {r['mean_iterations']:.1f} | "
              f"{r['camera_error_deg']:.1f} deg |" for r in rows]
    (args.out / f"{args.stem}.md").write_text("\n".join(lines) + "\n")
    _log(f"wrote {args.out / args.stem}.json / .md")
    return 0


if __name__ == "__main__":
    sys.exit(main())
