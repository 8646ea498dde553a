"""Rotation step: the exact weak-perspective camera for a fixed 3D shape.

Solves ``min_R 1/2 ||(X - R Y) S||^2`` over ``2 x 3`` matrices with orthonormal rows. This is
not the orthogonal Procrustes problem: ``R`` is not square, so ``||R Y S||^2`` depends on ``R``
and ``U V^T`` from the SVD of ``X S S^T Y^T`` is only an approximation. With
``C = Yt Yt^T`` (3, 3) and ``N = Yt Xt^T`` (3, 2), ``Yt = Y S``, ``Xt = X S``, the cost is
``-tr(R N) + 1/2 tr(R C R^T)`` up to a constant, so everything below works on those moments and
costs O(1) per frame whatever the number of joints.

Layout: the closed-form 3x3 helpers index matrix entries explicitly and accept optional trailing
batch axes (``C`` ``(3, 3, *b)``); the three Newton starts ride along one such axis. Products
and reductions are unrolled over the tiny matrix axes: on XLA CPU a reduction over a short axis
compiles to a slow strided loop (the cost is in docs/performance.md).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from sdm_jax.camera import complete_rotation


def moments(X, Y, S):
    """``C (3, 3) = Yt Yt^T`` and ``N (3, 2) = Yt Xt^T`` with ``Yt = Y S``, ``Xt = X S``.

    ``S = None`` means unit weights, where ``S`` is the centring operator ``I - 1 1^T / P``.
    """
    if S is None:
        Yt = Y - jnp.mean(Y, axis=-1, keepdims=True)
        Xt = X - jnp.mean(X, axis=-1, keepdims=True)
    else:
        Yt = Y @ S
        Xt = X @ S
    # broadcast-and-sum rather than matmul: fuses under vmap (see _mm)
    return (jnp.sum(Yt[:, None, :] * Yt[None, :, :], axis=-1),
            jnp.sum(Yt[:, None, :] * Xt[None, :, :], axis=-1))


def _eye(n, like):
    """``I_n`` shaped ``(n, n, 1, ...)`` to broadcast against ``like``'s trailing batch axes."""
    return jnp.eye(n, dtype=like.dtype).reshape((n, n) + (1,) * (like.ndim - 2))


def _t(A):
    """Transpose of the matrix axes only."""
    return jnp.swapaxes(A, 0, 1)


def rotation_cost(R, C, N):
    """``-tr(R N) + 1/2 tr(R C R^T)`` for ``R`` ``(2, 3)``: the rotation step's cost up to a constant."""
    return -jnp.trace(R @ N) + 0.5 * jnp.sum((R @ C) * R)


def _hat(w):
    z = jnp.zeros_like(w[0])
    return jnp.stack([jnp.stack([z, -w[2], w[1]]), jnp.stack([w[2], z, -w[0]]),
                      jnp.stack([-w[1], w[0], z])])


def expm_so3(w):
    """Rodrigues' formula, safe (and differentiable) at ``w = 0``: ``(3, *b) -> (3, 3, *b)``."""
    th2 = w[0] * w[0] + w[1] * w[1] + w[2] * w[2]
    small = th2 < 1e-12
    th2_safe = jnp.where(small, 1.0, th2)
    th = jnp.sqrt(th2_safe)
    a = jnp.where(small, 1.0 - th2 / 6.0, jnp.sin(th) / th)
    b = jnp.where(small, 0.5 - th2 / 24.0, (1.0 - jnp.cos(th)) / th2_safe)
    W = _hat(w)
    return _eye(3, W) + a * W + b * _mm(W, W)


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


def _mm(a, b):
    """Tiny matrix product, unrolled entry by entry: ``(m, k, *b), (k, n, *b) -> (m, n, *b)``.

    Under ``vmap`` a ``jnp.matmul`` of 3x3 operands becomes a batched dot that XLA CPU runs one
    small matrix at a time, and a broadcast-and-sum reduces over a short axis in a slow strided
    loop; the unrolled sums are elementwise work that fuses across the batch.
    """
    m, k, n = a.shape[0], a.shape[1], b.shape[1]
    return jnp.stack([jnp.stack([sum(a[i, l] * b[l, j] for l in range(k)) for j in range(n)])
                      for i in range(m)])


def _sum2(A):
    """Sum over the two leading (matrix) axes, unrolled (see :func:`_mm`)."""
    return sum(A[i, j] for i in range(A.shape[0]) for j in range(A.shape[1]))


def _tr(A):
    return sum(A[i, i] for i in range(A.shape[0]))


def _det3(A):
    return (A[0, 0] * (A[1, 1] * A[2, 2] - A[1, 2] * A[2, 1])
            - A[0, 1] * (A[1, 0] * A[2, 2] - A[1, 2] * A[2, 0])
            + A[0, 2] * (A[1, 0] * A[2, 1] - A[1, 1] * A[2, 0]))


def _adj3(A):
    """Adjugate of a ``(3, 3)`` matrix (``A adj(A) = det(A) I``)."""
    c = lambda i, j: (A[(i + 1) % 3, (j + 1) % 3] * A[(i + 2) % 3, (j + 2) % 3]
                      - A[(i + 1) % 3, (j + 2) % 3] * A[(i + 2) % 3, (j + 1) % 3])
    return jnp.stack([jnp.stack([c(j, i) for j in range(3)]) for i in range(3)])


def sym3_eigvalsh(A):
    """Eigenvalues of a symmetric ``(3, 3)`` matrix in closed form (Smith 1961): ``(3,)`` ascending.

    No LAPACK call, so it vectorises under ``vmap``; absolute accuracy ``O(eps ||A||)``, which is
    all the rotation step needs (it only sets a Levenberg shift).
    """
    q = _tr(A) / 3.0
    p1 = A[0, 1] ** 2 + A[0, 2] ** 2 + A[1, 2] ** 2
    p2 = (A[0, 0] - q) ** 2 + (A[1, 1] - q) ** 2 + (A[2, 2] - q) ** 2 + 2.0 * p1
    p = jnp.sqrt(p2 / 6.0)
    tiny = jnp.finfo(A.dtype).tiny
    Bm = (A - q * _eye(3, A)) / jnp.maximum(p, tiny ** 0.5)
    r = jnp.clip(0.5 * _det3(Bm), -1.0, 1.0)
    phi = jnp.arccos(r) / 3.0
    hi = q + 2.0 * p * jnp.cos(phi)
    lo = q + 2.0 * p * jnp.cos(phi + 2.0 * jnp.pi / 3.0)
    return jnp.stack([lo, 3.0 * q - hi - lo, hi])


def polar_rows(A, fallback):
    """Orthonormal-row polar factor ``(A A^T)^{-1/2} A`` of ``A`` ``(2, 3)`` in closed form.

    Equal to :func:`orthonormalise_rows` (``U V^T`` of the SVD) when ``A`` has rank 2; for a
    rank-deficient ``A`` (no unique answer) ``fallback`` ``(2, 3)`` is returned instead.
    """
    M = _mm(A, _t(A))
    det = M[0, 0] * M[1, 1] - M[0, 1] * M[1, 0]
    tr = M[0, 0] + M[1, 1]
    eps = jnp.finfo(A.dtype).eps
    ok = det > 1e2 * eps * tr * tr
    s = jnp.sqrt(jnp.maximum(det, 0.0))
    t = jnp.sqrt(jnp.maximum(tr + 2.0 * s, jnp.finfo(A.dtype).tiny))
    # sqrt(M) = (M + s I) / t for 2x2 SPD M; its inverse by the 2x2 adjugate
    Sq = (M + s * _eye(2, M)) / t
    dS = jnp.where(ok, Sq[0, 0] * Sq[1, 1] - Sq[0, 1] * Sq[1, 0], 1.0)
    inv = jnp.stack([jnp.stack([Sq[1, 1], -Sq[0, 1]]), jnp.stack([-Sq[1, 0], Sq[0, 0]])]) / dS
    return jnp.where(ok, _mm(inv, A), fallback)


def _rotation_ls_fast(C, N, fallback):
    """:func:`rotation_ls` without LAPACK: ``N^T (C + eps I)^{-1}`` then :func:`polar_rows`.

    ``N``'s columns lie in the range of ``C``, so the tiny ridge only stands in for the
    pseudo-inverse; the result is a Newton start, never the answer by itself.
    """
    Cr = C + (1e-6 * _tr(C) + jnp.finfo(C.dtype).tiny) * _eye(3, C)
    return polar_rows(_mm(_t(N), _adj3(Cr)), fallback)  # adj = det * inverse: the scale drops out


def _cost_q(Q, C, N):
    """:func:`rotation_cost` of ``Q[:2]`` written elementwise (``Q`` ``(3, 3)``)."""
    R = Q[:2]
    return -_sum2(R * _t(N)) + 0.5 * _sum2(_mm(R, C) * R)


def _grad_hess(Q, C, N):
    """Gradient ``(3,)`` and Hessian ``(3, 3)`` at ``w = 0`` of ``w -> cost(expm([w]_x) Q)``.

    With ``Cq = Q C Q^T``, ``A = Q [N | 0]``, ``D = diag(1, 1, 0)`` and ``G = Cq D - A`` the cost
    is, to second order, ``const + tr(W G) + 1/2 tr(W^2 G) + 1/2 tr(W Cq W^T D)``, which gives
    ``g = vex-like(G)`` and ``H = sym(G) - tr(G) I + sum_{i<2} [e_i]^T Cq [e_i]`` below.
    """
    Cq = _mm(_mm(Q, C), _t(Q))
    A = _mm(Q, jnp.concatenate([N, jnp.zeros_like(N[:, :1])], axis=1))
    D = jnp.array([1.0, 1.0, 0.0], C.dtype).reshape((1, 3) + (1,) * (C.ndim - 2))
    G = Cq * D - A
    g = jnp.stack([G[1, 2] - G[2, 1], G[2, 0] - G[0, 2], G[0, 1] - G[1, 0]])
    z = jnp.zeros_like(Cq[0, 0])
    H2 = jnp.stack([jnp.stack([Cq[2, 2], z, -Cq[2, 0]]),
                    jnp.stack([z, Cq[2, 2], -Cq[2, 1]]),
                    jnp.stack([-Cq[0, 2], -Cq[1, 2], Cq[0, 0] + Cq[1, 1]])])
    H = 0.5 * (G + _t(G)) - _tr(G) * _eye(3, G) + H2
    return g, 0.5 * (H + _t(H))


def _select(cands, costs):
    """The candidate ``(n, 3, 3, *b)`` with the lowest cost ``(n, *b)`` (the first of ties)."""
    best = jnp.arange(costs.shape[0]).reshape((-1,) + (1,) * (costs.ndim - 1)) == jnp.argmin(
        costs, axis=0)
    return sum(jnp.where(best[i][None, None], cands[i], 0.0) for i in range(cands.shape[0]))


def _newton_refine(Q, C, N, n_steps):
    """Riemannian Newton on SO(3) with a Levenberg shift and a tiny line search.

    The shift ``max(0, -2 lambda_min(H))`` makes an indefinite Hessian positive definite (it
    flips the most negative curvature to ``|lambda_min|``, like saddle-free Newton), so every
    step is a descent direction; near a minimum it is zero and the step is plain Newton. The
    line search keeps the best of five scales including 0, so the cost never increases.
    Everything is closed-form 3x3 algebra (no LAPACK), which vectorises under ``vmap``.
    """
    # the five line-search scales ride along one more trailing axis, like the starts in
    # rotation_step: one copy of the expm/cost algebra instead of five unrolled ones, which
    # halved this step's program (6,383 -> 3,415 StableHLO lines) at the same speed (compile
    # time barely moved)
    scales = jnp.asarray([1.0, 0.5, 0.25, 0.0625, 0.0], C.dtype)
    floor = 1e-6 * (_tr(C) + jnp.finfo(C.dtype).tiny)
    eye = _eye(3, C)
    Cs, Ns = C[..., None], N[..., None]

    def body(_, Q):
        g, H = _grad_hess(Q, C, N)
        lam = sym3_eigvalsh(H)
        shift = jax.lax.stop_gradient(jnp.maximum(-2.0 * lam[0], 0.0) + floor)
        Hs = H + shift * eye
        det = _det3(Hs)
        det = jnp.where(jnp.abs(det) > jnp.finfo(C.dtype).tiny, det, jnp.finfo(C.dtype).tiny)
        adj = _adj3(Hs)
        step = -jnp.stack([sum(adj[i, j] * g[j] for j in range(3)) for i in range(3)]) / det
        cands = _mm(expm_so3(step[..., None] * scales), Q[..., None])   # (3, 3, *b, 5)
        costs = _cost_q(cands, Cs, Ns)                                   # (*b, 5)
        return _select(jnp.moveaxis(cands, -1, 0), jnp.moveaxis(costs, -1, 0))

    return jax.lax.fori_loop(0, n_steps, body, Q)


def rotation_step(C, N, R_prev, *, method: str = "exact", n_newton: int = 8):
    """One rotation update from the moments.

    Args:
      C: ``(3, 3, *b)`` shape second moment ``Yt Yt^T`` (``*b``: optional trailing batch axes).
      N: ``(3, 2, *b)`` cross moment ``Yt Xt^T``.
      R_prev: ``(2, 3, *b)`` current camera (a candidate, so the cost never increases).
      method: ``"exact"`` (Newton on SO(3) from the previous, SVD and least-squares starts, best
        kept), ``"svd"`` (Procrustes approximation) or ``"ls"`` (least squares then
        orthonormalise, as in the MonoCap code).
      n_newton: Newton steps per start for ``"exact"``.
    Returns:
      ``(2, 3, *b)`` camera with orthonormal rows. If the shape is degenerate (``C = 0``) the previous
      camera is kept.
    """
    if method == "svd":
        R = rotation_svd(C, N)
    elif method == "ls":
        R = rotation_ls(C, N)
    elif method == "exact":
        # same three starts as before, in closed form; a rank-deficient start falls back to R_prev
        # the three starts ride along one more trailing axis, so one Newton loop serves all
        starts = jnp.stack([complete_rotation(R_prev),
                            complete_rotation(polar_rows(_t(N), R_prev)),
                            complete_rotation(_rotation_ls_fast(C, N, R_prev))], axis=-1)
        refined = _newton_refine(starts, C[..., None], N[..., None], n_newton)
        costs = _cost_q(refined, C[..., None], N[..., None])
        # argmin picks the first of ties, i.e. the previous camera when nothing is better.
        R = _select(jnp.moveaxis(refined, -1, 0), jnp.moveaxis(costs, -1, 0))[:2]
    else:
        raise ValueError(f"unknown rotation method {method!r}; use 'exact', 'svd' or 'ls'")
    degenerate = _tr(C) <= jnp.finfo(C.dtype).tiny
    return jnp.where(degenerate, R_prev, R)


def shape_camera(X, Y, S, starts, *, n_newton: int = 4, n_scale: int = 3):
    """The weak-perspective camera that best fits a known 3D shape, at its best scale.

    Minimises ``1/2 ||(X - k R Y) S||^2`` over cameras ``R`` and scales ``k > 0``: a
    weak-perspective PnP for a template shape (lift's ``init="mean"`` uses the dictionary's
    mean training shape). The scale matters: with ``k`` fixed at a wrong value the best rotation
    is biased. From every start at once it alternates the exact rotation step for ``k Y`` and
    the closed-form ``k = tr(R N) / tr(R C R^T)`` (``k`` first set from the 2D and 3D spreads;
    ``n_scale`` rounds after the first step), and keeps the start with the lowest scale-optimal
    cost ``-tr(R N)^2 / (2 tr(R C R^T))``. The starts guard against the rotation cost's local
    minima (a template seen from behind can fit nearly as well); the rounds converge linearly,
    and a start for the SDM solver needs no more than a few.

    Args:
      X: ``(2, P)`` 2D joints; Y: ``(3, P)`` shape; S: ``(P, P)`` residual operator, or ``None``
        for unit weights; starts: ``(n, 2, 3)`` cameras with orthonormal rows.
      n_newton: Newton steps per rotation step; n_scale: scale rounds after the first step.
    Returns:
      ``(2, 3)`` camera with orthonormal rows.
    """
    C, N = moments(X, Y, S)
    Xt = X - jnp.mean(X, axis=-1, keepdims=True) if S is None else X @ S
    tiny = jnp.finfo(C.dtype).tiny
    n = starts.shape[0]
    # the starts ride along a trailing axis (rotation_step's batch layout): one program for all
    Cn = jnp.broadcast_to(C[..., None], (3, 3, n))
    Nn = jnp.broadcast_to(N[..., None], (3, 2, n))

    def trn(R):                                        # tr(R N) per start, (n,)
        return sum(R[i, j] * Nn[j, i] for i in range(2) for j in range(3))

    def quad(R):                                       # tr(R C R^T) per start, (n,)
        return sum(R[i, j] * Cn[j, m] * R[i, m] for i in range(2) for j in range(3)
                   for m in range(3))

    def round_(_, carry):
        R, k = carry
        R = rotation_step(k * k * Cn, k * Nn, R, n_newton=n_newton)
        return R, jnp.maximum(trn(R), tiny) / jnp.maximum(quad(R), tiny)

    # a view keeps two of the three coordinates' energy on average
    k0 = jnp.sqrt(1.5 * jnp.sum(Xt * Xt) / jnp.maximum(_tr(C), tiny))
    R, _ = jax.lax.fori_loop(0, n_scale + 1, round_,
                             (jnp.moveaxis(starts, 0, -1), jnp.full((n,), k0, C.dtype)))
    t = jnp.maximum(trn(R), 0.0)
    cost = -0.5 * t * t / jnp.maximum(quad(R), tiny)
    return jnp.moveaxis(R, -1, 0)[jnp.argmin(cost)]


def riemannian_gradient(R, C, N):
    """Riemannian gradient of the rotation cost at ``Q = complete(R)`` in the Lie algebra (3,).

    Zero (to rounding) at any stationary point; used by tests and diagnostics.
    """
    Q = complete_rotation(R)

    def local(w):
        return rotation_cost((expm_so3(w) @ Q)[:2], C, N)

    return jax.grad(local)(jnp.zeros(3, C.dtype))
