"""Anderson mixing (sdm_jax.solvers.anderson) against known solutions and an independent float64
NumPy least-squares reference."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from sdm_jax.solvers import anderson

N, M = 4, 4                     # the map's dimension, the history's differences

_mix = jax.jit(anderson.mix)


def affine_history(seed, m=M):
    """``m + 1`` points ``xs`` and their images ``gs = A xs + b`` under a contractive affine map
    (eigenvalues in [-0.5, 0.5]), both ``(N, m + 1)`` float64, and the map's fixed point. The
    points step along random orthonormal directions, so the differences are well conditioned."""
    rng = np.random.default_rng(seed)
    Q = np.linalg.qr(rng.standard_normal((N, N)))[0]
    A = Q @ np.diag(rng.uniform(-0.5, 0.5, N)) @ Q.T
    b = rng.standard_normal(N)
    steps = np.linalg.qr(rng.standard_normal((N, N)))[0][:, :m]
    xs = rng.standard_normal(N)[:, None] + np.concatenate(
        [np.zeros((N, 1)), np.cumsum(steps, axis=1)], axis=1)
    return xs, A @ xs + b[:, None], np.linalg.solve(np.eye(N) - A, b)


@settings(max_examples=20, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_full_history_of_an_affine_map_gives_its_fixed_point(seed):
    """With as many independent differences as dimensions, type-II Anderson is exact on an
    affine map (the newest residual is fitted exactly, and the map is affine), up to the small
    ridge."""
    with jax.enable_x64(True):
        xs, gs, fixed = affine_history(seed)
        x, ok = _mix(jnp.asarray(xs), jnp.asarray(gs), jnp.int32(M + 1))
        assert bool(ok)
        err0 = np.linalg.norm(gs[:, -1] - fixed)
        assert np.linalg.norm(np.asarray(x) - fixed) <= 1e-4 * err0


@settings(max_examples=20, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(2, M + 1))
def test_matches_the_regularised_normal_equations(seed, n_valid):
    """Against the regularised normal equations in float64 NumPy on the newest ``n_valid``
    columns (the ridge ``RIDGE * trace``, as documented)."""
    with jax.enable_x64(True):
        xs, gs, _ = affine_history(seed)
        x, ok = _mix(jnp.asarray(xs), jnp.asarray(gs), jnp.int32(n_valid))
        f = gs - xs
        dF = np.diff(f[:, -n_valid:], axis=1)
        dG = np.diff(gs[:, -n_valid:], axis=1)
        A = dF.T @ dF
        gamma = np.linalg.solve(A + anderson.RIDGE * np.trace(A) * np.eye(A.shape[0]),
                                dF.T @ f[:, -1])
        want = gs[:, -1] - dG @ gamma
        assert bool(ok)
        np.testing.assert_allclose(np.asarray(x), want, rtol=0,
                                   atol=1e-8 * max(np.abs(want).max(), 1.0))


def test_no_proposal_without_two_entries_or_when_not_finite():
    xs, gs, _ = affine_history(0)
    xs, gs = jnp.asarray(xs, jnp.float32), jnp.asarray(gs, jnp.float32)
    assert not bool(_mix(xs, gs, jnp.int32(1))[1])
    assert not bool(_mix(xs, gs, jnp.int32(0))[1])
    assert not bool(_mix(xs, gs.at[0, -1].set(jnp.nan), jnp.int32(M + 1))[1])
    assert bool(_mix(xs, gs, jnp.int32(2))[1])
