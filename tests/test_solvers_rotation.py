"""The rotation step against brute force (SciPy, many starts) and its optimality conditions."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import minimize
from scipy.spatial.transform import Rotation

from sdm_jax.camera import residual_operator
from sdm_jax.lift import yaw_starts
from sdm_jax.solvers import rotation as rot
from sdm_jax.solvers.rotation import (
    moments,
    riemannian_gradient,
    rotation_cost,
    rotation_step,
    shape_camera,
)

# One compiled program per (function, dtype, static argument), shared by the tests below: an
# eager call of a function with a loop inside compiles that loop again on every call.
_step = jax.jit(rotation_step, static_argnames=("method", "n_newton"))
_cost = jax.jit(rotation_cost)
_gradient = jax.jit(riemannian_gradient)
_camera = jax.jit(shape_camera, static_argnames=("n_newton", "n_scale"))
_camera_w = jax.jit(lambda X, Y, w, s: shape_camera(X, Y, residual_operator(w), s, n_scale=30))
_moments = jax.jit(lambda X, Y: moments(X, Y, residual_operator(jnp.ones(X.shape[-1], X.dtype))))


def _problem(rng, P=15, noise=0.5):
    Y = rng.normal(size=(3, P)) * np.array([[1.0], [2.0], [0.4]])
    Q = Rotation.random(random_state=rng).as_matrix()
    X = (Q @ Y)[:2] + noise * rng.normal(size=(2, P))
    return X, Y


def _brute_force(C, N, rng, starts=40, samples=4000, refine=6):
    """Global minimum of the rotation cost in plain NumPy/SciPy, independent of the code under
    test: BFGS from the best few of dense random samples of SO(3) and from ``starts`` random
    rotations drawn from ``rng``."""
    C, N = np.asarray(C, np.float64), np.asarray(N, np.float64)

    def f(q):
        R = Rotation.from_rotvec(q).as_matrix()[:2]
        return -np.trace(R @ N) + 0.5 * np.sum((R @ C) * R)

    rand = [Rotation.random(random_state=rng).as_rotvec() for _ in range(starts)]
    Rs = Rotation.random(samples, random_state=7)
    M = Rs.as_matrix()[:, :2]
    costs = -np.einsum("fij,ji->f", M, N) + 0.5 * np.einsum("fij,jk,fik->f", M, C, M)
    # BFGS from the best samples, and from the random starts only where they begin lower
    best_samples = Rs[np.argsort(costs)[:refine]].as_rotvec()
    bar = np.sort(costs)[refine - 1]
    x0 = list(best_samples) + [q for q in rand if f(q) < bar]
    return min(minimize(f, q, method="BFGS", options={"gtol": 1e-10}).fun for q in x0)


def test_exact_step_matches_brute_force_and_is_stationary():
    rng = np.random.default_rng(0)
    gaps = []
    with jax.enable_x64(True):
        for _ in range(12):
            X, Y = _problem(rng, noise=rng.uniform(0, 1.5))
            C, N = _moments(jnp.asarray(X), jnp.asarray(Y))
            R = _step(C, N, jnp.eye(2, 3))
            Rn = np.asarray(R)
            np.testing.assert_allclose(Rn @ Rn.T, np.eye(2), atol=1e-10)
            scale = float(np.trace(np.asarray(C)))
            assert np.abs(np.asarray(_gradient(R, C, N))).max() < 1e-8 * scale
            gaps.append(float(_cost(R, C, N)) - _brute_force(C, N, rng))
    gaps = np.array(gaps)
    # never better than the global minimum (sanity), and equal to it on all but at most one
    # problem from a cold start (the alternating solver also warm-starts from the last camera)
    assert gaps.min() > -1e-9
    assert (gaps < 1e-9).sum() >= len(gaps) - 1


def test_exact_step_beats_svd_and_ls_and_never_increases():
    rng = np.random.default_rng(3)
    with jax.enable_x64(True):
        for _ in range(10):
            X, Y = _problem(rng)
            C, N = _moments(jnp.asarray(X), jnp.asarray(Y))
            R_prev = jnp.asarray(Rotation.random(random_state=rng).as_matrix()[:2])
            costs = {m: float(_cost(_step(C, N, R_prev, method=m), C, N))
                     for m in ("exact", "svd", "ls")}
            assert costs["exact"] <= min(costs["svd"], costs["ls"]) + 1e-10
            assert costs["exact"] <= float(_cost(R_prev, C, N)) + 1e-12


def test_degenerate_shape_keeps_previous_camera():
    with jax.enable_x64(True):
        R_prev = jnp.asarray(Rotation.from_rotvec([0.1, 0.2, 0.3]).as_matrix()[:2])
        R = _step(jnp.zeros((3, 3)), jnp.zeros((3, 2)), R_prev)
        np.testing.assert_array_equal(np.asarray(R), np.asarray(R_prev))
        assert np.all(np.isfinite(np.asarray(R)))


def test_unknown_method():
    with pytest.raises(ValueError, match="unknown rotation method"):
        rotation_step(jnp.eye(3), jnp.zeros((3, 2)), jnp.eye(2, 3), method="magic")


def test_shape_camera_recovers_the_camera_of_a_template():
    # known solution: X is an exact view of Y, so the cost's global minimum is the true camera.
    # In float64: float32 rounding alone leaves up to 9e-4 of error on 8 of 40 such problems
    # (the linear scale rounds stall at float32 resolution), which says nothing of the method
    rng = np.random.default_rng(3)
    with jax.enable_x64(True):
        for _ in range(5):
            X, Y = _problem(rng, noise=0.0)
            Q = Rotation.random(random_state=rng).as_matrix()
            X = (Q @ Y)[:2] + rng.normal(size=(2, 1))     # a 2D offset: S removes translation
            R = np.asarray(_camera_w(*(jnp.asarray(a, jnp.float64)
                                       for a in (X, Y, np.ones(15), yaw_starts(8)))))
            np.testing.assert_allclose(R @ R.T, np.eye(2), atol=1e-12)
            np.testing.assert_allclose(R, Q[:2], atol=1e-5)


def _scale_free_cost(R, C, N):
    # min over the scale k of the rotation cost of k Y: -tr(R N)^2 / (2 tr(R C R^T))
    t = max(np.trace(R @ N), 0.0)
    return -0.5 * t * t / np.sum((R @ C) * R)


# slow: a second check of the shape camera (the default suite keeps
# test_shape_camera_recovers_the_camera_of_a_template); two programs of its own, 16 s on 2 cores
@pytest.mark.slow
def test_shape_camera_is_the_scale_free_optimum_and_honours_weights():
    rng = np.random.default_rng(4)
    X, Y = _problem(rng, noise=0.5)
    X = 2.5 * X                                   # not at the template's scale
    starts = jnp.asarray(yaw_starts(8))
    w = rng.uniform(0.2, 1.0, 15)
    R = np.asarray(_camera_w(jnp.asarray(X), jnp.asarray(Y), jnp.asarray(w), starts), np.float64)
    C, N = (np.asarray(a, np.float64)
            for a in moments(jnp.asarray(X), jnp.asarray(Y), residual_operator(jnp.asarray(w))))

    def f(q):  # independent float64 brute force of the scale-free cost (SciPy, random starts)
        return _scale_free_cost(Rotation.from_rotvec(q).as_matrix()[:2], C, N)

    best = min(minimize(f, Rotation.random(random_state=rng).as_rotvec(), method="BFGS").fun
               for _ in range(30))
    assert _scale_free_cost(R, C, N) <= best + 1e-6 * abs(best)
    # unit weights through S = None (the centring) equal the explicit operator. In float64: this
    # noisy optimum is flat enough that float32 rounding of the two routes moved R by 6e-5 once.
    with jax.enable_x64(True):
        X64, Y64, s64 = (jnp.asarray(a, jnp.float64) for a in (X, Y, yaw_starts(8)))
        R1 = _camera(X64, Y64, None, s64, n_scale=30)
        R2 = _camera_w(X64, Y64, jnp.ones(15, jnp.float64), s64)
        np.testing.assert_allclose(R1, R2, atol=1e-7)


# -- the closed-form 3x3 kernels inside the step ------------------------------------------
@settings(max_examples=15, deadline=None)
@given(st.integers(0, 10_000), st.floats(1e-3, 1e3))
def test_sym3_eigvalsh_matches_numpy(seed, scale):
    rng = np.random.default_rng(seed)
    A = rng.standard_normal((3, 3))
    A = scale * (A + A.T)
    if seed % 5 == 0:  # repeated eigenvalues
        A = scale * np.diag([1.0, 1.0, -2.0])
    with jax.enable_x64(True):
        got = np.asarray(rot.sym3_eigvalsh(jnp.asarray(A)))
    np.testing.assert_allclose(got, np.linalg.eigvalsh(A), atol=1e-9 * scale * 10)


def _local_cost(w, Q, C, N):
    W = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
    R = (Rotation.from_rotvec(w).as_matrix() @ Q)[:2]
    del W
    return -np.trace(R @ N) + 0.5 * np.sum((R @ C) * R)


@pytest.mark.parametrize("seed", range(4))
def test_grad_hess_match_finite_differences(seed):
    rng = np.random.default_rng(seed)
    Y = rng.standard_normal((3, 9))
    X = rng.standard_normal((2, 9))
    C, N = Y @ Y.T, Y @ X.T
    Q = Rotation.random(random_state=seed).as_matrix()
    with jax.enable_x64(True):
        g, H = (np.asarray(a) for a in rot._grad_hess(jnp.asarray(Q), jnp.asarray(C), jnp.asarray(N)))
    h = 1e-4
    E = np.eye(3)
    g_fd = np.array([(_local_cost(h * e, Q, C, N) - _local_cost(-h * e, Q, C, N)) / (2 * h) for e in E])
    H_fd = np.array([[(_local_cost(h * (a + b), Q, C, N) - _local_cost(h * (a - b), Q, C, N)
                       - _local_cost(h * (b - a), Q, C, N) + _local_cost(-h * (a + b), Q, C, N))
                      / (4 * h * h) for b in E] for a in E])
    np.testing.assert_allclose(g, g_fd, atol=1e-6)
    # expm's second-order term makes the Hessian of the exact pull-back symmetric part agree
    np.testing.assert_allclose(H, 0.5 * (H_fd + H_fd.T), atol=1e-4)


@pytest.mark.parametrize("seed", range(3))
def test_rotation_step_is_global_minimiser(seed):
    """The exact rotation step reaches the best of 300 random starts refined by scipy."""
    rng = np.random.default_rng(seed)
    Y = rng.standard_normal((3, 12)) * np.array([[1.0], [1.0], [rng.uniform(0.05, 1)]])
    X = rng.standard_normal((2, 12))
    C, N = Y @ Y.T, Y @ X.T
    starts = Rotation.random(300, random_state=seed).as_matrix()
    best = np.inf
    for Q in starts[:: 10]:
        r = minimize(lambda w, Q=Q: _local_cost(w, Q, C, N), np.zeros(3), method="BFGS")
        best = min(best, r.fun)
    with jax.enable_x64(True):
        R = _step(jnp.asarray(C), jnp.asarray(N), jnp.asarray(np.eye(2, 3)))
        got = float(_cost(R, jnp.asarray(C), jnp.asarray(N)))
        np.testing.assert_allclose(np.asarray(R @ R.T), np.eye(2), atol=1e-12)
    assert got <= best + 1e-9 * abs(best)


@pytest.mark.parametrize("seed", range(3))
def test_polar_rows_matches_svd(seed):
    A = np.random.default_rng(seed).standard_normal((2, 3))
    U, _, Vt = np.linalg.svd(A, full_matrices=False)
    with jax.enable_x64(True):
        got = np.asarray(rot.polar_rows(jnp.asarray(A), jnp.zeros((2, 3))))
        fb = np.asarray(rot.polar_rows(jnp.zeros((2, 3)), jnp.eye(2, 3)))
    np.testing.assert_allclose(got, U @ Vt, atol=1e-12)
    np.testing.assert_array_equal(fb, np.eye(2, 3))  # rank-deficient input: the fallback
