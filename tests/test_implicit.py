"""Implicit (and unrolled) derivatives of the SDM solution against central finite differences.

Everything numerical runs in float64 (``jax.enable_x64`` context). Finite differences use a
tightly converged, Newton-polished primal and a step small enough that the active support of
``cu`` is the same at both evaluation points (asserted), so the map being differenced is the
smooth branch the implicit derivative describes.
"""

from __future__ import annotations

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from sdm_jax.adjoint import Implicit, Unrolled, implicit_point
from sdm_jax.implicit import DiffSolution, lasso_differentiable, solve_differentiable
from sdm_jax.solvers import alternating as alt

TIGHT = alt.Config(max_iter=5000, tol=1e-15, inner_max_iter=500, inner_tol=1e-15)
NAMES = ("x2d", "Bu", "Bv", "alpha", "beta")
OUTPUTS = ("pose3d", "pose3d_camera", "R", "cu", "cv")
RTOL = 1e-4


def _problem(seed, K=12, Kv=4, P=10, n_true=3, noise=0.05):
    """A random frame with a known sparse structure: ``(x2d, Bu, Bv)`` float64 NumPy."""
    rng = np.random.default_rng(seed)
    Bu = rng.standard_normal((K, 3, P))
    Bu -= Bu.mean(2, keepdims=True)
    Bv = 0.3 * rng.standard_normal((Kv, 3, P))
    Bv -= Bv.mean(2, keepdims=True)
    cu = np.zeros(K)
    cu[rng.choice(K, n_true, replace=False)] = rng.standard_normal(n_true) + 1.0
    Y = np.einsum("k,kdp->dp", cu, Bu) + np.einsum("k,kdp->dp", rng.standard_normal(Kv), Bv)
    Q = Rotation.random(random_state=seed).as_matrix()
    x2d = Q[:2] @ Y + noise * rng.standard_normal((2, P)) + rng.standard_normal((2, 1))
    return x2d, Bu, Bv


def _functional(P, K, Kv, seed=7):
    """Fixed random weights for a scalar summary of every output."""
    rng = np.random.default_rng(seed)
    return {"pose3d": rng.standard_normal((3, P)), "pose3d_camera": rng.standard_normal((3, P)),
            "R": rng.standard_normal((2, 3)), "cu": rng.standard_normal(K),
            "cv": rng.standard_normal(Kv)}


def _fd_check(x2d, Bu, Bv, alpha, beta, *, config=TIGHT, h=1e-6, seed=0, weights=None):
    """Directional derivatives of every output along a random direction in every input.

    Forward mode (the linearisation applied to each direction, per output) and reverse mode
    (its transpose applied to a scalar summary's weights) are compared with central
    differences. One linearisation serves both, so the solver is compiled twice in all (the
    plain solve for the differences, and the linearised program). Returns the relative errors
    ``{(input, output or "grad"): err}`` and the base solution.
    """
    args = tuple(None if a is None else jnp.asarray(a) for a in (x2d, Bu, Bv, alpha, beta))
    K, Kv, P = Bu.shape[0], (0 if Bv is None else Bv.shape[0]), x2d.shape[1]
    wts = _functional(P, K, Kv)

    def solve(*a):
        return solve_differentiable(*a, weights=weights, config=config)

    def outputs(*a):
        s = solve(*a)
        return {k: getattr(s, k) for k in OUTPUTS}

    # beta only acts through Bv: for SR it is not an input of the solution
    idx = [i for i in range(5) if args[i] is not None and not (i == 4 and Bv is None)]
    rng = np.random.default_rng(seed)
    dirs = {}
    for i in idx:
        d = rng.standard_normal(np.shape(args[i]))
        dirs[i] = d * max(float(jnp.linalg.norm(args[i])), 1.0) / np.linalg.norm(d)

    @jax.jit
    def linearised(args, tangent_sets):
        _, f_jvp = jax.linearize(outputs, *args)
        jvps = [f_jvp(*t) for t in tangent_sets]
        grads = jax.linear_transpose(f_jvp, *args)({k: jnp.asarray(wts[k]) for k in OUTPUTS})
        return jvps, grads

    tangent_sets = []
    for i in idx:
        t = [None if a is None else jnp.zeros_like(a) for a in args]
        t[i] = jnp.asarray(dirs[i])
        tangent_sets.append(tuple(t))
    jvps, grads = linearised(args, tangent_sets)
    solve_j = jax.jit(solve)
    base = solve_j(*args)
    assert float(base.stationarity) < 1e-9, float(base.stationarity)
    errors = {}
    for n, i in enumerate(idx):
        plus, minus = list(args), list(args)
        plus[i] = args[i] + h * dirs[i]
        minus[i] = args[i] - h * dirs[i]
        sp, sm = solve_j(*plus), solve_j(*minus)
        # same active set at both points: the difference quotient sees one smooth branch
        np.testing.assert_array_equal(np.asarray(sp.cu) != 0, np.asarray(base.cu) != 0)
        np.testing.assert_array_equal(np.asarray(sm.cu) != 0, np.asarray(base.cu) != 0)
        fd_s = 0.0
        for k in OUTPUTS:
            fd = (np.asarray(getattr(sp, k)) - np.asarray(getattr(sm, k))) / (2 * h)
            an = np.asarray(jvps[n][k])
            errors[(NAMES[i], k)] = np.linalg.norm(fd - an) / max(np.linalg.norm(fd), 1e-8)
            fd_s += float(np.sum(wts[k] * fd))
        rev = float(np.sum(np.asarray(grads[i]) * dirs[i]))
        errors[(NAMES[i], "grad")] = abs(rev - fd_s) / abs(fd_s)
    return errors, base


# slow: about 80 s, nearly all compiling the linearised solver; the default suite keeps the
# scalar finite-difference check of the same derivative (tests/test_tune.py)
@pytest.mark.slow
def test_fd_random_sdm():
    with jax.enable_x64(True):
        x2d, Bu, Bv = _problem(0)
        errors, base = _fd_check(x2d, Bu, Bv, 0.3, 0.5)
        K = Bu.shape[0]
        # the check is meaningful only with an active l1 term: some codes on, some off
        assert 0 < int(base.support) < K, int(base.support)
        bad = {k: v for k, v in errors.items() if not v < RTOL}
        assert not bad, bad
        assert len(errors) == 5 * (len(OUTPUTS) + 1)


@pytest.mark.slow
def test_fd_random_sr_with_weights():
    with jax.enable_x64(True):
        x2d, Bu, _ = _problem(3, K=10, P=9)
        w = np.linspace(0.5, 1.5, 9)
        w[4] = 0.0   # a missing joint
        errors, base = _fd_check(x2d, Bu, None, 0.2, 1.0, weights=jnp.asarray(w))
        assert 0 < int(base.support) < Bu.shape[0]
        bad = {k: v for k, v in errors.items() if not v < RTOL}
        assert not bad, bad


def _h36m_problem(shared, n_frames=1):
    path = shared / "peers" / "monocap_h36m_s9" / "inputs.npz"
    dpath = shared / "peers" / "monocap_poseDict_all_K128.npz"
    if not (path.is_file() and dpath.is_file()):
        pytest.skip("MonoCap peer files absent")
    with np.load(path, allow_pickle=False) as f:
        W = f["W_px"][[0, 150][:n_frames]]
    with np.load(dpath, allow_pickle=False) as f:
        Bu = f["B_h36m17"]
    # A small deformation dictionary: the leading principal directions of the atoms.
    _, _, Vt = np.linalg.svd(Bu.reshape(Bu.shape[0], -1), full_matrices=False)
    Bv = 0.5 * Vt[:4].reshape(4, 3, -1)
    return W, Bu, Bv


@pytest.mark.slow
@pytest.mark.shared
def test_fd_h36m_frames(shared_dir):
    with jax.enable_x64(True):
        W, Bu, Bv = _h36m_problem(shared_dir)
        for j, x2d in enumerate(W):
            errors, base = _fd_check(x2d, Bu, Bv, 0.5, 0.5, seed=j)
            assert 0 < int(base.support) < Bu.shape[0]
            bad = {k: v for k, v in errors.items() if not v < RTOL}
            assert not bad, (j, bad)


def test_lasso_gradient_matches_jaxopt():
    with jax.enable_x64(True):
        rng = np.random.default_rng(1)
        A = jnp.asarray(rng.standard_normal((15, 25)))
        b = jnp.asarray(rng.standard_normal(15))
        G = rng.standard_normal((15, 15))
        M = jnp.asarray(G @ G.T / 15 + np.eye(15))
        alpha = 0.4
        c = jnp.asarray(rng.standard_normal(25))

        def ours(A, b, alpha):
            return c @ lasso_differentiable(A, b, alpha, M=M)

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            import jaxopt
            from jaxopt.linear_solve import solve_lu
            from jaxopt.prox import prox_lasso

        x_ref = lasso_differentiable(A, b, alpha, M=M)

        def theirs(A, b, alpha):
            # warm-started at our solution: the comparison is of derivatives, not solvers
            solver = jaxopt.ProximalGradient(
                fun=lambda x, A, b: 0.5 * (b - A @ x) @ (M @ (b - A @ x)), prox=prox_lasso,
                tol=1e-13, maxiter=20000, implicit_diff=True, acceleration=True,
                implicit_diff_solve=solve_lu)   # its default CG stops at 1e-5
            x = solver.run(x_ref, alpha, A=A, b=b).params
            return c @ x

        g1 = jax.jit(jax.grad(ours, argnums=(0, 1, 2)))(A, b, alpha)
        g2 = jax.jit(jax.grad(theirs, argnums=(0, 1, 2)))(A, b, alpha)
        assert 0 < int(jnp.sum(x_ref != 0)) < 25
        for a, b_ in zip(g1, g2, strict=True):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b_), rtol=1e-6, atol=1e-9)


@pytest.mark.slow
def test_vmap_matches_single_frames_and_lift():
    from sdm_jax import Dictionary, lift

    with jax.enable_x64(True):
        frames = [_problem(s, P=10)[0] for s in (10, 11, 12)]
        _, Bu, Bv = _problem(10, P=10)
        X = np.stack(frames)
        solve = lambda x: solve_differentiable(x, Bu, Bv, 0.3, 0.5, config=TIGHT)
        batched = jax.jit(jax.vmap(solve))(jnp.asarray(X))
        assert isinstance(batched, DiffSolution)
        assert batched.pose3d.shape == (3, 3, 10) and batched.cu.shape == (3, 12)
        single_frame = jax.jit(solve)   # eagerly, every call would trace and compile its loops
        for j in range(3):
            single = single_frame(jnp.asarray(X[j]))
            np.testing.assert_allclose(batched.pose3d[j], single.pose3d, rtol=1e-9, atol=1e-12)
        d = Dictionary.from_arrays(Bu, Bv, dtype=jnp.float64)
        ref = lift(X, d, alpha=0.3, beta=0.5, max_iter=5000, tol=1e-15, inner_max_iter=500,
                   inner_tol=1e-15, dtype=jnp.float64)
        # the front door's solution is the same point (polishing only removes the tolerance)
        np.testing.assert_allclose(batched.pose3d_camera, ref.pose3d_camera, atol=1e-6)
        R = np.asarray(batched.R)
        np.testing.assert_allclose(np.einsum("fij,fkj->fik", R, R),
                                   np.broadcast_to(np.eye(2), (3, 2, 2)), atol=1e-12)


@pytest.mark.slow
def test_unrolled_converges_to_implicit():
    """Reverse mode through 150 production steps gives the implicit derivative (4e-7 relative
    when written; through 10 steps it was still 0.9 off, and the differentiable_layer notebook
    shows the approach). One unrolled length only: each compiles for about 50 s on 2 cores."""
    with jax.enable_x64(True):
        x2d, Bu, Bv = _problem(0)
        wts = _functional(10, 12, 4)

        def scalar(mode, n):
            def f(x2d, Bu, alpha):
                s = solve_differentiable(x2d, Bu, Bv, alpha, 0.5, config=TIGHT, mode=mode,
                                         n_unroll=n, n_inner=100)
                return sum(jnp.sum(wts[k] * getattr(s, k)) for k in OUTPUTS)
            return jax.jit(jax.value_and_grad(f, argnums=(0, 1, 2)))

        args = (jnp.asarray(x2d), jnp.asarray(Bu), 0.3)
        v_imp, g_imp = scalar("implicit", 1)(*args)
        v_unr, g_unr = scalar("unrolled", 150)(*args)
        err = max(float(jnp.linalg.norm(a - b) / jnp.linalg.norm(a))
                  for a, b in zip(g_imp, g_unr, strict=True))
        assert err < 1e-3, err
        np.testing.assert_allclose(float(v_unr), float(v_imp), rtol=1e-6)


@pytest.mark.parametrize("bad, match", [
    ({"x2d": np.zeros((3, 10))}, "x2d must have shape"),
    ({"x2d": np.zeros((5, 2, 10))}, "x2d must have shape"),
    ({"Bu": np.zeros((4, 3, 9))}, "joints"),
    ({"Bu": np.zeros((4, 2, 10))}, "Bu must have shape"),
    ({"Bv": np.zeros((4, 3, 9))}, "Bv must have shape"),
    ({"x2d": np.full((2, 10), np.nan)}, "NaN"),
    ({"weights": np.ones(9)}, "weights"),
    ({"mode": "backprop"}, "unknown mode"),
    ({"n_unroll": 0}, "n_unroll"),
    ({"polish": -1}, "polish"),
    ({"R0": np.eye(3)}, "R0 must have shape"),
    ({"R0": 2 * np.eye(2, 3)}, "orthonormal"),
    ({"R0": np.full((2, 3), np.nan)}, "R0 contains NaN"),
    ({"adjoint": "implicit"}, "adjoint must be"),
])
def test_bad_input_raises(bad, match):
    x2d, Bu, Bv = _problem(0)
    kw = {"x2d": x2d, "Bu": Bu, "Bv": Bv}
    kw.update(bad)
    with pytest.raises((ValueError, TypeError), match=match):
        solve_differentiable(kw.pop("x2d"), kw.pop("Bu"), kw.pop("Bv"), 0.3, 0.5, **kw)


# The primal without polish (plain alternation, the problem size of _problem): one program for
# the two tests below (tolerances and iteration caps are traced, the start camera an argument)
PLAIN = alt.Config(max_iter=5000, tol=1e-15, inner_max_iter=500, inner_tol=1e-15, anderson=0)
_primal = jax.jit(lambda x, Bu, Bv, r, cfg: solve_differentiable(
    x, Bu, Bv, 0.3, 0.5, config=cfg, R0=r, normalize=False, adjoint=Implicit(polish=0)))


# slow, with test_unrolled_forward_is_the_production_solver: the primal program they share
# compiles for 10 s on 2 cores
@pytest.mark.slow
def test_start_camera_reaches_the_primal():
    """``R0`` is the primal's start: the converged camera as start returns the same solution
    after a few iterations instead of many."""
    with jax.enable_x64(True):
        x2d, Bu, Bv = (jnp.asarray(a) for a in _problem(3))
        ident = _primal(x2d, Bu, Bv, jnp.eye(2, 3), PLAIN)
        warm = _primal(x2d, Bu, Bv, ident.R, PLAIN)
        np.testing.assert_allclose(warm.pose3d_camera, ident.pose3d_camera, atol=1e-8)
        assert int(ident.iterations) > 5
        assert int(warm.iterations) < int(ident.iterations) / 2, (warm.iterations,
                                                                  ident.iterations)


def _primitives(jaxpr) -> set[str]:
    """Names of every primitive in ``jaxpr`` and its sub-jaxprs (loops, conds, custom rules)."""
    out = set()
    for eqn in jaxpr.eqns:
        out.add(eqn.primitive.name)
        for p in eqn.params.values():
            for sub in p if isinstance(p, tuple | list) else (p,):
                inner = getattr(sub, "jaxpr", sub)
                if hasattr(inner, "eqns"):
                    out |= _primitives(inner)
    return out


def test_forward_builds_no_implicit_system():
    """The IFT Hessian and its LU exist only when a derivative is asked for: a plain forward
    call (``polish=0``) has no linear solve, its gradient has one."""
    x2d, Bu, Bv = _problem(0)
    f = lambda a: solve_differentiable(jnp.asarray(x2d, jnp.float32), Bu, Bv, a, 0.5,
                                       adjoint=Implicit(polish=0)).cu
    assert "lu" not in _primitives(jax.make_jaxpr(f)(0.3).jaxpr)
    assert "lu" in _primitives(jax.make_jaxpr(jax.jacrev(f))(0.3).jaxpr)


def test_reverse_mode_has_no_host_callback():
    """The gradient program calls nothing on the host: a host callback (lineax's solve check,
    once) makes JAX skip the persistent compilation cache, so every process would compile the
    training steps of ``sdm tune`` / ``sdm finetune`` again."""
    x2d, Bu, Bv = _problem(0)
    f = lambda a: jnp.sum(solve_differentiable(jnp.asarray(x2d, jnp.float32), Bu, Bv, a,
                                               0.5).pose3d ** 2)
    text = jax.jit(jax.grad(f)).lower(0.3).as_text()
    assert "getrf" in text          # the LU of the implicit system (LAPACK on the CPU)
    assert "callback" not in text


def test_a_singular_system_gives_nan_not_an_error():
    """A flat direction at the stationary point (singular Hessian) makes the derivative inf/NaN
    in forward and reverse mode, and raises nothing: one degenerate frame must not abort a
    training batch."""
    objective = lambda z, th: 0.5 * (z[0] - th) ** 2          # z[1] is free: H = diag(1, 0)
    f = lambda th: jnp.sum(implicit_point(jnp.array([th, 0.0]), objective, th))
    assert not np.isfinite(float(jax.jit(jax.grad(f))(1.0)))
    assert not np.isfinite(float(jax.jvp(f, (1.0,), (1.0,))[1]))
    # with damping the same system is regular, and the free coordinate does not move
    g = lambda th: implicit_point(jnp.array([th, 0.0]), objective, th, damping=1e-3)
    np.testing.assert_allclose(np.asarray(jax.jacfwd(g)(1.0)), [1.0 / 1.001, 0.0], rtol=1e-6)


@pytest.mark.slow
def test_unrolled_forward_is_the_production_solver():
    """``Unrolled(n)`` differentiates the production iterations: its value equals ``n`` steps
    of :func:`alternating.solve` (plain alternation, the implicit adjoint's primal) to
    rounding."""
    with jax.enable_x64(True):
        x2d, Bu, Bv = (jnp.asarray(a) for a in _problem(1))
        cfg = PLAIN.replace(max_iter=7, tol=0.0, inner_max_iter=30, inner_tol=1e-12)
        s = solve_differentiable(x2d, Bu, Bv, 0.3, 0.5, config=cfg, normalize=False,
                                 adjoint=Unrolled(n_steps=7, n_inner=30))
        ref = _primal(x2d, Bu, Bv, jnp.eye(2, 3), cfg)
        assert int(ref.iterations) == 7
        np.testing.assert_allclose(s.cu, ref.cu, atol=1e-10)
        # two different compiled programs round differently: 1.7e-9 in R after the 7 steps
        np.testing.assert_allclose(s.R, ref.R, atol=1e-8)
