"""The temporal SDM kernel (sdm_jax.solvers.temporal) against an independent float64 NumPy
reference: the difference operators as dense matrices, the joint objective, and the codes step
with alpha = 0 (a joint ridge along time) against ``np.linalg.solve``.

One tiny problem (F = 8 frames, K = 4, Kv = 3, P = 5) and one jitted program per kernel, the
settings traced, so the file compiles a handful of small programs once.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sdm_jax.solvers import temporal as T
from sdm_jax.solvers.alternating import Atoms

F, K, KV, P = 8, 4, 3, 5
LINK = np.array([0, 1, 1, 0, 0, 1, 1, 0], float)   # two sequences: frames 0-3 and 4-7


_objective = jax.jit(T.objective)


def d2_matrix(link):
    """Dense ``(F, F)`` masked second-difference matrix (float64)."""
    n = link.shape[0]
    D = np.zeros((n, n))
    for t in range(1, n - 1):
        if link[t]:
            D[t, t - 1:t + 2] = [1.0, -2.0, 1.0]
    return D


def random_problem(seed=0):
    rng = np.random.default_rng(seed)
    Bu = rng.standard_normal((K, 3, P))
    Bv = 0.5 * rng.standard_normal((KV, 3, P))
    X = rng.standard_normal((F, 2, P))
    w = rng.uniform(0.5, 1.5, (F, P))
    w[3, 1] = 0.0                                            # a missing joint
    ratio = rng.uniform(0.8, 1.2, F)
    R = np.stack([np.linalg.qr(rng.standard_normal((3, 3)))[0][:2] for _ in range(F)])
    c = rng.standard_normal((F, K + KV))
    return Bu, Bv, X, w, ratio, R, c


def as_jax(Bu, Bv, X, w, ratio):
    f = lambda a: jnp.asarray(a, jnp.float32)
    return Atoms.build(f(Bu), f(Bv)), T.Problem(f(X), f(w), f(ratio), f(LINK))


def weights(alpha, beta, lam, mu):
    return T.Weights(*[jnp.asarray(v, jnp.float32) for v in (alpha, beta, lam, mu)])


def reference_objective(Bu, Bv, X, w, ratio, R, c, alpha, beta, lam, mu):
    """Float64 NumPy: per-frame weighted residual after the best translation, penalties, and
    the dense second-difference terms."""
    B = np.concatenate([Bu, Bv]).reshape(K + KV, 3 * P)
    Y = (c @ B).reshape(F, 3, P)
    total = 0.0
    for t in range(F):
        E = X[t] - R[t] @ Y[t]
        wt = w[t]
        tr = (E * wt).sum(axis=1, keepdims=True) / wt.sum()   # best weighted 2D translation
        total += 0.5 * np.sum(wt * (E - tr) ** 2)
    total += alpha * np.abs(c[:, :K]).sum() + 0.5 * beta * np.sum(c[:, K:] ** 2)
    D = d2_matrix(LINK)
    Z = (ratio[:, None, None] * Y).reshape(F, -1)
    total += 0.5 * lam * np.sum((D @ Z) ** 2) + 0.5 * mu * np.sum((D @ R.reshape(F, -1)) ** 2)
    return total


def test_difference_operators_match_dense():
    rng = np.random.default_rng(1)
    Z, G = rng.standard_normal((F, 3, 2)), rng.standard_normal((F, 3, 2))
    D = d2_matrix(LINK)
    d = np.asarray(T.second_difference(jnp.asarray(Z), jnp.asarray(LINK)))
    np.testing.assert_allclose(d.reshape(F, -1), D @ Z.reshape(F, -1), atol=1e-6)
    Gm = G * LINK[:, None, None]
    adj = np.asarray(T.second_difference_adjoint(jnp.asarray(Gm)))
    np.testing.assert_allclose(adj.reshape(F, -1), D.T @ G.reshape(F, -1), atol=1e-6)
    # the Gershgorin row sums used for the step sizes bound |D^T D| 1
    z = rng.uniform(0.5, 1.5, F)
    rows = np.asarray(T._abs_stencil(jnp.asarray(z), jnp.asarray(LINK)))
    assert np.all(rows >= np.abs(D.T @ D) @ z - 1e-6)


def test_objective_matches_numpy():
    Bu, Bv, X, w, ratio, R, c = random_problem()
    atoms, problem = as_jax(Bu, Bv, X, w, ratio)
    args = (0.3, 2.0, 5.0, 7.0)
    got = float(_objective(problem, atoms, jnp.asarray(R, jnp.float32),
                           jnp.asarray(c, jnp.float32), weights(*args)))
    want = reference_objective(Bu, Bv, X, w, ratio, R, c, *args)
    assert got == pytest.approx(want, rel=1e-5)


@jax.jit
def _codes(problem, atoms, R, c0, w, budget):
    return T.codes_step(problem, atoms, R, c0, w, budget)


def test_codes_step_is_the_joint_ridge_along_time():
    """alpha = 0: the codes step minimises a quadratic in all codes of all frames; its minimiser
    from the dense float64 normal equations."""
    Bu, Bv, X, w, ratio, R, _ = random_problem(2)
    atoms, problem = as_jax(Bu, Bv, X, w, ratio)
    beta, lam = 0.5, 3.0
    B = np.concatenate([Bu, Bv]).reshape(K + KV, 3 * P)
    n = K + KV
    H, g = np.zeros((F * n, F * n)), np.zeros(F * n)
    for t in range(F):
        Hc = np.diag(w[t]) - np.outer(w[t], w[t]) / w[t].sum()   # S S^T
        Pt = np.kron(R[t], np.eye(P))                             # (2P, 3P): Y -> R Y
        A = B @ Pt.T                                              # (n, 2P)
        M = np.kron(np.eye(2), Hc)
        H[t * n:(t + 1) * n, t * n:(t + 1) * n] += A @ M @ A.T
        g[t * n:(t + 1) * n] += A @ M @ X[t].reshape(-1)
    H += beta * np.diag(np.tile(np.r_[np.zeros(K), np.ones(KV)], F))
    D = d2_matrix(LINK) * ratio[None, :]
    H += lam * np.kron(D.T @ D, B @ B.T)
    want = np.linalg.solve(H, g).reshape(F, n)
    budget = T.Budget(jnp.int32(1), jnp.float32(0), jnp.int32(20000), jnp.float32(0.0))
    c, its = _codes(problem, atoms, jnp.asarray(R, jnp.float32), jnp.zeros((F, n), jnp.float32),
                    weights(0.0, beta, lam, 0.0), budget)
    assert int(its) > 10
    np.testing.assert_allclose(np.asarray(c), want, rtol=0, atol=2e-3 * np.abs(want).max())


@jax.jit
def _camera(problem, atoms, R, c, w):
    return T.camera_step(problem, atoms, R, c, w)


# slow: a second check of the camera step (the default suite keeps the whole solve's descent,
# test_solve_lowers_the_joint_objective); its own program, 12-15 s of compiling on 2 cores
@pytest.mark.slow
def test_camera_step_decreases_and_is_per_frame_without_coupling():
    Bu, Bv, X, w, ratio, R, c = random_problem(3)
    atoms, problem = as_jax(Bu, Bv, X, w, ratio)
    Rj, cj = jnp.asarray(R, jnp.float32), jnp.asarray(0.3 * c, jnp.float32)
    for mu in (0.0, 40.0):
        wts = weights(0.1, 1.0, 2.0, mu)
        R1 = _camera(problem, atoms, Rj, cj, wts)
        # float32: orthonormal rows to 2e-5 on some CPUs (XLA's code, and so its rounding,
        # depends on the instruction set), under 1e-5 on others
        np.testing.assert_allclose(np.einsum("fij,fkj->fik", R1, R1),
                                   np.broadcast_to(np.eye(2), (F, 2, 2)), atol=1e-4)
        f0, f1 = (float(_objective(problem, atoms, Q, cj, wts)) for Q in (Rj, R1))
        assert f1 <= f0 + 1e-5 * abs(f0)
    # mu = 0: each frame on its own (the other frames' cameras do not matter); mu > 0: they do
    Rp = Rj.at[::2].set(Rj[::-2])
    odd = lambda mu: np.asarray(_camera(problem, atoms, Rp, cj, weights(0.1, 1.0, 2.0, mu))[1::2])
    base = lambda mu: np.asarray(_camera(problem, atoms, Rj, cj, weights(0.1, 1.0, 2.0, mu))[1::2])
    np.testing.assert_allclose(odd(0.0), base(0.0), atol=1e-5)
    assert np.abs(odd(40.0) - base(40.0)).max() > 1e-3


@partial(jax.jit, static_argnames="memory")
def _solve(problem, atoms, R0, c0, w, budget, memory=0):
    return T.solve(problem, atoms, R0, c0, w, budget, memory=memory)


def test_solve_lowers_the_joint_objective():
    Bu, Bv, X, w, ratio, R, c = random_problem(4)
    atoms, problem = as_jax(Bu, Bv, X, w, ratio)
    wts = weights(0.1, 1.0, 3.0, 10.0)
    R0, c0 = jnp.asarray(R, jnp.float32), jnp.asarray(0.1 * c, jnp.float32)
    budget = T.Budget(jnp.int32(5), jnp.float32(1e-7), jnp.int32(200), jnp.float32(1e-7))
    st = _solve(problem, atoms, R0, c0, wts, budget)
    f0 = float(_objective(problem, atoms, R0, c0, wts))
    assert float(st.objective) < f0
    assert float(st.objective) == pytest.approx(
        reference_objective(Bu, Bv, X, w, ratio, np.asarray(st.R, np.float64),
                            np.asarray(st.c, np.float64), 0.1, 1.0, 3.0, 10.0), rel=1e-4)
    assert 1 <= int(st.iterations) <= 5


# memory 0 (plain sweeps) is a program of its own (12 s of compiling): slow; 3 is the default
@pytest.mark.parametrize("memory", [pytest.param(0, marks=pytest.mark.slow), 3])
def test_a_non_finite_sweep_is_never_kept_and_stops_the_loop(monkeypatch, memory):
    """A sweep whose objective overflows (a very stiff prior in float32 did) leaves the last
    finite state, marked ``broke_down``, and ends the loop instead of returning NaN poses."""
    Bu, Bv, X, w, ratio, R, c = random_problem(4)
    atoms, problem = as_jax(Bu, Bv, X, w, ratio)
    wts = weights(0.1, 1.0, 3.0, 10.0)
    R0, c0 = jnp.asarray(R, jnp.float32), jnp.asarray(0.1 * c, jnp.float32)
    budget = T.Budget(jnp.int32(5), jnp.float32(1e-7), jnp.int32(20), jnp.float32(1e-7))
    real, calls = T.objective, []

    def overflowing(*args):      # the start is finite, every sweep after it is not
        calls.append(1)
        return real(*args) if len(calls) == 1 else jnp.float32(jnp.inf)

    monkeypatch.setattr(T, "objective", overflowing)
    st = jax.jit(partial(T.solve, memory=memory))(problem, atoms, R0, c0, wts, budget)
    assert bool(st.broke_down) and not bool(st.converged)
    assert int(st.iterations) == 1
    np.testing.assert_array_equal(np.asarray(st.R), np.asarray(R0))
    np.testing.assert_array_equal(np.asarray(st.c), np.asarray(c0))
    assert float(st.objective) == pytest.approx(float(real(problem, atoms, R0, c0, wts)))


def test_nearest_cameras_is_the_polar_factor():
    """Against the SVD polar factor ``U V^T`` in float64 NumPy."""
    rng = np.random.default_rng(5)
    A = rng.standard_normal((F, 2, 3))
    U, _, Vt = np.linalg.svd(A, full_matrices=False)
    got = np.asarray(jax.jit(T._nearest_cameras)(jnp.asarray(A, jnp.float32)))
    np.testing.assert_allclose(got, U @ Vt, atol=1e-5)


def _objectives(problem, atoms, R0, c0, w, memory, n=40):
    """The joint objective after each of ``n`` sweeps (tol 0: no early stop), ``(n,)``: the
    solve with ``max_iter = k`` (traced, one program) is the run's first ``k`` sweeps."""
    budget = lambda k: T.Budget(jnp.int32(k), jnp.float32(0.0), jnp.int32(5), jnp.float32(0.0))
    return np.array([float(_solve(problem, atoms, R0, c0, w, budget(k), memory=memory).objective)
                     for k in range(1, n + 1)])


# slow: 40 recorded sweeps with and without mixing compile two programs of their own
@pytest.mark.slow
def test_anderson_sweeps_never_increase_the_objective_and_beat_plain_sweeps():
    """Safeguarded mixing: the objective is non-increasing sweep by sweep, and after 40 sweeps it
    is clearly below plain sweeps' (on this problem 11.3 against 13.4)."""
    Bu, Bv, X, w, ratio, R, c = random_problem(6)
    atoms, problem = as_jax(Bu, Bv, X, w, ratio)
    wts = weights(0.05, 1.0, 3.0, 10.0)
    R0, c0 = jnp.asarray(R, jnp.float32), jnp.asarray(0.1 * c, jnp.float32)
    plain = _objectives(problem, atoms, R0, c0, wts, 0)
    mixed = _objectives(problem, atoms, R0, c0, wts, 5)
    for f in (plain, mixed):
        assert np.all(np.diff(f) <= 1e-6 * np.abs(f[1:]))
    assert mixed[-1] < 0.95 * plain[-1]
