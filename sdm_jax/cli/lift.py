"""``sdm lift``: a 2D keypoint file (COCO JSON, npz, npy, csv) -> a 3D poses file."""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path

import numpy as np

from sdm_jax.cli._common import (
    add_bone_prior,
    add_depth_order,
    add_flip_average,
    add_init,
    add_solver_weights,
    applied_bone_prior,
    bone_options,
    bone_weight,
    depth_options,
    flip_options,
    hyperparameter_source,
)
from sdm_jax.lift import DEFAULT_SMOOTHNESS, REFERENCE_FPS

LIFT_EPILOG = """\
input formats (--format, default from the suffix):
  coco  .json  COCO keypoint results: [{"image_id", "category_id", "keypoints": [x,y,v]*17,
               "score"}, ...]; one frame per image_id (first-appearance order), the
               highest-score person per image unless --people all
  npz   .npz   key 'keypoints' (or x2d / positions_2d / poses_2d): (F,P,2), (F,2,P) or
               (F,P,3) with a confidence; optional 'scores' (F,P) and 'frame_ids' (F,)
  npy   .npy   one such array
  csv   .csv   one row per frame: [frame,] x0,y0[,s0], x1,y1[,s1], ... (optional header row;
               a first header name 'frame'/'frame_id'/'image_id' marks an id column)
  P is the dictionary's skeleton (cmu15 for the shipped default, columns in its joint order)
  or 17 (COCO order). NaN or empty = missing joint.

weights: a keypoint with confidence < --min-score is missing (weight 0); the others are
  weighted by their confidence. Frames with fewer than 3 usable joints are skipped with a
  warning. Output (.npz or .json): pose3d (F,P,3) camera frame, pose3d_canonical, rotation
  (F,3,3), residual (F,) weighted RMS reprojection error in input pixels, frame_ids, person,
  joint_names, x2d, weights (see sdm_jax.io).

video (--temporal): the frames are one sequence in time order (COCO: sorted by image_id;
  arrays and csv: file order), lifted jointly by sdm_jax.lift_sequence with a smoothness prior
  on the pose and camera (docs/temporal.md). Skipped frames are left out, so their neighbours
  become adjacent; one person per frame (--people best).
"""


def register(subparsers) -> argparse.ArgumentParser:
    """Add ``lift`` to an ``argparse`` subparsers object; returns the sub-parser."""
    p = subparsers.add_parser(
        "lift", help="lift 2D keypoints from a detector file (COCO JSON, npz, npy, csv) to 3D",
        description="Lift 2D keypoints from a file to 3D poses with an SDM/SR dictionary.",
        epilog=LIFT_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("input", metavar="INPUT", help="keypoint file")
    p.add_argument("--format", choices=("coco", "npz", "npy", "csv"), default=None,
                   help="input format (default: from the suffix)")
    p.add_argument("--dictionary", default=None,
                   help="dictionary .npz (default: the shipped cmu15 dictionary of --method)")
    p.add_argument("--method", choices=("sdm", "sr"), default=None,
                   help="solver (default: sdm if the dictionary has a deformation part, else sr)")
    add_solver_weights(p)
    add_init(p)
    add_bone_prior(p, "each person's frames (--people all: per person id; otherwise all frames)")
    add_depth_order(p)
    add_flip_average(p)
    p.add_argument("--min-score", type=float, default=0.3,
                   help="keypoints with a lower confidence are missing (default 0.3)")
    p.add_argument("--people", choices=("best", "all"), default="best",
                   help="COCO: keep the highest-score person per image, or everyone")
    p.add_argument("--joint-order", choices=("auto", "coco17", "dictionary"), default="auto",
                   help="joint order of array input: auto = 17 joints are COCO unless the "
                        "dictionary itself has 17 (e.g. h36m17)")
    p.add_argument("--max-iter", type=int, default=1000, help="outer iterations (default 1000)")
    p.add_argument("--temporal", type=float, nargs="?", const=DEFAULT_SMOOTHNESS, default=None,
                   metavar="S",
                   help="lift the frames as one video with temporal smoothness S (default when "
                        f"given without a value: {DEFAULT_SMOOTHNESS:g}; 0 = per frame)")
    p.add_argument("--fps", type=float, default=None,
                   help="--temporal: the video's frame rate; S then refers to "
                        f"{REFERENCE_FPS:g} fps (the same S smooths alike at any rate)")
    p.add_argument("--out", default="poses3d.npz", help="output .npz or .json (default "
                                                         "poses3d.npz)")
    p.add_argument("--plot", default=None, help="also write a picture (.png/.pdf/.svg, or an "
                                                "animated .gif/.mp4)")
    p.add_argument("--allow-pickle", action="store_true",
                   help="allow pickled npz/npy input (only for files you trust)")
    p.add_argument("--quiet", action="store_true", help="no progress bar or summary")
    p.set_defaults(func=run)
    return p


def _dictionary(args):
    from sdm_jax.dictionary import Dictionary

    if args.dictionary is None:
        return Dictionary.default(args.method or "sdm"), f"shipped default ({args.method or 'sdm'})"
    return Dictionary.load(args.dictionary), str(args.dictionary)


MAX_WARNINGS = 20


def _report(caught) -> None:
    """Print reader warnings (skipped frames and why) to stderr, at most MAX_WARNINGS."""
    for w in caught[:MAX_WARNINGS]:
        print(f"sdm lift: warning: {w.message}", file=sys.stderr)
    if len(caught) > MAX_WARNINGS:
        print(f"sdm lift: warning: ... and {len(caught) - MAX_WARNINGS} more", file=sys.stderr)


def _joint_order(kp, order: str, d):
    """Apply ``--joint-order`` to array input (COCO JSON is always COCO-17)."""
    import dataclasses

    if order == "auto" or (kp.layout == "coco17" and order == "coco17"):
        return kp
    if order == "coco17":
        if kp.xy.shape[1] != 17:
            raise ValueError(f"--joint-order coco17: the input has {kp.xy.shape[1]} joints, not 17")
        return dataclasses.replace(kp, layout="coco17")
    if kp.source.endswith(".json"):
        raise ValueError("--joint-order dictionary: COCO JSON keypoints are always COCO-17")
    if kp.xy.shape[1] != d.num_joints:
        raise ValueError(f"--joint-order dictionary: the input has {kp.xy.shape[1]} joints, the "
                         f"dictionary ({d.skeleton}) {d.num_joints}")
    return dataclasses.replace(kp, layout=None)


def _time_order(frames, coco: bool):
    """``frames`` in time order: COCO results sorted by ``image_id`` (a file may list images in
    any order), other formats as in the file."""
    import dataclasses

    if not coco:
        return frames
    order = np.argsort(frames.frame_ids, kind="stable")
    return dataclasses.replace(frames, x2d=frames.x2d[order], weights=frames.weights[order],
                               frame_ids=frames.frame_ids[order], person=frames.person[order])


def run(args) -> int:
    """Read ``args.input``, lift, write ``args.out`` (and ``args.plot``). Returns 0."""
    from sdm_jax import io
    from sdm_jax.data.keypoints import guess_format, read_keypoints, to_skeleton
    from sdm_jax.dictionary import resolve_hyperparameters
    from sdm_jax.lift import lift, lift_sequence, uses_depth_order, uses_flip_average

    out = Path(args.out)
    if out.suffix.lower() not in (".npz", ".json"):
        raise ValueError(f"--out must end in .npz or .json, got {args.out!r}")
    if args.temporal is not None:
        if not (np.isfinite(args.temporal) and args.temporal >= 0):
            raise ValueError(f"--temporal must be a number >= 0, got {args.temporal:g}")
        if args.people == "all":
            raise ValueError("--temporal lifts one person's video: use --people best")
        if args.fps is not None and not (np.isfinite(args.fps) and args.fps > 0):
            raise ValueError(f"--fps must be a positive number, got {args.fps:g}")
        if args.bone_prior not in ("auto", "none"):
            raise ValueError("--bone-prior applies to per-frame lifting, not --temporal")
        if args.depth_order == "on":
            raise ValueError("--depth-order on applies to per-frame lifting, not --temporal")
        if args.flip_average == "on":
            raise ValueError("--flip-average on applies to per-frame lifting, not --temporal")
    if args.plot is not None:
        from sdm_jax.viz import ANIMATION_SUFFIXES, STILL_SUFFIXES, animation_writer

        suffix = Path(args.plot).suffix.lower()
        if suffix in ANIMATION_SUFFIXES:
            animation_writer(suffix, 10.0)  # fail before the lift, not after it
        elif suffix not in STILL_SUFFIXES:
            raise ValueError(f"--plot must end in one of {STILL_SUFFIXES + ANIMATION_SUFFIXES}")
    d, dname = _dictionary(args)
    method = args.method or d.method
    if d.skeleton not in ("cmu15", "h36m17", "humaneva15"):
        raise ValueError(f"dictionary skeleton {d.skeleton!r}: COCO keypoints can be mapped onto "
                         "cmu15, h36m17 or humaneva15 only")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            kp = read_keypoints(args.input, fmt=args.format, num_joints=d.num_joints,
                                people=args.people, allow_pickle=args.allow_pickle)
            kp = _joint_order(kp, args.joint_order, d)
            frames = to_skeleton(kp, d.skeleton, min_score=args.min_score)
        finally:
            _report(caught)
    alpha, beta = resolve_hyperparameters(d, args.alpha, args.beta)
    kw = {"alpha": alpha, "beta": beta, "method": method, "init": args.init,
          "max_iter": args.max_iter, "progress": not args.quiet}
    t0 = time.perf_counter()
    if args.temporal is None:
        bones = bone_options(args)
        if args.bone_prior == "sequence" and args.people == "all":
            bones["bone_groups"] = frames.person
        res = lift(frames.x2d, d, weights=frames.weights, **kw, **bones, **depth_options(args),
                   **flip_options(args))
    else:
        coco = (args.format or guess_format(args.input)) == "coco"
        frames = _time_order(frames, coco)
        res = lift_sequence(frames.x2d, d, weights=frames.weights, smoothness=args.temporal,
                            fps=args.fps, **kw)
    wall = time.perf_counter() - t0
    meta = {"input": str(args.input), "input_layout": kp.layout or d.skeleton,
            "dictionary": dname, "init": args.init, "min_score": args.min_score,
            "people": args.people,
            "hyperparameters_source": hyperparameter_source(d, args.alpha, args.beta),
            "skipped": [list(s) for s in frames.skipped]}
    prior = None if args.temporal is not None else applied_bone_prior(args, d, method)
    if prior is not None:
        meta["bone_prior"] = {"prior": prior, "weight": bone_weight(args)}
    meta["depth_order_applied"] = args.temporal is None and uses_depth_order(
        d, method, depth_options(args).get("depth_order", "auto"))
    meta["flip_average_applied"] = args.temporal is None and uses_flip_average(
        d, method, flip_options(args).get("flip_average", "auto"))
    if args.temporal is not None:
        meta["temporal"] = {"smoothness": args.temporal, "fps": args.fps}
    poses = io.from_lift(frames, res, method=method, alpha=alpha, beta=beta, metadata=meta)
    io.save(out, poses)
    if not args.quiet:
        print(f"sdm lift: {poses.num_frames} frame(s) from {args.input} "
              f"({len(frames.skipped)} skipped), {d!r}, method={method} init={args.init} "
              f"alpha={alpha:g} beta={beta:g}"
              + ("" if args.temporal is None else f" temporal={args.temporal:g}")
              + ("" if prior is None else f", bone prior {prior} (weight {bone_weight(args):g})")
              + (", depth order judged" if meta["depth_order_applied"] else "")
              + (", averaged with the mirror image" if meta["flip_average_applied"] else "")
              + ": "
              f"median residual {np.median(poses.residual):.2f} px, converged "
              f"{poses.converged.mean():.0%}, {wall:.1f} s")
        print(f"wrote {out}")
    if args.plot is not None:
        from sdm_jax.viz import save_poses_figure

        video = args.temporal is not None   # an animation at the video's rate, with trails
        save_poses_figure(args.plot, poses, fps=(args.fps or 10.0) if video else 10.0,
                          trail=10 if video else 0)
        if not args.quiet:
            print(f"wrote {args.plot}")
    return 0
