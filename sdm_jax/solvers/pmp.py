"""Ramakrishna, Kanade and Sheikh's projected matching pursuit (PMP, ECCV 2012).

The 3D pose is ``Y = mean + sum_{i in I} c_i B_i`` seen by a weak-perspective camera
``s R`` (``R`` with orthonormal rows). PMP grows the basis set ``I`` greedily:

1. camera from the current shape (the mean, or, without a mean, the best single atom);
2. pick the unused atom whose *projection* ``s R B_j`` best matches the 2D residual
   (largest ``<r, p_j>^2 / ||p_j||^2``, i.e. largest decrease of a one-atom least-squares step);
3. refit the coefficients of ``I`` under the anthropometric constraint that the *sum of squared
   limb lengths* equals that of the mean (the paper's necessary condition, solvable in closed
   form up to one Lagrange multiplier), alternating with the camera;
4. repeat up to ``n_bases`` times; a step that does not lower the reprojection error is
   rejected and the search stops (per frame, so shapes stay static under ``vmap``).

The coefficient step ``min_c ||A c - b||^2 s.t. ||D c + e||^2 = L`` is a quadratic problem with
one quadratic equality: with ``H = A^T A``, ``G = D^T D``, the minimiser is
``c(l) = (H + l G)^-1 (A^T b - l D^T e)`` for the multiplier ``l`` that solves the secular
equation ``||D c(l) + e||^2 = L`` on the interval where ``H + l G`` is positive definite, on
which that norm is monotone; it is found by bisection after diagonalising ``H^-1/2 G H^-1/2``
once. Everything is a one-frame kernel: batch with ``vmap``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from sdm_jax.camera import complete_rotation, residual_operator
from sdm_jax.solvers.rotation import rotation_ls, rotation_step


class PMPResult(NamedTuple):
    """PMP solution for one frame (``K`` atoms, ``P`` joints, ``n = n_bases``).

    Attributes:
      coef: ``(K,)`` coefficients (zero for atoms not chosen).
      selected: ``(n,)`` int32 atoms in the order chosen; ``-1`` pads unused slots.
      n_selected: ``()`` int32 number of atoms chosen.
      R: ``(2, 3)`` camera rows (orthonormal).
      rotation: ``(3, 3)`` ``R`` completed by the cross product.
      scale: ``()`` weak-perspective scale ``s``.
      Y: ``(3, P)`` ``mean + sum_i coef_i B_i``, canonical frame (camera frame: ``s rotation Y``).
      S2: ``(2, P)`` ``s R Y`` (without translation).
      translation: ``(2,)`` so that ``X ~ S2 + translation``.
      reprojection_error: ``()`` ``1/2 ||(X - s R Y) S||^2`` (weighted, translation removed).
      limb_sq_sum: ``()`` sum of squared limb lengths of ``Y``.
      limb_sq_target: ``()`` the constraint's target (``nan`` when unconstrained).
    """

    coef: jax.Array
    selected: jax.Array
    n_selected: jax.Array
    R: jax.Array
    rotation: jax.Array
    scale: jax.Array
    Y: jax.Array
    S2: jax.Array
    translation: jax.Array
    reprojection_error: jax.Array
    limb_sq_sum: jax.Array
    limb_sq_target: jax.Array


def limb_pairs(parents) -> tuple[tuple[int, int], ...]:
    """Validate a parent tuple and return its ``(parent, child)`` limbs.

    Raises ``ValueError`` unless it is a tree with exactly one root (``-1``) and in-range parents.
    """
    try:
        parents = tuple(int(p) for p in parents)
    except Exception:  # noqa: BLE001 - any failure means not ints
        raise ValueError(f"parents must be a sequence of ints, got {parents!r}") from None
    P = len(parents)
    if sum(p == -1 for p in parents) != 1:
        raise ValueError("parents must contain exactly one root (-1)")
    for j, p in enumerate(parents):
        if p != -1 and not (0 <= p < P) or p == j:
            raise ValueError(f"parents: parent {p} of joint {j} is out of range")
    # Following parents from every joint must reach the root (no cycles).
    for j in range(P):
        seen, k = set(), j
        while parents[k] != -1:
            if k in seen:
                raise ValueError(f"parents: joint {j} is on a cycle")
            seen.add(k)
            k = parents[k]
    return tuple((p, j) for j, p in enumerate(parents) if p >= 0)


def _limbs(Y, limbs):
    """``(..., 3, P) -> (..., 3, L)`` limb vectors child - parent."""
    par = np.array([p for p, _ in limbs])
    chi = np.array([c for _, c in limbs])
    return Y[..., chi] - Y[..., par]


def constrained_lsq(H, a, G, g, e2, target, *, n_bisect: int = 60):
    """``min_c c^T H c - 2 a^T c`` s.t. ``c^T G c + 2 g^T c + e2 = target`` (one frame).

    That is ``||A c - b||^2`` with ``H = A^T A``, ``a = A^T b`` under ``||D c + e||^2 = target``
    with ``G = D^T D``, ``g = D^T e``, ``e2 = ||e||^2``.

    Args:
      H: ``(n, n)`` symmetric positive definite.
      a: ``(n,)``.
      G: ``(n, n)`` symmetric positive semidefinite.
      g: ``(n,)``.
      e2, target: ``()``.
      n_bisect: bisection steps on the multiplier (static).
    Returns:
      ``c`` ``(n,)``. If the target cannot be reached (lengths cannot shrink that far) the
      multiplier saturates and ``c`` minimises the constraint function instead.
    """
    dtype = H.dtype
    L = jnp.linalg.cholesky(H)
    Linv = jax.scipy.linalg.solve_triangular(L, jnp.eye(H.shape[0], dtype=dtype), lower=True)
    Gt = Linv @ G @ Linv.T
    gam, U = jnp.linalg.eigh(0.5 * (Gt + Gt.T))
    gam = jnp.maximum(gam, 0.0)
    T = Linv.T @ U  # c = T y ; T^T H T = I, T^T G T = diag(gam)
    at, gt = T.T @ a, T.T @ g

    def coef(lam):
        return T @ ((at - lam * gt) / (1.0 + lam * gam))

    def phi(lam):
        c = coef(lam)
        return c @ G @ c + 2.0 * g @ c + e2 - target

    gmax = jnp.maximum(gam[-1], jnp.finfo(dtype).tiny)
    lam_lo = -1.0 / gmax  # H + lam G loses definiteness here
    lam_scale = 1.0 / gmax

    def to_lam(v, positive):
        # Positive side: [0, inf) as v/(1-v); negative side: (lam_lo, 0] as lam_lo v.
        return jnp.where(positive, lam_scale * v / (1.0 - v), lam_lo * v)

    positive = phi(jnp.zeros((), dtype)) > 0  # too long: shrink with lam > 0

    def bis(_, lohi):
        lo, hi = lohi
        mid = 0.5 * (lo + hi)
        f = phi(to_lam(mid, positive))
        # phi decreases in lam; on the negative side lam decreases with v.
        go_right = jnp.where(positive, f > 0, f < 0)
        return jnp.where(go_right, mid, lo), jnp.where(go_right, hi, mid)

    one = jnp.asarray(1.0 - 1e-7 if dtype == jnp.float32 else 1.0 - 1e-13, dtype)
    lo, hi = jax.lax.fori_loop(0, n_bisect, bis, (jnp.zeros((), dtype), one))
    lam = to_lam(0.5 * (lo + hi), positive)
    return coef(lam)


def _camera(Xt, Yt, R_prev, s_prev, free_scale: bool, n_alt: int = 3):
    """Weak-perspective camera ``(R (2,3), s ())`` minimising ``||Xt - s R Yt||`` by alternation."""

    def body(_, carry):
        R, s = carry
        C, N = (s * Yt) @ (s * Yt).T, (s * Yt) @ Xt.T
        R = rotation_step(C, N, R)
        RY = R @ Yt
        s_new = jnp.sum(Xt * RY) / jnp.maximum(jnp.sum(RY * RY), jnp.finfo(Yt.dtype).tiny)
        s = jnp.where(free_scale, jnp.maximum(s_new, jnp.finfo(Yt.dtype).tiny), s)
        return R, s

    return jax.lax.fori_loop(0, n_alt, body, (R_prev, s_prev))


class _St(NamedTuple):
    coef: jax.Array
    mask: jax.Array
    order: jax.Array
    n: jax.Array
    R: jax.Array
    s: jax.Array
    err: jax.Array
    stopped: jax.Array


def _check(X, B, mean, weights, limbs):
    if X.ndim != 2 or X.shape[0] != 2:
        raise ValueError(f"X must have shape (2, P), got {X.shape}")
    if B.ndim != 3 or B.shape[1] != 3 or B.shape[2] != X.shape[1]:
        raise ValueError(f"B must have shape (K, 3, {X.shape[1]}), got {B.shape}")
    if mean is not None and mean.shape != (3, X.shape[1]):
        raise ValueError(f"mean must have shape (3, {X.shape[1]}), got {mean.shape}")
    if weights is not None and weights.shape != (X.shape[1],):
        raise ValueError(f"weights must have shape ({X.shape[1]},), got {weights.shape}")
    if len(limbs) + 1 != X.shape[1]:
        raise ValueError(f"parents has {len(limbs) + 1} joints but X has {X.shape[1]}")
    for name, a in (("X", X), ("B", B), ("mean", mean), ("weights", weights)):
        if a is None or isinstance(a, jax.core.Tracer):
            continue
        if not np.all(np.isfinite(np.asarray(a))):
            raise ValueError(f"{name} contains NaN or inf; give missing joints zero weight instead")


def pmp(X, B, parents, *, mean=None, n_bases: int = 10, weights=None, limb_sq_target=None,
        n_inner: int = 5, min_improvement: float = 0.0) -> PMPResult:
    """Projected matching pursuit for one frame.

    Args:
      X: ``(2, P)`` 2D joints (any translation and scale).
      B: ``(K, 3, P)`` bases.
      parents: ``P`` ints, the skeleton tree (``-1`` root); its limbs define the constraint.
      mean: ``(3, P)`` mean shape or ``None`` (then ``Y = sum c_i B_i`` and the first atom is the
        best single-atom fit).
      n_bases: maximum number of atoms chosen (static).
      weights: ``(P,)`` joint weights >= 0 (zero = missing), default ones.
      limb_sq_target: target sum of squared limb lengths (in the units of ``B``); default that of
        ``mean``. Without both, the coefficients are unconstrained least squares and the scale is
        fixed to 1 (it would be redundant with the coefficients).
      n_inner: coefficient/camera alternations after each choice (static).
      min_improvement: a choice must lower the error by this relative amount or the search stops.
    Returns:
      :class:`PMPResult`.
    """
    X = jnp.asarray(X)
    B = jnp.asarray(B)
    mean = None if mean is None else jnp.asarray(mean)
    weights = None if weights is None else jnp.asarray(weights)
    limbs = limb_pairs(parents)
    _check(X, B, mean, weights, limbs)
    K, _, P = B.shape
    n_bases = int(n_bases)
    if not 1 <= n_bases <= K:
        raise ValueError(f"n_bases must be in [1, K={K}], got {n_bases}")
    dtype = jnp.result_type(X.dtype, B.dtype, jnp.float32)
    X, B = X.astype(dtype), B.astype(dtype)
    w = jnp.ones((P,), dtype) if weights is None else weights.astype(dtype)
    mu = jnp.zeros((3, P), dtype) if mean is None else mean.astype(dtype)
    if limb_sq_target is not None:
        target = jnp.asarray(limb_sq_target, dtype)
    elif mean is not None:
        target = jnp.sum(_limbs(mu, limbs) ** 2)
    else:
        target = None
    constrained = target is not None
    free_scale = constrained

    S = residual_operator(w)
    Xt = X @ S
    Bt = B @ S  # (K, 3, P)
    mut = mu @ S
    Dl = _limbs(B, limbs).reshape(K, -1)  # (K, 3L) limb vectors of each atom
    el = _limbs(mu, limbs).reshape(-1)
    tiny = jnp.finfo(dtype).tiny

    def shape_t(coef):
        return mut + jnp.einsum("k,kjp->jp", coef, Bt)

    def error(coef, R, s):
        return 0.5 * jnp.sum((Xt - s * R @ shape_t(coef)) ** 2)

    def coef_step(order, R, s):
        idx = jnp.maximum(order, 0)
        m = (order >= 0).astype(dtype)
        proj = s * jnp.einsum("ij,kjp->kip", R, Bt[idx]).reshape(n_bases, -1) * m[:, None]
        b = (Xt - s * R @ mut).reshape(-1)
        H = proj @ proj.T + jnp.diag(1.0 - m)
        # A tiny ridge keeps the Cholesky defined when chosen projections are collinear.
        H = H + 1e-9 * (jnp.trace(H) / n_bases + tiny) * jnp.eye(n_bases, dtype=dtype)
        a = proj @ b
        if constrained:
            D = Dl[idx] * m[:, None]
            c_red = constrained_lsq(H, a, D @ D.T, D @ el, el @ el, target)
        else:
            c_red = jnp.linalg.solve(H, a)
        return jnp.zeros((K,), dtype).at[idx].add(c_red * m)

    def refit(order, R, s):
        def body(_, carry):
            coef, R, s = carry
            coef = coef_step(order, R, s)
            R, s = _camera(Xt, shape_t(coef), R, s, free_scale)
            return coef, R, s

        return jax.lax.fori_loop(0, n_inner, body, (jnp.zeros((K,), dtype), R, s))

    # -- start: camera of the mean, or the best single atom ------------------------------------
    if mean is not None:
        R0, s0 = _camera(Xt, mut, rotation_ls(mut @ mut.T, mut @ Xt.T), jnp.ones((), dtype),
                         free_scale)
        st = _St(jnp.zeros((K,), dtype), jnp.zeros((K,), bool), jnp.full((n_bases,), -1, jnp.int32),
                 jnp.asarray(0, jnp.int32), R0, s0, error(jnp.zeros((K,), dtype), R0, s0),
                 jnp.asarray(False))
        first = 0
    else:
        def single(Bk):
            R = rotation_ls(Bk @ Bk.T, Bk @ Xt.T)
            RB = R @ Bk
            c = jnp.sum(Xt * RB) / jnp.maximum(jnp.sum(RB * RB), tiny)
            return R, 0.5 * jnp.sum((Xt - c * RB) ** 2)

        Rs, errs = jax.vmap(single)(Bt)
        j0 = jnp.argmin(errs)
        mask = jnp.zeros((K,), bool).at[j0].set(True)
        order = jnp.full((n_bases,), -1, jnp.int32).at[0].set(j0.astype(jnp.int32))
        coef, R, s = refit(order, Rs[j0], jnp.ones((), dtype))
        st = _St(coef, mask, order, jnp.asarray(1, jnp.int32), R, s, error(coef, R, s),
                 jnp.asarray(False))
        first = 1

    def step(i, st: _St) -> _St:
        r = Xt - st.s * st.R @ shape_t(st.coef)
        p = st.s * jnp.einsum("ij,kjp->kip", st.R, Bt)
        score = jnp.sum(r * p, axis=(1, 2)) ** 2 / jnp.maximum(jnp.sum(p * p, axis=(1, 2)), tiny)
        j = jnp.argmax(jnp.where(st.mask, -jnp.inf, score)).astype(jnp.int32)
        mask = st.mask.at[j].set(True)
        order = st.order.at[i].set(j)
        coef, R, s = refit(order, st.R, st.s)
        err = error(coef, R, s)
        accept = (~st.stopped) & (err < st.err * (1.0 - min_improvement)) & jnp.isfinite(err)
        new = _St(coef, mask, order, st.n + 1, R, s, err, st.stopped)
        kept = st._replace(stopped=jnp.asarray(True))
        return jax.tree.map(lambda a, b: jnp.where(accept, a, b), new,
                            jax.tree.map(lambda a, b: jnp.where(st.stopped, a, b), st, kept))

    st = jax.lax.fori_loop(first, n_bases, step, st)
    Y = mu + jnp.einsum("k,kjp->jp", st.coef, B)
    S2 = st.s * st.R @ Y
    translation = ((X - S2) @ w) / jnp.sum(w)
    limb_sq = jnp.sum(_limbs(Y, limbs) ** 2)
    return PMPResult(coef=st.coef, selected=st.order, n_selected=st.n, R=st.R,
                     rotation=complete_rotation(st.R), scale=st.s, Y=Y, S2=S2,
                     translation=translation, reprojection_error=st.err, limb_sq_sum=limb_sq,
                     limb_sq_target=jnp.asarray(jnp.nan, dtype) if target is None else target)
