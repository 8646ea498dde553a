"""Training-data augmentation: other datasets' joint conventions, and mirror images.

Mocap datasets give the same joint names different places on the body. Medians over the
training splits, in mm (`docs/shipped-dictionaries.md`):

======================  =====  ==========  ========
                        CMU    Human3.6M   HumanEva
======================  =====  ==========  ========
pelvis to hip midpoint  108    0           50
hip width               184    272         97
shoulder width          398    267         360
neck to head            264    169         317
forearm                 190    249         293
======================  =====  ==========  ========

A dictionary learned on one convention cannot express another: the shipped CMU atoms put the
pelvis 108 mm above the hips, so on Human3.6M 2D (pelvis at the hip midpoint) the lifted pelvis
is off by about 15 cm. :func:`jitter_definitions` adds copies of the training poses with the
joints moved by random :func:`definition_map` s, so the learned atoms span a range of
conventions.

A definition map is a ``(P, P)`` joint matrix ``M`` whose rows sum to one: ``pose @ M.T``. It
acts on joints, not coordinates, so it commutes with rotations and translations, and a
dictionary's atoms can be mapped the same way as poses. It is built along the kinematic tree:
the pelvis moves a fraction of the way to the hip midpoint, the hips spread about their
midpoint, and every bone below (thigh, shin, neck-to-head, shoulder spread, upper arm, forearm)
and the torso (hip midpoint to neck) is scaled, carrying its descendants along.

The joints are found by their semantic keys (:attr:`sdm_jax.skeletons.Skeleton.keys`), so
``cmu15`` and ``humaneva15`` are supported; a skeleton with other joints (``h36m17``'s spine and
nose) is refused rather than half-mapped.

:func:`mirror` reflects poses through the body's sagittal plane (left and right swapped). Mocap
subjects are not symmetric in what they do (the hand that holds the phone, the leg that leads),
so a dictionary learned on one side's habits lifts the other side's worse; the mirror images
make the training set, and so the atoms, symmetric.
"""

from __future__ import annotations

import math

import numpy as np

from sdm_jax._checks import as_array, positive_int
from sdm_jax.skeletons import get_skeleton

#: Scale factors drawn log-uniformly in these ranges, and ``pelvis_to_hips`` (the fraction of
#: the way from the skeleton's pelvis to its hip midpoint) uniformly. The ranges span the
#: CMU, Human3.6M (S1 S5 S6 S7 S8) and HumanEva-I (Train) conventions relative to CMU's, the
#: training splits only (the table above).
DEFINITION_RANGES: dict[str, tuple[float, float]] = {
    "pelvis_to_hips": (0.0, 1.0),
    "hip_width": (0.5, 1.5),
    "thigh": (0.9, 1.15),
    "shin": (0.9, 1.15),
    "torso": (0.95, 1.3),
    "head": (0.6, 1.25),
    "shoulder_width": (0.65, 1.0),
    "upper_arm": (0.9, 1.1),
    "forearm": (1.0, 1.6),
}

#: ``definition_map()`` with these parameters is the identity.
IDENTITY = {k: (0.0 if k == "pelvis_to_hips" else 1.0) for k in DEFINITION_RANGES}

_KEYS = ("pelvis", "rhip", "rknee", "rankle", "lhip", "lknee", "lankle", "neck_base", "head",
         "rshoulder", "relbow", "rwrist", "lshoulder", "lelbow", "lwrist")


def _joint_index(skeleton) -> dict[str, int]:
    sk = get_skeleton(skeleton)
    keys = tuple(sk.keys)
    if sorted(keys) != sorted(_KEYS):
        extra = sorted(set(keys) - set(_KEYS))
        missing = sorted(set(_KEYS) - set(keys))
        raise ValueError(
            f"joint-definition maps need exactly the 15 joints {_KEYS}; skeleton {sk.name!r} "
            f"has extra {extra} and lacks {missing} (cmu15 and humaneva15 are supported)")
    return {k: keys.index(k) for k in _KEYS}


def _checked_params(params: dict) -> dict[str, float]:
    unknown = sorted(set(params) - set(DEFINITION_RANGES))
    if unknown:
        raise ValueError(f"unknown definition parameters {unknown}; known: "
                         f"{sorted(DEFINITION_RANGES)}")
    p = {**IDENTITY, **params}
    for k, v in p.items():
        if not math.isfinite(float(v)) or (k != "pelvis_to_hips" and float(v) <= 0):
            raise ValueError(f"definition parameter {k}={v!r} must be finite"
                             + ("" if k == "pelvis_to_hips" else " and positive"))
    return {k: float(v) for k, v in p.items()}


def definition_map(skeleton="cmu15", **params) -> np.ndarray:
    """The ``(P, P)`` float64 joint map of one set of definition parameters.

    Args:
      skeleton: a skeleton with the 15 joints of ``cmu15`` (name or
        :class:`~sdm_jax.skeletons.Skeleton`).
      **params: any of :data:`DEFINITION_RANGES`' keys; missing ones take :data:`IDENTITY`'s
        value (so ``definition_map()`` is the identity).

    Returns:
      ``M`` with rows summing to one; a pose ``(3, P)`` maps to ``pose @ M.T``.
    """
    j, p = _joint_index(skeleton), _checked_params(params)
    eye = np.eye(len(j))
    e = {k: eye[i] for k, i in j.items()}
    hips = 0.5 * (e["rhip"] + e["lhip"])
    row = {"pelvis": (1.0 - p["pelvis_to_hips"]) * e["pelvis"] + p["pelvis_to_hips"] * hips}
    for s in "rl":
        row[f"{s}hip"] = hips + p["hip_width"] * (e[f"{s}hip"] - hips)
        row[f"{s}knee"] = row[f"{s}hip"] + p["thigh"] * (e[f"{s}knee"] - e[f"{s}hip"])
        row[f"{s}ankle"] = row[f"{s}knee"] + p["shin"] * (e[f"{s}ankle"] - e[f"{s}knee"])
    row["neck_base"] = hips + p["torso"] * (e["neck_base"] - hips)
    row["head"] = row["neck_base"] + p["head"] * (e["head"] - e["neck_base"])
    for s in "rl":
        row[f"{s}shoulder"] = (row["neck_base"]
                               + p["shoulder_width"] * (e[f"{s}shoulder"] - e["neck_base"]))
        row[f"{s}elbow"] = row[f"{s}shoulder"] + p["upper_arm"] * (e[f"{s}elbow"]
                                                                   - e[f"{s}shoulder"])
        row[f"{s}wrist"] = row[f"{s}elbow"] + p["forearm"] * (e[f"{s}wrist"] - e[f"{s}elbow"])
    M = np.empty((len(j), len(j)))
    for k, i in j.items():
        M[i] = row[k]
    return M


def random_definition_maps(n: int, *, skeleton="cmu15", seed=0, ranges=None) -> np.ndarray:
    """``(n, P, P)`` float64 maps with parameters drawn from ``ranges``.

    Args:
      n: number of maps.
      skeleton: as :func:`definition_map`.
      seed: NumPy seed (or a ``numpy.random.Generator``).
      ranges: ``{parameter: (low, high)}``, default :data:`DEFINITION_RANGES`; parameters not
        given stay at :data:`IDENTITY`. Scale factors are drawn log-uniformly.
    """
    n = positive_int(n, "n")
    ranges = DEFINITION_RANGES if ranges is None else dict(ranges)
    _checked_params({k: lo for k, (lo, _) in ranges.items()})
    _checked_params({k: hi for k, (_, hi) in ranges.items()})
    for k, (lo, hi) in ranges.items():
        if lo > hi:
            raise ValueError(f"range of {k} is empty: ({lo}, {hi})")
    rng = np.random.default_rng(seed)
    draws = {k: (rng.uniform(lo, hi, n) if k == "pelvis_to_hips"
                 else np.exp(rng.uniform(np.log(lo), np.log(hi), n)))
             for k, (lo, hi) in sorted(ranges.items())}
    return np.stack([definition_map(skeleton, **{k: v[i] for k, v in draws.items()})
                     for i in range(n)])


def jitter_definitions(poses, *, skeleton="cmu15", copies: int = 2, seed=0, ranges=None,
                       keep_original: bool = True) -> np.ndarray:
    """Training poses plus ``copies`` copies under random joint definitions.

    Args:
      poses: ``(N, 3, P)`` 3D poses of ``skeleton``.
      copies: number of jittered copies of every pose (each pose gets its own random map).
      seed, ranges: as :func:`random_definition_maps`.
      keep_original: put the unmapped poses first.

    Returns:
      ``((copies + keep_original) * N, 3, P)`` array of ``poses``' dtype.
    """
    poses = as_array(poses, "poses", ndim=3)
    P = len(_joint_index(skeleton))
    if poses.shape[1] != 3 or poses.shape[2] != P:
        raise ValueError(f"poses must have shape (N, 3, {P}), got {poses.shape}")
    copies = int(copies)
    if copies < 0 or (copies == 0 and not keep_original):
        raise ValueError(f"copies must be >= 0 (>= 1 without the originals), got {copies}")
    parts = [poses] if keep_original else []
    if copies:
        M = random_definition_maps(copies * len(poses), skeleton=skeleton, seed=seed,
                                   ranges=ranges)
        tiled = np.concatenate([poses] * copies).astype(np.float64)
        parts.append(np.einsum("njp,ncp->ncj", M, tiled).astype(poses.dtype))
    return np.concatenate(parts)


def mirror(poses, skeleton) -> np.ndarray:
    """Mirror images of poses: the first coordinate negated and left and right joints swapped.

    A reflection is a reflection whichever axis it negates (the rest is a rotation, which the
    learning's alignment and the random cameras remove), so the result is the pose its
    mirror-image twin would take.

    Args:
      poses: ``(..., 3, P)`` 3D or ``(..., 2, P)`` 2D joints of ``skeleton``.
      skeleton: a known joint set's name or :class:`~sdm_jax.skeletons.Skeleton`.
    Returns:
      array of ``poses``' shape and dtype.
    """
    arr = np.asarray(poses)
    sk = get_skeleton(skeleton)
    if arr.ndim < 2 or arr.shape[-2] not in (2, 3) or arr.shape[-1] != sk.num_joints:
        raise ValueError(f"poses must have shape (..., 3, {sk.num_joints}) or "
                         f"(..., 2, {sk.num_joints}) for skeleton {sk.name!r}, got {arr.shape}")
    out = arr[..., sk.mirror_permutation()].copy()
    out[..., 0, :] *= -1
    return out
