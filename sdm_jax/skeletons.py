"""Joint sets (skeletons), conversions between them, and COCO-17 detector input.

Layout convention of the whole package: coordinates before joints, so a sequence of 3D poses is
``(F, 3, P)`` and of 2D poses ``(F, 2, P)``; a single pose is ``(3, P)``. Conversions here index
the last axis, so they work for any leading shape ``(..., C, P)``.

Correspondence between skeletons is *semantic*: each joint carries a key such as ``"rknee"`` or
``"neck_base"``, and two joints correspond when their keys agree. Different datasets place
"the same" joint slightly differently (HumanEva's joints are virtual, H3.6M's and CMU's head is an
end site on the skull top), so a converted pose is the same body landmark set, not an identical
marker set.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from sdm_jax._checks import as_array


@dataclass(frozen=True)
class Skeleton:
    """A named joint set.

    Attributes:
      name: registry name (``"h36m17"``, ``"humaneva15"``, ``"cmu15"``, ``"coco17"``).
      joint_names: ``P`` joint names, in array order.
      parents: ``P`` parent indices (``-1`` for the root), a tree.
      sides: ``P`` of ``'L'``, ``'R'``, ``'C'`` (subject's left, right, centre).
      limbs: ``(i, j)`` index pairs to draw as segments.
      keys: ``P`` semantic keys used by :func:`convert` to match joints across skeletons.
    """

    name: str
    joint_names: tuple[str, ...]
    parents: tuple[int, ...]
    sides: tuple[str, ...]
    limbs: tuple[tuple[int, int], ...]
    keys: tuple[str, ...] = field(default=(), repr=False)

    def __post_init__(self):
        P = len(self.joint_names)
        for attr in ("parents", "sides"):
            if len(getattr(self, attr)) != P:
                raise ValueError(f"skeleton {self.name!r}: {attr} has {len(getattr(self, attr))} "
                                 f"entries for {P} joints")
        if self.keys and len(self.keys) != P:
            raise ValueError(f"skeleton {self.name!r}: keys has {len(self.keys)} entries for {P}")
        if any(s not in ("L", "R", "C") for s in self.sides):
            raise ValueError(f"skeleton {self.name!r}: sides must be 'L', 'R' or 'C'")
        if sum(p == -1 for p in self.parents) != 1:
            raise ValueError(f"skeleton {self.name!r}: exactly one root (parent -1) is required")
        for j, p in enumerate(self.parents):
            if p != -1 and not 0 <= p < P:
                raise ValueError(f"skeleton {self.name!r}: parent {p} of joint {j} out of range")

    @property
    def num_joints(self) -> int:
        return len(self.joint_names)

    @property
    def root(self) -> int:
        return self.parents.index(-1)

    def index(self, joint: str) -> int:
        """Index of a joint by name (``ValueError`` listing the names when unknown)."""
        try:
            return self.joint_names.index(joint)
        except ValueError:
            raise ValueError(f"skeleton {self.name!r} has no joint {joint!r}; joints: "
                             f"{list(self.joint_names)}") from None

    def mirror_permutation(self) -> np.ndarray:
        """``(P,)`` int: index of each joint's left/right counterpart (itself for centre joints)."""
        perm = np.arange(self.num_joints)
        for j, key in enumerate(self.keys):
            if key[:1] in ("l", "r") and self.sides[j] != "C":
                other = ("r" if key[0] == "l" else "l") + key[1:]
                if other in self.keys:
                    perm[j] = self.keys.index(other)
        return perm


def _tree_limbs(parents) -> tuple[tuple[int, int], ...]:
    return tuple((p, j) for j, p in enumerate(parents) if p >= 0)


_H36M17 = Skeleton(
    name="h36m17",
    joint_names=("Hip", "RHip", "RKnee", "RFoot", "LHip", "LKnee", "LFoot", "Spine", "Thorax",
                 "Neck/Nose", "Head", "LShoulder", "LElbow", "LWrist", "RShoulder", "RElbow",
                 "RWrist"),
    parents=(-1, 0, 1, 2, 0, 4, 5, 0, 7, 8, 9, 8, 11, 12, 8, 14, 15),
    sides=("C", "R", "R", "R", "L", "L", "L", "C", "C", "C", "C", "L", "L", "L", "R", "R", "R"),
    limbs=_tree_limbs((-1, 0, 1, 2, 0, 4, 5, 0, 7, 8, 9, 8, 11, 12, 8, 14, 15)),
    # H3.6M "Thorax" coincides with both clavicle starts: the base of the neck. "RFoot" is the
    # ankle (the foot bone starts there). "Neck/Nose" sits at the face, so it maps to COCO's nose.
    keys=("pelvis", "rhip", "rknee", "rankle", "lhip", "lknee", "lankle", "spine", "neck_base",
          "nose", "head", "lshoulder", "lelbow", "lwrist", "rshoulder", "relbow", "rwrist"),
)

_HUMANEVA15 = Skeleton(
    name="humaneva15",
    joint_names=("Pelvis", "Thorax", "LShoulder", "LElbow", "LWrist", "RShoulder", "RElbow",
                 "RWrist", "LHip", "LKnee", "LAnkle", "RHip", "RKnee", "RAnkle", "Head"),
    parents=(-1, 0, 1, 2, 3, 1, 5, 6, 0, 8, 9, 0, 11, 12, 1),
    sides=("C", "C", "L", "L", "L", "R", "R", "R", "L", "L", "L", "R", "R", "R", "C"),
    limbs=_tree_limbs((-1, 0, 1, 2, 3, 1, 5, 6, 0, 8, 9, 0, 11, 12, 1)),
    # HumanEva's "Thorax" is the virtual point between the shoulders (the neck base).
    keys=("pelvis", "neck_base", "lshoulder", "lelbow", "lwrist", "rshoulder", "relbow",
          "rwrist", "lhip", "lknee", "lankle", "rhip", "rknee", "rankle", "head"),
)

_CMU15 = Skeleton(
    name="cmu15",
    joint_names=("Pelvis", "RHip", "RKnee", "RAnkle", "LHip", "LKnee", "LAnkle", "Neck", "Head",
                 "RShoulder", "RElbow", "RWrist", "LShoulder", "LElbow", "LWrist"),
    parents=(-1, 0, 1, 2, 0, 4, 5, 0, 7, 7, 9, 10, 7, 12, 13),
    sides=("C", "R", "R", "R", "L", "L", "L", "C", "C", "R", "R", "R", "L", "L", "L"),
    limbs=_tree_limbs((-1, 0, 1, 2, 0, 4, 5, 0, 7, 7, 9, 10, 7, 12, 13)),
    keys=("pelvis", "rhip", "rknee", "rankle", "lhip", "lknee", "lankle", "neck_base", "head",
          "rshoulder", "relbow", "rwrist", "lshoulder", "lelbow", "lwrist"),
)

_COCO17_PARENTS = (-1, 0, 0, 1, 2, 0, 0, 5, 6, 7, 8, 5, 6, 11, 12, 13, 14)
_COCO17 = Skeleton(
    name="coco17",
    joint_names=("nose", "left_eye", "right_eye", "left_ear", "right_ear", "left_shoulder",
                 "right_shoulder", "left_elbow", "right_elbow", "left_wrist", "right_wrist",
                 "left_hip", "right_hip", "left_knee", "right_knee", "left_ankle", "right_ankle"),
    # COCO keypoints are not a kinematic tree; this tree (rooted at the nose) exists so the
    # dataclass invariants hold. Drawing uses the COCO skeleton pairs below.
    parents=_COCO17_PARENTS,
    sides=("C", "L", "R", "L", "R", "L", "R", "L", "R", "L", "R", "L", "R", "L", "R", "L", "R"),
    limbs=((15, 13), (13, 11), (16, 14), (14, 12), (11, 12), (5, 11), (6, 12), (5, 6), (5, 7),
           (6, 8), (7, 9), (8, 10), (1, 2), (0, 1), (0, 2), (1, 3), (2, 4), (3, 5), (4, 6)),
    keys=("nose", "leye", "reye", "lear", "rear", "lshoulder", "rshoulder", "lelbow", "relbow",
          "lwrist", "rwrist", "lhip", "rhip", "lknee", "rknee", "lankle", "rankle"),
)

SKELETONS: dict[str, Skeleton] = {s.name: s for s in (_H36M17, _HUMANEVA15, _CMU15, _COCO17)}


def get_skeleton(name) -> Skeleton:
    """Look a skeleton up by name; a :class:`Skeleton` passes through unchanged."""
    if isinstance(name, Skeleton):
        return name
    try:
        return SKELETONS[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown skeleton {name!r}; known skeletons: "
                         f"{sorted(SKELETONS)}") from None


def correspondence(src, dst) -> np.ndarray:
    """``(P_dst,)`` int indices into ``src`` joints, such that ``dst_pose = src_pose[..., idx]``.

    Raises ``ValueError`` naming every ``dst`` joint without a counterpart in ``src``.
    """
    s, d = get_skeleton(src), get_skeleton(dst)
    missing = [d.joint_names[j] for j, k in enumerate(d.keys) if k not in s.keys]
    if missing:
        raise ValueError(f"cannot convert {s.name} -> {d.name}: {s.name} has no counterpart for "
                         f"{missing}")
    return np.array([s.keys.index(k) for k in d.keys], dtype=np.int64)


def convert(poses, src, dst):
    """Re-order / select joints from skeleton ``src`` to skeleton ``dst``.

    Args:
      poses: ``(..., C, P_src)`` array (``C`` = 2 or 3; NumPy or JAX, dtype kept).
      src, dst: skeleton names or :class:`Skeleton` objects.
    Returns:
      ``(..., C, P_dst)`` array of the same type.
    """
    s, d = get_skeleton(src), get_skeleton(dst)
    shape = getattr(poses, "shape", None)
    if shape is None:
        poses = np.asarray(poses)
        shape = poses.shape
    if len(shape) < 2 or shape[-1] != s.num_joints:
        raise ValueError(f"poses must have shape (..., C, {s.num_joints}) for {s.name}, "
                         f"got {tuple(shape)}")
    return poses[..., correspondence(s, d)]


# COCO-17 -> semantic keys that have to be synthesised from several detector points.
_COCO_SYNTH = {
    "pelvis": ("lhip", "rhip"),
    "neck_base": ("lshoulder", "rshoulder"),
}
_COCO_FACE = ("nose", "leye", "reye", "lear", "rear")


def from_coco17(keypoints, scores, dst):
    """Turn COCO-17 detections into 2D input and joint weights for skeleton ``dst``.

    Joints with a COCO counterpart copy it. Synthesised joints: pelvis = mid-hips, neck base =
    mid-shoulders (both with weight = min of the two scores), head = mean of the face points
    (nose, eyes, ears) that were detected (score > 0), weight = the min of their scores. Joints
    without any COCO source (for example the H3.6M spine) get weight 0; their coordinates are
    filled with the pelvis/neck midpoint so they stay finite and plausible.

    Args:
      keypoints: ``(F, 17, 2)`` pixels (detector layout: joints before coordinates). Entries
        whose score is 0 may be NaN.
      scores: ``(F, 17)`` detector confidences, finite and ``>= 0`` (0 = missing).
      dst: ``"cmu15"``, ``"h36m17"`` or ``"humaneva15"``.
    Returns:
      ``(x2d, weights)``: ``(F, 2, P)`` float64 and ``(F, P)`` float64 (our coords-first layout).
    """
    d = get_skeleton(dst)
    if d.name == "coco17":
        raise ValueError("dst must be a body skeleton such as 'cmu15', not 'coco17'")
    kp = as_array(keypoints, "keypoints", ndim=3, finite=False).astype(np.float64)
    sc = as_array(scores, "scores", ndim=2, finite=True).astype(np.float64)
    if kp.shape[1:] != (17, 2):
        raise ValueError(f"keypoints must have shape (F, 17, 2), got {kp.shape}")
    if sc.shape != kp.shape[:2]:
        raise ValueError(f"scores must have shape {kp.shape[:2]} to match keypoints, got {sc.shape}")
    if np.any(sc < 0):
        raise ValueError("scores must be >= 0 (0 marks a missing keypoint)")
    bad = (sc > 0) & ~np.all(np.isfinite(kp), axis=-1)
    if np.any(bad):
        f, j = np.argwhere(bad)[0]
        raise ValueError(f"keypoints: non-finite coordinates at frame {f}, joint {j} "
                         f"({_COCO17.joint_names[j]}) whose score is > 0; set its score to 0")
    kp = np.where((sc > 0)[..., None], kp, 0.0)
    coco = _COCO17.keys
    F = kp.shape[0]
    pts, w = {}, {}
    for j, k in enumerate(coco):
        pts[k], w[k] = kp[:, j], sc[:, j]
    for k, (a, b) in _COCO_SYNTH.items():
        pts[k] = 0.5 * (pts[a] + pts[b])
        w[k] = np.minimum(w[a], w[b])
    face_s = np.stack([w[k] for k in _COCO_FACE], axis=1)             # (F, 5)
    face_p = np.stack([pts[k] for k in _COCO_FACE], axis=1)           # (F, 5, 2)
    present = face_s > 0
    n = present.sum(axis=1)
    pts["head"] = (face_p * present[..., None]).sum(axis=1) / np.maximum(n, 1)[:, None]
    w["head"] = np.where(n > 0, np.where(present, face_s, np.inf).min(axis=1), 0.0)
    filler = 0.5 * (pts["pelvis"] + pts["neck_base"])
    x2d = np.zeros((F, 2, d.num_joints))
    weights = np.zeros((F, d.num_joints))
    for j, k in enumerate(d.keys):
        if k in pts:
            x2d[:, :, j], weights[:, j] = pts[k], w[k]
        else:
            x2d[:, :, j] = filler
    return x2d, weights


# -- bones ------------------------------------------------------------------------------------
def bone_matrix(skeleton) -> np.ndarray:
    """``(P, P - 1)`` float: column ``b`` is ``e_child - e_parent`` of bone ``b``, so ``Y @ D``
    (``Y`` ``(3, P)``) are the bone vectors. Bones are ordered by their child joint (every
    joint but the root, in joint order)."""
    sk = get_skeleton(skeleton)
    children = [j for j, p in enumerate(sk.parents) if p >= 0]
    D = np.zeros((sk.num_joints, len(children)))
    for b, j in enumerate(children):
        D[j, b], D[sk.parents[j], b] = 1.0, -1.0
    return D


def mirrored_bones(skeleton) -> np.ndarray:
    """``(P - 1,)`` int: each bone's left/right counterpart (itself for centre bones), in
    :func:`bone_matrix`'s order."""
    sk = get_skeleton(skeleton)
    perm = sk.mirror_permutation()
    children = [j for j, p in enumerate(sk.parents) if p >= 0]
    return np.array([children.index(perm[j]) if sk.parents[perm[j]] == perm[sk.parents[j]]
                     else b for b, j in enumerate(children)])


def bone_lengths(poses, skeleton) -> np.ndarray:
    """``(F, P - 1)`` bone lengths of ``(F, 3, P)`` (or ``(3, P)``: ``(P - 1,)``) poses, in their
    unit, in :func:`bone_matrix`'s order."""
    D = bone_matrix(skeleton)
    Y = as_array(poses, "poses", finite=False)   # a failed frame has NaN bones, not an error
    if Y.ndim not in (2, 3) or Y.shape[-2:] != (3, D.shape[0]):
        raise ValueError(f"poses must be (F, 3, {D.shape[0]}) or (3, {D.shape[0]}) for skeleton "
                         f"{get_skeleton(skeleton).name!r}, got {Y.shape}")
    return np.linalg.norm(Y @ D, axis=-2)


def bone_proportions(poses, skeleton, *, symmetric: bool = True) -> np.ndarray:
    """A body's proportions: each bone's share of the summed bone length, ``(P - 1,)``, summing
    to 1 (scale-free, so any unit and any weak-perspective scale give the same shares).

    The median share over the frames of ``(F, 3, P)`` poses (non-finite or all-zero frames
    left out); ``symmetric`` averages each left/right pair (:func:`mirrored_bones`). From
    mocap of a population it is an anthropometric prior; from one person's lifted frames it
    estimates that person's proportions (:class:`sdm_jax.LiftOptions` ``bone_prior``).
    """
    L = np.atleast_2d(bone_lengths(poses, skeleton))
    total = L.sum(axis=1, keepdims=True)
    ok = np.isfinite(total[:, 0]) & (total[:, 0] > 0)
    if not ok.any():
        raise ValueError("bone_proportions: no frame with finite, non-zero bones")
    share = np.median(L[ok] / total[ok], axis=0)
    if symmetric:
        share = 0.5 * (share + share[mirrored_bones(skeleton)])
    return share / share.sum()


__all__ = ["SKELETONS", "Skeleton", "bone_lengths", "bone_matrix", "bone_proportions", "convert",
           "correspondence", "from_coco17", "get_skeleton", "mirrored_bones"]
