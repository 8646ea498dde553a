import json

import numpy as np
import pytest

from sdm_jax import protocols as P
from sdm_jax.dictionary import Dictionary
from sdm_jax.skeletons import get_skeleton
from tests._problems import write_tiny_cmu

# by module path: the package re-exports the function lift, which shadows the submodule
lift_module = pytest.importorskip("sdm_jax.lift")


@pytest.fixture(scope="module")
def data(shared_dir):
    d = shared_dir / "data"
    for f in ("h36m/positions_3d_10hz.npz", "cmu/positions_3d.npz",
              "humaneva/data_3d_humaneva15.npz"):
        if not (d / f).is_file():
            pytest.skip(f"{f} missing in the shared folder")
    return d


def fake_result(pose3d_camera, F):
    """A :class:`LiftResult` holding ``pose3d_camera``, every frame converged, other fields
    None (whatever fields the result has)."""
    fields = dict.fromkeys(lift_module.LiftResult._fields)
    fields.update(pose3d_camera=pose3d_camera, iterations=np.ones(F), converged=np.ones(F, bool))
    return lift_module.LiftResult(**fields)


def crude_dictionary(poses, skeleton, K=40, Kv=6, seed=0):
    """Normalised poses as sparse atoms plus their top principal components as dense atoms."""
    Y = poses - poses.mean(axis=2, keepdims=True)
    Y = Y / np.sqrt((Y ** 2).mean(axis=(1, 2), keepdims=True))
    Bu = Y[np.random.default_rng(seed).choice(len(Y), min(K, len(Y)), replace=False)]
    flat = (Y - Y.mean(0)).reshape(len(Y), -1)
    Bv = np.linalg.svd(flat, full_matrices=False)[2][:Kv].reshape(Kv, 3, -1)
    return Dictionary.from_arrays(Bu, Bv, skeleton=skeleton)


def test_cmu_set(data):
    ps = P.build_cmu(data / "cmu/positions_3d.npz")
    assert ps.num_frames == 7693 and ps.skeleton == "cmu15"
    np.testing.assert_allclose(ps.x2d, ps.gt3d[:, :2])       # orthographic, no noise
    np.testing.assert_allclose(ps.gt3d[:, :, 0], 0.0, atol=1e-9)
    sk = get_skeleton("cmu15")
    femur = np.linalg.norm(ps.gt3d[:, :, sk.index("LKnee")] - ps.gt3d[:, :, sk.index("LHip")], axis=1)
    assert 350 < femur.mean() < 500                          # mm
    # first frame of each sequence is seen from azimuth 0 (camera on world +x, image x = world y)
    first = np.flatnonzero(np.r_[True, ps.keys[1:] != ps.keys[:-1]])
    assert len(first) == 14
    noisy = P.build_cmu(data / "cmu/positions_3d.npz", noise_std=5.0, seed=1, stride=10)
    clean = P.build_cmu(data / "cmu/positions_3d.npz", stride=10)
    assert abs((noisy.x2d - clean.x2d).std() - 5.0) < 0.2
    np.testing.assert_array_equal(noisy.gt3d, clean.gt3d)
    sub = P.build_cmu(data / "cmu/positions_3d.npz", max_frames=100)
    assert sub.num_frames == 100 and set(sub.actions) == set(ps.actions)


def test_virtual_views_of_a_3d_file(tmp_path):
    """Random orthographic cameras on CMU-layout 3D: the 2D is the camera-frame 3D's first two
    rows, each pose seen by views_per_pose cameras, seeded, and the test split's NaN frames
    (never asked for) are never read."""
    from sdm_jax.data import cmu

    path = write_tiny_cmu(tmp_path / "positions_3d.npz")
    seqs = cmu.load_sequences(path, split="train")
    ps = P.build_virtual("cmu", path, subjects=["train"], views_per_pose=3, seed=4)
    n = sum(q.positions.shape[0] for q in seqs)
    assert ps.num_frames == 3 * n and ps.skeleton == "cmu15" and set(ps.views) == {"virtual"}
    np.testing.assert_allclose(ps.x2d, ps.gt3d[:, :2])
    np.testing.assert_allclose(ps.gt3d[:, :, 0], 0.0, atol=1e-9)           # root-centred
    np.testing.assert_array_equal(ps.mm_per_unit, 1.0)
    assert np.isfinite(ps.gt3d).all()
    # each frame is a rotation of its world pose (mm): same bone lengths, another camera
    world = (seqs[0].positions - seqs[0].positions[:, :, :1]) * 1000.0         # float32 file
    T = world.shape[0]
    for v in range(3):
        cam = ps.gt3d[v * T:(v + 1) * T]
        np.testing.assert_allclose(np.linalg.norm(cam, axis=1), np.linalg.norm(world, axis=1),
                                   rtol=1e-6)
    first = ps.gt3d[[0, T, 2 * T]]
    assert np.abs(first[0] - first[1]).max() > 10 and np.abs(first[1] - first[2]).max() > 10
    assert list(ps.keys[:T]) == [seqs[0].key] * T
    again = P.build_virtual("cmu", path, subjects="train", views_per_pose=3, seed=4)
    np.testing.assert_array_equal(again.x2d, ps.x2d)
    other = P.build_virtual("cmu", path, subjects="train", views_per_pose=3, seed=5)
    assert np.abs(other.x2d - ps.x2d).max() > 10
    noisy = P.build_virtual("cmu", path, subjects="train", seed=4, noise_std=5.0,
                            max_frames=20)
    assert noisy.num_frames == 20 and noisy.settings["noise_std_mm"] == 5.0
    assert 3.0 < np.std(noisy.x2d - noisy.gt3d[:, :2]) < 7.0
    # mirror: about half the views show the mirror image, in 2D and 3D alike; a view's pose is
    # then a rotation of the mirrored world pose, never of the pose itself
    from sdm_jax.augment import mirror

    mir = P.build_virtual("cmu", path, subjects="train", views_per_pose=3, seed=4, mirror=True)
    assert mir.settings["mirror"] and not ps.settings["mirror"]
    np.testing.assert_allclose(mir.x2d, mir.gt3d[:, :2])
    same = np.isclose(mir.gt3d, ps.gt3d, atol=1e-6).all(axis=(1, 2))
    assert 0.3 < 1 - same.mean() < 0.7
    world_m = mirror(world, "cmu15")
    for f in np.flatnonzero(~same[:T])[:3]:
        q = mir.gt3d[f]
        R = np.linalg.lstsq(world_m[f].T, q.T, rcond=None)[0].T       # q = R @ mirrored world
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-4)
        assert np.linalg.det(R) > 0
    for bad, match in (({"views_per_pose": 0}, "views_per_pose"),
                       ({"elevation_deg": (10, -10)}, "elevation_deg"),
                       ({"subjects": ["nope"]}, "no sequences in split 'nope'")):
        with pytest.raises(ValueError, match=match):
            P.build_virtual("cmu", path, **{"subjects": ["train"], **bad})
    with pytest.raises(ValueError, match="unknown protocol"):
        P.build_virtual("mpii", path)


def test_h36m_set(data):
    path = data / "h36m/positions_3d_10hz.npz"
    ps = P.build_h36m(path, stride=20)
    assert ps.settings["subjects"] == ["S9"] and len(set(ps.views)) == 4
    assert set(ps.actions) == {"Directions", "Discussion", "Eating", "Greeting", "Phoning",
                               "Photo", "Posing", "Purchases", "Sitting", "SittingDown",
                               "Smoking", "Waiting", "WalkDog", "Walking", "WalkTogether"}
    one = P.build_h36m(path, views=["2"], stride=20)
    assert set(one.views) == {"55011271"} and one.num_frames * 4 == ps.num_frames
    assert (ps.mm_per_unit > 2).all() and (ps.mm_per_unit < 10).all()   # Z / f: 3-7 m / 1150 px
    # pixels are the perspective image of the camera-frame truth: relative to the root,
    # u - u_root ~ (x - x_root) / (Z_root / f) for a body much shallower than its distance
    rel_px = ps.x2d - ps.x2d[:, :, :1]
    rel_mm = ps.gt3d[:, :2] / ps.mm_per_unit[:, None, None]
    assert np.median(np.abs(rel_px - rel_mm)) < 3.0
    with pytest.raises(ValueError, match="unknown camera '7'"):
        P.build_h36m(path, views=["7"], stride=50)
    with pytest.raises(ValueError, match=r"none of the subjects \['S2'\]"):
        P.build_h36m(path, subjects=["S2"])


def test_humaneva_set(data):
    path = data / "humaneva/data_3d_humaneva15.npz"
    with pytest.raises(ValueError, match="allow_pickle"):
        P.build_humaneva(path)
    ps = P.build_humaneva(path, allow_pickle=True)
    assert ps.num_frames == 558 + 317 + 433 + 393 + 412 + 396
    assert set(ps.actions) == {"Walking", "Jog"} and set(ps.views) == {"C1"}
    assert max(ps.settings["dlt_rms_px"].values()) < 2.0
    assert (ps.mm_per_unit > 0).all()
    rel_px = ps.x2d - ps.x2d[:, :, :1]
    rel_mm = ps.gt3d[:, :2] / ps.mm_per_unit[:, None, None]
    assert np.median(np.abs(rel_px - rel_mm)) < 3.0


def test_scoring_is_exact_for_a_perfect_lift(data, monkeypatch):
    ps = P.build_humaneva(data / "humaneva/data_3d_humaneva15.npz", allow_pickle=True,
                          max_frames=30)

    def perfect(x2d, dictionary, **kw):   # returns the truth in the input's 2D units
        return fake_result(ps.gt3d / ps.mm_per_unit[:, None, None] + 3.0, ps.num_frames)

    monkeypatch.setattr(lift_module, "lift", perfect)
    d = crude_dictionary(ps.gt3d, "humaneva15")
    r = P.evaluate(ps, d, "sdm", 0.1, 1.0)
    assert r["pa_mpjpe_mm"] < 1e-3 and r["n_mpjpe_mm"] < 1e-3 and r["mpjpe_mm"] < 1e-3
    assert sum(a["frames"] for a in r["per_action"].values()) == r["frames"] == 30
    assert r["cdf"]["thresholds_mm"][1] == 10 and r["cdf"]["pa_mpjpe"][1] == 1.0


@pytest.mark.slow  # the lift compiles for P = 17; test_cli runs the real lift by default
def test_evaluate_with_the_real_lift(data):
    ps = P.build_h36m(data / "h36m/positions_3d_10hz.npz", views=["1"], max_frames=8)
    d = crude_dictionary(P.build_h36m(data / "h36m/positions_3d_10hz.npz", views=["1"],
                                      stride=50).gt3d, "h36m17")
    r = P.evaluate(ps, d, "sdm", 0.1, 1.0, lift_options={"max_iter": 30})
    json.dumps(r)
    assert r["frames"] == 8
    assert list(r["per_joint"]["n_mpjpe_mm"]) == list(get_skeleton("h36m17").joint_names)
    for k in ("pa_mpjpe_mm", "n_mpjpe_mm", "mpjpe_mm"):
        assert np.isfinite(r[k]) and 0 < r[k] < 1000
    with pytest.raises(ValueError, match="does not fit the cmu protocol"):
        P.evaluate(P.build_cmu(data / "cmu/positions_3d.npz", max_frames=4), d, "sdm")


def test_cmu15_dictionary_on_h36m_through_the_correspondence(data, monkeypatch):
    ps = P.build_h36m(data / "h36m/positions_3d_10hz.npz", views=["3"], max_frames=5)
    seen = {}

    def fake(x2d, dictionary, **kw):
        seen["shape"] = x2d.shape
        return fake_result(np.zeros((5, 3, 15)), 5)

    monkeypatch.setattr(lift_module, "lift", fake)
    c = crude_dictionary(P.build_cmu(data / "cmu/positions_3d.npz", stride=50).gt3d, "cmu15")
    r = P.evaluate(ps, c, "sr", 0.1, 0.0)
    assert seen["shape"] == (5, 2, 15)
    assert list(r["per_joint"]["pa_mpjpe_mm"])[7] == "Neck"
    assert r["settings"]["eval_skeleton"] == "cmu15"


@pytest.fixture
def recording_lift(data, monkeypatch):
    """``(5 CMU frames, a crude cmu15 dictionary, the keywords of every lift call)``, with a lift
    that records its keywords and returns the translated truth."""
    ps = P.build_cmu(data / "cmu/positions_3d.npz", max_frames=5)
    seen = []

    def fake(x2d, dictionary, **kw):
        seen.append(kw)
        return fake_result(ps.gt3d + 1.0, 5)

    monkeypatch.setattr(lift_module, "lift", fake)
    d = crude_dictionary(P.build_cmu(data / "cmu/positions_3d.npz", stride=50).gt3d, "cmu15")
    return ps, d, seen


def test_evaluate_defaults_come_from_the_dictionary(recording_lift):
    """alpha / beta None: the dictionary's recorded values (else the package defaults), init
    DEFAULT_INIT; all three reach lift and the result's settings."""
    from sdm_jax.dictionary import DEFAULT_ALPHA, DEFAULT_BETA, DEFAULT_INIT

    ps, d, seen = recording_lift
    r = P.evaluate(ps, d)
    assert (seen[-1]["alpha"], seen[-1]["beta"], seen[-1]["init"]) == \
        (DEFAULT_ALPHA, DEFAULT_BETA, DEFAULT_INIT)
    assert r["settings"]["hyperparameters_source"] == "package default"
    tuned = d.with_hyperparameters(0.03, 3.0, "test grid")
    r = P.evaluate(ps, tuned, beta=5.0)
    assert (seen[-1]["alpha"], seen[-1]["beta"]) == (0.03, 5.0)
    assert (r["settings"]["alpha"], r["settings"]["beta"]) == (0.03, 5.0)
    assert r["settings"]["hyperparameters_source"] == "one given, the other: test grid"
    assert r["pa_mpjpe_mm"] < 1e-3          # a translated truth is a perfect lift


def test_evaluate_reports_the_bone_prior_lift_applies(recording_lift):
    """settings["bone_prior_applied"] is lift's choice: the recorded proportions by default,
    none when asked (by keyword or in an ``options`` object) or for the SR baseline; a
    sequence prior gets one person per sequence."""
    from sdm_jax.lift import LiftOptions

    ps, d, seen = recording_lift
    norm = d.metadata.get("normalisation", {})
    recorded = d.with_metadata(normalisation={**norm, "bone_proportions": [1 / 14] * 14})
    applied = lambda dic, method="sdm", **lo: P.evaluate(ps, dic, method, lift_options=lo)[
        "settings"]["bone_prior_applied"]
    assert applied(recorded) == "dictionary" and applied(d) is None
    assert applied(recorded, bone_prior=None) is None
    assert applied(recorded, options=LiftOptions(bone_prior=None)) is None
    assert applied(recorded, "sr") is None
    assert applied(recorded, bone_prior=[1.0] * 14) == "given proportions"
    assert applied(d, bone_prior="sequence") == "sequence"
    assert np.array_equal(seen[-1]["bone_groups"], ps.keys)
    assert seen[0]["bone_groups"] is None
