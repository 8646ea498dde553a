import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from sdm_jax.camera import complete_rotation, normalise_2d, normalise_3d, residual_operator

_residual_operator = jax.jit(residual_operator)


# a few joint counts (each new one compiles the operator again), the shipped skeletons' among them
@settings(max_examples=25, deadline=None)
@given(st.sampled_from([3, 4, 15, 17, 20]), st.integers(0, 10_000))
def test_residual_operator_profiles_out_translation(P, seed):
    rng = np.random.default_rng(seed)
    with jax.enable_x64(True):
        w = rng.uniform(0, 2, P)
        w[rng.integers(P)] = 0.0            # a missing joint
        Z = rng.normal(size=(2, P))
        S = np.asarray(_residual_operator(jnp.asarray(w)))
        # ||Z S||^2 equals the weighted residual minimised over a 2D translation (closed form)
        t = Z @ w / w.sum()
        ref = np.sum(w * np.sum((Z - t[:, None]) ** 2, axis=0))
        np.testing.assert_allclose(np.sum((Z @ S) ** 2), ref, rtol=1e-12)
        # a translation alone is annihilated
        np.testing.assert_allclose(np.ones((2, P)) @ S, 0.0, atol=1e-12)


def test_normalise_roundtrip_and_scale():
    rng = np.random.default_rng(0)
    with jax.enable_x64(True):
        X = rng.normal(size=(2, 15)) * 80 + 300
        w = jnp.ones(15)
        Xn, c, s = normalise_2d(jnp.asarray(X), w)
        np.testing.assert_allclose(np.asarray(Xn) * float(s) + np.asarray(c)[:, None], X, rtol=1e-12)
        np.testing.assert_allclose(np.mean(np.std(np.asarray(Xn), axis=1)), 1.0, rtol=1e-12)
        Y = rng.normal(size=(3, 15))
        Yn, _, _ = normalise_3d(jnp.asarray(Y))
        np.testing.assert_allclose(np.sqrt(np.mean(np.asarray(Yn) ** 2)), 1.0, rtol=1e-12)
        np.testing.assert_allclose(np.asarray(Yn).mean(axis=1), 0.0, atol=1e-12)


def test_complete_rotation_is_proper():
    rng = np.random.default_rng(1)
    with jax.enable_x64(True):
        Q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        Q *= np.sign(np.linalg.det(Q))
        Qc = np.asarray(complete_rotation(jnp.asarray(Q[:2])))
        np.testing.assert_allclose(Qc, Q, atol=1e-12)


def test_body_frame_canonical_axes():
    from scipy.spatial.transform import Rotation

    from sdm_jax.camera import body_frame
    from sdm_jax.skeletons import get_skeleton

    skel = get_skeleton("cmu15")
    # an upright T-ish pose in the canonical frame: x = left, y = down, z = back
    P = {"pelvis": (0, 0, 0), "rhip": (-1, 0, 0), "rknee": (-1, 4, 0), "rankle": (-1, 8, 0),
         "lhip": (1, 0, 0), "lknee": (1, 4, 0), "lankle": (1, 8, 0), "neck_base": (0, -5, 0),
         "head": (0, -7, 0), "rshoulder": (-2, -5, 0), "relbow": (-3, -2, 0),
         "rwrist": (-3, 0, 0), "lshoulder": (2, -5, 0), "lelbow": (3, -2, 0), "lwrist": (3, 0, 0)}
    Y = np.array([P[k] for k in skel.keys], float).T
    Q0 = Rotation.from_rotvec([0.3, -1.2, 2.0]).as_matrix()
    Q = body_frame(Q0 @ Y, skel.keys)
    np.testing.assert_allclose(Q @ Q0, np.eye(3), atol=1e-12)
    assert np.isclose(np.linalg.det(Q), 1.0)
