"""Batch scheduler: runs Algorithm 1 over many frames without waiting for the slowest one.

``vmap`` of a ``while_loop`` runs every frame until the slowest converges. Here the solver runs
in fixed blocks of outer iterations on a fixed-size batch of slots; between blocks, finished
frames are written out and their slots refilled from the queue, and once the queue is empty the
batch shrinks to a smaller bucket, so total work tracks each frame's own iteration count.

Also here: :func:`lift_stream` (inputs larger than memory, chunk by chunk, bounded memory) and
:func:`lift_parallel` (frames split over worker processes, one CPU core each).
"""

from __future__ import annotations

import os
import threading
from collections.abc import Iterable, Iterator
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from sdm_jax.camera import residual_operator
from sdm_jax.solvers import alternating as alt


@partial(jax.jit, static_argnames=("config", "n_steps", "unit"))
def _block(state, X, w, atoms, alpha, beta, config, n_steps, unit=False):
    # unit weights: S is the centring operator, applied as a mean subtraction (S = None)
    S = None if unit else jax.vmap(residual_operator)(w)
    in_s = None if unit else 0
    return jax.vmap(alt.run_block, in_axes=(0, 0, in_s, None, None, None, None, None))(
        state, X, S, atoms, alpha, beta, config, n_steps)


@partial(jax.jit, static_argnames=("config",))
def _init(X, atoms, config):
    return jax.vmap(lambda x: alt.init_state(atoms, x.dtype, anderson=config.anderson))(X)


def _bucket(n, batch_size):
    """Batch sizes come from a small set (powers of 4 times 16) so few programs get compiled.

    The smallest, 16, serves the tail of slow frames once the queue is drained (a smallest
    bucket of 64 instead: 69.8 vs 78.9 frames/s on 1,000 Human3.6M frames, one core); see
    :func:`schedule` for when it is used.
    """
    b = 16
    while b < n and b < batch_size:
        b *= 4
    return min(b, batch_size) if n > 16 else b


class _Queue:
    """Frame indices handed out in order to the scheduler's threads (thread-safe)."""

    def __init__(self, n):
        self.n, self.next = n, 0
        self.lock = threading.Lock()

    def take(self, k):
        with self.lock:
            lo = self.next
            self.next = min(self.n, lo + k)
            return np.arange(lo, self.next)

    def remaining(self):
        with self.lock:
            return self.n - self.next


def _in_callers_context(fn):
    """``fn`` wrapped to run under the calling thread's JAX settings: ``jax.enable_x64``,
    ``jax.default_device`` and ``jax.default_matmul_precision`` are thread-local, so a worker
    thread would otherwise silently fall back to float32 under a caller's ``enable_x64``."""
    import contextlib

    x64 = jax.config.jax_enable_x64
    device = jax.config.jax_default_device
    precision = jax.config.jax_default_matmul_precision

    def wrapped(*args):
        with contextlib.ExitStack() as stack:
            stack.enter_context(jax.enable_x64(x64))
            if device is not None:
                stack.enter_context(jax.default_device(device))
            if precision is not None:
                stack.enter_context(jax.default_matmul_precision(precision))
            return fn(*args)

    return wrapped


def default_threads():
    """Scheduler threads for :func:`schedule`: one per usable CPU core on the CPU backend (each
    thread runs its own batch of slots, and XLA CPU executes the threads' programs concurrently),
    one on accelerators (one device, already parallel inside each program)."""
    if jax.default_backend() != "cpu":
        return 1
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (
        os.cpu_count() or 1)


def schedule(Xn, w, atoms, alpha, beta, config, dtype, batch_size, block, progress, init=None,
             *, stats: dict | None = None, bar=None, threads: int = 1):
    """Run the solver over all frames with slot refilling: a finished frame's slot is handed to
    the next waiting frame, and the batch shrinks once the queue is empty, so the work per
    frame is close to its own iteration count rather than the slowest frame's.

    With ``threads > 1`` that many threads each run their own batch of slots, refilled from one
    shared queue. XLA's CPU programs on these small per-frame arrays use about one core each
    (intra-op threads add about 4 %), so concurrent programs are how one process uses several
    cores (benchmarks/results/throughput.md, "Multi-core"); a batch row's arithmetic does not
    depend on the other rows, so the result equals one thread's at the same batch size. One
    thread is used when a step needs LAPACK (``beta`` ~ 0, or ``rotation="svd"`` / ``"ls"``).

    Args:
      Xn: ``(F, 2, P)`` normalised 2D joints; w: ``(F, P)`` weights (all ones selects the
        unit-weight kernel, which never forms ``S``); atoms: :class:`~alt.Atoms`;
      config: :class:`~alt.Config`; batch_size, block: slots per thread and outer iterations
        per block.
      init: optional per-frame start ``(R0 (F,2,3), cu0 (F,K), cv0 (F,Kv))`` (NumPy); the
        identity start of :func:`alt.init_state` otherwise.
      stats: if a dict, receives ``slot_iterations`` (outer iterations executed, padding and
        frozen slots included), ``frame_iterations`` (the sum of the frames' own counts),
        ``blocks`` and ``threads``.
      bar: an open tqdm bar to advance instead of making one (used by :func:`lift_stream`).
      threads: scheduler threads (at most one per 16 frames; one when a step needs LAPACK).
    Returns:
      :class:`~alt.State` with a leading frame axis ``F`` (NumPy arrays).
    """
    F = Xn.shape[0]
    unit = bool(np.all(w == 1))
    threads = max(1, min(int(threads), -(-F // 16)))
    lapack = config.rotation != "exact" or (  # "svd" / "ls" rotation steps call LAPACK
        atoms.Bv.shape[0] > 0 and not bool(alt.gauss_jordan_metric(beta, atoms.Gv)))
    if lapack:
        # beta ~ 0 (the metric's eigh) or a LAPACK rotation step: jaxlib's batched LAPACK
        # kernels wait on XLA's intra-op pool from inside a pool worker, so two threads'
        # programs can wait on each other for good (seen here; throughput.md, "Multi-core")
        threads = 1
    queue = _Queue(F)
    own_bar = False
    if progress and bar is None:
        from tqdm.auto import tqdm
        bar = tqdm(total=F, desc="lift", unit="solve")
        own_bar = True
    shared = {"out": None, "slot_its": 0, "blocks": 0}
    errors = []
    lock = threading.Lock()
    # the first thread compiles the batch program alone; the others would compile it again
    compiled = threading.Event()
    B0 = _bucket(-(-F // threads), batch_size)

    def work(first):
        B = B0
        # shrinking a batch of 64 to 16 would compile one more program (about 8 s) to save less
        floor = 16 if B >= 256 else B
        slot_frame = np.full(B, -1)
        Xs = np.zeros((B,) + Xn.shape[1:], dtype)
        ws = np.ones((B, Xn.shape[2]), dtype)
        state = None
        if not first:
            compiled.wait()
        while not errors:  # another thread failed: stop, the caller re-raises its error
            empty = np.flatnonzero(slot_frame < 0)
            idx = queue.take(len(empty))
            fresh = empty[:idx.size]
            if idx.size:
                slot_frame[fresh] = idx
                Xs[fresh] = Xn[idx]
                ws[fresh] = w[idx]
            if state is None:
                state = jax.device_get(_init(jnp.asarray(Xs), atoms, config))
                state = alt.State(*[np.array(a) for a in state])
                init_row = jax.tree.map(lambda a: a[0].copy(), state)
            elif idx.size:
                for name, a in zip(alt.State._fields, state):
                    a[fresh] = getattr(init_row, name)
            if idx.size and init is not None:
                state.R[fresh], state.cu[fresh], state.cv[fresh] = (a[idx] for a in init)
            # padding slots are marked converged so they do no work
            state.converged[slot_frame < 0] = True
            if (slot_frame >= 0).sum() == 0:
                break
            new = _block(alt.State(*map(jnp.asarray, state)), jnp.asarray(Xs), jnp.asarray(ws),
                         atoms, alpha, beta, config, block, unit)
            state = alt.State(*[np.array(a) for a in jax.device_get(new)])
            compiled.set()
            done = (state.converged | (state.iterations >= config.max_iter)) & (slot_frame >= 0)
            finished = np.flatnonzero(done)
            with lock:
                shared["slot_its"] += B * block
                shared["blocks"] += 1
                if shared["out"] is None:
                    shared["out"] = alt.State(*[np.zeros((F,) + a.shape[1:], a.dtype)
                                                for a in state])
                out = shared["out"]
            if finished.size:
                for name, a in zip(alt.State._fields, state):
                    getattr(out, name)[slot_frame[finished]] = a[finished]
                slot_frame[finished] = -1
                if bar is not None:
                    bar.update(finished.size)
            waiting = queue.remaining()
            n_live = int((slot_frame >= 0).sum()) + waiting
            if n_live == 0:
                break
            # shrink the batch once the queue is drained
            if waiting == 0:
                nb = max(_bucket(n_live, batch_size), floor)
                if nb < B:
                    live = np.flatnonzero(slot_frame >= 0)
                    keep = np.concatenate([live, np.flatnonzero(slot_frame < 0)[: nb - live.size]])
                    slot_frame, Xs, ws = slot_frame[keep], Xs[keep], ws[keep]
                    state = alt.State(*[a[keep] for a in state])
                    B = nb

    def guarded(first):
        try:
            work(first)
        except BaseException as e:  # noqa: BLE001 - re-raised in the caller's thread
            errors.append(e)
        finally:
            compiled.set()  # never leave the other threads waiting on a failed first block

    try:
        if threads == 1:
            work(True)
        else:
            target = _in_callers_context(guarded)
            pool = [threading.Thread(target=target, args=(i == 0,), daemon=True)
                    for i in range(threads)]
            for t in pool:
                t.start()
            for t in pool:
                t.join()
            if errors:
                raise errors[0]
    finally:
        if own_bar:
            bar.close()
    out = shared["out"]
    if stats is not None:
        stats["slot_iterations"] = int(shared["slot_its"])
        stats["frame_iterations"] = int(out.iterations.sum())
        stats["blocks"] = int(shared["blocks"])
        stats["threads"] = threads
    return out


def naive_slot_iterations(iterations, batch_size):
    """Outer iterations that ``vmap(while_loop)`` over consecutive batches of ``batch_size``
    frames executes: each batch runs until its slowest frame stops. ``iterations``: ``(F,)``."""
    it = np.asarray(iterations)
    return int(sum(len(c) * c.max() for c in np.array_split(it, max(1, -(-len(it) // batch_size)))
                   if len(c)))


# -- streaming -------------------------------------------------------------------------------
def lift_stream(chunks: Iterable, dictionary, *, total: int | None = None,
                progress: bool = True, **lift_kwargs) -> Iterator:
    """Lift an iterable of ``(F_i, 2, P)`` chunks (e.g. a generator reading from disk), yielding
    one :class:`~sdm_jax.lift.LiftResult` per chunk.

    Memory is bounded by one chunk and its result (the compiled programs are shared, so later
    chunks do not compile again). ``total`` (frames, if known) sizes the progress bar. Chunks
    of a few thousand frames keep the scheduler's batches full; each chunk's last blocks run on
    a shrinking batch, so very small chunks waste some work.
    """
    from sdm_jax.lift import lift

    bar = None
    if progress:
        from tqdm.auto import tqdm
        bar = tqdm(total=total, desc="lift", unit="frame")
    try:
        for chunk in chunks:
            res = lift(chunk, dictionary, progress=False, **lift_kwargs)
            if bar is not None:
                bar.update(res.iterations.shape[0])
            yield res
    finally:
        if bar is not None:
            bar.close()


def concat_results(results):
    """Concatenate :class:`~sdm_jax.lift.LiftResult` s along frames."""
    results = list(results)
    return type(results[0])(*[np.concatenate(f) for f in zip(*results)])


# -- multi-process -----------------------------------------------------------------------------
_SINGLE_CORE_FLAGS = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"


def _worker(args):
    x2d, dict_path, kwargs, cache_dir, cpu = args
    if cpu is not None:
        # one core per worker: unpinned, the single-threaded workers share cores part of the
        # time (2 workers, 2 cores: 649 frames/s at the margin unpinned, 725 pinned)
        os.sched_setaffinity(0, {cpu})
    kwargs = dict(kwargs)
    kwargs.setdefault("threads", 1)  # this worker has one core
    if str(kwargs.get("dtype")) == "float64":
        jax.config.update("jax_enable_x64", True)  # this worker's own process
    if cache_dir:  # the parent's persistent compilation cache: workers then skip compiling
        jax.config.update("jax_compilation_cache_dir", cache_dir)
    from sdm_jax.dictionary import Dictionary
    from sdm_jax.lift import lift

    return tuple(lift(x2d, Dictionary.load(dict_path), **kwargs))


def lift_parallel(x2d, dictionary, *, n_workers: int | None = None, weights=None,
                  **lift_kwargs):
    """:func:`~sdm_jax.lift.lift` with the frames split into ``n_workers`` contiguous parts, each
    run by its own process on one XLA CPU thread, pinned to its own core when there are enough
    (default: one worker per core).

    :func:`~sdm_jax.lift.lift` itself now uses every core through its scheduler threads,
    without this function's worker start-up (6-12 s per call, measured); this remains for workloads
    that must be isolated per process. Each frame's iterates do not depend on the other frames,
    so the result equals one process's up to float rounding of batched products (the tests
    check it). See benchmarks/results/throughput.md, "Multi-core", for what was measured.

    Each worker compiles its own programs (tens of seconds) unless JAX's persistent compilation
    cache is configured in this process (``jax_compilation_cache_dir``; the ``sdm`` CLI sets
    one), which the workers then share.

    Returns:
      one :class:`~sdm_jax.lift.LiftResult` for all frames, in input order.
    """
    import multiprocessing as mp
    import tempfile

    from sdm_jax.lift import LiftResult

    x = np.asarray(x2d)
    if n_workers is None:
        n_workers = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (
            os.cpu_count() or 1)
    n_workers = max(1, min(int(n_workers), x.shape[0] if x.ndim == 3 else 1))
    if n_workers == 1 or x.ndim != 3:
        from sdm_jax.lift import lift
        return lift(x, dictionary, weights=weights, **lift_kwargs)
    parts = np.array_split(np.arange(x.shape[0]), n_workers)
    cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    wts = None if weights is None else np.asarray(weights)
    lift_kwargs = dict(lift_kwargs, progress=False)
    with tempfile.TemporaryDirectory() as tmp:
        path = dictionary.save(os.path.join(tmp, "dictionary.npz"))
        jobs = []
        for i, p in enumerate(parts):
            kw = dict(lift_kwargs)
            if wts is not None:
                kw["weights"] = wts[p] if wts.ndim == 2 else wts
            cpu = cpus[i] if len(cpus) >= n_workers else None
            jobs.append((x[p], str(path), kw, jax.config.jax_compilation_cache_dir, cpu))
        old = os.environ.get("XLA_FLAGS")
        # children read XLA_FLAGS when they import jax; spawn gives each a fresh interpreter
        os.environ["XLA_FLAGS"] = ((old + " ") if old else "") + _SINGLE_CORE_FLAGS
        try:
            with mp.get_context("spawn").Pool(n_workers) as pool:
                outs = pool.map(_worker, jobs)
        finally:
            if old is None:
                os.environ.pop("XLA_FLAGS", None)
            else:
                os.environ["XLA_FLAGS"] = old
    return LiftResult(*[np.concatenate(f) for f in zip(*outs)])
