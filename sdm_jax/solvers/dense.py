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
