import functools
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sdm_jax.solvers.sparse import fista, lasso_kkt_violation, soft_threshold

# Every random problem is embedded in one (M_PAD, K_PAD) shape: zero rows change neither the
# gradient nor L, and the coefficient of a zero column has zero gradient and stays at zero, so
# the padded problem has the original's solution plus zeros. One compiled program then serves
# every drawn size (a new shape would compile a new one, about 8 s each).
M_PAD, K_PAD = 20, 60


@functools.partial(jax.jit, static_argnames=("max_iter",))
def _fista_least_squares(A, b, alpha, L, tol, max_iter):
    return fista(lambda x: A.T @ (A @ x - b), jnp.zeros(A.shape[1], A.dtype), alpha, L,
                 max_iter=max_iter, tol=tol)


_kkt = jax.jit(lasso_kkt_violation)


def test_soft_threshold():
    x = jnp.array([-3.0, -0.5, 0.0, 0.2, 2.0])
    np.testing.assert_allclose(np.asarray(soft_threshold(x, 1.0)), [-2.0, 0, 0, 0, 1.0])


@settings(max_examples=15, deadline=None)
@given(st.integers(3, M_PAD), st.integers(2, K_PAD), st.floats(0.01, 2.0), st.integers(0, 9999))
def test_fista_satisfies_kkt(m, K, alpha, seed):
    rng = np.random.default_rng(seed)
    A, b = rng.normal(size=(m, K)), rng.normal(size=m)
    Ap, bp = np.zeros((M_PAD, K_PAD)), np.zeros(M_PAD)
    Ap[:m, :K], bp[:m] = A, b
    L = float(np.linalg.norm(A, 2) ** 2)
    with jax.enable_x64(True):
        res = _fista_least_squares(jnp.asarray(Ap), jnp.asarray(bp), alpha, L, 1e-13, 20000)
        assert bool(res.converged)
        np.testing.assert_array_equal(np.asarray(res.x)[K:], 0.0)
        assert float(_kkt(jnp.asarray(Ap), jnp.asarray(bp), res.x, alpha)) < 1e-6 * max(1.0, alpha)


def test_large_alpha_gives_zero():
    rng = np.random.default_rng(0)
    A = jnp.asarray(rng.normal(size=(8, 5)), jnp.float32)
    b = jnp.asarray(rng.normal(size=8), jnp.float32)
    alpha = float(np.abs(np.asarray(A.T @ b)).max()) * 1.01
    res = fista(lambda x: A.T @ (A @ x - b), jnp.ones(5, jnp.float32), alpha, 50.0, max_iter=500)
    np.testing.assert_array_equal(np.asarray(res.x), 0.0)


def test_agrees_with_jaxopt_proximal_gradient():
    """jaxopt (unmaintained; imported only here) as an independent lasso solver."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        jaxopt = pytest.importorskip("jaxopt")
    rng = np.random.default_rng(5)
    with jax.enable_x64(True):
        A = jnp.asarray(rng.normal(size=(30, 80)))
        b = jnp.asarray(rng.normal(size=30))
        alpha = 0.3
        ours = fista(lambda x: A.T @ (A @ x - b), jnp.zeros(80), alpha,
                     float(np.linalg.norm(np.asarray(A), 2) ** 2), max_iter=50000, tol=1e-14).x
        pg = jaxopt.ProximalGradient(fun=lambda x: 0.5 * jnp.sum((A @ x - b) ** 2),
                                     prox=jaxopt.prox.prox_lasso, maxiter=50000, tol=1e-12)
        theirs = pg.run(jnp.zeros(80), hyperparams_prox=alpha).params
        np.testing.assert_allclose(np.asarray(ours), np.asarray(theirs), atol=1e-7)
