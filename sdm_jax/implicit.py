"""The SDM solve as a differentiable function: implicit differentiation at the solution.

:func:`solve_differentiable` maps one frame's 2D joints and the model (``Bu``, ``Bv``,
``alpha``, ``beta``) to the converged solution ``(pose3d, pose3d_camera, R, cu, cv)`` and makes
that map differentiable in forward and reverse mode, under ``jit`` and ``vmap``. Batch with
``jax.vmap``; memory does not depend on the number of solver iterations.

How the derivative is defined (``mode="implicit"``)
---------------------------------------------------
The primal is Algorithm 1 (:func:`sdm_jax.solvers.alternating.solve`), run on stopped
gradients. At its solution ``(R*, cu*, cv*)`` the problem is smooth in a neighbourhood once two
non-smooth pieces are fixed:

* **l1 term.** On the active support ``A = {k : cu*_k != 0}`` with signs ``s``, ``alpha||cu||_1``
  equals the linear ``alpha <s, cu_A>``, and off the support ``cu`` stays 0 while the support
  is stable (strict complementarity). We keep all ``K`` coordinates (static shapes under
  ``vmap``) and use the restricted objective::

      phi(z) = f_smooth(omega, m * cu, cv) + alpha <m s, cu> + 1/2 ||(1 - m) * cu||^2

  with ``m`` the 0/1 support mask: its stationarity gives the lasso KKT equalities on ``A`` and
  ``cu_k = 0`` off it. Its Hessian is symmetric (identity on inactive rows).
* **rotation.** ``R`` lives on the Stiefel manifold of ``2 x 3`` orthonormal rows, i.e. SO(3).
  We use the chart ``Q(omega) = expm([omega]_x) Q*`` around ``Q* = [r1; r2; r1 x r2]``, so
  ``omega = 0`` at the solution and the stationarity in ``z = (omega, cu, cv)`` is a smooth
  square system ``grad_z phi(z; theta) = 0`` of size ``3 + K + Kv``.

The implicit function theorem gives ``dz/dtheta = -H^-1 d_theta grad_z phi`` with
``H = hess_z phi`` at the solution (``theta = (X, alpha, beta, Bu, Bv)``). We attach exactly that
derivative with the identity ``z = z* + (l(theta) - stop_gradient(l(theta)))``,
``l(theta) = -stop_gradient(H)^-1 grad_z phi(stop_gradient(z*); theta)``: the value is ``z*``
exactly, and its derivative (forward or reverse) is the IFT derivative, so no custom rule is
needed and ``jvp``, ``grad``, ``jacfwd`` and ``vmap`` all compose. (Second derivatives would
need the derivative of ``H`` and are not provided.)

Why lineax and not optimistix's ``ImplicitAdjoint`` or jaxopt's ``custom_root``: the primal is
the project's own alternating solver, not an optimistix solver, and the smooth system only
exists after fixing the support and the chart, which neither adjoint knows about; jaxopt is
unmaintained (it warns on import). lineax (same maintainers as equinox/optimistix, both already
dependencies) supplies the linear solve with structure tags, solver choice (dense ``LU`` by
default; matrix-free ``CG``/``GMRES`` possible) and clean JVP/transpose rules.

The Newton ``polish`` steps (on the same restricted system, accepted only when they reduce its
residual without crossing zero on the support) take the alternating solution, whose accuracy
is limited by the objective-change test, to machine precision; that makes the IFT derivative
the derivative of the returned point, which the finite-difference tests rely on.

``mode="unrolled"``: differentiate through ``n_unroll`` iterations of Algorithm 1 written with
fixed iteration counts (``n_inner`` FISTA steps, no early stop), because reverse-mode AD cannot
pass through the ``while_loop`` of the production solver. Memory grows with ``n_unroll``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np

from sdm_jax.camera import complete_rotation, normalise_2d, residual_operator
from sdm_jax.solvers import alternating as alt
from sdm_jax.solvers.rotation import expm_so3, moments, rotation_step
from sdm_jax.solvers.sparse import fista, soft_threshold

MODES = ("implicit", "unrolled")

sg = jax.lax.stop_gradient


class DiffSolution(NamedTuple):
    """Differentiable solution of one frame (add a leading axis under ``vmap``).

    pose3d: ``(3, P)`` canonical-frame pose, centred, in the input's 2D units.
    pose3d_camera: ``(3, P)`` the pose rotated into the camera (rows u, v, depth).
    R: ``(2, 3)`` weak-perspective camera (orthonormal rows).
    cu: ``(K,)`` sparse codes; cv: ``(Kv,)`` dense codes (normalised units).
    Diagnostics (no gradient): objective ``()``, iterations ``()`` int32 (outer iterations of
    the primal solver, or ``n_unroll``), converged ``()`` bool, support ``()`` int32 (size of the
    active set), stationarity ``()`` (norm of the restricted gradient at the returned point;
    NaN for ``mode="unrolled"``).
    """

    pose3d: jax.Array
    pose3d_camera: jax.Array
    R: jax.Array
    cu: jax.Array
    cv: jax.Array
    objective: jax.Array
    iterations: jax.Array
    converged: jax.Array
    support: jax.Array
    stationarity: jax.Array


def default_config(dtype) -> alt.Config:
    """Solver settings tight enough for the IFT: ``(dtype) -> Config``.

    float64 converges far (the polish steps finish the job); float32 stops where rounding
    makes further objective decrease meaningless.
    """
    if jnp.dtype(dtype) == jnp.float64:
        return alt.Config(max_iter=2000, tol=1e-12, inner_max_iter=200, inner_tol=1e-12)
    return alt.Config(max_iter=500, tol=1e-7, inner_max_iter=100, inner_tol=1e-7)


# -- the smooth restricted system -------------------------------------------------------------
def _split(z, K):
    return z[:3], z[3:3 + K], z[3 + K:]


def _restricted_objective(z, Q0, theta, S, mask, sign):
    """``phi(z; theta)`` of the module docstring: ``z (3+K+Kv,)`` -> ``()``.

    theta: ``(X (2,P), Bu (K,3P), Bv (Kv,3P), alpha (), beta ())``; Q0 ``(3,3)`` chart centre;
    S ``(P,P)``; mask, sign ``(K,)`` support indicator and signs of ``cu*``.
    """
    X, Bu, Bv, alpha, beta = theta
    K = Bu.shape[0]
    omega, u, cv = _split(z, K)
    Q = expm_so3(omega) @ Q0
    Y = ((mask * u) @ Bu + cv @ Bv).reshape(3, -1)
    r = (X - Q[:2] @ Y) @ S
    off = (1.0 - mask) * u
    return (0.5 * jnp.sum(r * r) + alpha * jnp.sum(mask * sign * u)
            + 0.5 * beta * jnp.sum(cv * cv) + 0.5 * jnp.sum(off * off))


def _dense_solve(H, g, damping):
    """``H^-1 g`` with lineax LU: ``(n, n), (n,) -> (n,)``; differentiable in ``g`` only."""
    n = H.shape[0]
    Hd = H + damping * jnp.eye(n, dtype=H.dtype)
    op = lx.MatrixLinearOperator(sg(Hd), lx.symmetric_tag)
    # throw=False: a singular system (degenerate support) gives inf/NaN instead of a runtime
    # error that would abort a whole training batch; the caller sees it in the gradient.
    return lx.linear_solve(op, g, solver=lx.LU(), throw=False).value


def attach_implicit_derivative(z_star, objective, theta, *, damping=0.0):
    """Give a stationary point of a smooth objective its implicit-function derivative.

    Args:
      z_star: ``(n,)`` stationary point of ``objective(., theta)`` (its gradient is ignored).
      objective: ``(z (n,), theta pytree) -> ()`` smooth near ``z_star``, with non-singular
        Hessian in ``z`` there.
      theta: parameter pytree the derivative is taken with respect to.
      damping: ``() >= 0`` added to the Hessian diagonal (0: the exact IFT).
    Returns:
      ``(n,)`` equal to ``z_star`` in value, with derivative ``-H^-1 d_theta grad_z objective``.
    """
    z0 = sg(z_star)
    H = jax.hessian(objective)(z0, sg(theta))
    g = jax.grad(objective)(z0, theta)
    step = -_dense_solve(0.5 * (H + H.T), g, damping)
    return z0 + (step - sg(step))


def _newton_polish(z, Q0, theta, S, mask, sign, n_steps, damping):
    """Newton on the restricted system, re-centring the SO(3) chart after each step.

    A step is kept only when it lowers the residual norm and no support coordinate changes
    sign, so polishing never leaves the current solution's stratum. Returns ``(z, Q0)``.
    """
    K = mask.shape[0]
    grad = jax.grad(_restricted_objective)
    hess = jax.hessian(_restricted_objective)

    def body(_, carry):
        z, Q0 = carry
        g = grad(z, Q0, theta, S, mask, sign)
        H = hess(z, Q0, theta, S, mask, sign)
        z_new = z - _dense_solve(0.5 * (H + H.T), g, damping)
        Q_new = expm_so3(z_new[:3]) @ Q0
        z_new = z_new.at[:3].set(0.0)
        g_new = grad(z_new, Q_new, theta, S, mask, sign)
        u_new = _split(z_new, K)[1]
        keeps_sign = jnp.all(jnp.where(mask > 0, jnp.sign(u_new) == sign, True))
        ok = (keeps_sign & jnp.all(jnp.isfinite(z_new))
              & (jnp.linalg.norm(g_new) < jnp.linalg.norm(g)))
        return jnp.where(ok, z_new, z), jnp.where(ok, Q_new, Q0)

    return jax.lax.fori_loop(0, n_steps, body, (z, Q0))


def _implicit(Xn, S, Bu_f, Bv_f, alpha, beta, config, polish, damping, R0=None):
    """Primal by Algorithm 1 (from ``R0`` ``(2, 3)``, identity when ``None``), polish, IFT
    derivative. Returns ``(Q (3,3), cu, cv, info)``."""
    K, Kv = Bu_f.shape[0], Bv_f.shape[0]
    P = S.shape[0]
    atoms = alt.Atoms.build(sg(Bu_f).reshape(K, 3, P),
                            None if Kv == 0 else sg(Bv_f).reshape(Kv, 3, P))
    start = alt.init_state(atoms, Xn.dtype, R0=None if R0 is None else sg(R0),
                           anderson=config.anderson)
    st = alt.solve(sg(Xn), sg(S), atoms, sg(alpha), sg(beta), config, state=start)
    mask = (st.cu != 0).astype(Xn.dtype)
    sign = jnp.sign(st.cu)
    theta = (Xn, Bu_f, Bv_f, alpha, beta)
    z = jnp.concatenate([jnp.zeros(3, Xn.dtype), st.cu, st.cv])
    Q0 = complete_rotation(st.R)
    if polish > 0:
        z, Q0 = _newton_polish(z, Q0, sg(theta), sg(S), mask, sign, int(polish), damping)
    Q0 = sg(Q0)
    obj = lambda z, th: _restricted_objective(z, Q0, th, sg(S), mask, sign)
    z = attach_implicit_derivative(z, obj, theta, damping=damping)
    stationarity = jnp.linalg.norm(jax.grad(obj)(sg(z), sg(theta)))
    omega, cu, cv = _split(z, K)
    Q = expm_so3(omega) @ Q0
    info = {"iterations": st.iterations, "converged": st.converged, "stationarity": stationarity}
    return Q, cu, cv, info


# -- unrolled Algorithm 1 -----------------------------------------------------------------------
def _fista_fixed(grad_fn, x0, alpha, L, n_steps):
    """FISTA with gradient restart for exactly ``n_steps`` iterations (reverse-mode friendly)."""
    step = 1.0 / jnp.maximum(L, jnp.finfo(x0.dtype).tiny ** 0.5)

    def body(_, carry):
        x, y, t = carry
        x_new = soft_threshold(y - step * grad_fn(y), alpha * step)
        t_new = 0.5 * (1.0 + jnp.sqrt(1.0 + 4.0 * t * t))
        y_new = x_new + ((t - 1.0) / t_new) * (x_new - x)
        uphill = jnp.vdot(y - x_new, x_new - x) > 0
        return (x_new, jnp.where(uphill, x_new, y_new),
                jnp.where(uphill, jnp.ones_like(t_new), t_new))

    x, _, _ = jax.lax.fori_loop(0, n_steps, body, (x0, x0, jnp.ones((), x0.dtype)))
    return x


def _unrolled_coefficients(Xn, S, R, Bu_f, Bv_f, alpha, beta, cu0, n_inner):
    """Joint (cu, cv) step for fixed R with fixed iteration counts: ``-> (cu (K,), cv (Kv,))``.

    Same mathematics as :func:`alternating.coefficient_step` (reduced lasso with metric
    ``M = beta (A_v A_v^T + beta I)^-1``, closed-form cv), but written with Cholesky solves
    instead of an eigendecomposition, whose derivative is undefined at the repeated zero
    eigenvalues of the rank-deficient projected Gram matrix. Needs ``beta > 0`` when Kv > 0.
    """
    T = jnp.kron(R, S.T)
    b = (Xn @ S).reshape(-1)
    Au = T @ Bu_f.T                                    # (2P, K)
    m = b.shape[0]
    if Bv_f.shape[0] > 0:
        Av = T @ Bv_f.T                                # (2P, Kv)
        cho = jax.scipy.linalg.cho_factor(Av @ Av.T + beta * jnp.eye(m, dtype=b.dtype))
        gram_solve = lambda r: jax.scipy.linalg.cho_solve(cho, r)
        metric = lambda r: beta * gram_solve(r)
    else:
        metric = lambda r: r
    AtMA = Au.T @ metric(Au)
    AtMb = Au.T @ metric(b)
    # The step size is an algorithm setting, not a function of the model: no gradient through it.
    L = sg(jnp.linalg.eigvalsh(0.5 * (AtMA + AtMA.T))[-1])
    cu = _fista_fixed(lambda c: AtMA @ c - AtMb, cu0, alpha, L, n_inner)
    if Bv_f.shape[0] > 0:
        cv = Av.T @ gram_solve(b - Au @ cu)
    else:
        cv = jnp.zeros((0,), b.dtype)
    return cu, cv


def _unrolled(Xn, S, Bu_f, Bv_f, alpha, beta, config, n_unroll, n_inner):
    """``n_unroll`` outer iterations from ``R = [I|0]``, codes 0. Returns ``(Q, cu, cv, info)``."""
    K, Kv = Bu_f.shape[0], Bv_f.shape[0]
    dtype = Xn.dtype

    def step(carry, _):
        R, cu = carry
        cu, cv = _unrolled_coefficients(Xn, S, R, Bu_f, Bv_f, alpha, beta, cu, n_inner)
        Y = (cu @ Bu_f + cv @ Bv_f).reshape(3, -1)
        C, N = moments(Xn, Y, S)
        R = rotation_step(C, N, R, method=config.rotation, n_newton=config.n_newton)
        return (R, cu), cv

    (R, cu), cvs = jax.lax.scan(step, (jnp.eye(2, 3, dtype=dtype), jnp.zeros(K, dtype)), None,
                                length=n_unroll)
    cv = cvs[-1] if Kv > 0 else jnp.zeros((0,), dtype)
    info = {"iterations": jnp.asarray(n_unroll, jnp.int32), "converged": jnp.asarray(False),
            "stationarity": jnp.asarray(jnp.nan, dtype)}
    return complete_rotation(R), cu, cv, info


# -- front door ---------------------------------------------------------------------------------
def _concrete_finite(x, name):
    if isinstance(x, jax.core.Tracer):
        return
    if not bool(np.all(np.isfinite(np.asarray(x)))):
        raise ValueError(f"{name} contains NaN or inf")


def _check(x2d, Bu, Bv, weights, mode, n_unroll, n_inner, polish):
    if mode not in MODES:
        raise ValueError(f"unknown mode {mode!r}; choose one of {MODES}")
    for v, name in ((n_unroll, "n_unroll"), (n_inner, "n_inner")):
        if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < 1:
            raise ValueError(f"{name} must be a positive integer, got {v!r}")
    if isinstance(polish, bool) or not isinstance(polish, int | np.integer) or polish < 0:
        raise ValueError(f"polish must be an integer >= 0, got {polish!r}")
    if jnp.ndim(x2d) != 2 or jnp.shape(x2d)[0] != 2:
        raise ValueError(f"x2d must have shape (2, P) (one frame; vmap for batches), got "
                         f"{jnp.shape(x2d)}")
    P = jnp.shape(x2d)[1]
    if jnp.ndim(Bu) != 3 or jnp.shape(Bu)[1] != 3 or jnp.shape(Bu)[0] < 1:
        raise ValueError(f"Bu must have shape (K, 3, P) with K >= 1, got {jnp.shape(Bu)}")
    if jnp.shape(Bu)[2] != P:
        raise ValueError(f"x2d has P = {P} joints but Bu has {jnp.shape(Bu)[2]}")
    if Bv is not None and (jnp.ndim(Bv) != 3 or tuple(jnp.shape(Bv)[1:]) != (3, P)):
        raise ValueError(f"Bv must have shape (Kv, 3, {P}) or be None, got {jnp.shape(Bv)}")
    if weights is not None and tuple(jnp.shape(weights)) != (P,):
        raise ValueError(f"weights must have shape (P,) = ({P},), got {jnp.shape(weights)}")
    if P < 3:
        raise ValueError(f"x2d has P = {P} joints; at least 3 are needed")
    for a, name in ((x2d, "x2d"), (Bu, "Bu"), (Bv, "Bv"), (weights, "weights")):
        if a is not None:
            _concrete_finite(a, name)


def solve_differentiable(x2d, Bu, Bv=None, alpha=0.1, beta=1.0, *, weights=None,
                         config: alt.Config | None = None, mode: str = "implicit",
                         n_unroll: int = 50, n_inner: int = 50, polish: int = 2,
                         normalize: bool = True, damping: float = 0.0,
                         R0=None) -> DiffSolution:
    """Solve one SDM (or SR, ``Bv=None``) frame, differentiably in every input.

    Pure per-frame function: ``jax.vmap`` it over frames (and ``jit`` it).

    Args:
      x2d: ``(2, P)`` 2D joints (any unit).
      Bu: ``(K, 3, P)`` sparse atoms; Bv: ``(Kv, 3, P)`` dense atoms or ``None`` (SR).
      alpha: ``()`` l1 weight (> 0 for ``implicit``: at 0 the support is everything and the
        system is singular); beta: ``()`` ridge weight as ``beta/2||cv||^2`` (> 0 with Bv).
      weights: ``(P,)`` joint weights >= 0 (0 = missing joint). Not differentiated.
      config: static solver settings for the primal (default :func:`default_config`).
      mode: ``"implicit"`` (IFT at the solution, memory independent of the iteration count) or
        ``"unrolled"`` (autodiff through ``n_unroll`` outer iterations of ``n_inner`` FISTA
        steps each; ``config`` supplies only the rotation settings).
      polish: Newton steps on the restricted stationarity system after the primal (implicit).
      normalize: centre and scale the frame as :func:`sdm_jax.lift` does (differentiably);
        ``alpha``/``beta`` then refer to the normalised problem and outputs are rescaled.
      damping: ``() >= 0`` added to the Hessian diagonal in the implicit solve (0 = exact).
      R0: ``(2, 3)`` start camera of the primal (orthonormal rows; implicit mode), e.g. a
        multistart winner or, for training, the true camera; the identity when ``None``. Not
        differentiated: the derivative is that of the solution the primal reached.
    Returns:
      :class:`DiffSolution` of ``(3, P)``, ``(3, P)``, ``(2, 3)``, ``(K,)``, ``(Kv,)`` arrays and
      diagnostics, in the result dtype of ``x2d`` and ``Bu``.
    Raises:
      ValueError: wrong shapes, NaN/inf (for concrete inputs), unknown mode.
    """
    _check(x2d, Bu, Bv, weights, mode, n_unroll, n_inner, polish)
    if R0 is not None:
        if tuple(jnp.shape(R0)) != (2, 3):
            raise ValueError(f"R0 must have shape (2, 3), got {jnp.shape(R0)}")
        if mode != "implicit":
            raise ValueError("R0 is supported in mode='implicit' only")
        _concrete_finite(R0, "R0")
        if not isinstance(R0, jax.core.Tracer):
            R0n = np.asarray(R0, np.float64)
            if np.abs(R0n @ R0n.T - np.eye(2)).max() > 1e-3:
                raise ValueError("R0 must have orthonormal rows (a weak-perspective camera)")
    dtype = jnp.result_type(x2d, Bu, jnp.float32)
    X = jnp.asarray(x2d, dtype)
    K, _, P = jnp.shape(Bu)
    Bu_f = jnp.asarray(Bu, dtype).reshape(K, 3 * P)
    Bv_f = (jnp.zeros((0, 3 * P), dtype) if Bv is None
            else jnp.asarray(Bv, dtype).reshape(jnp.shape(Bv)[0], 3 * P))
    alpha = jnp.asarray(alpha, dtype)
    beta = jnp.asarray(beta, dtype)
    w = jnp.ones(P, dtype) if weights is None else sg(jnp.asarray(weights, dtype))
    S = residual_operator(w)
    if normalize:
        Xn, _, scale = normalise_2d(X, w)
    else:
        Xn, scale = X, jnp.ones((), dtype)
    config = default_config(dtype) if config is None else config
    if mode == "implicit":
        R0 = None if R0 is None else jnp.asarray(R0, dtype)
        Q, cu, cv, info = _implicit(Xn, S, Bu_f, Bv_f, alpha, beta, config, polish, damping, R0)
    else:
        Q, cu, cv, info = _unrolled(Xn, S, Bu_f, Bv_f, alpha, beta, config, n_unroll, n_inner)
    Y = (cu @ Bu_f + cv @ Bv_f).reshape(3, P)
    R = Q[:2]
    r = (Xn - R @ Y) @ S
    objective = sg(0.5 * jnp.sum(r * r) + alpha * jnp.sum(jnp.abs(cu))
                   + 0.5 * beta * jnp.sum(cv * cv))
    return DiffSolution(
        pose3d=Y * scale, pose3d_camera=(Q @ Y) * scale, R=R, cu=cu, cv=cv,
        objective=objective, iterations=info["iterations"], converged=info["converged"],
        support=jnp.sum(sg(cu) != 0).astype(jnp.int32), stationarity=info["stationarity"])


# -- a differentiable lasso (the l1 machinery on its own) ---------------------------------------
def lasso_differentiable(A, b, alpha, *, M=None, max_iter: int = 5000, tol: float = 1e-12,
                         polish: int = 2):
    """``argmin_x 1/2 (b - A x)^T M (b - A x) + alpha ||x||_1`` with implicit derivatives.

    The same support-restricted IFT as :func:`solve_differentiable` without the rotation: the
    primal is FISTA (:func:`sdm_jax.solvers.sparse.fista`), then Newton polish on the support.

    Args:
      A: ``(m, K)``; b: ``(m,)``; alpha: ``() > 0``; M: ``(m, m)`` symmetric PD metric or None.
    Returns:
      ``(K,)`` solution, differentiable in ``A``, ``b``, ``alpha`` (and ``M``).
    """
    A = jnp.asarray(A)
    b = jnp.asarray(b, A.dtype)
    if A.ndim != 2 or b.shape != (A.shape[0],):
        raise ValueError(f"A must be (m, K) and b (m,), got {A.shape} and {b.shape}")
    Mm = jnp.eye(A.shape[0], dtype=A.dtype) if M is None else jnp.asarray(M, A.dtype)
    if Mm.shape != (A.shape[0], A.shape[0]):
        raise ValueError(f"M must be ({A.shape[0]}, {A.shape[0]}), got {Mm.shape}")
    As, bs, Ms, al = sg(A), sg(b), sg(Mm), sg(jnp.asarray(alpha, A.dtype))
    L = jnp.linalg.eigvalsh(As.T @ Ms @ As)[-1]
    x = fista(lambda x: As.T @ (Ms @ (As @ x - bs)), jnp.zeros(A.shape[1], A.dtype), al, L,
              max_iter=max_iter, tol=tol).x
    mask = (x != 0).astype(A.dtype)
    sign = jnp.sign(x)

    def obj(x, th):
        A, b, M, alpha = th
        r = b - A @ (mask * x)
        off = (1.0 - mask) * x
        return 0.5 * r @ (M @ r) + alpha * jnp.sum(mask * sign * x) + 0.5 * jnp.sum(off * off)

    theta = (A, b, Mm, jnp.asarray(alpha, A.dtype))

    def body(_, x):
        g = jax.grad(obj)(x, sg(theta))
        x_new = x - _dense_solve(jax.hessian(obj)(x, sg(theta)), g, 0.0)
        ok = (jnp.all(jnp.where(mask > 0, jnp.sign(x_new) == sign, True))
              & (jnp.linalg.norm(jax.grad(obj)(x_new, sg(theta))) < jnp.linalg.norm(g)))
        return jnp.where(ok, x_new, x)

    x = jax.lax.fori_loop(0, int(polish), body, x)
    return attach_implicit_derivative(x, obj, theta)


__all__ = [
    "MODES",
    "DiffSolution",
    "attach_implicit_derivative",
    "default_config",
    "lasso_differentiable",
    "solve_differentiable",
]
