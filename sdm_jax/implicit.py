"""The SDM solve as a differentiable function of one frame.

:func:`solve_differentiable` maps one frame's 2D joints and the model (``Bu``, ``Bv``,
``alpha``, ``beta``) to the solution ``(pose3d, pose3d_camera, R, cu, cv)`` and makes that map
differentiable in forward and reverse mode, under ``jit`` and ``vmap``. How the derivative is
defined is the ``adjoint`` policy (:mod:`sdm_jax.adjoint`): :class:`~sdm_jax.adjoint.Implicit`
(the implicit function theorem at the solution, the default) or
:class:`~sdm_jax.adjoint.Unrolled` (automatic differentiation through the production
iterations). :func:`lasso_differentiable` is the l1 machinery on its own.
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from sdm_jax._checks import check_cameras
from sdm_jax.adjoint import AbstractAdjoint, Implicit, Unrolled, implicit_point, newton_polish
from sdm_jax.camera import normalise_2d, residual_operator
from sdm_jax.dictionary import DEFAULT_ALPHA, DEFAULT_BETA
from sdm_jax.solvers import alternating as alt
from sdm_jax.solvers.sparse import fista

MODES = ("implicit", "unrolled")

sg = jax.lax.stop_gradient


class DiffSolution(NamedTuple):
    """Differentiable solution of one frame (add a leading axis under ``vmap``).

    pose3d: ``(3, P)`` canonical-frame pose, centred, in the input's 2D units.
    pose3d_camera: ``(3, P)`` the pose rotated into the camera (rows u, v, depth).
    R: ``(2, 3)`` weak-perspective camera (orthonormal rows).
    cu: ``(K,)`` sparse codes; cv: ``(Kv,)`` dense codes (normalised units).
    Diagnostics (no gradient): objective ``()``, iterations ``()`` int32 (outer iterations of
    the primal solver), converged ``()`` bool, support ``()`` int32 (size of the active set),
    stationarity ``()`` (norm of the restricted gradient at the returned point; NaN for
    :class:`~sdm_jax.adjoint.Unrolled`).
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


def make_adjoint(mode: str = "implicit", *, polish: int = 2, damping: float = 0.0,
                 n_unroll: int = 50, n_inner: int = 50) -> AbstractAdjoint:
    """The adjoint for the keyword shorthand of :func:`solve_differentiable`:
    ``"implicit"`` -> ``Implicit(polish, damping)``, ``"unrolled"`` -> ``Unrolled(n_unroll,
    n_inner)``."""
    if mode not in MODES:
        raise ValueError(f"unknown mode {mode!r}; choose one of {MODES}")
    for v, name in ((n_unroll, "n_unroll"), (n_inner, "n_inner")):
        if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < 1:
            raise ValueError(f"{name} must be a positive integer, got {v!r}")
    if isinstance(polish, bool) or not isinstance(polish, int | np.integer) or polish < 0:
        raise ValueError(f"polish must be an integer >= 0, got {polish!r}")
    if mode == "implicit":
        return Implicit(polish=int(polish), damping=float(damping))
    return Unrolled(n_steps=int(n_unroll), n_inner=int(n_inner))


# -- front door ---------------------------------------------------------------------------------
def _concrete_finite(x, name):
    if isinstance(x, jax.core.Tracer):
        return
    if not bool(np.all(np.isfinite(np.asarray(x)))):
        raise ValueError(f"{name} contains NaN or inf")


def _check(x2d, Bu, Bv, weights):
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


def solve_differentiable(x2d, Bu, Bv=None, alpha=DEFAULT_ALPHA, beta=DEFAULT_BETA, *,
                         weights=None, config: alt.Config | None = None,
                         adjoint: AbstractAdjoint | None = None, normalize: bool = True,
                         R0=None, mode: str = "implicit", n_unroll: int = 50, n_inner: int = 50,
                         polish: int = 2, damping: float = 0.0) -> DiffSolution:
    """Solve one SDM (or SR, ``Bv=None``) frame, differentiably in every input.

    Pure per-frame function: ``jax.vmap`` it over frames (and ``jit`` it).

    Args:
      x2d: ``(2, P)`` 2D joints (any unit).
      Bu: ``(K, 3, P)`` sparse atoms; Bv: ``(Kv, 3, P)`` dense atoms or ``None`` (SR).
      alpha: ``()`` l1 weight (> 0 for the implicit adjoint: at 0 the support is everything and
        the system is singular); beta: ``()`` ridge weight as ``beta/2||cv||^2`` (> 0 with Bv).
        Defaults: :data:`~sdm_jax.dictionary.DEFAULT_ALPHA` / ``DEFAULT_BETA`` (a
        :class:`~sdm_jax.Dictionary`'s recorded values are its
        ``hyperparameters``; :class:`~sdm_jax.nn.SDMLayer` uses them).
      weights: ``(P,)`` joint weights >= 0 (0 = missing joint). Not differentiated.
      config: solver settings of the primal (default :func:`default_config`).
      adjoint: :class:`~sdm_jax.adjoint.Implicit` (default) or
        :class:`~sdm_jax.adjoint.Unrolled`. Without it, the shorthand ``mode`` (``"implicit"``
        / ``"unrolled"``) with ``polish``, ``damping`` / ``n_unroll``, ``n_inner`` builds one
        (:func:`make_adjoint`).
      normalize: centre and scale the frame as :func:`sdm_jax.lift` does (differentiably);
        ``alpha``/``beta`` then refer to the normalised problem and outputs are rescaled.
      R0: ``(2, 3)`` start camera of the primal (orthonormal rows), e.g. a multistart winner
        or, for training, the true camera; the identity when ``None``. Not differentiated.
    Returns:
      :class:`DiffSolution` of ``(3, P)``, ``(3, P)``, ``(2, 3)``, ``(K,)``, ``(Kv,)`` arrays and
      diagnostics, in the result dtype of ``x2d`` and ``Bu``.
    Raises:
      ValueError: wrong shapes, NaN/inf (for concrete inputs), unknown mode.
    """
    _check(x2d, Bu, Bv, weights)
    if adjoint is None:
        adjoint = make_adjoint(mode, polish=polish, damping=damping, n_unroll=n_unroll,
                               n_inner=n_inner)
    elif not isinstance(adjoint, Implicit | Unrolled):
        raise TypeError(f"adjoint must be sdm_jax.adjoint.Implicit or Unrolled, got "
                        f"{type(adjoint).__name__}")
    if R0 is not None:
        if tuple(jnp.shape(R0)) != (2, 3):
            raise ValueError(f"R0 must have shape (2, 3), got {jnp.shape(R0)}")
        _concrete_finite(R0, "R0")
        if not isinstance(R0, jax.core.Tracer):
            check_cameras(R0, None, "R0", tol=1e-3)
    dtype = jnp.result_type(x2d, Bu, jnp.float32)
    K, _, P = jnp.shape(Bu)
    Bu_f = jnp.asarray(Bu, dtype).reshape(K, 3 * P)
    Bv_f = (jnp.zeros((0, 3 * P), dtype) if Bv is None
            else jnp.asarray(Bv, dtype).reshape(jnp.shape(Bv)[0], 3 * P))
    w = jnp.ones(P, dtype) if weights is None else jnp.asarray(weights, dtype)
    config = default_config(dtype) if config is None else config
    R0 = None if R0 is None else jnp.asarray(R0, dtype)
    return _solve(jnp.asarray(x2d, dtype), Bu_f, Bv_f, jnp.asarray(alpha, dtype),
                  jnp.asarray(beta, dtype), w, R0, config, adjoint, bool(normalize))


# one compiled program per shape, dtype and static setting: called eagerly, the solve would
# trace and compile its loops again on every call (14-24 s a frame); inside a caller's jit,
# vmap or grad it is inlined
@eqx.filter_jit
def _solve(X, Bu_f, Bv_f, alpha, beta, w, R0, config, adjoint, normalize) -> DiffSolution:
    P = X.shape[1]
    w = sg(w)
    S = residual_operator(w)
    if normalize:
        Xn, _, scale = normalise_2d(X, w)
    else:
        Xn, scale = X, jnp.ones((), X.dtype)
    Q, cu, cv, info = adjoint.solve(Xn, S, Bu_f, Bv_f, alpha, beta, config, R0)
    Y = (cu @ Bu_f + cv @ Bv_f).reshape(3, P)
    R = Q[:2]
    objective = sg(alt.objective(Xn, S, R, cu, cv, None, alpha, beta, Y))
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
    keep = lambda x: jnp.all(jnp.where(mask > 0, jnp.sign(x) == sign, True))
    x, _ = newton_polish(lambda x, _: obj(x, sg(theta)), x, jnp.zeros(()), int(polish),
                         keep=keep)
    return implicit_point(x, obj, theta)


__all__ = [
    "MODES",
    "DiffSolution",
    "default_config",
    "lasso_differentiable",
    "make_adjoint",
    "solve_differentiable",
]
