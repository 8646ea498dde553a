"""Independent NumPy/SciPy reference of SDM inference (Algorithm 1 of docs/ALGORITHM.md).

This module is the yardstick the JAX solver is tested against and the CPU speed baseline of the
throughput benchmark, so it deliberately imports nothing from ``sdm_jax``: a bug shared by both
would otherwise be invisible.

Problem (one frame; ``X`` (2, P), atoms ``Bu`` (K, 3, P), ``Bv`` (Kv, 3, P) or ``None``)::

    Y = sum_k cu[k] Bu[k] + sum_k cv[k] Bv[k]
    f = 1/2 ||(X - R Y) S||^2 + alpha ||cu||_1 + beta/2 ||cv||^2
    S = (I - w 1^T / sum w) diag(sqrt w)

with ``R`` (2, 3) having orthonormal rows. ``S`` removes the weighted 2D mean (the translation is
profiled out) and applies the joint weights; it is never formed as a P x P matrix here except in
tests, it is applied as "subtract the weighted mean, multiply by sqrt(w)".

Two code paths, sharing only the rotation kernel:

* :func:`solve_frame` -- the *reference*: an exact joint (cu, cv) step (FISTA to a 1e-12 KKT
  tolerance, then an exact active-set polish) and a *global* rotation step (Riemannian Newton from
  a fixed 60-rotation grid plus the previous, SVD and least-squares starts).
* :func:`solve_batch` -- the *baseline*: the same algorithm vectorised over frames, with matrix-
  matrix products against the shared dictionary, FISTA with a fixed inner budget and per-frame
  masks, and float32 or float64 arithmetic.
"""

from __future__ import annotations

import numbers
import time
import warnings

import numpy as np
from scipy.spatial.transform import Rotation

__all__ = [
    "coefficient_step",
    "objective",
    "rotation_objective",
    "rotation_step",
    "solve_batch",
    "solve_frame",
    "synthesize",
]

# ------------------------------------------------------------------------------------------
# validation (own copy: this module must not depend on sdm_jax)
# ------------------------------------------------------------------------------------------


def _arr(x, name, ndim=None, shape=None, dtype=np.float64):
    try:
        a = np.asarray(x)
    except Exception as exc:  # noqa: BLE001 - any conversion failure is the caller's input
        raise ValueError(f"{name}: could not be converted to an array ({exc})") from None
    if a.dtype == object or not (np.issubdtype(a.dtype, np.number) or a.dtype == bool):
        raise ValueError(f"{name}: expected a numeric array, got dtype={a.dtype}")
    if np.iscomplexobj(a):
        raise ValueError(f"{name}: complex values are not supported")
    a = a.astype(dtype, copy=False)
    if ndim is not None and a.ndim != ndim:
        raise ValueError(f"{name}: expected rank {ndim}, got shape {a.shape}")
    if shape is not None:
        for i, (got, want) in enumerate(zip(a.shape, shape)):
            if want is not None and got != want:
                raise ValueError(f"{name}: expected shape {_fmt(shape)}, got {a.shape} "
                                 f"(axis {i})")
    if a.size and not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: contains NaN or inf")
    return a


def _fmt(shape):
    return "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"


def _scalar(v, name):
    if isinstance(v, bool) or not isinstance(v, numbers.Real | np.generic | np.ndarray):
        # one error type for every bad input
        raise ValueError(f"{name} must be a real number >= 0, got {v!r}")  # noqa: TRY004
    v = np.asarray(v)
    if v.ndim != 0 or not np.isfinite(v) or v < 0:
        raise ValueError(f"{name} must be a finite real number >= 0, got {v!r}")
    return float(v)


def _check_dicts(Bu, Bv, dtype=np.float64):
    Bu = _arr(Bu, "Bu", ndim=3, dtype=dtype)
    if Bu.shape[0] < 1 or Bu.shape[1] != 3 or Bu.shape[2] < 2:
        raise ValueError(f"Bu: expected shape (K>=1, 3, P>=2), got {Bu.shape}")
    if Bv is not None:
        Bv = _arr(Bv, "Bv", ndim=3, dtype=dtype)
        if Bv.shape[0] < 1 or Bv.shape[1] != 3 or Bv.shape[2] != Bu.shape[2]:
            raise ValueError(f"Bv: expected shape (Kv>=1, 3, {Bu.shape[2]}), got {Bv.shape}")
    return Bu, Bv


def _check_weights(w, shape, dtype=np.float64):
    """``w`` of ``shape`` (None = ones); >= 0 with a positive sum along the last axis."""
    if w is None:
        return np.ones(shape, dtype)
    w = _arr(w, "w", ndim=len(shape), dtype=dtype)
    if w.shape != tuple(shape):
        raise ValueError(f"w: expected shape {tuple(shape)}, got {w.shape}")
    if np.any(w < 0):
        raise ValueError("w: joint weights must be >= 0")
    if np.any(w.sum(-1) <= 0):
        raise ValueError("w: weights must have a positive sum (at least one visible joint)")
    return w


# ------------------------------------------------------------------------------------------
# the weighting/centring operator S and its adjoint, applied along the last (joint) axis
# ------------------------------------------------------------------------------------------


def _apply_S(Z, w):
    """``Z S`` for ``Z`` (..., P) and ``w`` broadcastable to it (weights on the last axis)."""
    mean = (Z * w).sum(-1, keepdims=True) / w.sum(-1, keepdims=True)
    return (Z - mean) * np.sqrt(w)


def _apply_St(Z, w):
    """``Z S^T``: the adjoint of :func:`_apply_S` (needed for gradients w.r.t. Y)."""
    sw = np.sqrt(w)
    return sw * Z - (w / w.sum(-1, keepdims=True)) * (Z * sw).sum(-1, keepdims=True)


def synthesize(cu, Bu, cv=None, Bv=None):
    """``Y = sum_k cu[k] Bu[k] + sum_k cv[k] Bv[k]``: (..., K) codes -> (..., 3, P) poses."""
    K, _, P = Bu.shape
    Y = (cu @ Bu.reshape(K, 3 * P)).reshape(cu.shape[:-1] + (3, P))
    if Bv is not None and cv is not None:
        Y = Y + (cv @ Bv.reshape(Bv.shape[0], 3 * P)).reshape(cv.shape[:-1] + (3, P))
    return Y


def objective(X, R, cu, cv, Bu, Bv, alpha, beta, w=None) -> float:
    """SDM objective ``f(R, cu, cv)`` of one frame (float64).

    Args:
      X: (2, P) 2D joints.  R: (2, 3) camera (not checked for orthonormality).
      cu: (K,) sparse codes.  cv: (Kv,) dense codes, or None with ``Bv=None`` (SR).
      Bu: (K, 3, P).  Bv: (Kv, 3, P) or None.  alpha, beta: >= 0.  w: (P,) weights or None.
    Returns:
      ``1/2 ||(X - R Y) S||^2 + alpha ||cu||_1 + beta/2 ||cv||^2`` as a Python float.
    """
    Bu, Bv = _check_dicts(Bu, Bv)
    K, _, P = Bu.shape
    X = _arr(X, "X", shape=(2, P), ndim=2)
    R = _arr(R, "R", shape=(2, 3), ndim=2)
    cu = _arr(cu, "cu", shape=(K,), ndim=1)
    if (cv is None) != (Bv is None):
        raise ValueError("cv and Bv must both be given (SDM) or both be None (SR)")
    if Bv is not None:
        cv = _arr(cv, "cv", shape=(Bv.shape[0],), ndim=1)
    alpha, beta = _scalar(alpha, "alpha"), _scalar(beta, "beta")
    w = _check_weights(w, (P,))
    Y = synthesize(cu, Bu, cv, Bv)
    r = _apply_S(X - R @ Y, w)
    f = 0.5 * np.sum(r * r) + alpha * np.abs(cu).sum()
    if cv is not None:
        f += 0.5 * beta * np.sum(cv * cv)
    return float(f)


# ------------------------------------------------------------------------------------------
# rotation step: min over 2x3 R with orthonormal rows of  -tr(R N) + 1/2 tr(R C R^T)
# ------------------------------------------------------------------------------------------

# so(3) generators: [omega]_x = sum_i omega_i _GEN[i].
_GEN = np.array([[[0, 0, 0], [0, 0, -1], [0, 1, 0]],
                 [[0, 0, 1], [0, 0, 0], [-1, 0, 0]],
                 [[0, -1, 0], [1, 0, 0], [0, 0, 0]]], dtype=np.float64)
_D = np.diag([1.0, 1.0, 0.0])  # E^T E, E = [I2 | 0] picks the camera rows of Q


def _taylor_tensors():
    """Linear maps giving the gradient and Hessian of the rotation objective at omega = 0.

    For ``Q(omega) = expm([omega]_x) Q``, with ``Nt = Q N E`` and ``Ct = Q C Q^T`` (3 x 3),
    ``g(omega) = -tr(e^W Nt) + 1/2 tr(D e^W Ct e^-W)``.  Expanding ``e^W = I + W + W^2/2`` and
    ``e^W Ct e^-W = Ct + [W, Ct] + 1/2 [W, [W, Ct]]`` to second order makes the gradient and
    Hessian linear in (Nt, Ct); these tensors hold the coefficients, built once on basis
    matrices so the batched kernels are plain einsums.
    """
    G = _GEN
    basis = np.eye(9).reshape(9, 3, 3)

    def comm(A, B):
        return A @ B - B @ A

    gN = -np.einsum("iab->iba", G)  # d/domega_i of -tr(W Nt) = -sum_ab G_i[a,b] Nt[b,a]
    gC = np.stack([[0.5 * np.trace(_D @ comm(G[i], E)) for E in basis] for i in range(3)])
    hN = np.zeros((3, 3, 3, 3))
    hC = np.zeros((3, 3, 9))
    for i in range(3):
        for j in range(3):
            hN[i, j] = -0.5 * (G[i] @ G[j] + G[j] @ G[i]).T
            hC[i, j] = [0.25 * np.trace(_D @ (comm(G[i], comm(G[j], E))
                                              + comm(G[j], comm(G[i], E))))
                        for E in basis]
    return gN, gC.reshape(3, 3, 3), hN, hC.reshape(3, 3, 3, 3)


_GN, _GC, _HN, _HC = _taylor_tensors()


def _expm_so3(omega):
    """Rodrigues: (..., 3) rotation vectors -> (..., 3, 3) rotations, exact near zero too."""
    th2 = np.sum(omega * omega, -1)[..., None, None]
    th = np.sqrt(th2)
    small = th2 < 1e-8
    safe = np.where(small, 1.0, th)
    a = np.where(small, 1.0 - th2 / 6.0, np.sin(safe) / safe)
    b = np.where(small, 0.5 - th2 / 24.0, (1.0 - np.cos(safe)) / (safe * safe))
    W = np.einsum("...i,iab->...ab", omega, _GEN.astype(omega.dtype))
    eye = np.eye(3, dtype=omega.dtype)
    return eye + a * W + b * (W @ W)


def _rot_value(Q, C, N):
    """``-tr(R N) + 1/2 tr(R C R^T)`` for Q (..., 3, 3) (R = first two rows), C, N broadcast."""
    R = Q[..., :2, :]
    return (-np.einsum("...ij,...ji->...", R, N)
            + 0.5 * np.einsum("...ij,...jk,...ik->...", R, C, R))


def _complete(R):
    """(..., 2, 3) with orthonormal rows -> (..., 3, 3) rotation (third row r1 x r2)."""
    return np.concatenate([R, np.cross(R[..., 0, :], R[..., 1, :])[..., None, :]], -2)


def _orthonormal_rows(M):
    """Nearest (Frobenius) 2x3 matrix with orthonormal rows: the polar factor U V^T."""
    U, _, Vt = np.linalg.svd(M, full_matrices=False)
    return U @ Vt


def _newton_so3(Q, C, N, iters, gtol):
    """Saddle-free Riemannian Newton with Armijo backtracking, batched over the leading axes.

    Q (n, 3, 3) starts, C (n, 3, 3), N (n, 3, 2). Returns refined Q and its objective value.
    |eigenvalues| of the Hessian are used so that saddles are repelled rather than attracting;
    the step is capped at pi/2 because the quadratic model means nothing beyond that.
    """
    dt = Q.dtype
    scale = np.sqrt(np.sum(C * C, (-1, -2)) + np.sum(N * N, (-1, -2))) + np.finfo(dt).tiny
    E = np.eye(2, 3, dtype=dt)
    gN, gC, hN, hC = (t.astype(dt) for t in (_GN, _GC, _HN, _HC))
    val = _rot_value(Q, C, N)
    active = np.ones(Q.shape[0], bool)
    for _ in range(iters):
        idx = np.flatnonzero(active)
        if idx.size == 0:
            break
        q, c, n, v = Q[idx], C[idx], N[idx], val[idx]
        Nt = q @ n @ E
        Ct = q @ c @ np.swapaxes(q, -1, -2)
        g = np.einsum("iab,nab->ni", gN, Nt) + np.einsum("iab,nab->ni", gC, Ct)
        H = np.einsum("ijab,nab->nij", hN, Nt) + np.einsum("ijab,nab->nij", hC, Ct)
        H = 0.5 * (H + np.swapaxes(H, -1, -2))
        gnorm = np.sqrt(np.sum(g * g, -1))
        done = gnorm <= gtol * scale[idx]
        lam, V = np.linalg.eigh(H)
        lam = np.maximum(np.abs(lam), 1e-6 * scale[idx, None])
        d = -np.einsum("nij,nj->ni", V, np.einsum("nji,nj->ni", V, g) / lam)
        dn = np.sqrt(np.sum(d * d, -1))
        d = d * np.minimum(1.0, (np.pi / 2) / np.maximum(dn, np.finfo(dt).tiny))[:, None]
        slope = np.sum(g * d, -1)
        # A predicted decrease below the rounding level of the value cannot be verified by a
        # line search; there the iterate is within ~sqrt(eps) of a minimum, so one unguarded
        # Newton step (quadratic convergence) is taken and the start is finished.
        final = ~done & (-slope <= 8 * np.finfo(dt).eps * (np.abs(v) + scale[idx]))
        t = np.ones(idx.size, dt)
        newq, newv = q.copy(), v.copy()
        if final.any():
            newq[final] = _expm_so3(d[final]) @ q[final]
            newv[final] = _rot_value(newq[final], c[final], n[final])
        done |= final
        pending = ~done
        for _ls in range(20):
            p = np.flatnonzero(pending)
            if p.size == 0:
                break
            qp = _expm_so3(t[p, None] * d[p]) @ q[p]
            vp = _rot_value(qp, c[p], n[p])
            ok = vp <= v[p] + 1e-4 * t[p] * slope[p]
            newq[p[ok]], newv[p[ok]] = qp[ok], vp[ok]
            pending[p[ok]] = False
            t[p[~ok]] *= 0.5
        # a start whose line search failed has stalled at machine precision: stop it there
        stalled = pending & ~done
        # re-orthonormalise (drift from repeated products is O(eps) per step, but keep it tight)
        Q[idx] = _complete(_orthonormal_rows(newq[:, :2, :]))
        val[idx] = _rot_value(Q[idx], c, n)
        active[idx[done | stalled]] = False
    return Q, val


_GRID = None


def _grid():
    """Fixed start grid: the 60 rotations of the icosahedral group (covering radius ~ 45 deg)."""
    global _GRID
    if _GRID is None:
        _GRID = Rotation.create_group("I").as_matrix()
    return _GRID


def _rotation_starts(C, N, R0, mode):
    """Start rotations (n, S, 3, 3) for each of n problems: previous R, SVD, LS, [+ grid]."""
    n = C.shape[0]
    dt = C.dtype
    Nt = np.swapaxes(N, -1, -2)  # Xt Yt^T, (n, 2, 3)
    starts = [_complete(_orthonormal_rows(R0)), _complete(_orthonormal_rows(Nt)),
              _complete(_orthonormal_rows(Nt @ np.linalg.pinv(C)))]
    # SVD of an all-zero Nt is arbitrary but still orthonormal; both are valid starts
    S = np.stack(starts, 1)
    if mode == "global":
        S = np.concatenate([S, np.broadcast_to(_grid().astype(dt), (n, 60, 3, 3))], 1)
    elif mode != "local":
        raise ValueError(f"rotation_starts must be 'global' or 'local', got {mode!r}")
    return S


def _rotation_solve(C, N, R0, mode="global", iters=60, gtol=None):
    """Batched rotation step. C (n,3,3), N (n,3,2), R0 (n,2,3) -> R (n,2,3), value (n,)."""
    dt = C.dtype
    if gtol is None:
        gtol = 1e-13 if dt == np.float64 else 1e-5
    S = _rotation_starts(C, N, R0, mode)
    n, s = S.shape[:2]
    Cr = np.broadcast_to(C[:, None], (n, s, 3, 3)).reshape(n * s, 3, 3)
    Nr = np.broadcast_to(N[:, None], (n, s, 3, 2)).reshape(n * s, 3, 2)
    Q, val = _newton_so3(S.reshape(n * s, 3, 3).copy(), Cr, Nr, iters, gtol)
    Q, val = Q.reshape(n, s, 3, 3), val.reshape(n, s)
    # ties (e.g. Y = 0) go to the first start, the previous R, so a flat problem does not move
    best = np.argmin(val, 1)
    return Q[np.arange(n), best, :2, :], val[np.arange(n), best]


def rotation_objective(X, R, Y, w=None) -> float:
    """``1/2 ||(X - R Y) S||^2`` for X (2, P), R (2, 3), Y (3, P), w (P,) or None."""
    Y = _arr(Y, "Y", ndim=2)
    P = Y.shape[1]
    X = _arr(X, "X", shape=(2, P), ndim=2)
    R = _arr(R, "R", shape=(2, 3), ndim=2)
    w = _check_weights(w, (P,))
    r = _apply_S(X - R @ Y, w)
    return float(0.5 * np.sum(r * r))


def rotation_step(X, Y, w=None, R0=None, *, starts="global"):
    """Exact (global) minimiser over 2x3 R with orthonormal rows of ``1/2 ||(X - R Y) S||^2``.

    Reduces to ``-tr(R N) + 1/2 tr(R C R^T)`` with ``C = Yt Yt^T`` (3, 3), ``N = Yt Xt^T``
    (3, 2), ``Yt = Y S``, ``Xt = X S``, then runs saddle-free Riemannian Newton on SO(3) from
    ``R0``, the SVD (Procrustes) and least-squares starts and, with ``starts="global"``, a fixed
    grid of 60 rotations, keeping the best.

    Args:
      X: (2, P).  Y: (3, P).  w: (P,) or None.  R0: (2, 3) previous camera or None (= [I|0]).
      starts: "global" (default, the reference) or "local" (the 3 starts of ALGORITHM.md).
    Returns:
      R: (2, 3) float64 with orthonormal rows.
    """
    Y = _arr(Y, "Y", ndim=2)
    if Y.shape[0] != 3:
        raise ValueError(f"Y: expected shape (3, P), got {Y.shape}")
    P = Y.shape[1]
    X = _arr(X, "X", shape=(2, P), ndim=2)
    w = _check_weights(w, (P,))
    R0 = np.eye(2, 3) if R0 is None else _arr(R0, "R0", shape=(2, 3), ndim=2)
    Yt, Xt = _apply_S(Y, w), _apply_S(X, w)
    R, _ = _rotation_solve((Yt @ Yt.T)[None], (Yt @ Xt.T)[None], R0[None], starts)
    return R[0]


# ------------------------------------------------------------------------------------------
# coefficient step (one frame, explicit matrices): exact joint minimiser over (cu, cv)
# ------------------------------------------------------------------------------------------


def _linear_map(R, B, w):
    """Matrix (2P, K) of ``c -> vec(R (sum_k c_k B_k) S)`` (row-major vec of the 2 x P image)."""
    RB = _apply_S(np.einsum("ia,kap->kip", R, B), w)
    return RB.reshape(B.shape[0], -1).T


def _metric(Av, beta):
    """Eigen-form of the metric left after eliminating cv.

    Returns (U, m, inv) with ``M = U diag(m) U^T = beta (Av Av^T + beta I)^-1`` and
    ``(Av Av^T + beta I)^-1 = U diag(inv) U^T``; for beta = 0 the pseudo-inverse (cv is then
    unregularised least squares and M the projector onto the complement of range(Av)).
    """
    g, U = np.linalg.eigh(Av @ Av.T)
    g = np.maximum(g, 0.0)
    if beta > 0:
        return U, beta / (g + beta), 1.0 / (g + beta)
    null = g <= g.size * np.finfo(g.dtype).eps * max(g.max(), np.finfo(g.dtype).tiny)
    return U, null.astype(g.dtype), np.where(null, 0.0, 1.0 / np.where(null, 1.0, g))


def _lasso_kkt(A, b, alpha, c):
    """Largest KKT violation of ``min 1/2||A c - b||^2 + alpha ||c||_1`` at c (absolute)."""
    g = A.T @ (A @ c - b)
    viol = np.where(c != 0, np.abs(g + alpha * np.sign(c)), np.maximum(np.abs(g) - alpha, 0.0))
    return float(viol.max()) if viol.size else 0.0


def _lasso_polish(A, b, alpha, c):
    """Exact solution on the support and signs of ``c`` (None when signs are inconsistent)."""
    S = np.flatnonzero(c)
    out = np.zeros_like(c)
    if S.size == 0:
        return out
    s = np.sign(c[S])
    AS = A[:, S]
    cS = np.linalg.lstsq(AS.T @ AS, AS.T @ b - alpha * s, rcond=None)[0]
    if alpha > 0 and np.any(np.sign(cS) != s):
        return None
    out[S] = cS
    return out


def _lasso(A, b, alpha, c0, tol, max_iter=200_000, chunk=200):
    """``argmin 1/2||A c - b||^2 + alpha||c||_1``: restarted FISTA, then an active-set polish.

    Stops once the KKT violation is <= tol * max(||A^T b||_inf, alpha). FISTA alone would need
    very many iterations for 1e-12; once it has found the support, solving the reduced normal
    equations on it is exact, and the KKT check certifies the result either way.
    """
    K = A.shape[1]
    L = float(np.linalg.eigvalsh(A @ A.T)[-1]) if A.size else 0.0  # ||A||_2^2, 2P x 2P
    scale = max(float(np.abs(A.T @ b).max(initial=0.0)), alpha, np.finfo(float).tiny)
    if L <= np.finfo(float).eps * scale:  # the data term is (numerically) absent
        return np.zeros(K) if alpha > 0 or c0 is None else np.asarray(c0, float).copy()
    x = np.zeros(K) if c0 is None else np.asarray(c0, float).copy()
    y, t = x.copy(), 1.0
    AtA, Atb = A.T @ A, A.T @ b
    best, best_kkt = x, _lasso_kkt(A, b, alpha, x)
    for it in range(max_iter):
        z = y - (AtA @ y - Atb) / L
        xn = np.sign(z) * np.maximum(np.abs(z) - alpha / L, 0.0)
        tn = 0.5 * (1.0 + np.sqrt(1.0 + 4.0 * t * t))
        if np.dot(y - xn, xn - x) > 0:  # gradient restart: momentum is pointing uphill
            tn, y = 1.0, xn.copy()
        else:
            y = xn + ((t - 1.0) / tn) * (xn - x)
        x, t = xn, tn
        if (it + 1) % chunk == 0 or it == max_iter - 1:
            for cand in (x, _lasso_polish(A, b, alpha, x)):
                if cand is None:
                    continue
                k = _lasso_kkt(A, b, alpha, cand)
                if k < best_kkt:
                    best, best_kkt = cand, k
            if best_kkt <= tol * scale:
                return best
    warnings.warn(f"lasso: KKT violation {best_kkt / scale:.2e} > tol {tol:.1e} after "
                  f"{max_iter} FISTA iterations", RuntimeWarning, stacklevel=3)
    return best


def coefficient_step(X, R, Bu, Bv, alpha, beta, w=None, cu0=None, tol=1e-12):
    """Exact joint minimiser of ``f(R, ., .)`` over (cu, cv) for a fixed camera R.

    cv is eliminated in closed form, ``cv = Av^T (Av Av^T + beta I)^-1 (b - Au cu)``, leaving a
    lasso in cu with metric ``M = beta (Av Av^T + beta I)^-1``, solved to a relative KKT
    tolerance ``tol`` (see :func:`_lasso`).

    Args:
      X: (2, P).  R: (2, 3).  Bu: (K, 3, P).  Bv: (Kv, 3, P) or None (SR).
      alpha, beta: >= 0.  w: (P,) or None.  cu0: (K,) warm start or None.  tol: KKT tolerance.
    Returns:
      (cu (K,), cv (Kv,) or None), float64.
    """
    Bu, Bv = _check_dicts(Bu, Bv)
    K, _, P = Bu.shape
    X = _arr(X, "X", shape=(2, P), ndim=2)
    R = _arr(R, "R", shape=(2, 3), ndim=2)
    alpha, beta = _scalar(alpha, "alpha"), _scalar(beta, "beta")
    w = _check_weights(w, (P,))
    if cu0 is not None:
        cu0 = _arr(cu0, "cu0", shape=(K,), ndim=1)
    Au, b = _linear_map(R, Bu, w), _apply_S(X, w).reshape(-1)
    if Bv is None:
        return _lasso(Au, b, alpha, cu0, tol), None
    Av = _linear_map(R, Bv, w)
    U, m, inv = _metric(Av, beta)
    half = np.sqrt(m)[:, None] * U.T  # M = half^T half
    cu = _lasso(half @ Au, half @ b, alpha, cu0, tol)
    cv = Av.T @ (U @ (inv * (U.T @ (b - Au @ cu))))
    return cu, cv


# ------------------------------------------------------------------------------------------
# Algorithm 1, one frame
# ------------------------------------------------------------------------------------------


def solve_frame(X, Bu, Bv, alpha, beta, w=None, max_iter=1000, tol=1e-6, R0=None, cu0=None, *,
                rotation_starts="global", coef_tol=1e-12):
    """Algorithm 1 on one frame: alternate the exact (cu, cv) step and the exact R step.

    Init ``R = [I|0]`` (or R0), ``cu = 0`` (or cu0), ``cv = 0``; each iteration updates the
    coefficients first, then R; stops when ``|f_prev - f| <= tol * max(f, 1e-30)``.

    Args:
      X: (2, P).  Bu: (K, 3, P).  Bv: (Kv, 3, P) or None (SR).  alpha, beta: >= 0.
      w: (P,) or None.  max_iter: outer iterations.  tol: relative objective decrease.
      R0: (2, 3) or None.  cu0: (K,) or None.
      rotation_starts: "global" (grid + 3 starts, default) or "local" (3 starts only).
      coef_tol: relative KKT tolerance of the coefficient step.
    Returns:
      dict with R (2, 3), cu (K,), cv (Kv,) or None, Y (3, P), objective (float),
      iterations (int), converged (bool), history ((iterations + 1,) objective after each
      iteration, history[0] at the initial point).
    """
    Bu, Bv = _check_dicts(Bu, Bv)
    K, _, P = Bu.shape
    X = _arr(X, "X", shape=(2, P), ndim=2)
    alpha, beta = _scalar(alpha, "alpha"), _scalar(beta, "beta")
    w = _check_weights(w, (P,))
    max_iter = _posint(max_iter, "max_iter")
    tol = _scalar(tol, "tol")
    R = np.eye(2, 3) if R0 is None else _orthonormal_rows(_arr(R0, "R0", shape=(2, 3), ndim=2))
    cu = np.zeros(K) if cu0 is None else _arr(cu0, "cu0", shape=(K,), ndim=1).copy()
    cv = None if Bv is None else np.zeros(Bv.shape[0])
    f_prev = objective(X, R, cu, cv, Bu, Bv, alpha, beta, w)
    history = [f_prev]
    converged = False
    it = 0
    for it in range(1, max_iter + 1):
        cu, cv = coefficient_step(X, R, Bu, Bv, alpha, beta, w, cu0=cu, tol=coef_tol)
        Y = synthesize(cu, Bu, cv, Bv)
        R = rotation_step(X, Y, w, R0=R, starts=rotation_starts)
        f = objective(X, R, cu, cv, Bu, Bv, alpha, beta, w)
        history.append(f)
        if abs(f_prev - f) <= tol * max(f, 1e-30):
            converged = True
            break
        f_prev = f
    return {"R": R, "cu": cu, "cv": cv, "Y": synthesize(cu, Bu, cv, Bv), "objective": history[-1],
            "iterations": it, "converged": converged, "history": np.array(history)}


def _posint(v, name):
    if isinstance(v, bool) or not isinstance(v, numbers.Integral) or v < 1:
        raise ValueError(f"{name} must be a positive integer, got {v!r}")
    return int(v)


# ------------------------------------------------------------------------------------------
# Algorithm 1, vectorised over frames (the CPU baseline)
# ------------------------------------------------------------------------------------------


def _gram_image(R, S, Gam):
    """``A A^T`` per frame for ``A: c -> vec(R Y_c S)``, from the dictionary Gram ``Gam``.

    R (n, 2, 3), S (n, P, P), Gam (3, P, 3, P) = sum_k B_k (x) B_k. Avoids forming the (n, 2P, K)
    maps: with one shared dictionary, everything per frame is 2P x 2P.
    """
    n, P = R.shape[0], S.shape[-1]
    T = np.einsum("nia,apbr->nipbr", R, Gam)
    T = np.einsum("nipbr,njb->nipjr", T, R)
    T = np.einsum("nipjr,npq->niqjr", T, S)
    T = np.einsum("niqjr,nrs->niqjs", T, S)
    return T.reshape(n, 2 * P, 2 * P)


def _S_matrix(w):
    """Explicit S (n, P, P) from weights (n, P): (I - w 1^T / sum w) diag(sqrt w)."""
    P = w.shape[-1]
    eye = np.eye(P, dtype=w.dtype)
    return (eye - w[:, :, None] / w.sum(-1)[:, None, None]) * np.sqrt(w)[:, None, :]


def _fista_batch(c, L, M, R, w, b, Bflat, alpha, inner_iter, inner_tol):
    """Restarted FISTA for n frames at once, each frame frozen once its prox residual is small.

    c (n, K) warm start, L (n,) Lipschitz constants, M (n, 2P, 2P) or None, R (n, 2, 3),
    w (n, 1, P), b (n, 2, P) = X S, Bflat (K, 3P). The two products with Bflat are the only
    O(K) work and are (n, K) x (K, 3P) matrix-matrix products.
    """
    P = b.shape[-1]
    dt = c.dtype
    BT = Bflat.T

    def grad(y, R, M, w, b):
        r = _apply_S(R @ (y @ Bflat).reshape(-1, 3, P), w) - b
        if M is not None:
            r = np.einsum("nij,nj->ni", M, r.reshape(-1, 2 * P)).reshape(-1, 2, P)
        return (np.swapaxes(R, -1, -2) @ _apply_St(r, w)).reshape(-1, 3 * P) @ BT

    g0 = grad(np.zeros_like(c), R, M, w, b)
    scale = np.maximum(np.abs(g0).max(-1), alpha) + np.finfo(dt).tiny
    good = L > np.finfo(dt).eps * scale
    out = c.copy()
    out[~good] = 0.0 if alpha > 0 else out[~good]  # no data term: the l1 minimiser
    idx = np.flatnonzero(good)
    x, y = c[idx].copy(), c[idx].copy()
    t = np.ones(idx.size, dt)
    thr = (alpha / L[idx]).astype(dt)[:, None]
    invL = (1 / L[idx]).astype(dt)[:, None]
    # per-frame operands, compacted together with idx so no frame is gathered every iteration
    ops = [R[idx], None if M is None else M[idx], w[idx], b[idx], scale[idx]]
    for _ in range(inner_iter):
        if idx.size == 0:
            break
        z = y - grad(y, *ops[:4]) * invL
        xn = z - np.clip(z, -thr, thr)  # soft threshold
        diff, step = xn - y, xn - x
        done = np.abs(diff).max(-1) <= inner_tol * ops[4] * invL[:, 0]
        tn = 0.5 * (1 + np.sqrt(1 + 4 * t * t))
        restart = np.einsum("nk,nk->n", diff, step) < 0  # (y - x+).(x+ - x) > 0: uphill
        mom = np.where(restart, 0, (t - 1) / tn)[:, None].astype(dt)
        t = np.where(restart, 1, tn).astype(dt)
        y = xn + mom * step
        x = xn
        if done.any():
            out[idx[done]] = x[done]
            keep = ~done
            idx, x, y, t, thr, invL = idx[keep], x[keep], y[keep], t[keep], thr[keep], invL[keep]
            ops = [None if a is None else a[keep] for a in ops]
    out[idx] = x
    return out


def solve_batch(X, Bu, Bv, alpha, beta, w=None, max_iter=1000, tol=1e-6, inner_iter=200, *,
                inner_tol=None, dtype=np.float64, rotation_starts="local", newton_iter=30,
                R0=None, cu0=None):
    """Algorithm 1 vectorised over F frames sharing one dictionary (plain-NumPy CPU baseline).

    Same iteration as :func:`solve_frame`, except that the lasso is run for at most
    ``inner_iter`` FISTA iterations per outer iteration (each frame stops early when its prox
    residual ``L ||x+ - y||_inf <= inner_tol * scale``), and there is no active-set polish.
    Frames that have converged are removed from the work arrays, so each frame's trajectory is
    independent of the others in the batch.

    Args:
      X: (F, 2, P).  Bu: (K, 3, P).  Bv: (Kv, 3, P) or None.  alpha, beta: >= 0.
      w: (F, P), (P,) or None.  max_iter, tol: as in :func:`solve_frame`.
      inner_iter: FISTA iterations per outer iteration.  inner_tol: default 1e-10 (float64),
      1e-5 (float32).  dtype: np.float32 or np.float64 (all arithmetic in it).
      rotation_starts: "local" (default: previous R, SVD, LS, as ALGORITHM.md) or "global".
      newton_iter: Newton iterations per start.  R0: (F, 2, 3) or None.  cu0: (F, K) or None.
    Returns:
      dict of R (F, 2, 3), cu (F, K), cv (F, Kv) or None, Y (F, 3, P), objective (F,),
      iterations (F,) int, converged (F,) bool.
    """
    dtype = np.dtype(dtype)
    if dtype not in (np.float32, np.float64):
        raise ValueError(f"dtype must be float32 or float64, got {dtype}")
    Bu, Bv = _check_dicts(Bu, Bv, dtype)
    K, _, P = Bu.shape
    X = _arr(X, "X", ndim=3, shape=(None, 2, P), dtype=dtype)
    F = X.shape[0]
    if F < 1:
        raise ValueError("X: need at least one frame")
    alpha, beta = _scalar(alpha, "alpha"), _scalar(beta, "beta")
    max_iter, inner_iter = _posint(max_iter, "max_iter"), _posint(inner_iter, "inner_iter")
    tol = _scalar(tol, "tol")
    if inner_tol is None:
        inner_tol = 1e-10 if dtype == np.float64 else 1e-5
    inner_tol = _scalar(inner_tol, "inner_tol")
    if w is not None and np.ndim(w) == 1:
        w = np.broadcast_to(_check_weights(w, (P,), dtype), (F, P))
    w = _check_weights(w, (F, P), dtype)
    R = (np.broadcast_to(np.eye(2, 3, dtype=dtype), (F, 2, 3)).copy() if R0 is None
         else _orthonormal_rows(_arr(R0, "R0", shape=(F, 2, 3), ndim=3, dtype=dtype)))
    cu = (np.zeros((F, K), dtype) if cu0 is None
          else _arr(cu0, "cu0", shape=(F, K), ndim=2, dtype=dtype).copy())
    Kv = 0 if Bv is None else Bv.shape[0]
    cv = np.zeros((F, Kv), dtype)
    a_, b_ = dtype.type(alpha), dtype.type(beta)

    Buf = Bu.reshape(K, 3 * P)
    Bvf = None if Bv is None else Bv.reshape(Kv, 3 * P)
    gam_u = (Buf.T @ Buf).reshape(3, P, 3, P)
    gam_v = None if Bv is None else (Bvf.T @ Bvf).reshape(3, P, 3, P)
    wb = w[:, None, :]
    Smat = _S_matrix(w)
    Xt = _apply_S(X, wb)  # b = X S, fixed

    def synth(cu_, cv_):
        Y = (cu_ @ Buf).reshape(-1, 3, P)
        return Y if Bv is None else Y + (cv_ @ Bvf).reshape(-1, 3, P)

    def fval(idx, R_, cu_, cv_):
        r = _apply_S(X[idx] - R_ @ synth(cu_, cv_), wb[idx])
        f = 0.5 * np.sum(r * r, (-1, -2)) + a_ * np.abs(cu_).sum(-1)
        return f if Bv is None else f + 0.5 * b_ * np.sum(cv_ * cv_, -1)

    f_prev = fval(slice(None), R, cu, cv)
    f_cur = f_prev.copy()
    iters = np.zeros(F, np.int64)
    conv = np.zeros(F, bool)
    for _ in range(max_iter):
        idx = np.flatnonzero(~conv)
        if idx.size == 0:
            break
        Ri = R[idx]
        # --- coefficient step: metric, Lipschitz constant, FISTA, closed-form cv
        AAu = _gram_image(Ri, Smat[idx], gam_u)
        M = None
        if Bv is not None:
            g, U = np.linalg.eigh(_gram_image(Ri, Smat[idx], gam_v))
            g = np.maximum(g, 0)
            if beta > 0:
                m, inv = b_ / (g + b_), 1 / (g + b_)
            else:
                null = g <= g.shape[-1] * np.finfo(dtype).eps * g.max(-1, keepdims=True)
                m = null.astype(dtype)
                inv = np.where(null, 0, 1 / np.where(null, 1, g)).astype(dtype)
            M = (U * m[:, None, :]) @ np.swapaxes(U, -1, -2)
            half = np.sqrt(m)[:, :, None] * np.swapaxes(U, -1, -2)
            AAu = half @ AAu @ np.swapaxes(half, -1, -2)
        L = np.linalg.eigvalsh(AAu)[:, -1]
        cu_i = _fista_batch(cu[idx], L, M, Ri, wb[idx], Xt[idx], Buf, a_, inner_iter, inner_tol)
        cv_i = cv[idx]
        if Bv is not None:
            r = Xt[idx] - _apply_S(Ri @ (cu_i @ Buf).reshape(-1, 3, P), wb[idx])
            r = r.reshape(-1, 2 * P)
            r = np.einsum("nij,nj->ni", U * inv[:, None, :], np.einsum("nji,nj->ni", U, r))
            cv_i = (np.swapaxes(Ri, -1, -2) @ _apply_St(r.reshape(-1, 2, P), wb[idx])
                    ).reshape(-1, 3 * P) @ Bvf.T
        # --- rotation step
        Yt = _apply_S(synth(cu_i, cv_i), wb[idx])
        C = Yt @ np.swapaxes(Yt, -1, -2)
        N = Yt @ np.swapaxes(Xt[idx], -1, -2)
        Ri, _ = _rotation_solve(C, N, Ri, rotation_starts, iters=newton_iter)
        R[idx], cu[idx], cv[idx] = Ri, cu_i, cv_i
        f = fval(idx, Ri, cu_i, cv_i)
        iters[idx] += 1
        f_cur[idx] = f
        conv[idx] = np.abs(f_prev[idx] - f) <= tol * np.maximum(f, 1e-30)
        f_prev[idx] = f
    return {"R": R, "cu": cu, "cv": None if Bv is None else cv, "Y": synth(cu, cv),
            "objective": f_cur, "iterations": iters, "converged": conv}


# ------------------------------------------------------------------------------------------
# quick timing (python -m tests.reference.numpy_sdm)
# ------------------------------------------------------------------------------------------


def random_problem(F, K, P, Kv=None, seed=0, noise=0.0, nnz=5):
    """Random unit-norm atoms, sparse cu*, dense cv*, random rotations; returns a dict."""
    rng = np.random.default_rng(seed)

    def atoms(k):
        B = rng.standard_normal((k, 3, P))
        B -= B.mean(-1, keepdims=True)
        return B / np.linalg.norm(B, axis=(1, 2), keepdims=True)

    Bu = atoms(K)
    Bv = None if not Kv else atoms(Kv)
    cu = np.zeros((F, K))
    for f in range(F):
        cu[f, rng.choice(K, nnz, replace=False)] = rng.uniform(0.5, 2.0, nnz)
    cv = None if Bv is None else 0.1 * rng.standard_normal((F, Kv))
    Q = Rotation.random(F, random_state=rng.integers(2**31)).as_matrix()
    Y = synthesize(cu, Bu, cv, Bv)
    X = Q[:, :2] @ Y + noise * rng.standard_normal((F, 2, P))
    return {"X": X, "Bu": Bu, "Bv": Bv, "R": Q[:, :2], "cu": cu, "cv": cv}


def _time(argv=None):
    import argparse

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--frame-frames", type=int, default=20, help="frames for solve_frame")
    ap.add_argument("-K", type=int, default=258)
    ap.add_argument("--Kv", type=int, default=0)
    ap.add_argument("-P", type=int, default=17)
    ap.add_argument("--alpha", type=float, default=0.05)
    ap.add_argument("--beta", type=float, default=1.0)
    ap.add_argument("--max-iter", type=int, default=100)
    ap.add_argument("--inner-iter", type=int, default=200)
    ap.add_argument("--variants", default="float64:local,float32:local,float64:global",
                    help="comma-separated dtype:starts pairs for solve_batch")
    a = ap.parse_args(argv)
    pr = random_problem(a.frames, a.K, a.P, a.Kv or None, noise=0.01)
    t0, c0 = time.perf_counter(), time.process_time()
    ref = [solve_frame(pr["X"][f], pr["Bu"], pr["Bv"], a.alpha, a.beta, max_iter=a.max_iter)
           for f in range(a.frame_frames)]
    dt, dc = time.perf_counter() - t0, time.process_time() - c0
    print(f"K={a.K} Kv={a.Kv} P={a.P} alpha={a.alpha} beta={a.beta} max_iter={a.max_iter} "
          f"inner_iter={a.inner_iter}")
    print(f"solve_frame: {a.frame_frames / dt:8.2f} frames/s wall, "
          f"{a.frame_frames / dc:8.2f} frames/CPU-s "
          f"(mean iters {np.mean([r['iterations'] for r in ref]):.1f})")
    for variant in a.variants.split(","):
        dtype, starts = variant.split(":")
        t0, c0 = time.perf_counter(), time.process_time()
        out = solve_batch(pr["X"], pr["Bu"], pr["Bv"], a.alpha, a.beta, max_iter=a.max_iter,
                          inner_iter=a.inner_iter, dtype=dtype, rotation_starts=starts)
        dt, dc = time.perf_counter() - t0, time.process_time() - c0
        gap = np.array([out["objective"][f] - ref[f]["objective"]
                        for f in range(a.frame_frames)]) / np.array(
            [r["objective"] for r in ref])
        print(f"solve_batch {np.dtype(dtype).name} {starts:6s}: "
              f"{a.frames / dt:8.1f} frames/s wall, "
              f"{a.frames / dc:8.1f} frames/CPU-s "
              f"(mean iters {out['iterations'].mean():.1f}, converged "
              f"{out['converged'].mean():.0%}, rel. objective gap to solve_frame "
              f"median {np.median(gap):+.1e} max {gap.max():+.1e})")


if __name__ == "__main__":
    _time()
