"""The SDM and SR objectives (paper Eq. 3-4 and Eq. 2-2), as plain functions of one frame.

See docs/ALGORITHM.md for the conventions (translation profiled out by ``S``, ``beta/2``).
"""

from __future__ import annotations

import jax.numpy as jnp

from sdm_jax.camera import residual_operator


def compose(cu, cv, Bu, Bv=None):
    """``Y = sum_k cu[k] Bu[k] + sum_k cv[k] Bv[k]``: ``(K,), (Kv,), (K,3,P), (Kv,3,P) -> (3,P)``."""
    Y = jnp.tensordot(cu, Bu, axes=1)
    if Bv is not None and Bv.shape[0] > 0:
        Y = Y + jnp.tensordot(cv, Bv, axes=1)
    return Y


def penalised(r, cu, cv, alpha, beta):
    """``1/2||r||^2 + alpha||cu||_1 + beta/2||cv||^2`` for a residual ``r`` of any shape, codes
    ``(K,)``, ``(Kv,)`` (``Kv = 0`` for SR): the one definition of the SDM objective's form,
    which every solver evaluates."""
    return 0.5 * jnp.sum(r * r) + alpha * jnp.sum(jnp.abs(cu)) + 0.5 * beta * jnp.sum(cv * cv)


def sdm_objective(X, R, cu, cv, Bu, Bv, alpha, beta, w=None):
    """SDM objective ``1/2||(X - R Y) S||^2 + alpha||cu||_1 + beta/2||cv||^2``.

    Args:
      X: ``(2, P)`` 2D joints; R: ``(2, 3)`` camera; cu: ``(K,)``; cv: ``(Kv,)``;
      Bu: ``(K, 3, P)``; Bv: ``(Kv, 3, P)``; alpha, beta: ``()`` >= 0; w: ``(P,)`` weights
      (ones when ``None``).
    Returns:
      ``()`` objective value.
    """
    if w is None:
        w = jnp.ones(X.shape[1], X.dtype)
    S = residual_operator(w)
    r = (X - R @ compose(cu, cv, Bu, Bv)) @ S
    return penalised(r, cu, cv if Bv is not None else jnp.zeros((0,), X.dtype), alpha, beta)


def sr_objective(X, R, c, B, alpha, w=None):
    """Sparse-representation objective ``1/2||(X - R sum c_k B_k) S||^2 + alpha||c||_1``."""
    return sdm_objective(X, R, c, jnp.zeros((0,), X.dtype), B, None, alpha, 0.0, w)
