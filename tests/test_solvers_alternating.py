"""Algorithm 1 kernels: each block step is the exact minimiser of its subproblem, the outer
objective never increases, and planted problems are solved."""

import importlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from sdm_jax import Dictionary, lift, sdm_objective
from sdm_jax.camera import residual_operator
from sdm_jax.lift import LiftOptions
from sdm_jax.solvers import alternating as alt
from sdm_jax.solvers.sparse import lasso_kkt_violation
from tests._problems import planted_frames, unit_atoms

CFG = alt.Config(max_iter=400, tol=1e-12, inner_max_iter=3000, inner_tol=1e-12)

# The whole-solver tests below run through lift's batch programs at tests/test_lift.py's problem
# size (K = 16, Kv = 8, P = 10, float64, batch bucket 16), which that file compiles anyway: on 2
# cores every new solver program costs 10-15 s of compiling. Tolerances and iteration caps are
# traced, so their settings here compile nothing new.
K_LIFT, KV_LIFT, P_LIFT = 16, 8, 10


def _lift_dictionary(seed, dtype=None, dense=True):
    rng = np.random.default_rng(seed)
    Bu, Bv = unit_atoms(rng, K_LIFT, P_LIFT), unit_atoms(rng, KV_LIFT, P_LIFT)
    return rng, Bu, Bv, Dictionary.from_arrays(Bu, Bv if dense else None, skeleton="test",
                                               dtype=dtype)


def _linear(R, B, S):
    """Dense (2P, K) matrix of c -> vec(R sum c_k B_k S), built independently with einsum."""
    return np.einsum("ij,kjp,pq->kiq", R, B, S).reshape(B.shape[0], -1).T


def _random_frame(rng, K=20, Kv=10, P=9):
    """Random unit atoms, a random 2D frame, and the kernels' flat Atoms (float64 NumPy)."""
    Bu, Bv = unit_atoms(rng, K, P), unit_atoms(rng, Kv, P)
    X = rng.normal(size=(2, P))
    return Bu, Bv, X, alt.Atoms.build(jnp.asarray(Bu), jnp.asarray(Bv))


@pytest.fixture(scope="module")
def coef():
    """The coefficient step, jitted (run eagerly its operations compile one by one: 14 s)."""
    return jax.jit(lambda X, S, R, atoms, a, b, cu0: alt.coefficient_step(X, S, R, atoms, a, b,
                                                                          cu0, CFG))


def test_atoms_from_numpy_stay_on_the_host():
    """``Atoms.build`` of NumPy atoms gives NumPy arrays (lift builds them so on every call,
    dispatching nothing) equal to the JAX path's, and the Gauss-Jordan test agrees on both."""
    _, Bu, Bv, _ = _lift_dictionary(3)
    Bu, Bv = Bu.astype(np.float32), Bv.astype(np.float32)     # as lift passes them
    host, dev = alt.Atoms.build(Bu, Bv), alt.Atoms.build(jnp.asarray(Bu), jnp.asarray(Bv))
    sr = alt.Atoms.build(Bu)
    assert all(isinstance(a, np.ndarray) for a in (*host, *sr)) and sr.Bv.shape == (0, 3 * P_LIFT)
    for h, d in zip(host, dev):
        np.testing.assert_allclose(h, np.asarray(d), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(host.Gu, host.Bu.T @ host.Bu)
    for beta in (0.0, 1e-12, 1.0):
        assert bool(alt.gauss_jordan_metric(np.float32(beta), host.Gv)) == bool(
            alt.gauss_jordan_metric(jnp.float32(beta), dev.Gv))


def test_coefficient_step_is_exact(coef):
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


def test_a_decided_metric_is_the_branch_auto_takes():
    """``Config.metric="gauss_jordan"`` / ``"spectral"`` (lift decides on the host) build one
    branch of the ridge metric: each equals what ``"auto"`` computes where its test picks that
    branch (beta 0.7, and beta 0 where only the spectral form is defined), and an unknown name
    is refused."""
    rng = np.random.default_rng(5)
    with jax.enable_x64(True):
        _, _, X, atoms = _random_frame(rng)
        R = jnp.asarray(np.linalg.qr(rng.normal(size=(3, 3)))[0][:2])
        step = jax.jit(lambda beta, cfg: alt.coefficient_step(
            jnp.asarray(X), None, R, atoms, 0.05, beta, jnp.zeros(atoms.Bu.shape[0]), cfg),
            static_argnums=1)
        for beta, kind in ((0.7, "gauss_jordan"), (0.0, "spectral")):
            assert bool(alt.gauss_jordan_metric(beta, np.asarray(atoms.Gv))) == (kind != "spectral")
            auto, decided = step(beta, alt.Config()), step(beta, alt.Config(metric=kind))
            for a, d in zip(auto[:2], decided[:2]):
                np.testing.assert_allclose(np.asarray(d), np.asarray(a), rtol=1e-9, atol=1e-12)
    with pytest.raises(ValueError, match="unknown metric 'cholesky'"):
        alt.Config(metric="cholesky")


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


def test_outer_objective_never_increases():
    """Every outer step (Anderson proposals included) lowers the objective or keeps it. The
    steps run one at a time through lift's block program: a frame stops once its iteration
    count reaches ``max_iter``, which is traced, so ``max_iter = k`` makes block ``k`` one
    step."""
    block = importlib.import_module("sdm_jax.lift")._sdm_block
    with jax.enable_x64(True):
        rng, _, _, d = _lift_dictionary(1)
        X = jnp.asarray(rng.normal(size=(16, 2, P_LIFT)))
        X = X - X.mean(-1, keepdims=True)
        w = jnp.ones((16, P_LIFT))
        atoms = alt.Atoms.build(d.Bu, d.Bv)
        cfg = alt.Config(tol=0.0)
        state = jax.tree.map(lambda r: jnp.repeat(r[None], 16, 0),
                             alt.init(atoms, jnp.float64, cfg))
        prev = 0.5 * np.sum(np.asarray(X) ** 2, axis=(1, 2))          # f at codes 0
        for k in range(1, 26):
            state, _, _ = block(state, X, w, atoms, jnp.float64(0.1), jnp.float64(1.0),
                             cfg.replace(max_iter=k), LiftOptions().checked().block, True)
            # on the host, as the engine passes it: the block's outputs are committed to their
            # device, and committed arguments compile a program of their own
            state = jax.tree.map(np.asarray, state)
            assert np.all(np.asarray(state.iterations) == k)
            f = np.asarray(state.objective)
            assert np.all(f <= prev * (1 + 1e-10) + 1e-12), (k, f - prev)
            prev = f


# slow: a per-frame solve program of its own (18 s on 2 cores); the default suite keeps the
# planted problems and the step-by-step descent through lift's programs
@pytest.mark.slow
def test_anderson_reaches_a_stationary_point(coef):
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
            cu, cv, _ = coef(jnp.asarray(X), S, st.R, atoms, 0.1, 1.0, st.cu)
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
    outer iterations than plain alternation (when written: a median of 66 against 194.5; the
    median ratio was 0.22-0.35 over six dictionary seeds, the mean ratio 0.20-0.54, as a few
    frames converge slowly either way) and mostly ends at the same objective. Both paths are
    descent methods on a non-convex problem, so either may end in another local minimum (when
    written: 1 of 12 lower with Anderson, 0 of 12 higher)."""
    with jax.enable_x64(True):
        rng, Bu, Bv, d = _lift_dictionary(5)
        X = planted_frames(rng, Bu, Bv, 12)["X"]
        kw = {"alpha": 0.01, "beta": 0.05, "dtype": "float64", "normalize": False,
              "max_iter": 2000, "tol": 1e-8}
        plain, aa = lift(X, d, anderson=0, **kw), lift(X, d, **kw)
    assert np.median(aa.iterations) < 0.5 * np.median(plain.iterations), (aa.iterations,
                                                                           plain.iterations)
    higher = int(np.sum(aa.objective > plain.objective * (1 + 1e-6)))
    lower = int(np.sum(aa.objective < plain.objective * (1 - 1e-6)))
    record_property("anderson_higher_lower", f"{higher}/{lower}")
    assert higher <= 2, (aa.objective, plain.objective)


def test_planted_problem(record_property):
    """From the planted camera the solver reaches an objective no worse than the planted point.
    From the identity start this non-convex problem often falls into a worse minimum when the
    planted camera is a uniformly random rotation (about half of these problems): that
    rate is recorded, not asserted; multistart and convex starts exist for it."""
    n = 6
    with jax.enable_x64(True):
        rng, Bu, Bv, d = _lift_dictionary(2)
        pr = planted_frames(rng, Bu, Bv, n)
        # each frame twice: from its planted camera, then from the identity
        R0 = np.concatenate([pr["R"], np.broadcast_to(np.eye(2, 3), (n, 2, 3))])
        res = lift(np.concatenate([pr["X"]] * 2), d, alpha=0.01, beta=0.05, init=R0,
                   dtype="float64", normalize=False, max_iter=CFG.max_iter, tol=CFG.tol,
                   inner_max_iter=CFG.inner_max_iter, inner_tol=CFG.inner_tol)
        f_star = np.array([float(sdm_objective(
            jnp.asarray(pr["X"][f]), jnp.asarray(pr["R"][f]), jnp.asarray(pr["cu"][f]),
            jnp.asarray(pr["cv"][f]), d.Bu, d.Bv, 0.01, 0.05)) for f in range(n)])
    f = res.objective
    assert np.all(f[:n] <= f_star * (1 + 1e-8)), (f[:n], f_star)
    worse_from_identity = int(np.sum(f[n:] > f_star * (1 + 1e-6)))
    record_property("worse_from_identity", f"{worse_from_identity}/{n}")


def test_all_codes_shrink_to_zero_terminates():
    """A penalty so large that every code is 0 from the first step: the frame stops (the
    objective stops changing) at the identity camera, with a finite objective."""
    rng, _, _, d = _lift_dictionary(3, dtype=jnp.float32, dense=False)
    # two frames: the batch-16 program of tests/test_lift.py's sr test (one frame compiles its own)
    X = rng.normal(size=(2, 2, P_LIFT))
    r = lift(X, d, alpha=1e3, method="sr", normalize=False, max_iter=50)
    assert np.all(r.converged) and np.all(r.iterations < 50)
    np.testing.assert_array_equal(r.coef_sparse, 0.0)
    np.testing.assert_allclose(r.rotation, np.broadcast_to(np.eye(2, 3), (2, 2, 3)))
    assert np.all(np.isfinite(r.objective))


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
