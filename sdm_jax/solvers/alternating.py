"""Algorithm 1: alternating minimisation of the SDM (and SR) objective, one frame at a time.

Pure functions of arrays; batch with ``jax.vmap``. The loop is::

    (cu, cv) <- exact joint minimiser for fixed R   (FISTA on the reduced lasso + closed-form cv)
    R        <- exact rotation step for fixed Y      (Newton on SO(3), see rotation.py)

until the relative objective change falls below ``tol``. See docs/ALGORITHM.md.

The outer loop is a fixed-point iteration on the camera alone (the codes are a function of
``R``), a map of SO(3) with three degrees of freedom. By default it is accelerated with
safeguarded Anderson mixing on that map (:func:`_anderson_candidate`): a proposed camera is
kept only if it lowers the objective by more than ``tol`` below what the plain steps had
reached, so the objective still never increases and only plain steps can stop the loop. ``Config(anderson=0)`` is the paper's plain alternation.
"""

from __future__ import annotations

import dataclasses
import enum
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from sdm_jax.camera import complete_rotation
from sdm_jax.objective import penalised
from sdm_jax.solvers import anderson
from sdm_jax.solvers.dense import RidgeFactor, lambda_max_bound, spd_inverse
from sdm_jax.solvers.rotation import _mm, expm_so3, moments, rotation_step
from sdm_jax.solvers.sparse import fista


class Atoms(NamedTuple):
    """Dictionary arrays in the flat layout the kernels use (shared by all frames).

    Bu: ``(K, 3P)``; Bv: ``(Kv, 3P)`` (``Kv = 0`` for SR); Gu, Gv: ``(3P, 3P)`` Gram matrices
    ``B^T B``, computed once per dictionary because every frame's projected Gram is
    ``T G T^T`` with the small per-frame ``T = R kron S^T``.
    """

    Bu: jax.Array
    Bv: jax.Array
    Gu: jax.Array
    Gv: jax.Array

    @classmethod
    def build(cls, Bu, Bv=None):
        """From ``(K, 3, P)`` (and ``(Kv, 3, P)`` or ``None``) atoms; NumPy atoms give NumPy
        arrays, built on the host without dispatching anything."""
        xp = np if isinstance(Bu, np.ndarray) else jnp
        K, _, P = Bu.shape
        Bu_f = Bu.reshape(K, 3 * P)
        Bv_f = (xp.zeros((0, 3 * P), Bu.dtype) if Bv is None
                else Bv.reshape(Bv.shape[0], 3 * P).astype(Bu.dtype))
        return cls(Bu_f, Bv_f, Bu_f.T @ Bu_f, Bv_f.T @ Bv_f)

    @property
    def num_joints(self):
        return self.Bu.shape[1] // 3


_METRICS = ("auto", "gauss_jordan", "spectral")


class Config(eqx.Module):
    """Solver settings (a pytree).

    The numbers ``max_iter``, ``tol``, ``inner_max_iter`` and ``inner_tol`` are leaves, so they
    are traced under ``jit``: one compiled program serves every tolerance and iteration cap. The
    remaining fields are static (they change the program). ``fixed_inner`` runs exactly
    ``inner_max_iter`` FISTA iterations per outer step (no early stop), which reverse-mode
    differentiation needs (:class:`~sdm_jax.adjoint.Unrolled`); ``inner_max_iter`` must then be a
    Python int.
    """

    max_iter: int | jax.Array = 1000
    tol: float | jax.Array = 1e-6
    inner_max_iter: int | jax.Array = 50
    inner_tol: float | jax.Array = 1e-6
    rotation: str = eqx.field(static=True, default="exact")
    # Newton steps per rotation start, warm-started from the last camera (docs/performance.md)
    n_newton: int = eqx.field(static=True, default=4)
    # atoms in the lasso's working set (see _working_set_lasso); None: 2P + 8; 0: FISTA on all K
    working_set: int | None = eqx.field(static=True, default=None)
    # Anderson memory of the outer (camera) iteration; 0: plain alternation (Algorithm 1)
    anderson: int = eqx.field(static=True, default=3)
    fixed_inner: bool = eqx.field(static=True, default=False)
    # the ridge metric's inverse (_metric): "auto" decides per call in the program (both
    # branches traced and compiled); "gauss_jordan" or "spectral" when the caller has decided
    # with gauss_jordan_metric already, as lift does on the host
    metric: str = eqx.field(static=True, default="auto")

    def __check_init__(self):
        if self.rotation not in ("exact", "svd", "ls"):
            raise ValueError(f"unknown rotation {self.rotation!r}; use 'exact', 'svd' or 'ls'")
        if self.metric not in _METRICS:
            raise ValueError(f"unknown metric {self.metric!r}; use one of {_METRICS}")

    def replace(self, **changes) -> Config:
        """A copy with ``changes`` applied (field names as in the class)."""
        return dataclasses.replace(self, **changes)


class RESULTS(enum.IntEnum):
    """Why a frame's solve stopped (``int8`` codes in results)."""

    successful = 0          # the relative objective change fell below ``tol``
    max_steps_reached = 1   # ``max_iter`` outer iterations without meeting ``tol``
    nonfinite = 2           # the objective became NaN or inf (degenerate input or settings)


class State(NamedTuple):
    """Per-frame solver state.

    R: (2,3) camera after the last rotation step; cu: (K,); cv: (Kv,) codes (optimal for the
    camera they were computed at); objective, prev: () at ``(R, cu, cv)`` and one accepted step
    before; iterations: () int32 outer iterations (rejected Anderson proposals included);
    converged: () bool; fista: () int32 FISTA iterations so far (diagnostics); hist_q, hist_g:
    (3, 3, m+1) the Anderson history, cameras the codes were computed at and the rotation steps
    they gave (oldest first, ``m = Config.anderson``); n_hist: () int32 valid history entries.
    """

    R: jax.Array
    cu: jax.Array
    cv: jax.Array
    objective: jax.Array
    prev: jax.Array
    iterations: jax.Array
    converged: jax.Array
    fista: jax.Array
    hist_q: jax.Array
    hist_g: jax.Array
    n_hist: jax.Array


# lift's stored programs (sdm_jax.programs) return solver states
jax.export.register_namedtuple_serialization(State, serialized_name="sdm_jax.alternating.State")


class Solution(NamedTuple):
    """:func:`postprocess` output for one frame: R ``(2, 3)``, cu ``(K,)``, cv ``(Kv,)``, Y
    ``(3, P)`` the shape, objective ``()``, iterations ``()`` int32, result ``()`` int8
    (:class:`RESULTS`)."""

    R: jax.Array
    cu: jax.Array
    cv: jax.Array
    Y: jax.Array
    objective: jax.Array
    iterations: jax.Array
    result: jax.Array


def init(atoms: Atoms, dtype, config: Config | None = None, R0=None, cu0=None, cv0=None) -> State:
    """Start state: ``R0`` ``(2, 3)`` (identity ``[I|0]`` when ``None``, the paper's "Ours") and
    codes ``cu0`` ``(K,)``, ``cv0`` ``(Kv,)`` (zeros when ``None``). ``config`` sets the Anderson
    history's length (default :class:`Config`)."""
    anderson = (Config() if config is None else config).anderson
    K, Kv = atoms.Bu.shape[0], atoms.Bv.shape[0]
    R = jnp.eye(2, 3, dtype=dtype) if R0 is None else jnp.asarray(R0, dtype)
    cu = jnp.zeros(K, dtype) if cu0 is None else jnp.asarray(cu0, dtype)
    cv = jnp.zeros(Kv, dtype) if cv0 is None else jnp.asarray(cv0, dtype)
    inf = jnp.asarray(jnp.inf, dtype)
    zero = jnp.zeros((), jnp.int32)
    hist = jnp.zeros((3, 3, int(anderson) + 1), dtype)
    return State(R, cu, cv, inf, inf, zero, jnp.zeros((), bool), zero, hist, hist, zero)


def _apply_S(Z, S):
    """``Z S`` for ``Z`` ``(D, P)``; ``S = None`` is the unit-weight case, the centring operator."""
    if S is None:
        return Z - jnp.mean(Z, axis=-1, keepdims=True)
    return jnp.sum(Z[:, :, None] * S[None, :, :], axis=1)


def _apply_St(Z, S):
    """``Z S^T`` for ``Z`` ``(D, P)`` (the centring operator is symmetric)."""
    if S is None:
        return Z - jnp.mean(Z, axis=-1, keepdims=True)
    return jnp.sum(Z[:, None, :] * S[None, :, :], axis=2)


def _rmul(R, Y):
    """``R Y`` for a ``(2, 3)`` or ``(3, 2)`` camera factor and ``(., P)`` joints, unrolled into
    row combinations: a batched tiny matmul runs matrix by matrix on XLA CPU, and a reduction
    over the short axis compiles to a slow strided loop."""
    return jnp.stack([sum(R[i, j] * Y[j] for j in range(R.shape[1])) for i in range(R.shape[0])])


def _matvec(A, x):
    # a batched (m, m) @ (m,) is a fast dot on XLA CPU, unlike the broadcast-and-sum
    # (docs/performance.md)
    return A @ x


def projected_gram(G, R, S):
    """``T G T^T`` ``(2P, 2P)`` for a dictionary Gram ``G`` ``(3P, 3P)``, ``T = R kron S^T``.

    Contracts ``R`` on the coordinate axes and ``S`` on the joint axes instead of forming the
    ``(2P, 3P)`` Kronecker product (about 20x fewer flops). With ``S = None`` (unit weights) the
    centring is applied to ``G`` itself, which does not depend on the frame.
    """
    P = G.shape[0] // 3
    G4 = G.reshape(3, P, 3, P)
    if S is None:
        G4 = G4 - jnp.mean(G4, axis=1, keepdims=True)
        G4 = G4 - jnp.mean(G4, axis=3, keepdims=True)
    # (4, 9) outer products of R's rows times the (9, P*P) blocks of G: one plain matmul
    RR = (R[:, None, :, None] * R[None, :, None, :]).reshape(4, 9)
    G9 = jnp.transpose(G4, (0, 2, 1, 3)).reshape(9, P * P)
    Gt = jnp.transpose((RR @ G9).reshape(2, 2, P, P), (0, 2, 1, 3))
    if S is not None:
        Gt = jnp.einsum("ap,iakb,bq->ipkq", S, Gt, S)
    Gt = Gt.reshape(2 * P, 2 * P)
    return 0.5 * (Gt + Gt.T)


def gauss_jordan_metric(beta, Gv):
    """``()`` bool: whether :func:`_metric` takes the Gauss-Jordan branch for this ``beta`` and
    dictionary Gram ``Gv`` ``(3P, 3P)`` (otherwise it calls LAPACK's ``eigh``, which the batch
    scheduler must not run from several threads at once; see :func:`~sdm_jax.lift.needs_lapack`)."""
    xp = np if isinstance(Gv, np.ndarray) else jnp   # NumPy: decided on the host
    return beta > 1e3 * xp.finfo(Gv.dtype).eps * xp.maximum(xp.trace(Gv), 1.0)


def _metric(Gv_t, beta, Gv, kind: str = "auto"):
    """``(M, Ainv)``: ``M = beta (Gv_t + beta I)^-1`` and ``(Gv_t + beta I)^+``, both ``(2P, 2P)``.

    Gauss-Jordan when ``beta`` is safely positive relative to the dictionary's scale (the usual
    case: fused vector work); the spectral :class:`RidgeFactor` (pseudo-inverse limit) otherwise,
    e.g. ``beta = 0``. With ``kind="auto"`` the test (:func:`gauss_jordan_metric`) runs in the
    program; it uses only the shared dictionary and ``beta``, so under ``vmap`` over frames it
    stays a real branch, not a select that would run both. ``"gauss_jordan"`` or ``"spectral"``
    (:attr:`Config.metric`) builds that branch alone: a smaller program, traced faster.
    """
    m = Gv_t.shape[0]
    eye = jnp.eye(m, dtype=Gv_t.dtype)

    def fast(Gv_t):
        Ainv = spd_inverse(Gv_t + beta * eye)
        return beta * Ainv, Ainv

    def exact(Gv_t):
        f = RidgeFactor(Gv_t, beta)
        return (f.U * f.metric) @ f.U.T, (f.U * f.inv) @ f.U.T

    if kind == "gauss_jordan":
        return fast(Gv_t)
    if kind == "spectral":
        return exact(Gv_t)
    return jax.lax.cond(gauss_jordan_metric(beta, Gv), fast, exact, Gv_t)


def working_set_size(config: Config, num_joints: int) -> int:
    """Atoms in the lasso working set: ``config.working_set``, or ``2P + 8`` when ``None``.

    ``2P`` because a lasso solution has at most ``rank A = 2P`` nonzeros; the 8 spare slots let
    atoms enter even when the support is full. 0 selects FISTA on all atoms.
    """
    return 2 * num_joints + 8 if config.working_set is None else int(config.working_set)


def _numerically_zero_as_inf(L, scale):
    """``L``, or ``inf`` (FISTA then keeps its start) when ``L`` is rounding noise.

    The metric ``M`` has eigenvalues in ``[0, 1]``, so the lasso Hessian is below ``scale`` (the
    trace of the unweighted Gram). With ``beta = 0`` and a dense dictionary that explains every
    2D pose, ``M`` vanishes on the data's span and the Hessian is rounding noise; a step of
    ``1 / L`` would then amplify the gradient's noise until it overflows (seen: NaN codes at
    alpha = beta = 0 from some start cameras). In exact arithmetic that lasso is
    ``min alpha ||x||_1`` over a constant, solved by any start at alpha = 0 and by 0 otherwise;
    keeping the warm start is the former and, after the shrinkage the outer steps apply, near
    the latter. 100 eps is far below any ``beta`` a user sets (``beta / lambda`` of 1e-5 in
    float32).
    """
    tiny = 100 * jnp.finfo(L.dtype).eps * scale
    return jnp.where(L > tiny, L, jnp.inf)


def _working_set_lasso(b, R, S, atoms: Atoms, alpha, metric, grad, c0, config: Config):
    """The reduced lasso solved on a working set of ``m`` atoms (:func:`working_set_size`).

    The set is the support of the warm start ``c0`` ``(K,)`` topped up with the zero atoms of
    largest gradient magnitude (the likeliest to enter). On it the problem is
    ``min 1/2 x^T H x - h_W^T x + alpha ||x||_1`` with the ``(m, m)`` Gram ``H = A_W^T M A_W``,
    formed once, so each FISTA iteration costs ``m^2`` instead of two ``(K, 3P)`` products. The
    support rarely moves between outer iterations, and an atom left out is picked up by the
    next outer iteration's gradient, so at convergence the codes satisfy the full lasso's
    optimality conditions (benchmarks/throughput.py checks them). If ``c0`` has more than ``m``
    nonzeros (not a lasso solution: those have at most ``2P``), the smallest are dropped.

    Returns:
      ``(c (K,), fista_iterations ())``.
    """
    K, P = atoms.Bu.shape[0], atoms.num_joints
    m = min(working_set_size(config, P), K)
    g = grad(c0)
    big = jnp.asarray(jnp.finfo(c0.dtype).max / 4, c0.dtype)
    _, idx = jax.lax.top_k(jnp.where(c0 != 0, big, jnp.abs(g)), m)
    Aw = jax.vmap(lambda y: _apply_S(_rmul(R, y.reshape(3, P)), S).reshape(-1))(atoms.Bu[idx])
    MA = jax.vmap(metric)(Aw)                       # (m, 2P); rows M a_k
    H = MA @ Aw.T
    hw = MA @ b
    # power 2: one m x m squaring; at most m^(1/4) loose, and iterations are cheap here
    # the step size is a setting of the algorithm, not a function of the model: no derivative
    L = jax.lax.stop_gradient(_numerically_zero_as_inf(lambda_max_bound(H, power=2),
                                                       jnp.sum(Aw * Aw)))
    res = fista(lambda x: H @ x - hw, c0[idx], alpha, L, max_iter=config.inner_max_iter,
                tol=config.inner_tol, fixed=config.fixed_inner)
    return jnp.zeros_like(c0).at[idx].set(res.x), res.iterations


def coefficient_step(X, S, R, atoms: Atoms, alpha, beta, cu0, config: Config):
    """Exact joint minimiser over ``(cu, cv)`` for a fixed camera.

    Eliminates ``cv`` in closed form (a ``2P x 2P`` inverse) and runs FISTA on the reduced lasso
    in ``cu`` with the metric ``M`` (docs/ALGORITHM.md): on a working set of atoms
    (:func:`_working_set_lasso`, the default) or on all ``K``. FISTA's step is ``1 / L`` with
    ``L`` a guaranteed upper bound on the largest eigenvalue of the lasso Hessian
    (:func:`~sdm_jax.solvers.dense.lambda_max_bound`), a few percent above it.

    Args:
      X: ``(2, P)``; S: ``(P, P)`` residual operator, or ``None`` for unit weights (the
        centring operator, applied without a ``P x P`` product); R: ``(2, 3)``;
      cu0: ``(K,)`` warm start.
    Returns:
      ``(cu (K,), cv (Kv,), inner_iterations ())``.
    """
    P = atoms.num_joints
    b = _apply_S(X, S).reshape(-1)
    Au = lambda c: _apply_S(_rmul(R, (c @ atoms.Bu).reshape(3, P)), S).reshape(-1)   # (K,)->(2P,)
    AuT = lambda r: atoms.Bu @ _rmul(R.T, _apply_St(r.reshape(2, P), S)).reshape(-1)  # (2P,)->(K,)
    if atoms.Bv.shape[0] > 0:
        M, Ainv = _metric(projected_gram(atoms.Gv, R, S), beta, atoms.Gv, config.metric)
        metric = lambda r: _matvec(M, r)
    else:
        M = None
        metric = lambda r: r
    h = AuT(metric(b))  # the constant part of the gradient, once per outer step
    grad = lambda c: AuT(metric(Au(c))) - h
    if working_set_size(config, P) > 0:
        cu, iters = _working_set_lasso(b, R, S, atoms, alpha, metric, grad, cu0, config)
    else:
        Gu_t = projected_gram(atoms.Gu, R, S)
        L = jax.lax.stop_gradient(_numerically_zero_as_inf(
            lambda_max_bound(Gu_t if M is None else M @ Gu_t), jnp.trace(Gu_t)))
        res = fista(grad, cu0, alpha, L, max_iter=config.inner_max_iter, tol=config.inner_tol,
                    fixed=config.fixed_inner)
        cu, iters = res.x, res.iterations
    if atoms.Bv.shape[0] > 0:
        r = _matvec(Ainv, b - Au(cu))
        cv = atoms.Bv @ _rmul(R.T, _apply_St(r.reshape(2, P), S)).reshape(-1)
    else:
        cv = jnp.zeros((0,), X.dtype)
    return cu, cv, iters


def shape(atoms: Atoms, cu, cv):
    """``Y (3, P)`` from codes."""
    y = cu @ atoms.Bu
    if atoms.Bv.shape[0] > 0:
        y = y + cv @ atoms.Bv
    return y.reshape(3, -1)


def objective(X, S, R, cu, cv, atoms: Atoms, alpha, beta, Y=None):
    """The SDM objective of docs/ALGORITHM.md for one frame: ``()`` (``S = None``: unit weights).

    ``Y``: the shape ``(3, P)`` of ``(cu, cv)`` if the caller has it already (``atoms`` is then
    not used and may be ``None``).
    """
    Y = shape(atoms, cu, cv) if Y is None else Y
    return penalised(_apply_S(X - _rmul(R, Y), S), cu, cv, alpha, beta)


def _log_so3(Q):
    """Rotation vector ``(3, *b)`` of ``Q`` ``(3, 3, *b)`` (inverse of ``expm_so3`` for angles
    below pi; near pi the result is inaccurate, which only makes a proposal get rejected)."""
    c = jnp.clip(0.5 * (Q[0, 0] + Q[1, 1] + Q[2, 2] - 1.0), -1.0, 1.0)
    th = jnp.arccos(c)
    small = th < 1e-3
    k = jnp.where(small, 0.5 + th * th / 12.0, th / (2.0 * jnp.sin(jnp.where(small, 1.0, th))))
    return k * jnp.stack([Q[2, 1] - Q[1, 2], Q[0, 2] - Q[2, 0], Q[1, 0] - Q[0, 1]])


def _anderson_candidate(state: State):
    """Type-II Anderson proposal ``(3, 3)`` for the camera map ``Q -> rotation_step(codes(Q))``.

    Works in rotation-vector coordinates at the newest history camera ``Q_k``: with ``x_j``,
    ``g_j`` the coordinates of the history cameras and of their rotation steps, it returns
    ``exp(x) Q_k`` for ``x`` the :func:`~sdm_jax.solvers.anderson.mix` of them. With fewer than
    two history entries, or a non-finite proposal, it returns the plain step (the current ``R``).
    """
    m1 = state.hist_q.shape[-1]
    G = complete_rotation(state.R)
    if m1 < 2:
        return G, jnp.zeros((), bool)
    Qk = state.hist_q[..., -1]
    xs = _log_so3(_mm(state.hist_q, Qk.T[..., None]))     # (3, m+1)
    gs = _log_so3(_mm(state.hist_g, Qk.T[..., None]))
    x, use = anderson.mix(xs, gs, state.n_hist)
    Qc = _mm(expm_so3(jnp.where(use, x, 0.0)), Qk)
    return jnp.where(use, Qc, G), use


def step(state: State, X, S, atoms: Atoms, alpha, beta, config: Config) -> State:
    """One iteration of Algorithm 1 (coefficients, then rotation) with the stopping test.

    With ``config.anderson > 0`` the coefficients are computed at the Anderson proposal instead
    of the current camera; the step is kept only if it lowers the objective below the current
    one (``state.objective``, the plain step's progress so far) by more than ``tol``, otherwise
    the state is left as it was with the history cut to its newest entry, so the next step is a
    plain one. Only plain steps can pass the stopping test.
    """
    Qc, proposed = _anderson_candidate(state) if config.anderson > 0 else (
        complete_rotation(state.R), jnp.zeros((), bool))
    cu, cv, fista_its = coefficient_step(X, S, Qc[:2], atoms, alpha, beta, state.cu, config)
    Y = shape(atoms, cu, cv)
    C, N = moments(X, Y, S)
    R = rotation_step(C, N, Qc[:2], method=config.rotation, n_newton=config.n_newton)
    f = objective(X, S, R, cu, cv, atoms, alpha, beta, Y)
    # A plain step is always kept: it is Algorithm 1 (and it cannot increase the objective). A
    # proposal must gain more than the stopping tolerance: one that merely ties would pass the
    # stopping test without saying whether the plain step still makes progress, so stopping is
    # decided by plain steps only, with the paper's rule.
    tiny = jnp.finfo(f.dtype).tiny
    small = jnp.abs(state.objective - f) <= config.tol * jnp.maximum(jnp.abs(f), tiny)
    accept = ~proposed | ((f <= state.objective) & ~small)
    conv = accept & small
    new = State(R, cu, cv, f, state.objective, state.iterations + 1, conv,
                state.fista + fista_its, state.hist_q, state.hist_g, state.n_hist)
    if config.anderson > 0:
        hq = jnp.concatenate([state.hist_q[..., 1:], Qc[..., None]], axis=-1)
        hg = jnp.concatenate([state.hist_g[..., 1:], complete_rotation(R)[..., None]], axis=-1)
        n = jnp.minimum(state.n_hist + 1, hq.shape[-1])
        new = new._replace(hist_q=hq, hist_g=hg, n_hist=n)
        rejected = state._replace(iterations=state.iterations + 1,
                                  fista=state.fista + fista_its,
                                  n_hist=jnp.minimum(state.n_hist, 1))
        new = jax.tree.map(lambda a, b: jnp.where(accept, a, b), new, rejected)
    return new


def terminate(state: State, config: Config):
    """``(done () bool, result () int8)``: whether the frame stops, and why (:class:`RESULTS`).

    A frame stops when the objective change met ``tol`` (judged by plain steps only, see
    :func:`step`), after ``max_iter`` outer iterations, or as soon as its objective is not
    finite (a NaN never meets ``tol``: without this it would run to ``max_iter``).
    """
    started = state.iterations > 0
    bad = started & ~jnp.isfinite(state.objective)
    capped = state.iterations >= config.max_iter
    done = state.converged | capped | bad
    result = jnp.where(bad, RESULTS.nonfinite,
                       jnp.where(state.converged, RESULTS.successful,
                                 RESULTS.max_steps_reached)).astype(jnp.int8)
    return done, result


def postprocess(state: State, atoms: Atoms, config: Config) -> Solution:
    """The :class:`Solution` of a final state (the shape assembled, the result code set)."""
    _, result = terminate(state, config)
    return Solution(state.R, state.cu, state.cv, shape(atoms, state.cu, state.cv),
                    state.objective, state.iterations, result)


def step_unless_done(state: State, X, S, atoms: Atoms, alpha, beta, config: Config) -> State:
    """One :func:`step` of one frame, or ``state`` unchanged (frozen) when :func:`terminate`
    stops it. Arguments as for :func:`step`: ``X`` ``(2, P)``, ``S`` ``(P, P)`` or ``None``."""
    new = step(state, X, S, atoms, alpha, beta, config)
    keep = ~terminate(state, config)[0]
    return jax.tree.map(lambda a, b: jnp.where(keep, a, b), new, state)


def run_block(state: State, X, S, atoms: Atoms, alpha, beta, config: Config, n_steps: int):
    """``n_steps`` (static) :func:`step_unless_done` s. ``n_steps`` fixed makes this the
    unrolled computation that reverse-mode differentiation follows
    (:class:`~sdm_jax.adjoint.Unrolled`); the batch engine's blocks stop early instead
    (:func:`sdm_jax.lift.solve_frames`)."""
    return jax.lax.fori_loop(
        0, n_steps, lambda _, s: step_unless_done(s, X, S, atoms, alpha, beta, config), state)


def solve(X, S, atoms: Atoms, alpha, beta, config: Config | None = None, state: State | None = None):
    """Algorithm 1 to termination for one frame (``lax.while_loop`` over :func:`step`;
    jit/vmap friendly; not reverse-differentiable: see :mod:`sdm_jax.adjoint`).

    Args:
      X: ``(2, P)`` centred 2D joints (normalised units); S: ``(P, P)`` residual operator, or
        ``None`` for unit weights; atoms: :class:`Atoms`; alpha, beta: ``()``; state: start
        (:func:`init` with the identity camera when ``None``).
    Returns:
      Final :class:`State` (:func:`postprocess` turns it into a :class:`Solution`).
    """
    config = Config() if config is None else config
    if state is None:
        state = init(atoms, X.dtype, config)
    return jax.lax.while_loop(
        lambda s: ~terminate(s, config)[0],
        lambda s: step(s, X, S, atoms, alpha, beta, config),
        state)
