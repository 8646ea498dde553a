"""``sdm learn-start``: train a dictionary's start camera network from 3D mocap alone.

A thin layer over :func:`sdm_jax.finetune.fit_start`: the protocol's training 3D poses are seen
by random virtual cameras, a small network learns to predict each view's camera from its 2D
joints (:mod:`sdm_jax.start`), and the dictionary is written again with it. ``sdm lift`` /
``sdm eval`` with the output then start every frame from the predicted camera (``--init auto``,
the default, or ``learned``).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from sdm_jax.finetune import START_VIEWS, TEST_SUBJECTS
from sdm_jax.recipes import FINETUNE_RECIPES, PROTOCOLS, VIRTUAL_DISTANCE_M
from sdm_jax.start import FIT_DEFAULTS


def register(subparsers) -> argparse.ArgumentParser:
    subjects = "; ".join(f"{p} {' '.join(r['train_subjects'])}"
                         for p, r in FINETUNE_RECIPES.items())
    dist = "; ".join(f"{p} " + ("orthographic" if v is None else "{:g}-{:g} m".format(*v))
                     for p, v in VIRTUAL_DISTANCE_M.items())
    p = subparsers.add_parser(
        "learn-start", help="train the start camera network of a dictionary from 3D mocap "
                            "(virtual cameras; init=learned)",
        description="Train a small network that predicts each frame's camera from its 2D "
                    "joints, on the protocol's training 3D poses seen by random virtual cameras "
                    "(azimuth over 360 degrees, elevation -15..30, roll -10..10; no dataset "
                    "calibration), and write the dictionary again with it. sdm lift / sdm eval "
                    "with the output start every frame from the predicted camera (--init auto "
                    "or learned) instead of the mean-shape fit.")
    p.add_argument("--protocol", required=True, choices=PROTOCOLS)
    p.add_argument("--data", required=True, type=Path,
                   help="the protocol's 3D file: h36m positions_3d_10hz.npz (or VideoPose3D / "
                        "h5 layout), humaneva data_3d_humaneva15.npz, cmu positions_3d.npz")
    p.add_argument("--dictionary", required=True, type=Path,
                   help="the dictionary the cameras are for (it must record its mean training "
                        "shape, as every learned and shipped one does)")
    p.add_argument("--out", required=True, type=Path, help="output dictionary (.npz)")
    p.add_argument("--subjects", nargs="+", default=None,
                   help=f"training subjects, cmu: splits (default: {subjects})")
    test = "; ".join(f"{p} {' '.join(s)}" for p, s in TEST_SUBJECTS.items())
    p.add_argument("--allow-test-subjects", action="store_true",
                   help=f"allow the protocol's test subjects ({test}), refused by default")
    p.add_argument("--views", type=int, default=START_VIEWS,
                   help=f"virtual views of each training pose (default: {START_VIEWS})")
    p.add_argument("--distance-m", nargs="+", default=None, metavar=("LOW|none", "HIGH"),
                   help="pinhole cameras at a random distance in this range of metres, or "
                        f"'none' for orthographic ones (default: the recipe's, {dist})")
    mirror = "; ".join(f"{p} {'on' if r['mirror'] else 'off'}" for p, r in
                       FINETUNE_RECIPES.items())
    p.add_argument("--mirror", action=argparse.BooleanOptionalAction, default=None,
                   help="each training view shows its pose's mirror image (left and right "
                        f"swapped) with probability 1/2 (default: the recipe's, {mirror})")
    p.add_argument("--max-frames", type=int, default=None,
                   help="at most this many training views, evenly spaced (default: all)")
    p.add_argument("--steps", type=int, default=FIT_DEFAULTS["steps"],
                   help=f"Adam steps (default: {FIT_DEFAULTS['steps']})")
    p.add_argument("--batch-size", type=int, default=FIT_DEFAULTS["batch_size"],
                   help=f"views per step (default: {FIT_DEFAULTS['batch_size']})")
    p.add_argument("--lr", type=float, default=FIT_DEFAULTS["learning_rate"],
                   help=f"peak Adam step, cosine-decayed (default: {FIT_DEFAULTS['learning_rate']:g})")
    p.add_argument("--hidden", type=int, nargs="+", default=list(FIT_DEFAULTS["hidden"]),
                   help="hidden layer widths (default: "
                        f"{' '.join(map(str, FIT_DEFAULTS['hidden']))})")
    p.add_argument("--dropout", type=float, default=FIT_DEFAULTS["dropout"],
                   help="fraction of training views given 1-3 missing joints (default: "
                        f"{FIT_DEFAULTS['dropout']:g})")
    p.add_argument("--seed", type=int, default=FIT_DEFAULTS["seed"],
                   help=f"seed of the cameras, weights and batches (default: {FIT_DEFAULTS['seed']})")
    p.add_argument("--no-depth-order", action="store_true",
                   help="do not train the depth-order network (by default it is trained on the "
                        "same views and stored with the start network; sdm lift / sdm eval then "
                        "flip the bones whose depth it contradicts)")
    p.add_argument("--allow-pickle", action="store_true",
                   help="allow reading pickled files (VideoPose3D / HumanEva); trusted files only")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)
    return p


def run(args) -> int:
    from sdm_jax.cli._common import check_counts_and_data
    from sdm_jax.cli.finetune import parse_distance
    from sdm_jax.dictionary import Dictionary
    from sdm_jax.finetune import fit_start

    check_counts_and_data(args, ("views", "steps", "batch_size", "max_frames"))
    dic = Dictionary.load(args.dictionary)
    distance = "recipe" if args.distance_m is None else parse_distance(args.distance_m)
    print(f"sdm learn-start: {args.protocol}, for {dic!r} ({args.dictionary})")
    out, info = fit_start(
        dic, args.data, protocol=args.protocol, subjects=args.subjects,
        views_per_pose=args.views, distance_m=distance,
        mirror="recipe" if args.mirror is None else args.mirror, max_frames=args.max_frames,
        allow_pickle=args.allow_pickle, allow_test_subjects=args.allow_test_subjects,
        progress=not args.quiet, steps=args.steps, batch_size=args.batch_size,
        learning_rate=args.lr, hidden=tuple(args.hidden), dropout=args.dropout, seed=args.seed,
        depth_order=not args.no_depth_order)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    out.save(args.out)
    cams = ("orthographic" if info["distance_m"] is None
            else "pinhole {:g}-{:g} m".format(*info["distance_m"]))
    print(f"trained on {info['views']} virtual views ({cams}) of {' '.join(info['subjects'])}; "
          f"{args.steps} steps, final loss {info['final_loss']:.4f} ({info['wall_s']:.0f} s)")
    print(f"camera error on the training views (median): "
          f"{info['training_camera_error_deg']:.1f} degrees")
    if "depth_order" in info:
        print(f"depth-order network: bone depth signs right on "
              f"{100 * info['depth_order']['training_sign_accuracy']:.1f} % of the training "
              f"views' bones ({info['depth_order']['wall_s']:.0f} s)")
    nets = "a start camera network" + ("" if args.no_depth_order else
                                        " and a depth-order network")
    print(f"wrote {args.out}: {out!r} with {nets}; sdm lift / sdm eval use "
          f"{'it' if args.no_depth_order else 'them'} by default (--init auto, --depth-order "
          "auto)")
    return 0
