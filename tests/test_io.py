"""Lifted-poses files: reprojection residual (known solutions, SciPy reference), round trips,
bad files."""

from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import minimize
from scipy.spatial.transform import Rotation

from sdm_jax import io
from sdm_jax.data.keypoints import Frames


def fake_lift(F=3, P=15, seed=0):
    """A Frames + LiftResult-like pair with a known camera: x2d = (Q Y)[:2] + t exactly."""
    rng = np.random.default_rng(seed)
    Y = rng.normal(size=(F, 3, P)) * 100
    Q = Rotation.random(F, random_state=seed).as_matrix()
    cam = np.einsum("fij,fjp->fip", Q, Y)
    t = rng.normal(size=(F, 2)) * 50 + 400
    x2d = cam[:, :2] + t[:, :, None]
    w = rng.uniform(0.3, 1.0, size=(F, P))
    frames = Frames(x2d=x2d, weights=w, frame_ids=np.arange(F) * 10, person=np.zeros(F, int),
                    skeleton="cmu15", skipped=())
    res = SimpleNamespace(pose3d=Y, pose3d_camera=cam, rotation=Q[:, :2],
                          converged=np.ones(F, bool), iterations=np.full(F, 7))
    return frames, res, Q, t


def test_reprojection_known_solution():
    frames, res, _, t = fake_lift()
    r, t_hat = io.reprojection(frames.x2d, res.pose3d_camera, frames.weights)
    np.testing.assert_allclose(r, 0, atol=1e-9)
    np.testing.assert_allclose(t_hat, t, rtol=1e-12)


def test_reprojection_ignores_zero_weight_joints():
    frames, res, _, _ = fake_lift()
    x, w = frames.x2d.copy(), frames.weights.copy()
    x[:, :, 4] += 1e4
    w[:, 4] = 0
    r, _ = io.reprojection(x, res.pose3d_camera, w)
    np.testing.assert_allclose(r, 0, atol=1e-9)


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 1000))
def test_reprojection_matches_scipy(seed):
    rng = np.random.default_rng(seed)
    x, pose = rng.normal(size=(1, 2, 6)) * 10, rng.normal(size=(1, 3, 6)) * 10
    w = rng.random((1, 6))
    w[0, 0] = 0.0

    def f(t):
        d = x[0] - pose[0, :2] - t[:, None]
        return (w[0] * (d * d).sum(axis=0)).sum() / w[0].sum()
    opt = minimize(f, np.zeros(2), method="BFGS", options={"gtol": 1e-12})
    r, t = io.reprojection(x, pose, w)
    np.testing.assert_allclose(t[0], opt.x, atol=1e-5)
    np.testing.assert_allclose(r[0], np.sqrt(opt.fun), rtol=1e-6)


def test_from_lift_layout_and_rotation():
    frames, res, Q, _ = fake_lift()
    p = io.from_lift(frames, res, method="sdm", alpha=0.1, beta=1.0)
    assert p.pose3d.shape == (3, 15, 3) and p.x2d.shape == (3, 15, 2)
    np.testing.assert_allclose(p.rotation, Q, atol=1e-12)   # completed from the two rows
    np.testing.assert_allclose(p.pose3d, np.einsum("fpj,fij->fpi", p.pose3d_canonical, Q),
                               atol=1e-9)
    np.testing.assert_allclose(p.x2d, p.pose3d[..., :2] + p.translation[:, None], atol=1e-9)
    assert list(p.joint_names)[:2] == ["Pelvis", "RHip"]


@pytest.mark.parametrize("suffix", [".npz", ".json"])
@pytest.mark.parametrize("ids", [np.array([3, 5, 9]), np.array(["a.jpg", "b.jpg", "c.jpg"])])
def test_round_trip(tmp_path, suffix, ids):
    frames, res, _, _ = fake_lift()
    frames = Frames(**{**frames.__dict__, "frame_ids": ids})
    p = io.from_lift(frames, res, method="sr", alpha=0.2, beta=0.0, metadata={"input": "x.json"})
    path = io.save(tmp_path / f"out{suffix}", p)
    q = io.load(path)
    for k in ("pose3d", "pose3d_canonical", "rotation", "translation", "residual", "x2d",
              "weights"):
        np.testing.assert_array_equal(getattr(q, k), getattr(p, k), err_msg=k)
    np.testing.assert_array_equal(q.frame_ids, ids)
    np.testing.assert_array_equal(q.joint_names, p.joint_names)
    np.testing.assert_array_equal(q.iterations, 7)
    assert q.converged.dtype == bool and q.converged.all()
    assert (q.skeleton, q.method, q.alpha, q.beta) == ("cmu15", "sr", 0.2, 0.0)
    assert q.metadata == {"input": "x.json"}
    np.testing.assert_array_equal(q.pose3d_fcp, np.swapaxes(p.pose3d, 1, 2))


def test_json_is_plain_lists(tmp_path):
    frames, res, _, _ = fake_lift(F=2)
    path = io.save(tmp_path / "o.json", io.from_lift(frames, res, method="sdm", alpha=0.1,
                                                     beta=1.0))
    doc = json.loads(path.read_text())
    assert doc["format"] == io.FORMAT
    assert np.shape(doc["pose3d"]) == (2, 15, 3) and np.shape(doc["rotation"]) == (2, 3, 3)
    assert doc["frame_ids"] == [0, 10]


def test_save_rejects_bad_suffix_and_nan(tmp_path):
    frames, res, _, _ = fake_lift()
    p = io.from_lift(frames, res, method="sdm", alpha=0.1, beta=1.0)
    with pytest.raises(ValueError, match=".npz or .json"):
        io.save(tmp_path / "o.txt", p)
    res.pose3d_camera[0, 0, 0] = np.nan
    nan = io.from_lift(frames, res, method="sdm", alpha=0.1, beta=1.0)
    with pytest.raises(ValueError, match="'pose3d' contains NaN"):
        io.save(tmp_path / "o.npz", nan)


def test_load_bad_files(tmp_path):
    with pytest.raises(FileNotFoundError):
        io.load(tmp_path / "none.npz")
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        io.load(bad)
    other = tmp_path / "other.npz"
    np.savez(other, format=np.array("something/else"))
    with pytest.raises(ValueError, match="not an sdm_jax poses file"):
        io.load(other)
    pick = tmp_path / "pickled.npz"
    np.savez(pick, format=np.array([{"x": 1}], dtype=object))
    with pytest.raises(ValueError, match="pickle"):
        io.load(pick)
    trunc = tmp_path / "trunc.npz"
    trunc.write_bytes(b"PK\x03\x04garbage")
    with pytest.raises(ValueError, match="corrupt"):
        io.load(trunc)
    # a valid file with one array of the wrong shape
    frames, res, _, _ = fake_lift()
    good = io.save(tmp_path / "good.npz", io.from_lift(frames, res, method="sdm", alpha=0.1,
                                                       beta=1.0))
    with np.load(good) as f:
        arrays = {k: f[k] for k in f.files}
    arrays["residual"] = arrays["residual"][:2]
    np.savez(tmp_path / "shape.npz", **arrays)
    with pytest.raises(ValueError, match="'residual' has shape"):
        io.load(tmp_path / "shape.npz")
