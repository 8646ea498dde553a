import pickle

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sdm_jax import Dictionary


def _d():
    rng = np.random.default_rng(0)
    return Dictionary.from_arrays(rng.normal(size=(5, 3, 7)), rng.normal(size=(4, 3, 7)),
                                  skeleton="cmu15", metadata={"gamma": 0.01, "note": "x"})


def test_roundtrip(tmp_path):
    d = _d()
    p = d.save(tmp_path / "d.npz")
    e = Dictionary.load(p)
    np.testing.assert_allclose(np.asarray(e.Bu), np.asarray(d.Bu))
    np.testing.assert_allclose(np.asarray(e.Bv), np.asarray(d.Bv))
    assert e.skeleton == "cmu15" and e.metadata == {"gamma": 0.01, "note": "x"}
    sr = Dictionary.from_arrays(np.asarray(d.Bu), None, skeleton="cmu15")
    assert Dictionary.load(sr.save(tmp_path / "sr.npz")).Bv is None


def test_is_a_pytree_usable_under_jit():
    d = _d()
    f = jax.jit(lambda d: jnp.sum(d.Bu) + jnp.sum(d.Bv))
    np.testing.assert_allclose(float(f(d)), float(np.sum(d.Bu) + np.sum(d.Bv)), rtol=1e-5)
    leaves = jax.tree_util.tree_leaves(d)
    assert len(leaves) == 2


def test_validation():
    with pytest.raises(ValueError, match=r"\(K, 3, P\)"):
        Dictionary.from_arrays(np.zeros((5, 2, 7)))
    with pytest.raises(ValueError, match="disagree"):
        Dictionary.from_arrays(np.zeros((5, 3, 7)), np.zeros((5, 3, 6)))
    with pytest.raises(ValueError, match="non-finite"):
        Dictionary.from_arrays(np.full((5, 3, 7), np.nan))
    with pytest.raises(ValueError, match="JSON"):
        Dictionary.from_arrays(np.zeros((5, 3, 7)), metadata={"f": object()})


def test_bad_files(tmp_path):
    with pytest.raises(FileNotFoundError):
        Dictionary.load(tmp_path / "missing.npz")
    (tmp_path / "junk.npz").write_bytes(b"PK\x03\x04 truncated")
    with pytest.raises(ValueError, match="corrupt"):
        Dictionary.load(tmp_path / "junk.npz")
    np.savez(tmp_path / "pickled.npz", Bu=np.array([{"a": 1}], dtype=object))
    with pytest.raises(ValueError, match="pickle"):
        Dictionary.load(tmp_path / "pickled.npz")
    np.savez(tmp_path / "other.npz", W=np.zeros(3))
    with pytest.raises(ValueError, match="no 'Bu'"):
        Dictionary.load(tmp_path / "other.npz")
    (tmp_path / "p.pkl").write_bytes(pickle.dumps({"Bu": 1}))
    with pytest.raises(ValueError):
        Dictionary.load(tmp_path / "p.pkl")


def test_shipped_defaults_load():
    for method in ("sdm", "sr"):
        d = Dictionary.default(method)
        assert d.skeleton == "cmu15" and d.num_joints == 15
        assert (d.Bv is None) == (method == "sr")
        norms = np.linalg.norm(np.asarray(d.Bu).reshape(d.K, -1), axis=1)
        assert np.all(norms <= 1 + 1e-5)
    with pytest.raises(ValueError, match="no shipped"):
        Dictionary.default("pmp")


def test_rotated_changes_only_the_camera():
    from scipy.spatial.transform import Rotation

    d = _d().with_metadata(normalisation={"mean_shape": np.ones((3, 7)).tolist()})
    Q = Rotation.from_rotvec([0.1, 0.5, -0.3]).as_matrix()
    e = d.rotated(Q)
    np.testing.assert_allclose(np.asarray(e.Bu), np.einsum("ij,kjp->kip", Q, np.asarray(d.Bu)),
                               rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(e.metadata["normalisation"]["mean_shape"], Q @ np.ones((3, 7)),
                               atol=1e-5)
