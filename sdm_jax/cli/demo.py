"""``sdm demo``: lift the shipped example sequence, print its error, draw it beside the truth."""

from __future__ import annotations

import time
from importlib import resources

import numpy as np

from sdm_jax.cli._common import add_init, add_solver_weights, hyperparameter_source


def register(subparsers):
    p = subparsers.add_parser(
        "demo", help="lift the shipped example sequence with the shipped default dictionary, "
                     "print its PA-MPJPE and write a picture",
        description="Lift the shipped example (a CMU test walking sequence seen by a camera "
                    "circling the subject) with the shipped default dictionary, print the "
                    "PA-MPJPE against the mocap ground truth and write a picture of the 2D "
                    "input beside the 3D estimate (over the ground truth in grey) in two novel "
                    "views.")
    p.add_argument("--method", choices=("sdm", "sr"), default="sdm",
                   help="solver and shipped dictionary (default: sdm)")
    add_init(p)
    add_solver_weights(p, shipped_only=True)
    p.add_argument("--frames", type=int, default=0,
                   help="only the first N of the 120 frames (default: 0 = all)")
    p.add_argument("--out", default="sdm_demo.png", help="picture to write (default: sdm_demo.png)")
    p.set_defaults(func=run)
    return p


def load_example():
    """``(x2d (F, 2, 15) pixels, ground truth (F, 3, 15) mm, description)`` of the shipped
    example sequence."""
    ref = resources.files("sdm_jax") / "assets" / "example_cmu_walking.npz"
    with resources.as_file(ref) as p, np.load(p, allow_pickle=False) as f:
        return f["x2d"], f["pose3d_camera_m"] * 1000.0, str(f["source"])


def run(args) -> int:
    from sdm_jax.dictionary import Dictionary, resolve_hyperparameters
    from sdm_jax.lift import lift, resolved_init
    from sdm_jax.metrics import pa_mpjpe
    from sdm_jax.viz import _pyplot, figure_lifts

    if args.frames < 0:
        raise ValueError(f"--frames must be >= 0, got {args.frames}")
    x2d, gt, source = load_example()
    if args.frames:
        x2d, gt = x2d[: args.frames], gt[: args.frames]
    d = Dictionary.default(args.method)
    alpha, beta = resolve_hyperparameters(d, args.alpha, args.beta)
    src = hyperparameter_source(d, args.alpha, args.beta)
    print(f"sdm demo: {x2d.shape[0]} frames of {source} (2D from a camera circling the subject)")
    print(f"dictionary: shipped default {d!r}")
    start = resolved_init(args.init, d, args.method)
    init = args.init if start == args.init else f"{args.init} ({start})"
    print(f"solver: method={args.method} init={init} alpha={alpha:g} beta={beta:g} "
          f"(alpha, beta from: {src})", flush=True)
    t0 = time.perf_counter()
    res = lift(x2d, d, alpha=alpha, beta=beta, method=args.method, init=args.init, progress=True)
    wall = time.perf_counter() - t0
    err = np.asarray(pa_mpjpe(res.pose3d_camera, gt))
    print(f"PA-MPJPE {err.mean():.1f} mm (median {np.median(err):.1f}), "
          f"converged {np.mean(res.converged):.0%}, median {np.median(res.iterations):.0f} "
          f"outer iterations, lift {wall:.1f} s (compilation included unless cached)")
    frames = np.linspace(0, x2d.shape[0] - 1, min(x2d.shape[0], 6)).round().astype(int)
    fig = figure_lifts(x2d, res.pose3d_camera, d.skeleton, frames=frames, gt=gt,
                       fit_gt_scale=True,
                       titles=[f"frame {f}, PA-MPJPE {err[f]:.0f} mm" for f in frames])
    plt = _pyplot()
    try:
        fig.savefig(args.out, dpi=90)
    finally:
        plt.close(fig)
    print(f"wrote {args.out}")
    return 0
