"""Sparse step: FISTA (accelerated proximal gradient) for lasso-type problems.

Solves ``min_x g(x) + alpha ||x||_1`` for a smooth convex ``g`` with ``L``-Lipschitz gradient.
One problem in, one solution out; batch with ``jax.vmap``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp


def soft_threshold(x, tau):
    """Proximal operator of ``tau * ||.||_1``: ``sign(x) * max(|x| - tau, 0)``, elementwise."""
    return jnp.sign(x) * jnp.maximum(jnp.abs(x) - tau, 0.0)


class FistaResult(NamedTuple):
    x: jax.Array          # (K,) solution
    iterations: jax.Array  # () int32
    converged: jax.Array   # () bool


def fista(grad_fn: Callable[[jax.Array], jax.Array], x0: jax.Array, alpha, L, *,
          max_iter: int = 200, tol: float = 1e-7, restart: bool = True,
          fixed: bool = False) -> FistaResult:
    """FISTA with gradient-based adaptive restart (O'Donoghue & Candes, 2015).

    Args:
      grad_fn: ``x (K,) -> grad g(x) (K,)``.
      x0: ``(K,)`` warm start.
      alpha: ``()`` l1 weight >= 0.
      L: ``()`` Lipschitz constant of ``grad_fn`` (an upper bound is fine; 0 means g is constant).
      max_iter: iteration cap.
      tol: stop when ``||x_k - x_{k-1}||_inf <= tol * max(||x_k||_inf, 1)``.
      restart: reset the momentum whenever it points uphill, which keeps FISTA monotone in
        practice and gives linear convergence on strongly convex pieces.
      fixed: run a ``fori_loop`` of exactly ``max_iter`` (a Python int) iterations, the
        iterate frozen once the stopping test holds: the same values as the early-stopping
        ``while_loop``, and reverse-mode differentiable.

    Returns:
      :class:`FistaResult`; ``x`` has the dtype of ``x0``.
    """
    dtype = x0.dtype
    # L = 0 (e.g. every projected atom vanishes) would divide by zero; any step is then exact.
    step = 1.0 / jnp.maximum(jnp.asarray(L, dtype), jnp.finfo(dtype).tiny ** 0.5)
    thresh = jnp.asarray(alpha, dtype) * step

    def cond(state):
        _, _, _, it, done = state
        return (it < max_iter) & ~done

    def body(state):
        x, y, t, it, _ = state
        x_new = soft_threshold(y - step * grad_fn(y), thresh)
        t_new = 0.5 * (1.0 + jnp.sqrt(1.0 + 4.0 * t * t))
        y_new = x_new + ((t - 1.0) / t_new) * (x_new - x)
        if restart:
            uphill = jnp.vdot(y - x_new, x_new - x) > 0
            y_new = jnp.where(uphill, x_new, y_new)
            t_new = jnp.where(uphill, jnp.ones_like(t_new), t_new)
        change = jnp.max(jnp.abs(x_new - x))
        done = change <= tol * jnp.maximum(jnp.max(jnp.abs(x_new)), 1.0)
        return x_new, y_new, t_new, it + 1, done

    init = (x0, x0, jnp.ones((), dtype), jnp.zeros((), jnp.int32), jnp.zeros((), bool))
    if fixed:
        frozen = lambda _, s: jax.tree.map(lambda a, b: jnp.where(cond(s), a, b), body(s), s)
        x, _, _, it, done = jax.lax.fori_loop(0, int(max_iter), frozen, init)
    else:
        x, _, _, it, done = jax.lax.while_loop(cond, body, init)
    return FistaResult(x=x, iterations=it, converged=done)


def lasso_kkt_violation(A, b, x, alpha, M=None):
    """Largest violation of the lasso optimality conditions (a diagnostic for tests and logs).

    For ``min 1/2 (b - A x)^T M (b - A x) + alpha ||x||_1`` with ``A (m, K)``, ``b (m,)``,
    ``M (m, m)`` (identity when ``None``): with ``g = A^T M (b - A x)``, optimality means
    ``g_k = alpha sign(x_k)`` on the support and ``|g_k| <= alpha`` off it.

    Returns:
      ``()`` the largest violation, in the units of ``alpha``.
    """
    r = b - A @ x
    g = A.T @ (r if M is None else M @ r)
    on = jnp.abs(g - alpha * jnp.sign(x))
    off = jnp.maximum(jnp.abs(g) - alpha, 0.0)
    return jnp.max(jnp.where(x != 0, on, off))
