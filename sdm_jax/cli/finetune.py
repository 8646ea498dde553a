"""``sdm finetune``: fine-tune a dictionary through the solver on a protocol's training subjects.

A thin layer over :func:`sdm_jax.finetune.finetune`; every training setting defaults to
:data:`sdm_jax.recipes.FINETUNE_RECIPES` (the reproduction's Human3.6M recipe). The written
dictionary records its alpha/beta, so ``sdm eval --dictionary OUT`` needs no solver flags; a JSON
report (losses, checkpoints, the kept step) is written beside it.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from sdm_jax.finetune import CAMERA_MODES, STARTS, TEST_SUBJECTS
from sdm_jax.protocols import VIRTUAL_OFF_AXIS_DEG
from sdm_jax.recipes import FINETUNE_RECIPES, PROTOCOLS, VIRTUAL_DISTANCE_M

# flag -> recipe key
_FLAGS = {"train_frames": "train_frames", "steps": "steps", "batch_size": "batch_size",
          "lr": "learning_rate", "schedule": "schedule", "seed": "seed"}
VALIDATION_DEFAULT = 0.1


def _per_protocol(key: str) -> str:
    vals = {p: FINETUNE_RECIPES[p][key] for p in PROTOCOLS}
    show = lambda v: " ".join(v) if isinstance(v, list) else f"{v:g}" if isinstance(v, float) \
        else str(v)
    if len({show(v) for v in vals.values()}) == 1:
        return f"{show(next(iter(vals.values())))} for every protocol"
    return "; ".join(f"{p} {show(v)}" for p, v in vals.items())


def parse_distance(words):
    """``--distance-m`` words -> ``(low, high)`` metres, or ``None`` for ``none``
    (orthographic)."""
    if [w.lower() for w in words] == ["none"]:
        return None
    try:
        lo, hi = (float(w) for w in words)
    except ValueError:
        raise ValueError(f"--distance-m takes LOW HIGH in metres or 'none', got "
                         f"{' '.join(words)!r}") from None
    return lo, hi


def parse_validation(words):
    """``--validation`` words -> a fraction (float), ``None`` ("none") or subject names."""
    if words is None:
        return VALIDATION_DEFAULT
    if len(words) == 1 and words[0].lower() == "none":
        return None
    if len(words) == 1:
        try:
            return float(words[0])
        except ValueError:
            pass
    return list(words)


def _cameras(value: str):
    """``--cameras``: the words ``virtual`` / ``dataset``, else a cameras.h5 path."""
    return value if value in CAMERA_MODES else Path(value)


def add_data_flags(p, *, subjects_help: str) -> None:
    """The protocol and data flags shared by ``sdm finetune`` and ``sdm tune``."""
    p.add_argument("--protocol", required=True, choices=PROTOCOLS)
    p.add_argument("--data", required=True, type=Path,
                   help="the protocol's 3D file: h36m positions_3d_10hz.npz (or VideoPose3D / "
                        "h5 layout), humaneva data_3d_humaneva15.npz, cmu positions_3d.npz")
    p.add_argument("--cameras", type=_cameras, default=None, metavar="virtual|dataset|H5",
                   help="where the 2D comes from: 'virtual' (the 3D seen by random orthographic "
                        "cameras: azimuth over 360 degrees, elevation -15..30, roll -10..10; no "
                        "calibration used), 'dataset' (h36m: the four cameras of cameras.h5 "
                        "next to --data; humaneva: C1; cmu: the orbit), or an h36m cameras.h5 "
                        "(default: the recipe's, virtual)")
    p.add_argument("--jitter-definitions", action="store_true",
                   help="virtual cameras only: every training view also moves the joints to a "
                        "random joint definition (pelvis height, hip and shoulder width, bone "
                        "proportions; sdm_jax.augment), in its 2D and 3D alike; cmu and "
                        "humaneva only")
    p.add_argument("--mirror", action=argparse.BooleanOptionalAction, default=None,
                   help="virtual cameras only: each training view shows its pose's mirror image "
                        "(left and right swapped) with probability 1/2 (default: the recipe's, "
                        f"{_per_protocol('mirror')}; sdm tune: off)")
    dist = "; ".join(f"{p} " + ("orthographic" if v is None else "{:g}-{:g} m".format(*v))
                     for p, v in VIRTUAL_DISTANCE_M.items())
    p.add_argument("--distance-m", nargs="+", default=None, metavar=("LOW|none", "HIGH"),
                   help="virtual cameras only: pinhole cameras at a random distance in this range "
                        f"of metres, the subject up to {VIRTUAL_OFF_AXIS_DEG:g} degrees off the "
                        "optical axis, or 'none' for orthographic cameras (default: the "
                        f"recipe's, {dist}; sdm tune: orthographic)")
    p.add_argument("--noise-std", type=float, default=0.0, metavar="MM",
                   help="virtual cameras only: Gaussian noise added to the training 2D, in mm "
                        "at the subject's depth (default: 0)")
    p.add_argument("--views", nargs="+", default=None,
                   help="h36m: cameras to project into, 1..4 or ids (default all four)")
    p.add_argument("--data2d", type=Path, default=None,
                   help="humaneva: 2D file (default data_2d_humaneva15_gt.npz next to --data)")
    p.add_argument("--camera", type=int, default=None, help="humaneva: 0/1/2 = C1/C2/C3 "
                                                            "(default C1)")
    p.add_argument("--allow-pickle", action="store_true",
                   help="allow reading pickled files (VideoPose3D / HumanEva); trusted files only")
    p.add_argument("--subjects", nargs="+", default=None, help=subjects_help)
    test = "; ".join(f"{p} {' '.join(s)}" for p, s in TEST_SUBJECTS.items())
    p.add_argument("--allow-test-subjects", action="store_true",
                   help=f"allow the protocol's test subjects ({test}), refused by default")


def build_options(args) -> dict:
    """The protocol builder's options from the data flags (only those that apply)."""
    opts = {}
    cameras = FINETUNE_RECIPES[args.protocol]["cameras"] if args.cameras is None else args.cameras
    if cameras == "virtual":
        given = [f for f, v in (("--views", args.views), ("--data2d", args.data2d),
                                ("--camera", args.camera)) if v is not None]
        if given:
            raise ValueError(f"{' and '.join(given)} select dataset cameras: not with "
                             "--cameras virtual")
        opts = {"allow_pickle": args.allow_pickle} if args.protocol != "cmu" else {}
        if args.jitter_definitions:
            opts["jitter_definitions"] = True
        if args.mirror is not None:
            opts["mirror"] = args.mirror
        if args.distance_m is not None:
            opts["distance_m"] = parse_distance(args.distance_m)
        if args.noise_std:
            opts["noise_std"] = args.noise_std
        return opts
    for flag, given in (("--jitter-definitions", args.jitter_definitions),
                        ("--mirror", args.mirror is not None),
                        ("--distance-m", args.distance_m is not None),
                        ("--noise-std", bool(args.noise_std))):
        if given:
            raise ValueError(f"{flag} needs --cameras virtual")
    if args.protocol == "h36m":
        if args.views is not None:
            opts["views"] = args.views
    elif args.views is not None:
        raise ValueError("--views applies to h36m only")
    if args.protocol == "humaneva":
        if args.data2d is not None:
            opts["data2d"] = args.data2d
        if args.camera is not None:
            opts["camera"] = args.camera
    elif args.data2d is not None or args.camera is not None:
        raise ValueError("--data2d and --camera apply to humaneva only")
    if args.protocol != "cmu":
        opts["allow_pickle"] = args.allow_pickle
    if isinstance(args.cameras, Path) and args.protocol != "h36m":
        raise ValueError("--cameras FILE (a cameras.h5) applies to h36m only")
    return opts


def register(subparsers) -> argparse.ArgumentParser:
    from sdm_jax.cli._common import add_solver_weights

    p = subparsers.add_parser(
        "finetune", help="fine-tune an SDM dictionary through the solver on a protocol's "
                         "training subjects (Adam on PA-MPJPE, implicit gradients)",
        description="Fine-tune an SDM dictionary through the solver: Adam on the PA-MPJPE of "
                    "the lifted training frames, differentiated implicitly. The 2D of the "
                    "training subjects is their 3D seen by random virtual cameras (--cameras "
                    "virtual: 3D mocap alone) or the protocol's own (--cameras dataset; h36m: "
                    "the four cameras of cameras.h5; humaneva: the file's 2D of camera C1; cmu: "
                    "an orthographic camera circling each sequence), each frame started from "
                    "its true camera; a validation split of whole sequences picks the "
                    "checkpoint. "
                    "The output records its alpha/beta (sdm eval --dictionary OUT needs no "
                    "solver flags). Training settings default to the protocol's recipe "
                    "(sdm_jax.recipes.FINETUNE_RECIPES; for h36m the paper reproduction's).")
    add_data_flags(p, subjects_help=f"training subjects, cmu: splits (default: "
                                    f"{_per_protocol('train_subjects')})")
    p.add_argument("--dictionary", required=True, type=Path, help="SDM dictionary to start from")
    p.add_argument("--out", required=True, type=Path, help="fine-tuned dictionary (.npz)")
    p.add_argument("--report", type=Path, default=None,
                   help="JSON report (default: --out with the suffix .json)")
    p.add_argument("--validation", nargs="+", default=None, metavar="SPEC",
                   help="checkpoint-selection frames: a fraction of the training sequences held "
                        "out (whole sequences), or subject names held out of the training "
                        "subjects, or 'none' (keep the last step) "
                        f"(default: {VALIDATION_DEFAULT:g})")
    p.add_argument("--val-frames", type=int, default=100,
                   help="at most this many validation frames, evenly spaced (default: 100)")
    p.add_argument("--eval-every", type=int, default=100,
                   help="steps between checkpoint evaluations (default: 100)")
    p.add_argument("--train-frames", type=int, default=None,
                   help="training frames, evenly spaced (default: "
                        f"{_per_protocol('train_frames')})")
    p.add_argument("--steps", type=int, default=None,
                   help=f"Adam steps (default: {_per_protocol('steps')})")
    p.add_argument("--batch-size", type=int, default=None,
                   help=f"frames per step (default: {_per_protocol('batch_size')})")
    p.add_argument("--lr", type=float, default=None,
                   help=f"(peak) Adam step (default: {_per_protocol('learning_rate')})")
    p.add_argument("--schedule", choices=("constant", "cosine"), default=None,
                   help="constant step, or cosine decay to 0 over the run (default: "
                        f"{_per_protocol('schedule')})")
    p.add_argument("--seed", type=int, default=None,
                   help="seed of the minibatch order and the validation draw (default: "
                        f"{_per_protocol('seed')})")
    add_solver_weights(p)
    p.add_argument("--train-hyper", action="store_true",
                   help="also learn alpha and beta (default: kept fixed)")
    p.add_argument("--start", choices=STARTS, default="true",
                   help="training starts: each frame's true camera (needs the dictionary's "
                        "recorded mean shape) or the identity (default: true)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)
    return p


def run(args) -> int:
    from sdm_jax.cli._common import check_counts_and_data
    from sdm_jax.dictionary import Dictionary
    from sdm_jax.finetune import finetune

    check_counts_and_data(args, ("val_frames", "eval_every", "train_frames", "steps",
                                 "batch_size"))
    dic = Dictionary.load(args.dictionary)
    kw = {key: getattr(args, flag) for flag, key in _FLAGS.items()}
    validation = parse_validation(args.validation)
    print(f"sdm finetune: {args.protocol}, start {dic!r} ({args.dictionary})")
    tuned, report = finetune(
        dic, args.data, protocol=args.protocol, cameras=args.cameras, subjects=args.subjects,
        validation=validation, val_frames=args.val_frames, eval_every=args.eval_every,
        alpha=args.alpha, beta=args.beta, train_hyper=args.train_hyper, start=args.start,
        allow_test_subjects=args.allow_test_subjects, build_options=build_options(args),
        progress=not args.quiet, **kw)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tuned.save(args.out)
    rpath = args.report or args.out.with_suffix(".json")
    out = {"command": "sdm finetune", "dictionary": str(args.dictionary), "out": str(args.out),
           "data": str(args.data), **report.to_dict()}
    rpath.write_text(json.dumps(out, indent=1))
    k = min(10, len(report.losses))
    first, last = (sum(report.losses[:k]) / k, sum(report.losses[-k:]) / k)
    print(f"trained on {report.train_frames} frames of {' '.join(report.train_subjects)}; "
          f"{report.settings['steps']} steps, training PA-MPJPE {first:.1f} -> {last:.1f} mm "
          f"(mean of the first / last {k})")
    print(f"validation: {report.validation}")
    if report.checkpoints:
        how = "true-camera" if report.settings["start"] == "true" else "identity"
        print(f"validation PA-MPJPE ({how} start) {report.validation_start:.2f} mm at the "
              f"start, {report.validation_best:.2f} mm kept (step {report.best_step})")
    print(f"wrote {args.out}: alpha={report.alpha:g} beta={report.beta:g} recorded; "
          f"report {rpath} ({report.wall_s:.0f} s)")
    return 0
