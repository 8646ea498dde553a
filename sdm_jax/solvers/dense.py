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


def ridge(A, r, beta):
    """Ridge solution ``c = argmin 1/2||r - A c||^2 + beta/2||c||^2`` via the ``(m, m)`` system.

    Args:
      A: ``(m, K)``; r: ``(m,)``; beta: ``()`` >= 0.
    Returns:
      ``(K,)``.
    """
    return A.T @ RidgeFactor(A @ A.T, beta).solve(r)


def _gauss_jordan(A):
    """In-place Gauss-Jordan inverse of a tiny SPD ``(b, b)`` block, one pivot at a time.

    Each sweep is the single rank-one update ``A - u v^T`` with ``u = A[:, k] - e_k`` and
    ``v = (A[k] + e_k) / A[k, k]``, which writes the pivot row and column too (no masked
    selects over the matrix).
    """
    b = A.shape[-1]
    ek = jnp.eye(b, dtype=A.dtype)
    for k in range(b):
        u = A[:, k] - ek[k]
        v = (A[k] + ek[k]) / A[k, k]
        A = A - u[:, None] * v[None, :]
    return A


# Pivot block size of spd_inverse: each sweep reads and writes the whole matrix once, so fewer,
# wider sweeps win until the block's own inverse costs more; 4 is the fastest for m = 34
# (block sizes compared in docs/performance.md).
_SPD_BLOCK = 4


def spd_inverse(A, block: int = _SPD_BLOCK):
    """Inverse of a symmetric positive definite ``(m, m)`` matrix by block Gauss-Jordan sweeps.

    No pivoting is needed: every pivot block is a Schur-complement diagonal block of an SPD
    matrix, hence SPD, and after scaling ``A`` to unit diagonal (done first, undone at the end)
    its eigenvalues lie in ``(0, block]``, so the sweeps lose only about a digit to
    cancellation. Sweep ``K`` (``b = block`` consecutive indices, ``E = I[:, K]``)
    is the rank-``b`` update ``A - (A[:, K] - E) P^-1 (A[K, :] + E^T)`` with ``P = A[K, K]``,
    which also writes the pivot rows and columns. It is written with static indices, so under
    ``vmap`` it is fused vector work instead of one LAPACK call per frame, which is far slower on
    XLA CPU (docs/performance.md) and cannot run in two scheduler threads at once.

    Args:
      A: ``(m, m)`` SPD; block: pivot block size (>= 1).
    Returns:
      ``(m, m)`` symmetric ``A^-1``.
    """
    m = A.shape[-1]
    eye = jnp.eye(m, dtype=A.dtype)
    # unit diagonal first: the update's "- E" and "+ E^T" are O(1), so at other scales the
    # pivot entries would come out as differences of large numbers (A = 64 I lost 4 digits)
    d = 1.0 / jnp.sqrt(jnp.diagonal(A))
    A = A * d[:, None] * d[None, :]
    for k in range(0, m, block):
        K = slice(k, min(k + block, m))
        E = eye[:, K]                                      # (m, b)
        W = _gauss_jordan(A[K, K]) @ (A[K, :] + E.T)       # (b, m)
        U = A[:, K] - E
        # the b rank-one terms summed elementwise: one fused pass over A
        A = A - sum(U[:, i, None] * W[i, None, :] for i in range(U.shape[1]))
    A = A * d[:, None] * d[None, :]
    return 0.5 * (A + A.T)


def lambda_max_bound(Z, power: int = 3):
    """Upper bound on the largest eigenvalue of ``Z`` ``(m, m)``, similar to a PSD matrix.

    ``lambda_max <= tr(Z^(2^power))^(1/2^power)`` (the sum of the ``2^power``-th powers of the
    nonnegative eigenvalues), from ``power - 1`` squarings. It is never below ``lambda_max``, so
    it is a safe FISTA step, and at most ``m^(1/2^power)`` times too large (1.55 for m = 34,
    power = 3), and in practice far less (docs/performance.md). ``Z = M G`` with ``M``, ``G`` PSD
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
