"""Algorithm 1 kernels: each block step is the exact minimiser of its subproblem, the outer
objective never increases, and planted problems are solved."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from sdm_jax.camera import residual_operator
from sdm_jax.solvers import alternating as alt
from sdm_jax.solvers.sparse import lasso_kkt_violation
from tests._problems import planted, unit_atoms

CFG = alt.Config(max_iter=400, tol=1e-12, inner_max_iter=3000, inner_tol=1e-12)


@jax.jit
def _solve_planted(X, atoms, state, cfg):
    """Algorithm 1 on a batch of frames, each with its own dictionary and start (unit weights,
    alpha 0.01, beta 0.05); ``cfg`` is traced, so the tests below share one program per
    Anderson setting."""
    return jax.vmap(lambda x, a, s: alt.solve(x, None, a, 0.01, 0.05, cfg, s))(X, atoms, state)


def _planted_batch(problems, cfg, R0=None):
    """``(X, atoms, start)`` batched over ``problems``; start from ``R0`` ``(n, 2, 3)`` or the
    identity."""
    X = jnp.asarray(np.stack([pr["X"] for pr in problems]))
    atoms = jax.vmap(alt.Atoms.build)(jnp.asarray(np.stack([pr["Bu"] for pr in problems])),
                                      jnp.asarray(np.stack([pr["Bv"] for pr in problems])))
    R0 = np.broadcast_to(np.eye(2, 3), (len(problems), 2, 3)) if R0 is None else R0
    start = jax.vmap(lambda a, r: alt.init(a, jnp.float64, cfg, R0=r))(atoms, jnp.asarray(R0))
    return X, atoms, start


def _linear(R, B, S):
    """Dense (2P, K) matrix of c -> vec(R sum c_k B_k S), built independently with einsum."""
    return np.einsum("ij,kjp,pq->kiq", R, B, S).reshape(B.shape[0], -1).T


def _random_frame(rng, K=20, Kv=10, P=9):
    """Random unit atoms, a random 2D frame, and the kernels' flat Atoms (float64 NumPy)."""
    Bu, Bv = unit_atoms(rng, K, P), unit_atoms(rng, Kv, P)
    X = rng.normal(size=(2, P))
    return Bu, Bv, X, alt.Atoms.build(jnp.asarray(Bu), jnp.asarray(Bv))


@pytest.fixture(scope="module")
def step_fns():
    coef = jax.jit(lambda X, S, R, atoms, a, b, cu0: alt.coefficient_step(X, S, R, atoms, a, b,
                                                                          cu0, CFG))
    outer = jax.jit(lambda st, X, S, atoms, a, b: alt.step(st, X, S, atoms, a, b, CFG))
    return coef, outer


def test_coefficient_step_is_exact(step_fns):
    coef, _ = step_fns
    rng = np.random.default_rng(0)
    with jax.enable_x64(True):
        for trial in range(4):
            K, Kv, P = 20, 10, 9
            Bu, Bv, X, atoms = _random_frame(rng, K, Kv, P)
            R = np.linalg.qr(rng.normal(size=(3, 3)))[0][:2]
            w = np.ones(P) if trial % 2 == 0 else rng.uniform(0.1, 2.0, P)
            S = np.asarray(residual_operator(jnp.asarray(w)))
            alpha, beta = 0.05 * (trial + 1), 0.5 + trial
            cu, cv, _ = coef(jnp.asarray(X), jnp.asarray(S), jnp.asarray(R), atoms, alpha, beta,
                             jnp.zeros(K))
            cu, cv = np.asarray(cu), np.asarray(cv)
            Au, Av, b = _linear(R, Bu, S), _linear(R, Bv, S), (X @ S).reshape(-1)
            # cv: the ridge solution for this cu, via the K x K normal equations
            cv_ref = np.linalg.solve(Av.T @ Av + beta * np.eye(Kv), Av.T @ (b - Au @ cu))
            np.testing.assert_allclose(cv, cv_ref, rtol=1e-8, atol=1e-10)
            # cu: lasso KKT with cv held at its optimum (joint optimality)
            viol = float(lasso_kkt_violation(jnp.asarray(Au), jnp.asarray(b - Av @ cv),
                                             jnp.asarray(cu), alpha))
            assert viol < 1e-7


@pytest.mark.parametrize("weighted", [False, True])
def test_working_set_lasso_reaches_the_full_lasso(weighted):
    """With K far above the working set (2P + 8 = 26 of 150 atoms), repeated coefficient steps
    from codes 0 (as the outer loop makes them) reach the full lasso's optimality conditions and
    the same codes as FISTA on all atoms; each step never increases the objective."""
    rng = np.random.default_rng(7)
    K, Kv, P = 150, 40, 9
    ws = jax.jit(lambda X, S, R, atoms, cu0: alt.coefficient_step(X, S, R, atoms, 0.05, 0.5,
                                                                  cu0, CFG))
    full_cfg = CFG.replace(working_set=0)
    full = jax.jit(lambda X, S, R, atoms, cu0: alt.coefficient_step(X, S, R, atoms, 0.05, 0.5,
                                                                    cu0, full_cfg))
    with jax.enable_x64(True):
        Bu, Bv, X, atoms = _random_frame(rng, K, Kv, P)
        assert alt.working_set_size(CFG, P) == 2 * P + 8 < K
        R = np.linalg.qr(rng.normal(size=(3, 3)))[0][:2]
        w = rng.uniform(0.1, 2.0, P) if weighted else np.ones(P)
        S = jnp.asarray(residual_operator(jnp.asarray(w)))
        args = (jnp.asarray(X), S, jnp.asarray(R), atoms)
        f = lambda cu, cv: float(alt.objective(*args[:3], cu, cv, atoms, 0.05, 0.5))
        cu = jnp.zeros(K)
        prev = np.inf
        for _ in range(8):
            cu, cv, _ = ws(*args, cu)
            assert f(cu, cv) <= prev * (1 + 1e-12)
            prev = f(cu, cv)
        Au, Av, b = _linear(R, Bu, np.asarray(S)), _linear(R, Bv, np.asarray(S)), (
            X @ np.asarray(S)).reshape(-1)
        viol = float(lasso_kkt_violation(jnp.asarray(Au), jnp.asarray(b - Av @ np.asarray(cv)),
                                         cu, 0.05))
        assert viol < 1e-8
        ref, _, _ = full(*args, jnp.zeros(K))
        np.testing.assert_allclose(np.asarray(cu), np.asarray(ref), atol=1e-7)
        assert 0 < int(np.sum(np.asarray(cu) != 0)) <= 2 * P


def test_outer_objective_never_increases(step_fns):
    _, outer = step_fns
    rng = np.random.default_rng(1)
    with jax.enable_x64(True):
        for _ in range(3):
            _, _, X, atoms = _random_frame(rng)
            S = residual_operator(jnp.ones(X.shape[1]))
            st = alt.init(atoms, jnp.float64)
            prev = 0.5 * float(np.sum(np.asarray(jnp.asarray(X) @ S) ** 2))   # f at codes 0
            for _ in range(25):
                st = outer(st, jnp.asarray(X), S, atoms, 0.1, 1.0)
                f = float(st.objective)
                assert f <= prev * (1 + 1e-10) + 1e-12
                prev = f


def test_anderson_reaches_a_stationary_point():
    """The accelerated loop stops where plain alternation would: the codes are a fixed point of
    the coefficient step at the final camera (the lasso's optimality conditions hold) and the
    camera is a stationary point of the rotation step for those codes."""
    from sdm_jax.solvers.rotation import moments, riemannian_gradient
    rng = np.random.default_rng(11)
    assert CFG.anderson == 3
    solve = jax.jit(lambda X, S, atoms: alt.solve(X, S, atoms, 0.1, 1.0, CFG))
    with jax.enable_x64(True):
        for trial in range(3):
            Bu, Bv, X, atoms = _random_frame(rng)
            w = np.ones(X.shape[1]) if trial == 0 else rng.uniform(0.2, 1.5, X.shape[1])
            S = residual_operator(jnp.asarray(w))
            st = solve(jnp.asarray(X), S, atoms)
            assert bool(st.converged)
            R = np.asarray(st.R)
            cu, cv, _ = alt.coefficient_step(jnp.asarray(X), S, st.R, atoms, 0.1, 1.0,
                                             st.cu, CFG)
            np.testing.assert_allclose(np.asarray(cu), np.asarray(st.cu), atol=1e-6)
            Au, Av, b = _linear(R, Bu, np.asarray(S)), _linear(R, Bv, np.asarray(S)), (
                X @ np.asarray(S)).reshape(-1)
            viol = float(lasso_kkt_violation(jnp.asarray(Au), jnp.asarray(b - Av @ np.asarray(cv)),
                                             st.cu, 0.1))
            assert viol < 1e-6
            C, N = moments(jnp.asarray(X), alt.shape(atoms, st.cu, st.cv), S)
            assert float(jnp.max(jnp.abs(riemannian_gradient(st.R, C, N)))) < 1e-6


def test_anderson_needs_fewer_outer_iterations(record_property):
    """On planted problems from the identity start, safeguarded Anderson mixing takes far fewer
    outer iterations than plain alternation (when written: 4.1x fewer) and mostly ends at the
    same objective. Both paths are descent methods on a non-convex problem, so either may end
    in another local minimum (when written: 1 of 12 lower with Anderson, 1 of 12 higher)."""
    rng = np.random.default_rng(5)
    plain_cfg = alt.Config(max_iter=2000, tol=1e-8, anderson=0)
    aa_cfg = plain_cfg.replace(anderson=3)
    its, objs = {0: [], 3: []}, {0: [], 3: []}
    with jax.enable_x64(True):
        problems = [planted(rng) for _ in range(12)]
        for cfg in (plain_cfg, aa_cfg):
            st = _solve_planted(*_planted_batch(problems, cfg), cfg)
            its[cfg.anderson] = np.asarray(st.iterations).tolist()
            objs[cfg.anderson] = np.asarray(st.objective).tolist()
    assert np.mean(its[3]) < 0.5 * np.mean(its[0]), its
    f0, f3 = np.asarray(objs[0]), np.asarray(objs[3])
    higher = int(np.sum(f3 > f0 * (1 + 1e-6)))
    record_property("anderson_higher_lower", f"{higher}/{int(np.sum(f3 < f0 * (1 - 1e-6)))}")
    assert higher <= 2, objs


def test_planted_problem(record_property):
    """From the planted camera the solver reaches an objective no worse than the planted point.
    From the identity start this non-convex problem often falls into a worse minimum when the
    planted camera is a uniformly random rotation (about half of these problems): that
    rate is recorded, not asserted; multistart and convex starts exist for it."""
    rng = np.random.default_rng(2)
    n = 6
    with jax.enable_x64(True):
        problems = [planted(rng) for _ in range(n)]
        # each problem twice (12 frames, like the test above): from its planted camera, then
        # from the identity
        R0 = np.stack([pr["R"] for pr in problems] + [np.eye(2, 3)] * n)
        st = _solve_planted(*_planted_batch(problems * 2, CFG, R0), CFG)
        f = np.asarray(st.objective)
        f_star = np.array([float(alt.objective(
            jnp.asarray(pr["X"]), None, jnp.asarray(pr["R"]), jnp.asarray(pr["cu"]),
            jnp.asarray(pr["cv"]), alt.Atoms.build(jnp.asarray(pr["Bu"]), jnp.asarray(pr["Bv"])),
            0.01, 0.05)) for pr in problems])
    assert np.all(f[:n] <= f_star * (1 + 1e-8)), (f[:n], f_star)
    worse_from_identity = int(np.sum(f[n:] > f_star * (1 + 1e-6)))
    record_property("worse_from_identity", f"{worse_from_identity}/{n}")


def test_all_codes_shrink_to_zero_terminates():
    rng = np.random.default_rng(3)
    P = 9
    Bu = unit_atoms(rng, 20, P)
    atoms = alt.Atoms.build(jnp.asarray(Bu, jnp.float32))
    X = jnp.asarray(rng.normal(size=(2, P)), jnp.float32)
    st = alt.solve(X, residual_operator(jnp.ones(P, jnp.float32)), atoms, 1e3, 0.0,
                   alt.Config(max_iter=50))
    assert bool(st.converged)
    np.testing.assert_array_equal(np.asarray(st.cu), 0.0)
    np.testing.assert_allclose(np.asarray(st.R), np.eye(2, 3))
    assert np.isfinite(float(st.objective))


@pytest.mark.parametrize("weighted", [False, True])
def test_projected_gram_matches_kron(weighted):
    rng = np.random.default_rng(3)
    P = 5
    B = rng.standard_normal((7, 3 * P))
    G = B.T @ B
    R = Rotation.random(random_state=1).as_matrix()[:2]
    w = rng.uniform(0.2, 1.0, P) if weighted else np.ones(P)
    with jax.enable_x64(True):
        S = np.asarray(residual_operator(jnp.asarray(w)))
        got = np.asarray(alt.projected_gram(jnp.asarray(G), jnp.asarray(R),
                                            jnp.asarray(S) if weighted else None))
    T = np.kron(R, S.T)
    np.testing.assert_allclose(got, T @ G @ T.T, atol=1e-10)
