"""Temporal SDM: the SDM objective of every frame of a sequence, solved jointly with a
smoothness prior along time (docs/temporal.md).

With frames ``t`` on one axis (several sequences concatenated; ``link`` says where one ends),
the objective is::

    sum_t 1/2 ||(X_t - R_t Y_t) S_t||^2 + alpha ||cu_t||_1 + beta/2 ||cv_t||^2
        + lam/2 sum_t ||D2(r Y)_t||^2 + mu/2 sum_t ||D2(R)_t||^2

with ``Y_t = cu_t Bu + cv_t Bv`` the canonical-frame shape, ``D2(Z)_t = Z_{t-1} - 2 Z_t +
Z_{t+1}`` (only where the three frames belong to one sequence) and ``r_t`` the ratio of frame
``t``'s normalisation scale to its sequence's, so the prior compares poses in one unit even
though every frame keeps ``lift``'s own normalisation. ``lam = mu = 0`` is ``lift``'s per-frame
problem.

Block-coordinate descent, each block solved on all frames at once (no loop over frames):

* codes: FISTA on all ``(cu_t, cv_t)`` jointly, the temporal term in the smooth part, with a
  step size per frame and block (a diagonal majoriser of the Hessian, so neither frames whose
  projected dictionary is small nor the dense block are held back by the others);
* cameras: the exact rotation step of :mod:`~sdm_jax.solvers.rotation` per frame, on three
  colour classes ``t mod 3`` in turn. The camera term is linear in ``R_t`` (rows orthonormal,
  so ``||R_t||^2 = 2``) and enters the step as a change of the cross moment ``N``; frames of one
  colour do not share a second difference, so each class is an exact block update.

The sweeps converge linearly (like the per-frame alternation), so they are accelerated with
safeguarded Anderson mixing (:mod:`~sdm_jax.solvers.anderson`) on the map ``(R, c) -> sweep(R,
c)`` of all frames at once: a sweep is taken from the mixed point (its cameras projected back to
orthonormal rows) and kept only if it lowers the joint objective by more than ``tol``; otherwise
the state is left as it was and the next sweep is a plain one. So the objective never increases
and only plain sweeps can stop the loop, as in :func:`~sdm_jax.solvers.alternating.step`.

Pure functions of arrays; shapes are given per argument (F frames, P joints, K + Kv atoms).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from sdm_jax.camera import residual_operator
from sdm_jax.solvers import anderson
from sdm_jax.solvers.alternating import Atoms, projected_gram
from sdm_jax.solvers.dense import lambda_max_bound
from sdm_jax.solvers.rotation import rotation_step
from sdm_jax.solvers.sparse import fista


class Problem(NamedTuple):
    """The data of a joint solve (a pytree; every field has the frame axis F first).

    X: ``(F, 2, P)`` normalised 2D joints; w: ``(F, P)`` joint weights >= 0 (0 = missing, at
    least one positive per frame); ratio: ``(F,)`` frame scale over its sequence's scale;
    link: ``(F,)`` 1.0 where frames ``t - 1, t, t + 1`` belong to one sequence (a second
    difference is centred at ``t``), else 0.0.
    """

    X: jax.Array
    w: jax.Array
    ratio: jax.Array
    link: jax.Array


class Weights(NamedTuple):
    """Penalty weights, traced: alpha ``()`` (l1 on cu), beta ``()`` or ``(Kv,)`` (ridge on cv,
    ``1/2 sum_k beta_k cv_k^2``: a per-coordinate ridge lets a caller solve the dense codes in
    a rescaled basis), lam ``()`` (pose second differences), mu ``()`` (camera second
    differences)."""

    alpha: jax.Array
    beta: jax.Array
    lam: jax.Array
    mu: jax.Array


class Budget(NamedTuple):
    """Iteration settings, all ``()`` and traced (one program serves them all): max_iter outer
    block sweeps, tol relative objective change to stop, inner_max_iter / inner_tol FISTA."""

    max_iter: jax.Array
    tol: jax.Array
    inner_max_iter: jax.Array
    inner_tol: jax.Array


class State(NamedTuple):
    """Joint solver state: R ``(F, 2, 3)``; c ``(F, K + Kv)`` codes ``[cu | cv]``; objective,
    prev ``()`` total objective now and one accepted sweep before; iterations ``()`` int32 sweeps
    (rejected Anderson proposals included); converged ``()`` bool; fista ``()`` int32 FISTA
    iterations so far; hist_x, hist_g ``(F (6 + K + Kv), m + 1)`` the Anderson history, the
    flattened ``[R | c]`` each sweep started from and the one it reached (oldest first; ``(0,
    1)`` without mixing); n_hist ``()`` int32 valid history columns; broke_down ``()`` bool: a
    plain sweep reached a non-finite objective (the state is then the last finite one)."""

    R: jax.Array
    c: jax.Array
    objective: jax.Array
    prev: jax.Array
    iterations: jax.Array
    converged: jax.Array
    fista: jax.Array
    hist_x: jax.Array
    hist_g: jax.Array
    n_hist: jax.Array
    broke_down: jax.Array


# -- the difference operators along time ------------------------------------------------------
def second_difference(Z, link):
    """``D2(Z)`` ``(F, ...)``: ``link_t (Z_{t-1} - 2 Z_t + Z_{t+1})`` (0 at the two ends).

    Args:
      Z: ``(F, ...)``; link: ``(F,)`` (see :class:`Problem`).
    """
    pad = [(1, 1)] + [(0, 0)] * (Z.ndim - 1)
    Zp = jnp.pad(Z, pad)
    d = Zp[:-2] - 2.0 * Zp[1:-1] + Zp[2:]
    return d * link.reshape((-1,) + (1,) * (Z.ndim - 1))


def second_difference_adjoint(G):
    """``D2^T`` without the mask: ``G_{t-1} - 2 G_t + G_{t+1}`` with zeros beyond the ends.

    The (1, -2, 1) stencil is symmetric, so ``D2^T G = D2^T (link G)`` is this applied to a
    masked ``G``: callers pass ``second_difference``'s output, which is masked already.
    """
    return second_difference(G, jnp.ones(G.shape[0], G.dtype))


def _abs_stencil(z, link):
    """``|D2|^T |D2| z`` for ``z`` ``(F,)``: row sums of the absolute difference operator."""
    zp = jnp.pad(z, (1, 1))
    y = link * (zp[:-2] + 2.0 * zp[1:-1] + zp[2:])
    yp = jnp.pad(y, (1, 1))
    return yp[:-2] + 2.0 * yp[1:-1] + yp[2:]


# -- objective --------------------------------------------------------------------------------
def _basis(atoms: Atoms):
    """``(K + Kv, 3P)`` all atoms stacked: the codes ``c = [cu | cv]`` give ``Y = c B``."""
    return jnp.concatenate([atoms.Bu, atoms.Bv], axis=0)


def _shapes(c, atoms: Atoms):
    """``(F, 3, P)`` shapes of codes ``c`` ``(F, K + Kv)``."""
    return (c @ _basis(atoms)).reshape(c.shape[0], 3, atoms.num_joints)


def _rmul(R, Y):
    """``R_t Y_t`` for ``R`` ``(F, m, n)`` and ``Y`` ``(F, n, P)``, as ``n`` broadcast products:
    a batched tiny matmul runs matrix by matrix on XLA CPU, this fuses across frames."""
    return sum(R[:, :, j, None] * Y[:, None, j, :] for j in range(R.shape[2]))


def _centre(Z, w):
    """``Z - weighted mean over joints`` for ``Z`` ``(F, D, P)``, ``w`` ``(F, P)``."""
    return Z - jnp.sum(Z * w[:, None, :], axis=2, keepdims=True) / jnp.sum(
        w, axis=1)[:, None, None]


def _weighted_residual(problem: Problem, R, Y):
    """``E S S^T`` ``(F, 2, P)`` for ``E = X - R Y``: with ``S`` the residual operator of
    :func:`~sdm_jax.camera.residual_operator`, ``S S^T`` is ``w`` times the weighted centring
    (the weighted centred residual sums to zero), so no ``P x P`` product is needed."""
    return problem.w[:, None, :] * _centre(problem.X - _rmul(R, Y), problem.w)


def frame_objective(problem: Problem, atoms: Atoms, R, c, w: Weights):
    """``(F,)`` each frame's own SDM objective (no temporal term) at cameras ``R`` ``(F, 2, 3)``
    and codes ``c`` ``(F, K + Kv)``."""
    K = atoms.Bu.shape[0]
    E = _centre(problem.X - _rmul(R, _shapes(c, atoms)), problem.w)
    return (0.5 * jnp.sum(problem.w[:, None, :] * E * E, axis=(1, 2)) + w.alpha * jnp.sum(jnp.abs(c[:, :K]), axis=1)
            + 0.5 * jnp.sum(w.beta * c[:, K:] ** 2, axis=1))


def temporal_terms(problem: Problem, atoms: Atoms, R, c):
    """``(pose, camera)``, both ``()``: ``1/2 ||D2(r Y)||^2`` and ``1/2 ||D2(R)||^2``
    (unweighted; the objective multiplies them by ``lam`` and ``mu``)."""
    Z = problem.ratio[:, None, None] * _shapes(c, atoms)
    dz, dr = second_difference(Z, problem.link), second_difference(R, problem.link)
    return 0.5 * jnp.sum(dz * dz), 0.5 * jnp.sum(dr * dr)


def objective(problem: Problem, atoms: Atoms, R, c, w: Weights):
    """``()`` the joint objective of the module docstring."""
    pose, cam = temporal_terms(problem, atoms, R, c)
    return jnp.sum(frame_objective(problem, atoms, R, c, w)) + w.lam * pose + w.mu * cam


# -- the two blocks ---------------------------------------------------------------------------
def _step_sizes(problem: Problem, atoms: Atoms, R, w: Weights):
    """``(F, K + Kv)`` per-frame, per-block Lipschitz bounds of the codes' smooth part.

    A diagonal matrix above the Hessian. Per block (``cu``, ``cv``): each frame's projected Gram
    bound (data), plus the temporal part bounded by its absolute row sums (Gershgorin: ``diag(|A|
    1) - A`` is diagonally dominant, hence PSD) times the block's Gram's largest eigenvalue, plus
    the ridge on ``cv``. With both blocks the sum is doubled (``H <= 2 diag(H_uu, H_vv)`` for
    any PSD ``H``): a little slower for both, but each block gets its own scale, so a
    well-scaled ``cv`` basis is not held back by the sparse atoms' largest direction.
    """
    S = jax.vmap(residual_operator)(problem.w)
    r = problem.ratio
    rows = w.lam * r * _abs_stencil(r, problem.link)                    # (F,)
    K, Kv = atoms.Bu.shape[0], atoms.Bv.shape[0]

    def block(G):
        data = jax.vmap(lambda Rt, St: lambda_max_bound(projected_gram(G, Rt, St)))(R, S)
        return data + lambda_max_bound(G) * rows

    if Kv == 0:
        return jnp.broadcast_to(block(atoms.Gu)[:, None], (R.shape[0], K))
    Lu = jnp.broadcast_to(block(atoms.Gu)[:, None], (R.shape[0], K))
    Lv = block(atoms.Gv)[:, None] + jnp.broadcast_to(w.beta, (Kv,))[None, :]
    return 2.0 * jnp.concatenate([Lu, Lv], axis=1)


def codes_step(problem: Problem, atoms: Atoms, R, c0, w: Weights, budget: Budget):
    """Joint minimiser over all codes for fixed cameras ``R`` ``(F, 2, 3)``: FISTA from ``c0``
    ``(F, K + Kv)``, the l1 term on the ``cu`` columns only. Returns ``(c (F, K + Kv), its ())``.
    """
    K, Kv = atoms.Bu.shape[0], atoms.Bv.shape[0]
    B = _basis(atoms)
    F, P = c0.shape[0], atoms.num_joints
    r = problem.ratio[:, None, None]
    ridge = jnp.concatenate([jnp.zeros(K, c0.dtype), jnp.broadcast_to(w.beta, (Kv,))])

    def grad(c):
        Y = (c @ B).reshape(F, 3, P)
        g_data = -_rmul(jnp.swapaxes(R, 1, 2), _weighted_residual(problem, R, Y))
        g_time = w.lam * r * second_difference_adjoint(second_difference(r * Y, problem.link))
        return (g_data + g_time).reshape(F, 3 * P) @ B.T + ridge * c

    L = jax.lax.stop_gradient(_step_sizes(problem, atoms, R, w))
    alpha = jnp.concatenate([jnp.full(K, 1.0, c0.dtype), jnp.zeros(Kv, c0.dtype)]) * w.alpha
    res = fista(grad, c0, alpha, L, max_iter=budget.inner_max_iter, tol=budget.inner_tol)
    return res.x, res.iterations


def camera_step(problem: Problem, atoms: Atoms, R, c, w: Weights, n_newton: int = 4):
    """Exact rotation step of every frame with the camera coupling, colour by colour.

    For frame ``t`` the camera term is ``mu tr(R_t^T b_t) + const`` with ``b_t`` the
    off-diagonal part of ``(D2^T D2 R)_t``, so the step minimises ``-tr(R (N - mu b_t^T)) +
    1/2 tr(R C R^T)``: :func:`~sdm_jax.solvers.rotation.rotation_step` with a shifted ``N``.

    Args:
      R: ``(F, 2, 3)`` cameras; c: ``(F, K + Kv)`` codes (fixed). Returns ``(F, 2, 3)``.
    """
    Y = _shapes(c, atoms)
    Yc = _centre(Y, problem.w) * jnp.sqrt(problem.w)[:, None, :]
    Xc = _centre(problem.X, problem.w) * jnp.sqrt(problem.w)[:, None, :]
    # the moments Y S (X S)^T of rotation.py, from the weighted centring (see
    # _weighted_residual)
    C = jnp.einsum("fip,fjp->fij", Yc, Yc)                     # (F, 3, 3)
    N = jnp.einsum("fip,fjp->fij", Yc, Xc)                     # (F, 3, 2)
    link = problem.link
    lp = jnp.pad(link, (1, 1))
    diag = lp[:-2] + 4.0 * lp[1:-1] + lp[2:]                  # (D2^T D2)_tt
    step = jax.vmap(lambda C, N, R: rotation_step(C, N, R, n_newton=n_newton))
    # one colour at a time, each step on that colour's frames only (static strided slices)
    for k in range(3):
        b = second_difference_adjoint(second_difference(R, link)) - diag[:, None, None] * R
        sel = slice(k, None, 3)
        Nk = N[sel] - w.mu * jnp.swapaxes(b[sel], 1, 2)
        R = R.at[sel].set(step(C[sel], Nk, R[sel]))
    return R


# -- the loop ---------------------------------------------------------------------------------
def init(problem: Problem, atoms: Atoms, R0, c0, w: Weights, memory: int = 0) -> State:
    """Start state at cameras ``R0`` ``(F, 2, 3)`` and codes ``c0`` ``(F, K + Kv)`` (typically
    ``lift``'s per-frame solution), with an Anderson history of ``memory`` (static) sweeps
    (0: plain block-coordinate sweeps)."""
    f = objective(problem, atoms, R0, c0, w)
    zero = jnp.zeros((), jnp.int32)
    n = R0.shape[0] * (6 + c0.shape[1]) if memory > 0 else 0
    hist = jnp.zeros((n, memory + 1), f.dtype)
    no = jnp.zeros((), bool)
    return State(R0, c0, f, jnp.asarray(jnp.inf, f.dtype), zero, no, zero, hist, hist, zero, no)


def _flatten(R, c):
    """``(F (6 + K + Kv),)``: every frame's camera and codes in one vector."""
    return jnp.concatenate([R.reshape(R.shape[0], 6), c], axis=1).reshape(-1)


def _nearest_cameras(A):
    """The nearest ``(F, 2, 3)`` cameras (orthonormal rows) to ``A`` ``(F, 2, 3)``: the polar
    factor ``(A A^T)^(-1/2) A``, with the ``2 x 2`` square root in closed form (``sqrt(M) = (M +
    sqrt(det M) I) / sqrt(tr M + 2 sqrt(det M))``), so no per-frame LAPACK call. Rank-deficient
    rows give non-finite cameras, which the caller treats as no proposal."""
    M = jnp.einsum("fij,fkj->fik", A, A)
    s = jnp.sqrt(jnp.maximum(M[:, 0, 0] * M[:, 1, 1] - M[:, 0, 1] * M[:, 1, 0], 0.0))
    t = jnp.sqrt(M[:, 0, 0] + M[:, 1, 1] + 2.0 * s)
    a, b, d = (M[:, 0, 0] + s) / t, M[:, 0, 1] / t, (M[:, 1, 1] + s) / t   # sqrt(M), symmetric
    det = a * d - b * b
    inv = jnp.stack([jnp.stack([d, -b], -1), jnp.stack([-b, a], -1)], -2) / det[:, None, None]
    return jnp.einsum("fij,fjk->fik", inv, A)


def _proposal(state: State):
    """``(R, c, proposed)``: the Anderson point of the history, or the current state when there
    is none (too short a history, or a non-finite proposal)."""
    if state.hist_x.shape[-1] < 2:
        return state.R, state.c, jnp.zeros((), bool)
    x, ok = anderson.mix(state.hist_x, state.hist_g, state.n_hist)
    F = state.R.shape[0]
    x = x.reshape(F, -1)
    R = _nearest_cameras(x[:, :6].reshape(F, 2, 3))
    ok = ok & jnp.all(jnp.isfinite(R))
    return (jnp.where(ok, R, state.R), jnp.where(ok, x[:, 6:], state.c), ok)


def step(state: State, problem: Problem, atoms: Atoms, w: Weights, budget: Budget,
         n_newton: int = 4) -> State:
    """One block sweep (codes, then cameras), from the Anderson proposal when the state has a
    history (see the module docstring), and the stopping test (relative change of the joint
    objective below ``tol``, plain sweeps only)."""
    R0, c0, proposed = _proposal(state)
    c, its = codes_step(problem, atoms, R0, c0, w, budget)
    R = camera_step(problem, atoms, R0, c, w, n_newton)
    f = objective(problem, atoms, R, c, w)
    tiny = jnp.finfo(f.dtype).tiny
    small = jnp.abs(state.objective - f) <= budget.tol * jnp.maximum(jnp.abs(f), tiny)
    # a proposal must gain more than the tolerance: a tie would stop the loop without saying
    # whether plain sweeps still make progress. A non-finite sweep is never kept (very stiff
    # priors in float32 can overflow); after a plain one the loop stops at the last finite state
    finite = jnp.isfinite(f)
    accept = finite & (~proposed | ((f <= state.objective) & ~small))
    new = State(R, c, f, state.objective, state.iterations + 1, accept & small,
                state.fista + its, state.hist_x, state.hist_g, state.n_hist, state.broke_down)
    if state.hist_x.shape[-1] >= 2:
        push = lambda h, v: jnp.concatenate([h[:, 1:], v[:, None]], axis=1)
        new = new._replace(hist_x=push(state.hist_x, _flatten(R0, c0)),
                           hist_g=push(state.hist_g, _flatten(R, c)),
                           n_hist=jnp.minimum(state.n_hist + 1, state.hist_x.shape[-1]))
    rejected = state._replace(iterations=state.iterations + 1, fista=state.fista + its,
                              n_hist=jnp.minimum(state.n_hist, 1),
                              broke_down=state.broke_down | (~proposed & ~finite))
    return jax.tree.map(lambda a, b: jnp.where(accept, a, b), new, rejected)


def solve(problem: Problem, atoms: Atoms, R0, c0, w: Weights, budget: Budget,
          n_newton: int = 4, memory: int = 0) -> State:
    """Block sweeps from ``(R0, c0)`` until the objective's relative change is below ``tol``,
    ``max_iter`` sweeps, or a non-finite objective (at the start, or after a plain sweep:
    ``broke_down``, the last finite state returned); Anderson mixing over ``memory`` (static)
    sweeps when ``memory > 0``. Returns the final :class:`State`."""

    def cond(s):
        return ((s.iterations < budget.max_iter) & ~s.converged & jnp.isfinite(s.objective)
                & ~s.broke_down)

    return jax.lax.while_loop(cond, lambda s: step(s, problem, atoms, w, budget, n_newton),
                              init(problem, atoms, R0, c0, w, memory))
