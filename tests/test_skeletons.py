import json
import re

import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from sdm_jax.skeletons import (
    SKELETONS,
    bone_lengths,
    bone_matrix,
    bone_proportions,
    convert,
    correspondence,
    from_coco17,
    get_skeleton,
    mirrored_bones,
)

BODY = ("h36m17", "humaneva15", "cmu15")


def test_registry_and_unknown_name():
    assert set(SKELETONS) == {"h36m17", "humaneva15", "cmu15", "coco17"}
    assert get_skeleton(get_skeleton("cmu15")) is get_skeleton("cmu15")
    with pytest.raises(ValueError, match="known skeletons.*cmu15"):
        get_skeleton("h36m32")


@pytest.mark.parametrize("name", sorted(SKELETONS))
def test_tree_sides_limbs(name):
    s = get_skeleton(name)
    P = s.num_joints
    for j in range(P):  # every joint reaches the root without a cycle
        seen, k = set(), j
        while k != -1:
            assert k not in seen
            seen.add(k)
            k = s.parents[k]
    for a, b in s.limbs:
        assert 0 <= a < P and 0 <= b < P and a != b
    for n, side in zip(s.joint_names, s.sides, strict=True):
        expect = ("L" if re.match(r"^(L[A-Z]|left_)", n) else
                  "R" if re.match(r"^(R[A-Z]|right_)", n) else "C")
        assert side == expect, (name, n)
    perm = s.mirror_permutation()
    assert sorted(perm) == list(range(P)) and np.all(perm[perm] == np.arange(P))
    assert all(s.sides[perm[j]] == {"L": "R", "R": "L", "C": "C"}[s.sides[j]] for j in range(P))


def test_orders_named_in_the_brief():
    assert get_skeleton("cmu15").joint_names == (
        "Pelvis", "RHip", "RKnee", "RAnkle", "LHip", "LKnee", "LAnkle", "Neck", "Head",
        "RShoulder", "RElbow", "RWrist", "LShoulder", "LElbow", "LWrist")
    assert get_skeleton("h36m17").joint_names[:4] == ("Hip", "RHip", "RKnee", "RFoot")
    assert get_skeleton("humaneva15").parents == (-1, 0, 1, 2, 3, 1, 5, 6, 0, 8, 9, 0, 11, 12, 1)
    assert get_skeleton("coco17").joint_names[0] == "nose"
    assert get_skeleton("coco17").joint_names[16] == "right_ankle"


def test_matches_shared_joint_files(shared_dir):
    h = json.loads((shared_dir / "data/h36m/joints.json").read_text())["h36m17"]
    s = get_skeleton("h36m17")
    assert list(s.joint_names) == h["names"] and list(s.parents) == h["parents"]
    assert list(s.sides) == h["side"]
    c = json.loads((shared_dir / "data/cmu/joints.json").read_text())["cmu15"]
    s = get_skeleton("cmu15")
    assert list(s.joint_names) == c["names"] and list(s.parents) == c["parents"]
    assert list(s.sides) == c["side"]


def test_convert_roundtrip_and_names():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(4, 3, 15))
    y = convert(convert(x, "humaneva15", "cmu15"), "cmu15", "humaneva15")
    np.testing.assert_array_equal(x, y)
    he, cm = get_skeleton("humaneva15"), get_skeleton("cmu15")
    z = convert(x, "humaneva15", "cmu15")
    for j, n in enumerate(cm.joint_names):
        src = {"Neck": "Thorax"}.get(n, n)
        np.testing.assert_array_equal(z[:, :, j], x[:, :, he.index(src)])
    h = rng.normal(size=(2, 17))
    c = convert(h, "h36m17", "cmu15")
    assert c.shape == (2, 15)
    assert c[0, 7] == h[0, get_skeleton("h36m17").index("Thorax")]
    assert c[0, 8] == h[0, get_skeleton("h36m17").index("Head")]


def test_convert_errors():
    with pytest.raises(ValueError, match=r"no counterpart for \['Spine', 'Neck/Nose'\]"):
        convert(np.zeros((3, 15)), "cmu15", "h36m17")
    with pytest.raises(ValueError, match=r"\(\.\.\., C, 15\)"):
        convert(np.zeros((3, 17)), "cmu15", "humaneva15")
    with pytest.raises(ValueError, match="unknown skeleton"):
        correspondence("cmu15", "nope")


@settings(max_examples=15, deadline=None)
@given(lead=st.lists(st.integers(1, 3), min_size=0, max_size=2), C=st.sampled_from([2, 3]),
       pair=st.sampled_from([("h36m17", "cmu15"), ("humaneva15", "cmu15"),
                             ("cmu15", "humaneva15"), ("h36m17", "humaneva15")]))
def test_convert_shapes_any_leading_dims(lead, C, pair):
    src, dst = pair
    x = np.arange(np.prod(lead, dtype=int) * C * get_skeleton(src).num_joints, dtype=float)
    x = x.reshape(*lead, C, get_skeleton(src).num_joints)
    y = convert(jnp.asarray(x), src, dst)
    assert isinstance(y, jnp.ndarray)
    assert y.shape == (*lead, C, get_skeleton(dst).num_joints)
    np.testing.assert_array_equal(np.asarray(y), x[..., correspondence(src, dst)])


def _coco_frame():
    kp = np.arange(34, dtype=float).reshape(1, 17, 2) * 3.0
    sc = np.linspace(0.2, 0.9, 17)[None]
    return kp, sc


def test_from_coco17_synthesised_joints():
    kp, sc = _coco_frame()
    x, w = from_coco17(kp, sc, "cmu15")
    assert x.shape == (1, 2, 15) and w.shape == (1, 15)
    cm = get_skeleton("cmu15")
    np.testing.assert_allclose(x[0, :, cm.index("Pelvis")], (kp[0, 11] + kp[0, 12]) / 2)
    assert w[0, cm.index("Pelvis")] == min(sc[0, 11], sc[0, 12])
    np.testing.assert_allclose(x[0, :, cm.index("Neck")], (kp[0, 5] + kp[0, 6]) / 2)
    assert w[0, cm.index("Neck")] == min(sc[0, 5], sc[0, 6])
    np.testing.assert_allclose(x[0, :, cm.index("Head")], kp[0, :5].mean(axis=0))
    assert w[0, cm.index("Head")] == sc[0, :5].min()
    np.testing.assert_array_equal(x[0, :, cm.index("LWrist")], kp[0, 9])
    assert w[0, cm.index("RAnkle")] == sc[0, 16]


def test_from_coco17_missing_points():
    kp, sc = _coco_frame()
    kp[0, [0, 1, 2]] = np.nan   # nose and eyes missing: NaN is fine where the score is 0
    sc[0, [0, 1, 2]] = 0.0
    sc[0, 12] = 0.0            # right hip missing
    x, w = from_coco17(kp, sc, "h36m17")
    h = get_skeleton("h36m17")
    assert np.all(np.isfinite(x))
    np.testing.assert_allclose(x[0, :, h.index("Head")], kp[0, 3:5].mean(axis=0))
    assert w[0, h.index("Head")] == sc[0, 3:5].min()
    assert w[0, h.index("Neck/Nose")] == 0.0
    assert w[0, h.index("Hip")] == 0.0 and w[0, h.index("RHip")] == 0.0
    assert w[0, h.index("Spine")] == 0.0      # no COCO source at all
    sc[0, :5] = 0.0
    _, w = from_coco17(np.nan_to_num(kp), sc, "humaneva15")
    assert w[0, get_skeleton("humaneva15").index("Head")] == 0.0


def test_from_coco17_bad_input():
    kp, sc = _coco_frame()
    bad = kp.copy()
    bad[0, 4, 0] = np.nan
    with pytest.raises(ValueError, match="frame 0, joint 4 .right_ear."):
        from_coco17(bad, sc, "cmu15")
    with pytest.raises(ValueError, match=">= 0"):
        from_coco17(kp, -sc, "cmu15")
    with pytest.raises(ValueError, match=r"\(F, 17, 2\)"):
        from_coco17(kp[:, :15], sc[:, :15], "cmu15")
    with pytest.raises(ValueError, match="scores must have shape"):
        from_coco17(kp, sc[:, :3], "cmu15")
    with pytest.raises(ValueError, match="body skeleton"):
        from_coco17(kp, sc, "coco17")


# -- bones ------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", sorted(SKELETONS))
def test_bone_matrix_and_mirror(name):
    sk = get_skeleton(name)
    D = bone_matrix(name)
    assert D.shape == (sk.num_joints, sk.num_joints - 1)
    np.testing.assert_array_equal(D.sum(axis=0), 0.0)      # each column: child minus parent
    m = mirrored_bones(name)
    np.testing.assert_array_equal(m[m], np.arange(m.size))   # an involution
    # a mirrored bone joins the mirrored joints
    perm, kids = sk.mirror_permutation(), [j for j, p in enumerate(sk.parents) if p >= 0]
    for b, j in enumerate(kids):
        assert kids[m[b]] == perm[j] or m[b] == b


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 10_000), scale=st.floats(0.01, 100.0))
def test_bone_proportions_ignore_scale_rotation_and_translation(seed, scale):
    rng = np.random.default_rng(seed)
    Y = rng.normal(size=(5, 3, 17))
    Q = Rotation.random(random_state=rng).as_matrix()
    moved = scale * np.einsum("ij,fjp->fip", Q, Y) + rng.normal(size=(1, 3, 1))
    for sym in (True, False):
        a = bone_proportions(Y, "h36m17", symmetric=sym)
        np.testing.assert_allclose(bone_proportions(moved, "h36m17", symmetric=sym), a,
                                   rtol=1e-9)
        np.testing.assert_allclose(a.sum(), 1.0)
    a = bone_proportions(Y, "h36m17")
    np.testing.assert_allclose(a, a[mirrored_bones("h36m17")])


def test_bone_lengths_and_proportions_of_a_known_pose():
    Y = np.zeros((3, 15))
    sk = get_skeleton("cmu15")
    for j, p in enumerate(sk.parents):       # every bone of length j + 1, along x
        if p >= 0:
            Y[:, j] = Y[:, p] + [j + 1.0, 0.0, 0.0] if p < j else Y[:, j]
    L = bone_lengths(Y, "cmu15")
    kids = [j for j, p in enumerate(sk.parents) if p >= 0]
    np.testing.assert_allclose(L, np.array(kids) + 1.0)
    np.testing.assert_allclose(bone_proportions(Y, "cmu15", symmetric=False), L / L.sum())
    # frames without finite bones are left out; none at all is refused
    two = np.stack([Y, np.full_like(Y, np.nan)])
    np.testing.assert_allclose(bone_proportions(two, "cmu15", symmetric=False), L / L.sum())
    with pytest.raises(ValueError, match="no frame with finite"):
        bone_proportions(np.zeros((2, 3, 15)), "cmu15")
    with pytest.raises(ValueError, match=r"\(F, 3, 15\)"):
        bone_lengths(np.zeros((2, 15, 3)), "cmu15")
