"""Joint-definition maps: identity, invariances, and the bone lengths they set, measured on poses."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sdm_jax.augment import (
    DEFINITION_RANGES,
    IDENTITY,
    definition_map,
    jitter_definitions,
    mirror,
    random_definition_maps,
)
from sdm_jax.skeletons import get_skeleton

CMU = get_skeleton("cmu15")
J = {k: i for i, k in enumerate(CMU.keys)}


def _pose(seed=0):
    """A random (3, 15) cmu15 pose with bones of random length."""
    return np.random.default_rng(seed).normal(size=(3, 15))


def _length(Y, a, b):
    return np.linalg.norm(Y[:, J[a]] - Y[:, J[b]])


def _mid(Y, a, b):
    return 0.5 * (Y[:, J[a]] + Y[:, J[b]])


params = st.fixed_dictionaries({k: st.floats(lo, hi) for k, (lo, hi) in
                                DEFINITION_RANGES.items()})


@pytest.mark.parametrize("skeleton", ["cmu15", "humaneva15"])
def test_identity_parameters_give_the_identity(skeleton):
    np.testing.assert_array_equal(definition_map(skeleton), np.eye(15))
    np.testing.assert_array_equal(definition_map(skeleton, **IDENTITY), np.eye(15))


@settings(max_examples=30, deadline=None)
@given(params, st.integers(0, 2**31 - 1))
def test_a_map_sets_the_bone_lengths_it_names(p, seed):
    Y = _pose(seed)
    Z = Y @ definition_map("cmu15", **p).T
    hips_y, hips_z = _mid(Y, "rhip", "lhip"), _mid(Z, "rhip", "lhip")
    np.testing.assert_allclose(hips_z, hips_y, atol=1e-12)       # the hip midpoint stays
    np.testing.assert_allclose(Z[:, J["pelvis"]], Y[:, J["pelvis"]] + p["pelvis_to_hips"]
                               * (hips_y - Y[:, J["pelvis"]]), atol=1e-12)
    checks = [("hip_width", "rhip", "lhip"), ("thigh", "rhip", "rknee"),
              ("thigh", "lhip", "lknee"), ("shin", "lknee", "lankle"),
              ("head", "neck_base", "head"), ("upper_arm", "rshoulder", "relbow"),
              ("forearm", "lelbow", "lwrist")]
    for name, a, b in checks:
        np.testing.assert_allclose(_length(Z, a, b), p[name] * _length(Y, a, b), rtol=1e-10)
    np.testing.assert_allclose(np.linalg.norm(Z[:, J["neck_base"]] - hips_z),
                               p["torso"] * np.linalg.norm(Y[:, J["neck_base"]] - hips_y),
                               rtol=1e-10)
    for s in "rl":   # shoulders spread about the (moved) neck
        np.testing.assert_allclose(_length(Z, f"{s}shoulder", "neck_base"),
                                   p["shoulder_width"] * _length(Y, f"{s}shoulder", "neck_base"),
                                   rtol=1e-10)


@settings(max_examples=20, deadline=None)
@given(params, st.integers(0, 2**31 - 1))
def test_a_map_commutes_with_rotation_translation_and_scale(p, seed):
    rng = np.random.default_rng(seed)
    M = definition_map("cmu15", **p)
    np.testing.assert_allclose(M.sum(axis=1), 1.0, atol=1e-12)
    Q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    t, s = rng.normal(size=(3, 1)), rng.uniform(0.5, 2.0)
    Y = _pose(seed)
    np.testing.assert_allclose((s * Q @ Y + t) @ M.T, s * Q @ (Y @ M.T) + t, atol=1e-10)


def test_humaneva_joint_order_gets_the_same_map():
    """The map follows the joint keys, not the column order."""
    he = get_skeleton("humaneva15")
    order = [he.keys.index(k) for k in CMU.keys]          # cmu15 column -> humaneva15 column
    Y = _pose(3)
    Yh = np.empty_like(Y)
    Yh[:, order] = Y
    p = {"pelvis_to_hips": 0.7, "hip_width": 1.3, "forearm": 1.4, "head": 0.8}
    np.testing.assert_allclose((Yh @ definition_map("humaneva15", **p).T)[:, order],
                               Y @ definition_map("cmu15", **p).T, atol=1e-12)


def test_random_maps_stay_in_their_ranges_and_follow_the_seed():
    M = random_definition_maps(200, seed=1)
    assert M.shape == (200, 15, 15) and M.dtype == np.float64
    np.testing.assert_array_equal(M, random_definition_maps(200, seed=1))
    assert not np.allclose(M, random_definition_maps(200, seed=2))
    Y = _pose(0)
    ratio = np.array([_length(Y @ m.T, "rhip", "lhip") for m in M]) / _length(Y, "rhip", "lhip")
    lo, hi = DEFINITION_RANGES["hip_width"]
    assert lo <= ratio.min() and ratio.max() <= hi and ratio.max() - ratio.min() > 0.6 * (hi - lo)
    only = random_definition_maps(5, seed=0, ranges={"forearm": (1.2, 1.2)})
    np.testing.assert_allclose(only, np.broadcast_to(definition_map(forearm=1.2), only.shape))


def test_jitter_definitions_keeps_the_originals_first():
    poses = np.stack([_pose(i) for i in range(4)]).astype(np.float32)
    out = jitter_definitions(poses, copies=2, seed=0)
    assert out.shape == (12, 3, 15) and out.dtype == np.float32
    np.testing.assert_array_equal(out[:4], poses)
    M = random_definition_maps(8, seed=0)
    expect = np.einsum("njp,ncp->ncj", M, np.concatenate([poses, poses]).astype(np.float64))
    np.testing.assert_allclose(out[4:], expect, rtol=1e-5, atol=1e-6)
    assert jitter_definitions(poses, copies=1, keep_original=False).shape == (4, 3, 15)
    np.testing.assert_array_equal(jitter_definitions(poses, copies=0), poses)


@pytest.mark.parametrize(("call", "message"), [
    (lambda: definition_map("h36m17"), "skeleton 'h36m17' has extra"),
    (lambda: definition_map("cmu15", hips=1.2), "unknown definition parameters \\['hips'\\]"),
    (lambda: definition_map("cmu15", thigh=-1.0), "thigh=-1.0 must be finite and positive"),
    (lambda: definition_map("cmu15", pelvis_to_hips=float("nan")), "must be finite"),
    (lambda: random_definition_maps(0), "n must be a positive integer"),
    (lambda: random_definition_maps(3, ranges={"torso": (1.2, 1.1)}), "range of torso is empty"),
    (lambda: jitter_definitions(np.zeros((2, 3, 17))), "shape \\(N, 3, 15\\)"),
    (lambda: jitter_definitions(np.full((2, 3, 15), np.nan)), "non-finite"),
    (lambda: jitter_definitions(np.zeros((2, 3, 15)), copies=0, keep_original=False),
     "copies must be"),
    (lambda: mirror(np.zeros((2, 3, 15)), "h36m17"), "shape \\(..., 3, 17\\)"),
    (lambda: mirror(np.zeros((2, 3, 15)), "nope"), "unknown skeleton 'nope'"),
])
def test_bad_input_is_named(call, message):
    with pytest.raises(ValueError, match=message):
        call()
