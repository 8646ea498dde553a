"""The best known learning recipe per protocol, and the training poses it reads.

The recipes are those of the paper reproduction (``benchmarks/reproduce.py`` imports them from
here, so the two cannot drift apart): the paper's ``K`` per protocol, its ``gamma = 0.01`` and
``eta = 1`` except where a change lifted better on validation frames (Human3.6M: ``gamma = 0.1``
and a peak Adam step of ``3e-3``; benchmarks/results/h36m_gap.md), 300 Adam steps of 512 poses.
:data:`TUNED` holds the ``(alpha, beta)`` the reproduction chose on each protocol's validation
frames for the dictionaries these recipes make (``tuned_hyperparameters`` in
benchmarks/results/reproduce_<protocol>.json); ``sdm learn`` records them in the dictionary it
writes (:meth:`sdm_jax.dictionary.Dictionary.with_hyperparameters`), so ``lift`` uses them.

Everything here is plain data; :func:`load_training_poses` reads a protocol's training split.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

PROTOCOLS = ("h36m", "humaneva", "cmu")

#: The learning settings every recipe starts from (the paper's gamma and eta).
LEARN_DEFAULTS = {"gamma": 0.01, "eta": 1.0, "steps": 300, "batch_size": 512, "seed": 0,
                  "learning_rate": 1e-2}

#: ``sdm learn``'s data augmentation: copies of each training pose under random joint
#: definitions (:func:`sdm_jax.augment.jitter_definitions`); 0 keeps the dataset's own
#: convention only, as the paper does.
DEFINITION_COPIES = 0

#: Mirror images of the training poses (:func:`sdm_jax.augment.mirror`): ``sdm learn`` adds the
#: mirror image of every pose, ``sdm finetune`` (virtual cameras) and ``sdm learn-start`` show
#: each view mirrored with probability 1/2. Chosen per protocol on its validation set
#: (benchmarks/mirror_default.py, docs/accuracy-gap.md 5h): it helps HumanEva-I's Train/S3
#: lifted by atoms of Train/S1 S2, and loses on Human3.6M S8 once fine-tuned and on held-out
#: CMU takes.
MIRROR = {"h36m": False, "humaneva": True, "cmu": False}

#: Whether ``lift`` averages each frame with its mirror image's lift by default
#: (``LiftOptions.flip_average="auto"``) for dictionaries of this recipe, which ``sdm learn``
#: records in ``metadata["recipe"]``. Chosen the same way: a gain on Human3.6M S8 and HumanEva-I
#: Train/S3 (other people than the training subjects), a loss on held-out takes of CMU's.
FLIP_AVERAGE = {"h36m": True, "humaneva": True, "cmu": False}

#: Training data of each protocol: joint set, training subjects (CMU: splits), subsampling.
TRAINING_SETS = {
    "h36m": {"skeleton": "h36m17", "subjects": ("S1", "S5", "S6", "S7", "S8"), "every": 1},
    "humaneva": {"skeleton": "humaneva15", "subjects": ("Train/S1", "Train/S2", "Train/S3"),
                 "every": 1},
    # CMU is about 120 Hz: every 4th frame (30 Hz) loses nothing a dictionary can use
    "cmu": {"skeleton": "cmu15", "subjects": ("train",), "every": 4},
}

#: ``sdm learn``'s defaults: :data:`LEARN_DEFAULTS` with the protocol's K and overrides, plus
#: ``method``, ``Kv`` (``None`` = ``K``) and the training set.
_LEARN_BASE = {**LEARN_DEFAULTS, "definition_copies": DEFINITION_COPIES}
_LEARN_OWN = {
    "h36m": {**_LEARN_BASE, "K": 258, "Kv": None, "method": "sdm",
             # gamma 0.01 gives ~32-100 active atoms per unit-RMS pose, a model so expressive
             # that lifting is ambiguous; 0.1 gives ~4 and lifts better (h36m_gap.md). Adam above
             # ~3e-3 makes the objective rise at this gamma.
             "gamma": 0.1, "learning_rate": 3e-3, **TRAINING_SETS["h36m"]},
    "humaneva": {**_LEARN_BASE, "K": 168, "Kv": None, "method": "sdm",
                 **TRAINING_SETS["humaneva"]},
    "cmu": {**_LEARN_BASE, "K": 158, "Kv": None, "method": "sdm", **TRAINING_SETS["cmu"]},
}
LEARN_RECIPES = {p: {**r, "mirror": MIRROR[p], "flip_average": FLIP_AVERAGE[p]}
                 for p, r in _LEARN_OWN.items()}

#: ``(alpha, beta)`` chosen by the reproduction on each protocol's validation frames for the
#: dictionaries of :data:`LEARN_RECIPES` (Human3.6M S8, HumanEva Train/S1-S3, CMU train).
TUNED = {"h36m": (0.03, 1.0), "humaneva": (0.03, 3.0), "cmu": (0.03, 3.0)}
#: The SR baseline's alpha chosen the same way (``sr_alpha``); SR has no dense codes (beta 0).
TUNED_SR = {"h36m": 0.3, "humaneva": 0.1, "cmu": 0.1}

#: ``sdm finetune``'s defaults (:func:`sdm_jax.finetune.finetune`): Adam on PA-MPJPE through the
#: solver, ``train_frames`` evenly spaced 2D/3D frames of ``train_subjects`` (CMU: splits). The
#: Human3.6M recipe is the reproduction's, chosen with S8 held out (benchmarks/h36m_finetune.py,
#: h36m_gap.md section 8); HumanEva and CMU reuse its optimiser settings, not tuned for them.
#: ``cameras``: training 2D from random virtual cameras on the 3D alone (the paper's data regime;
#: docs/accuracy-gap.md section 5 compares it with the dataset's own cameras). ``distance_m``:
#: those cameras are pinhole cameras at a random distance in this range (metres), or
#: orthographic (``None``); Human3.6M's was chosen on S8 validation frames (section 5b), the
#: others were not measured and stay orthographic.
VIRTUAL_DISTANCE_M = {"h36m": (4.0, 7.0), "humaneva": None, "cmu": None}
FINETUNE_RECIPES = {
    p: {"train_subjects": list(TRAINING_SETS[p]["subjects"]), "train_frames": 25000,
        "steps": 1500, "batch_size": 32, "learning_rate": 1e-3, "schedule": "cosine", "seed": 0,
        "cameras": "virtual", "distance_m": VIRTUAL_DISTANCE_M[p], "mirror": MIRROR[p]}
    for p in PROTOCOLS}


def tuned_hyperparameters(protocol: str, method: str = "sdm") -> tuple[float, float]:
    """``(alpha, beta)`` the reproduction chose for a recipe's ``"sdm"`` or ``"sr"`` dictionary."""
    recipe(protocol)  # validates the name
    if method == "sdm":
        return TUNED[protocol]
    if method == "sr":
        return TUNED_SR[protocol], 0.0
    raise ValueError(f"method must be 'sdm' or 'sr', got {method!r}")


#: The keys of a recipe that :func:`sdm_jax.learn.learn_dictionary` takes.
LEARN_KEYS = ("K", "Kv", "gamma", "eta", "method", "steps", "batch_size", "seed",
              "learning_rate")


def recipe(protocol: str) -> dict:
    """A copy of ``LEARN_RECIPES[protocol]``; ``ValueError`` for an unknown protocol."""
    if protocol not in LEARN_RECIPES:
        raise ValueError(f"unknown protocol {protocol!r}; choose one of {PROTOCOLS}")
    r = dict(LEARN_RECIPES[protocol])
    r["subjects"] = list(r["subjects"])
    return r


def learn_overrides(protocol: str) -> dict:
    """The protocol's learning settings that differ from :data:`LEARN_DEFAULTS`."""
    r = recipe(protocol)
    return {k: r[k] for k in LEARN_DEFAULTS if r[k] != LEARN_DEFAULTS[k]}


def load_training_poses(protocol: str, data, *, subjects=None, every: int | None = None,
                        allow_pickle: bool = False):
    """Training poses of a protocol in the package layout.

    Args:
      protocol: ``"h36m"``, ``"humaneva"`` or ``"cmu"``.
      data: the protocol's 3D file (``positions_3d_10hz.npz``, ``data_3d_humaneva15.npz``,
        ``positions_3d.npz``).
      subjects: H36M/HumanEva subjects, or CMU splits; default the protocol's training set
        (:data:`TRAINING_SETS`).
      every: keep every ``every``-th frame of each sequence (default: CMU 4, others 1).
      allow_pickle: needed for the (pickled) HumanEva file only.

    Returns:
      ``(poses (N, 3, P) float32 metres, skeleton str, description str)``.
    """
    if protocol not in TRAINING_SETS:
        raise ValueError(f"unknown protocol {protocol!r}; choose one of {PROTOCOLS}")
    ts = TRAINING_SETS[protocol]
    subjects = list(subjects or ts["subjects"])
    every = ts["every"] if every is None else every
    if isinstance(every, bool) or int(every) != every or int(every) < 1:
        raise ValueError(f"every must be a positive integer, got {every!r}")
    every = int(every)
    path = Path(data)
    if not path.is_file():
        raise FileNotFoundError(f"{protocol} data file not found: {path}")
    if protocol == "h36m":
        from sdm_jax.data import h36m
        seqs = h36m.load_sequences(path, subjects=subjects, allow_pickle=allow_pickle)
    elif protocol == "humaneva":
        from sdm_jax.data import humaneva
        seqs = humaneva.load_sequences(path, subjects=subjects, allow_pickle=allow_pickle)
    else:
        from sdm_jax.data import cmu
        seqs = [s for sp in subjects for s in cmu.load_sequences(path, split=sp)]
    parts = [s.positions[::every] for s in seqs]                       # (F, 3, P) each
    if not parts:
        raise ValueError(f"{path}: no {protocol} sequences for {subjects}")
    poses = np.ascontiguousarray(np.concatenate(parts), np.float32)
    frames = "every frame" if every == 1 else f"every {every}th frame"
    desc = (f"{protocol} {path.name}: {', '.join(subjects)}; {len(parts)} sequences, {frames}, "
            f"{poses.shape[0]} poses, skeleton {ts['skeleton']}")
    return poses, ts["skeleton"], desc


__all__ = ["FINETUNE_RECIPES", "FLIP_AVERAGE", "LEARN_DEFAULTS", "LEARN_KEYS", "LEARN_RECIPES",
           "MIRROR", "PROTOCOLS",
           "TRAINING_SETS", "TUNED", "TUNED_SR", "VIRTUAL_DISTANCE_M", "learn_overrides",
           "load_training_poses", "recipe", "tuned_hyperparameters"]
