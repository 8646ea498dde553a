"""``sdm lift`` / ``sdm show`` through their own parser (the CLI owner wires them into ``sdm``)."""

from __future__ import annotations

import argparse
import json
from importlib import resources

import numpy as np
import pytest

from sdm_jax import Dictionary, io, lift
from sdm_jax._cli_lift import _parse_frames, add_lift_parser, add_show_parser
from sdm_jax.skeletons import from_coco17, get_skeleton

MAX_ITER = "40"   # every lift here uses the same solver config: one compiled program
COCO, CMU = get_skeleton("coco17"), get_skeleton("cmu15")


def parse(argv):
    parser = argparse.ArgumentParser(prog="sdm")
    sub = parser.add_subparsers(dest="command", required=True)
    add_lift_parser(sub)
    add_show_parser(sub)
    return parser.parse_args(argv)


def run(argv):
    args = parse(argv)
    return args.func(args)


@pytest.fixture(scope="module")
def coco_keypoints():
    """(3, 17, 2) COCO keypoints from the shipped example (face points at the CMU head)."""
    with resources.as_file(resources.files("sdm_jax") / "assets" /
                           "example_cmu_walking.npz") as p, np.load(p) as f:
        x = f["x2d"][[0, 40, 80]].astype(np.float64)
    src = {"nose": "head", "leye": "head", "reye": "head", "lear": "head", "rear": "head"}
    idx = [CMU.keys.index(src.get(k, k)) for k in COCO.keys]
    return np.swapaxes(x[:, :, idx], 1, 2)


@pytest.fixture(scope="module")
def coco_file(tmp_path_factory, coco_keypoints):
    rng = np.random.default_rng(0)
    scores = rng.uniform(0.5, 1.0, size=(3, 17))
    scores[1, COCO.index("left_wrist")] = 0.1         # below --min-score: missing
    entries = []
    for f in range(3):
        kps = np.concatenate([coco_keypoints[f], scores[f][:, None]], axis=1)
        entries.append({"image_id": 100 + f, "category_id": 1, "keypoints": kps.ravel().tolist(),
                        "score": 0.9})
        # a second, lower-score person in each image
        entries.append({"image_id": 100 + f, "category_id": 1,
                        "keypoints": (kps * [0.5, 0.5, 1]).ravel().tolist(), "score": 0.4})
    few = np.zeros((17, 3))
    few[[COCO.index("left_knee"), COCO.index("left_ankle")]] = [[10, 10, 0.9], [10, 60, 0.9]]
    entries.append({"image_id": 999, "category_id": 1, "keypoints": few.ravel().tolist(),
                    "score": 0.8})
    path = tmp_path_factory.mktemp("coco") / "det.json"
    path.write_text(json.dumps(entries))
    return path, scores


@pytest.fixture(scope="module")
def lifted(coco_file, tmp_path_factory):
    path, _ = coco_file
    out = tmp_path_factory.mktemp("out")
    rc = run(["lift", str(path), "--out", str(out / "poses.npz"), "--plot",
              str(out / "fig.png"), "--max-iter", MAX_ITER, "--quiet"])
    assert rc == 0
    return io.load(out / "poses.npz"), out


def test_lift_warns_on_stderr_which_frame_and_why(coco_file, tmp_path, capsys):
    path, _ = coco_file
    run(["lift", str(path), "--out", str(tmp_path / "o.json"), "--max-iter", MAX_ITER, "--quiet"])
    err = capsys.readouterr().err
    assert "sdm lift: warning:" in err
    assert "frame 3 (id 999) skipped: only 2 joint(s) of cmu15 with score >= 0.3" in err


def test_lift_output_file(lifted):
    poses, out = lifted
    assert poses.pose3d.shape == (3, 15, 3) and poses.rotation.shape == (3, 3, 3)
    np.testing.assert_array_equal(poses.frame_ids, [100, 101, 102])
    np.testing.assert_array_equal(poses.joint_names, CMU.joint_names)
    assert poses.metadata["skipped"][0][0] == 999
    assert poses.weights[1, CMU.index("LWrist")] == 0
    for Q in poses.rotation:
        np.testing.assert_allclose(Q @ Q.T, np.eye(3), atol=1e-5)
        assert np.linalg.det(Q) == pytest.approx(1.0, abs=1e-5)
    assert (out / "fig.png").stat().st_size > 10_000


def test_lift_matches_library_call(lifted, coco_file, coco_keypoints):
    """The CLI's numbers equal lift() on from_coco17 of the thresholded scores."""
    poses, _ = lifted
    _, scores = coco_file
    w_in = np.where(scores >= 0.3, scores, 0.0)
    x2d, w = from_coco17(coco_keypoints, w_in, "cmu15")
    # the file's fillers for missing joints are irrelevant to the solver (weight 0)
    np.testing.assert_allclose(poses.weights, w)
    res = lift(poses.x2d_fcp, Dictionary.default("sdm"), alpha=0.1, beta=10.0, weights=w,
               init="multistart", max_iter=int(MAX_ITER))
    np.testing.assert_allclose(poses.pose3d_fcp, res.pose3d_camera, rtol=1e-5, atol=1e-3)
    valid = np.broadcast_to(w[:, None] > 0, x2d.shape)
    np.testing.assert_allclose(poses.x2d_fcp[valid], x2d[valid])


def test_lift_residual_is_the_fit(lifted):
    poses, _ = lifted
    r, _ = io.reprojection(poses.x2d_fcp, poses.pose3d_fcp, poses.weights)
    np.testing.assert_allclose(poses.residual, r, rtol=1e-6)
    # a converged fit reprojects to within a few percent of the body's 2D height
    height = np.ptp(poses.x2d[..., 1], axis=1)
    assert np.all(poses.residual < 0.1 * height)


def test_lift_all_people_json(coco_file, tmp_path):
    path, _ = coco_file
    out = tmp_path / "all.json"
    run(["lift", str(path), "--people", "all", "--out", str(out), "--max-iter", MAX_ITER,
         "--quiet"])
    doc = json.loads(out.read_text())
    assert doc["frame_ids"] == [100, 100, 101, 101, 102, 102]
    assert doc["person"] == [0, 1, 0, 1, 0, 1]
    assert np.shape(doc["pose3d"]) == (6, 15, 3)
    assert io.load(out).num_frames == 6


def test_lift_npz_input_in_skeleton_order(tmp_path):
    with resources.as_file(resources.files("sdm_jax") / "assets" /
                           "example_cmu_walking.npz") as p, np.load(p) as f:
        x = f["x2d"][:2].astype(np.float64)         # (2, 2, 15) package layout, cmu15
    src = tmp_path / "x.npz"
    np.savez(src, x2d=x)
    run(["lift", str(src), "--out", str(tmp_path / "o.npz"), "--max-iter", MAX_ITER, "--quiet"])
    poses = io.load(tmp_path / "o.npz")
    np.testing.assert_allclose(poses.x2d_fcp, x)
    np.testing.assert_array_equal(poses.weights, 1.0)


def test_show_png_and_gif(lifted, tmp_path, capsys):
    _, out = lifted
    assert run(["show", str(out / "poses.npz"), "--out", str(tmp_path / "s.png"),
                "--frames", "0,2"]) == 0
    assert (tmp_path / "s.png").stat().st_size > 5_000
    pytest.importorskip("PIL")
    from PIL import Image

    run(["show", str(out / "poses.npz"), "--out", str(tmp_path / "s.gif"), "--frames", "1:"])
    with Image.open(tmp_path / "s.gif") as im:
        assert im.n_frames == 2
    assert "wrote" in capsys.readouterr().out


@pytest.mark.parametrize("extra, match", [
    (["--out", "x.txt"], "--out must end in .npz or .json"),
    (["--plot", "x.bmpx"], "--plot must end in one of"),
])
def test_lift_bad_options_fail_before_lifting(coco_file, tmp_path, extra, match):
    path, _ = coco_file
    with pytest.raises(ValueError, match=match):
        run(["lift", str(path), *extra])


def test_lift_bad_input_files(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text('[{"image_id": 1, "keypoints": [1, 2, 0.5]}]')
    with pytest.raises(ValueError, match="expected 17 keypoints"):
        run(["lift", str(bad), "--out", str(tmp_path / "o.npz")])
    with pytest.raises(ValueError, match="cannot tell the format"):
        run(["lift", str(tmp_path / "x.txt")])
    with pytest.raises(FileNotFoundError):
        run(["lift", str(tmp_path / "missing.json")])
    arr = tmp_path / "wrong.npy"
    np.save(arr, np.ones((2, 12, 2)))
    with pytest.raises(ValueError, match="12 joints per frame"):
        run(["lift", str(arr)])


def test_joint_order_option(tmp_path):
    arr = tmp_path / "k.npy"
    np.save(arr, np.random.default_rng(0).random((2, 15, 2)))
    with pytest.raises(ValueError, match="--joint-order coco17: the input has 15 joints"):
        run(["lift", str(arr), "--joint-order", "coco17"])
    arr17 = tmp_path / "k17.npy"
    np.save(arr17, np.random.default_rng(0).random((2, 17, 2)))
    with pytest.raises(ValueError, match="--joint-order dictionary: the input has 17 joints"):
        run(["lift", str(arr17), "--joint-order", "dictionary"])


def test_parse_frames():
    np.testing.assert_array_equal(_parse_frames("0,2,-1", 5), [0, 2, 4])
    np.testing.assert_array_equal(_parse_frames("1:5:2", 5), [1, 3])
    assert _parse_frames(None, 5) is None
    for bad in ("7", "a,b", "3:3"):
        with pytest.raises(ValueError, match="--frames"):
            _parse_frames(bad, 5)
