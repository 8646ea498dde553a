"""The ``sdm`` command line: a thin layer over the public API.

Subcommands: ``demo`` (the README's main job), ``lift``, ``eval``, ``learn``, ``show``, ``tune``
(each appears when its module is installed; see ``sdm --help``).
"""

from __future__ import annotations

import argparse
import sys
import time
from importlib import resources

import numpy as np


def _example_path():
    return resources.files("sdm_jax") / "assets" / "example_cmu_walking.npz"


def run_demo(args) -> int:
    from sdm_jax import Dictionary, lift
    from sdm_jax.metrics import pa_mpjpe
    from sdm_jax.viz import figure_lifts

    with resources.as_file(_example_path()) as p, np.load(p, allow_pickle=False) as f:
        x2d, gt, source = f["x2d"], f["pose3d_camera_m"] * 1000.0, str(f["source"])
    if args.frames:
        x2d, gt = x2d[: args.frames], gt[: args.frames]
    d = Dictionary.default(args.method)
    print(f"sdm demo: {x2d.shape[0]} frames of {source} (2D from a camera circling the subject)")
    print(f"dictionary: shipped default {d!r}")
    t0 = time.perf_counter()
    res = lift(x2d, d, alpha=args.alpha, beta=args.beta, method=args.method, init=args.init,
               progress=True)
    wall = time.perf_counter() - t0
    err = np.asarray(pa_mpjpe(res.pose3d_camera, gt))
    print(f"method={args.method} init={args.init} alpha={args.alpha} beta={args.beta}: "
          f"PA-MPJPE {err.mean():.1f} mm (median {np.median(err):.1f}), "
          f"converged {res.converged.mean():.0%}, median {np.median(res.iterations):.0f} "
          f"iterations, {wall:.1f} s ({x2d.shape[0] / wall:.0f} frames/s incl. compilation)")
    fig = figure_lifts(x2d, res.pose3d_camera, d.skeleton)
    fig.savefig(args.out, dpi=90)
    print(f"wrote {args.out}")
    return 0


def _add_demo(sub):
    p = sub.add_parser("demo", help="lift the shipped example sequence with the shipped default "
                                    "dictionary, print a summary and write a picture")
    p.add_argument("--method", choices=("sdm", "sr"), default="sdm")
    p.add_argument("--init", choices=("multistart", "mean", "auto", "identity", "convex"),
                   default="multistart",
                   help="starting cameras (default: 8 yaw starts; mean = fitted to the mean shape; "
                        "identity = the paper's 'Ours')")
    p.add_argument("--alpha", type=float, default=0.1)
    p.add_argument("--beta", type=float, default=10.0)
    p.add_argument("--frames", type=int, default=0, help="only the first N frames (0 = all)")
    p.add_argument("--out", default="sdm_demo.png", help="picture to write (PNG)")
    p.set_defaults(func=run_demo)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="sdm", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    _add_demo(sub)
    from sdm_jax import _cli_learn, _cli_lift, _cli_tune, protocols

    _cli_lift.add_lift_parser(sub)
    _cli_lift.add_show_parser(sub)
    protocols.add_eval_parser(sub)
    _cli_learn.add_learn_parser(sub)
    _cli_tune.add_tune_parser(sub)
    return parser


def _compilation_cache():
    """Keep XLA programs between runs (``$SDM_JAX_CACHE``, default ``~/.cache/sdm_jax/xla``;
    ``SDM_JAX_CACHE=off`` disables it). A command compiles several programs of about 8 s each;
    measured here, ``sdm demo --frames 40`` took 28.3 s cold and 11.6 s with the cache. Left
    alone when the caller has already configured JAX's own cache."""
    import os

    import jax

    where = os.environ.get("SDM_JAX_CACHE", os.path.join(
        os.environ.get("XDG_CACHE_HOME", os.path.expanduser("~/.cache")), "sdm_jax", "xla"))
    if where.lower() in ("off", "0", "none", "") or jax.config.jax_compilation_cache_dir:
        return
    try:
        os.makedirs(where, exist_ok=True)
    except OSError:
        return  # read-only home: run without the cache
    jax.config.update("jax_compilation_cache_dir", where)


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    _compilation_cache()
    try:
        return int(args.func(args) or 0)
    except (ValueError, FileNotFoundError) as exc:
        print(f"sdm {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
