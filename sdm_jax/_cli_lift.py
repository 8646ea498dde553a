"""``sdm lift`` (2D keypoint file -> 3D poses file) and ``sdm show`` (poses file -> picture).

The CLI owner wires :func:`add_lift_parser` and :func:`add_show_parser` into ``sdm_jax.cli``;
each sets ``func`` to :func:`run_lift` / :func:`run_show`, which return an exit status and raise
``ValueError`` / ``FileNotFoundError`` for bad input (``sdm_jax.cli.main`` prints those).
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path

import numpy as np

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
"""


def add_lift_parser(subparsers) -> argparse.ArgumentParser:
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
    p.add_argument("--alpha", type=float, default=0.1, help="l1 weight (default 0.1)")
    p.add_argument("--beta", type=float, default=10.0, help="ridge weight, beta/2 (default 10)")
    p.add_argument("--init", choices=("multistart", "mean", "auto", "identity", "convex"),
                   default="multistart",
                   help="starting cameras (default: multistart, several yaw starts, the lowest "
                        "objective kept; mean = the camera fitted to the dictionary's mean "
                        "shape, one solve, within about 2 mm of multistart; identity = the "
                        "paper's 'Ours')")
    p.add_argument("--min-score", type=float, default=0.3,
                   help="keypoints with a lower confidence are missing (default 0.3)")
    p.add_argument("--people", choices=("best", "all"), default="best",
                   help="COCO: keep the highest-score person per image, or everyone")
    p.add_argument("--joint-order", choices=("auto", "coco17", "dictionary"), default="auto",
                   help="joint order of array input: auto = 17 joints are COCO unless the "
                        "dictionary itself has 17 (e.g. h36m17)")
    p.add_argument("--max-iter", type=int, default=1000, help="outer iterations (default 1000)")
    p.add_argument("--out", default="poses3d.npz", help="output .npz or .json (default "
                                                         "poses3d.npz)")
    p.add_argument("--plot", default=None, help="also write a picture (.png/.pdf/.svg, or an "
                                                "animated .gif/.mp4)")
    p.add_argument("--allow-pickle", action="store_true",
                   help="allow pickled npz/npy input (only for files you trust)")
    p.add_argument("--quiet", action="store_true", help="no progress bar or summary")
    p.set_defaults(func=run_lift)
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


def run_lift(args) -> int:
    """Read ``args.input``, lift, write ``args.out`` (and ``args.plot``). Returns 0."""
    from sdm_jax import io
    from sdm_jax.data.keypoints import read_keypoints, to_skeleton
    from sdm_jax.lift import lift

    out = Path(args.out)
    if out.suffix.lower() not in (".npz", ".json"):
        raise ValueError(f"--out must end in .npz or .json, got {args.out!r}")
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
    t0 = time.perf_counter()
    res = lift(frames.x2d, d, alpha=args.alpha, beta=args.beta, method=method, init=args.init,
               weights=frames.weights, max_iter=args.max_iter, progress=not args.quiet)
    wall = time.perf_counter() - t0
    meta = {"input": str(args.input), "input_layout": kp.layout or d.skeleton,
            "dictionary": dname, "init": args.init, "min_score": args.min_score,
            "people": args.people,
            "skipped": [list(s) for s in frames.skipped]}
    poses = io.from_lift(frames, res, method=method, alpha=args.alpha, beta=args.beta,
                         metadata=meta)
    io.save(out, poses)
    if not args.quiet:
        print(f"sdm lift: {poses.num_frames} frame(s) from {args.input} "
              f"({len(frames.skipped)} skipped), {d!r}, method={method}: "
              f"median residual {np.median(poses.residual):.2f} px, converged "
              f"{poses.converged.mean():.0%}, {wall:.1f} s")
        print(f"wrote {out}")
    if args.plot is not None:
        from sdm_jax.viz import save_poses_figure

        save_poses_figure(args.plot, poses)
        if not args.quiet:
            print(f"wrote {args.plot}")
    return 0


def add_show_parser(subparsers) -> argparse.ArgumentParser:
    """Add ``show`` to an ``argparse`` subparsers object; returns the sub-parser."""
    p = subparsers.add_parser(
        "show", help="draw a lifted-poses file: 2D input beside two novel 3D views",
        description="Draw the 2D input beside the 3D estimate in two novel views (left limbs "
                    "blue, right red, missing joints hollow). A .gif (Pillow) or .mp4 (ffmpeg) "
                    "animates every frame; a still picture shows up to --max-frames frames.")
    p.add_argument("result", metavar="RESULT", help="poses file written by 'sdm lift'")
    p.add_argument("--out", required=True, help=".png/.pdf/.svg/.jpg, or .gif/.mp4")
    p.add_argument("--frames", default=None,
                   help="frame indices (rows of the file) to draw, e.g. '0,5,9' or '0:40'")
    p.add_argument("--max-frames", type=int, default=6, help="still picture: frames shown")
    p.add_argument("--fps", type=float, default=10.0, help="animation frame rate")
    p.set_defaults(func=run_show)
    return p


def _parse_frames(text, F: int):
    if text is None:
        return None
    try:
        if ":" in text:
            parts = [int(v) if v else None for v in text.split(":")]
            idx = np.arange(F)[slice(*parts)]
        else:
            idx = np.array([int(v) for v in text.split(",") if v.strip()])
    except ValueError:
        raise ValueError(f"--frames: expected 'i,j,k' or 'start:stop[:step]', "
                         f"got {text!r}") from None
    if idx.size == 0 or idx.min() < -F or idx.max() >= F:
        raise ValueError(f"--frames {text!r}: the file has {F} frames (0..{F - 1})")
    return idx % F


def run_show(args) -> int:
    """Draw ``args.result`` to ``args.out``. Returns 0."""
    from sdm_jax import io
    from sdm_jax.viz import save_poses_figure

    poses = io.load(args.result)
    frames = _parse_frames(args.frames, poses.num_frames)
    save_poses_figure(args.out, poses, frames=frames, max_frames=args.max_frames, fps=args.fps)
    print(f"wrote {args.out}")
    return 0
