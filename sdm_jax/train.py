"""One Optax training loop, shared by dictionary learning, fine-tuning and hyperparameter tuning.

The loop is a fold of one jit-compiled step over a stream of minibatches::

    params, opt_state, carry = step(params, opt_state, carry, batch)   # repeated `steps` times

with the pieces a caller chooses:

- ``loss_fn(params, batch, carry) -> (loss, aux, carry)``: a scalar loss differentiated in
  ``params``; ``aux`` is recorded every step (e.g. a batch objective, or ``None``); ``carry``
  is state threaded from step to step without being differentiated (e.g. the warm-started
  codes of dictionary learning), ``None`` when unused. Its buffer is donated to the step.
- an ``optax.GradientTransformation``, and a ``projection`` ``params -> params`` applied after
  every update (a constraint set, e.g. unit-ball atoms). With ``learning_rate`` (a float or an
  optax schedule) the transformation gives the direction only (:data:`ADAM` is
  ``optax.adam`` without its step) and the step size enters the step as a traced scalar, so
  one compiled program serves every step size and schedule.
- ``batches``: an iterable of pytrees of arrays, one per step (:func:`epoch_batches` and
  :func:`sampled_batches` give seeded index streams to build them from).
- ``mesh``: data parallelism over a :class:`jax.sharding.Mesh` (devices of one or several
  processes): each batch is split along its leading axis over the mesh's devices, the
  parameters, optimiser state and carry are replicated, and XLA sums the per-device gradients
  (an all-reduce) inside the one step program. The same global batch gives the same step as on
  one device, to float rounding.
- ``validate(params) -> float`` evaluated before the first step, every ``validate_every`` steps
  and after the last one; with ``select="validation"`` the parameters of the lowest value are
  returned (checkpoint selection).

:func:`make_step` is cached on its (hashable) arguments, so passing the same ``loss_fn``,
``optimizer`` and ``projection`` objects again reuses the compiled program: one compilation
per set of argument shapes and dtypes. Runtime settings belong in the batch (traced), not in
closures.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable, Iterable, Iterator
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.sharding import Mesh, NamedSharding, PartitionSpec

__all__ = ["ADAM", "SELECT", "TrainResult", "epoch_batches", "learning_rates", "make_step",
           "optimize", "place", "replicated", "sampled_batches"]

SELECT = ("last", "validation", "loss")
NONFINITE = ("apply", "skip", "stop")

#: ``optax.adam``'s update direction (default b1, b2, eps), to be scaled by a step size:
#: ``optax.adam(lr)`` is this followed by a multiplication with ``-lr``.
ADAM = optax.scale_by_adam()


class TrainResult(NamedTuple):
    """Outcome of :func:`optimize`.

    Attributes:
      params: pytree like the starting ``params``: those of the selected step (``best_step``).
      history: ``(S,)`` float64 training loss of every step run, each at the parameters before
        that step's update (``S = steps`` unless the loop stopped on a non-finite gradient).
      validation: ``[(step, value), ...]`` float validation values (step 0 = the starting
        parameters); empty without ``validate``.
      best_step: the number of updates behind ``params`` (``S`` for ``select="last"``).
      wall_s: seconds spent in the loop (validation included).
      records: per-step host copies of what ``record`` returned (default: ``loss_fn``'s
        ``aux``); empty when there is nothing to record.
      carry: the final carry (``None`` when unused).
    """

    params: Any
    history: np.ndarray
    validation: list
    best_step: int
    wall_s: float
    records: list
    carry: Any


# ---------------------------------------------------------------------------------------------
# Minibatch index streams
# ---------------------------------------------------------------------------------------------
def _generator(rng) -> np.random.Generator:
    return rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)


def epoch_batches(n: int, batch_size: int, rng) -> Iterator[np.ndarray]:
    """Endless ``(batch_size,)`` int64 index arrays into ``range(n)``, epoch-shuffled.

    A permutation of ``range(n)`` drawn from ``rng`` (a seed or a ``numpy.random.Generator``,
    whose state this advances) is consumed ``batch_size`` at a time; when fewer than
    ``batch_size`` indices remain, that tail is dropped and a fresh permutation starts. So every
    batch is drawn without replacement, and each index appears once per epoch at most.
    """
    if not 1 <= batch_size <= n:
        raise ValueError(f"batch_size must be in [1, n = {n}], got {batch_size}")
    rng = _generator(rng)
    order, pos = None, n
    while True:
        if pos + batch_size > n:
            order, pos = rng.permutation(n), 0
        yield order[pos:pos + batch_size]
        pos += batch_size


def sampled_batches(n: int, batch_size: int, rng) -> Iterator[np.ndarray]:
    """Endless ``(batch_size,)`` int64 index arrays, each drawn afresh without replacement."""
    if not 1 <= batch_size <= n:
        raise ValueError(f"batch_size must be in [1, n = {n}], got {batch_size}")
    rng = _generator(rng)
    while True:
        yield rng.choice(n, size=batch_size, replace=False)


# ---------------------------------------------------------------------------------------------
# The step
# ---------------------------------------------------------------------------------------------
def _all_finite(tree):
    leaves = [jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(tree)]
    return jnp.all(jnp.stack(leaves)) if leaves else jnp.asarray(True)


def _build_step(loss_fn, optimizer, projection, nonfinite, record, mesh=None):
    def value(params, batch, carry):
        loss, aux, carry = loss_fn(params, batch, carry)
        return loss, (aux, carry)

    def step(params, opt_state, carry, batch, lr=None):
        (loss, (aux, new_carry)), grads = jax.value_and_grad(value, has_aux=True)(
            params, batch, carry)
        updates, new_state = optimizer.update(grads, opt_state, params)
        if lr is not None:   # optax.scale_by_learning_rate with a traced step size
            updates = jax.tree.map(lambda u: jnp.asarray(-lr, u.dtype) * u, updates)
        new = optax.apply_updates(params, updates)
        if projection is not None:
            new = projection(new)
        finite = _all_finite(grads)
        if nonfinite == "skip":
            # a degenerate batch (one bad gradient) must not wreck the parameters
            keep = lambda a, b: jnp.where(finite, a, b)
            new = jax.tree.map(keep, new, params)
            new_state = jax.tree.map(keep, new_state, opt_state)
        rec = aux if record is None else record(params, grads, aux)
        return new, new_state, new_carry, loss, rec, finite

    if mesh is None:
        return jax.jit(step, donate_argnums=(2,))
    # every output replicated, so the next step sees the shardings this one was compiled for
    return jax.jit(step, donate_argnums=(2,), out_shardings=replicated(mesh))


@functools.lru_cache(maxsize=64)
def _cached_step(loss_fn, optimizer, projection, nonfinite, record, mesh):
    return _build_step(loss_fn, optimizer, projection, nonfinite, record, mesh)


def replicated(mesh: Mesh) -> NamedSharding:
    """The sharding that keeps a whole copy on every device of ``mesh``."""
    return NamedSharding(mesh, PartitionSpec())


def _global(a, sharding):
    """``a`` (host or device array) as a ``jax.Array`` with ``sharding``, which may span
    processes (every process passes the same ``a``, as with ``jax.distributed``)."""
    if isinstance(a, jax.Array) and a.sharding == sharding:
        return a
    a = np.asarray(a)
    return jax.make_array_from_callback(a.shape, sharding, lambda idx: a[idx])


def place(tree, mesh: Mesh, split=True):
    """``tree``'s array leaves on ``mesh``: split along their leading axis over every device
    (``split`` true; a leaf's leading size must be a multiple of the device count) or
    replicated. ``split`` is a bool or a pytree prefix of ``tree`` of bools (``(False, True)``:
    replicate the first element, split the second); scalars are always replicated."""
    n = mesh.devices.size
    along = NamedSharding(mesh, PartitionSpec(tuple(mesh.axis_names)))

    def put(a, s):
        if not isinstance(a, np.ndarray | jax.Array):
            return a          # Python numbers stay static constants of the program
        if not (s and np.ndim(a) >= 1):
            return _global(a, replicated(mesh))
        if np.shape(a)[0] % n:
            raise ValueError(f"a batch of {np.shape(a)[0]} cannot be split evenly over the "
                             f"mesh's {n} devices: use a batch size divisible by {n}")
        return _global(a, along)

    if isinstance(split, bool):
        return jax.tree.map(lambda a: put(a, split), tree)
    return jax.tree.map(lambda s, sub: jax.tree.map(lambda a: put(a, s), sub), split, tree)


def make_step(loss_fn: Callable, optimizer: optax.GradientTransformation,
              projection: Callable | None = None, nonfinite: str = "apply",
              record: Callable | None = None, mesh: Mesh | None = None):
    """The jit-compiled training step.

    Returns ``step(params, opt_state, carry, batch, lr=None) -> (params, opt_state, carry, loss,
    record, finite)``: one ``optax`` update of ``params`` on ``loss_fn(params, batch, carry)``
    (multiplied by ``-lr``, a ``()`` traced step size, when given), then ``projection``.
    ``loss`` ``()`` is at the incoming ``params``; ``finite`` ``()`` bool says whether every
    gradient entry was finite. ``nonfinite="skip"`` then keeps the incoming
    parameters and optimiser state; ``"apply"`` and ``"stop"`` return the update as computed
    (:func:`optimize` discards it for ``"stop"``). ``record(params, grads, aux)`` (default: the
    ``aux``) is what the step reports besides the loss. ``carry``'s buffers are donated. With a
    ``mesh`` every output is replicated over it (the inputs' shardings come with them:
    :func:`place`).

    Cached on its arguments: the same objects give the same jitted function, whose programs
    are compiled once per argument shapes and dtypes.
    """
    if nonfinite not in NONFINITE:
        raise ValueError(f"nonfinite must be one of {NONFINITE}, got {nonfinite!r}")
    try:
        return _cached_step(loss_fn, optimizer, projection, nonfinite, record, mesh)
    except TypeError:  # an unhashable argument: build it uncached
        return _build_step(loss_fn, optimizer, projection, nonfinite, record, mesh)


def learning_rates(learning_rate: float | optax.Schedule, steps: int) -> np.ndarray:
    """``(steps,)`` float64 step sizes: the constant, or the schedule at counts 0 .. steps-1.

    The schedule is evaluated on the host as optax evaluates it inside an update (in JAX's
    default float dtype, the count as int32), so a traced step size reproduces
    ``optax.adam(schedule)``; the step casts it to each parameter's dtype.
    """
    if not callable(learning_rate):
        lr = float(learning_rate)
        if not np.isfinite(lr):
            raise ValueError(f"learning_rate must be finite, got {learning_rate!r}")
        return np.full(steps, lr, np.float64)
    counts = jnp.arange(steps, dtype=jnp.int32)
    try:
        rates = jax.vmap(learning_rate)(counts)
    except Exception:  # noqa: BLE001 - a schedule that does not vectorise: one count at a time
        rates = jnp.stack([jnp.asarray(learning_rate(c)) for c in counts])
    return np.asarray(jnp.broadcast_to(rates, (steps,)), np.float64)


# ---------------------------------------------------------------------------------------------
# The loop
# ---------------------------------------------------------------------------------------------
def _progress(total, enabled, desc):
    if not enabled:
        return None
    from tqdm.auto import tqdm

    return tqdm(total=total, desc=desc, leave=False, mininterval=0.5)


def optimize(loss_fn: Callable, params, optimizer: optax.GradientTransformation, steps: int, *,
             learning_rate: float | optax.Schedule | None = None,
             batches: Iterable | None = None, carry=None, projection: Callable | None = None,
             validate: Callable | None = None, validate_every: int | None = None,
             select: str | None = None, nonfinite: str = "apply",
             record: Callable | None = None, mesh: Mesh | None = None, split=True,
             progress: bool = False, desc: str = "train") -> TrainResult:
    """Run ``steps`` Optax updates of ``params`` and return the selected iterate.

    Args:
      loss_fn: ``(params, batch, carry) -> (loss (), aux, carry)``, traceable by ``jax.jit``.
      params: pytree of float arrays (tuples, dicts, Equinox modules whose leaves are arrays).
      optimizer: ``optax.GradientTransformation``: the whole update, or with ``learning_rate``
        its direction only (e.g. :data:`ADAM`).
      steps: number of updates (>= 1).
      learning_rate: ``None``, or a float or an optax schedule (of the update count 0, 1, ...)
        multiplying ``-1 x`` the ``optimizer``'s output, passed to the step as a traced scalar:
        ``optimize(..., ADAM, learning_rate=s)`` is ``optimize(..., optax.adam(s))`` with one
        compiled program for every ``s``.
      batches: iterable yielding one pytree of arrays per step (its shapes fixed, so the step
        compiles once); ``None`` gives every step the batch ``None``.
      carry: initial non-differentiated state (see :func:`make_step`).
      projection: ``params -> params`` applied after every update.
      validate: ``params -> float`` on the host; evaluated at step 0, every
        ``validate_every`` steps (default: only at the start and the end) and after the last.
      select: ``"last"`` (the final parameters), ``"validation"`` (those of the lowest
        validation value, the earliest on ties; the default when ``validate`` is given) or
        ``"loss"`` (those of the lowest training loss, i.e. the parameters before that step).
      nonfinite: what a non-finite gradient does: ``"apply"`` (nothing special), ``"skip"``
        (that update is dropped, the loop goes on) or ``"stop"`` (the loop ends there, the step's
        loss recorded and its update dropped).
      record: ``(params, grads, aux) -> pytree`` kept for every step (see :func:`make_step`).
      mesh: data parallelism over these devices (module docstring); split: which batch
        elements are split over them (:func:`place`; the rest, and ``params``, the optimiser
        state and ``carry``, are replicated).
      progress: show a tqdm bar with the latest loss and validation value.
      desc: the bar's label.

    Returns:
      :class:`TrainResult`.
    """
    steps = int(steps)
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    if select is None:
        select = "validation" if validate is not None else "last"
    if select not in SELECT:
        raise ValueError(f"select must be one of {SELECT}, got {select!r}")
    if select == "validation" and validate is None:
        raise ValueError("select='validation' needs a validate function")
    every = steps if validate_every is None else int(validate_every)
    if every < 1:
        raise ValueError(f"validate_every must be >= 1, got {validate_every}")
    step_fn = make_step(loss_fn, optimizer, projection, nonfinite, record, mesh)
    rates = None if learning_rate is None else learning_rates(learning_rate, steps)
    batch_iter = iter(batches) if batches is not None else None
    opt_state = optimizer.init(params)
    if mesh is not None:
        params, opt_state, carry = place((params, opt_state, carry), mesh, split=False)

    t0 = time.perf_counter()
    validation: list = []
    best = (np.inf, params, 0)          # (value, params, step): strict '<' keeps the earliest

    def checkpoint(k, p, best):
        v = float(validate(p))
        validation.append((k, v))
        return (v, p, k) if select == "validation" and v < best[0] else best

    if validate is not None:
        best = checkpoint(0, params, best)
    bar = _progress(steps, progress, desc)
    refresh = max(1, steps // 50)
    losses, records, done = [], [], 0
    for k in range(1, steps + 1):
        batch = None if batch_iter is None else next(batch_iter)
        if mesh is not None and batch is not None:
            batch = place(batch, mesh, split)
        lr = None if rates is None else rates[k - 1]
        new, new_state, carry, loss, rec, finite = step_fn(params, opt_state, carry, batch, lr)
        losses.append(loss)
        if rec is not None:
            records.append(rec)
        if select == "loss" and float(loss) < best[0]:
            best = (float(loss), params, k - 1)
        if nonfinite == "stop" and not bool(finite):
            break
        params, opt_state, done = new, new_state, k
        if validate is not None and (k % every == 0 or k == steps):
            best = checkpoint(k, params, best)
        if bar is not None:
            bar.update(1)
            if k % refresh == 0 or k == steps or (validate is not None and k % every == 0):
                post = {"loss": f"{float(loss):.4g}"}
                if validation:
                    post["val"] = f"{validation[-1][1]:.4g}"
                bar.set_postfix(post, refresh=False)
    if validate is not None and done < steps and (not validation or validation[-1][0] != done):
        best = checkpoint(done, params, best)   # stopped early: judge the last iterate too
    if bar is not None:
        bar.close()
    history = np.asarray(jax.device_get(losses), np.float64).reshape(-1)
    records = jax.device_get(records)
    if select == "last":
        best = (None, params, done)
    return TrainResult(params=best[1], history=history, validation=validation,
                       best_step=int(best[2]), wall_s=time.perf_counter() - t0,
                       records=list(records), carry=carry)
