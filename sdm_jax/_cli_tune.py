"""``sdm tune``: learn (alpha, beta) by gradient descent through the solver, against a grid.

The CLI owner wires :func:`add_tune_parser` into ``sdm_jax.cli`` (``args.func`` is
:func:`run_tune`). Validation frames come from the CMU train split, test frames from the test
split, both under the paper's orbiting orthographic camera.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path


def _default_cmu() -> str | None:
    env = os.environ.get("SDM_SHARED")
    for base in ([Path(env)] if env else []) + [Path.cwd().parent / "shared",
                                                 Path(__file__).resolve().parents[2] / "shared"]:
        cand = base / "data" / "cmu" / "positions_3d.npz"
        if cand.is_file():
            return str(cand)
    return None


def _floats(text: str) -> list[float]:
    try:
        vals = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from None
    if not vals:
        raise argparse.ArgumentTypeError("expected at least one number")
    return vals


def add_tune_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``sdm tune`` on an ``argparse`` subparsers object."""
    p = subparsers.add_parser(
        "tune", help="learn alpha and beta by gradient descent through the solver (implicit "
                     "differentiation) and compare with a grid search, on CMU data")
    p.add_argument("--data", default=None,
                   help="CMU positions_3d.npz (default: $SDM_SHARED or ../shared/data/cmu/)")
    p.add_argument("--dictionary", default=None,
                   help="SDM dictionary npz (default: the shipped CMU dictionary)")
    p.add_argument("--val-frames", type=int, default=48, help="validation frames (train split)")
    p.add_argument("--test-frames", type=int, default=200, help="test frames (test split)")
    p.add_argument("--steps", type=int, default=25, help="gradient steps (= solver calls)")
    p.add_argument("--lr", type=float, default=0.15, help="Adam step on (log alpha, log beta)")
    p.add_argument("--alpha0", type=float, default=0.1)
    p.add_argument("--beta0", type=float, default=1.0)
    p.add_argument("--grid-alphas", type=_floats, default=None,
                   help="comma-separated alphas (default: 9 values in the paper's [0, 5])")
    p.add_argument("--grid-betas", type=_floats, default=None,
                   help="comma-separated betas (default: 7 values in the paper's [0, 20])")
    p.add_argument("--no-grid", action="store_true", help="skip the grid search")
    p.add_argument("--out", default=None, help="write the results as JSON here")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=run_tune)
    return p


def run_tune(args) -> int:
    """Run ``sdm tune``; prints both optima and their validation and test errors."""
    from sdm_jax.dictionary import Dictionary
    from sdm_jax.tune import (
        GRID_ALPHAS,
        GRID_BETAS,
        cmu_frames,
        evaluate,
        grid_search,
        tune_gradient,
    )

    data = args.data or _default_cmu()
    if data is None:
        raise ValueError("no CMU data: pass --data PATH/positions_3d.npz (or set SDM_SHARED)")
    if not Path(data).is_file():
        raise FileNotFoundError(f"CMU data file not found: {data}")
    for name in ("val_frames", "test_frames", "steps"):
        if getattr(args, name) < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 1")
    d = Dictionary.load(args.dictionary) if args.dictionary else Dictionary.default("sdm")
    if d.Bv is None:
        raise ValueError("sdm tune needs an SDM dictionary (with Bv)")
    xv, gv = cmu_frames(data, "train", args.val_frames)
    xt, gt = cmu_frames(data, "test", args.test_frames)
    progress = not args.quiet
    print(f"sdm tune: {args.val_frames} validation frames (CMU train), {args.test_frames} test "
          f"frames (CMU test), dictionary {d!r}")
    tr = tune_gradient(xv, gv, d, alpha0=args.alpha0, beta0=args.beta0, steps=args.steps,
                       learning_rate=args.lr, progress=progress)
    out = {"validation_frames": args.val_frames, "test_frames": args.test_frames,
           "gradient": {"alpha": tr.alpha, "beta": tr.beta, "val_pa_mpjpe_mm": tr.loss,
                        "test_pa_mpjpe_mm": evaluate(xt, gt, d, tr.alpha, tr.beta),
                        "solver_calls": tr.solver_calls, "wall_s": tr.wall_s,
                        "history": tr.history}}
    g = out["gradient"]
    print(f"gradient: alpha={g['alpha']:.4g} beta={g['beta']:.4g}  val {g['val_pa_mpjpe_mm']:.2f} "
          f"mm  test {g['test_pa_mpjpe_mm']:.2f} mm  ({g['solver_calls']} solver calls, "
          f"{g['wall_s']:.0f} s)")
    if not args.no_grid:
        gr = grid_search(xv, gv, d, args.grid_alphas or GRID_ALPHAS,
                         args.grid_betas or GRID_BETAS, progress=progress)
        out["grid"] = {"alpha": gr.alpha, "beta": gr.beta, "val_pa_mpjpe_mm": gr.loss,
                       "test_pa_mpjpe_mm": evaluate(xt, gt, d, gr.alpha, gr.beta),
                       "solver_calls": gr.solver_calls, "wall_s": gr.wall_s,
                       "alphas": gr.alphas.tolist(), "betas": gr.betas.tolist(),
                       "errors": gr.errors.tolist()}
        g = out["grid"]
        print(f"grid:     alpha={g['alpha']:.4g} beta={g['beta']:.4g}  val "
              f"{g['val_pa_mpjpe_mm']:.2f} mm  test {g['test_pa_mpjpe_mm']:.2f} mm  "
              f"({g['solver_calls']} solver calls, {g['wall_s']:.0f} s)")
    if args.out:
        Path(args.out).write_text(json.dumps(out, indent=1))
        print(f"wrote {args.out}")
    return 0
