"""``sdm tune``: learn (alpha, beta) by gradient descent through the solver, write them into the
dictionary.

Validation frames are evenly spaced frames of a protocol's *training* subjects (Human3.6M S8,
HumanEva Train/S1-S3, the CMU train split by default; never the test subjects), built with
:func:`sdm_jax.protocols.build_protocol`. :func:`sdm_jax.tune.tune_gradient` runs Adam on
``(log alpha, log beta)``; the output dictionary records the result
(:meth:`~sdm_jax.dictionary.Dictionary.with_hyperparameters`), so ``sdm lift`` / ``sdm eval``
with it need no solver flags. ``--grid`` adds the grid-search comparison
(:func:`sdm_jax.tune.grid_search`); a JSON report is written beside the output.

The gradient's solves start from the identity camera (:func:`sdm_jax.tune.tune_gradient` has no
start option), while :func:`sdm_jax.lift` starts from the mean-shape camera; on Human3.6M's four
views the two can disagree, so by default (``--keep best``) the values written are those of the
start, the gradient and the grid with the lowest validation PA-MPJPE *by lift*.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from sdm_jax.cli.finetune import add_data_flags, build_options

#: Default validation subjects per protocol (CMU: split): training subjects, as the
#: reproduction's tuning used.
VALIDATION_SUBJECTS = {"h36m": ("S8",), "humaneva": ("Train/S1", "Train/S2", "Train/S3"),
                       "cmu": ("train",)}


def _floats(text: str) -> list[float]:
    try:
        vals = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated numbers, got {text!r}") from None
    if not vals:
        raise argparse.ArgumentTypeError("expected at least one number")
    return vals


def register(subparsers) -> argparse.ArgumentParser:
    from sdm_jax.tune import GRID_ALPHAS, GRID_BETAS

    default_subjects = "; ".join(f"{p} {' '.join(s)}" for p, s in VALIDATION_SUBJECTS.items())
    p = subparsers.add_parser(
        "tune", help="learn alpha and beta by gradient descent through the solver on validation "
                     "frames of the training subjects, and write them into the dictionary",
        description="Tune the solver weights (alpha: l1 on the sparse codes, beta: ridge on the "
                    "dense codes) of a dictionary by Adam on (log alpha, log beta), the "
                    "validation PA-MPJPE differentiated through the solver (implicit "
                    "differentiation). Validation frames come from training subjects only "
                    f"(default: {default_subjects}); the test subjects are refused. The output "
                    "dictionary records the tuned values, which sdm lift / sdm eval then use.")
    add_data_flags(p, subjects_help=f"validation subjects, cmu: splits (default: "
                                    f"{default_subjects})")
    p.add_argument("--dictionary", required=True, type=Path, help="SDM dictionary (.npz)")
    p.add_argument("--out", required=True, type=Path,
                   help="the dictionary with the tuned alpha/beta recorded (.npz)")
    p.add_argument("--report", type=Path, default=None,
                   help="JSON report (default: --out with the suffix .json)")
    p.add_argument("--val-frames", type=int, default=48,
                   help="validation frames, evenly spaced over the subjects' sequences and "
                        "views (default: 48)")
    p.add_argument("--steps", type=int, default=25,
                   help="gradient steps (= solver calls on the validation frames; default: 25)")
    p.add_argument("--lr", type=float, default=0.15,
                   help="Adam step on (log alpha, log beta) (default: 0.15)")
    p.add_argument("--alpha0", type=float, default=None,
                   help="starting alpha > 0 (default: the dictionary's recorded alpha)")
    p.add_argument("--beta0", type=float, default=None,
                   help="starting beta > 0 (default: the dictionary's recorded beta)")
    p.add_argument("--grid", action="store_true",
                   help="also run the grid search (sdm_jax.lift at every point) on the same "
                        "frames")
    p.add_argument("--keep", choices=("best", "gradient"), default="best",
                   help="values to write: best = those of the start, the gradient and the grid "
                        "with the lowest validation PA-MPJPE by sdm_jax.lift; gradient = the "
                        "gradient's, always (default: best)")
    p.add_argument("--grid-alphas", type=_floats, default=None,
                   help="comma-separated alphas of --grid (default: "
                        f"{','.join(f'{a:g}' for a in GRID_ALPHAS)}, the paper's [0, 5])")
    p.add_argument("--grid-betas", type=_floats, default=None,
                   help="comma-separated betas of --grid (default: "
                        f"{','.join(f'{b:g}' for b in GRID_BETAS)}, the paper's [0, 20])")
    p.add_argument("--test-frames", type=int, default=0,
                   help="also report the PA-MPJPE of the start and tuned values on this many "
                        "frames of the protocol's test set (never used for the choice; "
                        "default: 0, none)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=run)
    return p


def run(args) -> int:
    from sdm_jax.cli._common import check_counts_and_data
    from sdm_jax.dictionary import Dictionary, resolve_hyperparameters
    from sdm_jax.finetune import check_subjects, to_dictionary_skeleton, training_frames
    from sdm_jax.protocols import build_protocol, build_virtual
    from sdm_jax.tune import GRID_ALPHAS, GRID_BETAS, evaluate, grid_search, tune_gradient

    if args.test_frames < 0:
        raise ValueError(f"--test-frames must be >= 0, got {args.test_frames}")
    check_counts_and_data(args, ("val_frames", "steps"))
    subjects = check_subjects(args.protocol, args.subjects or VALIDATION_SUBJECTS[args.protocol],
                              "tuning", args.allow_test_subjects)
    d = Dictionary.load(args.dictionary)
    if d.Bv is None:
        raise ValueError("sdm tune needs an SDM dictionary (with Bv)")
    start = d.hyperparameters
    alpha0, beta0 = resolve_hyperparameters(d, args.alpha0, args.beta0)
    if not (alpha0 > 0 and beta0 > 0):
        raise ValueError(f"the search is over log alpha and log beta, so it must start > 0; got "
                         f"alpha0={alpha0}, beta0={beta0} (pass --alpha0 / --beta0)")
    opts = build_options(args)
    val = training_frames(args.protocol, args.data, subjects, cameras=args.cameras,
                          max_frames=args.val_frames, build_options=opts,
                          allow_test_subjects=args.allow_test_subjects)
    xv, gv = to_dictionary_skeleton(val, d)
    progress = not args.quiet
    where = f"{val.num_frames} validation frames of {' '.join(subjects)}"
    print(f"sdm tune: {args.protocol}, {where}; dictionary {d!r} (records alpha "
          f"{start['alpha']:g}, beta {start['beta']:g}: {start['source']})")
    tr = tune_gradient(xv, gv, d, alpha0=alpha0, beta0=beta0, steps=args.steps,
                       learning_rate=args.lr, progress=progress)
    lift_val = {"start": evaluate(xv, gv, d, alpha0, beta0),
                "gradient": evaluate(xv, gv, d, tr.alpha, tr.beta)}
    out = {"command": "sdm tune", "protocol": args.protocol, "data": str(args.data),
           "dictionary": str(args.dictionary), "out": str(args.out),
           "validation": {"subjects": subjects, "frames": val.num_frames,
                          "settings": {k: v for k, v in val.settings.items() if k != "parts"}},
           "start": {"alpha": alpha0, "beta": beta0, "source": start["source"],
                     "val_pa_mpjpe_mm_lift": lift_val["start"]},
           "gradient": {"alpha": tr.alpha, "beta": tr.beta, "val_pa_mpjpe_mm": tr.loss,
                        "val_pa_mpjpe_mm_lift": lift_val["gradient"],
                        "solver_calls": tr.solver_calls, "wall_s": tr.wall_s,
                        "steps": args.steps, "learning_rate": args.lr, "history": tr.history},
           "loss": "mean PA-MPJPE (mm); val_pa_mpjpe_mm: the gradient's own solves (identity "
                   "start), val_pa_mpjpe_mm_lift: sdm_jax.lift with its default start"}
    g = out["gradient"]
    print(f"gradient: alpha={g['alpha']:.4g} beta={g['beta']:.4g}; validation PA-MPJPE "
          f"{g['val_pa_mpjpe_mm']:.2f} mm in the search, {lift_val['gradient']:.2f} mm by lift "
          f"(start: {lift_val['start']:.2f} mm); {g['solver_calls']} solver calls, "
          f"{g['wall_s']:.0f} s")
    if args.grid:
        gr = grid_search(xv, gv, d, args.grid_alphas or GRID_ALPHAS,
                         args.grid_betas or GRID_BETAS, progress=progress)
        out["grid"] = {"alpha": gr.alpha, "beta": gr.beta, "val_pa_mpjpe_mm_lift": gr.loss,
                       "solver_calls": gr.solver_calls, "wall_s": gr.wall_s,
                       "alphas": gr.alphas.tolist(), "betas": gr.betas.tolist(),
                       "errors": gr.errors.tolist()}
        print(f"grid:     alpha={gr.alpha:.4g} beta={gr.beta:.4g}; validation PA-MPJPE "
              f"{gr.loss:.2f} mm by lift; {gr.solver_calls} solver calls, {gr.wall_s:.0f} s")
    if args.test_frames:
        if args.cameras == "virtual":   # the test subjects from other random cameras
            test = build_virtual(args.protocol, args.data, max_frames=args.test_frames,
                                 seed=1, **opts)
        else:
            test = build_protocol(args.protocol, args.data, max_frames=args.test_frames,
                                  **({"cameras": None if args.cameras == "dataset" else
                                      args.cameras} if args.protocol == "h36m" else {}),
                                  **opts)
        xt, gt = to_dictionary_skeleton(test, d)
        out["test"] = {"frames": test.num_frames, "note": "report only, never used for the choice",
                       **{k: evaluate(xt, gt, d, a, b) for k, (a, b) in
                          {"start": (alpha0, beta0), "gradient": (tr.alpha, tr.beta),
                           **({"grid": (out["grid"]["alpha"], out["grid"]["beta"])}
                              if args.grid else {})}.items()}}
        print(f"test ({test.num_frames} frames, report only): " + ", ".join(
            f"{k} {v:.2f} mm" for k, v in out["test"].items() if isinstance(v, float)))
    cands = {"start": (alpha0, beta0, lift_val["start"]),
             "gradient": (tr.alpha, tr.beta, lift_val["gradient"])}
    if args.grid:
        gr_out = out["grid"]
        cands["grid"] = (gr_out["alpha"], gr_out["beta"], gr_out["val_pa_mpjpe_mm_lift"])
    which = ("gradient" if args.keep == "gradient" else
             min(cands, key=lambda k: (cands[k][2], k != "gradient")))
    alpha, beta, err = cands[which]
    rule = ("--keep gradient" if args.keep == "gradient" else
            "lowest validation PA-MPJPE by lift of " + ", ".join(cands))
    out["chosen"] = {"which": which, "alpha": alpha, "beta": beta,
                     "val_pa_mpjpe_mm_lift": err, "rule": rule}
    tuned = d.with_hyperparameters(alpha, beta,
                                   source=f"sdm tune: {args.protocol}, {where} ({which})")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tuned.save(args.out)
    rpath = args.report or args.out.with_suffix(".json")
    rpath.write_text(json.dumps(out, indent=1))
    if which == "start":
        print("the gradient's values lift worse than the start's on these frames: the start's "
              "are kept (--keep gradient writes the gradient's)")
    print(f"wrote {args.out}: alpha={alpha:.4g} beta={beta:.4g} recorded ({which}, validation "
          f"PA-MPJPE {err:.2f} mm by lift); report {rpath}")
    return 0
