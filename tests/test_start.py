"""The learned start camera (sdm_jax.start): features, the network's output, its validation, the
exact rotation of its last layer, and a fit that recovers known cameras."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sdm_jax import start
from sdm_jax.camera import camera_angle_deg, kabsch_cameras
from sdm_jax.data.projection import random_rotations

_predict = jax.jit(jax.vmap(start.predict_one, in_axes=(None, 0, 0)))


def _layers(seed, P, hidden=(16,)):
    return tuple(np.asarray(a) for a in start.init_layers(jax.random.PRNGKey(seed),
                                                           (3 * P, *hidden, 6), jnp.float32))


def _rotation(rng):
    Q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    return Q * np.sign(np.linalg.det(Q))


@settings(max_examples=20, deadline=None)
@given(st.integers(0, 10_000), st.floats(0.01, 100.0), st.floats(-500.0, 500.0))
def test_features_ignore_translation_and_scale_and_mark_missing_joints(seed, scale, shift):
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(2, 15))
    w = np.ones(15)
    w[rng.integers(15)] = 0.0
    with jax.enable_x64(True):
        f = np.asarray(start.features(jnp.asarray(X), jnp.asarray(w)))
        g = np.asarray(start.features(jnp.asarray(X * scale + shift), jnp.asarray(w)))
    np.testing.assert_allclose(f, g, atol=1e-9)
    coords, mask = f[:30].reshape(2, 15), f[30:]
    np.testing.assert_array_equal(mask, w)
    assert np.all(coords[:, w == 0] == 0.0)
    np.testing.assert_allclose(np.sqrt(np.sum(coords ** 2) / w.sum()), 1.0, rtol=1e-5)


@settings(max_examples=20, deadline=None)
@given(st.integers(0, 10_000))
def test_predicted_cameras_have_orthonormal_rows(seed):
    rng = np.random.default_rng(seed)
    layers = _layers(seed % 3, 15)
    R = np.asarray(_predict(layers, rng.normal(size=(4, 2, 15)).astype(np.float32),
                            np.ones((4, 15), np.float32)))
    np.testing.assert_allclose(np.einsum("fij,fkj->fik", R, R), np.broadcast_to(np.eye(2), (4, 2, 2)),
                               atol=1e-5)


def test_rotating_the_last_layer_rotates_every_camera_exactly():
    rng = np.random.default_rng(1)
    layers = _layers(0, 15)
    Q = _rotation(rng)
    X, w = rng.normal(size=(8, 2, 15)).astype(np.float32), np.ones((8, 15), np.float32)
    R = np.asarray(_predict(layers, X, w), np.float64)
    Rq = np.asarray(_predict(start.rotate_layers(layers, Q), X, w), np.float64)
    np.testing.assert_allclose(Rq, R @ Q.T, atol=1e-5)


@pytest.mark.parametrize("bad, message", [
    (lambda L: L[:-1], "sequence"),
    (lambda L: (np.ones((44, 16)),) + L[1:], "input of width 45"),
    (lambda L: L[:-2] + (np.ones((16, 5)), np.ones(5)), "6 outputs"),
    (lambda L: (L[0] * np.nan,) + L[1:], "NaN or inf"),
    (lambda L: L[:1] + (np.ones(3),) + L[2:], "do not follow"),
])
def test_check_layers_names_the_problem(bad, message):
    layers = _layers(0, 15)
    assert len(start.check_layers(layers, 15)) == 4
    with pytest.raises(ValueError, match=message):
        start.check_layers(bad(layers), 15)


def test_kabsch_cameras_recover_a_known_rotation_float64():
    rng = np.random.default_rng(2)
    Y = rng.normal(size=(3, 15))
    Q = np.stack([_rotation(rng) for _ in range(5)])
    poses = np.einsum("fij,jp->fip", Q, Y) + rng.normal(size=(5, 3, 1))   # any translation
    np.testing.assert_allclose(kabsch_cameras(poses, Y), Q[:, :2], atol=1e-12)
    assert np.all(camera_angle_deg(kabsch_cameras(poses, Y), Q[:, :2]) < 1e-5)
    with pytest.raises(ValueError, match="same P"):
        kabsch_cameras(poses, Y[:, :14])


def test_camera_angle_of_a_known_turn():
    turn = np.deg2rad(30.0)
    Rz = np.array([[np.cos(turn), -np.sin(turn), 0], [np.sin(turn), np.cos(turn), 0]])
    np.testing.assert_allclose(camera_angle_deg(np.eye(2, 3)[None], Rz[None]), [30.0])


def test_fit_learns_cameras_of_views_of_one_body():
    """Views of one rigid body (small pose noise) from random cameras: the camera is a function
    of the 2D, so a fitted network must predict it well on new views, and far better than a
    constant camera."""
    rng = np.random.default_rng(3)
    Y = rng.normal(size=(3, 12)) * [[1.0], [2.0], [0.5]]      # an asymmetric body
    Q = random_rotations(3000, seed=4)
    poses = np.einsum("fij,fjp->fip", Q, Y + 0.02 * rng.normal(size=(3000, 3, 12)))
    x2d = poses[:, :2]
    res = start.fit(x2d[:2500], poses[:2500], Y, hidden=(32, 32), steps=600, batch_size=256,
                    dropout=0.0)
    assert res.history[-50:].mean() < 0.2 * res.history[:50].mean()
    R = np.asarray(_predict(res.layers, x2d[2500:].astype(np.float32),
                            np.ones((500, 12), np.float32)), np.float64)
    err = camera_angle_deg(R, kabsch_cameras(poses[2500:], Y))
    assert np.median(err) < 10.0, np.median(err)     # 5.0 degrees when written
    const = camera_angle_deg(np.broadcast_to(np.eye(2, 3), (500, 2, 3)),
                             kabsch_cameras(poses[2500:], Y))
    assert np.median(err) < 0.2 * np.median(const)


def test_fit_refuses_bad_input():
    x = np.zeros((10, 2, 5))
    with pytest.raises(ValueError, match="same N and P"):
        start.fit(x, np.zeros((10, 3, 4)), np.zeros((3, 5)))
    with pytest.raises(ValueError, match="finite"):
        start.fit(x * np.nan, np.zeros((10, 3, 5)), np.zeros((3, 5)))
    with pytest.raises(ValueError, match="dropout"):
        start.fit(x, np.zeros((10, 3, 5)), np.zeros((3, 5)), dropout=1.0)
