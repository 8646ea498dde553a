"""Tests of the independent float64 NumPy reference (tests/reference/numpy_sdm.py).

Every check here is against something computed another way: brute-force sampling of SO(3) with
SciPy refinement, finite differences, ``numpy.linalg.solve`` of the normal equations, the lasso
KKT conditions written with an explicit P x P matrix S, or a planted solution.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import minimize
from scipy.spatial.transform import Rotation

try:
    from tests.reference import numpy_sdm as ref
except ModuleNotFoundError:  # pytest started from elsewhere: the repo root is not on sys.path
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from tests.reference import numpy_sdm as ref


# ---------------------------------------------------------------------------------- helpers


def S_matrix(w):
    """S = (I - w 1^T / sum w) diag(sqrt w), written exactly as in docs/ALGORITHM.md."""
    P = w.size
    return (np.eye(P) - np.outer(w, np.ones(P)) / w.sum()) @ np.diag(np.sqrt(w))


def unit_atoms(rng, K, P):
    B = rng.standard_normal((K, 3, P))
    return B / np.linalg.norm(B, axis=(1, 2), keepdims=True)


def linear_map(R, B, S):
    """(2P, K) matrix of c -> vec(R (sum_k c_k B_k) S), built column by column."""
    return np.stack([(R @ Bk @ S).ravel() for Bk in B], 1)


def rot_loss(X, R, Y, S):
    return 0.5 * np.sum(((X - R @ Y) @ S) ** 2)


def random_rotation_problem(rng, P=9, weights=False):
    # anisotropic shapes give rotation problems with several local minima
    Y = rng.standard_normal((3, P)) * rng.uniform(0.2, 3.0, (3, 1))
    X = rng.standard_normal((2, P))
    w = rng.uniform(0.0, 2.0, P) if weights else np.ones(P)
    return X, Y, w


def brute_force_rotation(X, Y, w, n_samples=20000, n_refine=12):
    """Best value over dense random SO(3) samples, each of the best refined by BFGS."""
    S = S_matrix(w)
    Qs = Rotation.random(n_samples, random_state=7).as_matrix()
    vals = 0.5 * np.sum((((X - Qs[:, :2] @ Y)) @ S) ** 2, (1, 2))
    best = np.inf
    for i in np.argsort(vals)[:n_refine]:
        q0 = Rotation.from_matrix(Qs[i])

        def fun(v, q0=q0):
            return rot_loss(X, (Rotation.from_rotvec(v) * q0).as_matrix()[:2], Y, S)

        best = min(best, minimize(fun, np.zeros(3), method="BFGS", options={"gtol": 1e-10}).fun)
    return best


# ---------------------------------------------------------------------------------- objective


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), P=st.integers(3, 12), K=st.integers(1, 6),
       sdm=st.booleans())
def test_objective_matches_explicit_formula_and_ignores_translation(seed, P, K, sdm):
    rng = np.random.default_rng(seed)
    Bu = unit_atoms(rng, K, P)
    Bv = unit_atoms(rng, 3, P) if sdm else None
    cu, cv = rng.standard_normal(K), (rng.standard_normal(3) if sdm else None)
    X = rng.standard_normal((2, P))
    R = Rotation.random(random_state=seed % 1000).as_matrix()[:2]
    w = rng.uniform(0.1, 2.0, P)
    Y = np.einsum("k,kap->ap", cu, Bu) + (np.einsum("k,kap->ap", cv, Bv) if sdm else 0)
    expect = (rot_loss(X, R, Y, S_matrix(w)) + 0.3 * np.abs(cu).sum()
              + (0.5 * 0.7 * cv @ cv if sdm else 0.0))
    got = ref.objective(X, R, cu, cv, Bu, Bv, 0.3, 0.7, w)
    assert got == pytest.approx(expect, rel=1e-12, abs=1e-12)
    shifted = ref.objective(X + rng.standard_normal((2, 1)) * 10, R, cu, cv, Bu, Bv, 0.3, 0.7, w)
    assert shifted == pytest.approx(got, rel=1e-9, abs=1e-9)


# ---------------------------------------------------------------------------------- rotation


@pytest.mark.parametrize("seed", range(6))
def test_rotation_step_matches_brute_force(seed):
    rng = np.random.default_rng(seed)
    X, Y, w = random_rotation_problem(rng, weights=seed % 2 == 1)
    R = ref.rotation_step(X, Y, w)
    np.testing.assert_allclose(R @ R.T, np.eye(2), atol=1e-12)
    ours = rot_loss(X, R, Y, S_matrix(w))
    brute = brute_force_rotation(X, Y, w)
    assert ours <= brute + 1e-9 * max(1.0, brute)


@pytest.mark.parametrize("seed", range(4))
def test_rotation_step_is_stationary_and_a_minimum(seed):
    """Riemannian gradient (central differences along so(3)) vanishes, curvature is >= 0."""
    rng = np.random.default_rng(100 + seed)
    X, Y, w = random_rotation_problem(rng, weights=True)
    S = S_matrix(w)
    R = ref.rotation_step(X, Y, w)
    Q = np.vstack([R, np.cross(R[0], R[1])])

    def along(v):
        return rot_loss(X, (Rotation.from_rotvec(v).as_matrix() @ Q)[:2], Y, S)

    h, f0 = 1e-4, along(np.zeros(3))
    scale = np.sum((Y @ S) ** 2) + abs(np.sum((X @ S) * (R @ Y @ S)))
    for e in np.eye(3):
        grad = (along(h * e) - along(-h * e)) / (2 * h)
        assert abs(grad) <= 1e-6 * scale
    for v in rng.standard_normal((20, 3)):
        assert along(1e-3 * v / np.linalg.norm(v)) >= f0 - 1e-12 * scale


def test_rotation_global_search_beats_local_start_in_the_wrong_basin():
    """The problem has two minima; a start in the worse basin must not trap the global step."""
    rng = np.random.default_rng(3)
    found = False
    for _ in range(200):
        X, Y, w = random_rotation_problem(rng)
        S = S_matrix(w)
        g = ref.rotation_step(X, Y, w)
        for R0 in Rotation.random(8, random_state=int(rng.integers(1000))).as_matrix()[:, :2]:
            loc = ref._newton_so3(np.vstack([R0, np.cross(R0[0], R0[1])])[None].copy(),
                                  (Y @ S @ S.T @ Y.T)[None], (Y @ S @ S.T @ X.T)[None], 60,
                                  1e-13)[0][0, :2]
            if rot_loss(X, loc, Y, S) > rot_loss(X, g, Y, S) + 1e-6:
                found = True
                again = ref.rotation_step(X, Y, w, R0=loc)
                assert rot_loss(X, again, Y, S) <= rot_loss(X, g, Y, S) + 1e-10
        if found:
            return
    pytest.fail("no rotation problem with a spurious local minimum found (test is vacuous)")


def test_rotation_step_zero_shape_keeps_previous_camera():
    R0 = Rotation.random(random_state=1).as_matrix()[:2]
    R = ref.rotation_step(np.ones((2, 5)), np.zeros((3, 5)), R0=R0)
    np.testing.assert_allclose(R, R0, atol=1e-12)


# ---------------------------------------------------------------------------------- coefficients


def coef_problem(seed, K=30, Kv=8, P=10, weights=True):
    rng = np.random.default_rng(seed)
    Bu, Bv = unit_atoms(rng, K, P), unit_atoms(rng, Kv, P)
    R = Rotation.random(random_state=seed).as_matrix()[:2]
    X = rng.standard_normal((2, P))
    w = rng.uniform(0.2, 2.0, P) if weights else np.ones(P)
    return X, R, Bu, Bv, w


@pytest.mark.parametrize("seed,alpha,beta", [(0, 0.05, 1.0), (1, 0.2, 0.1), (2, 0.01, 5.0),
                                             (3, 0.1, 0.0)])
def test_coefficient_step_ridge_part_solves_normal_equations(seed, alpha, beta):
    X, R, Bu, Bv, w = coef_problem(seed, Kv=30 if beta == 0 else 8)
    S = S_matrix(w)
    Au, Av, b = linear_map(R, Bu, S), linear_map(R, Bv, S), (X @ S).ravel()
    cu, cv = ref.coefficient_step(X, R, Bu, Bv, alpha, beta, w)
    rhs = Av.T @ (b - Au @ cu)
    if beta > 0:
        expect = np.linalg.solve(Av.T @ Av + beta * np.eye(Av.shape[1]), rhs)
    else:  # unregularised: the minimum-norm least-squares solution
        expect = np.linalg.lstsq(Av, b - Au @ cu, rcond=None)[0]
    np.testing.assert_allclose(cv, expect, rtol=1e-8, atol=1e-10)


@pytest.mark.parametrize("seed,alpha,beta,sdm", [(0, 0.05, 1.0, True), (1, 0.2, 0.1, True),
                                                 (2, 0.02, 1.0, False), (3, 0.5, 1.0, False),
                                                 (4, 0.1, 0.0, True)])
def test_coefficient_step_lasso_part_satisfies_kkt(seed, alpha, beta, sdm):
    # with beta = 0, Kv < rank keeps the metric M (a projector) non-zero
    X, R, Bu, Bv, w = coef_problem(seed, Kv=5)
    Bv = Bv if sdm else None
    S = S_matrix(w)
    Au, b = linear_map(R, Bu, S), (X @ S).ravel()
    cu, cv = ref.coefficient_step(X, R, Bu, Bv, alpha, beta, w)
    r = b - Au @ cu - (linear_map(R, Bv, S) @ cv if sdm else 0)
    corr = Au.T @ r  # = -gradient of the smooth part in cu (with cv at its optimum)
    on = cu != 0
    assert on.any() and (~on).any(), "degenerate test problem: support empty or full"
    tol = 1e-9 * max(1.0, np.abs(Au.T @ b).max())
    assert np.all(np.abs(corr[~on]) <= alpha + tol)
    np.testing.assert_allclose(corr[on], alpha * np.sign(cu[on]), atol=tol)


def test_coefficient_step_large_alpha_gives_zero_codes():
    X, R, Bu, _, w = coef_problem(5)
    S = S_matrix(w)
    alpha = 1.01 * np.abs(linear_map(R, Bu, S).T @ (X @ S).ravel()).max()
    cu, cv = ref.coefficient_step(X, R, Bu, None, alpha, 1.0, w)
    assert cv is None and np.all(cu == 0)


# ---------------------------------------------------------------------------------- Algorithm 1


@pytest.mark.parametrize("seed,sdm", [(0, True), (1, False), (2, True)])
def test_outer_objective_never_increases(seed, sdm):
    rng = np.random.default_rng(seed)
    P, K = 9, 20
    Bu, Bv = unit_atoms(rng, K, P), (unit_atoms(rng, 6, P) if sdm else None)
    X = rng.standard_normal((2, P))
    out = ref.solve_frame(X, Bu, Bv, 0.05, 0.5, w=rng.uniform(0.2, 1.0, P), max_iter=40,
                          tol=1e-10)
    h = out["history"]
    assert h.size == out["iterations"] + 1 and h.size > 3
    assert np.all(np.diff(h) <= 1e-12 * h[:-1])
    assert h[-1] < h[0]


def test_solve_frame_objective_matches_returned_point():
    rng = np.random.default_rng(11)
    P, K = 9, 20
    Bu, Bv = unit_atoms(rng, K, P), unit_atoms(rng, 6, P)
    X, w = rng.standard_normal((2, P)), rng.uniform(0.2, 1.0, P)
    out = ref.solve_frame(X, Bu, Bv, 0.05, 0.5, w=w, max_iter=30)
    np.testing.assert_allclose(out["R"] @ out["R"].T, np.eye(2), atol=1e-12)
    f = ref.objective(X, out["R"], out["cu"], out["cv"], Bu, Bv, 0.05, 0.5, w)
    assert out["objective"] == pytest.approx(f, rel=1e-12)
    np.testing.assert_allclose(out["Y"], np.einsum("k,kap->ap", out["cu"], Bu)
                               + np.einsum("k,kap->ap", out["cv"], Bv), atol=1e-12)


@pytest.mark.parametrize("sdm,starts", [(True, "global"), (False, "local")])
def test_solve_batch_equals_solve_frame(sdm, starts):
    rng = np.random.default_rng(21)
    F, P, K = 3, 8, 16
    Bu, Bv = unit_atoms(rng, K, P), (unit_atoms(rng, 5, P) if sdm else None)
    X = rng.standard_normal((F, 2, P))
    w = rng.uniform(0.2, 1.5, (F, P))
    kw = {"max_iter": 25, "tol": 1e-9}
    batch = ref.solve_batch(X, Bu, Bv, 0.05, 0.7, w=w, inner_iter=20000, inner_tol=1e-13,
                            rotation_starts=starts, **kw)
    for f in range(F):
        one = ref.solve_frame(X[f], Bu, Bv, 0.05, 0.7, w=w[f], rotation_starts=starts, **kw)
        assert batch["objective"][f] == pytest.approx(one["objective"], rel=1e-9)
        assert batch["iterations"][f] == one["iterations"]
        assert batch["converged"][f] == one["converged"]
        np.testing.assert_allclose(batch["R"][f], one["R"], atol=1e-6)
        np.testing.assert_allclose(batch["cu"][f], one["cu"], atol=1e-6)
        if sdm:
            np.testing.assert_allclose(batch["cv"][f], one["cv"], atol=1e-6)
        np.testing.assert_allclose(batch["Y"][f], one["Y"], atol=1e-6)


def test_solve_batch_float32_close_to_float64():
    rng = np.random.default_rng(4)
    F, P, K = 4, 10, 30
    Bu, Bv = unit_atoms(rng, K, P), unit_atoms(rng, 6, P)
    X = rng.standard_normal((F, 2, P))
    o64 = ref.solve_batch(X, Bu, Bv, 0.05, 1.0, max_iter=30, tol=0.0)
    o32 = ref.solve_batch(X, Bu, Bv, 0.05, 1.0, max_iter=30, tol=0.0, dtype=np.float32)
    assert o32["R"].dtype == np.float32 and o32["cu"].dtype == np.float32
    # the reported float32 objective is that of the returned point (re-evaluated in float64)
    for f in range(F):
        f64 = ref.objective(X[f], o32["R"][f].astype(np.float64), o32["cu"][f], o32["cv"][f], Bu,
                            Bv, 0.05, 1.0)
        assert o32["objective"][f] == pytest.approx(f64, rel=1e-4)
    # trajectories may drift apart along slow valleys, but not to a much worse point
    np.testing.assert_allclose(o32["objective"], o64["objective"], rtol=1e-2)


def test_planted_problem_reaches_planted_objective():
    rng = np.random.default_rng(8)
    P, K, Kv = 15, 60, 10
    Bu, Bv = unit_atoms(rng, K, P), unit_atoms(rng, Kv, P)
    cu_star = np.zeros(K)
    cu_star[rng.choice(K, 4, replace=False)] = rng.uniform(0.5, 2.0, 4)
    cv_star = 0.2 * rng.standard_normal(Kv)
    R_star = Rotation.random(random_state=9).as_matrix()[:2]
    Y_star = np.einsum("k,kap->ap", cu_star, Bu) + np.einsum("k,kap->ap", cv_star, Bv)
    X = R_star @ Y_star  # noiseless
    alpha, beta = 0.01, 0.1
    planted = ref.objective(X, R_star, cu_star, cv_star, Bu, Bv, alpha, beta)
    out = ref.solve_frame(X, Bu, Bv, alpha, beta, R0=R_star, max_iter=200)
    assert out["objective"] <= planted * (1 + 1e-10)
    # and the fit is close to the planted shape: the penalties are small compared with the data
    assert np.linalg.norm(out["R"] @ out["Y"] - X) <= 0.1 * np.linalg.norm(X)


@pytest.mark.parametrize("sdm", [True, False])
def test_zero_weight_joints_do_not_influence_the_result(sdm):
    rng = np.random.default_rng(12)
    P, K = 10, 20
    Bu, Bv = unit_atoms(rng, K, P), (unit_atoms(rng, 5, P) if sdm else None)
    X = rng.standard_normal((2, P))
    w = rng.uniform(0.5, 1.5, P)
    w[[2, 7]] = 0.0
    X2 = X.copy()
    X2[:, [2, 7]] += 100 * rng.standard_normal((2, 2))
    a = ref.solve_frame(X, Bu, Bv, 0.05, 0.5, w=w, max_iter=30)
    b = ref.solve_frame(X2, Bu, Bv, 0.05, 0.5, w=w, max_iter=30)
    assert a["objective"] == pytest.approx(b["objective"], rel=1e-10)
    np.testing.assert_allclose(a["R"], b["R"], atol=1e-9)
    np.testing.assert_allclose(a["cu"], b["cu"], atol=1e-9)
    # the batch path too, with the perturbed frame next to the clean one
    out = ref.solve_batch(np.stack([X, X2]), Bu, Bv, 0.05, 0.5, w=np.stack([w, w]), max_iter=30)
    np.testing.assert_allclose(out["R"][0], out["R"][1], atol=1e-9)
    np.testing.assert_allclose(out["cu"][0], out["cu"][1], atol=1e-9)


# ---------------------------------------------------------------------------------- bad input


@pytest.mark.parametrize("bad,match", [
    ({"X": np.full((2, 5), np.nan)}, "NaN"),
    ({"X": np.zeros((3, 5))}, "X"),
    ({"w": -np.ones(5)}, ">= 0"),
    ({"w": np.zeros(5)}, "positive sum"),
    ({"alpha": -1.0}, "alpha"),
    ({"beta": np.inf}, "beta"),
    ({"Bu": np.zeros((4, 2, 5))}, "Bu"),
    ({"Bv": np.zeros((4, 3, 6))}, "Bv"),
    ({"max_iter": 0}, "max_iter"),
])
def test_bad_input_raises_value_error(bad, match):
    rng = np.random.default_rng(0)
    args = {"X": rng.standard_normal((2, 5)), "Bu": unit_atoms(rng, 4, 5),
            "Bv": unit_atoms(rng, 2, 5), "alpha": 0.1, "beta": 1.0, "w": None, "max_iter": 5}
    args.update(bad)
    with pytest.raises(ValueError, match=match):
        ref.solve_frame(**args)
    with pytest.raises(ValueError, match=match):
        args["X"] = np.asarray(args["X"])[None]
        ref.solve_batch(**args)


def test_batch_rejects_bad_dtype():
    with pytest.raises(ValueError, match="dtype"):
        ref.solve_batch(np.zeros((1, 2, 4)), np.ones((2, 3, 4)), None, 0.1, 1.0, dtype=np.int32)
