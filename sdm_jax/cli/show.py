"""``sdm show``: draw a poses file written by ``sdm lift`` (a still page or an animation)."""

from __future__ import annotations

import argparse

import numpy as np


def register(subparsers) -> argparse.ArgumentParser:
    """Add ``show`` to an ``argparse`` subparsers object; returns the sub-parser."""
    p = subparsers.add_parser(
        "show", help="draw a lifted-poses file: 2D input beside two novel 3D views",
        description="Draw the 2D input beside the 3D estimate in two novel views (left limbs "
                    "blue, right red, missing joints hollow). A .gif (Pillow) or .mp4 (ffmpeg) "
                    "animates every frame (a video lifted with 'sdm lift --temporal': with the "
                    "paths of the wrists and ankles, --trail); a still picture shows up to "
                    "--max-frames frames.")
    p.add_argument("result", metavar="RESULT", help="poses file written by 'sdm lift'")
    p.add_argument("--out", required=True, help=".png/.pdf/.svg/.jpg, or .gif/.mp4")
    p.add_argument("--frames", default=None,
                   help="frame indices (rows of the file) to draw, e.g. '0,5,9' or '0:40'")
    p.add_argument("--max-frames", type=int, default=6, help="still picture: frames shown")
    p.add_argument("--fps", type=float, default=None,
                   help="animation frame rate (default: the video's --fps recorded by "
                        "'sdm lift --temporal', else 10)")
    p.add_argument("--trail", type=int, default=None,
                   help="animation: paths of the wrists and ankles over the last N frames "
                        "(default: 10 for a file made with 'sdm lift --temporal', else 0)")
    p.set_defaults(func=run)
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


def run(args) -> int:
    """Draw ``args.result`` to ``args.out``. Returns 0."""
    from sdm_jax import io
    from sdm_jax.viz import save_poses_figure

    poses = io.load(args.result)
    frames = _parse_frames(args.frames, poses.num_frames)
    video = poses.metadata.get("temporal") or {}
    fps = args.fps if args.fps is not None else (video.get("fps") or 10.0)
    if not (np.isfinite(fps) and fps > 0):
        raise ValueError(f"--fps must be a positive number, got {fps:g}")
    trail = args.trail if args.trail is not None else (10 if video else 0)
    if trail < 0:
        raise ValueError(f"--trail must be >= 0 frames, got {trail}")
    save_poses_figure(args.out, poses, frames=frames, max_frames=args.max_frames, fps=fps,
                      trail=trail)
    print(f"wrote {args.out}")
    return 0
