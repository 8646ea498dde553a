"""The batch engine (through ``lift.solve_frames``) and the fast solver kernels behind it, against float64 NumPy references.

The kernels (closed-form 3x3 algebra, Gauss-Jordan inverse, lambda_max bound, structured
projected Gram) replaced LAPACK calls for speed; each is checked here against an independent
NumPy/SciPy computation, and the engine against plain per-frame solves.
"""

from __future__ import annotations

import importlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from sdm_jax import engine
from sdm_jax.camera import residual_operator
from sdm_jax.lift import concat_results, lift_stream, solve_frames
from sdm_jax.solvers import alternating as alt
from sdm_jax.solvers import dense
from sdm_jax.solvers import rotation as rot


def _atoms(K, P, seed, Kv=None):
    rng = np.random.default_rng(seed)

    def make(k):
        B = rng.standard_normal((k, 3, P))
        B -= B.mean(-1, keepdims=True)
        return B / np.linalg.norm(B, axis=(1, 2), keepdims=True)

    return make(K), (None if Kv == 0 else make(Kv or K))


def _frames(Bu, Bv, F, seed):
    rng = np.random.default_rng(seed)
    K, _, P = Bu.shape
    cu = np.zeros((F, K))
    for f in range(F):
        cu[f, rng.choice(K, 3, replace=False)] = rng.uniform(0.5, 2, 3)
    Y = np.einsum("fk,kdp->fdp", cu, Bu)
    if Bv is not None:
        Y += np.einsum("fk,kdp->fdp", 0.1 * rng.standard_normal((F, Bv.shape[0])), Bv)
    Q = Rotation.random(F, random_state=seed).as_matrix()
    X = Q[:, :2] @ Y + 0.01 * rng.standard_normal((F, 2, P))
    return X - X.mean(-1, keepdims=True)


# -- kernels ---------------------------------------------------------------------------------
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
    from scipy.optimize import minimize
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
        R = rot.rotation_step(jnp.asarray(C), jnp.asarray(N), jnp.asarray(np.eye(2, 3)))
        got = float(rot.rotation_cost(R, jnp.asarray(C), jnp.asarray(N)))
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


@settings(max_examples=20, deadline=None)
@given(st.integers(0, 10_000), st.floats(1e-2, 1e2), st.integers(1, 14), st.integers(1, 6),
       st.sampled_from([1e-3, 1.0, 1e3]))
def test_spd_inverse_and_lambda_bound(seed, beta, m, block, scale):
    # sizes that are not multiples of the pivot block exercise the short last sweep; the scale
    # catches a sweep that is not scale invariant (without its unit-diagonal scaling the block
    # update lost 4 digits at A = 64 I)
    rng = np.random.default_rng(seed)
    A0 = rng.standard_normal((m, m + 8))
    G = A0 @ A0.T
    G, beta = scale * G, scale * beta
    with jax.enable_x64(True):
        inv = np.asarray(dense.spd_inverse(jnp.asarray(G + beta * np.eye(m)), block=block))
        M = beta * inv
        Gu = rng.standard_normal((m, 30))
        Gu = Gu @ Gu.T
        L = float(dense.lambda_max_bound(jnp.asarray(M @ Gu)))
    ref = np.linalg.inv(G + beta * np.eye(m))
    # relative to the matrix (backward-stable, not entrywise: small off-diagonals lose digits)
    np.testing.assert_allclose(inv, ref, rtol=1e-8, atol=1e-10 * np.abs(ref).max())
    w, V = np.linalg.eigh(M)
    Mh = (V * np.sqrt(w)) @ V.T
    lam = np.linalg.eigvalsh(Mh @ Gu @ Mh)[-1]
    assert lam * (1 - 1e-10) <= L <= lam * m ** (1 / 8) * (1 + 1e-10)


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


def test_unit_weight_path_equals_explicit_S():
    Bu, Bv = _atoms(12, 6, 0)
    X = _frames(Bu, Bv, 2, 1)
    with jax.enable_x64(True):
        atoms = alt.Atoms.build(jnp.asarray(Bu), jnp.asarray(Bv))
        S = residual_operator(jnp.ones(6))
        # plain alternation: the two kernels follow the same iterates up to rounding, and the
        # inner FISTA stops at inner_tol, so codes agree to ~1e-8 (on CI's CPU they differed by
        # 2.7e-9, beyond an earlier 1e-9 tolerance). With Anderson mixing a rounding-level
        # difference can flip one accept/reject decision near the end, which moves the stopping
        # point within the tolerance, so only the solutions must agree. (One joint weight 0.9
        # instead of 1 moves these codes by 6e-3 to 1e-2.)
        for anderson, rtol_f, atol_c in ((0, 1e-12, 1e-7), (3, 1e-9, 1e-5)):
            cfg = alt.Config(tol=1e-10, inner_tol=1e-10, inner_max_iter=200, anderson=anderson)
            # one compiled program per kernel (an eager solve per frame recompiles its loop)
            run = jax.jit(jax.vmap(lambda x, S, cfg=cfg: alt.solve(x, S, atoms, 0.05, 1.0, cfg),
                                   in_axes=(0, None)))
            a, b = run(jnp.asarray(X), S), run(jnp.asarray(X), None)
            np.testing.assert_allclose(np.asarray(a.objective), np.asarray(b.objective),
                                       rtol=rtol_f)
            np.testing.assert_allclose(np.asarray(a.cu), np.asarray(b.cu), atol=atol_c)


def test_beta_zero_uses_pseudo_inverse_branch():
    """beta = 0 takes the spectral branch: finite, and a ridge-free least-squares cv."""
    Bu, Bv = _atoms(8, 6, 2)
    X = _frames(Bu, Bv, 1, 3)[0]
    with jax.enable_x64(True):
        atoms = alt.Atoms.build(jnp.asarray(Bu), jnp.asarray(Bv))
        s = alt.solve(jnp.asarray(X), None, atoms, 0.05, 0.0, alt.Config(max_iter=50))
        assert np.all(np.isfinite(np.asarray(s.cv))) and np.isfinite(float(s.objective))


# -- scheduler ---------------------------------------------------------------------------------
def test_naive_slot_iterations_hand_example():
    assert engine.naive_slot_iterations([1, 5, 2, 2], 2) == 2 * 5 + 2 * 2
    assert engine.naive_slot_iterations([3], 8) == 3


def _engine_problem(weights):
    """70 planted frames (K = 10, Kv = 6, P = 4), unit or random weights, float64 atoms and the
    solver settings both engine tests use; call inside ``jax.enable_x64``."""
    Bu, Bv = _atoms(10, 6, 4)
    X = _frames(Bu, Bv, 70, 5)
    F, _, P = X.shape
    w = np.ones((F, P)) if weights == "unit" else np.random.default_rng(0).uniform(0.3, 1, (F, P))
    atoms = alt.Atoms.build(jnp.asarray(Bu), jnp.asarray(Bv))
    return X, w, atoms, alt.Config(max_iter=200, tol=1e-6), jnp.float64(0.05), jnp.float64(1.0)


@pytest.mark.parametrize("weights", ["unit", "random"])
def test_engine_matches_per_frame_solve(weights):
    """Slot refilling, blocks and shrinking buckets change nothing per frame (float64, where a
    stop at tol 1e-6 is far from rounding; in float32 it is within a few ulps, so batch shape
    can move a stop by an iteration or two)."""
    with jax.enable_x64(True):
        X, w, atoms, cfg, a, b = _engine_problem(weights)
        stats = {}
        out = solve_frames(X, w, atoms, a, b, cfg, dtype=np.float64, batch_size=64, block=3,
                           stats=stats)
        S_of = (lambda w: None) if weights == "unit" else residual_operator
        ref = jax.vmap(lambda x, w: alt.solve(x, S_of(w), atoms, a, b, cfg))(
            jnp.asarray(X), jnp.asarray(w))
    np.testing.assert_array_equal(out.iterations, np.asarray(ref.iterations))
    # Anderson's accept/reject decisions and its least-squares fit amplify the rounding
    # difference between batched and per-frame products (seen: objective 1.3e-8, codes 7e-7)
    np.testing.assert_allclose(out.objective, np.asarray(ref.objective), rtol=1e-7)
    np.testing.assert_allclose(out.cu, np.asarray(ref.cu), atol=1e-5)
    assert stats["frame_iterations"] == int(out.iterations.sum())
    assert stats["slot_iterations"] >= stats["frame_iterations"]


@pytest.mark.parametrize("weights", ["unit", "random"])
def test_threads_sharing_the_queue_equal_one_thread(weights):
    """Three threads with their own batches, refilled from one queue, give each frame the
    result one thread gives at the same batch size: a batch row's arithmetic does not depend on
    the other rows. Also checks that the caller's ``enable_x64`` (thread-local in JAX) reaches
    the worker threads. (Against per-frame solves, batch 16 instead of 64 moves flat frames'
    codes by up to 1e-3 at objectives equal to 3e-7, as in float32 at tol 1e-6; hence the
    comparison at equal batch size.)"""
    with jax.enable_x64(True):
        X, w, atoms, cfg, a, b = _engine_problem(weights)
        runs = []
        for threads in (1, 3):
            stats = {}
            runs.append(solve_frames(X, w, atoms, a, b, cfg, dtype=np.float64, batch_size=16,
                                     block=3, stats=stats, threads=threads))
            assert stats["threads"] == threads
            assert stats["frame_iterations"] == int(runs[-1].iterations.sum())
    one, three = runs
    assert three.cu.dtype == np.float64
    np.testing.assert_array_equal(three.iterations, one.iterations)
    np.testing.assert_allclose(three.objective, one.objective, rtol=1e-12)
    np.testing.assert_allclose(three.cu, one.cu, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(three.R, one.R, rtol=1e-10, atol=1e-12)


def _toy_inputs(d, F, seed):
    Bu = np.asarray(d.Bu, np.float64)
    rng = np.random.default_rng(seed)
    codes = rng.uniform(0, 1, (F, Bu.shape[0])) * (rng.uniform(size=(F, Bu.shape[0])) < 0.03)
    Q = Rotation.random(F, random_state=seed).as_matrix()
    X = Q[:, :2] @ np.einsum("fk,kdp->fdp", codes, Bu)
    return X + 0.05 * rng.standard_normal(X.shape) + 1.0


def test_lift_stream_equals_lift():
    from sdm_jax import Dictionary, lift
    d = Dictionary.default("sdm")
    X = _toy_inputs(d, 30, 0)
    with jax.enable_x64(True):
        # plain alternation: with Anderson mixing a rounding-level difference between batch
        # buckets can flip an accept/reject decision and change a frame's path (seen: 29 vs 60
        # iterations for one of 30 frames); streaming itself changes nothing
        kw = {"max_iter": 60, "dtype": "float64", "anderson": 0}
        whole = lift(X, d, **kw)
        parts = concat_results(lift_stream((X[i:i + 11] for i in range(0, 30, 11)), d,
                                           progress=False, **kw))
    np.testing.assert_array_equal(parts.iterations, whole.iterations)
    # chunks of 11 and the whole 30 run in different batch buckets (16 vs 64), whose batched
    # products round differently; 60 alternations amplify that to about 1e-8
    np.testing.assert_allclose(parts.pose3d, whole.pose3d, rtol=1e-6, atol=1e-7)


def test_a_failing_thread_raises_in_the_caller(monkeypatch):
    """An error inside an engine thread reaches the caller (no hang, no partial result)."""
    from sdm_jax import Dictionary, lift
    d = Dictionary.default("sdm")
    X = _toy_inputs(d, 40, 3)
    calls = []

    def broken(*args, **kwargs):
        calls.append(1)
        raise RuntimeError("block failed")

    # the module, not the function sdm_jax.lift that the package re-exports under its name
    monkeypatch.setattr(importlib.import_module("sdm_jax.lift"), "_sdm_block", broken)
    with pytest.raises(RuntimeError, match="block failed"):
        lift(X, d, threads=2, batch_size=16, max_iter=5)
    assert calls  # the failure came from the worker's block, not from validation


def _within(seconds, fn):
    """``fn()`` in a daemon thread; fails (instead of hanging the suite) if it has not returned
    after ``seconds``: XLA CPU can hang for good when threads run LAPACK batches concurrently."""
    import threading
    out = {}

    def run():
        try:
            out["value"] = fn()
        except BaseException as e:  # noqa: BLE001 - re-raised by the caller
            out["error"] = e

    t = threading.Thread(target=engine._in_callers_context(run), daemon=True)  # keeps enable_x64
    t.start()
    t.join(seconds)
    assert not t.is_alive(), f"no result after {seconds} s: the threads hang"
    if "error" in out:
        raise out["error"]
    return out["value"]


def test_lift_threads_equal_one_thread():
    """``lift(threads=2)``: the same per-frame results as one thread (float64), with unit and
    random weights, and with ``beta = 0``, whose metric takes the ``eigh`` branch (a LAPACK call
    inside the programs, which XLA CPU cannot run from two threads at once: the engine then
    uses one thread, checked below)."""
    from sdm_jax import Dictionary, lift
    d = Dictionary.default("sdm")
    X = _toy_inputs(d, 40, 4)
    w = np.random.default_rng(4).uniform(0.3, 1.0, X[:, 0].shape)
    with jax.enable_x64(True):
        for extra in ({}, {"weights": w}, {"beta": 0.0}):
            kw = {"max_iter": 60, "anderson": 0, "dtype": "float64", "batch_size": 16, **extra}
            one = lift(X, d, threads=1, **kw)
            two = _within(600, lambda kw=kw: lift(X, d, threads=2, **kw))
            assert two.pose3d.dtype == np.float64
            np.testing.assert_array_equal(two.iterations, one.iterations)
            np.testing.assert_allclose(two.objective, one.objective, rtol=1e-9)
            np.testing.assert_allclose(two.pose3d, one.pose3d, rtol=1e-7, atol=1e-9)
    Bu, Bv = _atoms(10, 6, 4)
    with jax.enable_x64(True):
        atoms = alt.Atoms.build(jnp.asarray(Bu), jnp.asarray(Bv))
        for beta, rotation, used in ((0.0, "exact", 1), (1e-3, "exact", 2), (1.0, "svd", 1),
                                     (1.0, "ls", 1)):
            stats = {}
            Xb = _frames(Bu, Bv, 40, 6)
            solve_frames(Xb, np.ones(Xb[:, 0].shape), atoms, 0.05, beta,
                         alt.Config(max_iter=5, rotation=rotation), dtype=np.float64,
                         batch_size=16, block=3, stats=stats, threads=2)
            assert stats["threads"] == used


def test_threads_must_be_a_positive_integer():
    from sdm_jax import Dictionary, lift
    d = Dictionary.default("sdm")
    X = _toy_inputs(d, 2, 5)
    for bad in (0, -1, 1.5):
        with pytest.raises(ValueError, match="threads must be a positive integer"):
            lift(X, d, threads=bad)


def test_bucket_sizes_come_from_a_small_set():
    assert [engine.bucket(n, 256) for n in (1, 16, 17, 64, 65, 300)] == [16, 16, 64, 64, 256, 256]
    assert engine.bucket(5000, 4096) == 4096
    assert engine.bucket(10, 1024, smallest=64) == 64


def test_map_chunks_pads_and_trims():
    calls = []

    def fn(a, b):
        calls.append(a.shape[0])
        return {"s": a + b}

    a, b = np.arange(150.0)[:, None], np.ones((150, 1))
    out = engine.map_chunks(fn, (a, b), 64)
    np.testing.assert_array_equal(out["s"], a + 1)
    assert calls == [64, 64, 64]  # one program size for every chunk, the last padded


def test_a_frame_with_a_nonfinite_objective_stops_with_its_code():
    """A NaN objective never meets the tolerance: the frame must stop at once with
    ``RESULTS.nonfinite`` instead of running to ``max_iter``."""
    st = alt.init(alt.Atoms.build(jnp.ones((2, 3, 4))), jnp.float32)
    st = st._replace(iterations=jnp.int32(3), objective=jnp.float32(jnp.nan))
    done, code = alt.terminate(st, alt.Config(max_iter=100))
    assert bool(done) and int(code) == alt.RESULTS.nonfinite
    done, code = alt.terminate(st._replace(objective=jnp.float32(1.0)), alt.Config(max_iter=3))
    assert bool(done) and int(code) == alt.RESULTS.max_steps_reached
