"""Camera model: centring and scale normalisation, weak-perspective projection.

Conventions: 2D joints are ``(2, P)`` (rows u, v), 3D joints ``(3, P)`` (rows x, y, z), joints in
columns. A weak-perspective camera is ``R`` ``(2, 3)`` with orthonormal rows; its full rotation
is ``Q = [r1; r2; r1 x r2]`` (``(3, 3)``, det +1), whose third row is the viewing direction.
"""

from __future__ import annotations

import jax.numpy as jnp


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
    """Full rotation ``(3, 3)`` from a weak-perspective camera ``R`` ``(2, 3)``."""
    return jnp.concatenate([R, jnp.cross(R[0], R[1])[None]], axis=0)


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
