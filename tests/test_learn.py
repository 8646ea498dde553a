"""Dual-dictionary learning: preparation, learning, codes and files (small, fast problems).

Compiling dominates: the SDM tests share one learned dictionary and one set of shapes (3000
training poses, batches of 256, a 400-pose monitor subset = the 400 test poses), so one training
step and one code solve are compiled for SDM, and likewise for SR; the preparation tests use 30
poses of 8 joints.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy.spatial.transform import Rotation

from sdm_jax.dictionary import Dictionary
from sdm_jax.learn import (
    LearnOptions,
    align_to_reference,
    encode,
    learn_dictionary,
    objective,
    prepare_training_poses,
    project_atoms,
    reconstruction_error,
)
from sdm_jax.skeletons import bone_proportions
from sdm_jax.solvers.sparse import lasso_kkt_violation

P = 8


def _unit_atoms(rng, n, p=P):
    B = rng.standard_normal((n, 3, p))
    B -= B.mean(axis=2, keepdims=True)
    return B / np.linalg.norm(B.reshape(n, -1), axis=1)[:, None, None]


def _planted(rng, n, Bu, Bv, nnz=2):
    """Poses with ``nnz`` active sparse atoms each plus small dense deformations, ``(n, 3, P)``."""
    K = Bu.shape[0]
    cu = np.zeros((n, K))
    for i in range(n):
        on = rng.choice(K, nnz, replace=False)
        cu[i, on] = rng.choice([-1, 1], nnz) * rng.uniform(1.0, 3.0, nnz)
    Y = np.einsum("nk,kcp->ncp", cu, Bu)
    if Bv is not None:
        Y += np.einsum("nk,kcp->ncp", 0.3 * rng.standard_normal((n, Bv.shape[0])), Bv)
    return Y.astype(np.float32)


@pytest.fixture(scope="module")
def planted():
    rng = np.random.default_rng(1)
    Bu, Bv = _unit_atoms(rng, 6), _unit_atoms(rng, 2)
    return Bu, Bv, _planted(rng, 3000, Bu, Bv), _planted(rng, 400, Bu, Bv)


SDM = {"K": 6, "Kv": 2, "gamma": 0.01, "eta": 1.0, "batch_size": 256, "eval_size": 400,
       "progress": False}


@pytest.fixture(scope="module")
def learned(planted):
    _, _, train, _ = planted
    return learn_dictionary(train, steps=300, seed=0, skeleton="planted",
                            metadata={"training_set": "planted test poses"}, **SDM)


# -- prepare_training_poses ---------------------------------------------------------------------
def _body_like(rng, n):
    """Asymmetric base shape + noise, with random per-pose scale and translation, (n, 3, P)."""
    base = rng.standard_normal((3, P)) * np.array([[1.0], [0.6], [0.3]])
    Y = base[None] + 0.05 * rng.standard_normal((n, 3, P))
    return Y * rng.uniform(0.5, 2.0, (n, 1, 1)) + rng.standard_normal((n, 3, 1))


def test_prepare_centres_and_normalises():
    rng = np.random.default_rng(0)
    Y = _body_like(rng, 30)
    D, info = prepare_training_poses(Y)
    D = np.asarray(D, np.float64)
    np.testing.assert_allclose(D.mean(axis=2), 0.0, atol=1e-6)
    np.testing.assert_allclose(np.sqrt(np.mean(D ** 2, axis=(1, 2))), 1.0, rtol=1e-5)
    assert np.asarray(info["mean_shape"]).shape == (3, P)
    c = Y - Y.mean(axis=2, keepdims=True)
    scales = np.sqrt(np.mean(c ** 2, axis=(1, 2)))
    assert info["input_scale_mean"] == pytest.approx(scales.mean(), rel=1e-5)
    assert info["input_scale_std"] == pytest.approx(scales.std(), rel=1e-3)


def test_prepare_removes_global_and_per_pose_rotations():
    rng = np.random.default_rng(2)
    Y = _body_like(rng, 30)
    D0, _ = prepare_training_poses(Y)
    R = Rotation.random(random_state=3).as_matrix()
    D1, _ = prepare_training_poses(np.einsum("ij,njp->nip", R, Y))
    np.testing.assert_allclose(np.asarray(D1), np.asarray(D0), atol=2e-4)
    Rs = Rotation.random(30, random_state=4).as_matrix()
    D2, _ = prepare_training_poses(np.einsum("nij,njp->nip", Rs, Y))
    np.testing.assert_allclose(np.asarray(D2), np.asarray(D0), atol=2e-4)


def test_alignment_is_the_best_rotation_and_never_a_reflection():
    rng = np.random.default_rng(5)
    Y = _body_like(rng, 30)
    _, info = prepare_training_poses(Y)
    ref = np.asarray(info["mean_shape"], np.float64)
    # Independent float64 reference: scipy's optimal proper rotation of the normalised pose.
    mirrored = Y * np.array([1.0, 1.0, -1.0])[None, :, None]
    for poses in (Y, mirrored):
        A = np.asarray(align_to_reference(poses, ref), np.float64)
        for m in range(len(poses)):
            c = poses[m] - poses[m].mean(axis=1, keepdims=True)
            c /= np.sqrt(np.mean(c ** 2))
            rot, _ = Rotation.align_vectors(ref.T, c.T)
            best = rot.as_matrix() @ c
            assert np.linalg.norm(A[m] - ref) <= np.linalg.norm(best - ref) + 1e-4
            # Same shape up to a proper rotation: the Gram matrix is unchanged, det(Q) = +1.
            Q = A[m] @ np.linalg.pinv(c)
            assert np.linalg.det(Q) == pytest.approx(1.0, abs=1e-3)
            np.testing.assert_allclose(A[m].T @ A[m], c.T @ c, atol=1e-4)


def test_skeleton_gives_the_body_frame():
    # h36m17 in the body frame (x = subject's left, y = down, z = back), metres.
    body = np.array([
        [0, -.13, -.13, -.13, .13, .13, .13, 0, 0, 0, 0, .18, .35, .5, -.18, -.35, -.5],
        [0, 0, .45, .9, 0, .45, .9, -.25, -.5, -.6, -.7, -.5, -.4, -.3, -.5, -.4, -.3],
        [0, 0, .02, .05, 0, .02, .05, .02, 0, -.1, -.05, 0, -.2, -.3, 0, -.05, -.1],
    ])
    rng = np.random.default_rng(6)
    Rs = Rotation.random(20, random_state=7).as_matrix()
    Y = np.einsum("nij,jp->nip", Rs, body) + 0.005 * rng.standard_normal((20, 3, 17))
    _, info = prepare_training_poses(Y, skeleton="h36m17")
    ref = body - body.mean(axis=1, keepdims=True)
    ref /= np.sqrt(np.mean(ref ** 2))
    np.testing.assert_allclose(np.asarray(info["mean_shape"]), ref, atol=0.02)
    assert info["frame_skeleton"] == "h36m17"
    # the training poses' proportions, recorded for lift's bone_prior="dictionary"
    np.testing.assert_allclose(info["bone_proportions"], bone_proportions(body, "h36m17"),
                               atol=2e-3)
    assert "bone_proportions" not in prepare_training_poses(Y)[1]
    with pytest.raises(ValueError, match="joints"):
        prepare_training_poses(Y, skeleton="cmu15")


@pytest.mark.parametrize("bad, msg", [
    (np.zeros((4, 8, 3)), "shape"),
    (np.full((2, 3, 8), np.nan), "non-finite"),
    (np.zeros((2, 3, 8)), "zero size"),
])
def test_prepare_rejects_bad_input(bad, msg):
    with pytest.raises(ValueError, match=msg):
        prepare_training_poses(bad)


# -- atom projection ------------------------------------------------------------------------------
# a few shapes (each is one small compilation), many values
@settings(max_examples=25, deadline=None)
@given(arrays(np.float32, st.tuples(st.sampled_from([1, 4]), st.just(3),
                                    st.sampled_from([3, 6])),
              elements=st.floats(-10, 10, width=32)))
def test_projection_matches_numpy(B):
    ref = B.astype(np.float64) - B.astype(np.float64).mean(axis=2, keepdims=True)
    n = np.linalg.norm(ref.reshape(len(ref), -1), axis=1)[:, None, None]
    ref = ref / np.maximum(n, 1.0)
    np.testing.assert_allclose(np.asarray(project_atoms(B)), ref, atol=1e-5)


# -- learning -------------------------------------------------------------------------------------
def test_objective_decreases(learned):
    _, hist = learned
    obj = np.asarray(hist["objective"])
    assert np.all(np.isfinite(obj))
    assert obj[-1] < 0.5 * obj[0]
    # Stochastic steps may wiggle, but the second half never climbs back above the first.
    assert obj[len(obj) // 2:].max() <= obj[: len(obj) // 2].max()
    assert hist["final_objective"] <= obj[-1] + 1e-4


def test_atoms_zero_mean_in_unit_ball(learned):
    dic, _ = learned
    for B in (np.asarray(dic.Bu), np.asarray(dic.Bv)):
        assert np.all(np.linalg.norm(B.reshape(len(B), -1), axis=1) <= 1.0 + 1e-5)
        np.testing.assert_allclose(B.mean(axis=2), 0.0, atol=1e-6)


def test_final_codes_satisfy_kkt(learned, planted):
    dic, hist = learned
    gamma, eta = 0.01, 1.0
    assert hist["final_kkt"] < 0.05 * gamma
    D = planted[3]
    cu, cv, r = encode(dic, D, gamma, eta)
    D, cu, cv, r = D[:50], cu[:50], cv[:50], r[:50]
    # Independent float64 reference for the metric and the closed-form dense codes.
    U = np.asarray(dic.Bu, np.float64).reshape(dic.K, -1).T
    V = np.asarray(dic.Bv, np.float64).reshape(dic.Kv, -1).T
    M = eta * np.linalg.inv(V @ V.T + eta * np.eye(V.shape[0]))
    d = D.reshape(len(D), -1).astype(np.float64)
    for m in range(len(D)):
        viol = float(lasso_kkt_violation(U, d[m], cu[m].astype(np.float64), gamma, M))
        assert viol < 0.05 * gamma
        cv_ref = np.linalg.solve(V.T @ V + eta * np.eye(V.shape[1]), V.T @ (d[m] - U @ cu[m]))
        np.testing.assert_allclose(cv[m], cv_ref, atol=1e-4)
        np.testing.assert_allclose(r[m].ravel(), d[m] - U @ cu[m] - V @ cv_ref, atol=1e-4)


def test_planted_dictionary_is_recovered(learned, planted):
    dic, _ = learned
    test = planted[3]
    err = reconstruction_error(dic, test, 0.01, 1.0).mean()
    rng = np.random.default_rng(9)
    rand = Dictionary.from_arrays(_unit_atoms(rng, 6), _unit_atoms(rng, 2))
    err_rand = reconstruction_error(rand, test, 0.01, 1.0).mean()
    truth = Dictionary.from_arrays(planted[0], planted[1])
    err_true = reconstruction_error(truth, test, 0.01, 1.0).mean()
    assert err < 0.2 * err_rand
    assert err < 3.0 * err_true + 0.02
    assert objective(dic, test) < objective(rand, test)


def test_sr_learns_a_single_dictionary():
    rng = np.random.default_rng(3)
    Bu = _unit_atoms(rng, 5)
    train, test = _planted(rng, 2000, Bu, None), _planted(rng, 300, Bu, None)
    # a 300-pose monitor subset: the same shape as the test set, one compiled code solve
    dic, hist = learn_dictionary(train, K=5, method="sr", steps=300, batch_size=256, seed=1,
                                 eval_size=300, progress=False)
    assert dic.Bv is None and dic.method == "sr" and dic.metadata["Kv"] == 0
    rand = Dictionary.from_arrays(_unit_atoms(rng, 5))
    assert (reconstruction_error(dic, test).mean()
            < 0.2 * reconstruction_error(rand, test).mean())
    assert hist["final_kkt"] < 0.05 * 0.01


def test_seeded_runs_are_reproducible(planted):
    train = planted[2]
    # the learned fixture's shapes: the step size is traced, so these reuse its compiled step
    a, ha = learn_dictionary(train, steps=20, seed=7, eval_every=20, **SDM)
    b, hb = learn_dictionary(train, steps=20, seed=7, eval_every=20, **SDM)
    c, _ = learn_dictionary(train, steps=20, seed=8, eval_every=20, **SDM)
    np.testing.assert_array_equal(np.asarray(a.Bu), np.asarray(b.Bu))
    np.testing.assert_array_equal(np.asarray(a.Bv), np.asarray(b.Bv))
    assert ha["batch_objective"] == hb["batch_objective"]
    assert not np.allclose(np.asarray(a.Bu), np.asarray(c.Bu))
    assert a.metadata["training_hash"] == b.metadata["training_hash"]


def test_options_object_and_keywords_agree(planted):
    train = planted[2]
    opts = LearnOptions(steps=20, seed=7, eval_every=20, **SDM)
    a, _ = learn_dictionary(train, opts)
    b, _ = learn_dictionary(train, opts._replace(seed=0), seed=7)    # keywords override
    np.testing.assert_array_equal(np.asarray(a.Bu), np.asarray(b.Bu))
    assert LearnOptions().K == 158 and LearnOptions().learning_rate == 3e-3
    with pytest.raises(TypeError, match="unknown option"):
        learn_dictionary(train, stepz=3)



def test_saved_file_round_trips(learned, tmp_path):
    dic, hist = learned
    path = dic.save(tmp_path / "d.npz")
    back = Dictionary.load(path)
    np.testing.assert_array_equal(np.asarray(back.Bu), np.asarray(dic.Bu))
    np.testing.assert_array_equal(np.asarray(back.Bv), np.asarray(dic.Bv))
    meta = back.metadata
    assert meta == dic.metadata
    assert (meta["K"], meta["Kv"], meta["gamma"], meta["eta"]) == (6, 2, 0.01, 1.0)
    assert meta["skeleton"] == back.skeleton == "planted"
    assert meta["training_set"] == "planted test poses"
    assert meta["training_hash"].startswith("sha256:")
    assert meta["final_objective"] == pytest.approx(hist["final_objective"])
    assert "code_version" in meta


@pytest.mark.parametrize("kwargs, msg", [
    ({"method": "pca"}, "method"),
    ({"eta": 0.0}, "eta"),
    ({"K": 0}, "K"),
    ({"K": 5000}, "at least"),
    ({"gamma": -1.0}, "gamma"),
])
def test_learn_rejects_bad_arguments(planted, kwargs, msg):
    with pytest.raises(ValueError, match=msg):
        learn_dictionary(planted[2][:100], **{"K": 4, "steps": 2, "progress": False, **kwargs})


def test_learn_rejects_bad_poses():
    bad = np.ones((10, 3, P), np.float32)
    bad[3, 0, 0] = np.inf
    with pytest.raises(ValueError, match="non-finite"):
        learn_dictionary(bad, K=2, steps=1, progress=False)
    with pytest.raises(ValueError, match="shape"):
        learn_dictionary(np.ones((10, P, 4)), K=2, steps=1, progress=False)
