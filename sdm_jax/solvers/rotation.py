"""Rotation step: the exact weak-perspective camera for a fixed 3D shape.

Solves ``min_R 1/2 ||(X - R Y) S||^2`` over ``2 x 3`` matrices with orthonormal rows. This is
not the orthogonal Procrustes problem: ``R`` is not square, so ``||R Y S||^2`` depends on ``R``
and ``U V^T`` from the SVD of ``X S S^T Y^T`` is only an approximation. With
``C = Yt Yt^T`` (3, 3) and ``N = Yt Xt^T`` (3, 2), ``Yt = Y S``, ``Xt = X S``, the cost is
``-tr(R N) + 1/2 tr(R C R^T)`` up to a constant, so everything below works on those moments and
costs O(1) per frame whatever the number of joints.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from sdm_jax.camera import complete_rotation


def moments(X, Y, S):
    """``C (3, 3) = Yt Yt^T`` and ``N (3, 2) = Yt Xt^T`` with ``Yt = Y S``, ``Xt = X S``."""
    Yt = Y @ S
    Xt = X @ S
    return Yt @ Yt.T, Yt @ Xt.T


def rotation_cost(R, C, N):
    """``-tr(R N) + 1/2 tr(R C R^T)`` for ``R`` ``(2, 3)``: the rotation step's cost up to a constant."""
    return -jnp.trace(R @ N) + 0.5 * jnp.sum((R @ C) * R)


def _hat(w):
    z = jnp.zeros((), w.dtype)
    return jnp.array([[z, -w[2], w[1]], [w[2], z, -w[0]], [-w[1], w[0], z]])


def expm_so3(w):
    """Rodrigues' formula, safe (and differentiable) at ``w = 0``: ``(3,) -> (3, 3)``."""
    th2 = jnp.sum(w * w)
    small = th2 < 1e-12
    th2_safe = jnp.where(small, 1.0, th2)
    th = jnp.sqrt(th2_safe)
    a = jnp.where(small, 1.0 - th2 / 6.0, jnp.sin(th) / th)
    b = jnp.where(small, 0.5 - th2 / 24.0, (1.0 - jnp.cos(th)) / th2_safe)
    W = _hat(w)
    return jnp.eye(3, dtype=w.dtype) + a * W + b * (W @ W)


def orthonormalise_rows(A):
    """Nearest ``(2, 3)`` matrix with orthonormal rows to ``A`` ``(2, 3)`` (polar factor via SVD)."""
    U, _, Vt = jnp.linalg.svd(A, full_matrices=False)
    return U @ Vt


def rotation_svd(C, N):
    """The Procrustes approximation ``U V^T`` of ``Xt Yt^T = N^T`` (what many codes use)."""
    del C
    return orthonormalise_rows(N.T)


def rotation_ls(C, N):
    """Least squares ``R = Xt Yt^T (Yt Yt^T)^+`` then orthonormalised rows (MonoCap's update)."""
    evals, evecs = jnp.linalg.eigh(C)
    tiny = jnp.finfo(C.dtype).eps * 10 * jnp.maximum(evals[-1], jnp.finfo(C.dtype).tiny)
    inv = jnp.where(evals > tiny, 1.0 / jnp.where(evals > tiny, evals, 1.0), 0.0)
    A = N.T @ (evecs * inv) @ evecs.T
    return orthonormalise_rows(A)


def _newton_refine(Q, C, N, n_steps):
    """Riemannian (saddle-free) Newton on SO(3) with a tiny line search; never increases the cost."""

    def local(w, Q):
        W = _hat(w)
        # Second-order expansion of expm: exact gradient and Hessian at w = 0.
        Qw = (jnp.eye(3, dtype=Q.dtype) + W + 0.5 * W @ W) @ Q
        return rotation_cost(Qw[:2], C, N)

    grad = jax.grad(local)
    hess = jax.hessian(local)
    scales = jnp.array([1.0, 0.5, 0.25, 0.0625, 0.0], C.dtype)
    zero = jnp.zeros(3, C.dtype)

    def body(_, Q):
        g = grad(zero, Q)
        H = hess(zero, Q)
        H = 0.5 * (H + H.T)
        lam, U = jnp.linalg.eigh(H)
        floor = 1e-9 * (jnp.trace(C) + jnp.finfo(C.dtype).tiny)
        # |lambda| turns saddle directions into descent directions (saddle-free Newton).
        step = -(U / jnp.maximum(jnp.abs(lam), floor)) @ (U.T @ g)
        cands = jax.vmap(lambda s: expm_so3(s * step) @ Q)(scales)
        costs = jax.vmap(lambda Qc: rotation_cost(Qc[:2], C, N))(cands)
        return cands[jnp.argmin(costs)]

    return jax.lax.fori_loop(0, n_steps, body, Q)


def rotation_step(C, N, R_prev, *, method: str = "exact", n_newton: int = 8):
    """One rotation update from the moments.

    Args:
      C: ``(3, 3)`` shape second moment ``Yt Yt^T``.
      N: ``(3, 2)`` cross moment ``Yt Xt^T``.
      R_prev: ``(2, 3)`` current camera (a candidate, so the cost never increases).
      method: ``"exact"`` (Newton on SO(3) from the previous, SVD and least-squares starts, best
        kept), ``"svd"`` (Procrustes approximation) or ``"ls"`` (least squares then
        orthonormalise, as in the MonoCap code).
      n_newton: Newton steps per start for ``"exact"``.
    Returns:
      ``(2, 3)`` camera with orthonormal rows. If the shape is degenerate (``C = 0``) the previous
      camera is kept.
    """
    if method == "svd":
        R = rotation_svd(C, N)
    elif method == "ls":
        R = rotation_ls(C, N)
    elif method == "exact":
        starts = jnp.stack([complete_rotation(R_prev), complete_rotation(rotation_svd(C, N)),
                            complete_rotation(rotation_ls(C, N))])
        refined = jax.vmap(lambda Q: _newton_refine(Q, C, N, n_newton))(starts)
        costs = jax.vmap(lambda Q: rotation_cost(Q[:2], C, N))(refined)
        # argmin picks the first of ties, i.e. the previous camera when nothing is better.
        R = refined[jnp.argmin(costs)][:2]
    else:
        raise ValueError(f"unknown rotation method {method!r}; use 'exact', 'svd' or 'ls'")
    degenerate = jnp.trace(C) <= jnp.finfo(C.dtype).tiny
    return jnp.where(degenerate, R_prev, R)


def riemannian_gradient(R, C, N):
    """Riemannian gradient of the rotation cost at ``Q = complete(R)`` in the Lie algebra (3,).

    Zero (to rounding) at any stationary point; used by tests and diagnostics.
    """
    Q = complete_rotation(R)

    def local(w):
        return rotation_cost((expm_so3(w) @ Q)[:2], C, N)

    return jax.grad(local)(jnp.zeros(3, C.dtype))
