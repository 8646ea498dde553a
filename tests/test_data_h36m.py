import h5py
import numpy as np
import pytest

from sdm_jax.data import h36m
from sdm_jax.data._common import to_fcp
from sdm_jax.skeletons import get_skeleton


def _poses(n, seed=0):
    return np.random.default_rng(seed).normal(size=(n, 32, 3)).astype(np.float32)


def test_action_names():
    assert h36m.h36m_action("Directions 1") == "Directions"
    assert h36m.h36m_action("SittingDown 2") == "SittingDown"
    assert h36m.h36m_action("TakingPhoto") == "Photo"
    assert h36m.h36m_action("WalkingDog 1") == "WalkDog"
    assert len(h36m.H36M_ACTIONS) == 15


def test_plain_npz_roundtrip_and_validation(tmp_path):
    a, b = _poses(7), _poses(4, 1)
    p = tmp_path / "pos.npz"
    np.savez(p, **{"S2/Eating 1": a, "S2/Eating": b})
    pos = h36m.load_positions(p)
    np.testing.assert_array_equal(pos["S2/Eating 1"], a)
    seqs = h36m.load_sequences(p)
    assert [s.key for s in seqs] == ["S2/Eating", "S2/Eating 1"]
    assert {s.action for s in seqs} == {"Eating"}
    assert seqs[1].positions.shape == (7, 3, 17) and seqs[1].skeleton == "h36m17"
    np.testing.assert_array_equal(seqs[1].positions, to_fcp(a[:, list(h36m.H36M17_INDICES)]))
    with pytest.raises(ValueError, match="10 Hz data; cannot produce 50"):
        h36m.load_positions(p, fps=50)
    with pytest.raises(ValueError, match=r"none of the subjects \['S9'\]"):
        h36m.load_sequences(p, subjects=["S9"])
    bad = tmp_path / "bad.npz"
    np.savez(bad, **{"S1/Walking": _poses(3)[:, :17]})
    with pytest.raises(ValueError, match=r"S1/Walking.*\(N, 32, 3\)"):
        h36m.load_positions(bad)
    np.savez(bad, Walking=_poses(3))
    with pytest.raises(ValueError, match="not of the form 'S<n>/<action>'"):
        h36m.load_positions(bad)
    nan = _poses(3)
    nan[1, 2, 0] = np.nan
    np.savez(bad, **{"S1/Walking": nan})
    with pytest.raises(ValueError, match="NaN"):
        h36m.load_positions(bad)
    trunc = tmp_path / "trunc.npz"
    trunc.write_bytes(p.read_bytes()[: p.stat().st_size // 2])
    with pytest.raises(ValueError, match="corrupt or truncated"):
        h36m.load_positions(trunc)
    with pytest.raises(FileNotFoundError):
        h36m.load_positions(tmp_path / "nope.npz")


def test_videopose3d_pickle_needs_opt_in(tmp_path):
    a = _poses(23)
    p = tmp_path / "data_3d_h36m.npz"
    np.savez(p, positions_3d={"S11": {"Walking 1": a, "TakingPhoto": a[:10]}})
    with pytest.raises(ValueError, match="allow_pickle=True"):
        h36m.load_positions(p)
    pos = h36m.load_positions(p, allow_pickle=True)
    np.testing.assert_array_equal(pos["S11/Walking 1"], a[::5])   # 50 Hz -> 10 Hz
    assert pos["S11/Walking 1"].shape[0] == 5
    np.testing.assert_array_equal(h36m.load_positions(p, allow_pickle=True, fps=50)
                                  ["S11/Walking 1"], a)
    seqs = h36m.load_sequences(p, allow_pickle=True, actions=["Photo"])
    assert [s.key for s in seqs] == ["S11/TakingPhoto"] and seqs[0].action == "Photo"
    np.savez(p, positions_3d={"S11": {"Walking": a[:, :5]}})
    with pytest.raises(ValueError, match=r"positions_3d\['S11'\]\['Walking'\]"):
        h36m.load_positions(p, allow_pickle=True)


def test_baseline_h5_layout(tmp_path):
    a = _poses(12).astype(np.float64)
    d = tmp_path / "S7" / "MyPoses" / "3D_positions"
    d.mkdir(parents=True)
    # (96, N) mm, joint-major columns: x, y, z of joint 0, then joint 1, ...
    with h5py.File(d / "Greeting 1.h5", "w") as f:
        f["3D_positions"] = a.reshape(12, 96).T * 1000.0
    pos = h36m.load_positions(tmp_path)
    np.testing.assert_allclose(pos["S7/Greeting 1"], a[::5], rtol=1e-12)
    np.testing.assert_allclose(h36m.load_positions(d / "Greeting 1.h5", fps=50)["S7/Greeting 1"],
                               a, rtol=1e-12)
    with h5py.File(d / "Eating.h5", "w") as f:
        f["3D_positions"] = np.zeros((95, 4))
    with pytest.raises(ValueError, match=r"Eating.h5: 3D_positions should be \(96, N\)"):
        h36m.load_positions(tmp_path)
    with h5py.File(d / "Eating.h5", "w") as f:
        f["other"] = np.zeros((96, 4))
    with pytest.raises(ValueError, match="lacks dataset '3D_positions'"):
        h36m.load_positions(tmp_path)
    (d / "Eating.h5").write_bytes(b"\x89HDF\r\n\x1a\n" + b"\0" * 20)
    with pytest.raises(ValueError, match="corrupt or truncated HDF5"):
        h36m.load_positions(tmp_path)
    with pytest.raises(ValueError, match="no S\\*/MyPoses"):
        h36m.load_positions(tmp_path / "S7" / "MyPoses")


def _write_cameras(path, drop=None):
    with h5py.File(path, "w") as f:
        g = f.create_group("subject3/camera1")
        vals = {"R": np.eye(3), "T": np.array([[0.0], [0.0], [-5000.0]]),
                "f": np.array([[1000.0], [1000.0]]), "c": np.array([[500.0], [500.0]]),
                "k": np.zeros((3, 1)), "p": np.zeros((2, 1)),
                "Name": np.array([[ord(c)] for c in "12345678"], float)}
        for k, v in vals.items():
            if k != drop:
                g[k] = v


def test_cameras_file_validation(tmp_path):
    p = tmp_path / "cams.h5"
    _write_cameras(p)
    cams = h36m.load_cameras(p)
    (cam,) = cams["S3"]
    assert cam.name == "12345678" and cam.subject == "S3"
    np.testing.assert_allclose(cam.T, [0, 0, -5.0])          # mm -> m
    X = np.array([[[0.0, 1.0], [0.0, 0.0], [0.0, 0.0]]])     # (1, 3, 2) world metres
    np.testing.assert_allclose(cam.project(X), [[[500.0, 700.0], [500.0, 500.0]]])
    _write_cameras(p, drop="f")
    with pytest.raises(ValueError, match="subject3/camera1 lacks dataset 'f'"):
        h36m.load_cameras(p)
    p.write_bytes(b"not an hdf5 file")
    with pytest.raises(ValueError, match="corrupt or truncated HDF5"):
        h36m.load_cameras(p)


# -- the shared files ------------------------------------------------------------------------
@pytest.fixture(scope="module")
def h36m_dir(shared_dir):
    d = shared_dir / "data" / "h36m"
    if not (d / "positions_3d_10hz.npz").is_file():
        pytest.skip("no h36m data in the shared folder")
    return d


def test_shared_positions_and_s9(h36m_dir):
    pos = h36m.load_positions(h36m_dir / "positions_3d_10hz.npz")
    assert len(pos) == 175
    s9 = h36m.load_sequences(h36m_dir / "positions_3d_10hz.npz", subjects=["S9"])
    assert len(s9) == 29 and sum(s.num_frames for s in s9) == 14724
    assert {s.action for s in s9} == set(h36m.H36M_ACTIONS)
    walk = [s for s in s9 if s.action == "Walking"]
    assert sorted(s.num_frames for s in walk) == [323, 490]
    sk = get_skeleton("h36m17")
    for s in s9:  # bone lengths are constant (rigid mocap skeleton)
        bones = [np.linalg.norm(s.positions[:, :, j] - s.positions[:, :, p], axis=1)
                 for j, p in enumerate(sk.parents) if p >= 0]
        assert max(b.std() for b in bones) < 1e-4


def test_shared_cameras_project_into_the_image(h36m_dir):
    cams = h36m.load_cameras(h36m_dir / "cameras.h5")
    assert sorted(cams) == ["S1", "S11", "S5", "S6", "S7", "S8", "S9"]
    assert [c.name for c in cams["S9"]] == ["54138969", "55011271", "58860488", "60457274"]
    seqs = h36m.load_sequences(h36m_dir / "positions_3d_10hz.npz", subjects=["S9"],
                               actions=["Directions", "Sitting"])
    sk = get_skeleton("h36m17")
    for s in seqs:
        cam3d, pix = h36m.camera_views(s.positions, cams["S9"])
        assert cam3d.shape == (4, s.num_frames, 3, 17) and pix.shape == (4, s.num_frames, 2, 17)
        assert cam3d[:, :, 2].min() > 1.0                       # depth positive (metres)
        inside = (pix >= 0) & (pix <= 1000)
        assert inside.all(axis=2).mean() > 0.99
        # image y points down: the head is above (smaller v than) the feet
        head_v = pix[:, :, 1, sk.index("Head")]
        feet_v = pix[:, :, 1, [sk.index("LFoot"), sk.index("RFoot")]].max(axis=-1)
        assert (head_v < feet_v).mean() > 0.95
        # camera-frame distances equal world distances (rigid transform)
        np.testing.assert_allclose(np.linalg.norm(cam3d[0, :, :, 1] - cam3d[0, :, :, 0], axis=1),
                                   np.linalg.norm(s.positions[:, :, 1] - s.positions[:, :, 0],
                                                  axis=1), rtol=1e-5)
        d = np.stack([c.project(s.positions, distort=True) for c in cams["S9"]])
        assert 0 < np.abs(d - pix).max() < 40
