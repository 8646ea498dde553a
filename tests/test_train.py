"""The shared Optax training loop: convergence, projection, checkpoints, histories, batches."""

from __future__ import annotations

import itertools

import jax.numpy as jnp
import numpy as np
import optax
import pytest

from sdm_jax.train import (
    ADAM,
    epoch_batches,
    learning_rates,
    make_step,
    optimize,
    sampled_batches,
)

A = jnp.asarray([[3.0, 1.0], [1.0, 2.0]])
B = jnp.asarray([1.0, -2.0])
MINIMISER = np.linalg.solve(np.asarray(A), np.asarray(B))   # of 1/2 p^T A p - b^T p


def quadratic(params, batch, carry):
    p = params["p"]
    return 0.5 * p @ A @ p - B @ p, None, carry


def distance_to_far_point(params, batch, carry):
    """||p - (3, 4)||^2: the unconstrained minimiser lies outside the unit ball."""
    return jnp.sum((params - jnp.asarray([3.0, 4.0])) ** 2), None, carry


def unit_ball(params):
    return optax.projections.projection_l2_ball(params)


def params_before_step(params, grads, aux):
    return params


SGD = optax.sgd(0.2)


def test_quadratic_converges_to_its_minimiser():
    res = optimize(quadratic, {"p": jnp.zeros(2)}, SGD, 200)
    np.testing.assert_allclose(res.params["p"], MINIMISER, atol=1e-5)
    assert res.history.shape == (200,) and res.history.dtype == np.float64
    # the minimum of 1/2 p^T A p - b^T p is -1/2 b^T A^-1 b
    assert res.history[-1] == pytest.approx(-0.5 * float(B @ MINIMISER), abs=1e-6)
    assert res.history[0] == 0.0 and res.best_step == 200 and res.validation == []
    assert res.records == [] and res.carry is None and res.wall_s > 0


def test_projection_is_applied_after_every_update():
    res = optimize(distance_to_far_point, jnp.zeros(2), SGD, 60, projection=unit_ball,
                   record=params_before_step)
    np.testing.assert_allclose(res.params, [0.6, 0.8], atol=1e-6)
    norms = np.linalg.norm(np.asarray(res.records)[1:], axis=1)
    assert norms.max() <= 1 + 1e-6
    free = optimize(distance_to_far_point, jnp.zeros(2), SGD, 60)
    np.testing.assert_allclose(free.params, [3.0, 4.0], atol=1e-5)


def test_validation_checkpoint_is_the_argmin():
    # descending towards (3, 4) passes closest to (1, 1) on the way: validation falls, then rises
    target = jnp.asarray([1.0, 1.0])
    validate = lambda p: float(jnp.sum((p - target) ** 2))
    res = optimize(distance_to_far_point, jnp.zeros(2), optax.sgd(0.05), 20, validate=validate,
                   validate_every=3, record=params_before_step)
    steps, values = zip(*res.validation)
    assert steps == (0, 3, 6, 9, 12, 15, 18, 20)
    k = int(np.argmin(values))
    assert 0 < k < len(values) - 1          # an interior minimum: the test means something
    assert res.best_step == steps[k]
    np.testing.assert_array_equal(res.params, res.records[res.best_step])
    assert validate(res.params) == pytest.approx(min(values))
    last = optimize(distance_to_far_point, jnp.zeros(2), optax.sgd(0.05), 20, validate=validate,
                    validate_every=3, select="last")
    assert last.best_step == 20 and last.validation == res.validation
    assert validate(last.params) == pytest.approx(values[-1])


def test_history_lengths_and_records():
    counted = lambda p, batch, n: (quadratic({"p": p}, batch, None)[0], 2.0 * n, n + 1)
    res = optimize(counted, jnp.zeros(2), SGD, 7, carry=jnp.asarray(0), validate=lambda p: 0.0,
                   validate_every=2)
    assert len(res.history) == len(res.records) == 7
    assert [s for s, _ in res.validation] == [0, 2, 4, 6, 7]
    np.testing.assert_array_equal(res.records, 2.0 * np.arange(7))   # aux at each step's carry
    assert int(res.carry) == 7


def test_select_loss_keeps_the_params_before_the_best_step():
    # a step of 0.6 contracts the slow eigendirection of A (eigenvalue 1.38) but expands the
    # fast one (3.62, |1 - 0.6 * 3.62| > 1): the loss falls first, then diverges
    res = optimize(quadratic, {"p": jnp.zeros(2)}, optax.sgd(0.6), 30, select="loss",
                   record=params_before_step)
    k = int(np.argmin(res.history))
    assert 0 < k < 29 and res.history[-1] > res.history[0]
    assert res.best_step == k
    np.testing.assert_array_equal(res.params["p"], res.records[k]["p"])


def test_nonfinite_gradients_skip_or_stop():
    def loss(p, batch, carry):        # batch 1.0 is a poisoned sample: its gradient is -inf
        return jnp.sum((p - 1.0) ** 2) + p[0] * jnp.log1p(-batch), None, carry

    batches = [0.0, 0.0, 1.0, 0.0, 0.0]
    skip = optimize(loss, jnp.zeros(2), SGD, 5, batches=batches, nonfinite="skip",
                    record=params_before_step)
    assert not np.isfinite(skip.history[2]) and np.all(np.isfinite(skip.params))
    np.testing.assert_array_equal(skip.records[3], skip.records[2])    # step 3 starts unchanged
    stop = optimize(loss, jnp.zeros(2), SGD, 5, batches=batches, nonfinite="stop")
    assert len(stop.history) == 3 and stop.best_step == 2
    np.testing.assert_array_equal(stop.params, skip.records[2])
    applied = optimize(loss, jnp.zeros(2), SGD, 5, batches=batches)
    assert not np.all(np.isfinite(applied.params))


def test_progress_bar_does_not_change_results(capsys):
    kw = {"validate": lambda p: float(jnp.sum(p["p"] ** 2)), "validate_every": 4}
    quiet = optimize(quadratic, {"p": jnp.zeros(2)}, SGD, 12, **kw)
    shown = optimize(quadratic, {"p": jnp.zeros(2)}, SGD, 12, progress=True, desc="quad", **kw)
    np.testing.assert_array_equal(quiet.params["p"], shown.params["p"])
    np.testing.assert_array_equal(quiet.history, shown.history)
    assert quiet.validation == shown.validation and quiet.best_step == shown.best_step
    assert "quad" in capsys.readouterr().err


def test_minibatches_and_one_compilation_per_shape():
    rng = np.random.default_rng(0)
    X = jnp.asarray(rng.standard_normal((40, 3)))
    y = X @ jnp.asarray([1.0, -2.0, 0.5])

    def lsq(w, batch, carry):
        return 0.5 * jnp.mean((X[batch] @ w - y[batch]) ** 2), None, carry

    # different seeds, step sizes and schedules: all one compiled step (the step size is traced)
    runs = [optimize(lsq, jnp.zeros(3), ADAM, 300, learning_rate=lr,
                     batches=epoch_batches(40, 8, seed))
            for seed, lr in ((1, 0.05), (1, 0.05), (2, 0.05), (1, optax.cosine_decay_schedule(
                0.1, 300, 0.01)))]
    for r in runs:
        np.testing.assert_allclose(r.params, [1.0, -2.0, 0.5], atol=1e-3)
    np.testing.assert_array_equal(runs[0].params, runs[1].params)      # seeded
    assert not np.array_equal(runs[0].history, runs[2].history)
    step = make_step(lsq, ADAM)
    assert make_step(lsq, ADAM) is step and step._cache_size() == 1    # compiled once


@pytest.mark.parametrize("schedule", [0.05, optax.linear_schedule(0.2, 0.01, 5)])
def test_traced_step_size_reproduces_optax_adam(schedule):
    a = optimize(quadratic, {"p": jnp.zeros(2)}, optax.adam(schedule), 8)
    b = optimize(quadratic, {"p": jnp.zeros(2)}, ADAM, 8, learning_rate=schedule)
    np.testing.assert_allclose(b.params["p"], a.params["p"], rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(b.history, a.history, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(learning_rates(schedule, 8),
                               [schedule(k) if callable(schedule) else schedule
                                for k in range(8)], rtol=1e-6)


def test_epoch_and_sampled_batches():
    it = epoch_batches(10, 4, 0)
    first = [next(it) for _ in range(4)]   # 2 batches per epoch, the tail of 2 dropped
    for epoch in (first[:2], first[2:]):
        idx = np.concatenate(epoch)
        assert len(set(idx.tolist())) == 8 and idx.min() >= 0 and idx.max() < 10
    perm = np.random.default_rng(0).permutation(10)
    np.testing.assert_array_equal(np.concatenate(first[:2]), perm[:8])
    for b in itertools.islice(sampled_batches(10, 6, 3), 5):
        assert b.shape == (6,) and len(set(b.tolist())) == 6
    with pytest.raises(ValueError, match="batch_size"):
        next(epoch_batches(3, 4, 0))


@pytest.mark.parametrize("kwargs, msg", [
    ({"steps": 0}, "steps"),
    ({"select": "best"}, "select"),
    ({"select": "validation"}, "validate function"),
    ({"nonfinite": "ignore"}, "nonfinite"),
    ({"validate": lambda p: 0.0, "validate_every": 0}, "validate_every"),
])
def test_bad_arguments(kwargs, msg):
    kw = {"steps": 3, **kwargs}
    with pytest.raises(ValueError, match=msg):
        optimize(quadratic, {"p": jnp.zeros(2)}, SGD, kw.pop("steps"), **kw)


def test_one_step():
    step = make_step(quadratic, SGD)
    params = {"p": jnp.zeros(2)}
    out = step(params, SGD.init(params), None, None)
    new, _, carry, loss, rec, finite = out
    # loss at the incoming params; one SGD step of 0.2 along -grad = b
    assert float(loss) == 0.0 and bool(finite) and carry is None and rec is None
    np.testing.assert_allclose(new["p"], 0.2 * np.asarray(B), rtol=1e-6)
