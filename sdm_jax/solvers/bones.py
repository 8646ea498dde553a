"""An anthropometric prior on top of the SDM: the objective plus a bone-length term.

For one frame, with the skeleton's bone matrix ``D`` ``(P, P - 1)``
(:func:`sdm_jax.skeletons.bone_matrix`) and target bone lengths ``l`` ``(P - 1,)``::

    F(R, cu, cv) = 1/2 ||(X - R Y) S||^2 + alpha ||cu||_1 + beta/2 ||cv||^2
                   + weight/2 sum_b (||(Y D)_b|| - l_b)^2,        Y = cu Bu + cv Bv.

Ramakrishna et al. constrain bone-length proportions; here they are a penalty, so a pose the
dictionary cannot bend to the exact lengths still fits the 2D. The targets are proportions
times the summed bone length of the frame's SDM solution (:func:`targets`): PA-MPJPE and the
weak-perspective camera are blind to scale, so the prior fixes shape, not size.

:func:`refine` starts from an SDM solution and alternates, as Algorithm 1 does: monotone
accelerated proximal gradient on the codes for fixed ``R`` (the bone term is smooth but not
quadratic, so there is no closed form; :func:`code_update` never lets ``F`` increase), then the
exact rotation step for the new ``Y`` (the bone term does not depend on ``R``). Pure functions
of one frame; batch with ``jax.vmap``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from sdm_jax.solvers.alternating import Atoms, _apply_S, _rmul, objective, shape
from sdm_jax.solvers.rotation import moments, rotation_step

ROUNDS = 3          # rotation steps after the first code update, each followed by another
ITERATIONS = 200    # MFISTA iterations per code update


def lengths(Y, D):
    """``(P - 1,)`` bone lengths of ``Y`` ``(3, P)`` for the bone matrix ``D`` ``(P, P - 1)``."""
    B = Y @ D
    # the tiny floor keeps the gradient finite at a zero-length bone
    return jnp.sqrt(jnp.sum(B * B, axis=0) + jnp.finfo(Y.dtype).tiny)


def targets(Y, D, proportions):
    """Target lengths ``(P - 1,)``: ``proportions`` ``(P - 1,)`` (summing to 1) times the summed
    bone length of ``Y`` ``(3, P)``."""
    return proportions * jnp.sum(lengths(Y, D))


def prior_objective(X, S, R, cu, cv, atoms: Atoms, alpha, beta, D, target, weight):
    """``F`` of the module docstring for one frame: ``()``.

    X: ``(2, P)``; S: ``(P, P)`` residual operator or ``None`` (unit weights); R: ``(2, 3)``;
    cu: ``(K,)``; cv: ``(Kv,)``; D: ``(P, P - 1)``; target: ``(P - 1,)``; alpha, beta, weight:
    ``()``.
    """
    Y = shape(atoms, cu, cv)
    gap = lengths(Y, D) - target
    return objective(X, S, R, cu, cv, atoms, alpha, beta, Y=Y) + 0.5 * weight * jnp.sum(gap * gap)


def initial_step(atoms: Atoms, D, beta, weight) -> float:
    """A step ``1 / L`` (host float) from a Lipschitz bound ``L`` of the smooth part's gradient
    in the codes, exact for unit weights.

    ``||(R Y) S||^2 <= ||Y||^2`` for orthonormal rows and the centring operator, and the Hessian
    of ``1/2 (||v|| - l)^2`` is at most the identity, so the smooth part's Hessian is at most
    ``Bc (I + weight M) Bc^T + beta`` with ``Bc`` the stacked flat atoms and ``M = I_3 kron D D^T``.
    Other weights can exceed the bound; :func:`code_update` backtracks then.
    """
    Bc = np.concatenate([np.asarray(atoms.Bu, np.float64), np.asarray(atoms.Bv, np.float64)])
    Dn = np.asarray(D, np.float64)
    M = np.eye(Bc.shape[1]) + float(weight) * np.kron(np.eye(3), Dn @ Dn.T)
    w, V = np.linalg.eigh(M)
    half = (V * np.sqrt(w)) @ V.T
    L = np.linalg.eigvalsh(half @ (Bc.T @ Bc) @ half)[-1] + float(beta)
    return 1.0 / max(L, np.finfo(np.float64).tiny)


def code_update(X, S, R, cu, cv, atoms: Atoms, alpha, beta, D, target, weight, step,
                iterations: int = ITERATIONS):
    """Monotone FISTA (Beck and Teboulle's MFISTA) on ``(cu, cv)`` for fixed ``R``
    (soft-thresholding on ``cu``).

    A step is kept only if the smooth part lies under its quadratic model at that step size,
    else the step size halves; of the proximal point and the previous iterate the one with the
    lower ``F`` is kept, so ``F`` never increases. Arguments as :func:`prior_objective`; step:
    ``()`` initial step size; iterations: static. Returns ``(cu, cv, step)``.
    """
    K = cu.shape[0]

    def smooth(c):
        Y = shape(atoms, c[:K], c[K:])
        r = _apply_S(X - _rmul(R, Y), S)
        gap = lengths(Y, D) - target
        return (0.5 * jnp.sum(r * r) + 0.5 * beta * jnp.sum(c[K:] * c[K:])
                + 0.5 * weight * jnp.sum(gap * gap))

    def full(c, f):
        return f + alpha * jnp.sum(jnp.abs(c[:K]))

    def prox(z, t):
        u = z[:K]
        return jnp.concatenate([jnp.sign(u) * jnp.maximum(jnp.abs(u) - t * alpha, 0.0), z[K:]])

    def body(_, carry):
        x, Fx, y, tk, t = carry
        f, g = jax.value_and_grad(smooth)(y)
        z = prox(y - t * g, t)
        dz = z - y
        fz = smooth(z)
        ok = fz <= f + jnp.sum(g * dz) + 0.5 * jnp.sum(dz * dz) / t
        Fz = full(z, fz)
        better = Fz <= Fx
        x1, Fx1 = jnp.where(better, z, x), jnp.where(better, Fz, Fx)
        tk1 = 0.5 * (1.0 + jnp.sqrt(1.0 + 4.0 * tk * tk))
        y1 = x1 + (tk / tk1) * (z - x1) + ((tk - 1.0) / tk1) * (x1 - x)
        keep = lambda new, old: jnp.where(ok, new, old)
        return keep(x1, x), keep(Fx1, Fx), keep(y1, y), keep(tk1, tk), keep(t, 0.5 * t)

    c0 = jnp.concatenate([cu, cv])
    one = jnp.ones((), c0.dtype)
    x, _, _, _, step = jax.lax.fori_loop(0, iterations, body,
                                         (c0, full(c0, smooth(c0)), c0, one, step))
    return x[:K], x[K:], step


def refine(X, S, R, cu, cv, atoms: Atoms, alpha, beta, D, proportions, weight, step,
           rounds: int = ROUNDS, iterations: int = ITERATIONS):
    """The SDM solution ``(R, cu, cv)`` of one frame refined under the bone prior.

    Args:
      X: ``(2, P)`` normalised 2D; S: ``(P, P)`` or ``None``; R: ``(2, 3)``; cu: ``(K,)``;
      cv: ``(Kv,)``; atoms: :class:`~sdm_jax.solvers.alternating.Atoms`; alpha, beta,
      weight: ``()``; D: ``(P, P - 1)`` bone matrix; proportions: ``(P - 1,)`` summing to 1;
      step: ``()`` from :func:`initial_step`; rounds, iterations: static.
    Returns:
      ``(R, cu, cv, objective)``: camera ``(2, 3)``, codes, and ``F`` ``()`` at them. ``F`` is
      never above its value at the start; a non-finite start is returned unchanged.
    """
    target = targets(shape(atoms, cu, cv), D, proportions)

    def round_(i, carry):
        R1, cu1, cv1, t = carry
        C, N = moments(X, shape(atoms, cu1, cv1), S)
        # the first round updates the codes only; one loop body keeps the program small (its
        # compile time, not its run time, is what unrolled rounds cost)
        R1 = jnp.where(i > 0, rotation_step(C, N, R1), R1)
        return (R1, *code_update(X, S, R1, cu1, cv1, atoms, alpha, beta, D, target, weight, t,
                                 iterations))

    R1, cu1, cv1, _ = jax.lax.fori_loop(0, rounds + 1, round_,
                                        (R, cu, cv, jnp.asarray(step, X.dtype)))
    F = prior_objective(X, S, R1, cu1, cv1, atoms, alpha, beta, D, target, weight)
    ok = jnp.isfinite(F)
    return (jnp.where(ok, R1, R), jnp.where(ok, cu1, cu), jnp.where(ok, cv1, cv),
            jnp.where(ok, F, prior_objective(X, S, R, cu, cv, atoms, alpha, beta, D, target,
                                             weight)))


__all__ = ["code_update", "initial_step", "lengths", "prior_objective", "refine", "targets"]
