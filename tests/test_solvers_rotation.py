"""The rotation step against brute force (SciPy, many starts) and its optimality conditions."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import minimize
from scipy.spatial.transform import Rotation

from sdm_jax.camera import residual_operator
from sdm_jax.solvers.rotation import moments, riemannian_gradient, rotation_cost, rotation_step


def _problem(rng, P=15, noise=0.5):
    Y = rng.normal(size=(3, P)) * np.array([[1.0], [2.0], [0.4]])
    Q = Rotation.random(random_state=rng).as_matrix()
    X = (Q @ Y)[:2] + noise * rng.normal(size=(2, P))
    return X, Y


def _brute_force(C, N, rng, starts=40):
    C, N = np.asarray(C), np.asarray(N)

    def f(q):  # the cost in plain NumPy, independent of the code under test
        R = Rotation.from_rotvec(q).as_matrix()[:2]
        return -np.trace(R @ N) + 0.5 * np.sum((R @ C) * R)

    best = min((minimize(f, Rotation.random(random_state=rng).as_rotvec(), method="BFGS")
                for _ in range(starts)), key=lambda r: r.fun)
    return best.fun


@pytest.fixture(scope="module")
def step():
    return jax.jit(lambda C, N, R0, m: rotation_step(C, N, R0, method="exact"),
                   static_argnums=3)


def test_exact_step_matches_brute_force_and_is_stationary(step):
    rng = np.random.default_rng(0)
    gaps = []
    with jax.enable_x64(True):
        for trial in range(12):
            X, Y = _problem(rng, noise=rng.uniform(0, 1.5))
            C, N = moments(jnp.asarray(X), jnp.asarray(Y), residual_operator(jnp.ones(15)))
            R = step(C, N, jnp.eye(2, 3), 0)
            np.testing.assert_allclose(np.asarray(R @ R.T), np.eye(2), atol=1e-10)
            scale = float(jnp.trace(C))
            assert np.abs(np.asarray(riemannian_gradient(R, C, N))).max() < 1e-8 * scale
            gaps.append(float(rotation_cost(R, C, N)) - _brute_force(C, N, rng))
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
            C, N = moments(jnp.asarray(X), jnp.asarray(Y), residual_operator(jnp.ones(15)))
            R_prev = jnp.asarray(Rotation.random(random_state=rng).as_matrix()[:2])
            costs = {m: float(rotation_cost(rotation_step(C, N, R_prev, method=m), C, N))
                     for m in ("exact", "svd", "ls")}
            assert costs["exact"] <= min(costs["svd"], costs["ls"]) + 1e-10
            assert costs["exact"] <= float(rotation_cost(R_prev, C, N)) + 1e-12


def test_degenerate_shape_keeps_previous_camera():
    with jax.enable_x64(True):
        R_prev = jnp.asarray(Rotation.from_rotvec([0.1, 0.2, 0.3]).as_matrix()[:2])
        R = rotation_step(jnp.zeros((3, 3)), jnp.zeros((3, 2)), R_prev)
        np.testing.assert_array_equal(np.asarray(R), np.asarray(R_prev))
        assert np.all(np.isfinite(np.asarray(R)))


def test_unknown_method():
    with pytest.raises(ValueError, match="unknown rotation method"):
        rotation_step(jnp.eye(3), jnp.zeros((3, 2)), jnp.eye(2, 3), method="magic")


def test_shape_camera_recovers_the_camera_of_a_template():
    # known solution: X is an exact view of Y, so the cost's global minimum is the true camera
    from sdm_jax.lift import yaw_starts
    from sdm_jax.solvers.rotation import shape_camera

    rng = np.random.default_rng(3)
    f = jax.jit(lambda X, Y, w, s: shape_camera(X, Y, residual_operator(w), s, n_scale=30))
    for _ in range(5):
        X, Y = _problem(rng, noise=0.0)
        Q = Rotation.random(random_state=rng).as_matrix()
        X = (Q @ Y)[:2] + rng.normal(size=(2, 1))     # a 2D offset: S removes translation
        R = np.asarray(f(jnp.asarray(X), jnp.asarray(Y), jnp.ones(15), jnp.asarray(yaw_starts(8))))
        np.testing.assert_allclose(R @ R.T, np.eye(2), atol=1e-5)
        np.testing.assert_allclose(R, Q[:2], atol=1e-4)


def _scale_free_cost(R, C, N):
    # min over the scale k of the rotation cost of k Y: -tr(R N)^2 / (2 tr(R C R^T))
    t = max(np.trace(R @ N), 0.0)
    return -0.5 * t * t / np.sum((R @ C) * R)


def test_shape_camera_is_the_scale_free_optimum_and_honours_weights():
    from sdm_jax.lift import yaw_starts
    from sdm_jax.solvers.rotation import shape_camera

    rng = np.random.default_rng(4)
    X, Y = _problem(rng, noise=0.5)
    X = 2.5 * X                                   # not at the template's scale
    starts = jnp.asarray(yaw_starts(6))
    w = jnp.asarray(rng.uniform(0.2, 1.0, 15))
    S = residual_operator(w)
    R = np.asarray(shape_camera(jnp.asarray(X), jnp.asarray(Y), S, starts, n_scale=30),
                   np.float64)
    C, N = (np.asarray(a, np.float64) for a in moments(jnp.asarray(X), jnp.asarray(Y), S))

    def f(q):  # independent float64 brute force of the scale-free cost (SciPy, random starts)
        return _scale_free_cost(Rotation.from_rotvec(q).as_matrix()[:2], C, N)

    best = min(minimize(f, Rotation.random(random_state=rng).as_rotvec(), method="BFGS").fun
               for _ in range(30))
    assert _scale_free_cost(R, C, N) <= best + 1e-6 * abs(best)
    # unit weights through S = None (the centring) equal the explicit operator. In float64: this
    # noisy optimum is flat enough that float32 rounding of the two routes moved R by 6e-5 once.
    with jax.enable_x64(True):
        X64, Y64, s64 = (jnp.asarray(a, jnp.float64) for a in (X, Y, yaw_starts(6)))
        R1 = shape_camera(X64, Y64, None, s64)
        R2 = shape_camera(X64, Y64, residual_operator(jnp.ones(15, jnp.float64)), s64)
        np.testing.assert_allclose(R1, R2, atol=1e-7)
