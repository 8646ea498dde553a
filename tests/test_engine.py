"""The batch engine (through ``lift.solve_frames``): slot refilling, blocks, threads and
streaming change nothing per frame; the unit-weight and
``beta = 0`` kernels it selects. (The closed-form kernels inside the solver are checked in
test_solvers_rotation, test_solvers_dense and test_solvers_alternating.)
"""

from __future__ import annotations

import importlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from sdm_jax import Dictionary, engine, lift
from sdm_jax.lift import LiftOptions, concat_results, lift_stream, solve_frames
from sdm_jax.solvers import alternating as alt
from tests._problems import example_frames, unit_atoms

lift_module = importlib.import_module("sdm_jax.lift")  # the module; sdm_jax.lift is the function


def _frames(Bu, Bv, F, seed):
    rng = np.random.default_rng(seed)
    K, _, P = Bu.shape
    cu = np.zeros((F, K))
    for f in range(F):
        cu[f, rng.choice(K, 3, replace=False)] = rng.uniform(0.5, 2, 3)
    Y = np.einsum("fk,kdp->fdp", cu, Bu)
    Y += np.einsum("fk,kdp->fdp", 0.1 * rng.standard_normal((F, Bv.shape[0])), Bv)
    Q = Rotation.random(F, random_state=seed).as_matrix()
    X = Q[:, :2] @ Y + 0.01 * rng.standard_normal((F, 2, P))
    return X - X.mean(-1, keepdims=True)


# -- scheduler ---------------------------------------------------------------------------------
def test_naive_slot_iterations_hand_example():
    assert engine.naive_slot_iterations([1, 5, 2, 2], 2) == 2 * 5 + 2 * 2
    assert engine.naive_slot_iterations([3], 8) == 3


# The engine runs the programs that lift compiles for tests/test_lift.py's problem size (K = 16,
# Kv = 8, P = 10, float64, batch bucket 16, lift's default block): on 2 cores each new solver
# program costs 10-15 s of compiling, so these tests reuse those instead of making their own.
K, KV, P = 16, 8, 10
BATCH, BLOCK = 16, LiftOptions().checked().block   # the default block on this backend


def _atoms(seed):
    rng = np.random.default_rng(seed)
    return unit_atoms(rng, K, P), unit_atoms(rng, KV, P)


def _engine_problem(weights):
    """40 planted frames (K = 16, Kv = 8, P = 10), unit or random weights, float64 atoms and
    the solver settings the engine tests use; call inside ``jax.enable_x64``."""
    Bu, Bv = _atoms(4)
    X = _frames(Bu, Bv, 40, 5)
    F, _, P = X.shape
    w = np.ones((F, P)) if weights == "unit" else np.random.default_rng(0).uniform(0.3, 1, (F, P))
    atoms = alt.Atoms.build(jnp.asarray(Bu), jnp.asarray(Bv))
    return X, w, atoms, alt.Config(max_iter=200, tol=1e-6), jnp.float64(0.05), jnp.float64(1.0)


def test_refilling_equals_batches_run_to_the_end():
    """The engine (40 frames through 16 slots, finished frames swapped out between blocks) gives
    every frame exactly what the same block program gives when each batch of 16 runs until all
    its frames stop (unit weights): a slot's arithmetic depends neither on its neighbours nor on
    when the frame entered, so every frame gets its per-frame solve. (The unit-weight kernel
    follows the explicit-``S`` kernel, see test_unit_weight_path_equals_explicit_S; one frame
    at a time through ``lift`` is tests/test_lift.py::test_batch_equals_frame_by_frame; the
    block loop is the while loop's iterations, tests/test_implicit.py::
    test_unrolled_forward_is_the_production_solver.)"""
    with jax.enable_x64(True):
        X, w, atoms, cfg, a, b = _engine_problem("unit")
        stats = {}
        out = solve_frames(X, w, atoms, a, b, cfg, dtype=np.float64, batch_size=BATCH,
                           block=BLOCK, stats=stats)
        chunks = []
        for i in range(0, X.shape[0], BATCH):
            idx = np.arange(i, i + BATCH) % X.shape[0]          # the last batch wraps around
            chunks.append(_blocks_to_the_end(X[idx], w[idx], atoms, a, b, cfg, unit=True))
        ref = jax.tree.map(lambda *c: np.concatenate(c)[:X.shape[0]], *chunks)
    # and refilling saves work: a batch run to the end spends its slowest frame's blocks in
    # every slot
    to_the_end = sum(-(-int(np.max(c.iterations)) // BLOCK) * BLOCK * BATCH for c in chunks)
    assert stats["slot_iterations"] < to_the_end, (stats, to_the_end)
    np.testing.assert_array_equal(out.iterations, ref.iterations)
    np.testing.assert_array_equal(out.objective, ref.objective)
    np.testing.assert_array_equal(out.cu, ref.cu)
    np.testing.assert_array_equal(out.R, ref.R)


@pytest.mark.parametrize("weights", ["unit", "random"])
def test_a_permuted_batch_gives_every_frame_the_same_bits(weights):
    """A frame's arithmetic does not depend on its slot: the block program run on a batch in
    another order gives every frame the same bits, with unit and with per-joint weights. (XLA
    CPU's loop emitters break this with weights, hence ``_sdm_block``'s compiler options for
    unit weights only; docs/performance.md, "Compilation".)"""
    with jax.enable_x64(True):
        X, w, atoms, cfg, a, b = _engine_problem(weights)
        X, w = X[:BATCH], w[:BATCH]
        perm = np.roll(np.arange(BATCH), 5)
        unit = weights == "unit"
        ref = _blocks_to_the_end(X, w, atoms, a, b, cfg, unit=unit)
        out = _blocks_to_the_end(X[perm], w[perm], atoms, a, b, cfg, unit=unit)
    for r, o in zip(ref, out):
        np.testing.assert_array_equal(o[np.argsort(perm)], r)


def _blocks_to_the_end(X, w, atoms, a, b, cfg, unit):
    """The engine's block program (``BLOCK`` steps per block) run until every frame stops."""
    lift_module = importlib.import_module("sdm_jax.lift")
    blk = lift_module._sdm_block
    cfg = lift_module._decided_metric(atoms, b, cfg)   # the program solve_frames runs
    row = alt.init(atoms, jnp.float64, cfg)
    # host (NumPy) arguments, as the engine passes them: a device array is committed to its
    # device, and jit compiles committed arguments into a program of their own (8 s here)
    state = jax.tree.map(lambda r: np.repeat(np.asarray(r)[None], X.shape[0], 0), row)
    for _ in range(cfg.max_iter):
        state, done, _ = blk(state, X, w, atoms, a, b, cfg, BLOCK, unit)
        state = jax.tree.map(np.asarray, state)
        if bool(np.all(done)):
            return state
    raise AssertionError("frames still running after max_iter blocks")


def test_a_block_stops_when_every_slot_has():
    """The block program runs at most ``BLOCK`` steps and returns as soon as every slot has
    stopped, saying how many steps it ran: with ``max_iter = BLOCK - 1`` (traced) every frame
    stops one step early, and a batch that has stopped runs none and comes back unchanged.
    (The program of test_refilling_equals_batches_run_to_the_end.)"""
    blk = importlib.import_module("sdm_jax.lift")._sdm_block
    with jax.enable_x64(True):
        X, w, atoms, cfg, a, b = _engine_problem("unit")
        X, w = X[:BATCH], w[:BATCH]
        row = alt.init(atoms, jnp.float64, cfg)
        start = jax.tree.map(lambda r: np.repeat(np.asarray(r)[None], BATCH, 0), row)
        k = BLOCK - 1
        state, done, steps = jax.tree.map(
            np.asarray, blk(start, X, w, atoms, a, b, cfg.replace(max_iter=k), BLOCK, True))
        assert int(steps) == k and done.all()
        np.testing.assert_array_equal(state.iterations, k)
        again, done, steps = jax.tree.map(
            np.asarray, blk(state, X, w, atoms, a, b, cfg.replace(max_iter=k), BLOCK, True))
        assert int(steps) == 0 and done.all()
        for x, y in zip(again, state):
            np.testing.assert_array_equal(x, y)


def test_unit_weight_path_equals_explicit_S():
    """Unit weights take a kernel that never forms ``S`` (centring by mean subtraction); it must
    follow the explicit-``S`` kernel given all-one weights (the two batch-16 programs the engine
    test above runs; tolerances and iteration caps are traced, so the tight ones here reuse
    those programs). With Anderson mixing a rounding-level difference can flip one
    accept/reject decision near the end, which moves the stopping point within the tolerance,
    so the solutions are compared, not the paths. (One joint weight 0.9 instead of 1 moves
    these codes by 6e-3 to 1e-2.)"""
    with jax.enable_x64(True):
        X, w, atoms, cfg, a, b = _engine_problem("unit")
        X, w = X[:BATCH], w[:BATCH]
        cfg = cfg.replace(max_iter=1000, tol=1e-10, inner_tol=1e-10, inner_max_iter=200)
        fast = _blocks_to_the_end(X, w, atoms, a, b, cfg, unit=True)
        full = _blocks_to_the_end(X, w, atoms, a, b, cfg, unit=False)
    np.testing.assert_allclose(np.asarray(fast.objective), np.asarray(full.objective), rtol=1e-9)
    # flat frames differ most
    np.testing.assert_allclose(np.asarray(fast.cu), np.asarray(full.cu), atol=1e-4)
    assert np.asarray(fast.converged).all() and np.asarray(full.converged).all()


def test_beta_zero_uses_pseudo_inverse_branch():
    """beta = 0 takes the spectral branch (``eigh``): finite codes and objective, and the engine
    runs it on one thread (LAPACK in concurrent programs can hang XLA CPU)."""
    with jax.enable_x64(True):
        X, w, atoms, cfg, a, _ = _engine_problem("unit")
        assert lift_module.needs_lapack(atoms, jnp.float64(0.0), cfg)
        stats = {}
        out = solve_frames(X[:40], w[:40], atoms, a, 0.0, cfg.replace(max_iter=50),
                           dtype=np.float64, batch_size=BATCH, block=BLOCK, stats=stats,
                           threads=2)
    assert stats["threads"] == 1
    assert np.all(np.isfinite(out.cv)) and np.all(np.isfinite(out.objective))


@pytest.mark.parametrize("weights", ["unit", "random"])
def test_threads_with_their_own_shares_equal_one_thread(weights):
    """Three threads with their own batches, each refilled from its share of the frames, give
    each frame the result one thread gives at the same batch size: a batch row's arithmetic
    does not depend on the other rows. Also checks that the caller's ``enable_x64`` (thread-local in JAX) reaches
    the worker threads. (Against per-frame solves, batch 16 instead of 64 moves flat frames'
    codes by up to 1e-3 at objectives equal to 3e-7, as in float32 at tol 1e-6; hence the
    comparison at equal batch size.)"""
    with jax.enable_x64(True):
        X, w, atoms, cfg, a, b = _engine_problem(weights)
        runs = []
        for threads in (1, 3):
            stats = {}
            runs.append(solve_frames(X, w, atoms, a, b, cfg, dtype=np.float64, batch_size=BATCH,
                                     block=BLOCK, stats=stats, threads=threads))
            assert stats["threads"] == threads
            assert stats["frame_iterations"] == int(runs[-1].iterations.sum())
    one, three = runs
    assert three.cu.dtype == np.float64
    np.testing.assert_array_equal(three.iterations, one.iterations)
    np.testing.assert_allclose(three.objective, one.objective, rtol=1e-12)
    np.testing.assert_allclose(three.cu, one.cu, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(three.R, one.R, rtol=1e-10, atol=1e-12)


def test_each_thread_refills_from_its_own_share_of_the_frames():
    """Thread ``t`` of ``T`` runs frames ``t, t + T, ...`` and no others, whatever the threads'
    timing: which frames are still running when a thread's batch shrinks (another program,
    rounded differently) then depends on the frames alone, so a repeated run repeats every
    result. The block is a stand-in that finishes frame ``i`` after ``i % 5 + 1`` steps."""
    import threading
    seen, lock = {}, threading.Lock()

    def block(state, frame):
        with lock:
            seen.setdefault(threading.current_thread().name, set()).update(frame.tolist())
        steps = state["steps"] + 1
        return {"steps": steps}, steps >= frame % 5 + 1

    F, T = 203, 3
    out = engine.run(block, lambda idx: {"steps": np.zeros(idx.size, np.int64)},
                     (np.arange(F),), batch_size=16, threads=T)
    np.testing.assert_array_equal(out["steps"], np.arange(F) % 5 + 1)
    shares = sorted(sorted(frames) for frames in seen.values())
    assert shares == [list(range(t, F, T)) for t in range(T)]


@pytest.mark.slow
def test_a_repeated_lift_with_threads_gives_the_same_result():
    """``lift`` with two engine threads, the shipped dictionary and float32, run three times on
    600 frames (batches of 256 that shrink to 64 and 16 at the end): the same result every time.
    With one queue shared by the threads, 44-48 of 1,000 Human3.6M frames came out different on
    every repeat (docs/performance.md, "Multi-core")."""
    x = example_frames(600)
    d = Dictionary.default("sdm")
    runs = [lift(x, d, threads=2) for _ in range(3)]
    for r in runs[1:]:
        np.testing.assert_array_equal(r.pose3d, runs[0].pose3d)
        np.testing.assert_array_equal(r.iterations, runs[0].iterations)


def _test_dictionary():
    """The float64 dictionary of :func:`_atoms`; build it inside ``jax.enable_x64``."""
    return Dictionary.from_arrays(*_atoms(4), skeleton="test", dtype=jnp.float64)


def _toy_inputs(F, seed):
    """``(F, 2, P)`` frames of the test dictionary's atoms, off-centre (``lift`` normalises)."""
    return _frames(*_atoms(4), F, seed) + 1.0


def test_lift_stream_equals_lift():
    X = _toy_inputs(30, 0)
    with jax.enable_x64(True):
        d = _test_dictionary()
        # at one batch size a frame's arithmetic does not depend on its slot or its batch
        # mates, so streaming changes nothing, Anderson's accept/reject decisions included
        kw = {"max_iter": 60, "dtype": "float64", "batch_size": BATCH}
        whole = lift(X, d, **kw)
        parts = concat_results(lift_stream((X[i:i + 11] for i in range(0, 30, 11)), d,
                                           progress=False, **kw))
    np.testing.assert_array_equal(parts.iterations, whole.iterations)
    np.testing.assert_allclose(parts.pose3d, whole.pose3d, rtol=1e-10, atol=1e-12)


def test_a_failing_thread_raises_in_the_caller(monkeypatch):
    """An error inside an engine thread reaches the caller (no hang, no partial result)."""
    d = Dictionary.from_arrays(*_atoms(4), skeleton="test")
    X = _toy_inputs(40, 3)
    calls = []

    def broken(*args, **kwargs):
        calls.append(1)
        raise RuntimeError("block failed")

    # the module, not the function sdm_jax.lift that the package re-exports under its name
    monkeypatch.setattr(lift_module, "_sdm_block", broken)
    with pytest.raises(RuntimeError, match="block failed"):
        # identity start: the mean-shape camera fit would compile a program this test never needs
        lift(X, d, threads=2, batch_size=16, max_iter=5, init="identity")
    assert calls  # the failure came from the worker's block, not from validation


def _within(seconds, fn):
    """``fn()`` in a daemon thread; fails (instead of hanging the suite) if it has not returned
    after ``seconds``: XLA CPU can hang for good when threads run LAPACK batches concurrently."""
    import threading
    out = {}

    def run():
        try:
            out["value"] = fn()
        except BaseException as e:  # noqa: BLE001 - re-raised by the caller
            out["error"] = e

    t = threading.Thread(target=engine._in_callers_context(run), daemon=True)  # keeps enable_x64
    t.start()
    t.join(seconds)
    assert not t.is_alive(), f"no result after {seconds} s: the threads hang"
    if "error" in out:
        raise out["error"]
    return out["value"]


def test_lift_threads_equal_one_thread():
    """``lift(threads=2)``: the same per-frame results as one thread (float64), with unit and
    random weights, and with ``beta = 0``, whose metric takes the ``eigh`` branch (a LAPACK call
    inside the programs, which XLA CPU cannot run from two threads at once: the engine then
    uses one thread, see test_programs_with_lapack_run_on_one_thread)."""
    X = _toy_inputs(40, 4)
    w = np.random.default_rng(4).uniform(0.3, 1.0, X[:, 0].shape)
    with jax.enable_x64(True):
        d = _test_dictionary()
        for extra in ({}, {"weights": w}, {"beta": 0.0}):
            kw = {"max_iter": 60, "dtype": "float64", "batch_size": BATCH, **extra}
            one = lift(X, d, threads=1, **kw)
            two = _within(600, lambda kw=kw: lift(X, d, threads=2, **kw))
            assert two.pose3d.dtype == np.float64
            np.testing.assert_array_equal(two.iterations, one.iterations)
            np.testing.assert_allclose(two.objective, one.objective, rtol=1e-9)
            np.testing.assert_allclose(two.pose3d, one.pose3d, rtol=1e-7, atol=1e-9)


@pytest.mark.parametrize("beta, rotation, lapack", [(0.0, "exact", True), (1e-3, "exact", False),
                                                    (1.0, "svd", True), (1.0, "ls", True)])
def test_programs_with_lapack_run_on_one_thread(monkeypatch, beta, rotation, lapack):
    """The metric's ``eigh`` (beta ~ 0) and the ``svd`` / ``ls`` rotation steps call batched
    LAPACK: the engine then runs one thread. The block program is replaced by one that stops
    every frame at once, so only the engine's decision runs."""
    with jax.enable_x64(True):
        X, w, atoms, _, a, _ = _engine_problem("unit")
        cfg = alt.Config(max_iter=5, rotation=rotation)
        assert lift_module.needs_lapack(atoms, jnp.float64(beta), cfg) == lapack

        def stop_at_once(state, X, w, *args):
            return state, np.ones(X.shape[0], bool)

        monkeypatch.setattr(lift_module, "_sdm_block", stop_at_once)
        stats = {}
        solve_frames(X, w, atoms, a, beta, cfg, dtype=np.float64, batch_size=BATCH,
                     block=BLOCK, stats=stats, threads=2)
    assert stats["threads"] == (1 if lapack else 2)


def test_threads_must_be_a_positive_integer():
    X = _toy_inputs(2, 5)
    d = Dictionary.from_arrays(*_atoms(4), skeleton="test")
    for bad in (0, -1, 1.5):
        with pytest.raises(ValueError, match="threads must be a positive integer"):
            lift(X, d, threads=bad)


def test_bucket_sizes_come_from_a_small_set():
    # one frame (real-time use) and two (a frame and its mirror image) get programs of their
    # own; three share the 16-slot one
    assert [engine.bucket(n, 256) for n in (1, 2, 3, 16, 17, 64, 65, 300)] == [
        1, 2, 16, 16, 64, 64, 256, 256]
    assert engine.bucket(2, 1024, smallest=64) == 2
    assert engine.bucket(5000, 4096) == 4096
    assert engine.bucket(10, 1024, smallest=64) == 64
    assert engine.multiple(16, 3) == 18 and engine.multiple(16, 2) == 16


def test_map_chunks_pads_and_trims():
    calls = []

    def fn(a, b):
        calls.append(a.shape[0])
        return {"s": a + b}

    a, b = np.arange(150.0)[:, None], np.ones((150, 1))
    out = engine.map_chunks(fn, (a, b), 64)
    np.testing.assert_array_equal(out["s"], a + 1)
    assert calls == [64, 64, 64]  # one program size for every chunk, the last padded
    calls.clear()
    out = engine.map_chunks(fn, (a[:3], b[:3]), 64, smallest=16)
    np.testing.assert_array_equal(out["s"], a[:3] + 1)
    assert calls == [16]


def test_a_frame_with_a_nonfinite_objective_stops_with_its_code():
    """A NaN objective never meets the tolerance: the frame must stop at once with
    ``RESULTS.nonfinite`` instead of running to ``max_iter``."""
    st = alt.init(alt.Atoms.build(jnp.ones((2, 3, 4))), jnp.float32)
    st = st._replace(iterations=jnp.int32(3), objective=jnp.float32(jnp.nan))
    done, code = alt.terminate(st, alt.Config(max_iter=100))
    assert bool(done) and int(code) == alt.RESULTS.nonfinite
    done, code = alt.terminate(st._replace(objective=jnp.float32(1.0)), alt.Config(max_iter=3))
    assert bool(done) and int(code) == alt.RESULTS.max_steps_reached
