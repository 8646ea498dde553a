"""Helpers shared by the ``sdm`` subcommands: solver-weight flags and their help text, and the
checks of a training command's count flags and data file."""

from __future__ import annotations

import json
from functools import cache
from importlib import resources

import numpy as np

from sdm_jax.dictionary import DEFAULT_ALPHA, DEFAULT_BETA, DEFAULT_INIT
from sdm_jax.lift import BONE_WEIGHTS, INITS, resolved_bone_prior

INIT_HELP = (f"starting cameras (default: {DEFAULT_INIT}, i.e. learned when the dictionary holds "
             "a start camera network (sdm learn-start), else mean when it records its mean "
             "training shape, as every learned and shipped one does, else identity; learned = "
             "each frame's camera predicted from its 2D by that network, one solve; "
             "mean = each frame's camera fitted to that shape, one solve; multistart = several "
             "yaw starts, the lowest objective kept; identity = the paper's 'Ours'; convex = "
             "the convex relaxation's camera and codes, the paper's 'Ours+refined')")


@cache
def shipped_hyperparameters(method: str) -> tuple[float, float]:
    """``(alpha, beta)`` the shipped ``cmu15_<method>.npz`` records, else the package defaults.

    Reads the file's metadata only (no arrays), so building the parser stays cheap.
    """
    ref = resources.files("sdm_jax") / "assets" / f"cmu15_{method}.npz"
    with resources.as_file(ref) as p, np.load(p, allow_pickle=False) as f:
        rec = json.loads(str(f["metadata"])).get("solver") or {}
    return float(rec.get("alpha", DEFAULT_ALPHA)), float(rec.get("beta", DEFAULT_BETA))


def _num(v: float) -> str:
    return f"{v:g}"


def add_solver_weights(p, *, shipped_only: bool = False) -> None:
    """Add ``--alpha`` / ``--beta`` (default ``None``: the dictionary's recorded values).

    ``shipped_only``: the command always uses a shipped dictionary (``sdm demo``), so the help
    prints its values; otherwise it prints the rule and the shipped dictionaries' values.
    """
    (sa, sb), (ra, _) = shipped_hyperparameters("sdm"), shipped_hyperparameters("sr")
    if shipped_only:
        a_def = f"the shipped dictionary's recorded alpha: {_num(sa)} (sdm), {_num(ra)} (sr)"
        b_def = f"the shipped dictionary's recorded beta: {_num(sb)}"
    else:
        a_def = (f"the dictionary's recorded alpha, else {_num(DEFAULT_ALPHA)}; the shipped "
                 f"default dictionaries record {_num(sa)} (sdm) and {_num(ra)} (sr)")
        b_def = (f"the dictionary's recorded beta, else {_num(DEFAULT_BETA)}; the shipped sdm "
                 f"dictionary records {_num(sb)}")
    p.add_argument("--alpha", type=float, default=None,
                   help=f"l1 weight on the sparse codes (default: {a_def})")
    p.add_argument("--beta", type=float, default=None,
                   help=f"ridge weight on the dense codes, beta/2 ||cv||^2 (default: {b_def})")


def add_init(p) -> None:
    p.add_argument("--init", choices=INITS, default=DEFAULT_INIT, help=INIT_HELP)


def add_bone_prior(p, person: str) -> None:
    """``--bone-prior`` and ``--bone-weight`` (sdm_jax.LiftOptions' fields; defaults:
    sdm_jax.lift.BONE_WEIGHTS)."""
    p.add_argument("--bone-prior", choices=("auto", "none", "sequence", "dictionary"),
                   default="auto",
                   help="sequence: refine every frame under its person's bone proportions, "
                        f"estimated from the SDM solutions of {person} (median, left/right "
                        "symmetric; sdm_jax.solvers.bones); dictionary: under the proportions "
                        "of the dictionary's training poses (recorded by sdm learn); auto (the "
                        "default): dictionary when the dictionary records them and the method "
                        "is sdm; none: the SDM alone")
    p.add_argument("--bone-weight", type=float, default=None,
                   help="weight of the bone prior (default: "
                        f"{BONE_WEIGHTS['sequence']:g} for sequence, "
                        f"{BONE_WEIGHTS['population']:g} for dictionary)")


def bone_weight(args) -> float:
    """The weight ``--bone-weight`` gives, or the default for ``--bone-prior``."""
    if args.bone_weight is not None:
        return args.bone_weight
    return BONE_WEIGHTS["sequence" if args.bone_prior == "sequence" else "population"]


def _bone_prior(args):
    """``--bone-prior`` as lift's ``bone_prior`` value (``none`` is ``None``)."""
    return None if args.bone_prior == "none" else args.bone_prior


def bone_options(args) -> dict:
    """The ``lift`` options of ``--bone-prior`` / ``--bone-weight`` (none for ``auto`` without
    a weight: lift's default)."""
    out = {} if args.bone_prior == "auto" else {"bone_prior": _bone_prior(args)}
    return out | ({} if args.bone_weight is None else {"bone_weight": args.bone_weight})


def applied_bone_prior(args, dictionary, method) -> str | None:
    """The prior a command's lift applies: ``--bone-prior`` with ``auto`` resolved."""
    return resolved_bone_prior(_bone_prior(args), dictionary, method)


SWITCH = ("auto", "on", "off")


def _switch(value: str, option: str) -> dict:
    """A three-way flag's ``lift`` option: none for ``auto`` (lift's default), else on / off."""
    return {} if value == "auto" else {option: value == "on"}


def add_depth_order(p) -> None:
    """``--depth-order`` (sdm_jax.LiftOptions.depth_order)."""
    p.add_argument("--depth-order", choices=SWITCH, default="auto",
                   help="flip the bones whose depth sign the dictionary's depth-order network "
                        "contradicts (sdm_jax.depth; trained by sdm learn-start): auto (the "
                        "default) when the dictionary holds one and the method is sdm, on "
                        "(required), off")


def depth_options(args) -> dict:
    """The ``lift`` option of ``--depth-order``."""
    return _switch(args.depth_order, "depth_order")


def add_flip_average(p) -> None:
    """``--flip-average`` (sdm_jax.LiftOptions.flip_average)."""
    p.add_argument("--flip-average", choices=SWITCH, default="auto",
                   help="also lift each frame's mirror image (left and right swapped) and "
                        "average the two 3D poses, at 2-3 times the cost: auto (the default) where "
                        "the dictionary's learning recipe asks for it (sdm learn: h36m and "
                        "humaneva) and the method is sdm, on (required), off")


def flip_options(args) -> dict:
    """The ``lift`` option of ``--flip-average``."""
    return _switch(args.flip_average, "flip_average")


def hyperparameter_source(dictionary, alpha, beta) -> str:
    """Where the (alpha, beta) a command used came from, for its summary and output file."""
    given = [n for n, v in (("alpha", alpha), ("beta", beta)) if v is not None]
    if len(given) == 2:
        return "command line"
    rec = dictionary.hyperparameters["source"]
    return rec if not given else f"{given[0]} from the command line, the other: {rec}"


def check_counts_and_data(args, flags) -> None:
    """``ValueError`` unless every flag of ``flags`` (argparse names) that was given is >= 1;
    ``FileNotFoundError`` unless ``args.data`` exists."""
    for flag in flags:
        v = getattr(args, flag)
        if v is not None and v < 1:
            raise ValueError(f"--{flag.replace('_', '-')} must be >= 1, got {v}")
    if not args.data.exists():
        raise FileNotFoundError(f"--data not found: {args.data}")
