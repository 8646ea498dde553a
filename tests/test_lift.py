"""The front door: batching, dtypes, the NumPy reference, the objective from outside, bad input."""

import importlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sdm_jax import Dictionary, lift, sdm_objective
from sdm_jax.lift import learned_cameras, mean_shape_cameras, resolved_bone_prior, yaw_starts
from sdm_jax.solvers import alternating as alt
from tests._problems import unit_atoms
from tests.reference import numpy_sdm as ref

K, KV, P = 16, 8, 10
TIGHT = {"max_iter": 500, "tol": 1e-12, "inner_max_iter": 2000, "inner_tol": 1e-12}


@pytest.fixture(scope="module")
def problem():
    rng = np.random.default_rng(0)
    Bu, Bv = unit_atoms(rng, K, P), unit_atoms(rng, KV, P)
    cu = rng.normal(size=(6, K)) * (rng.random((6, K)) < 0.3) * 2
    Y = np.einsum("fk,kdp->fdp", cu, Bu) + np.einsum("fk,kdp->fdp", 0.2 * rng.normal(size=(6, KV)), Bv)
    Q = np.linalg.qr(rng.normal(size=(6, 3, 3)))[0]
    X = np.einsum("fij,fjp->fip", Q[:, :2], Y) + 0.02 * rng.normal(size=(6, 2, P)) + 5.0
    return {"Bu": Bu, "Bv": Bv, "X": X}


def _dict(pr, dtype=None):
    return Dictionary.from_arrays(pr["Bu"], pr["Bv"], skeleton="test", dtype=dtype)


def test_batch_equals_frame_by_frame(problem):
    # a single frame runs in a one-slot program of its own (engine.bucket), the batch in 16
    with jax.enable_x64(True):
        d = _dict(problem)
        batch = lift(problem["X"], d, alpha=0.05, beta=0.5, dtype="float64", **TIGHT)
        for f in (0, 3):
            one = lift(problem["X"][f], d, alpha=0.05, beta=0.5, dtype="float64", **TIGHT)
            np.testing.assert_allclose(one.pose3d[0], batch.pose3d[f], atol=1e-7)
            np.testing.assert_allclose(one.rotation[0], batch.rotation[f], atol=1e-7)


def test_one_frame_is_one_block_call(problem, monkeypatch):
    """One frame runs to its end in one call of the block program, not a call (and a host round
    trip) every ``block`` steps. (The programs of test_batch_equals_frame_by_frame.)"""
    lift_module = importlib.import_module("sdm_jax.lift")
    block, calls = lift_module._sdm_block, []

    def counted(*args, **kwargs):
        calls.append(1)
        return block(*args, **kwargs)

    monkeypatch.setattr(lift_module, "_sdm_block", counted)
    with jax.enable_x64(True):
        one = lift(problem["X"][0], _dict(problem), alpha=0.05, beta=0.5, dtype="float64",
                   **TIGHT)
    assert int(one.iterations[0]) > lift_module.LiftOptions().checked().block and one.converged[0]
    assert len(calls) == 1


def test_matches_numpy_reference(problem):
    """An independent float64 NumPy implementation of Algorithm 1 gives the same answer
    (``anderson=0``: the plain alternation the reference implements; the accelerated loop may
    end in a different local minimum of this non-convex problem)."""
    with jax.enable_x64(True):
        d = _dict(problem)
        res = lift(problem["X"], d, alpha=0.05, beta=0.5, dtype="float64", normalize=False,
                   anderson=0, **TIGHT)
    for f in range(3):
        r = ref.solve_frame(problem["X"][f], problem["Bu"], problem["Bv"], 0.05, 0.5,
                            max_iter=500, tol=1e-12)
        np.testing.assert_allclose(res.objective[f], r["objective"], rtol=1e-7)
        np.testing.assert_allclose(res.pose3d[f], r["Y"], atol=1e-5)


def test_float32_agrees_with_float64(problem):
    """Plain alternation (``anderson=0``): the accelerated loop's path depends on rounding (a
    proposal accepted or not), so on this non-convex problem float32 and float64 can end in
    different local minima from the same start (docs/performance.md, "What makes it fast")."""
    d32 = _dict(problem, dtype=jnp.float32)
    r32 = lift(problem["X"], d32, alpha=0.05, beta=0.5, max_iter=500, tol=1e-7, anderson=0)
    with jax.enable_x64(True):
        r64 = lift(problem["X"], _dict(problem), alpha=0.05, beta=0.5, dtype="float64",
                   anderson=0, **TIGHT)
    assert r32.pose3d.dtype == np.float32 and r64.pose3d.dtype == np.float64
    # float32 stops at a relative objective change near its rounding level; the poses agree
    # to a small fraction of their size (stated tolerance: 1e-3 relative RMS)
    rms = np.sqrt(np.mean(r64.pose3d**2))
    err = np.sqrt(np.mean((r32.pose3d - r64.pose3d) ** 2, axis=(1, 2))) / rms
    assert np.median(err) < 1e-3, err


def test_objective_checkable_from_outside(problem):
    with jax.enable_x64(True):
        d = _dict(problem)
        X = problem["X"] - problem["X"].mean(axis=2, keepdims=True)
        res = lift(X, d, alpha=0.05, beta=0.5, dtype="float64", normalize=False, max_iter=50)
        for f in range(2):
            val = sdm_objective(jnp.asarray(X[f]), jnp.asarray(res.rotation[f]),
                                jnp.asarray(res.coef_sparse[f]), jnp.asarray(res.coef_dense[f]),
                                d.Bu, d.Bv, 0.05, 0.5)
            np.testing.assert_allclose(float(val), res.objective[f], rtol=1e-10)
            np.testing.assert_allclose(res.rotation[f] @ res.rotation[f].T, np.eye(2), atol=1e-10)


def test_zero_weight_joints_are_ignored(problem):
    with jax.enable_x64(True):
        d = _dict(problem)
        w = np.ones(P)
        w[[2, 7]] = 0.0
        X2 = problem["X"].copy()
        X2[:, :, [2, 7]] += 100.0 * np.random.default_rng(1).normal(size=(6, 2, 2))
        a = lift(problem["X"], d, alpha=0.05, beta=0.5, weights=w, dtype="float64", **TIGHT)
        b = lift(X2, d, alpha=0.05, beta=0.5, weights=w, dtype="float64", **TIGHT)
        np.testing.assert_allclose(a.pose3d, b.pose3d, atol=1e-8)


def test_multistart_never_worse_than_any_start(problem):
    d = _dict(problem, dtype=jnp.float32)
    ms = lift(problem["X"], d, alpha=0.05, beta=0.5, init="multistart", n_starts=4, max_iter=200)
    singles = []
    for R0 in yaw_starts(4):
        single = lift(problem["X"], d, alpha=0.05, beta=0.5, init=R0, max_iter=200)
        # the same start in a different batch rounds differently in float32, and the stopping
        # rule (relative change 1e-6) fixes the final objective only to about 1e-5
        assert np.all(ms.objective <= single.objective * (1 + 1e-5) + 1e-7)
        singles.append(single.objective)
    # the starts are really used: on these frames they reach different minima
    assert np.ptp(np.array(singles), axis=0).max() > 1e-3


def test_sr_method_uses_one_dictionary(problem):
    d = _dict(problem, dtype=jnp.float32)
    r = lift(problem["X"], d, alpha=0.05, method="sr", max_iter=100)
    assert r.coef_dense.shape == (6, 0) and r.coef_sparse.shape == (6, K)
    sr_only = Dictionary.from_arrays(problem["Bu"], None, skeleton="test", dtype=jnp.float32)
    r2 = lift(problem["X"], sr_only, alpha=0.05, method="sr", max_iter=100)
    np.testing.assert_allclose(r.pose3d, r2.pose3d, atol=1e-5)
    with pytest.raises(ValueError, match="deformation part"):
        lift(problem["X"], sr_only, method="sdm")


@pytest.mark.parametrize("bad, match", [
    (np.zeros((3, 2, 5, 1)), "rank"),
    (np.zeros((4, 3, P)), r"\(F, 2, P\)"),
    (np.zeros((4, P, 2)), "looks like"),
    (np.zeros((0, 2, P)), "empty"),
    (np.zeros((2, 2, P - 1)), "dictionary"),
    (np.zeros((2, 2, 2)), "at least 3"),
    (np.ones((2, 2, P)), "coincident"),
    (np.full((2, 2, P), np.nan), "non-finite"),
    (np.where(np.eye(2, P, dtype=bool)[None], np.inf, 1.0) + np.arange(P), "non-finite"),
])
def test_bad_input_shapes_and_values(problem, bad, match):
    d = _dict(problem, dtype=jnp.float32)
    with pytest.raises(ValueError, match=match):
        lift(bad, d)


def _with_mean(pr, mean):
    return Dictionary.from_arrays(pr["Bu"], pr["Bv"], skeleton="test", dtype=jnp.float32,
                                  metadata={"normalisation": {"mean_shape": mean}})


def test_mean_start_fits_the_mean_shape_and_auto_picks_it():
    # the shipped dictionary's atoms with joint weights: the programs the weighted
    # console-script lifts and lift_sequence's tests run, not ones of this file's own. The
    # recorded mean shape is a random combination of the atoms
    shipped = Dictionary.default("sdm")
    P15 = shipped.Bu.shape[2]
    rng = np.random.default_rng(5)
    mean = np.einsum("k,kdp->dp", rng.normal(size=shipped.K), np.asarray(shipped.Bu, np.float64))
    mean -= mean.mean(axis=1, keepdims=True)        # float32 atoms are zero-mean to rounding
    d = Dictionary.from_arrays(shipped.Bu, shipped.Bv, skeleton=shipped.skeleton,
                               metadata={"normalisation": {"mean_shape": mean.tolist()}})
    Q = np.linalg.qr(rng.normal(size=(4, 3, 3)))[0]
    Q *= np.sign(np.linalg.det(Q))[:, None, None]
    X = 3.0 * np.einsum("fij,jp->fip", Q[:, :2], mean) + 7.0   # views of the mean, any scale
    # weighted frames take the weighted fit; a missing joint does not break it
    w = np.ones((4, P15))
    w[:, 0] = 0.0
    X[:, :, 0] += 50.0                                         # the missing joint is garbage
    # a start, not a solve: its few scale rounds leave the rotation near the truth (largest
    # entry error over 30 random means of these atoms: median 4e-4, 1.5e-2 for this one, 4 of 30
    # above 1e-2, worst 0.24; test_solvers_rotation checks the converged fit exactly).
    # The default starts, lift's: the identity, plus the rotation step's Procrustes and
    # least-squares cameras of the data
    np.testing.assert_allclose(mean_shape_cameras(X, w, mean, dtype=jnp.float32), Q[:, :2],
                               atol=2e-2)
    kw = {"alpha": 0.05, "beta": 0.5, "max_iter": 50, "weights": w}
    r = lift(X, d, init="mean", **kw)
    np.testing.assert_array_equal(lift(X, d, **kw).rotation, r.rotation)   # init="auto"
    # init="mean" is exactly a start from those cameras (fitted to the frames lift solves:
    # without normalize these are the inputs as given)
    raw = lift(X, d, init="mean", normalize=False, **kw)
    given = lift(X, d, init=mean_shape_cameras(X, w, mean, dtype=jnp.float32),
                 normalize=False, **kw)
    np.testing.assert_array_equal(given.rotation, raw.rotation)
    plain = Dictionary.from_arrays(d.Bu, d.Bv, skeleton=d.skeleton)  # no mean: auto = identity
    np.testing.assert_array_equal(lift(X, plain, **kw).rotation,
                                  lift(X, plain, init="identity", **kw).rotation)


def test_learned_start_is_a_start_from_the_networks_cameras_and_auto_picks_it():
    # the shipped atoms and the weighted kernel, as the mean-start test above (the same programs)
    shipped = Dictionary.default("sdm")
    P15 = shipped.num_joints
    rng = np.random.default_rng(6)
    layers = (rng.normal(size=(3 * P15, 8)), rng.normal(size=8), rng.normal(size=(8, 6)),
              rng.normal(size=6))
    d = shipped.with_camera_start(layers, {"note": "random weights"})
    X = rng.normal(size=(4, 2, P15)) * 40.0 + 300.0
    w = np.ones((4, P15))
    w[:, 0] = 0.0
    kw = {"alpha": 0.05, "beta": 0.5, "max_iter": 50, "weights": w}
    R0 = learned_cameras(X, w, d.camera_start, dtype=jnp.float32)
    np.testing.assert_allclose(np.einsum("fij,fkj->fik", R0, R0),
                               np.broadcast_to(np.eye(2), (4, 2, 2)), atol=1e-12)
    r = lift(X, d, init="learned", normalize=False, **kw)
    given = lift(X, d, init=R0, normalize=False, **kw)
    np.testing.assert_array_equal(r.rotation, given.rotation)
    np.testing.assert_array_equal(lift(X, d, **kw).rotation,
                                  lift(X, d, init="learned", **kw).rotation)     # auto
    with pytest.raises(ValueError, match="start camera network"):
        lift(X, shipped.with_camera_start(None), init="learned", **kw)


def test_mean_start_bad_metadata(problem):
    with pytest.raises(ValueError, match="mean training shape"):
        lift(problem["X"], _dict(problem, dtype=jnp.float32), init="mean")
    with pytest.raises(ValueError, match=r"mean_shape must be a finite \(3, 10\)"):
        lift(problem["X"], _with_mean(problem, np.zeros((3, 4)).tolist()), init="mean")
    with pytest.raises(ValueError, match="finite"):
        lift(problem["X"], _with_mean(problem, [[float("nan")] * P] * 3), init="auto")
    with pytest.raises(ValueError, match="numeric"):
        lift(problem["X"], _with_mean(problem, "abc"), init="mean")


def test_bad_arguments(problem):
    d = _dict(problem, dtype=jnp.float32)
    X = problem["X"]
    for kw, match in [({"alpha": -1}, "alpha"), ({"beta": -0.1}, "beta"),
                      ({"beta": float("nan")}, "beta"), ({"method": "magic"}, "method"),
                      ({"init": "psychic"}, "init"), ({"max_iter": 0}, "max_iter"),
                      ({"weights": -np.ones(P)}, "weights"),
                      ({"weights": np.ones(P - 1)}, "weights"),
                      ({"weights": np.eye(1, P).repeat(6, 0)}, "fewer than 3"),
                      ({"init": np.ones((2, 3))}, "orthonormal"),
                      ({"rotation": "nope"}, "rotation"), ({"anderson": -1}, "anderson"),
                      ({"anderson": 1.5}, "anderson"), ({"working_set": -2}, "working_set")]:
        with pytest.raises(ValueError, match=match):
            lift(X, d, **kw)
    with pytest.raises(TypeError, match="Dictionary"):
        lift(X, problem["Bu"])
    if not jax.config.jax_enable_x64:
        with pytest.raises(ValueError, match="jax_enable_x64"):
            lift(X, d, dtype="float64")


# slow: the beta = 0 (eigh metric) program at the shipped size, which no other test runs
@pytest.mark.slow
def test_no_nan_when_the_dense_part_explains_everything():
    # alpha = beta = 0: the ridge metric vanishes on the data's span, so the lasso Hessian is
    # rounding noise; from this frame's mean-shape camera 1 / L once blew the codes up to NaN
    from importlib import resources

    with resources.as_file(resources.files("sdm_jax") / "assets" /
                           "example_cmu_walking.npz") as p:
        x2d = np.load(p, allow_pickle=False)["x2d"][32:33]
    d = Dictionary.default("sdm")
    # the working-set lasso (the default); FISTA on all atoms takes the same guard
    r = lift(x2d, d, alpha=0.0, beta=0.0, init="mean", max_iter=3)
    assert np.all(np.isfinite(r.pose3d)) and np.all(np.isfinite(r.coef_sparse))
    assert r.objective.max() < 1e-5      # the dense part fits the 2D exactly


def test_the_cached_start_is_alt_init_on_the_host():
    # lift builds the identity start once per shape (solve_frames), not eagerly per call
    lift_module = importlib.import_module("sdm_jax.lift")
    for dtype, x64 in (("float32", False), ("float64", True)):
        with jax.enable_x64(x64):
            atoms = alt.Atoms.build(jnp.ones((4, 3, 5), dtype), jnp.ones((2, 3, 5), dtype))
            ref = alt.init(atoms, dtype, alt.Config())
            row = lift_module._start_row(4, 2, dtype, alt.Config().anderson)
        assert row is lift_module._start_row(4, 2, dtype, alt.Config().anderson)
        for a, b in zip(row, ref, strict=True):
            assert isinstance(a, np.ndarray) and not a.flags.writeable
            assert a.dtype == b.dtype
            np.testing.assert_array_equal(a, np.asarray(b))


# -- the bone prior ---------------------------------------------------------------------------
@pytest.fixture(scope="module")
def walking():
    from tests._problems import example_frames

    return example_frames(32), Dictionary.default("sdm")


def _proportions(res):
    from sdm_jax.skeletons import bone_lengths

    L = bone_lengths(res.pose3d, "cmu15")
    return L / L.sum(axis=1, keepdims=True)


def test_sequence_bone_prior_pulls_every_frame_to_one_set_of_proportions(walking):
    from sdm_jax.skeletons import bone_proportions

    x, d = walking
    plain = lift(x, d)
    res = lift(x, d, bone_prior="sequence")
    target = bone_proportions(plain.pose3d, "cmu15")
    assert res.pose3d.shape == plain.pose3d.shape and np.all(np.isfinite(res.pose3d))
    before = np.abs(_proportions(plain) - target).mean()
    after = np.abs(_proportions(res) - target).mean()
    assert after < 0.75 * before
    # it refines the SDM solution: the 2D fit stays close (normalised units)
    r = np.einsum("fij,fjp->fip", res.rotation, res.pose3d) - (x - res.centre[:, :, None])
    r0 = np.einsum("fij,fjp->fip", plain.rotation, plain.pose3d) - (x - plain.centre[:, :, None])
    rms = lambda a: np.sqrt(np.mean((a - a.mean(axis=2, keepdims=True)) ** 2))
    assert rms(r) < 2.0 * rms(r0) + 0.01 * np.ptp(x[:, 1], axis=1).mean()
    np.testing.assert_array_equal(res.iterations, plain.iterations)


# slow: lifting 16 frames alone runs the solver in programs no other default test compiles
@pytest.mark.slow
def test_given_proportions_and_groups(walking):
    from sdm_jax.skeletons import bone_proportions

    x, d = walking
    plain = lift(x, d)
    props = bone_proportions(plain.pose3d, "cmu15")
    # given proportions equal to the sequence's estimate, at its weight: the same refinement
    np.testing.assert_allclose(lift(x, d, bone_prior=props, bone_weight=10.0).pose3d,
                               lift(x, d, bone_prior="sequence").pose3d, rtol=1e-5, atol=1e-3)
    # two people, each its own estimate: the same as lifting each alone. In float64: 16 and 32
    # frames run the refinement in programs of 16 and 64 slots, and its 800 step-size tests
    # can turn float32 rounding into a millimetre
    two = np.concatenate([x[:16], x[16:]])
    with jax.enable_x64(True):
        both = lift(two, d, bone_prior="sequence", bone_groups=np.repeat(["a", "b"], 16),
                    dtype=jnp.float64)
        alone = lift(x[16:], d, bone_prior="sequence", dtype=jnp.float64)
    np.testing.assert_allclose(both.pose3d[16:], alone.pose3d, rtol=1e-5, atol=1e-3)


def test_the_dictionarys_recorded_proportions(walking):
    x, d = walking
    props = np.random.default_rng(0).uniform(0.5, 1.5, 14)
    meta = d.metadata
    recorded = d.with_metadata(normalisation={**meta["normalisation"],
                                              "bone_proportions": props.tolist()})
    given = lift(x, d, bone_prior=props).pose3d
    np.testing.assert_array_equal(lift(x, recorded, bone_prior="dictionary").pose3d, given)
    bare = d.with_metadata(normalisation={k: v for k, v in meta["normalisation"].items()
                                          if k != "bone_proportions"})
    with pytest.raises(ValueError, match="records no bone proportions"):
        lift(x, bare, bone_prior="dictionary")
    # the default ("auto") takes the recorded proportions, and none where there are none
    plain = lift(x, bare, bone_prior=None).pose3d
    np.testing.assert_array_equal(lift(x, recorded).pose3d, given)
    np.testing.assert_array_equal(lift(x, bare).pose3d, plain)
    assert np.abs(given - plain).max() > 1e-3
    assert (resolved_bone_prior("auto", recorded), resolved_bone_prior("auto", bare)) == (
        "dictionary", None)
    # the baselines stay the papers' methods; the shipped file records no proportions (its
    # default stays the SDM alone, docs/accuracy-gap.md 5g)
    assert resolved_bone_prior("auto", recorded, "sr") is None
    assert resolved_bone_prior("auto", Dictionary.default("sdm")) is None
    assert resolved_bone_prior("sequence", bare) == "sequence"


def test_bone_weight_defaults_by_kind():
    from sdm_jax.lift import BONE_WEIGHTS, LiftOptions

    assert LiftOptions(bone_prior="sequence").checked().bone_weight == BONE_WEIGHTS["sequence"]
    for prior in ("dictionary", np.ones(14)):
        assert LiftOptions(bone_prior=prior).checked().bone_weight == BONE_WEIGHTS["population"]
    assert LiftOptions(bone_prior="sequence", bone_weight=2.0).checked().bone_weight == 2.0


def test_bone_prior_refusals(walking, problem):
    x, d = walking
    for kw, match in [({"bone_prior": "sometimes"}, "unknown bone_prior"),
                      ({"bone_prior": np.ones(3)}, "14 bones"),
                      ({"bone_prior": -np.ones(14)}, "positive bone proportions"),
                      ({"bone_prior": np.full(14, np.nan)}, "bone_prior"),
                      ({"bone_prior": "sequence", "bone_weight": 0.0}, "bone_weight"),
                      ({"bone_prior": "sequence", "method": "convex"}, "method 'sdm' or 'sr'"),
                      ({"bone_groups": np.zeros(32)}, "only with bone_prior='sequence'"),
                      ({"bone_prior": np.ones(14), "bone_groups": np.zeros(32)},
                       "only with bone_prior='sequence'"),
                      ({"bone_prior": "sequence", "bone_groups": np.zeros(5)},
                       "one label per frame")]:
        with pytest.raises(ValueError, match=match):
            lift(x, d, **kw)
    with pytest.raises(ValueError, match="skeleton"):
        lift(problem["X"], _dict(problem), bone_prior="sequence")


def _assert_close_to_the_hand_average(got, want, own):
    """The frames and their mirror images are lifted as one batch of 2F: float32 rounds it
    differently from two batches of F, so the solves agree to their tolerance, not bit for
    bit: here the average moves the joints 2 mm on average, the rounding 0.004-0.04 mm."""
    err = np.abs(got - want)
    assert err.mean() < 0.05 * np.abs(want - own).mean() and err.max() < 2.0


def test_flip_average_is_the_mean_with_the_mirror_images_lift(walking):
    """flip_average=True: the frame's own lift averaged with its mirror image's, mirrored back
    (compared with the two lifts done by hand); "auto" follows the learning recipe's mirror."""
    from sdm_jax import mirror, uses_flip_average
    from sdm_jax.skeletons import get_skeleton

    x, d = walking
    perm = get_skeleton("cmu15").mirror_permutation()
    w = np.ones((x.shape[0], 15))
    w[3, 4] = 0.0                         # a missing joint follows its frame into the mirror
    own = lift(x, d, weights=w)
    twin = lift(mirror(x, "cmu15"), d, weights=w[:, perm])
    res = lift(x, d, weights=w, flip_average=True)
    want = 0.5 * (own.pose3d_camera + mirror(twin.pose3d_camera, "cmu15"))
    _assert_close_to_the_hand_average(res.pose3d_camera, want, own.pose3d_camera)
    # the other fields are the frame's own solve's; pose3d is the mean in the body frame
    np.testing.assert_allclose(res.rotation, own.rotation, atol=1e-2)
    np.testing.assert_allclose(res.coef_sparse, own.coef_sparse, atol=5e-2)
    Q = np.concatenate([res.rotation, np.cross(res.rotation[:, 0], res.rotation[:, 1])[:, None]],
                       axis=1)
    np.testing.assert_allclose(np.einsum("fij,fjp->fip", Q, res.pose3d), res.pose3d_camera,
                               atol=1e-3)
    assert np.abs(res.pose3d_camera - own.pose3d_camera).max() > 1e-2
    # auto: on for a dictionary whose learning recipe asks for it, with method sdm
    mirrored = d.with_metadata(recipe={"flip_average": True})
    assert uses_flip_average(mirrored) and not uses_flip_average(d)
    assert not uses_flip_average(mirrored, "sr") and not uses_flip_average(mirrored, "sdm", False)
    np.testing.assert_array_equal(lift(x, mirrored, weights=w).pose3d_camera, res.pose3d_camera)
    np.testing.assert_array_equal(lift(x, d, weights=w).pose3d_camera, own.pose3d_camera)


def test_flip_average_keeps_the_mirror_images_apart_in_the_sequence_prior(walking):
    """With ``bone_prior="sequence"`` each person's mirror image is a person of its own: the
    average equals the two lifts done by hand, each estimating its own proportions."""
    from sdm_jax import mirror

    x, d = walking
    groups = np.repeat(["a", "b"], x.shape[0] // 2)
    kw = {"bone_prior": "sequence", "bone_groups": groups}
    own, twin = lift(x, d, **kw), lift(mirror(x, "cmu15"), d, **kw)
    want = 0.5 * (own.pose3d_camera + mirror(twin.pose3d_camera, "cmu15"))
    _assert_close_to_the_hand_average(lift(x, d, flip_average=True, **kw).pose3d_camera, want,
                                      own.pose3d_camera)


def test_flip_average_refusals(walking, problem):
    x, d = walking
    with pytest.raises(ValueError, match="flip_average must be 'auto', True or False"):
        lift(x, d, flip_average="yes")
    with pytest.raises(ValueError, match="flip_average applies to method 'sdm' or 'sr'"):
        lift(x, d, method="convex", flip_average=True)
    with pytest.raises(ValueError, match="left and right"):
        lift(problem["X"], _dict(problem), flip_average=True)


def test_flip_average_mirrors_given_cameras_and_stays_out_of_the_sequence_start(walking,
                                                                               monkeypatch):
    """Starting cameras go into the mirror as ``diag(-1, 1) R diag(-1, 1, 1)``; lift_sequence's
    joint solve starts from codes and cameras, so its start skips the average unless asked."""
    from sdm_jax import lift_sequence, mirror

    lift_module = importlib.import_module("sdm_jax.lift")

    x, d = walking
    x = x[:4]
    R = np.tile(np.eye(3)[:2], (4, 1, 1))
    Rm = R * np.array([[-1.0], [1.0]]) * np.array([-1.0, 1.0, 1.0])
    own, twin = lift(x, d, init=R), lift(mirror(x, "cmu15"), d, init=Rm)
    _assert_close_to_the_hand_average(
        lift(x, d, init=R, flip_average=True).pose3d_camera,
        0.5 * (own.pose3d_camera + mirror(twin.pose3d_camera, "cmu15")), own.pose3d_camera)
    seen = []

    def record(*args, **kw):
        seen.append(kw.get("flip_average", "auto"))
        raise RuntimeError("recorded")

    monkeypatch.setattr(lift_module, "lift", record)
    for kw in ({"smoothness": 1.0}, {"smoothness": 0.0}, {"smoothness": 1.0, "flip_average": True}):
        with pytest.raises(RuntimeError, match="recorded"):
            lift_sequence(x, d, **kw)
    assert seen == [False, "auto", True]
