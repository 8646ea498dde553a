"""A mixture of SDM dictionaries, one per pose cluster, on the Human3.6M validation subject.

    python benchmarks/mixture.py --data-root ../shared/data [--clusters 4 2 8] [--finetune
        [--finetuned-single FILE] [--start]] [--val-frames 2000] [--work DIR]

The training poses (S1 S5 S6 S7, every frame) are normalised as ``sdm learn`` does and split
into ``C`` clusters by k-means (k-means++ start, seed 0, 30 Lloyd iterations, on the
normalised 51-vectors). One dictionary is learned per cluster with ``sdm learn``'s Human3.6M
recipe (its mean shape and bone proportions are the cluster's), and one on all the poses (the
control). Every S8 frame (``--val-frames``, evenly spaced, the four studio cameras) is lifted by
each dictionary from its mean-shape start, and the lift with the lowest objective is kept;
"oracle" keeps the lowest error instead (what a perfect choice would give). Two pipelines:
the solver alone (``bone_prior=None, flip_average=False``) and the test-time steps of the
recipe (``bone_prior="auto", flip_average=True``). With ``--finetune`` the control and the
``C = --clusters[0]`` dictionaries are also fine-tuned (``sdm finetune``'s Human3.6M recipe,
virtual cameras; each cluster's on the views of its own poses, a view going to the cluster
nearest its pose in the canonical frame) and compared the same way: 10-16 minutes of
fine-tuning per dictionary on 2 cores (``--finetuned-single`` gives the control's). With
``--start`` those fine-tuned dictionaries also get a start network and a depth judge
(:func:`sdm_jax.finetune.fit_start`, as ``sdm learn-start``; about 30 s each) and are compared
with ``sdm eval``'s test-time steps, from the learned and from the mean-shape start. Every row
also reports the dictionary of the cluster nearest each frame's true pose (what a perfect
2D classifier of clusters would choose). S9 is never read. Results:
``benchmarks/results/mixture.{json,md}``.
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

RESULTS = Path(__file__).resolve().parent / "results"
REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))   # `python benchmarks/mixture.py` from a checkout
# found through the line above when run as a file
from benchmarks import _report

TRAIN = ("S1", "S5", "S6", "S7")
PIPELINES = {"solver alone": {"bone_prior": None, "flip_average": False},
             "bone prior + flip average": {"bone_prior": "auto", "flip_average": True}}
#: with --start: every dictionary has its start network and depth judge (``fit_start``), and
#: the lift runs with the recipe's test-time steps, as ``sdm eval`` does
START_PIPELINES = {"learned start, judge, bone prior, flip average": {"init": "auto",
                                                                      "flip_average": True},
                   "mean-shape start, judge, bone prior, flip average": {"init": "mean",
                                                                         "flip_average": True}}


def kmeans(X, C: int, seed: int = 0, iters: int = 30):
    """``(labels (N,), centres (C, d))`` of Lloyd's k-means on ``X`` ``(N, d)`` from a
    k-means++ start."""
    rng = np.random.default_rng(seed)
    centres = [X[rng.integers(len(X))]]
    for _ in range(1, C):
        d2 = np.min([((X - c) ** 2).sum(1) for c in centres], axis=0)
        centres.append(X[rng.choice(len(X), p=d2 / d2.sum())])
    centres = np.array(centres)
    for _ in range(iters):
        labels = nearest(X, centres)
        centres = np.array([X[labels == c].mean(0) if np.any(labels == c) else centres[c]
                            for c in range(C)])
    return labels, centres


def nearest(X, centres, chunk: int = 20000):
    """``(N,)`` index of the nearest centre of each row of ``X``."""
    return np.concatenate([np.argmin(((X[i:i + chunk, None] - centres[None]) ** 2).sum(-1), 1)
                           for i in range(0, len(X), chunk)])


def learn(poses, skeleton, recipe, alpha, beta, steps=None, K=None):
    from sdm_jax.learn import learn_dictionary, prepare_training_poses

    D, info = prepare_training_poses(poses, skeleton=skeleton)
    d, _ = learn_dictionary(D, K=K or recipe["K"], Kv=K or recipe["Kv"], gamma=recipe["gamma"],
                            eta=recipe["eta"], method="sdm", steps=steps or recipe["steps"],
                            batch_size=recipe["batch_size"], seed=recipe["seed"],
                            learning_rate=recipe["learning_rate"], progress=False,
                            skeleton=skeleton, metadata={"normalisation": info})
    return d.with_hyperparameters(alpha, beta, source="sdm learn's Human3.6M recipe")


def lift_all(ps, dictionaries, pipeline):
    """``(objective (C, F), PA-MPJPE mm (C, F))`` of every dictionary on ``ps``."""
    from sdm_jax import lift
    from sdm_jax.metrics import pa_mpjpe

    objs, errs = [], []
    for d in dictionaries:
        res = lift(ps.x2d, d, **{"init": "mean", **pipeline})
        objs.append(res.objective)
        errs.append(np.asarray(pa_mpjpe(res.pose3d_camera, ps.gt3d)))
    return np.array(objs), np.array(errs)


def summary(err, actions) -> dict:
    from sdm_jax.metrics import per_action

    act = per_action(err, actions)
    return {"action_average": float(np.mean(list(act.values()))),
            "frame_mean": float(np.mean(err))}


def compare(ps, single, mixtures: dict, label: str, truth: dict,
            pipelines: dict = PIPELINES) -> list[dict]:
    """Rows of the table; ``truth[C]`` ``(F,)``: the cluster nearest each validation frame's
    true pose (the choice a perfect 2D classifier of clusters would make)."""
    rows = []
    for name, pipeline in pipelines.items():
        _, e0 = lift_all(ps, [single], pipeline)
        rows.append({"dictionaries": f"one ({label})", "pipeline": name,
                     "chosen": summary(e0[0], ps.actions)})
        for C, ds in mixtures.items():
            obj, err = lift_all(ps, ds, pipeline)
            pick, n = obj.argmin(0), np.arange(err.shape[1])
            rows.append({"dictionaries": f"{C} clusters ({label})", "pipeline": name,
                         "chosen": summary(err[pick, n], ps.actions),
                         "true_cluster": summary(err[truth[C], n], ps.actions),
                         "oracle": summary(err.min(0), ps.actions),
                         "picks_true_cluster": float(np.mean(pick == truth[C])),
                         "picked": np.bincount(pick, minlength=C).tolist()})
            print(rows[-1], flush=True)
    return rows


def markdown(res: dict) -> str:
    lines = [*_report.heading("A mixture of dictionaries per pose cluster (Human3.6M "
                              "validation)", res),
             res["setting"], "",
             ("| dictionaries | pipeline | lowest objective kept | true pose's cluster | oracle "
              "| frames per cluster (kept lift) | kept from the true cluster |"),
             "|---|---|---|---|---|---|---|"]
    for r in res["rows"]:
        f = lambda s: f"{s['action_average']:.2f} ({s['frame_mean']:.2f})"
        cells = [f(r[k]) if k in r else "-" for k in ("chosen", "true_cluster", "oracle")]
        picked = " / ".join(map(str, r["picked"])) if "picked" in r else "-"
        share = f"{100 * r['picks_true_cluster']:.1f} %" if "picks_true_cluster" in r else "-"
        lines.append(f"| {r['dictionaries']} | {r['pipeline']} | {' | '.join(cells)} | "
                     f"{picked} | {share} |")
    lines += ["", ("PA-MPJPE action average, frame mean in brackets, mm. \"True pose's "
                   "cluster\": each frame lifted by the dictionary of the cluster nearest its "
                   "ground-truth pose, what a perfect 2D classifier of clusters would choose; "
                   "\"oracle\": the lowest error of the lifts. Cluster sizes (training poses): "
                   f"{res['cluster_sizes']}."), ""]
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data-root", type=Path, required=True)
    ap.add_argument("--clusters", type=int, nargs="+", default=[4, 2, 8])
    ap.add_argument("--val-frames", type=int, default=2000)
    ap.add_argument("--finetune", action="store_true")
    ap.add_argument("--learn-steps", type=int, default=None,
                    help="Adam steps of the 3D learning (default: the recipe's)")
    ap.add_argument("--K", type=int, default=None, help="atoms per part (default: the recipe's)")
    ap.add_argument("--finetune-steps", type=int, default=None,
                    help="fine-tuning steps (default: the recipe's)")
    ap.add_argument("--finetuned-single", type=Path, default=None,
                    help="the control fine-tuned already (`sdm finetune --subjects S1 S5 S6 S7` "
                         "from `sdm learn --subjects S1 S5 S6 S7`), instead of fine-tuning it")
    ap.add_argument("--start", action="store_true",
                    help="with --finetune: give the fine-tuned control and the clusters' "
                         "dictionaries a start network and a depth judge (sdm learn-start's "
                         "fit_start) and compare them with the test-time steps of sdm eval")
    ap.add_argument("--start-steps", type=int, default=None,
                    help="Adam steps of those networks (default: fit_start's)")
    ap.add_argument("--start-views", type=int, default=None,
                    help="at most this many training views for them (default: all)")
    ap.add_argument("--work", type=Path, default=Path("/tmp/sdm_mixture"),
                    help="fine-tuned dictionaries and their start networks are kept here and "
                         "reused (delete them after changing --finetune-steps or --start-*)")
    ap.add_argument("--out", type=Path, default=RESULTS / "mixture.json")
    args = ap.parse_args(argv)
    if args.start and not args.finetune:
        ap.error("--start needs --finetune")

    from sdm_jax import Dictionary, protocols
    from sdm_jax.finetune import finetune, fit_start
    from sdm_jax.learn import prepare_training_poses
    from sdm_jax.recipes import FINETUNE_RECIPES, load_training_poses, recipe, tuned_hyperparameters

    H = args.data_root / "h36m"
    data = H / "positions_3d_10hz.npz"
    r = recipe("h36m")
    alpha, beta = tuned_hyperparameters("h36m", "sdm")
    poses, skeleton, desc = load_training_poses("h36m", str(data), subjects=list(TRAIN),
                                                every=r["every"])
    D_all, info_all = prepare_training_poses(poses, skeleton=skeleton)
    X = np.asarray(D_all, np.float64).reshape(len(D_all), -1)
    ps = protocols.build_protocol("h36m", data=str(data), cameras=str(H / "cameras.h5"),
                                  subjects=["S8"], max_frames=args.val_frames)
    t0 = time.time()
    single = learn(poses, skeleton, r, alpha, beta, args.learn_steps, args.K)
    # the validation frames' true poses in the training poses' frame, for the true-cluster row
    Dval, _ = prepare_training_poses(ps.gt3d, reference=np.asarray(info_all["mean_shape"]),
                                     skeleton=skeleton)
    Xval = np.asarray(Dval, np.float64).reshape(len(Dval), -1)
    clusters, mixtures, truth = {}, {}, {}
    for C in args.clusters:
        labels, centres = kmeans(X, C)
        clusters[C] = (labels, centres)
        truth[C] = nearest(Xval, centres)
        mixtures[C] = [learn(poses[labels == c], skeleton, r, alpha, beta, args.learn_steps,
                             args.K) for c in range(C)]
    rows = compare(ps, single, mixtures, "3D-learned", truth)
    if args.finetune:
        C = args.clusters[0]
        args.work.mkdir(parents=True, exist_ok=True)
        views = protocols.build_virtual("h36m", str(data), subjects=list(TRAIN), seed=0,
                                        distance_m=FINETUNE_RECIPES["h36m"]["distance_m"])
        Dv, _ = prepare_training_poses(views.gt3d, reference=np.asarray(info_all["mean_shape"]),
                                       skeleton=skeleton)
        vlab = nearest(np.asarray(Dv, np.float64).reshape(len(Dv), -1), clusters[C][1])
        tuned = []
        for name, d, sel in [("single", single, np.arange(views.num_frames))] + [
                (f"c{C}_{c}", mixtures[C][c], np.flatnonzero(vlab == c)) for c in range(C)]:
            path = args.work / f"{name}_ft.npz"
            if name == "single" and args.finetuned_single is not None:
                path = args.finetuned_single
            elif not path.exists():
                ft, _ = finetune(d, views.take(sel), validation=0.1, steps=args.finetune_steps,
                                 progress=False)
                ft.save(path)
            tuned.append(Dictionary.load(path))
        rows += compare(ps, tuned[0], {C: tuned[1:]}, "fine-tuned", truth)
        if args.start:
            fit = {k: v for k, v in (("steps", args.start_steps),
                                     ("max_frames", args.start_views)) if v is not None}
            started = []
            for path in [args.finetuned_single or args.work / "single_ft.npz"] + [
                    args.work / f"c{C}_{c}_ft.npz" for c in range(C)]:
                out = args.work / f"{Path(path).stem}_start.npz"
                if not out.exists():
                    d, _ = fit_start(Dictionary.load(path), str(data), protocol="h36m",
                                     subjects=list(TRAIN), **fit)
                    d.save(out)
                started.append(Dictionary.load(out))
            rows += compare(ps, started[0], {C: started[1:]}, "fine-tuned, start and judge",
                            truth, START_PIPELINES)
    doc = {"command": " ".join(["python benchmarks/mixture.py", *(argv or sys.argv[1:])]),
           "hardware": f"{os.cpu_count()}-core {platform.machine()} CPU",
           "date": datetime.date.today().isoformat(),
           "setting": (f"Training: {desc}. Validation: {ps.num_frames} S8 frames, studio "
                       "cameras, ground-truth 2D, mean-shape start of each dictionary unless "
                       "the pipeline says otherwise, alpha "
                       f"{alpha:g}, beta {beta:g}. {time.time() - t0:.0f} s."),
           "cluster_sizes": {C: np.bincount(lab, minlength=C).tolist()
                             for C, (lab, _) in clusters.items()},
           "rows": rows}
    _report.write(doc, args.out, markdown)
    return 0


if __name__ == "__main__":
    sys.exit(main())
