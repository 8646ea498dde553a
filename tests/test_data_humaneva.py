import numpy as np
import pytest

from sdm_jax.data import humaneva
from sdm_jax.skeletons import get_skeleton


def test_synthetic_file_opt_in_and_validation(tmp_path):
    rng = np.random.default_rng(0)
    a = rng.normal(size=(9, 15, 3)).astype(np.float32)
    p = tmp_path / "he3d.npz"
    np.savez(p, positions_3d={"Validate/S2": {"Jog 1 chunk0": a, "Box 1 chunk3": a[:2]}})
    with pytest.raises(ValueError, match="allow_pickle=True"):
        humaneva.load_positions_3d(p)
    seqs = humaneva.load_sequences(p, allow_pickle=True, actions=["Jog"])
    assert [(s.key, s.subject, s.action) for s in seqs] == [
        ("Validate/S2/Jog 1 chunk0", "Validate/S2", "Jog")]
    np.testing.assert_array_equal(seqs[0].positions, a.transpose(0, 2, 1))
    assert seqs[0].skeleton == "humaneva15" and seqs[0].fps == 60
    with pytest.raises(ValueError, match="no sequences for subjects"):
        humaneva.load_sequences(p, allow_pickle=True, subjects=["Train/S1"])
    np.savez(p, positions_3d={"Train/S1": {"Walking 1 chunk0": a[:, :14]}})
    with pytest.raises(ValueError, match=r"\['Walking 1 chunk0'\]: expected shape \(N, 15, 3\)"):
        humaneva.load_positions_3d(p, allow_pickle=True)
    np.savez(p, positions_3d=np.zeros(3))
    with pytest.raises(ValueError, match="should be a pickled dict"):
        humaneva.load_positions_3d(p, allow_pickle=True)
    np.savez(p, other=np.zeros(3))
    with pytest.raises(ValueError, match="missing key 'positions_3d'"):
        humaneva.load_positions_3d(p, allow_pickle=True)
    q = tmp_path / "he2d.npz"
    np.savez(q, positions_2d={"Train/S1": {"Walking 1 chunk0": [a[..., :2]] * 2}})
    with pytest.raises(ValueError, match="list of 3 camera arrays"):
        humaneva.load_positions_2d(q, allow_pickle=True)


def test_corrupt_member_is_reported(tmp_path):
    p = tmp_path / "he3d.npz"
    big = np.random.default_rng(1).normal(size=(400, 15, 3))
    np.savez(p, positions_3d={"Train/S1": {"Walking 1 chunk0": big}})
    raw = bytearray(p.read_bytes())
    mid = len(raw) // 2
    raw[mid:mid + 64] = bytes(64)
    p.write_bytes(bytes(raw))
    with pytest.raises(ValueError, match="he3d.npz"):
        humaneva.load_positions_3d(p, allow_pickle=True)


@pytest.fixture(scope="module")
def he_dir(shared_dir):
    d = shared_dir / "data" / "humaneva"
    if not (d / "data_3d_humaneva15.npz").is_file():
        pytest.skip("no humaneva data in the shared folder")
    return d


def test_shared_files(he_dir):
    with pytest.raises(ValueError, match="allow_pickle=True"):
        humaneva.load_sequences(he_dir / "data_3d_humaneva15.npz")
    val = [f"Validate/S{i}" for i in (1, 2, 3)]
    seqs = humaneva.load_sequences(he_dir / "data_3d_humaneva15.npz", subjects=val,
                                   actions=["Walking", "Jog"], allow_pickle=True)
    frames = {}
    for s in seqs:
        frames[(s.subject, s.action)] = frames.get((s.subject, s.action), 0) + s.num_frames
    # frame counts of the data README
    assert frames == {("Validate/S1", "Walking"): 558, ("Validate/S1", "Jog"): 317,
                      ("Validate/S2", "Walking"): 433, ("Validate/S2", "Jog"): 393,
                      ("Validate/S3", "Walking"): 412, ("Validate/S3", "Jog"): 396}
    sk = get_skeleton("humaneva15")
    for s in seqs:
        assert s.positions.shape[1:] == (3, 15)
        head, feet = s.positions[:, 2, sk.index("Head")], s.positions[:, 2, sk.index("LAnkle")]
        assert (head > feet + 0.8).all()     # z up, metres (head centre, not top)
    p2 = humaneva.load_positions_2d(he_dir / "data_2d_humaneva15_gt.npz", allow_pickle=True)
    for s in seqs:
        assert p2[s.key].shape == (3, s.num_frames, 15, 2)
        assert 0 <= p2[s.key][0].min() and p2[s.key][0, ..., 0].max() <= 640
