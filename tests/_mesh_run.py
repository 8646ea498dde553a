"""Lift and learn on a device mesh, in a process of its own (run by tests/test_sharding.py).

    XLA_FLAGS=--xla_force_host_platform_device_count=2 python -m tests._mesh_run devices OUT
    python -m tests._mesh_run process OUT RANK N PORT      # one of N jax.distributed processes

``devices``: this process's two host devices; ``process``: every process's devices, joined by
``jax.distributed`` over the loopback address (CPU collectives by gloo). Both write (rank 0) an
``.npz`` of the mesh results for the test to compare with one device's, computed there.
The device count is fixed when JAX starts, so this cannot run inside the pytest process.
"""

from __future__ import annotations

import sys

import jax

MODE, OUT = sys.argv[1], sys.argv[2]
if MODE == "process":
    RANK, N, PORT = (int(a) for a in sys.argv[3:6])
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(f"127.0.0.1:{PORT}", num_processes=N, process_id=RANK,
                               initialization_timeout=120)
jax.config.update("jax_enable_x64", True)

import numpy as np

from sdm_jax import learn_dictionary, lift
from sdm_jax.train import ADAM, optimize
from tests._mesh_problem import learn_kwargs, lift_problem, regression, with_proportions

x2d, d, kw = lift_problem()
res = lift(x2d, d, mesh="all", **kw)
share = lift(x2d, d, mesh="all", gather=False, **kw)
# with the default bone prior and the flip average: each process lifts, mirrors and refines
# its own share
prior_share = lift(x2d, with_proportions(d), mesh="all", gather=False, flip_average=True, **kw)
poses, lkw = learn_kwargs()
learned, _ = learn_dictionary(poses, mesh="all", **lkw)
loss, w0, batches = regression()
mesh = jax.sharding.Mesh(np.asarray(jax.devices()), ("frames",))
fitted = optimize(loss, w0, ADAM, 5, learning_rate=0.1, batches=batches, mesh=mesh,
                  split=(True, True, False)).params
if jax.process_index() == 0:
    np.savez(OUT, devices=len(jax.devices()), processes=jax.process_count(),
             share_frames=share.pose3d.shape[0], prior_share_pose3d=prior_share.pose3d,
             **{f"lift_{k}": v for k, v in
                                                     res._asdict().items()},
             Bu=np.asarray(learned.Bu), Bv=np.asarray(learned.Bv), fitted=np.asarray(fitted))
if MODE == "process":
    jax.distributed.shutdown()
