"""Type-II Anderson mixing for a fixed-point map ``x -> g(x)`` (Walker & Ni, 2011).

The per-frame solver (:mod:`~sdm_jax.solvers.alternating`, on the camera's rotation vector) and
the temporal solver (:mod:`~sdm_jax.solvers.temporal`, on every frame's camera and codes) both
accelerate a linearly converging alternation with it. Both safeguard the proposal with their
objective (a proposal is kept only if the step taken from it lowers the objective); this module
is the mixing alone: a pure function of the history.
"""

from __future__ import annotations

import jax.numpy as jnp

from sdm_jax.solvers.dense import spd_inverse

#: Ridge on the least-squares fit, relative to its trace: near convergence the residual
#: differences become nearly collinear (the ridge's effect on iteration counts:
#: docs/performance.md).
RIDGE = 1e-6


def mix(xs, gs, n_valid):
    """The Anderson proposal from a history of points and their images.

    With ``f_j = g_j - x_j``, returns ``g_k - dG gamma``, ``gamma`` the (slightly regularised)
    least-squares fit of the newest residual ``f_k`` by the residual differences ``dF``; ``dG``
    are the differences of the images. Only the newest ``n_valid`` columns are used.

    Args:
      xs, gs: ``(N, m + 1)`` points and their images ``g(x)``, oldest first.
      n_valid: ``()`` int32, how many of the newest columns are valid (``<= m + 1``).
    Returns:
      ``(x (N,), ok () bool)``: the proposal, and whether it is one (at least two valid columns
      and a finite result); when ``ok`` is False, ``x`` is not to be used.
    """
    m1 = xs.shape[-1]
    fs = gs - xs
    valid = jnp.arange(m1 - 1) >= (m1 - n_valid)           # both ends of the difference valid
    dF = jnp.where(valid, fs[:, 1:] - fs[:, :-1], 0.0)      # (N, m)
    dG = jnp.where(valid, gs[:, 1:] - gs[:, :-1], 0.0)
    A = dF.T @ dF
    A = A + jnp.diag(jnp.where(valid, RIDGE * jnp.trace(A) + jnp.finfo(A.dtype).tiny, 1.0))
    # spd_inverse, not a LAPACK solve: under vmap (the per-frame solver) it is fused vector
    # work, and the engine's threads may not run batched LAPACK at once
    gamma = spd_inverse(A) @ (dF.T @ fs[:, -1])
    x = gs[:, -1] - dG @ gamma
    return x, (n_valid >= 2) & jnp.all(jnp.isfinite(x))
