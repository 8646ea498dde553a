"""Dense step: closed-form ridge for the deformation codes, in its cheap 2P x 2P form.

With ``A`` the ``(m, K)`` matrix of projected atoms (``m = 2P``), the minimiser of
``1/2||r - A c||^2 + beta/2 ||c||^2`` is ``(A^T A + beta I)^-1 A^T r = A^T (A A^T + beta I)^-1 r``;
the right-hand form needs one ``m x m`` factorisation instead of ``K x K``.
"""

from __future__ import annotations

import jax.numpy as jnp


class RidgeFactor:
    """Spectral factorisation of ``G = A A^T`` (``(m, m)``, symmetric PSD), for one ``beta``.

    Holds what both the ridge solve and the metric ``M = beta (G + beta I)^-1`` of the reduced
    lasso need, from a single ``eigh``. ``beta = 0`` with a singular ``G`` is handled as the
    pseudo-inverse limit, never as inf/NaN.
    """

    def __init__(self, G, beta):
        lam, U = jnp.linalg.eigh(0.5 * (G + G.T))
        lam = jnp.maximum(lam, 0.0)
        scale = jnp.maximum(lam[-1], 1.0)
        denom = lam + beta
        ok = denom > 1e3 * jnp.finfo(G.dtype).eps * scale
        self.U = U
        self.inv = jnp.where(ok, 1.0 / jnp.where(ok, denom, 1.0), 0.0)   # (G + beta I)^+
        self.metric = jnp.where(ok, beta * self.inv, 1.0)                 # beta (G + beta I)^-1

    def solve(self, r):
        """``(G + beta I)^-1 r`` for ``r`` ``(m,)``."""
        return self.U @ (self.inv * (self.U.T @ r))

    def apply_metric(self, r):
        """``M r`` with ``M = beta (G + beta I)^-1``."""
        return self.U @ (self.metric * (self.U.T @ r))

    def sqrt_metric(self):
        """``M^{1/2}`` ``(m, m)``."""
        return (self.U * jnp.sqrt(self.metric)) @ self.U.T


def ridge(A, r, beta):
    """Ridge solution ``c = argmin 1/2||r - A c||^2 + beta/2||c||^2`` via the ``(m, m)`` system.

    Args:
      A: ``(m, K)``; r: ``(m,)``; beta: ``()`` >= 0.
    Returns:
      ``(K,)``.
    """
    return A.T @ RidgeFactor(A @ A.T, beta).solve(r)


def spd_inverse(A):
    """Inverse of a symmetric positive definite ``(m, m)`` matrix by Gauss-Jordan sweeps.

    No pivoting is needed: every pivot is a Schur-complement diagonal of an SPD matrix, hence
    positive (``>= beta`` for ``A = G + beta I``), and the method is backward stable like
    Cholesky. It is written as ``m`` elementwise rank-one updates with static indices, so under
    ``vmap`` it is fused vector work instead of one LAPACK call per frame (batched ``eigh`` of
    34 x 34 costs about 300 us per matrix on XLA CPU; this about 10).

    Args:
      A: ``(m, m)`` SPD.
    Returns:
      ``(m, m)`` symmetric ``A^-1``.
    """
    m = A.shape[-1]
    idx = jnp.arange(m)
    for k in range(m):
        p = A[k, k]
        row = A[k] / p
        col = A[:, k]
        upd = A - col[:, None] * row[None, :]
        upd = jnp.where(idx[:, None] == k, row[None, :], upd)
        upd = jnp.where(idx[None, :] == k, -col[:, None] / p, upd)
        A = jnp.where((idx[:, None] == k) & (idx[None, :] == k), 1.0 / p, upd)
    return 0.5 * (A + A.T)


def lambda_max_bound(Z, power: int = 3):
    """Upper bound on the largest eigenvalue of ``Z`` ``(m, m)``, similar to a PSD matrix.

    ``lambda_max <= tr(Z^(2^power))^(1/2^power)`` (the sum of the ``2^power``-th powers of the
    nonnegative eigenvalues), from ``power - 1`` squarings. It is never below ``lambda_max``, so
    it is a safe FISTA step, and at most ``m^(1/2^power)`` times too large (1.55 for m = 34,
    power = 3); on Human3.6M frames the median excess is 1 %. ``Z = M G`` with ``M``, ``G`` PSD
    qualifies (it is similar to ``M^1/2 G M^1/2``).

    Args:
      Z: ``(m, m)``; power: >= 1.
    Returns:
      ``()`` bound (0 for ``Z = 0``).
    """
    t = jnp.trace(Z)
    safe = jnp.where(t > 0, t, 1.0)
    Zs = Z / safe  # eigenvalues in [0, 1]: no overflow in the powers
    for _ in range(power - 1):
        Zs = Zs @ Zs
    s = jnp.sum(Zs * Zs.T)  # tr(Zs^2) for the last squaring without forming it
    return jnp.where(t > 0, t * jnp.maximum(s, 0.0) ** (1.0 / 2 ** power), 0.0)
