"""Zhou et al.'s convex relaxation of sparse-representation pose lifting (CVPR 2015 / TPAMI 2017).

The non-convex problem ``min_{R, c} 1/2 ||X - R sum_i c_i B_i||^2 + lam ||c||_1`` (R with
orthonormal rows) is relaxed by giving every atom its own ``2 x 3`` block ``M_i = c_i R_i`` and
replacing ``|c_i|`` by the spectral norm ``||M_i||_2`` (the convex envelope of
``|c| ||R||_2`` over such products), so that

    min_M  1/2 || (X - sum_i M_i B_i) S ||_F^2 + lam sum_i ||M_i||_2               (1)

is convex. ``S`` is the residual operator of docs/ALGORITHM.md: it removes the best 2D
translation (the peer code centres ``X`` and uses zero-mean atoms, which is the same thing for
unit weights) and applies per-joint weights (zero = missing joint).

(1) is solved by ADMM on the split ``M = Z``: a ridge-like ``Z`` step in closed form, the
spectral-norm prox per block for ``M`` and a dual ascent step, with the residual-balancing
penalty rule and stopping when both relative residuals are below ``tol``, as the MonoCap code
(``ssr2D3D_alm``) does. Afterwards the blocks are projected onto one shared rotation
(:func:`sync_rotation`). Everything here is a one-frame kernel; callers batch with ``vmap``.

Reverse-mode differentiation through the ADMM loop is not supported (``lax.while_loop``); the
result is meant as an initialisation or a baseline, so callers should ``stop_gradient`` it.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from sdm_jax.camera import complete_rotation, residual_operator


class ConvexResult(NamedTuple):
    """Solution of the convex relaxation for one frame (shapes for ``K`` atoms, ``P`` joints).

    Attributes:
      M: ``(K, 2, 3)`` per-atom blocks (the prox variable, so unused atoms are exactly zero).
      coef: ``(K,)`` ``||M_i||_2``, the magnitude of each atom (>= 0).
      R: ``(2, 3)`` shared camera with orthonormal rows (:func:`sync_rotation` of ``M``).
      rotation: ``(3, 3)`` ``R`` completed with the cross product of its rows.
      coef_signed: ``(K,)`` coefficients of the atoms relative to ``R`` (``M_i ~ coef_signed_i R``).
      Y: ``(3, P)`` ``sum_i coef_signed_i B_i``: the 3D shape in the canonical (atom) frame.
      S3: ``(3, P)`` ``sum_i coef_i Q_i B_i`` with ``Q_i`` the per-atom rotation
        ``[M_i; m_i1 x m_i2] / ||M_i||_2``: the peer's 3D output (camera frame, no shared
        rotation).
      S2: ``(2, P)`` the 2D fit ``sum_i M_i B_i`` (without translation).
      translation: ``(2,)`` weighted mean of ``X - S2`` (so ``X ~ S2 + translation``).
      objective: ``()`` value of (1) at ``M``.
      iterations: ``()`` int32, ADMM iterations run.
      converged: ``()`` bool, both residuals below ``tol``.
      primal_residual: ``()`` ``||M - Z|| / ||Z_prev||`` at the last iteration.
      dual_residual: ``()`` ``rho ||Z - Z_prev|| / ||Z_prev||`` at the last iteration.
      rho: ``()`` final penalty parameter.
    """

    M: jax.Array
    coef: jax.Array
    R: jax.Array
    rotation: jax.Array
    coef_signed: jax.Array
    Y: jax.Array
    S3: jax.Array
    S2: jax.Array
    translation: jax.Array
    objective: jax.Array
    iterations: jax.Array
    converged: jax.Array
    primal_residual: jax.Array
    dual_residual: jax.Array
    rho: jax.Array


# -- small safe helpers -------------------------------------------------------------------------
def _safe_sqrt(x):
    """sqrt with a finite (zero) gradient at x <= 0 (the double-where trick)."""
    pos = x > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, x, 1.0)), 0.0)


def _safe_div(a, b):
    """a / b where b != 0, else 0, without NaN gradients through the unused branch."""
    nz = b != 0
    return jnp.where(nz, a / jnp.where(nz, b, 1.0), 0.0)


def singular_values_2x3(M):
    """Closed-form singular values of a ``(2, 3)`` matrix: ``(s1, s2)`` with ``s1 >= s2 >= 0``.

    From the eigenvalues ``m +- r`` of the 2x2 Gram ``M M^T``. Also returns ``r`` (half the
    eigen-gap, ``()``), needed for the leading singular projector.
    """
    G = M @ M.T
    m = 0.5 * (G[0, 0] + G[1, 1])
    r = _safe_sqrt((0.5 * (G[0, 0] - G[1, 1])) ** 2 + G[0, 1] ** 2)
    return _safe_sqrt(m + r), _safe_sqrt(m - r), r


def prox_spectral_norm(M, tau):
    """Proximal operator of ``tau ||.||_2`` (spectral norm) at a ``(2, 3)`` matrix.

    ``argmin_Z tau ||Z||_2 + 1/2 ||Z - M||_F^2``. By Moreau, it is ``M`` minus its projection on
    the nuclear-norm ball of radius ``tau``; on the singular values ``s1 >= s2`` that *caps* them
    at a level ``t`` with ``sum (s_i - t)_+ = tau`` (it is not the soft threshold, which is the
    prox of the nuclear norm):

    * ``s1 + s2 <= tau``: ``0``;
    * ``s1 - s2 <= tau``: both become ``t = (s1 + s2 - tau) / 2``, i.e. ``t`` times the polar
      factor ``(M M^T)^{-1/2} M``;
    * otherwise only ``s1`` shrinks to ``s1 - tau``: ``(I - tau/s1 u1 u1^T) M``.

    Args:
      M: ``(2, 3)`` float.
      tau: ``()`` float >= 0.
    Returns:
      ``(2, 3)`` same dtype. Finite value and gradient everywhere (including ``M = 0`` and
      repeated singular values).
    """
    s1, s2, r = singular_values_2x3(M)
    G = M @ M.T
    eye = jnp.eye(2, dtype=M.dtype)
    zero_case = s1 + s2 <= tau
    equal_case = (s1 - s2 <= tau) & ~zero_case
    t = 0.5 * (s1 + s2 - tau)
    # (M M^T)^{-1/2} = adj(sqrt G) / det(sqrt G), sqrt G = (G + s1 s2 I) / (s1 + s2).
    sq = (G + s1 * s2 * eye) / jnp.where(equal_case, s1 + s2, 1.0)
    adj = jnp.array([[sq[1, 1], -sq[0, 1]], [-sq[1, 0], sq[0, 0]]])
    polar = _safe_div(1.0, jnp.where(equal_case, s1 * s2, 0.0)) * (adj @ M)
    Z_equal = t * polar
    # Leading eigen-projector of G: (G - (m - r) I) / (2 r); r > 0 in this branch.
    m = 0.5 * (G[0, 0] + G[1, 1])
    use_top = ~zero_case & ~equal_case
    P1 = (G - (m - r) * eye) * _safe_div(1.0, jnp.where(use_top, 2.0 * r, 0.0))
    Z_top = M - _safe_div(tau, jnp.where(use_top, s1, 0.0)) * (P1 @ M)
    out = jnp.where(zero_case, jnp.zeros_like(M), jnp.where(equal_case, Z_equal, Z_top))
    return out.astype(M.dtype)


def sync_rotation(M):
    """Project per-atom blocks onto one shared camera: ``M_i ~ c_i R``.

    Minimises ``sum_i ||M_i - c_i R||^2`` over ``R`` (orthonormal rows) and ``c``; for fixed
    ``R`` the best ``c_i = <M_i, R> / 2``, leaving ``max_R sum_i <M_i, R>^2``. That is solved in
    two closed-form stages: the row space of ``R`` is taken as the top-2 eigenvectors ``Q``
    (3 x 2) of ``sum_i M_i^T M_i`` (exact when the blocks share a row space), then ``R = W Q^T``
    with ``W`` in O(2): ``<M_i, W Q^T> = <T_i, W>`` with ``T_i = M_i Q`` is linear in
    ``(cos, sin)`` for the rotation and for the reflection family, so each family's best
    ``W`` is the top eigenvector of a 2x2 moment; the family with the larger value wins.

    The sign ambiguity ``(R, c) ~ (-R, -c)`` (the same 2D fit, a depth-mirrored 3D pose) is
    resolved as the MonoCap code does: the coefficient of largest magnitude is made positive.

    Args:
      M: ``(K, 2, 3)`` blocks.
    Returns:
      ``(R (2, 3), c (K,))``.
    """
    A = jnp.einsum("kij,kil->jl", M, M)
    _, V = jnp.linalg.eigh(A)
    Q = V[:, ::-1][:, :2]  # (3, 2), top two
    T = M @ Q  # (K, 2, 2)
    g_rot = jnp.stack([T[:, 0, 0] + T[:, 1, 1], T[:, 1, 0] - T[:, 0, 1]], axis=1)
    g_ref = jnp.stack([T[:, 0, 0] - T[:, 1, 1], T[:, 0, 1] + T[:, 1, 0]], axis=1)

    def best(g):
        w, U = jnp.linalg.eigh(g.T @ g)
        return w[-1], U[:, -1]

    v_rot, u_rot = best(g_rot)
    v_ref, u_ref = best(g_ref)
    W_rot = jnp.array([[u_rot[0], -u_rot[1]], [u_rot[1], u_rot[0]]])
    W_ref = jnp.array([[u_ref[0], u_ref[1]], [u_ref[1], -u_ref[0]]])
    W = jnp.where(v_rot >= v_ref, W_rot, W_ref)
    R = W @ Q.T
    c = jnp.einsum("kij,ij->k", M, R) / 2.0
    s = jnp.sign(c[jnp.argmax(jnp.abs(c))])
    s = jnp.where(s == 0, 1.0, s)
    return (s * R).astype(M.dtype), (s * c).astype(M.dtype)


def per_atom_rotations(M):
    """``(K, 2, 3) -> (K, 3, 3)``: ``[M_i; m_i1 x m_i2] / ||M_i||_2`` (zero for a zero block).

    The third row is the cross product of the two scaled rows, as the MonoCap code builds its
    ``info.R`` blocks; when the two singular values differ these are not exact rotations.
    """
    s1 = jax.vmap(lambda m: singular_values_2x3(m)[0])(M)
    Rn = M * _safe_div(1.0, s1)[:, None, None]
    third = jnp.cross(Rn[:, 0], Rn[:, 1])
    return jnp.concatenate([Rn, third[:, None, :]], axis=1)


# -- ADMM -------------------------------------------------------------------------------------
class _State(NamedTuple):
    M: jax.Array  # (2, 3K) prox variable
    Z: jax.Array  # (2, 3K) quadratic variable
    Y: jax.Array  # (2, 3K) multiplier
    rho: jax.Array
    it: jax.Array
    prim: jax.Array
    dual: jax.Array
    done: jax.Array


def _check_shapes(X, B, weights):
    # Shapes are static even under tracing, so these checks also run inside jit/vmap.
    if X.ndim != 2 or X.shape[0] != 2:
        raise ValueError(f"X must have shape (2, P), got {X.shape}")
    if B.ndim != 3 or B.shape[1] != 3:
        raise ValueError(f"B must have shape (K, 3, P), got {B.shape}")
    if B.shape[2] != X.shape[1]:
        raise ValueError(f"X has {X.shape[1]} joints but B has {B.shape[2]}")
    if weights is not None and (weights.ndim != 1 or weights.shape[0] != X.shape[1]):
        raise ValueError(f"weights must have shape ({X.shape[1]},), got {weights.shape}")


def _check_values(**arrays):
    # Finiteness can only be checked on concrete arrays; under tracing the caller's front door
    # (lift) validates with sdm_jax._checks before tracing.
    for name, a in arrays.items():
        if a is None or isinstance(a, jax.core.Tracer):
            continue
        a = np.asarray(a)
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{name} contains NaN or inf; give missing joints zero weight instead")
        if name == "weights" and (np.any(a < 0) or not np.sum(a) > 0):
            raise ValueError("weights must be >= 0 with a positive sum")
        if name == "lam" and float(a) < 0:
            raise ValueError(f"lam must be >= 0, got {float(a)}")


def convex_relaxation(X, B, lam, *, weights=None, max_iter: int = 1000, tol: float = 1e-3,
                      rho=None, adaptive: bool = True, rho_factor: float = 2.0,
                      balance: float = 10.0) -> ConvexResult:
    """Solve the convex relaxation (1) for one frame by ADMM.

    Iteration (unscaled multiplier ``Y``, penalty ``rho``; blocks stacked as ``(2, 3K)``)::

        Z <- (X S S^T B^T + rho M + Y) (B S S^T B^T + rho I)^-1     (Woodbury: P x P, not 3K)
        M_i <- prox_{lam/rho ||.||_2}(Z_i - Y_i / rho)
        Y <- Y + rho (M - Z)

    with relative residuals ``primal = ||M - Z|| / ||Z_prev||``, ``dual = rho ||Z - Z_prev|| /
    ||Z_prev||``; stop when both are below ``tol``; otherwise (``adaptive``) multiply ``rho`` by
    ``rho_factor`` when ``primal > balance * dual`` and divide when ``dual > balance * primal``.

    Args:
      X: ``(2, P)`` 2D joints (any translation; the peer's inputs are divided by the per-frame
        scale of :func:`sdm_jax.camera.normalise_2d`, which is what makes ``lam`` comparable).
      B: ``(K, 3, P)`` atoms (need not be zero-mean: ``S`` removes their mean too).
      lam: ``()`` weight of ``sum_i ||M_i||_2`` (the ``alpha`` of SR: ``|c_i| = ||M_i||_2``).
      weights: ``(P,)`` joint weights >= 0 (zero = missing), default all ones.
      max_iter: iteration cap (static).
      tol: tolerance on both relative residuals.
      rho: initial penalty; default ``1 / mean |X - mean X|`` (scale-aware, as MonoCap).
      adaptive: residual balancing of ``rho``.
      rho_factor, balance: the balancing rule's constants.
    Returns:
      :class:`ConvexResult`.
    """
    X = jnp.asarray(X)
    B = jnp.asarray(B)
    weights = None if weights is None else jnp.asarray(weights)
    _check_shapes(X, B, weights)
    _check_values(X=X, B=B, weights=weights, lam=lam)
    dtype = jnp.result_type(X.dtype, B.dtype, jnp.float32)
    X = X.astype(dtype)
    B = B.astype(dtype)
    K, _, P = B.shape
    w = jnp.ones((P,), dtype) if weights is None else weights.astype(dtype)
    lam = jnp.asarray(lam, dtype)

    S = residual_operator(w)
    Xt = X @ S  # (2, P)
    Bt = B.reshape(3 * K, P) @ S  # (3K, P); row 3i + j = coordinate j of atom i
    e, V = jnp.linalg.eigh(Bt.T @ Bt)  # P x P Gram: the Woodbury core
    e = jnp.maximum(e, 0.0)
    XBt = Xt @ Bt.T  # (2, 3K)
    if rho is None:
        # Unweighted mean |X - mean X| as MonoCap; for weights, over the weighted residual.
        rho0 = 1.0 / jnp.maximum(jnp.mean(jnp.abs(Xt)), jnp.finfo(dtype).tiny)
    else:
        rho0 = jnp.asarray(rho, dtype)

    def z_step(M, Y, rho):
        rhs = XBt + rho * M + Y
        core = ((rhs @ Bt) @ V) / (rho + e)
        return (rhs - (core @ V.T) @ Bt.T) / rho

    prox_all = jax.vmap(prox_spectral_norm, in_axes=(0, None))

    def m_step(Z, Y, rho):
        Q = (Z - Y / rho).reshape(2, K, 3).transpose(1, 0, 2)  # (K, 2, 3)
        Mk = prox_all(Q, lam / rho)
        return Mk.transpose(1, 0, 2).reshape(2, 3 * K)

    def body(st: _State) -> _State:
        Z0 = st.Z
        Z = z_step(st.M, st.Y, st.rho)
        M = m_step(Z, st.Y, st.rho)
        Y = st.Y + st.rho * (M - Z)
        nz0 = jnp.linalg.norm(Z0)
        # The first iteration starts from Z = 0: residuals are undefined (inf), as in MonoCap.
        first = nz0 == 0
        prim = jnp.where(first, jnp.inf, jnp.linalg.norm(M - Z) / jnp.where(first, 1.0, nz0))
        dual = jnp.where(first, jnp.inf,
                         st.rho * jnp.linalg.norm(Z - Z0) / jnp.where(first, 1.0, nz0))
        done = (prim < tol) & (dual < tol)
        if adaptive:
            up = (prim > balance * dual) & ~first
            down = (dual > balance * prim) & ~first
            rho = jnp.where(done, st.rho, jnp.where(up, st.rho * rho_factor,
                                                    jnp.where(down, st.rho / rho_factor, st.rho)))
        else:
            rho = st.rho
        return _State(M, Z, Y, rho, st.it + 1, prim, dual, done)

    def cond(st: _State):
        return (~st.done) & (st.it < max_iter)

    zeros = jnp.zeros((2, 3 * K), dtype)
    inf = jnp.asarray(jnp.inf, dtype)
    st = _State(zeros, zeros, zeros, rho0, jnp.asarray(0, jnp.int32), inf, inf,
                jnp.asarray(False))
    st = jax.lax.while_loop(cond, body, st)

    Mk = st.M.reshape(2, K, 3).transpose(1, 0, 2)
    coef = jax.vmap(lambda m: singular_values_2x3(m)[0])(Mk)
    R, c_signed = sync_rotation(Mk)
    S2 = st.M @ B.reshape(3 * K, P)
    res = (X - S2) @ S
    translation = ((X - S2) @ w) / jnp.sum(w)
    objective = 0.5 * jnp.sum(res**2) + lam * jnp.sum(coef)
    Qk = per_atom_rotations(Mk)
    S3 = jnp.einsum("k,kij,kjp->ip", coef, Qk, B)
    Y3 = jnp.einsum("k,kjp->jp", c_signed, B)
    return ConvexResult(M=Mk, coef=coef, R=R, rotation=complete_rotation(R),
                        coef_signed=c_signed, Y=Y3, S3=S3, S2=S2, translation=translation,
                        objective=objective, iterations=st.it, converged=st.done,
                        primal_residual=st.prim, dual_residual=st.dual, rho=st.rho)


def convex_init(X, Bu, lam, *, weights=None, **admm_kwargs):
    """Start for the alternating SDM/SR solver from the convex relaxation.

    Runs :func:`convex_relaxation` on the sparse atoms ``Bu`` alone and returns the shared
    camera and the signed coefficients of :func:`sync_rotation`, so ``R @ (sum_i cu_i Bu_i)``
    approximates ``sum_i M_i Bu_i`` (the convex 2D fit of ``X``). Of the two sign-equivalent
    solutions ``(R, cu)`` and ``(-R, -cu)`` (identical in 2D, mirrored in depth) the one whose
    largest coefficient is positive is returned.

    Args:
      X: ``(2, P)`` 2D joints.
      Bu: ``(K, 3, P)`` sparse atoms.
      lam: ``()`` the sparsity weight (SR's / SDM's ``alpha``).
      weights: ``(P,)`` joint weights or ``None``.
      **admm_kwargs: passed to :func:`convex_relaxation` (``max_iter``, ``tol``, ``rho``...).
    Returns:
      ``(R (2, 3), cu (K,))``.
    """
    res = convex_relaxation(X, Bu, lam, weights=weights, **admm_kwargs)
    return res.R, res.coef_signed
