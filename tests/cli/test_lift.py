"""``sdm lift`` for each input format (COCO JSON, npz, npy, csv) through the console script, and
its refusals of bad input (in process: they fail before anything is lifted)."""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest

from sdm_jax import Dictionary, io
from sdm_jax.cli import lift as cli_lift
from sdm_jax.cli import main
from sdm_jax.metrics import pa_mpjpe
from sdm_jax.skeletons import bone_lengths, get_skeleton, mirrored_bones

from .conftest import FRAMES

COCO, CMU = get_skeleton("coco17"), get_skeleton("cmu15")
SHIPPED = Dictionary.default("sdm").hyperparameters


def pa_mm(poses, gt) -> float:
    return float(np.mean(np.asarray(pa_mpjpe(poses.pose3d_fcp, gt))))


def check_poses(poses, F):
    assert poses.pose3d.shape == (F, 15, 3) and poses.rotation.shape == (F, 3, 3)
    np.testing.assert_array_equal(poses.joint_names, CMU.joint_names)
    for Q in poses.rotation:
        np.testing.assert_allclose(Q @ Q.T, np.eye(3), atol=1e-5)
    # the recorded weights are the shipped dictionary's (the defaults)
    assert (poses.alpha, poses.beta) == (SHIPPED["alpha"], SHIPPED["beta"])
    # a converged fit reprojects to within a few percent of the body's 2D height
    height = np.ptp(poses.x2d[..., 1], axis=1)
    assert np.all(poses.residual < 0.05 * height)


# -- inputs made from the shipped example ----------------------------------------------------
@pytest.fixture(scope="module")
def coco_file(tmp_path_factory, example):
    """Three images of COCO-17 keypoints from the example (face points at the CMU head), a
    second, lower-score person in each, and an image with two usable joints only."""
    x2d, _ = example
    src = {"nose": "head", "leye": "head", "reye": "head", "lear": "head", "rear": "head"}
    kp = np.swapaxes(x2d[:3][:, :, [CMU.keys.index(src.get(k, k)) for k in COCO.keys]], 1, 2)
    scores = np.random.default_rng(0).uniform(0.5, 1.0, size=(3, 17))
    scores[1, COCO.index("left_wrist")] = 0.1              # below --min-score: missing
    entries = []
    for f in range(3):
        k = np.concatenate([kp[f], scores[f][:, None]], axis=1)
        entries.append({"image_id": 100 + f, "category_id": 1, "keypoints": k.ravel().tolist(),
                        "score": 0.9})
        entries.append({"image_id": 100 + f, "category_id": 1,
                        "keypoints": (k * [0.5, 0.5, 1]).ravel().tolist(), "score": 0.4})
    few = np.zeros((17, 3))
    few[[COCO.index("left_knee"), COCO.index("left_ankle")]] = [[10, 10, 0.9], [10, 60, 0.9]]
    entries.append({"image_id": 999, "category_id": 1, "keypoints": few.ravel().tolist(),
                    "score": 0.8})
    path = tmp_path_factory.mktemp("coco") / "det.json"
    path.write_text(json.dumps(entries))
    return path


@pytest.fixture(scope="module")
def array_inputs(tmp_path_factory, example):
    """The same FRAMES frames as .npz (package layout), .npy (F, P, 3) with confidences, and
    .csv with a frame-id column; the npy marks one joint of frame 2 missing (score 0.1)."""
    x2d, _ = example
    d = tmp_path_factory.mktemp("arrays")
    np.savez(d / "x.npz", x2d=x2d)
    conf = np.ones((FRAMES, 15))
    conf[2, CMU.index("LWrist")] = 0.1
    np.save(d / "x.npy", np.concatenate([np.swapaxes(x2d, 1, 2), conf[..., None]], axis=2))
    rows = ["frame," + ",".join(f"x{j},y{j}" for j in range(15))]
    rows += [f"{1000 + f}," + ",".join(repr(float(v)) for v in np.swapaxes(x2d[f], 0, 1).ravel())
             for f in range(FRAMES)]
    (d / "x.csv").write_text("\n".join(rows) + "\n")
    return d


# -- the console script ------------------------------------------------------------------------
def test_lift_coco_json(sdm, coco_file, tmp_path, example):
    out, fig = tmp_path / "poses.npz", tmp_path / "fig.png"
    proc = sdm("lift", coco_file, "--out", out, "--plot", fig)
    assert "frame 3 (id 999) skipped: only 2 joint(s) of cmu15 with score >= 0.3" in proc.stderr
    assert f"wrote {out}" in proc.stdout and f"wrote {fig}" in proc.stdout
    poses = io.load(out)
    check_poses(poses, 3)
    np.testing.assert_array_equal(poses.frame_ids, [100, 101, 102])
    assert poses.metadata["skipped"][0][0] == 999
    assert poses.weights[1, CMU.index("LWrist")] == 0
    # pelvis and neck come from COCO's hips and shoulders, not the mocap joints: a looser bound
    assert pa_mm(poses, example[1][:3]) < 80.0
    assert fig.stat().st_size > 10_000


@pytest.fixture(scope="module")
def npz_lifted(sdm, array_inputs):
    """``sdm lift x.npz --out poses.json`` (default settings)."""
    out = array_inputs / "poses.json"
    sdm("lift", array_inputs / "x.npz", "--out", out)
    return out


def test_lift_npz_to_json(npz_lifted, example):
    out = npz_lifted
    doc = json.loads(out.read_text())
    assert np.shape(doc["pose3d"]) == (FRAMES, 15, 3) and doc["frame_ids"] == list(range(FRAMES))
    poses = io.load(out)
    check_poses(poses, FRAMES)
    np.testing.assert_allclose(poses.x2d_fcp, example[0])
    np.testing.assert_array_equal(poses.weights, 1.0)
    assert pa_mm(poses, example[1]) < 45.0


# npy and csv through the console script's own entry point in this process: the lifts above
# already cost a process start and a trace each, and these share this process's programs
def test_lift_npy_with_confidences(array_inputs, tmp_path, example):
    out = tmp_path / "poses.npz"
    assert main(["lift", str(array_inputs / "x.npy"), "--out", str(out), "--quiet"]) == 0
    poses = io.load(out)
    check_poses(poses, FRAMES)
    assert poses.weights[2, CMU.index("LWrist")] == 0 and poses.weights.sum() == 15 * FRAMES - 1
    assert pa_mm(poses, example[1]) < 45.0


def test_lift_csv_equals_npz(array_inputs, npz_lifted, tmp_path, example):
    out = tmp_path / "csv.npz"
    # alpha given (its recorded value), so the source names the command line
    assert main(["lift", str(array_inputs / "x.csv"), "--out", str(out), "--quiet",
                 "--alpha", str(SHIPPED["alpha"])]) == 0
    pc, pn = io.load(out), io.load(npz_lifted)
    np.testing.assert_array_equal(pc.frame_ids, 1000 + np.arange(FRAMES))
    assert (pc.alpha, pc.beta) == (SHIPPED["alpha"], SHIPPED["beta"])
    assert pc.metadata["hyperparameters_source"].startswith("alpha from the command line")
    # the same numbers in another file format: the same lift
    np.testing.assert_allclose(pc.pose3d, pn.pose3d, rtol=1e-5, atol=1e-3)
    assert pa_mm(pc, example[1]) < 45.0


def _asymmetry(poses) -> float:
    """Mean relative left/right difference of the bone lengths of ``io.Poses`` (F, P, 3)."""
    L = bone_lengths(np.swapaxes(poses.pose3d, 1, 2), "cmu15")
    mirror = mirrored_bones("cmu15")
    return float(np.mean(np.abs(L - L[:, mirror]) / (L + L[:, mirror])))


def test_lift_with_the_sequence_bone_prior(sdm, array_inputs, npz_lifted, tmp_path, example):
    out = tmp_path / "bones.npz"
    proc = sdm("lift", array_inputs / "x.npz", "--out", out, "--bone-prior", "sequence",
               "--bone-weight", "3")
    assert f"wrote {out}" in proc.stdout
    poses, plain = io.load(out), io.load(npz_lifted)
    check_poses(poses, FRAMES)
    assert poses.metadata["bone_prior"] == {"prior": "sequence", "weight": 3.0}
    assert "bone prior sequence (weight 3)" in proc.stdout
    # the prior's proportions are left/right symmetric: the lifted bones become so too
    assert _asymmetry(poses) < 0.75 * _asymmetry(plain)
    assert pa_mm(poses, example[1]) < 45.0


# -- refusals, in process ----------------------------------------------------------------------
def run(argv):
    parser = argparse.ArgumentParser(prog="sdm")
    cli_lift.register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    return args.func(args)


@pytest.mark.parametrize("extra, match", [
    (["--out", "x.txt"], "--out must end in .npz or .json"),
    (["--plot", "x.bmpx"], "--plot must end in one of"),
    (["--temporal", "-1"], "--temporal must be a number >= 0"),
    (["--temporal", "--people", "all"], "--people best"),
    (["--temporal", "--fps", "0"], "--fps must be a positive number"),
    (["--temporal", "--bone-prior", "sequence"], "--bone-prior applies to per-frame lifting"),
    # the shipped dictionary records no training proportions (docs/accuracy-gap.md 5d)
    (["--bone-prior", "dictionary"], "records no bone proportions"),
])
def test_bad_options_fail_before_lifting(coco_file, extra, match):
    with pytest.raises(ValueError, match=match):
        run(["lift", str(coco_file), *extra])


def test_bad_input_files(tmp_path):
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
