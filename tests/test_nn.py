"""The SDMLayer Equinox module: shapes, gradients to every parameter, and the training loop.

Compiling the implicit solver dominates this file, so every test runs at one set of shapes
(K = 8, Kv = 3, P = 9, four training and four validation frames, batches of 4). The training
step (``fit`` traces ``train_hyper`` and the step size and always passes start cameras, so
every ``fit`` call reuses it) compiles for 35-50 s, so the training tests run with the slow
marker, with the batched solve that ``fit``'s validation runs; the default suite checks the
layer's start cameras, shapes and refusals.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from sdm_jax import Dictionary
from sdm_jax.camera import complete_rotation
from sdm_jax.dictionary import DEFAULT_ALPHA, DEFAULT_BETA
from sdm_jax.nn import SDMLayer, _mean_pa_mpjpe, _solve_frames, fit
from tests._problems import synthetic_frames

LR = 0.05
EYE = np.tile(np.eye(2, 3, dtype=np.float32), (4, 1, 1))


@pytest.fixture(scope="module")
def problem():
    """Training ``(4, 2, 9)``/``(4, 3, 9)`` pairs, validation pairs, and a perturbed start layer."""
    x2d, gt, Bu, Bv = synthetic_frames(3, F=8)
    rng = np.random.default_rng(3)
    start = SDMLayer.from_dictionary(
        Dictionary.from_arrays(Bu + 0.2 * rng.standard_normal(Bu.shape), Bv), 0.1, 1.0).project()
    return x2d[:4], gt[:4], x2d[4:], gt[4:], start


@pytest.fixture(scope="module")
def one_step(problem):
    """One Adam step from ``start``: hyperparameters trained, frozen, and frozen from explicit
    identity start cameras (which is what ``R0=None`` means)."""
    x, g, _, _, start = problem
    kw = {"steps": 1, "learning_rate": LR, "batch_size": 4, "progress": False}
    return (fit(start, x, g, **kw), fit(start, x, g, train_hyper=False, **kw),
            fit(start, x, g, train_hyper=False, R0=EYE, **kw))


# slow: the layer's mean-shape start program (15 s on 2 cores); the shipped dictionary's
# default start is its network's, whose layer path the default suite checks
@pytest.mark.slow
def test_mean_shape_start_is_lifts_and_travels_with_the_dictionary(problem):
    """A dictionary that records a mean shape gives the layer lift's ``init="auto"`` start
    cameras, and ``to_dictionary`` records the shape and the layer's
    alpha/beta, so that ``lift`` with that dictionary's defaults solves the layer's problem."""
    from sdm_jax.lift import mean_shape, mean_shape_cameras

    x, g, _, _, start = problem
    assert start.mean_shape is None and start.start_cameras(jnp.asarray(x)) is None
    d = start.to_dictionary(skeleton="test", metadata={"normalisation": {
        "mean_shape": np.asarray(g[0]).tolist()}})
    layer = SDMLayer.from_dictionary(d)
    assert layer.mean_shape.shape == (3, 9)
    R = np.asarray(layer.start_cameras(jnp.asarray(x, jnp.float32)))
    ref = mean_shape_cameras(x, np.ones((4, 9)), mean_shape(d), dtype=jnp.float32)
    # lift re-orthonormalises its cameras in float64; the layer keeps the float32 fit
    np.testing.assert_allclose(R, ref, atol=1e-3)
    assert SDMLayer.from_dictionary(d, init="identity").mean_shape is None
    back = layer.to_dictionary(skeleton="test")
    np.testing.assert_allclose(mean_shape(back), mean_shape(d), atol=1e-6)
    assert back.hyperparameters["alpha"] == pytest.approx(float(layer.alpha))
    assert back.hyperparameters["beta"] == pytest.approx(float(layer.beta))
    with pytest.raises(ValueError, match="init must be"):
        SDMLayer.from_dictionary(d, init="psychic")


def test_learned_start_is_lifts_and_travels_with_the_dictionary(problem):
    """A dictionary with a start network gives the layer lift's ``init="learned"`` cameras (what
    ``"auto"`` picks), no gradient reaches the network, and fine-tuned copies keep it."""
    from sdm_jax.lift import learned_cameras

    x, _, _, _, start = problem
    rng = np.random.default_rng(0)
    net = (rng.normal(size=(27, 8)), rng.normal(size=8), rng.normal(size=(8, 6)),
           rng.normal(size=6))
    d = start.to_dictionary(skeleton="test").with_camera_start(net, {"note": "random"})
    layer = SDMLayer.from_dictionary(d)
    R = np.asarray(layer.start_cameras(jnp.asarray(x, jnp.float32)))
    np.testing.assert_allclose(R, learned_cameras(x, np.ones((4, 9)), d.camera_start), atol=1e-5)
    assert SDMLayer.from_dictionary(d, init="identity").camera_start is None
    back = layer.to_dictionary(skeleton="test")
    np.testing.assert_array_equal(np.asarray(back.camera_start[2]), np.asarray(d.camera_start[2]))
    grad = jax.grad(lambda m: jnp.sum(m.start_cameras(jnp.asarray(x, jnp.float32)) ** 2),
                    allow_int=True)(layer)
    assert all(float(jnp.abs(a).max()) == 0.0 for a in grad.camera_start)


# slow: differentiating the camera fit's loops compiles two more programs (about 20 s)
@pytest.mark.slow
def test_no_gradient_reaches_the_start_cameras(problem):
    x, g, _, _, start = problem
    d = start.to_dictionary(skeleton="test", metadata={"normalisation": {
        "mean_shape": np.asarray(g[0]).tolist()}})
    layer = SDMLayer.from_dictionary(d)
    grad = jax.grad(lambda m: jnp.sum(m.start_cameras(jnp.asarray(x, jnp.float32)) ** 2),
                    allow_int=True)(layer)
    assert float(jnp.abs(grad.mean_shape).max()) == 0.0


def test_layer_shapes_and_dtypes(problem):
    # abstract evaluation traces the whole solver without compiling it
    # (each trace takes seconds: one of the single-frame call, one of the batched solve)
    _, _, vx, _, start = problem
    one = eqx.filter_eval_shape(start, vx[0])
    assert one.shape == (3, 9) and one.dtype == jnp.float32
    s = eqx.filter_eval_shape(lambda m, x: m.solve(x), start, vx)
    assert (s.pose3d.shape, s.pose3d_camera.shape, s.R.shape) == ((4, 3, 9), (4, 3, 9), (4, 2, 3))
    assert (s.cu.shape, s.cv.shape) == ((4, 8), (4, 3))
    assert s.pose3d.dtype == s.pose3d_camera.dtype == jnp.float32


# slow: compiles the batched solve (about 50 s) beside the training step
@pytest.mark.slow
def test_camera_output_is_the_rotated_canonical_pose(problem):
    _, _, vx, _, start = problem
    s = _solve_frames(start, jnp.asarray(vx, jnp.float32), EYE)
    Q = jax.vmap(complete_rotation)(s.R)
    np.testing.assert_allclose(s.pose3d_camera, jnp.einsum("fij,fjp->fip", Q, s.pose3d),
                               atol=1e-5)


@pytest.mark.slow
def test_one_step_reaches_every_parameter(problem, one_step):
    """Float32 implicit gradients (the layer's solve) are finite and nonzero for every
    parameter: the float32 gradient check."""
    _, _, _, _, start = problem
    free, frozen, frozen_eye = one_step
    # Adam's first step moves a parameter by exactly lr * |g| / (|g| + 1e-8): lr for every
    # parameter whose gradient is finite and nonzero, 0 for a zero gradient
    for name in ("log_alpha", "log_beta"):
        moved = abs(float(getattr(free.layer, name)) - float(getattr(start, name)))
        assert moved == pytest.approx(LR, rel=1e-4), name
    for name in ("Bu", "Bv"):
        assert np.mean(np.abs(getattr(free.layer, name) - getattr(start, name))) > 0.2 * LR, name
        B = np.asarray(getattr(free.layer, name))
        np.testing.assert_allclose(B.mean(axis=2), 0.0, atol=1e-6)     # the atom constraint
        assert np.all(np.linalg.norm(B, axis=(1, 2)) <= 1 + 1e-5)
    # frozen hyperparameters stay exactly; the atoms' step does not depend on that choice
    assert float(frozen.layer.log_alpha) == float(start.log_alpha)
    assert float(frozen.layer.log_beta) == float(start.log_beta)
    np.testing.assert_allclose(frozen.layer.Bu, free.layer.Bu, rtol=1e-6, atol=1e-7)
    np.testing.assert_array_equal(frozen_eye.layer.Bu, frozen.layer.Bu)
    assert frozen.losses == free.losses == frozen_eye.losses
    d = free.layer.to_dictionary(skeleton="test")
    assert isinstance(d, Dictionary) and d.K == 8 and d.Kv == 3


@pytest.mark.slow
def test_fit_lowers_the_training_loss(problem, one_step):
    x, g, _, _, start = problem
    res = fit(start, x, g, steps=7, learning_rate=0.02, batch_size=4, progress=False)
    # one batch holds all four frames, so losses[k] is the training loss after k updates
    before, after = res.losses[0], res.losses[-1]
    assert len(res.losses) == 7 and res.best_step == 7 and res.validation == []
    assert before == one_step[0].losses[0]          # the starting layer's loss, either run
    assert after < 0.9 * before, (before, after)


# slow: compiles the batched solve of the validation frames (about 50 s)
@pytest.mark.slow
def test_fit_follows_a_schedule_and_keeps_the_best_validation_checkpoint(problem):
    x, g, vx, vg, start = problem
    # a zero first step must leave the parameters (and so the validation loss) unchanged
    res = fit(start, x, g, steps=3, learning_rate=optax.linear_schedule(0.0, LR, 1),
              batch_size=4, progress=False, validation=(vx, vg), eval_every=1)
    steps, losses = zip(*res.validation)
    assert steps == (0, 1, 2, 3)
    assert losses[1] == losses[0] and losses[2] != losses[1]
    assert res.best_step == steps[int(np.argmin(losses))]
    kept = _mean_pa_mpjpe(res.layer, _solve_frames(res.layer, jnp.asarray(vx, jnp.float32),
                                                   EYE), vg)
    assert kept == pytest.approx(min(losses), rel=1e-6)
    if res.best_step == 0:
        np.testing.assert_array_equal(res.layer.Bu, start.Bu)
    else:   # the kept layer is the one after best_step steps: rerun that many
        again = fit(start, x, g, steps=res.best_step,
                    learning_rate=optax.linear_schedule(0.0, LR, 1), batch_size=4,
                    progress=False)
        np.testing.assert_array_equal(res.layer.Bu, again.layer.Bu)


def test_from_dictionary_defaults_to_the_recorded_hyperparameters(problem):
    _, _, _, _, start = problem
    d = start.to_dictionary()
    plain = SDMLayer.from_dictionary(d)
    assert float(plain.alpha) == pytest.approx(DEFAULT_ALPHA)
    assert float(plain.beta) == pytest.approx(DEFAULT_BETA)
    tuned = SDMLayer.from_dictionary(d.with_hyperparameters(0.3, 4.0, "test"))
    assert (float(tuned.alpha), float(tuned.beta)) == pytest.approx((0.3, 4.0))
    mixed = SDMLayer.from_dictionary(d.with_hyperparameters(0.3, 4.0, "test"), beta=2.0)
    assert (float(mixed.alpha), float(mixed.beta)) == pytest.approx((0.3, 2.0))


def test_bad_inputs(problem):
    _, _, _, _, start = problem
    d = start.to_dictionary()
    with pytest.raises(ValueError, match="SDM Dictionary"):
        SDMLayer.from_dictionary(Dictionary.from_arrays(d.Bu))
    with pytest.raises(ValueError, match="> 0"):
        SDMLayer.from_dictionary(d, 0.0, 1.0)
    with pytest.raises(ValueError, match="output"):
        SDMLayer.from_dictionary(d, output="world")
    layer = SDMLayer.from_dictionary(d)
    with pytest.raises(ValueError, match="x2d must have shape"):
        layer(np.zeros((4, 2, 7)))
    with pytest.raises(ValueError, match="disagree"):
        fit(layer, np.zeros((4, 2, 9)), np.zeros((3, 3, 9)), steps=1, progress=False)
    with pytest.raises(ValueError, match="R0 must have shape"):
        layer.solve(np.zeros((4, 2, 9)), R0=np.zeros((3, 2, 3)))
    with pytest.raises(ValueError, match="R0 must have shape"):
        fit(layer, np.zeros((4, 2, 9)), np.zeros((4, 3, 9)), steps=1, progress=False,
            R0=np.zeros((4, 3, 3)))
    with pytest.raises(ValueError, match="orthonormal"):
        fit(layer, np.zeros((4, 2, 9)), np.zeros((4, 3, 9)), steps=1, progress=False,
            R0=np.zeros((4, 2, 3)))
    with pytest.raises(ValueError, match="validation must be"):
        fit(layer, np.zeros((4, 2, 9)), np.zeros((4, 3, 9)), steps=1, progress=False,
            validation=(np.zeros((4, 2, 9)),))
    with pytest.raises(ValueError, match="validation has 8 joints"):
        fit(layer, np.zeros((4, 2, 9)), np.zeros((4, 3, 9)), steps=1, progress=False,
            validation=(np.zeros((4, 2, 8)), np.zeros((4, 3, 8))))
    with pytest.raises(ValueError, match="validation R0 must have shape"):
        fit(layer, np.zeros((4, 2, 9)), np.zeros((4, 3, 9)), steps=1, progress=False,
            validation=(np.zeros((4, 2, 9)), np.zeros((4, 3, 9)), np.zeros((3, 2, 3))))
    with pytest.raises(ValueError, match="training x2d has 8 joints"):
        fit(layer, np.zeros((4, 2, 8)), np.zeros((4, 3, 8)), steps=1, progress=False)
