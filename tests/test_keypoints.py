"""Keypoint file readers (COCO JSON, npz, npy, csv) and the mapping onto a skeleton."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sdm_jax.data.keypoints import (
    KeypointWarning,
    arrays_to_keypoints,
    guess_format,
    read_coco,
    read_csv,
    read_keypoints,
    read_npy,
    read_npz,
    to_skeleton,
    weights_from_scores,
)
from sdm_jax.skeletons import get_skeleton

COCO = get_skeleton("coco17")
CMU = get_skeleton("cmu15")


def coco_points(seed=0):
    """(17, 2) plausible-looking distinct pixel positions."""
    rng = np.random.default_rng(seed)
    return 300 + 200 * rng.random((17, 2))


def entry(image_id, xy, v, score=None, category_id=1):
    kps = np.concatenate([xy, np.broadcast_to(v, (17,))[:, None]], axis=1).ravel().tolist()
    e = {"image_id": image_id, "category_id": category_id, "keypoints": kps}
    if score is not None:
        e["score"] = score
    return e


def write(tmp_path, obj, name="det.json"):
    p = tmp_path / name
    p.write_text(json.dumps(obj))
    return p


# -- COCO JSON ------------------------------------------------------------------------------
def test_coco_best_person_and_order(tmp_path):
    a, b, c = coco_points(0), coco_points(1), coco_points(2)
    p = write(tmp_path, [entry(7, a, 0.9, 0.6), entry(3, b, 0.8, 0.9), entry(7, c, 0.7, 0.95)])
    kp = read_coco(p)
    # frames in first-appearance order of image ids; image 7 keeps its best (0.95) person
    np.testing.assert_array_equal(kp.frame_ids, [7, 3])
    np.testing.assert_allclose(kp.xy[0], c)
    np.testing.assert_allclose(kp.xy[1], b)
    np.testing.assert_allclose(kp.scores[0], 0.7)
    np.testing.assert_array_equal(kp.person, [0, 0])
    assert kp.layout == "coco17"


def test_coco_all_people_ranked(tmp_path):
    a, b, c = coco_points(0), coco_points(1), coco_points(2)
    p = write(tmp_path, [entry(7, a, 0.9, 0.6), entry(3, b, 0.8, 0.9), entry(7, c, 0.7, 0.95)])
    kp = read_coco(p, people="all")
    np.testing.assert_array_equal(kp.frame_ids, [7, 7, 3])
    np.testing.assert_array_equal(kp.person, [0, 1, 0])
    np.testing.assert_allclose(kp.xy[1], a)


def test_coco_without_score_uses_mean_confidence(tmp_path):
    a, b = coco_points(0), coco_points(1)
    p = write(tmp_path, [entry(0, a, 0.4), entry(0, b, 0.8)])
    np.testing.assert_allclose(read_coco(p).xy[0], b)


def test_coco_annotation_file_and_visibility_flags(tmp_path):
    a = coco_points(0)
    v = np.full(17, 2.0)
    v[3], v[4] = 0, 1   # not labelled, labelled but occluded
    p = write(tmp_path, {"images": [], "annotations": [entry(5, a, v)]})
    kp = read_coco(p)
    expect = np.ones(17)
    expect[3] = 0
    np.testing.assert_array_equal(kp.scores[0], expect)
    assert np.isnan(kp.xy[0, 3]).all() and np.isfinite(kp.xy[0, 4]).all()


def test_coco_other_categories_dropped_with_warning(tmp_path):
    p = write(tmp_path, [entry(0, coco_points(0), 0.9, 0.9, category_id=2),
                         entry(1, coco_points(1), 0.9, 0.9)])
    with pytest.warns(KeypointWarning, match="category_id"):
        kp = read_coco(p)
    np.testing.assert_array_equal(kp.frame_ids, [1])


@pytest.mark.parametrize("text, match", [
    ('[{"image_id": 0, "keypoints": [1, 2, 3]', "malformed JSON at line 1"),
    ('{"image_id": 0}', "expected a JSON list"),
    ('[1, 2]', "entry 0: expected an object"),
    ('[{"keypoints": []}]', "missing 'image_id'"),
    ('[{"image_id": 0, "keypoints": ' + json.dumps([1.0] * 50) + '}]',
     "expected 17 keypoints as 51 numbers"),
    ('[{"image_id": 0, "keypoints": ' + json.dumps([1.0] * 399) + '}]', "WholeBody"),
    ('[{"image_id": 0, "keypoints": ' + json.dumps(["a"] * 51) + '}]', "must all be numbers"),
    ('[{"image_id": [0], "keypoints": ' + json.dumps([1.0] * 51) + '}]', "image_id must be"),
    ('[{"image_id": 0, "score": "x", "keypoints": ' + json.dumps([1.0] * 51) + '}]',
     "'score' must be a number"),
    ('[{"image_id": 0, "keypoints": ' + json.dumps([1.0, 1.0, -1.0] * 17) + '}]',
     "finite and >= 0"),
    ('[]', "no person keypoint detections"),
])
def test_coco_malformed(tmp_path, text, match):
    p = tmp_path / "bad.json"
    p.write_text(text)
    with pytest.raises(ValueError, match=match):
        read_coco(p)


def test_coco_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError):
        read_coco(tmp_path / "nope.json")


def test_coco_binary_file(tmp_path):
    p = tmp_path / "bin.json"
    p.write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(ValueError, match="UTF-8"):
        read_coco(p)


def test_coco_all_zero_detection_skipped(tmp_path):
    p = write(tmp_path, [entry(0, np.zeros((17, 2)), 0.0, 0.9), entry(1, coco_points(1), 0.9)])
    with pytest.warns(KeypointWarning, match=r"entry 0 \(image_id 0\) skipped: all keypoints "
                                             "are zero"):
        kp = read_coco(p)
    np.testing.assert_array_equal(kp.frame_ids, [1])
    only = write(tmp_path, [entry(0, np.zeros((17, 2)), 0.0)], "zero.json")
    with pytest.warns(KeypointWarning), pytest.raises(ValueError, match="all keypoints zero"):
        read_coco(only)


def test_coco_nan_coordinates_become_missing(tmp_path):
    xy = coco_points(0)
    xy[9] = np.nan
    p = tmp_path / "nan.json"
    p.write_text(json.dumps([entry(0, xy, 0.9)]))   # Python's json writes NaN literals
    with pytest.warns(KeypointWarning, match=r"keypoint\(s\) \[9\] have non-finite"):
        kp = read_coco(p)
    assert kp.scores[0, 9] == 0 and kp.scores[0, 8] == pytest.approx(0.9)


# -- mapping --------------------------------------------------------------------------------
def test_to_skeleton_synthesised_joints_and_threshold(tmp_path):
    xy = coco_points(3)
    v = np.linspace(0.35, 0.95, 17)
    v[COCO.index("left_eye")] = 0.1          # below min_score: excluded from the head
    v[COCO.index("left_wrist")] = 0.2        # below min_score: missing
    frames = to_skeleton(read_coco(write(tmp_path, [entry(0, xy, v)])), "cmu15", min_score=0.3)
    x, w = frames.x2d[0], frames.weights[0]
    lh, rh = COCO.index("left_hip"), COCO.index("right_hip")
    ls, rs = COCO.index("left_shoulder"), COCO.index("right_shoulder")
    np.testing.assert_allclose(x[:, CMU.index("Pelvis")], (xy[lh] + xy[rh]) / 2)
    assert w[CMU.index("Pelvis")] == pytest.approx(min(v[lh], v[rh]))
    np.testing.assert_allclose(x[:, CMU.index("Neck")], (xy[ls] + xy[rs]) / 2)
    face = [COCO.index(n) for n in ("nose", "right_eye", "left_ear", "right_ear")]
    np.testing.assert_allclose(x[:, CMU.index("Head")], xy[face].mean(axis=0))
    assert w[CMU.index("Head")] == pytest.approx(v[face].min())
    assert w[CMU.index("LWrist")] == 0
    np.testing.assert_allclose(x[:, CMU.index("RKnee")], xy[COCO.index("right_knee")])
    assert w[CMU.index("RKnee")] == pytest.approx(v[COCO.index("right_knee")])
    # the missing wrist holds a finite filler: the weighted centroid
    np.testing.assert_allclose(x[:, CMU.index("LWrist")], (x * w).sum(axis=1) / w.sum())


def test_to_skeleton_skips_frames_with_few_joints(tmp_path):
    xy = coco_points(4)
    v = np.zeros(17)
    v[[COCO.index("left_knee"), COCO.index("left_ankle")]] = 0.9   # only 2 cmu15 joints
    p = write(tmp_path, [entry(10, xy, v), entry(11, xy, 0.9)])
    with pytest.warns(KeypointWarning, match=r"frame 0 \(id 10\) skipped: only 2 joint"):
        frames = to_skeleton(read_coco(p), "cmu15")
    np.testing.assert_array_equal(frames.frame_ids, [11])
    assert frames.skipped[0][0] == 10
    one = write(tmp_path, [entry(10, xy, v)], "one.json")
    with pytest.warns(KeypointWarning), pytest.raises(ValueError, match="no frame can be lifted"):
        to_skeleton(read_coco(one), "cmu15")


def test_to_skeleton_coincident_joints_skipped():
    xy = np.full((2, 15, 2), 100.0)
    xy[1] = np.random.default_rng(0).random((15, 2))
    with pytest.warns(KeypointWarning, match="same point"):
        frames = to_skeleton(arrays_to_keypoints(xy, num_joints=15), "cmu15")
    np.testing.assert_array_equal(frames.frame_ids, [1])


def test_weights_from_scores():
    s = np.array([0.0, 0.1, 0.3, 0.31, 2.0])
    np.testing.assert_array_equal(weights_from_scores(s, 0.3), [0, 0, 0.3, 0.31, 2.0])
    np.testing.assert_array_equal(weights_from_scores(s, 0.0), s)
    with pytest.raises(ValueError, match="min_score"):
        weights_from_scores(s, -1)


# -- arrays ---------------------------------------------------------------------------------
@settings(max_examples=25, deadline=None)
@given(F=st.integers(1, 4), P=st.sampled_from([15, 17]), seed=st.integers(0, 100))
def test_array_layouts_agree(F, P, seed):
    fpc = np.random.default_rng(seed).random((F, P, 2)) * 500
    a = arrays_to_keypoints(fpc, num_joints=15)
    b = arrays_to_keypoints(np.swapaxes(fpc, 1, 2), num_joints=15)
    np.testing.assert_array_equal(a.xy, fpc)
    np.testing.assert_array_equal(b.xy, fpc)
    np.testing.assert_array_equal(a.scores, 1.0)
    assert a.layout == ("coco17" if P == 17 else None)


def test_array_nan_is_missing_and_inf_rejected():
    xy = np.random.default_rng(0).random((2, 15, 2))
    xy[1, 4, 0] = np.nan
    kp = arrays_to_keypoints(xy, num_joints=15)
    assert kp.scores[1, 4] == 0 and kp.scores[1, 3] == 1
    xy[0, 2, 1] = np.inf
    with pytest.raises(ValueError, match="infinite coordinate at frame 0, joint 2"):
        arrays_to_keypoints(xy, num_joints=15)


@pytest.mark.parametrize("shape", [(3, 15), (2, 15, 4), (2, 14, 2), (0, 15, 2)])
def test_array_bad_shapes(shape):
    with pytest.raises(ValueError, match="shape|joints|no frames"):
        arrays_to_keypoints(np.ones(shape), num_joints=15)


def test_npz_with_scores_and_ids(tmp_path):
    rng = np.random.default_rng(1)
    xy, sc = rng.random((3, 15, 2)), rng.random((3, 15))
    p = tmp_path / "kp.npz"
    np.savez(p, keypoints=xy, scores=sc, frame_ids=np.array([10, 20, 30]))
    kp = read_npz(p, num_joints=15)
    np.testing.assert_array_equal(kp.xy, xy)
    np.testing.assert_array_equal(kp.scores, sc)
    np.testing.assert_array_equal(kp.frame_ids, [10, 20, 30])
    # a lone array under any key, in the package layout
    q = tmp_path / "one.npz"
    np.savez(q, whatever=np.swapaxes(xy, 1, 2))
    np.testing.assert_array_equal(read_keypoints(q, num_joints=15).xy, xy)


def test_npz_third_column_is_confidence(tmp_path):
    a = np.random.default_rng(2).random((2, 17, 3))
    p = tmp_path / "kp3.npy"
    np.save(p, a)
    kp = read_npy(p, num_joints=15)
    np.testing.assert_array_equal(kp.scores, a[..., 2])
    assert kp.layout == "coco17"


def test_npz_pickled_refused(tmp_path):
    p = tmp_path / "pickled.npz"
    np.savez(p, keypoints=np.array([{"a": 1}], dtype=object))
    with pytest.raises(ValueError, match="pickle"):
        read_npz(p, num_joints=15)
    q = tmp_path / "pickled.npy"
    np.save(q, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(ValueError, match="pickle"):
        read_npy(q, num_joints=15)


def test_npz_corrupt_and_missing_keys(tmp_path):
    p = tmp_path / "broken.npz"
    p.write_bytes(b"PK\x03\x04 not really a zip")
    with pytest.raises(ValueError, match="corrupt or truncated"):
        read_npz(p)
    q = tmp_path / "two.npz"
    np.savez(q, a=np.ones((2, 15, 2)), b=np.ones(3))
    with pytest.raises(ValueError, match="no keypoint array"):
        read_npz(q)


def test_csv_with_header_ids_and_scores(tmp_path):
    rng = np.random.default_rng(3)
    xy, sc = rng.random((2, 15, 2)) * 100, rng.random((2, 15))
    header = ["frame"] + [f"{n}_{c}" for n in CMU.joint_names for c in ("x", "y", "score")]
    rows = [",".join(header)]
    for f, name in enumerate(["img_a", "img_b"]):
        vals = np.concatenate([xy[f], sc[f][:, None]], axis=1).ravel()
        rows.append(name + "," + ",".join(repr(float(v)) for v in vals))
    p = tmp_path / "kp.csv"
    p.write_text("\n".join(rows) + "\n")
    kp = read_csv(p, num_joints=15)
    np.testing.assert_allclose(kp.xy, xy)
    np.testing.assert_allclose(kp.scores, sc)
    np.testing.assert_array_equal(kp.frame_ids, ["img_a", "img_b"])


def test_csv_plain_xy_with_empty_field(tmp_path):
    xy = np.arange(2 * 17 * 2, dtype=float).reshape(2, 17, 2)
    lines = [",".join(str(float(v)) for v in row) for row in xy.reshape(2, -1)]
    lines[1] = "," + lines[1].split(",", 1)[1]      # first x of frame 1 empty -> missing
    p = tmp_path / "plain.csv"
    p.write_text("\n".join(lines))
    kp = read_csv(p, num_joints=15)
    assert kp.layout == "coco17" and kp.xy.shape == (2, 17, 2)
    assert kp.scores[1, 0] == 0 and kp.scores[0, 0] == 1
    np.testing.assert_array_equal(kp.frame_ids, [0, 1])


@pytest.mark.parametrize("text, match", [
    ("", "empty CSV"),
    ("frame,x,y\n", "no data rows"),
    ("1,2,3\n", "value columns"),
    ("1,2\n1,2,3,4\n", "different numbers of columns"),
    (",".join(["1"] * 30) + "\n" + ",".join(["1"] * 29 + ["x"]) + "\n", "non-numeric"),
])
def test_csv_malformed(tmp_path, text, match):
    p = tmp_path / "bad.csv"
    p.write_text(text)
    with pytest.raises(ValueError, match=match):
        read_csv(p, num_joints=15)


def test_guess_format(tmp_path):
    assert [guess_format(n) for n in ("a.json", "b.NPZ", "c.npy", "d.csv")] == [
        "coco", "npz", "npy", "csv"]
    with pytest.raises(ValueError, match="cannot tell the format"):
        guess_format("a.txt")

