import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from sdm_jax.solvers import dense
from sdm_jax.solvers.dense import RidgeFactor, ridge

# Drawn problems are embedded in one (M_PAD, K_PAD) shape, so one compiled program serves every
# size: zero rows of A (and of r) add nothing to A^T A or A^T r, and with beta > 0 the code of a
# zero column is exactly 0, so the padded solution is the original's plus zeros.
M_PAD, K_PAD = 12, 40
_ridge = jax.jit(ridge)


@settings(max_examples=20, deadline=None)
@given(st.integers(2, M_PAD), st.integers(1, K_PAD), st.floats(1e-3, 50.0), st.integers(0, 9999))
def test_ridge_equals_normal_equations(m, K, beta, seed):
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(m, K))
    r = rng.normal(size=m)
    ref = np.linalg.solve(A.T @ A + beta * np.eye(K), A.T @ r)   # the K x K form
    Ap, rp = np.zeros((M_PAD, K_PAD)), np.zeros(M_PAD)
    Ap[:m, :K], rp[:m] = A, r
    with jax.enable_x64(True):
        got = np.asarray(_ridge(jnp.asarray(Ap), jnp.asarray(rp), beta))
    np.testing.assert_allclose(got[:K], ref, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(got[K:], 0.0, atol=1e-12)


def test_metric_and_beta_zero_limit():
    rng = np.random.default_rng(0)
    with jax.enable_x64(True):
        A = rng.normal(size=(6, 3))                     # rank 3 < 6: G is singular
        G = A @ A.T
        for beta in (0.0, 0.7):
            f = RidgeFactor(jnp.asarray(G), beta)
            M = np.asarray(f.U @ jnp.diag(f.metric) @ f.U.T)
            assert np.all(np.isfinite(M))
            if beta > 0:
                np.testing.assert_allclose(M, beta * np.linalg.inv(G + beta * np.eye(6)), atol=1e-10)
            else:
                # beta -> 0: M -> projector onto the null space of A^T (what cv cannot explain)
                P_null = np.eye(6) - A @ np.linalg.pinv(A)
                np.testing.assert_allclose(M, P_null, atol=1e-8)


# (m, block): one block, blocks that divide m, and sizes that are not multiples of the pivot
# block (a short last sweep); each pair is one compiled program (eager, every size of every
# operation compiled anew, 20 drawn sizes took 24 s)
_SPD_SIZES = [(1, 1), (2, 4), (6, 3), (7, 3), (13, 4), (14, 6)]
_spd_inverse = jax.jit(dense.spd_inverse, static_argnames="block")
_lambda_max_bound = jax.jit(dense.lambda_max_bound)


@settings(max_examples=20, deadline=None)
@given(st.integers(0, 10_000), st.floats(1e-2, 1e2), st.sampled_from(_SPD_SIZES),
       st.sampled_from([1e-3, 1.0, 1e3]))
def test_spd_inverse_and_lambda_bound(seed, beta, size, scale):
    # the scale catches a sweep that is not scale invariant (without its unit-diagonal scaling
    # the block update lost 4 digits at A = 64 I)
    m, block = size
    rng = np.random.default_rng(seed)
    A0 = rng.standard_normal((m, m + 8))
    G = A0 @ A0.T
    G, beta = scale * G, scale * beta
    with jax.enable_x64(True):
        inv = np.asarray(_spd_inverse(jnp.asarray(G + beta * np.eye(m)), block=block))
        M = beta * inv
        Gu = rng.standard_normal((m, 30))
        Gu = Gu @ Gu.T
        L = float(_lambda_max_bound(jnp.asarray(M @ Gu)))
    ref = np.linalg.inv(G + beta * np.eye(m))
    # relative to the matrix (backward-stable, not entrywise: small off-diagonals lose digits)
    np.testing.assert_allclose(inv, ref, rtol=1e-8, atol=1e-10 * np.abs(ref).max())
    w, V = np.linalg.eigh(M)
    Mh = (V * np.sqrt(w)) @ V.T
    lam = np.linalg.eigvalsh(Mh @ Gu @ Mh)[-1]
    assert lam * (1 - 1e-10) <= L <= lam * m ** (1 / 8) * (1 + 1e-10)
