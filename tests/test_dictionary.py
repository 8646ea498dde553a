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


def _start_layers(P, seed=0, hidden=8):
    rng = np.random.default_rng(seed)
    return (rng.normal(size=(3 * P, hidden)), rng.normal(size=hidden),
            rng.normal(size=(hidden, 6)), rng.normal(size=6))


def test_astype_converts_only_when_the_dtype_differs():
    d = _d()
    assert d.astype(d.Bu.dtype) is d      # no conversion dispatched for every lift call
    with jax.enable_x64(True):
        e = d.astype(jnp.float64)
        assert e.Bu.dtype == e.Bv.dtype == jnp.float64
        assert (e.skeleton, e.metadata) == (d.skeleton, d.metadata)
        np.testing.assert_array_equal(np.asarray(e.Bu), np.asarray(d.Bu))


def test_camera_start_round_trips_and_survives_copies(tmp_path):
    d = _d().with_camera_start(_start_layers(7), {"trained_on": "test"})
    assert d.metadata["camera_start"] == {"trained_on": "test"}
    e = Dictionary.load(d.save(tmp_path / "s.npz"))
    assert len(e.camera_start) == 4 and e.metadata == d.metadata
    for a, b in zip(e.camera_start, d.camera_start):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        assert a.dtype == jnp.float32
    for copy in (e.astype(jnp.float32), e.with_metadata(note="y"),
                 e.with_hyperparameters(0.1, 1.0, "test")):
        assert copy.camera_start is not None
    # rotated: only the last layer changes, by the rotation (sdm_jax.start.rotate_layers)
    Q = np.linalg.qr(np.random.default_rng(1).normal(size=(3, 3)))[0]
    Q *= np.sign(np.linalg.det(Q))
    r = e.rotated(Q)
    np.testing.assert_array_equal(np.asarray(r.camera_start[0]), np.asarray(e.camera_start[0]))
    np.testing.assert_allclose(np.asarray(r.camera_start[3])[:3],
                               np.asarray(e.camera_start[3])[:3] @ Q.T, atol=1e-5)
    plain = e.with_camera_start(None)
    assert plain.camera_start is None and "camera_start" not in plain.metadata
    assert len(jax.tree_util.tree_leaves(e)) == 6


def test_camera_start_that_does_not_fit_is_refused(tmp_path):
    with pytest.raises(ValueError, match="input of width 21"):
        _d().with_camera_start(_start_layers(5))            # made for 5 joints, not 7
    d = _d()
    arrays = {"Bu": np.asarray(d.Bu), "Bv": np.asarray(d.Bv),
              **{f"camera_start_{i}": a for i, a in enumerate(_start_layers(5))}}
    np.savez(tmp_path / "bad.npz", **arrays)
    with pytest.raises(ValueError, match="bad.npz: camera_start layer 0"):
        Dictionary.load(tmp_path / "bad.npz")
    arrays = {"Bu": np.asarray(d.Bu), "camera_start_0": np.ones((21, 6)),
              "camera_start_2": np.ones(6)}
    np.savez(tmp_path / "gap.npz", **arrays)
    with pytest.raises(ValueError, match="not numbered"):
        Dictionary.load(tmp_path / "gap.npz")
    nan = _start_layers(7)
    nan[1][0] = np.nan
    with pytest.raises(ValueError, match="NaN or inf"):
        _d().with_camera_start(nan)
