"""The batch engine: runs any per-frame iterative solver over many frames.

``vmap`` of a ``while_loop`` runs every frame until the slowest converges. Here a solver runs in
fixed blocks of iterations on a fixed-size batch of slots; between blocks, finished frames are
written out and their slots refilled from the queue, and once the queue is empty the batch
shrinks to a smaller bucket, so total work tracks each frame's own iteration count.

The engine knows nothing of poses or dictionaries: it moves NumPy pytrees with a leading frame
axis between a queue, slots and a jitted block function. :func:`sdm_jax.lift` plans the work
and calls it.
"""

from __future__ import annotations

import contextlib
import os
import threading
from collections.abc import Callable

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec


def bucket(n: int, batch_size: int, smallest: int = 16) -> int:
    """The slot count for ``n`` frames: ``smallest`` times a power of 4, at most ``batch_size``;
    ``n`` for one or two frames.

    Batch sizes come from this small set so that few programs get compiled (each new shape
    compiles a new one). One frame gets a program of its own: real-time use lifts one frame at
    a time, and a batch of 16 slots costs 16 frames' work. Two frames too: with the flip
    average (``lift``) a real-time frame is lifted together with its mirror image.
    """
    if n in (1, 2):
        return n
    b = smallest
    while b < n and b < batch_size:
        b *= 4
    return min(b, batch_size) if n > smallest else b


def multiple(n: int, k: int) -> int:
    """``n`` rounded up to a multiple of ``k``."""
    return -(-n // k) * k


def resolve_mesh(mesh) -> Mesh | None:
    """``None``, a :class:`jax.sharding.Mesh`, or ``"all"``: a one-axis ``("frames",)`` mesh of
    ``jax.devices()`` (every device of every process)."""
    if mesh is None or isinstance(mesh, Mesh):
        return mesh
    if isinstance(mesh, str) and mesh == "all":
        return Mesh(np.asarray(jax.devices()), ("frames",))
    raise ValueError(f"mesh must be a jax.sharding.Mesh, 'all' or None, got {mesh!r}")


def placer(mesh: Mesh | None) -> Callable:
    """``a -> array`` for a jitted function's argument: as it is (``mesh=None``: jit puts it on
    the default device), or split along its leading (frame) axis over every device of ``mesh``
    (all its axes, flattened)."""
    if mesh is None:
        return lambda a: a   # jit takes NumPy arguments itself, faster than jnp.asarray
    sharding = NamedSharding(mesh, PartitionSpec(tuple(mesh.axis_names)))
    return lambda a: jax.device_put(a, sharding)


def usable_cores() -> int:
    """CPU cores this process may run on (its affinity mask where the OS has one)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (
        os.cpu_count() or 1)


def default_threads() -> int:
    """Engine threads: one per usable core on the CPU backend (each thread runs its own batch of
    slots, and XLA CPU executes the threads' programs concurrently), one on accelerators (one
    device, already parallel inside each program)."""
    return usable_cores() if jax.default_backend() == "cpu" else 1


def _pad_rows(a: np.ndarray, n: int) -> np.ndarray:
    """``a`` with its first row repeated to ``n`` rows: the same program, and finite data."""
    return a if a.shape[0] >= n else np.concatenate([a, np.repeat(a[:1], n - a.shape[0], 0)])


def map_chunks(fn: Callable, arrays, chunk: int, mesh: Mesh | None = None,
               progress: str | None = None, smallest: int = 64):
    """``fn`` (a jitted batched function) over ``arrays`` (tuple of ``(F, ...)`` NumPy arrays) in
    chunks of a fixed size ``bucket(F, chunk, smallest)`` (the last padded), so repeated calls
    reuse one compiled program; with a ``mesh`` each chunk is split over its devices;
    ``progress``: a tqdm bar with that description. Returns ``fn``'s output pytree as NumPy
    arrays with leading axis F."""
    F = arrays[0].shape[0]
    put = placer(mesh)
    B = multiple(bucket(F, chunk, smallest=smallest), 1 if mesh is None else mesh.devices.size)
    outs = []
    bar = None
    if progress is not None:
        from tqdm.auto import tqdm
        bar = tqdm(total=F, desc=progress, unit="frame")
    try:
        for i in range(0, F, B):
            part = [a[i:i + B] for a in arrays]
            n = part[0].shape[0]
            out = jax.device_get(fn(*(put(_pad_rows(p, B)) for p in part)))
            outs.append(jax.tree.map(lambda a, n=n: np.asarray(a)[:n], out))
            if bar is not None:
                bar.update(n)
    finally:
        if bar is not None:
            bar.close()
    return jax.tree.map(lambda *a: np.concatenate(a), *outs)


class _Queue:
    """Frame indices ``(n,)`` handed out in order, to one engine thread."""

    def __init__(self, indices):
        self.indices, self.next = np.asarray(indices), 0

    def take(self, k):
        lo, self.next = self.next, min(self.indices.size, self.next + k)
        return self.indices[lo:self.next]

    def remaining(self):
        return self.indices.size - self.next


def _in_callers_context(fn):
    """``fn`` wrapped to run under the calling thread's JAX settings: ``jax.enable_x64``,
    ``jax.default_device`` and ``jax.default_matmul_precision`` are thread-local, so a worker
    thread would otherwise silently fall back to float32 under a caller's ``enable_x64``."""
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


def _rows(tree, idx):
    return jax.tree.map(lambda a: a[idx], tree)


def _set_rows(tree, idx, rows):
    for a, r in zip(jax.tree.leaves(tree), jax.tree.leaves(rows)):
        a[idx] = r


def run(block: Callable, start: Callable, inputs: tuple, *, batch_size: int,
        threads: int = 1, mesh: Mesh | None = None, progress: bool = False, bar=None,
        stats: dict | None = None, desc: str = "solve"):
    """Run an iterative solver over every frame with slot refilling.

    A finished frame's slot is handed to the next waiting frame, and the batch shrinks once the
    queue is empty. With ``threads > 1`` that many threads each run their own batch of slots,
    refilled from their own share of the frames (thread ``t`` takes frames ``t, t + threads,
    ...``). A batch row's arithmetic does not depend on the other rows, but it can depend on the
    batch size (another program, rounded differently), and which frames a thread still runs when
    its batch shrinks depends only on its share: so the result does not depend on the threads'
    timing, and a repeated run gives the same result (docs/performance.md, "Multi-core").
    Programs with batched LAPACK calls must run with ``threads=1``: XLA CPU can deadlock when two
    threads run them at once (``benchmarks/lapack_threads_hang.py``).

    Args:
      block: ``(state, *inputs) -> (state, done)`` or ``(state, done, steps)`` on a batch of
        slots (jitted; runs some iterations, leaving finished rows unchanged; ``done`` ``(B,)``
        bool says which rows have finished, ``steps`` ``()`` how many iterations it ran).
      start: ``idx (n,) -> state`` NumPy pytree of the start states of frames ``idx``.
      inputs: tuple of NumPy arrays ``(F, ...)``, the per-frame data ``block`` reads.
      batch_size: slots per thread (at most); threads: engine threads (at most one per 16
        frames); mesh: a :class:`jax.sharding.Mesh` of this process's devices, over which every
        batch is split along its slot axis (one thread then drives them all, and batch sizes
        are rounded up to a multiple of its device count); progress: show a tqdm bar (or
        advance ``bar``, an open one, by frames).
      stats: if a dict, receives ``slot_blocks`` (blocks times slots run, padding included),
        ``slot_steps`` (iterations times slots, where ``block`` reports its ``steps``),
        ``blocks`` and ``threads``.
    Returns:
      the final state pytree, NumPy arrays with leading axis ``F`` in input order.
    """
    F = inputs[0].shape[0]
    # a mesh: one program over all its devices, which XLA runs in parallel (no host threads)
    n_dev = 1 if mesh is None else mesh.devices.size
    threads = 1 if mesh is not None else max(1, min(int(threads), -(-F // 16)))
    put = placer(mesh)
    queues = [_Queue(np.arange(t, F, threads)) for t in range(threads)]
    own_bar = progress and bar is None
    if own_bar:
        from tqdm.auto import tqdm
        bar = tqdm(total=F, desc=desc, unit="frame")
    shared = {"out": None, "slot_blocks": 0, "slot_steps": 0, "blocks": 0}
    errors = []
    lock = threading.Lock()
    # the first thread compiles the batch program alone; the others would compile it again
    compiled = threading.Event()
    B0 = multiple(bucket(-(-F // threads), batch_size), n_dev)

    def work(t):
        first, queue = t == 0, queues[t]
        B = B0
        # shrinking a batch of 64 to 16 would compile one more program to save less
        floor = 16 if B >= 256 else B
        slot = np.full(B, -1)
        idx0 = queue.take(B)
        slot[:idx0.size] = idx0
        if idx0.size == 0:
            return
        fill = np.where(slot >= 0, slot, idx0[0])  # padding slots repeat a live frame
        xs = [np.array(a[fill]) for a in inputs]
        state = jax.tree.map(np.array, start(fill))
        if not first:
            compiled.wait()
        while not errors:  # another thread failed: stop, the caller re-raises its error
            new, done, *steps = jax.device_get(block(jax.tree.map(put, state), *map(put, xs)))
            state = jax.tree.map(np.array, new)
            compiled.set()
            finished = np.flatnonzero(np.asarray(done) & (slot >= 0))
            with lock:
                shared["slot_blocks"] += B
                shared["slot_steps"] += B * int(steps[0]) if steps else 0
                shared["blocks"] += 1
                if shared["out"] is None:
                    shared["out"] = jax.tree.map(
                        lambda a: np.zeros((F,) + a.shape[1:], a.dtype), state)
                out = shared["out"]
            if finished.size:
                _set_rows(out, slot[finished], _rows(state, finished))
                slot[finished] = -1
                if bar is not None:
                    bar.update(finished.size)
            empty = np.flatnonzero(slot < 0)
            idx = queue.take(empty.size)
            if idx.size:
                fresh = empty[:idx.size]
                slot[fresh] = idx
                for x, a in zip(xs, inputs):
                    x[fresh] = a[idx]
                _set_rows(state, fresh, start(idx))
            waiting = queue.remaining()
            live = np.flatnonzero(slot >= 0)
            if live.size == 0:
                break
            if waiting == 0:  # the queue is drained: shrink the batch
                nb = multiple(max(bucket(live.size, batch_size), floor), n_dev)
                if nb < B:
                    keep = np.concatenate([live, np.flatnonzero(slot < 0)[: nb - live.size]])
                    slot, state = slot[keep], _rows(state, keep)
                    xs = [x[keep] for x in xs]
                    B = nb

    def guarded(t):
        try:
            work(t)
        except BaseException as e:  # noqa: BLE001 - re-raised in the caller's thread
            errors.append(e)
        finally:
            compiled.set()  # never leave the other threads waiting on a failed first block

    try:
        if threads == 1:
            work(0)
        else:
            target = _in_callers_context(guarded)
            pool = [threading.Thread(target=target, args=(t,), daemon=True)
                    for t in range(threads)]
            for t in pool:
                t.start()
            for t in pool:
                t.join()
            if errors:
                raise errors[0]
    finally:
        if own_bar:
            bar.close()
    if stats is not None:
        stats.update(slot_blocks=int(shared["slot_blocks"]), slot_steps=int(shared["slot_steps"]),
                     blocks=int(shared["blocks"]), threads=threads)
    return shared["out"]


def naive_slot_iterations(iterations, batch_size: int) -> int:
    """Iterations that ``vmap(while_loop)`` over consecutive batches of ``batch_size`` frames
    executes: each batch runs until its slowest frame stops. ``iterations``: ``(F,)``."""
    it = np.asarray(iterations)
    return int(sum(len(c) * c.max() for c in np.array_split(it, max(1, -(-len(it) // batch_size)))
                   if len(c)))
