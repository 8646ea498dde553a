"""``sdm learn``: learn a dictionary from a protocol's 3D training poses with its best recipe.

Defaults are :data:`sdm_jax.recipes.LEARN_RECIPES` (the paper reproduction's settings); the
written dictionary records the reproduction's tuned ``(alpha, beta)`` for the protocol
(:data:`sdm_jax.recipes.TUNED`), so ``sdm lift`` / ``sdm eval`` with it use them.
"""

from __future__ import annotations

import argparse

import numpy as np

from sdm_jax.recipes import LEARN_RECIPES, PROTOCOLS, TUNED, TUNED_SR

# flag -> recipe key
_FLAGS = {"K": "K", "Kv": "Kv", "gamma": "gamma", "eta": "eta", "method": "method",
          "steps": "steps", "batch_size": "batch_size", "lr": "learning_rate", "seed": "seed",
          "every": "every", "jitter_definitions": "definition_copies", "mirror": "mirror"}


def _per_protocol(key: str) -> str:
    vals = {p: LEARN_RECIPES[p][key] for p in PROTOCOLS}
    if len(set(map(str, vals.values()))) == 1:
        return f"{next(iter(vals.values()))} for every protocol"
    return ", ".join(f"{p} {v:g}" if isinstance(v, float) else f"{p} {v}" for p, v in vals.items())


def register(subparsers) -> argparse.ArgumentParser:
    tuned = ", ".join(f"{p} alpha {a:g} beta {b:g} (sr: alpha {TUNED_SR[p]:g})"
                      for p, (a, b) in TUNED.items())
    p = subparsers.add_parser(
        "learn", help="learn an SDM (or SR) dictionary from 3D mocap with the protocol's recipe",
        description="Learn the dual dictionary (Bu sparse, Bv dense) of the Shape Decomposition "
                    "Model, or a single SR dictionary, from a protocol's 3D training poses. "
                    "Every setting defaults to the protocol's recipe (sdm_jax.recipes, the "
                    "paper reproduction's); the output records the reproduction's tuned solver "
                    f"weights for the protocol ({tuned}), which sdm lift / sdm eval then use.")
    p.add_argument("--protocol", required=True, choices=PROTOCOLS)
    p.add_argument("--data", required=True, help="the protocol's 3D positions file (.npz)")
    p.add_argument("--subjects", nargs="+", default=None,
                   help="training subjects (default: h36m S1 S5 S6 S7 S8; humaneva Train/S1 "
                        "Train/S2 Train/S3; cmu: the split 'train')")
    p.add_argument("--every", type=int, default=None,
                   help=f"keep every n-th frame (default: {_per_protocol('every')})")
    p.add_argument("--K", type=int, default=None,
                   help=f"sparse atoms (default: the paper's, {_per_protocol('K')})")
    p.add_argument("--Kv", type=int, default=None, help="dense atoms (default: K; SDM only)")
    p.add_argument("--gamma", type=float, default=None,
                   help=f"l1 weight on the sparse codes (default: {_per_protocol('gamma')})")
    p.add_argument("--eta", type=float, default=None,
                   help="ridge weight on the dense codes, eta/2 ||cv||^2 as in inference "
                        f"(default: {_per_protocol('eta')})")
    p.add_argument("--method", choices=("sdm", "sr"), default=None,
                   help=f"dictionary kind (default: {_per_protocol('method')})")
    p.add_argument("--steps", type=int, default=None,
                   help=f"Adam steps (default: {_per_protocol('steps')})")
    p.add_argument("--batch-size", type=int, default=None,
                   help=f"poses per step (default: {_per_protocol('batch_size')})")
    p.add_argument("--lr", type=float, default=None,
                   help=f"peak Adam step (default: {_per_protocol('learning_rate')})")
    p.add_argument("--seed", type=int, default=None,
                   help=f"seed of the initial atoms and batches (default: {_per_protocol('seed')})")
    p.add_argument("--jitter-definitions", type=int, default=None, metavar="COPIES",
                   help="add COPIES copies of every training pose with its joints moved to "
                        "random joint definitions (pelvis height, hip and shoulder width, bone "
                        "proportions; sdm_jax.augment.DEFINITION_RANGES), so the atoms also "
                        "fit other datasets' conventions; cmu15 and humaneva15 only (default: "
                        f"{_per_protocol('definition_copies')})")
    p.add_argument("--mirror", action=argparse.BooleanOptionalAction, default=None,
                   help="add the mirror image (left and right swapped) of every training pose "
                        f"(default: {_per_protocol('mirror')})")
    p.add_argument("--allow-pickle", action="store_true",
                   help="allow reading pickled inputs (the HumanEva 3D file); trusted files only")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--out", required=True, help="output dictionary .npz")
    p.set_defaults(func=run)
    return p


def settings(args) -> dict:
    """The protocol's recipe with the flags given on the command line applied."""
    from sdm_jax.recipes import recipe

    r = recipe(args.protocol)
    for flag, key in _FLAGS.items():
        if getattr(args, flag) is not None:
            r[key] = getattr(args, flag)
    if args.subjects is not None:
        r["subjects"] = list(args.subjects)
    return r


def run(args) -> int:
    from sdm_jax.augment import jitter_definitions, mirror
    from sdm_jax.learn import learn_dictionary, prepare_training_poses
    from sdm_jax.recipes import load_training_poses, tuned_hyperparameters

    r = settings(args)
    poses, skeleton, desc = load_training_poses(args.protocol, args.data,
                                                subjects=r["subjects"], every=r["every"],
                                                allow_pickle=args.allow_pickle)
    if r["definition_copies"]:
        poses = jitter_definitions(poses, skeleton=skeleton, copies=r["definition_copies"],
                                   seed=r["seed"])
        desc += (f"; plus {r['definition_copies']} copies under random joint definitions "
                 f"(sdm_jax.augment), {len(poses)} poses")
    if r["mirror"]:
        poses = np.concatenate([poses, mirror(poses, skeleton)])
        desc += f"; plus their mirror images, {len(poses)} poses"
    print(f"sdm learn: {desc}")
    D, info = prepare_training_poses(poses, skeleton=skeleton)
    dic, hist = learn_dictionary(
        D, K=r["K"], Kv=r["Kv"], gamma=r["gamma"], eta=r["eta"], method=r["method"],
        steps=r["steps"], batch_size=r["batch_size"], seed=r["seed"],
        learning_rate=r["learning_rate"], progress=not args.quiet, skeleton=skeleton,
        metadata={"normalisation": info, "training_set": desc, "protocol": args.protocol,
                  "made_by": "sdm learn", "recipe": r})
    alpha, beta = tuned_hyperparameters(args.protocol, dic.method)
    dic = dic.with_hyperparameters(
        alpha, beta, source=f"recipe: reproduction's tuned values for {args.protocol}")
    out = dic.save(args.out)
    print(f"wrote {out}: {dic!r}; final objective {hist['final_objective']:.5f} per pose, "
          f"residual RMS {dic.metadata['final_rms']:.4f} (unit-RMS poses), "
          f"{hist['nnz_mean']:.1f} active sparse atoms per pose, {hist['time_s']:.0f} s; "
          f"records alpha={alpha:g} beta={beta:g}")
    return 0
