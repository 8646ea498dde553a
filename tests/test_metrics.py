import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from jax.test_util import check_grads
from scipy.spatial.transform import Rotation

from sdm_jax import metrics as M


# -- independent NumPy references, (N, J, 3) layout as in VideoPose3D's loss.py ----------------
def ref_p_mpjpe(predicted, target):
    """VideoPose3D ``p_mpjpe`` (per-frame means instead of the global mean)."""
    muX = np.mean(target, axis=1, keepdims=True)
    muY = np.mean(predicted, axis=1, keepdims=True)
    X0 = target - muX
    Y0 = predicted - muY
    normX = np.sqrt(np.sum(X0 ** 2, axis=(1, 2), keepdims=True))
    normY = np.sqrt(np.sum(Y0 ** 2, axis=(1, 2), keepdims=True))
    X0 /= normX
    Y0 /= normY
    H = np.matmul(X0.transpose(0, 2, 1), Y0)
    U, s, Vt = np.linalg.svd(H)
    V = Vt.transpose(0, 2, 1)
    R = np.matmul(V, U.transpose(0, 2, 1))
    sign_detR = np.sign(np.expand_dims(np.linalg.det(R), axis=1))
    V[:, :, -1] *= sign_detR
    s[:, -1] *= sign_detR.flatten()
    R = np.matmul(V, U.transpose(0, 2, 1))
    tr = np.expand_dims(np.sum(s, axis=1, keepdims=True), axis=2)
    a = tr * normX / normY
    t = muX - a * np.matmul(muY, R)
    aligned = a * np.matmul(predicted, R) + t
    return np.mean(np.linalg.norm(aligned - target, axis=2), axis=1)


def ref_n_mpjpe(predicted, target):
    norm_p = np.sum(predicted ** 2, axis=(1, 2), keepdims=True)
    norm_t = np.sum(target * predicted, axis=(1, 2), keepdims=True)
    return np.mean(np.linalg.norm(norm_t / norm_p * predicted - target, axis=2), axis=1)


def fcp(a):  # (N, J, 3) -> (N, 3, J)
    return np.swapaxes(a, 1, 2)


def _random(seed, F=6, P=15):
    rng = np.random.default_rng(seed)
    return rng.normal(size=(F, P, 3)), rng.normal(size=(F, P, 3))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_against_videopose3d_formulas_float64(seed):
    pred, gt = _random(seed)
    with jax.enable_x64(True):
        pa = np.asarray(M.pa_mpjpe(fcp(pred), fcp(gt)))
        nm = np.asarray(M.n_mpjpe(fcp(pred), fcp(gt)))
        mp = np.asarray(M.mpjpe(fcp(pred), fcp(gt)))
        assert pa.dtype == np.float64
    np.testing.assert_allclose(pa, ref_p_mpjpe(pred, gt), rtol=1e-10)
    np.testing.assert_allclose(nm, ref_n_mpjpe(pred, gt), rtol=1e-10)
    np.testing.assert_allclose(mp, np.linalg.norm(pred - gt, axis=2).mean(axis=1), rtol=1e-12)


def test_similarity_copy_has_zero_pa_error():
    rng = np.random.default_rng(3)
    gt = rng.normal(size=(4, 3, 17)) * 500.0
    R = Rotation.random(4, random_state=4).as_matrix()
    pred = 0.37 * np.einsum("fij,fjp->fip", R, gt) + rng.normal(size=(4, 3, 1)) * 1000
    with jax.enable_x64(True):
        assert np.max(np.asarray(M.pa_mpjpe(pred, gt))) < 1e-8
        assert np.min(np.asarray(M.mpjpe(pred, gt))) > 100.0
        pj = np.asarray(M.per_joint_pa_mpjpe(pred, gt))
    assert pj.shape == (4, 17) and pj.max() < 1e-8


def test_mirrored_copy_is_not_aligned():
    rng = np.random.default_rng(5)
    gt = rng.normal(size=(3, 3, 17)) * 300.0
    mirrored = gt * np.array([-1.0, 1.0, 1.0])[None, :, None]
    with jax.enable_x64(True):
        pa = np.asarray(M.pa_mpjpe(mirrored, gt))
    # A proper rotation cannot undo a reflection of a generic (non-planar) point set.
    assert np.all(pa > 10.0)
    np.testing.assert_allclose(pa, ref_p_mpjpe(fcp(mirrored), fcp(gt)), rtol=1e-6)


def test_scaled_copy_has_zero_n_mpjpe():
    rng = np.random.default_rng(6)
    gt = rng.normal(size=(2, 3, 15))
    with jax.enable_x64(True):
        assert np.max(np.asarray(M.n_mpjpe(2.5 * gt, gt))) < 1e-12
        assert np.min(np.asarray(M.mpjpe(2.5 * gt, gt))) > 0.5
        np.testing.assert_allclose(np.asarray(M.per_joint_mpjpe(gt + [[3.0], [4.0], [0.0]], gt)),
                                   5.0, rtol=1e-12)


def test_single_pose_and_jit_and_grad():
    pred, gt = _random(7, F=2, P=10)
    single = M.pa_mpjpe(fcp(pred)[0], fcp(gt)[0])
    assert single.shape == (1,)
    jitted = jax.jit(M.pa_mpjpe)(jnp.asarray(fcp(pred)), jnp.asarray(fcp(gt)))
    np.testing.assert_allclose(np.asarray(jitted), ref_p_mpjpe(pred, gt), rtol=1e-4)
    with jax.enable_x64(True):
        g = jnp.asarray(fcp(gt))
        for fn in (M.mpjpe, M.n_mpjpe, M.pa_mpjpe):
            check_grads(lambda p, fn=fn: jnp.sum(fn(p, g)), (jnp.asarray(fcp(pred)),), order=1,
                        modes=("rev",), eps=1e-6, atol=1e-6, rtol=1e-6)
        # gradient stays finite at zero error (sqrt at 0)
        gr = jax.grad(lambda p: jnp.sum(M.mpjpe(p, g)))(g)
        assert np.all(np.isfinite(np.asarray(gr)))


# every new (F, P) compiles each metric again: a few sizes, edge cases (one frame, 3 joints) in
@settings(max_examples=12, deadline=None)
@given(F=st.sampled_from([1, 4]), P=st.sampled_from([3, 4, 15, 17]), seed=st.integers(0, 2 ** 16))
def test_shapes_and_similarity_invariance(F, P, seed):
    rng = np.random.default_rng(seed)
    pred, gt = rng.normal(size=(F, 3, P)), rng.normal(size=(F, 3, P))
    with jax.enable_x64(True):
        for name, fn in M.PER_JOINT.items():
            pj = np.asarray(fn(pred, gt))
            assert pj.shape == (F, P) and np.all(pj >= 0), name
            np.testing.assert_allclose(np.asarray(getattr(M, name)(pred, gt)), pj.mean(1))
        R = Rotation.random(random_state=seed).as_matrix()
        moved = 3.0 * np.einsum("ij,fjp->fip", R, pred) + 7.0
        np.testing.assert_allclose(np.asarray(M.pa_mpjpe(moved, gt)),
                                   np.asarray(M.pa_mpjpe(pred, gt)), rtol=1e-7, atol=1e-9)
        np.testing.assert_allclose(np.asarray(M.n_mpjpe(4.0 * pred, gt)),
                                   np.asarray(M.n_mpjpe(pred, gt)), rtol=1e-9)


def test_bad_inputs():
    a = np.zeros((2, 3, 5))
    with pytest.raises(ValueError, match="shapes differ"):
        M.mpjpe(a, np.zeros((2, 3, 6)))
    with pytest.raises(ValueError, match=r"\(F, 3, P\)"):
        M.pa_mpjpe(np.zeros((2, 2, 5)), np.zeros((2, 2, 5)))
    b = a.copy()
    b[0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="pred contains NaN"):
        M.n_mpjpe(b, a)


def test_per_action_and_cdf():
    v = np.array([1.0, 2.0, 3.0, 10.0, 20.0])
    labels = ["walk", "walk", "walk", "jog", "jog"]
    out = M.per_action(v, labels)
    assert list(out) == ["walk", "jog"] and out["walk"] == 2.0 and out["jog"] == 15.0
    pj = M.per_action(np.arange(10.0).reshape(5, 2), labels)
    np.testing.assert_array_equal(pj["jog"], [7.0, 8.0])
    with pytest.raises(ValueError, match="labels has 2"):
        M.per_action(v, labels[:2])
    cdf = np.asarray(M.error_cdf(v, [0.5, 2.0, 3.0, 100.0]))
    np.testing.assert_allclose(cdf, [0.0, 0.4, 0.6, 1.0])


def test_concrete_ground_truth_closed_over_inside_jit():
    """A NumPy ground truth captured by a jitted loss must not trip the finiteness check."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from sdm_jax.metrics import pa_mpjpe

    gt = np.random.default_rng(0).normal(size=(4, 3, 15))
    pred = gt * 2.0 + 0.3
    val = jax.jit(lambda p: pa_mpjpe(p, gt).mean())(jnp.asarray(pred, jnp.float32))
    assert float(val) < 1e-4
