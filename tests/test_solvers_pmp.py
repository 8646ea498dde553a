"""Projected matching pursuit (Ramakrishna et al. 2012): constrained refit and planted recovery."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import minimize
from scipy.spatial.transform import Rotation

from sdm_jax.solvers.pmp import constrained_lsq, limb_pairs, pmp

PARENTS = (-1, 0, 1, 2, 0, 4, 5, 0, 7, 8, 9, 8, 11, 12, 8, 14, 15)  # h36m17 tree
LIMBS = [(p, j) for j, p in enumerate(PARENTS) if p >= 0]

# arrays as arguments, not closed-over constants: tests with the same shapes and options share
# one compiled program (each takes seconds to compile)
_pmp = jax.jit(pmp, static_argnames=("parents", "n_bases"))


def limb_sq(Y):
    return sum(float(np.sum((Y[:, j] - Y[:, p]) ** 2)) for p, j in LIMBS)


def planted(seed, K=24, with_mean=True):
    rng = np.random.default_rng(seed)
    P = len(PARENTS)
    mu = rng.normal(size=(3, P)) if with_mean else np.zeros((3, P))
    B = rng.normal(size=(K, 3, P)) * 0.4
    c = np.zeros(K)
    idx = rng.choice(K, size=2, replace=False)
    c[idx] = [1.0, -0.6]
    Y = mu + np.einsum("k,kjp->jp", c, B)
    Q = Rotation.random(random_state=seed).as_matrix()
    s = 2.0
    X = s * Q[:2] @ Y + rng.normal(size=(2, 1))
    return X, B, (mu if with_mean else None), c, Y, Q, s


@pytest.mark.parametrize("positive", [True, False])
def test_constrained_lsq_matches_scipy_slsqp(positive):
    rng = np.random.default_rng(10 + positive)
    n = 4
    A = rng.normal(size=(12, n))
    D = rng.normal(size=(9, n))
    b, e = rng.normal(size=12), rng.normal(size=9)
    c_ls = np.linalg.lstsq(A, b, rcond=None)[0]
    L_ls = np.sum((D @ c_ls + e) ** 2)
    target = L_ls * (0.5 if positive else 2.0)  # force both multiplier signs
    with jax.enable_x64(True):
        c = np.asarray(constrained_lsq(jnp.asarray(A.T @ A), jnp.asarray(A.T @ b),
                                       jnp.asarray(D.T @ D), jnp.asarray(D.T @ e), e @ e, target))
    np.testing.assert_allclose(np.sum((D @ c + e) ** 2), target, rtol=1e-8)
    f = lambda x: np.sum((A @ x - b) ** 2)
    cons = {"type": "eq", "fun": lambda x: np.sum((D @ x + e) ** 2) - target}
    best = min((minimize(f, x0, constraints=[cons], method="SLSQP",
                         options={"ftol": 1e-14, "maxiter": 500})
                for x0 in [c_ls, np.zeros(n), rng.normal(size=n), -c_ls]),
               key=lambda r: r.fun if r.success else np.inf)
    # Global optimum of the one-constraint QCQP: never worse than any local solution found.
    assert f(c) <= best.fun + 1e-8 * max(1.0, best.fun)


@pytest.mark.parametrize("with_mean", [True, False])
def test_planted_pose_recovered(with_mean):
    with jax.enable_x64(True):
        X, B, mu, c, Y, Q, s = planted(3, with_mean=with_mean)
        # unit weights given explicitly with a mean: the program of the missing-joint test
        w = np.ones(X.shape[1]) if with_mean else None
        r = jax.tree.map(np.asarray, _pmp(X, B, PARENTS, mean=mu, n_bases=4, weights=w,
                                          limb_sq_target=limb_sq(Y)))
    chosen = {int(i) for i in r.selected[: r.n_selected]}
    assert set(np.nonzero(c)[0]) <= chosen
    np.testing.assert_allclose(r.coef, c, atol=1e-6)
    np.testing.assert_allclose(r.scale * r.rotation @ r.Y, s * Q @ Y, atol=1e-6)
    assert r.reprojection_error < 1e-10
    np.testing.assert_allclose(r.limb_sq_sum, limb_sq(Y), rtol=1e-8)
    np.testing.assert_allclose(r.S2 + r.translation[:, None], X, atol=1e-6)


# slow: a float32 vmapped program of its own (12 s of compiling on 2 cores); the default suite
# keeps the planted recoveries and the missing joint
@pytest.mark.slow
def test_default_target_is_the_mean_and_is_enforced_under_vmap():
    X, B, mu, _, _, _, _ = planted(4)
    rng = np.random.default_rng(0)
    Xs = np.stack([X + 0.05 * rng.normal(size=X.shape) for _ in range(3)]).astype(np.float32)
    out = jax.jit(jax.vmap(lambda x: pmp(x, B, PARENTS, mean=mu, n_bases=3)))(Xs)
    out = jax.tree.map(np.asarray, out)
    assert out.coef.shape == (3, B.shape[0]) and out.selected.shape == (3, 3)
    np.testing.assert_allclose(out.limb_sq_target, limb_sq(mu), rtol=1e-5)
    np.testing.assert_allclose(out.limb_sq_sum, limb_sq(mu), rtol=1e-3)
    # Each accepted choice lowered the error below that of the mean shape alone.
    assert np.all(out.n_selected >= 1)
    assert np.all(np.isfinite(out.Y))


def test_missing_joint_weight_zero_ignores_its_value():
    with jax.enable_x64(True):
        X, B, mu, c, Y, _Q, _s = planted(5)
        w = np.ones(X.shape[1])
        w[13] = 0.0
        Xbad = X.copy()
        Xbad[:, 13] = 1e4
        r = _pmp(Xbad, B, PARENTS, mean=mu, n_bases=4, weights=w, limb_sq_target=limb_sq(Y))
        np.testing.assert_allclose(np.asarray(r.coef), c, atol=1e-5)


@pytest.mark.parametrize("bad", ["parents_len", "two_roots", "cycle", "mean_shape", "nan",
                                 "n_bases"])
def test_bad_input_raises_valueerror(bad):
    X, B, mu, *_ = planted(6)
    parents, n = PARENTS, 3
    if bad == "parents_len":
        parents = PARENTS[:-1]
    elif bad == "two_roots":
        parents = (-1, -1) + PARENTS[2:]
    elif bad == "cycle":
        parents = (-1, 2, 1) + PARENTS[3:]
    elif bad == "mean_shape":
        mu = mu[:, :-1]
    elif bad == "nan":
        X = X.copy()
        X[1, 2] = np.inf
    elif bad == "n_bases":
        n = 0
    with pytest.raises(ValueError):
        if bad in ("two_roots", "cycle"):
            limb_pairs(parents)
        pmp(X, B, parents, mean=mu, n_bases=n)
