"""``sdm eval``: lift a paper protocol's test 2D and score it (PA-MPJPE / N-MPJPE / MPJPE, mm)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from sdm_jax.cli._common import (
    add_bone_prior,
    add_depth_order,
    add_flip_average,
    add_init,
    add_solver_weights,
    bone_options,
    bone_weight,
    depth_options,
    flip_options,
)

PROTOCOLS = ("h36m", "humaneva", "cmu")
METHODS = ("sdm", "sr", "convex", "pmp")


def register(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "eval", help="evaluate a dictionary on a paper protocol (H3.6M, HumanEva-I, CMU)",
        description="Lift a protocol's test 2D and report PA-MPJPE / N-MPJPE / MPJPE in mm, per "
                    "action and their average (the paper's 'Average'); see "
                    "sdm_jax.protocols for how each test set is built.")
    p.add_argument("--protocol", required=True, choices=PROTOCOLS)
    p.add_argument("--data", required=True, type=Path,
                   help="3D file: positions_3d_10hz.npz (or VideoPose3D / h5 layout), "
                        "data_3d_humaneva15.npz, or cmu positions_3d.npz")
    p.add_argument("--cameras", type=Path, default=None,
                   help="h36m: cameras.h5 (default: next to --data)")
    p.add_argument("--views", nargs="+", default=None,
                   help="h36m: cameras to use, 1..4 or ids (default: all four)")
    p.add_argument("--data2d", type=Path, default=None,
                   help="humaneva: 2D file (default: data_2d_humaneva15_gt.npz next to --data)")
    p.add_argument("--camera", type=int, default=0,
                   help="humaneva: 0/1/2 = C1/C2/C3 (default: 0)")
    p.add_argument("--subjects", nargs="+", default=None,
                   help="h36m: default S9 (+S11 if the file has it); humaneva: default "
                        "Validate/S1 Validate/S2 Validate/S3")
    p.add_argument("--actions", nargs="+", default=None,
                   help="restrict to these actions (default: all of the protocol's)")
    p.add_argument("--split", default="test", help="cmu: split (default: test)")
    p.add_argument("--noise-std", type=float, default=0.0,
                   help="cmu: Gaussian 2D noise std in mm (default: 0)")
    p.add_argument("--seed", type=int, default=0, help="cmu: noise seed (default: 0)")
    p.add_argument("--dictionary", type=Path, default=None,
                   help="dictionary .npz (default: the shipped cmu15 dictionary, sdm for "
                        "--method sdm, else sr; converted to the protocol's joints)")
    p.add_argument("--method", default="sdm", choices=METHODS,
                   help="solver (default: sdm); convex and pmp use the dictionary's Bu only, "
                        "convex with lambda = alpha")
    add_solver_weights(p)
    add_init(p)
    add_bone_prior(p, "each sequence (h36m and humaneva: subject and action; cmu: one take)")
    add_depth_order(p)
    add_flip_average(p)
    p.add_argument("--max-iter", type=int, default=None,
                   help="outer iterations (default: lift's, 1000)")
    p.add_argument("--tol", type=float, default=None,
                   help="relative objective tolerance (default: lift's, 1e-6)")
    p.add_argument("--stride", type=int, default=1,
                   help="keep every n-th frame per sequence (default: 1)")
    p.add_argument("--max-frames", type=int, default=None,
                   help="then at most this many frames, evenly spaced over the set (the "
                        "reproduction's Human3.6M test set is S9 with --max-frames 2000; "
                        "default: all)")
    p.add_argument("--allow-pickle", action="store_true",
                   help="allow reading pickled files (VideoPose3D / HumanEva); trusted files only")
    p.add_argument("--out", type=Path, default=None, help="write the results as JSON here")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)
    return p


def build_options(args) -> dict:
    """The :func:`sdm_jax.protocols.build_protocol` keyword arguments of parsed flags."""
    if args.protocol == "h36m":
        build = {"cameras": args.cameras, "subjects": args.subjects, "actions": args.actions,
                 "views": args.views, "allow_pickle": args.allow_pickle}
    elif args.protocol == "humaneva":
        build = {"data2d": args.data2d, "camera": args.camera, "allow_pickle": args.allow_pickle}
        if args.subjects is not None:
            build["subjects"] = args.subjects
        if args.actions is not None:
            build["actions"] = args.actions
    else:
        build = {"split": args.split, "actions": args.actions, "noise_std": args.noise_std,
                 "seed": args.seed}
    return {"data": args.data, "stride": args.stride, "max_frames": args.max_frames, **build}


def run(args) -> int:
    from sdm_jax.dictionary import Dictionary
    from sdm_jax.lift import resolved_init
    from sdm_jax.protocols import evaluate, format_table

    dictionary = (Dictionary.load(args.dictionary) if args.dictionary is not None
                  else Dictionary.default("sdm" if args.method == "sdm" else "sr"))
    lift_options = {k: v for k, v in (("max_iter", args.max_iter), ("tol", args.tol))
                    if v is not None}
    lift_options.update(bone_options(args) | depth_options(args) | flip_options(args))
    result = evaluate(args.protocol, dictionary, args.method, args.alpha, args.beta, args.init,
                      progress=not args.no_progress, lift_options=lift_options,
                      **build_options(args))
    s = result["settings"]
    start = resolved_init(args.init, dictionary, args.method)
    init = args.init if start == args.init else f"{args.init} ({start})"
    print(f"sdm eval: {args.protocol}, {result['frames']} frames, {dictionary!r}, "
          f"method={args.method} init={init} alpha={s['alpha']:g} beta={s['beta']:g} "
          f"({s['hyperparameters_source']})"
          + ("" if s["bone_prior_applied"] is None
             else f", bone prior {s['bone_prior_applied']} (weight {bone_weight(args):g})")
          + (", depth order judged" if s["depth_order_applied"] else "")
          + (", averaged with the mirror image" if s["flip_average_applied"] else ""))
    print(format_table(result))
    print(f"{result['frames']} frames, {result['wall_time_s']:.1f} s")
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=1))
        print(f"wrote {args.out}")
    return 0
