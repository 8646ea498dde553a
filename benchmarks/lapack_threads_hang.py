"""XLA CPU hangs when two threads run programs with a batched LAPACK call at the same time.

    python benchmarks/lapack_threads_hang.py            # cholesky, batch 256, 2 threads
    python benchmarks/lapack_threads_hang.py eigh 256

Why sdm_jax's baselines (convex relaxation, PMP: batched Cholesky and inverses) run on one
thread, and why ``lift`` falls back to one scheduler thread when ``beta`` is so small that the
ridge metric needs ``eigh``. Seen with jax/jaxlib 0.10.2 on a 2-core x86-64 CPU, with or without
``--xla_cpu_multi_thread_eigen=false``: gdb shows jaxlib's LAPACK kernel
(``EigenvalueDecompositionSymmetric...::Kernel``) running on an intra-op pool worker
(``tf_XLAEigen``) inside ``jax::ParallelBatchMap``, waiting on a ``BlockingCounter`` for batch
slices it queued on that same pool; with both workers inside such a kernel no thread is left to
run the slices. It is a race. On an idle machine this script's ``cholesky`` hung in 4 of 4 runs (two
scratch runs, then two of this script), ``inv`` once, ``eigh`` ran through, but ``eigh`` hung a
test lifting with ``beta = 0`` in two threads; with both cores busy, all four ops ran
through. Batch 1 (nothing to split) did not hang; the matmul-only SDM programs never did.

Exit status 0 if both threads finished, 1 if they hung (the script then exits without them).
"""

from __future__ import annotations

import os
import sys
import threading
import time

import jax
import jax.numpy as jnp
import numpy as np

OPS = {
    "cholesky": lambda a: jnp.linalg.cholesky(a @ a.T + a.shape[0] * jnp.eye(a.shape[0])),
    "eigh": lambda a: jnp.linalg.eigh(a @ a.T)[0],
    "inv": lambda a: jnp.linalg.inv(a @ a.T + jnp.eye(a.shape[0])),
    "matmul": lambda a: a @ a.T,
}


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    op = argv[0] if argv else "cholesky"
    batch = int(argv[1]) if len(argv) > 1 else 256
    f = jax.jit(jax.vmap(OPS[op]))
    x = jnp.asarray(np.random.default_rng(0).standard_normal((batch, 17, 17)), jnp.float32)
    f(x).block_until_ready()  # compile once, in this thread

    def job():
        for _ in range(100):
            np.asarray(f(x))

    threads = [threading.Thread(target=job, daemon=True) for _ in range(2)]
    t = time.perf_counter()
    for th in threads:
        th.start()
    for th in threads:
        th.join(timeout=20)
    hung = any(th.is_alive() for th in threads)
    print(f"{op}, batch {batch}, 2 threads x 100 calls: "
          + ("HUNG (no progress in 20 s)" if hung else f"ok in {time.perf_counter() - t:.1f} s"),
          f"[jax {jax.__version__}, XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}]", flush=True)
    os._exit(1 if hung else 0)  # hung threads cannot be joined; leave without them


if __name__ == "__main__":
    main()
