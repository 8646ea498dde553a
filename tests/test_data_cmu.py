import json

import numpy as np
import pytest

from sdm_jax.data import cmu
from sdm_jax.skeletons import get_skeleton


def test_synthetic_file_and_validation(tmp_path):
    rng = np.random.default_rng(0)
    a = rng.normal(size=(5, 38, 3)).astype(np.float32)
    p = tmp_path / "positions_3d.npz"
    np.savez(p, **{"train/walking/walking_1": a, "test/jumping/jumping_1": a[:2]})
    seqs = cmu.load_sequences(p, split="test")
    assert [(s.key, s.subject, s.action) for s in seqs] == [
        ("test/jumping/jumping_1", "test", "jumping")]
    np.testing.assert_array_equal(seqs[0].positions, a[:2, list(cmu.CMU15_INDICES)].transpose(0, 2, 1))
    assert len(cmu.load_sequences(p, split=None)) == 2
    with pytest.raises(ValueError, match=r"no sequences in split 'val' \(splits: \['test', 'train'\]\)"):
        cmu.load_positions(p, split="val")
    with pytest.raises(ValueError, match="no sequences for actions"):
        cmu.load_sequences(p, split="test", actions=["soccer"])
    np.savez(p, **{"train/walking": a})
    with pytest.raises(ValueError, match="not '<split>/<action>/<file>'"):
        cmu.load_positions(p)
    np.savez(p, **{"train/walking/w1": a[:, :15]})
    with pytest.raises(ValueError, match=r"train/walking/w1.*\(N, 38, 3\)"):
        cmu.load_positions(p)
    np.savez(p, **{"train/walking/w1": np.array([{"x": 1}], dtype=object)})
    with pytest.raises(ValueError, match="pickled object"):
        cmu.load_positions(p)


def test_joints_json_validation(tmp_path):
    j = tmp_path / "joints.json"
    j.write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        cmu.load_joints(j)
    j.write_text(json.dumps({"names": ["a"] * 38, "parents": [0] * 38,
                             "cmu15": {"indices": [0] * 14}}))
    with pytest.raises(ValueError, match="15 joint indices"):
        cmu.load_joints(j)


@pytest.fixture(scope="module")
def cmu_dir(shared_dir):
    d = shared_dir / "data" / "cmu"
    if not (d / "positions_3d.npz").is_file():
        pytest.skip("no cmu data in the shared folder")
    return d


def test_shared_file(cmu_dir):
    assert len(cmu.load_positions(cmu_dir / "positions_3d.npz")) == 86
    meta = cmu.load_joints(cmu_dir / "joints.json")
    assert tuple(meta["cmu15"]["indices"]) == cmu.CMU15_INDICES
    assert meta["cmu15"]["names"] == list(get_skeleton("cmu15").joint_names)
    test = cmu.load_sequences(cmu_dir / "positions_3d.npz", split="test")
    assert len(test) == 14 and sum(s.num_frames for s in test) == 7693
    assert {s.action for s in test} == {"basketball", "jumping", "running", "soccer", "walking",
                                        "walking_extra"}
    sk = get_skeleton("cmu15")
    for s in test:
        # arm and leg bones are rigid (pelvis->hip, spine and clavicle links are not)
        bones = [np.linalg.norm(s.positions[:, :, j] - s.positions[:, :, p], axis=1)
                 for j, p in enumerate(sk.parents) if p not in (-1, 0, 7)]
        assert max(b.std() for b in bones) < 1e-4
        assert (s.positions[:, 2, sk.index("Head")] > s.positions[:, 2, 0]).mean() > 0.9
    femur = np.linalg.norm(test[0].positions[0, :, 2] - test[0].positions[0, :, 1])
    assert 0.35 < femur < 0.5    # metres
