"""The bone-prior refinement: its objective against an independent float64 formula, monotone
code updates, a planted solution it must not move, and targets it reaches when the atoms allow."""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from sdm_jax.camera import residual_operator
from sdm_jax.skeletons import bone_matrix
from sdm_jax.solvers import alternating as alt
from sdm_jax.solvers import bones
from tests._problems import unit_atoms

SKELETON = "humaneva15"   # 15 joints, 14 bones
# one dictionary shape for every test, a dense part spanning all poses (3P atoms), and one
# iteration budget: every refine call below shares one compiled program
P, K, KV = 15, 4, 45
ITERATIONS = 3000
D = bone_matrix(SKELETON)


def _problem(seed, K=K, Kv=KV):
    rng = np.random.default_rng(seed)
    Bu, Bv = unit_atoms(rng, K, P), unit_atoms(rng, Kv, P)
    cu = np.zeros(K)
    cu[rng.choice(K, 3, replace=False)] = rng.uniform(1.0, 2.0, 3)
    cv = 0.3 * rng.normal(size=Kv)
    R = Rotation.random(random_state=rng).as_matrix()[:2]
    X = rng.normal(size=(2, P))
    return rng, Bu, Bv, X, R, cu, cv


def _reference_objective(X, w, R, cu, cv, Bu, Bv, alpha, beta, target, weight):
    """The module docstring's F in float64 NumPy, written out independently."""
    Y = np.tensordot(cu, Bu, 1) + np.tensordot(cv, Bv, 1)
    r = X - R @ Y
    r = r - (r @ w / w.sum())[:, None]           # best translation under the weights
    L = np.linalg.norm(Y @ D, axis=0)
    return (0.5 * np.sum(r * r * w) + alpha * np.abs(cu).sum() + 0.5 * beta * cv @ cv
            + 0.5 * weight * np.sum((L - target) ** 2))


@pytest.mark.parametrize("unit", [True, False])
def test_objective_matches_an_independent_float64_formula(unit):
    rng, Bu, Bv, X, R, cu, cv = _problem(0)
    w = np.ones(P) if unit else rng.uniform(0.2, 1.5, P)
    target = rng.uniform(0.1, 0.5, P - 1)
    with jax.enable_x64(True):
        atoms = alt.Atoms.build(jnp.asarray(Bu), jnp.asarray(Bv))
        S = None if unit else residual_operator(jnp.asarray(w))
        got = bones.prior_objective(jnp.asarray(X), S, jnp.asarray(R), jnp.asarray(cu),
                                    jnp.asarray(cv), atoms, 0.2, 1.5, jnp.asarray(D),
                                    jnp.asarray(target), 3.0)
        want = _reference_objective(X, w, R, cu, cv, Bu, Bv, 0.2, 1.5, target, 3.0)
    np.testing.assert_allclose(float(got), want, rtol=1e-12)


@pytest.fixture(scope="module")
def update():
    with jax.enable_x64(True):
        fn = jax.jit(bones.code_update, static_argnames=("iterations",))
    return fn


@settings(max_examples=12, deadline=None)
@given(seed=st.integers(0, 10_000), weight=st.floats(0.1, 30.0), unit=st.booleans())
def test_code_updates_never_increase_the_objective(update, seed, weight, unit):
    rng, Bu, Bv, X, R, cu, cv = _problem(seed)
    w = np.ones(P) if unit else rng.uniform(0.0, 2.0, P)
    with jax.enable_x64(True):
        atoms = alt.Atoms.build(jnp.asarray(Bu), jnp.asarray(Bv))
        S = None if unit else residual_operator(jnp.asarray(w))
        Dj = jnp.asarray(D)
        target = bones.targets(alt.shape(atoms, jnp.asarray(cu), jnp.asarray(cv)), Dj,
                               jnp.full(P - 1, 1.0 / (P - 1)))
        step = bones.initial_step(atoms, D, 1.0, weight)
        f = [float(bones.prior_objective(X, S, R, cu, cv, atoms, 0.1, 1.0, Dj, target, weight))]
        c = (jnp.asarray(cu), jnp.asarray(cv), jnp.asarray(step))
        for _ in range(4):
            c = update(X, S, R, c[0], c[1], atoms, 0.1, 1.0, Dj, target, weight, c[2],
                       iterations=5)
            f.append(float(bones.prior_objective(X, S, R, c[0], c[1], atoms, 0.1, 1.0, Dj,
                                                 target, weight)))
    assert all(b <= a * (1 + 1e-12) + 1e-15 for a, b in itertools.pairwise(f)), f
    assert f[-1] < f[0]


def test_initial_step_bounds_the_curvature_for_unit_weights():
    """The step's L is at least the smooth part's largest Hessian eigenvalue (finite
    differences of the gradient, float64)."""
    _, Bu, Bv, X, R, cu, cv = _problem(3)
    with jax.enable_x64(True):
        atoms = alt.Atoms.build(jnp.asarray(Bu), jnp.asarray(Bv))
        Dj = jnp.asarray(D)
        target = jnp.full(P - 1, 0.05)
        L = 1.0 / bones.initial_step(atoms, D, 1.0, 5.0)

        def smooth(c):
            return (bones.prior_objective(X, None, R, c[:K], c[K:], atoms, 0.0, 1.0, Dj, target,
                                          5.0))
        H = jax.jit(jax.hessian(smooth))(jnp.concatenate([jnp.asarray(cu), jnp.asarray(cv)]))
    assert np.linalg.eigvalsh(np.asarray(H))[-1] <= L * (1 + 1e-9)


@pytest.fixture(scope="module")
def refine():
    with jax.enable_x64(True):
        fn = jax.jit(lambda *a: bones.refine(*a, iterations=ITERATIONS))
    return fn


# slow: the three tests of the whole refinement compile its program (10-20 s on 2 cores); the
# default suite keeps the objective, the code step and the step size, and tests/test_lift.py
# runs the refinement through lift
@pytest.mark.slow
def test_a_global_optimum_with_the_proportions_does_not_move(refine):
    """A planted frame (X = R Y exactly, alpha = beta = 0) whose own proportions are the prior:
    F is 0 there, its global minimum, and its gradient is zero, so the refinement keeps it."""
    _, Bu, Bv, _, R, cu, cv = _problem(5)
    with jax.enable_x64(True):
        atoms = alt.Atoms.build(jnp.asarray(Bu), jnp.asarray(Bv))
        Y = alt.shape(atoms, jnp.asarray(cu), jnp.asarray(cv))
        X = jnp.asarray(R) @ Y
        L = bones.lengths(Y, jnp.asarray(D))
        R1, cu1, cv1, F = refine(X, None, jnp.asarray(R), jnp.asarray(cu), jnp.asarray(cv), atoms,
                                 0.0, 0.0, jnp.asarray(D), L / L.sum(), 10.0,
                                 bones.initial_step(atoms, D, 0.0, 10.0))
    np.testing.assert_allclose(np.asarray(R1), R, atol=1e-9)
    np.testing.assert_allclose(np.asarray(cu1), cu, atol=1e-9)
    np.testing.assert_allclose(np.asarray(cv1), cv, atol=1e-9)
    assert abs(float(F)) < 1e-18


@pytest.mark.slow
def test_complete_atoms_reach_the_prior_and_keep_the_2d(refine):
    """With a dense part spanning every pose (3P atoms, beta tiny, weight 3) and a start whose depths are
    stretched (so that a pose with the prior's proportions and the same 2D exists), the refined
    pose has the prior's proportions and still fits the 2D."""
    rng = np.random.default_rng(7)
    Bv = np.eye(3 * P).reshape(3 * P, 3, P)
    Bu = unit_atoms(rng, K, P)
    Q = Rotation.random(random_state=rng).as_matrix()
    Y_true = rng.normal(size=(3, P))
    X = Q[:2] @ Y_true
    Y0 = Y_true + 0.5 * np.outer(Q[2], Q[2] @ Y_true)     # depth x 1.5, the same 2D
    L_true = np.linalg.norm(Y_true @ D, axis=0)
    props = L_true / L_true.sum()
    with jax.enable_x64(True):
        atoms = alt.Atoms.build(jnp.asarray(Bu), jnp.asarray(Bv))
        step = bones.initial_step(atoms, D, 1e-6, 3.0)
        R1, cu, cv, _ = refine(jnp.asarray(X), None, jnp.asarray(Q[:2]), jnp.zeros(K),
                               jnp.asarray(Y0.reshape(-1)), atoms, 0.0, 1e-6, jnp.asarray(D),
                               jnp.asarray(props), 3.0, step)
        Y1 = np.asarray(alt.shape(atoms, cu, cv))
    L0, L = np.linalg.norm(Y0 @ D, axis=0), np.linalg.norm(Y1 @ D, axis=0)
    assert np.abs(L0 / L0.sum() - props).max() > 0.01          # the start is off
    assert np.abs(L / L.sum() - props).max() < 1e-5
    r = X - np.asarray(R1) @ Y1
    r -= r.mean(axis=1, keepdims=True)
    assert np.sqrt(np.mean(r * r)) < 1e-4 * np.sqrt(np.mean(X * X))


@pytest.mark.slow
def test_a_nonfinite_start_comes_back_unchanged(refine):
    _, Bu, Bv, X, R, cu, cv = _problem(9)
    X = X.copy()
    X[0, 0] = np.nan
    with jax.enable_x64(True):
        atoms = alt.Atoms.build(jnp.asarray(Bu), jnp.asarray(Bv))
        out = refine(jnp.asarray(X), None, jnp.asarray(R), jnp.asarray(cu), jnp.asarray(cv),
                     atoms, 0.1, 1.0, jnp.asarray(D), jnp.full(P - 1, 1.0 / (P - 1)), 3.0,
                     bones.initial_step(atoms, D, 1.0, 3.0))
    np.testing.assert_array_equal(np.asarray(out[0]), R)
    np.testing.assert_array_equal(np.asarray(out[1]), cu)
    np.testing.assert_array_equal(np.asarray(out[2]), cv)
