"""The learned depth-order judge (sdm_jax.depth): flips that keep the 2D and the bone lengths and
recover a known pose, the threshold and missing joints, the network's validation and storage,
a fit that learns depth signs, and ``lift(depth_order=)``."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import sdm_jax
from sdm_jax import Dictionary, depth
from sdm_jax.data.projection import random_rotations
from sdm_jax.skeletons import bone_lengths, bone_matrix, get_skeleton
from tests._problems import example_frames

SK = "cmu15"
P = get_skeleton(SK).num_joints


def _pose(rng, n=1):
    """``(n, 3, P)`` random camera-frame poses with every bone's depth well away from 0."""
    Y = rng.normal(size=(n, 3, P))
    dz = Y[:, 2] @ bone_matrix(SK)
    while np.any(np.abs(dz) < 0.05):
        Y = rng.normal(size=(n, 3, P))
        dz = Y[:, 2] @ bone_matrix(SK)
    return Y


def _signs_as_logits(Y, confidence=20.0):
    return np.where(Y[:, 2] @ bone_matrix(SK) > 0, confidence, -confidence)


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 10_000))
def test_flips_keep_the_2d_and_bone_lengths_and_recover_the_true_signs(seed):
    """Flipping a random set of bones of a known pose, then correcting with logits that hold
    the known pose's signs, gives back the known pose (float64, to rounding)."""
    rng = np.random.default_rng(seed)
    truth = _pose(rng, 3)
    wrong = rng.random((3, P - 1)) < 0.4
    # logits that contradict exactly the chosen bones make correct() flip exactly those
    lg = np.where(wrong, -1.0, 1.0) * _signs_as_logits(truth)
    flipped, did = depth.correct(truth, lg, SK, threshold=0.5)
    np.testing.assert_array_equal(did, wrong)
    np.testing.assert_array_equal(flipped[:, :2], truth[:, :2])          # the image rows
    np.testing.assert_allclose(bone_lengths(flipped, SK), bone_lengths(truth, SK), rtol=1e-12)
    dz, dz0 = flipped[:, 2] @ bone_matrix(SK), truth[:, 2] @ bone_matrix(SK)
    np.testing.assert_allclose(dz, np.where(wrong, -dz0, dz0), atol=1e-12)
    back, did_back = depth.correct(flipped, _signs_as_logits(truth), SK, threshold=0.5)
    np.testing.assert_array_equal(did_back, wrong)
    np.testing.assert_allclose(back, truth, atol=1e-12)


def test_threshold_and_missing_joints():
    rng = np.random.default_rng(0)
    Y = _pose(rng, 2)
    lg = -_signs_as_logits(Y, confidence=2.0)       # contradicts every bone, |tanh(1)| = 0.76
    assert depth.correct(Y, lg, SK, threshold=0.8)[1].sum() == 0
    assert depth.correct(Y, lg, SK, threshold=0.7)[1].all()
    w = np.ones((2, P))
    w[0, 3] = 0.0                                   # joint 3 missing in frame 0
    _, did = depth.correct(Y, lg, SK, weights=w, threshold=0.7)
    touches = np.abs(bone_matrix(SK))[3] > 0        # the bones ending or starting at joint 3
    assert not did[0, touches].any() and did[0, ~touches].all() and did[1].all()
    with pytest.raises(ValueError, match="bone_logits must be"):
        depth.correct(Y, lg[:, :-1], SK)
    with pytest.raises(ValueError, match="threshold"):
        depth.correct(Y, lg, SK, threshold=1.0)


def test_labels_are_depth_signs():
    Y = np.zeros((1, 3, P))
    Y[0, 2, 1] = 1.0                                # joint 1 behind its parent, the root
    labels = depth.depth_labels(Y, SK)
    assert labels.shape == (1, P - 1) and labels.dtype == np.float32
    child_of = [j for j, p in enumerate(get_skeleton(SK).parents) if p >= 0]
    assert labels[0, child_of.index(1)] == 1.0
    assert labels.sum() == 1.0                      # ties (equal depth) read as 0


def _views(n, seed):
    """``(x2d, poses)``: one asymmetric body with small noise, random rotations."""
    rng = np.random.default_rng(seed)
    body = _pose(rng)[0] * [[1.0], [2.0], [0.5]]
    Q = random_rotations(n, seed=seed + 1)
    poses = np.einsum("fij,fjp->fip", Q, body + 0.02 * rng.normal(size=(n, 3, P)))
    return poses[:, :2], poses


def test_fit_learns_depth_signs_of_views_of_one_body():
    """For one rigid, asymmetric body the 2D of a view fixes its rotation (the body mirrored in
    depth is not a rotation of it), hence every bone's depth sign: a fitted network must judge
    new views' signs far better than a coin."""
    x2d, poses = _views(3000, 5)
    res = depth.fit(x2d[:2500], poses[:2500], SK, hidden=(64, 64), steps=600, batch_size=256,
                    dropout=0.0)
    assert res.history[-50:].mean() < 0.6 * res.history[:50].mean()
    lg = np.asarray(jax.vmap(depth.logits, in_axes=(None, 0, 0))(
        res.layers, jnp.asarray(x2d[2500:], jnp.float32), jnp.ones((500, P), jnp.float32)))
    acc = np.mean((lg > 0) == (depth.depth_labels(poses[2500:], SK) > 0))
    assert acc > 0.8, acc


def test_fit_and_check_refuse_bad_input():
    x = np.zeros((10, 2, P))
    with pytest.raises(ValueError, match="same N and P"):
        depth.fit(x, np.zeros((10, 3, P - 1)), SK)
    with pytest.raises(ValueError, match="joints"):
        depth.fit(np.zeros((10, 2, 12)), np.zeros((10, 3, 12)), SK)
    with pytest.raises(ValueError, match="finite"):
        depth.fit(x * np.nan, np.zeros((10, 3, P)), SK)
    six = tuple(np.zeros(s, np.float32) for s in ((3 * P, 8), (8,), (8, 6), (6,)))
    with pytest.raises(ValueError, match=f"depth_order must end in {P - 1} outputs"):
        depth.check(six, P)


def _with_judge(d: Dictionary, lg_sign: float) -> Dictionary:
    """``d`` with a depth network whose logits are a constant ``lg_sign * 30`` per bone (zero
    weights, a constant bias): it contradicts every bone with the other sign."""
    layers = (np.zeros((3 * P, 4), np.float32), np.zeros(4, np.float32),
              np.zeros((4, P - 1), np.float32), np.full(P - 1, 30.0 * lg_sign, np.float32))
    return d.with_depth_order(layers, {"made_by": "test"})


def test_dictionary_round_trip_and_rotation_keep_the_network(tmp_path):
    d = _with_judge(Dictionary.default("sdm"), 1.0)
    back = Dictionary.load(d.save(tmp_path / "d.npz"))
    for a, b in zip(d.depth_order, back.depth_order, strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert back.metadata["depth_order"] == {"made_by": "test"}
    assert back.camera_start is not None                    # the start network kept as well
    assert back.rotated(np.eye(3)[[1, 0, 2]]).depth_order is back.depth_order
    assert back.with_camera_start(None).depth_order is not None
    assert back.with_depth_order(None).depth_order is None
    arrays = dict(np.load(tmp_path / "d.npz"))
    del arrays["depth_order_1"]
    np.savez(tmp_path / "bad.npz", **arrays)
    with pytest.raises(ValueError, match="depth_order arrays are not numbered"):
        Dictionary.load(tmp_path / "bad.npz")


def test_lift_applies_the_judge():
    """A judge that says every child is farther from the camera: with ``depth_order=True`` every
    bone ends with depth >= 0; the image rows, cameras and bone lengths are those of the plain
    solve; ``"auto"`` applies it, ``False`` and baselines do not."""
    x = example_frames(6)
    d = _with_judge(Dictionary.default("sdm"), 1.0)
    off = sdm_jax.lift(x, d, depth_order=False)
    on = sdm_jax.lift(x, d, depth_order=True)
    auto = sdm_jax.lift(x, d)
    np.testing.assert_array_equal(on.pose3d_camera, auto.pose3d_camera)
    np.testing.assert_array_equal(on.rotation, off.rotation)
    # pixel-sized float32 values: compare to 1e-5 of their size
    np.testing.assert_allclose(on.pose3d_camera[:, :2], off.pose3d_camera[:, :2], atol=2e-3)
    np.testing.assert_allclose(bone_lengths(on.pose3d, SK), bone_lengths(off.pose3d, SK),
                               rtol=1e-4, atol=2e-3)
    assert np.all(on.pose3d_camera[:, 2] @ bone_matrix(SK) >= -2e-3)
    assert np.any(off.pose3d_camera[:, 2] @ bone_matrix(SK) < -1e-2)
    Q = np.concatenate([on.rotation, np.cross(on.rotation[:, 0], on.rotation[:, 1])[:, None]], 1)
    np.testing.assert_allclose(np.einsum("fij,fjp->fip", Q, on.pose3d), on.pose3d_camera,
                               atol=2e-3)                  # the body frame moved with it
    sr = sdm_jax.lift(x, d, method="sr")
    np.testing.assert_array_equal(sr.pose3d, sdm_jax.lift(x, d, method="sr",
                                                          depth_order=False).pose3d)


def test_lift_refuses_what_it_cannot_do():
    x = example_frames(2)
    with pytest.raises(ValueError, match="holds no depth-order network"):
        sdm_jax.lift(x, Dictionary.default("sdm"), depth_order=True)
    d = _with_judge(Dictionary.default("sdm"), 1.0)
    with pytest.raises(ValueError, match="depth_order must be"):
        sdm_jax.lift(x, d, depth_order="yes")
    with pytest.raises(ValueError, match="depth_threshold"):
        sdm_jax.lift(x, d, depth_threshold=1.5)
    with pytest.raises(ValueError, match="method 'sdm' or 'sr'"):
        sdm_jax.lift(x, d, method="convex", depth_order=True)
