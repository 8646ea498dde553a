"""The SDMLayer Equinox module: shapes, gradients to every parameter, and a training loop."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from sdm_jax import Dictionary
from sdm_jax.camera import complete_rotation
from sdm_jax.nn import SDMLayer, fit, pa_mpjpe_loss
from tests._problems import synthetic_frames as _synthetic


def test_layer_shapes_outputs_and_gradients():
    x2d, gt, Bu, Bv = _synthetic()
    layer = SDMLayer.from_dictionary(Dictionary.from_arrays(Bu, Bv), 0.1, 1.0)
    both = eqx.filter_jit(lambda m, x: (m(x), m.solve(x)))
    cam, s = both(layer, x2d)
    assert cam.shape == (8, 3, 9) and cam.dtype == jnp.float32
    assert eqx.filter_eval_shape(layer, x2d[0]).shape == (3, 9)
    Q = jax.vmap(complete_rotation)(s.R)
    # the camera-frame output is the canonical pose rotated by the full camera rotation
    np.testing.assert_allclose(cam, jnp.einsum("fij,fjp->fip", Q, s.pose3d), atol=1e-5)
    grads = eqx.filter_jit(eqx.filter_grad(pa_mpjpe_loss))(layer, x2d, gt)
    for name in ("Bu", "Bv", "log_alpha", "log_beta"):
        g = np.asarray(getattr(grads, name))
        assert np.all(np.isfinite(g)) and np.any(g != 0), name


# slow: about 75 s of compiling (a fit step and the eager loss); the default suite keeps
# test_fit_can_freeze_the_hyperparameters, which runs the same training step
@pytest.mark.slow
def test_fit_lowers_the_loss_and_keeps_the_atom_constraint():
    x2d, gt, Bu, Bv = _synthetic(1)
    rng = np.random.default_rng(5)
    start = SDMLayer.from_dictionary(
        Dictionary.from_arrays(Bu + 0.15 * rng.standard_normal(Bu.shape), Bv), 0.1, 1.0).project()
    before = float(pa_mpjpe_loss(start, x2d, gt))
    res = fit(start, x2d, gt, steps=5, learning_rate=0.01, batch_size=8, progress=False)
    after = float(pa_mpjpe_loss(res.layer, x2d, gt))
    assert len(res.losses) == 5 and res.losses[0] == pytest.approx(before, rel=1e-5)
    assert after < 0.9 * before, (before, after)
    B = np.asarray(res.layer.Bu)
    np.testing.assert_allclose(B.mean(axis=2), 0.0, atol=1e-6)
    assert np.all(np.linalg.norm(B, axis=(1, 2)) <= 1 + 1e-5)
    d = res.layer.to_dictionary(skeleton="test")
    assert isinstance(d, Dictionary) and d.K == 8 and d.Kv == 3


def test_fit_can_freeze_the_hyperparameters():
    x2d, gt, Bu, Bv = _synthetic(2, F=4)
    layer = SDMLayer.from_dictionary(Dictionary.from_arrays(Bu, Bv), 0.2, 2.0)
    # the start-camera path of fit (tests/test_implicit.py checks that the primal uses R0)
    R0 = np.tile(np.eye(2, 3, dtype=np.float32), (4, 1, 1))
    res = fit(layer, x2d, gt, steps=1, learning_rate=0.05, batch_size=4, train_hyper=False,
              progress=False, R0=R0)
    assert float(res.layer.alpha) == pytest.approx(0.2) and float(res.layer.beta) == pytest.approx(2.0)
    assert not np.allclose(res.layer.Bu, layer.Bu)


# slow: about 135 s here, compiling the validation evaluation beside the training step
@pytest.mark.slow
def test_fit_follows_a_schedule_and_keeps_the_best_validation_checkpoint():
    x2d, gt, Bu, Bv = _synthetic(3, F=8)
    rng = np.random.default_rng(3)
    start = SDMLayer.from_dictionary(
        Dictionary.from_arrays(Bu + 0.2 * rng.standard_normal(Bu.shape), Bv), 0.1, 1.0).project()
    val = (x2d[4:], gt[4:])
    # a zero first step must leave the parameters (and so the validation loss) unchanged
    res = fit(start, x2d[:4], gt[:4], steps=3, learning_rate=optax.linear_schedule(0.0, 0.05, 1),
              batch_size=4, progress=False, validation=val, eval_every=1)
    steps, losses = zip(*res.validation)
    assert steps == (0, 1, 2, 3)
    assert losses[1] == losses[0] and losses[2] != losses[1]
    assert res.best_step == steps[int(np.argmin(losses))]
    kept = float(pa_mpjpe_loss(res.layer, *val))
    assert kept == pytest.approx(min(losses), rel=1e-4, abs=1e-6)
    if res.best_step == 0:
        np.testing.assert_array_equal(res.layer.Bu, start.Bu)


def test_bad_inputs():
    _, _, Bu, Bv = _synthetic()
    d = Dictionary.from_arrays(Bu, Bv)
    with pytest.raises(ValueError, match="SDM Dictionary"):
        SDMLayer.from_dictionary(Dictionary.from_arrays(Bu))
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
