"""Convex relaxation (Zhou et al.): prox, ADMM optimality, planted recovery, MonoCap peer outputs."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import minimize
from scipy.spatial.transform import Rotation

from sdm_jax.solvers.convex import convex_init, convex_relaxation, prox_spectral_norm, sync_rotation

# One compiled solver per (shape, settings) keeps the test file fast.
_solve = jax.jit(convex_relaxation, static_argnames=("max_iter", "tol", "rho"))
_init = jax.jit(convex_init, static_argnames=("max_iter", "tol"))


# -- independent float64 references -------------------------------------------------------------
def _project_l1_ball(v, radius):
    """Euclidean projection of v >= 0 onto {x: ||x||_1 <= radius} (Duchi et al. 2008)."""
    if v.sum() <= radius:
        return v.copy()
    if radius <= 0:
        return np.zeros_like(v)
    u = np.sort(v)[::-1]
    css = np.cumsum(u)
    k = np.nonzero(u * np.arange(1, len(u) + 1) >= css - radius)[0][-1]
    theta = (css[k] - radius) / (k + 1)
    return np.maximum(v - theta, 0.0)


def prox_ref_svd(M, tau):
    """Prox of tau||.||_2 via NumPy's SVD and Moreau: M - proj of M on the nuclear ball(tau)."""
    U, s, Vt = np.linalg.svd(M, full_matrices=False)
    return U @ np.diag(s - _project_l1_ball(s, tau)) @ Vt


def prox_obj(Z, M, tau):
    return tau * np.linalg.norm(Z, 2) + 0.5 * np.sum((Z - M) ** 2)


def prox_brute(M, tau, rng):
    # the objective is 1-strongly convex: two starts guard against Powell stalling at a kink
    best = None
    starts = [M, rng.normal(size=M.shape)]
    for z0 in starts:
        r = minimize(lambda z: prox_obj(z.reshape(2, 3), M, tau), z0.ravel(), method="Powell",
                     options={"xtol": 1e-10, "ftol": 1e-13, "maxiter": 40000})
        if best is None or r.fun < best.fun:
            best = r
    return best.x.reshape(2, 3), best.fun


def pa_align_np(pred, gt):
    """Similarity Procrustes of pred (3, P) onto gt (3, P), reflection-corrected (NumPy)."""
    mp, mg = pred.mean(1, keepdims=True), gt.mean(1, keepdims=True)
    X, Y = pred - mp, gt - mg
    U, S, Vt = np.linalg.svd(Y @ X.T)
    d = np.sign(np.linalg.det(U @ Vt))
    D = np.array([1.0, 1.0, d])
    R = (U * D) @ Vt
    s = np.sum(S * D) / np.sum(X * X)
    return s * R @ X + mg


def pa_mpjpe_np(pred, gt):
    return np.linalg.norm(pa_align_np(pred, gt) - gt, axis=0).mean()


# -- prox -----------------------------------------------------------------------------------------
@settings(max_examples=12, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), tau=st.floats(0.0, 4.0))
def test_prox_matches_bruteforce_and_svd(seed, tau):
    rng = np.random.default_rng(seed)
    M = rng.normal(size=(2, 3)) * rng.uniform(0.1, 3.0)
    with jax.enable_x64(True):
        Z = np.asarray(prox_spectral_norm(jnp.asarray(M), tau))
    np.testing.assert_allclose(Z, prox_ref_svd(M, tau), atol=1e-10)
    Zb, fb = prox_brute(M, tau, rng)
    # Strong convexity (modulus 1): ||Z - Z*||^2 / 2 <= f(Z) - f(Z*), so value and point agree.
    assert prox_obj(Z, M, tau) <= fb + 1e-9
    assert np.linalg.norm(Z - Zb) <= np.sqrt(2 * max(fb - prox_obj(Z, M, tau), 0)) + 1e-4


@pytest.mark.parametrize("case", ["zero", "rank1", "equal_sv", "tau0"])
def test_prox_degenerate_inputs_value_and_grad_finite(case):
    with jax.enable_x64(True):
        M = {"zero": np.zeros((2, 3)), "rank1": np.outer([1.0, 2.0], [0.5, -1.0, 2.0]),
             "equal_sv": 1.7 * np.eye(2, 3), "tau0": np.arange(6.0).reshape(2, 3)}[case]
        tau = 0.0 if case == "tau0" else 0.8
        Z = np.asarray(prox_spectral_norm(jnp.asarray(M), tau))
        np.testing.assert_allclose(Z, prox_ref_svd(M, tau), atol=1e-12)
        g = jax.grad(lambda m: jnp.sum(prox_spectral_norm(m, tau) ** 2))(jnp.asarray(M))
        assert np.all(np.isfinite(np.asarray(g)))
        # Central differences where the prox is smooth (away from the case boundaries).
        if case in ("rank1", "tau0"):
            f = lambda m: float(jnp.sum(prox_spectral_norm(jnp.asarray(m), tau) ** 2))
            h, num = 1e-6, np.zeros((2, 3))
            for idx in np.ndindex(2, 3):
                E = np.zeros((2, 3))
                E[idx] = h
                num[idx] = (f(M + E) - f(M - E)) / (2 * h)
            np.testing.assert_allclose(np.asarray(g), num, atol=1e-5)


# -- ADMM -----------------------------------------------------------------------------------------
def _smooth_grad_blocks(X, B, M, w):
    """Gradient of 1/2||(X - sum M_i B_i) S||^2 w.r.t. each block, NumPy float64: (K, 2, 3)."""
    P = X.shape[1]
    S = (np.eye(P) - np.outer(w, np.ones(P)) / w.sum()) * np.sqrt(w)[None]
    res = (X - np.einsum("kij,kjp->ip", M, B)) @ S
    return -np.einsum("ip,kjp->kij", res @ S.T, B)


def _nuclear(A):
    return np.linalg.svd(A, compute_uv=False).sum()


@pytest.mark.parametrize("seed,weighted", [(0, False), (1, False), (2, True)])
def test_admm_residuals_vanish_and_kkt_holds(seed, weighted):
    rng = np.random.default_rng(seed)
    K, P, lam = 12, 14, 0.3
    B = rng.normal(size=(K, 3, P))
    X = rng.normal(size=(2, P)) * 2 + 5.0
    w = rng.uniform(0.2, 1.5, size=P) if weighted else np.ones(P)
    if weighted:
        w[3] = 0.0
    with jax.enable_x64(True):
        res = _solve(X, B, lam, weights=w if weighted else None, tol=1e-8, max_iter=20000)
        M = np.asarray(res.M)
    assert bool(res.converged)
    assert float(res.primal_residual) < 1e-8 and float(res.dual_residual) < 1e-8
    # Optimality: -grad_i in lam * subdifferential of ||.||_2 at M_i, i.e. the dual (nuclear)
    # norm of -grad_i is <= lam and <-grad_i, M_i> = lam ||M_i||_2.
    G = _smooth_grad_blocks(X, B, M, w)
    scale = lam * (1 + np.abs(M).max())
    for i in range(K):
        assert _nuclear(G[i]) <= lam + 1e-5 * scale
        assert abs(np.sum(-G[i] * M[i]) - lam * np.linalg.norm(M[i], 2)) <= 1e-5 * scale
    assert np.sum(np.linalg.norm(M, axis=(1, 2)) > 1e-9) < K  # lam > 0 zeroes some atoms
    np.testing.assert_allclose(np.asarray(res.coef), np.linalg.norm(M, 2, axis=(1, 2)),
                               atol=1e-10)
    objective = (0.5 * np.sum(((X - np.einsum("kij,kjp->ip", M, B)) @ (
        (np.eye(P) - np.outer(w, np.ones(P)) / w.sum()) * np.sqrt(w)[None])) ** 2)
                 + lam * np.linalg.norm(M, 2, axis=(1, 2)).sum())
    np.testing.assert_allclose(float(res.objective), objective, rtol=1e-10)


def test_zero_weight_equals_dropping_the_joint():
    rng = np.random.default_rng(5)
    K, P = 12, 14  # the shape and settings of the weighted ADMM test: the same compiled program
    B = rng.normal(size=(K, 3, P))
    X = rng.normal(size=(2, P))
    w = np.ones(P)
    w[4] = 0.0
    keep = np.arange(P) != 4
    Xbad = X.copy()
    Xbad[:, 4] = 1e3  # a garbage value at the missing joint must not matter
    with jax.enable_x64(True):
        a = _solve(Xbad, B, 0.2, weights=w, tol=1e-8, max_iter=20000)
        b = _solve(X[:, keep], B[:, :, keep], 0.2, tol=1e-8, max_iter=20000)
        np.testing.assert_allclose(np.asarray(a.M), np.asarray(b.M), atol=1e-6)


@settings(max_examples=4, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_planted_single_atom_recovers_rotation(seed):
    rng = np.random.default_rng(seed)
    K, P = 4, 15  # 6K = 24 unknowns < 2P - 2 = 28 equations: the plant is the unique fit
    B = rng.normal(size=(K, 3, P))
    B -= B.mean(axis=2, keepdims=True)
    j, c = int(rng.integers(K)), float(rng.uniform(0.5, 2.0))
    Q = Rotation.random(random_state=int(rng.integers(2**31))).as_matrix()
    X = c * Q[:2] @ B[j] + rng.normal(size=(2, 1))
    with jax.enable_x64(True):
        res = _solve(X, B, 1e-4, tol=1e-9, max_iter=20000)
        R, cu = _init(X, B, 1e-4, tol=1e-9, max_iter=20000)
    R, Rf, cs = np.asarray(res.R), np.asarray(res.rotation), np.asarray(res.coef_signed)
    # Known ambiguity: (R, c) ~ (-R, -c); the sign rule makes the largest coefficient positive,
    # so with c > 0 planted the camera is the planted one (third row unaffected by the sign).
    np.testing.assert_allclose(R, Q[:2], atol=1e-4)
    np.testing.assert_allclose(Rf, Q, atol=1e-4)
    np.testing.assert_allclose(Rf @ Rf.T, np.eye(3), atol=1e-10)
    assert np.argmax(np.abs(cs)) == j and abs(cs[j] - c) < 1e-3
    assert np.all(np.abs(np.delete(cs, j)) < 1e-4)
    np.testing.assert_allclose(np.asarray(res.S2) + np.asarray(res.translation)[:, None], X,
                               atol=1e-3)
    np.testing.assert_allclose(np.asarray(cu), cs, atol=1e-12)


def test_sync_rotation_exact_on_shared_rotation_blocks():
    rng = np.random.default_rng(3)
    Q = Rotation.random(random_state=4).as_matrix()[:2]
    c = rng.normal(size=9)
    c[np.argmax(np.abs(c))] = 3.0
    M = c[:, None, None] * Q[None]
    with jax.enable_x64(True):
        R, cs = sync_rotation(jnp.asarray(M))
    np.testing.assert_allclose(np.asarray(R), Q, atol=1e-12)
    np.testing.assert_allclose(np.asarray(cs), c, atol=1e-12)
    # The depth-mirrored twin (-Q, -c) maps onto the same answer (largest coefficient > 0).
    with jax.enable_x64(True):
        R2, cs2 = sync_rotation(jnp.asarray(-M))
    np.testing.assert_allclose(np.asarray(R2), -Q, atol=1e-12)
    np.testing.assert_allclose(np.asarray(cs2), c, atol=1e-12)


def test_vmap_and_float32():
    rng = np.random.default_rng(8)
    B = rng.normal(size=(6, 3, 10)).astype(np.float32)
    X = rng.normal(size=(4, 2, 10)).astype(np.float32)
    out = jax.jit(jax.vmap(lambda x: convex_relaxation(x, B, 0.5)))(X)
    assert out.M.shape == (4, 6, 2, 3) and out.M.dtype == jnp.float32
    assert out.S3.shape == (4, 3, 10) and out.rotation.shape == (4, 3, 3)
    one = _solve(X[2], B, 0.5)
    np.testing.assert_allclose(np.asarray(out.M[2]), np.asarray(one.M), atol=1e-4)
    assert np.all(np.isfinite(np.asarray(out.M)))


@pytest.mark.parametrize("bad", ["X_shape", "B_shape", "joints", "nan", "weights", "neg_w"])
def test_bad_input_raises_valueerror(bad):
    X, B, w = np.zeros((2, 5)), np.ones((3, 3, 5)), None
    if bad == "X_shape":
        X = np.zeros((3, 5))
    elif bad == "B_shape":
        B = np.ones((3, 2, 5))
    elif bad == "joints":
        B = np.ones((3, 3, 6))
    elif bad == "nan":
        X = X.copy()
        X[0, 1] = np.nan
    elif bad == "weights":
        w = np.ones(4)
    elif bad == "neg_w":
        w = -np.ones(5)
    with pytest.raises(ValueError):
        convex_relaxation(X, B, 1.0, weights=w)


# -- the MonoCap peer (Octave run of the original MATLAB code) -----------------------------------
@pytest.mark.shared
def test_against_monocap_peer(shared_dir):
    peer = shared_dir / "peers"
    if not (peer / "monocap_h36m_s9" / "outputs_convex.npz").is_file():
        pytest.skip("peer outputs absent")
    with np.load(peer / "monocap_poseDict_all_K128.npz", allow_pickle=False) as d:
        B = d["B"]  # dictionary joint order, as the peer was fed
    with np.load(peer / "monocap_h36m_s9" / "inputs.npz", allow_pickle=False) as f:
        W, perm, gt = f["W_normalised_dict_order"], f["perm_std_to_dict"], f["X3d_cam_m"] * 1e3
    with np.load(peer / "monocap_h36m_s9" / "outputs_convex.npz", allow_pickle=False) as f:
        S_peer, M_peer, R_peer, obj_peer = f["S"], f["M"], f["R"], f["objective"]
    frames = np.arange(0, 300, 15)  # 20 frames, one or two per action
    with jax.enable_x64(True):
        out = jax.jit(jax.vmap(lambda x: convex_relaxation(x, B, 1.0)))(W[frames])
        out = jax.tree.map(np.asarray, out)
        # syncRot on the peer's own blocks reproduces the peer's saved rotation.
        R_sync = jax.vmap(sync_rotation)(jnp.asarray(M_peer[frames]))[0]
    np.testing.assert_allclose(np.asarray(R_sync), R_peer[frames, :2], atol=1e-9)
    assert np.all(out.converged)
    # Both stop at tol = 1e-3 on relative residuals: the relaxed objective agrees to 1e-3.
    np.testing.assert_allclose(out.objective, obj_peer[frames], rtol=1e-3)
    rel_M = np.sqrt(np.sum((out.M - M_peer[frames]) ** 2, axis=(1, 2, 3))
                    / np.sum(M_peer[frames] ** 2, axis=(1, 2, 3)))
    assert np.median(rel_M) < 0.02 and rel_M.max() < 0.3, rel_M
    ours = out.S3[:, :, perm]  # perm is its own inverse: back to the standard order
    d_ours_peer = [np.linalg.norm(pa_align_np(ours[i], gt[k]) - pa_align_np(S_peer[k], gt[k]),
                                  axis=0).mean() for i, k in enumerate(frames)]
    e_ours = np.mean([pa_mpjpe_np(ours[i], gt[k]) for i, k in enumerate(frames)])
    e_peer = np.mean([pa_mpjpe_np(S_peer[k], gt[k]) for k in frames])
    assert np.mean(d_ours_peer) < 1.0, d_ours_peer  # mm, both aligned to the ground truth
    assert abs(e_ours - e_peer) < 0.5, (e_ours, e_peer)
