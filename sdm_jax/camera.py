"""Camera model: centring and scale normalisation, weak-perspective projection.

Conventions: 2D joints are ``(2, P)`` (rows u, v), 3D joints ``(3, P)`` (rows x, y, z), joints in
columns. A weak-perspective camera is ``R`` ``(2, 3)`` with orthonormal rows; its full rotation
is ``Q = [r1; r2; r1 x r2]`` (``(3, 3)``, det +1), whose third row is the viewing direction.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np


def weighted_centre(X, w):
    """Weighted mean over joints.

    Args:
      X: ``(D, P)`` joints.
      w: ``(P,)`` weights >= 0 with a positive sum.
    Returns:
      ``(D,)`` centre.
    """
    return (X @ w) / jnp.sum(w)


def normalise_2d(X, w):
    """Centre and scale 2D joints the way Zhou et al.'s code does (per frame).

    ``scale`` is the mean over the two image axes of the (weighted, population) standard
    deviation over joints, so a 2D pose of any size becomes O(1) and ``alpha``/``beta`` mean the
    same thing for every frame.

    Args:
      X: ``(2, P)`` 2D joints in any units.
      w: ``(P,)`` joint weights.
    Returns:
      ``(Xn (2, P), centre (2,), scale ())`` with ``X = Xn * scale + centre[:, None]``.
    """
    c = weighted_centre(X, w)
    Xc = X - c[:, None]
    var = (Xc**2 @ w) / jnp.sum(w)
    scale = jnp.mean(jnp.sqrt(var))
    return Xc / scale, c, scale


def normalise_3d(Y):
    """Centre a 3D pose (mean over joints) and scale it to unit RMS per coordinate.

    Args:
      Y: ``(3, P)`` 3D joints.
    Returns:
      ``(Yn (3, P), centre (3,), scale ())`` with ``Y = Yn * scale + centre[:, None]``.
    """
    c = jnp.mean(Y, axis=1)
    Yc = Y - c[:, None]
    scale = jnp.sqrt(jnp.mean(Yc**2))
    return Yc / scale, c, scale


def complete_rotation(R):
    """Full rotation ``(3, 3, *b)`` from a weak-perspective camera ``R`` ``(2, 3, *b)``."""
    return jnp.concatenate([R, jnp.cross(R[0], R[1], axis=0)[None]], axis=0)


def project(R, Y):
    """Weak-perspective (scaled orthographic, unit scale) projection ``R Y``: ``(2,3),(3,P)->(2,P)``."""
    return R @ Y


def residual_operator(w):
    """The ``(P, P)`` operator ``S = (I - w 1^T / sum w) diag(sqrt w)`` of docs/ALGORITHM.md.

    Right-multiplying a 2D residual by ``S`` removes the best 2D translation (exactly, for any
    weights) and applies the per-joint weights, so ``||(X - R Y) S||^2`` is the weighted
    reprojection error minimised over translation.
    """
    P = w.shape[0]
    H = jnp.eye(P, dtype=w.dtype) - jnp.outer(w, jnp.ones_like(w)) / jnp.sum(w)
    return H * jnp.sqrt(w)[None, :]


def body_frame(Y, keys):
    """Rotation ``Q`` ``(3, 3)`` taking a pose to the canonical body frame of sdm_jax.

    Canonical frame (camera convention): x = the subject's left, y = down (head to feet),
    z = x cross y = the subject's back, so the identity camera ``R = [I|0]`` sees an upright
    body facing it, image y pointing down as in pixel coordinates. Built from semantic joint
    keys (``"lhip"``, ``"rshoulder"``, ``"head"``, ``"lankle"``, ...) of
    :mod:`sdm_jax.skeletons`; ``Q @ Y`` is the pose in that frame.

    Args:
      Y: ``(3, P)`` a (mean) pose in any orientation; keys: ``P`` joint keys.
    Returns:
      ``(3, 3)`` proper rotation (NumPy).
    """
    Y = np.asarray(Y, np.float64)
    keys = list(keys)

    def mean_of(names):
        idx = [i for i, k in enumerate(keys) if k in names]
        if not idx:
            raise ValueError(f"body_frame needs joints among {sorted(names)}; skeleton has {keys}")
        return Y[:, idx].mean(axis=1)

    left = mean_of({"lhip", "lshoulder"}) - mean_of({"rhip", "rshoulder"})
    down = mean_of({"lankle", "rankle", "lknee", "rknee"}) - mean_of({"head", "neck_base", "nose"})
    y = down / np.linalg.norm(down)
    x = left - (left @ y) * y
    x /= np.linalg.norm(x)
    return np.stack([x, y, np.cross(x, y)])


def kabsch_cameras(poses, shape):
    """``(F, 2, 3)`` float64: per frame, the first two rows of the rotation that best maps
    ``shape`` onto the pose (Kabsch: least squares over rotations, both centred over joints).

    With ``poses`` camera-frame 3D poses and ``shape`` a dictionary's mean training shape, these
    are the frames' true weak-perspective cameras relative to the dictionary's frame: a training
    target (:mod:`sdm_jax.start`) and a diagnostic start, never available at test time.

    Args:
      poses: ``(F, 3, P)``; shape: ``(3, P)``.
    """
    shape = np.asarray(shape, np.float64)
    poses = np.asarray(poses, np.float64)
    if poses.ndim != 3 or shape.shape != poses.shape[1:] or shape.shape[0] != 3:
        raise ValueError(f"the shape is {shape.shape} and the poses {poses.shape[1:]}: both must "
                         "be (3, P) with the same P")
    shape = shape - shape.mean(axis=1, keepdims=True)
    gt = poses - poses.mean(axis=2, keepdims=True)
    U, _, Vt = np.linalg.svd(np.einsum("fdp,ep->fde", gt, shape))
    d = np.sign(np.linalg.det(U @ Vt))
    U[:, :, 2] *= d[:, None]
    return (U @ Vt)[:, :2]


def camera_angle_deg(Ra, Rb):
    """``(F,)`` float64 degrees: the angle of the rotation between two sets of weak-perspective
    cameras ``(F, 2, 3)`` (each completed to a full rotation, third row ``r1 x r2``)."""
    full = lambda R: np.concatenate([R, np.cross(R[:, 0], R[:, 1])[:, None]], axis=1)
    Qa, Qb = full(np.asarray(Ra, np.float64)), full(np.asarray(Rb, np.float64))
    c = (np.einsum("fij,fij->f", Qa, Qb) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))
