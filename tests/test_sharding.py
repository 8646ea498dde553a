"""Frames over several devices and processes give one device's result.

A mesh of two host devices in one process (``--xla_force_host_platform_device_count=2``), two
processes joined by ``jax.distributed`` over the loopback address, and ``lift_parallel`` (which
starts such processes itself): each lifts the frames of ``tests/_mesh_problem.py`` (float64)
and learns a small dictionary data-parallel, and must agree with one device here. The device
count is fixed when JAX starts, so the meshes live in subprocesses (``tests/_mesh_run.py``),
each with a timeout: a job that hangs (the LAPACK-in-concurrent-programs deadlock of
``benchmarks/lapack_threads_hang.py`` in another form) fails instead of stalling the suite.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from sdm_jax import learn_dictionary, lift
from sdm_jax.lift import lift_parallel
from sdm_jax.train import ADAM, optimize
from tests._mesh_problem import FRAMES, learn_kwargs, lift_problem, regression, with_proportions

REPO = Path(__file__).resolve().parents[1]
TIMEOUT_S = 600


@pytest.fixture(scope="module")
def one_device():
    x2d, d, kw = lift_problem()
    with jax.enable_x64(True):
        res = lift(x2d, d, **kw)
        prior = lift(x2d, with_proportions(d), flip_average=True, **kw)
    poses, lkw = learn_kwargs()
    learned, _ = learn_dictionary(poses, **lkw)
    loss, w0, batches = regression()
    fitted = optimize(loss, w0, ADAM, 5, learning_rate=0.1, batches=batches).params
    return res, learned, np.asarray(fitted), prior


def _env(**extra):
    env = dict(os.environ, **extra)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")])
    return env


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _same_lift(iterations, objective, pose3d, res):
    """The same frames in the same order, to float64 rounding: a sharded program rounds its
    batched products differently, and a frame still creeping along a flat valley after its 60
    iterations amplifies that (here one frame, to about 2e-4, where its objective still agrees
    to 1e-7: 6e-5 before the block program held one branch of the ridge metric, which moved
    the rounding); most agree to about 1e-8."""
    np.testing.assert_array_equal(iterations, res.iterations)
    np.testing.assert_allclose(objective, res.objective, rtol=1e-7)
    err = np.abs(pose3d - res.pose3d).max(axis=(1, 2))
    assert np.median(err) < 1e-7 and err.max() < 1e-3, err


def _agrees(out, one_device, devices, processes):
    res, learned, fitted, prior = one_device
    assert int(out["devices"]) == devices and int(out["processes"]) == processes
    # each process (or the one process) lifts its np.array_split share; gather=False keeps it
    n = FRAMES if processes == 1 else -(-FRAMES // processes)
    assert int(out["share_frames"]) == n
    _same_lift(out["lift_iterations"], out["lift_objective"], out["lift_pose3d"], res)
    # the bone prior and the flip average after the solve, on each process's share: one
    # device's frames
    err = np.abs(out["prior_share_pose3d"] - prior.pose3d[:n]).max(axis=(1, 2))
    assert np.median(err) < 1e-6 and err.max() < 1e-3, err
    assert np.abs(prior.pose3d - res.pose3d).max() > 1e-3      # the prior moved the poses
    # float32 learning: the per-device partial sums of the gradient round differently
    np.testing.assert_allclose(out["Bu"], learned.Bu, atol=2e-5)
    np.testing.assert_allclose(out["Bv"], learned.Bv, atol=2e-5)
    # the shared training loop: split batch elements, a replicated Python number
    np.testing.assert_allclose(out["fitted"], fitted, rtol=1e-5, atol=1e-6)
    assert np.abs(fitted).max() > 0.3                    # five Adam steps of 0.1 moved it


# slow: each of these starts interpreters that import JAX and compile lift and a learning step
@pytest.mark.slow
def test_two_devices_equal_one(one_device, tmp_path):
    out = tmp_path / "mesh.npz"
    subprocess.run([sys.executable, "-m", "tests._mesh_run", "devices", str(out)], cwd=REPO,
                   env=_env(XLA_FLAGS="--xla_force_host_platform_device_count=2"),
                   timeout=TIMEOUT_S, check=True)
    _agrees(np.load(out), one_device, devices=2, processes=1)


@pytest.mark.slow
def test_two_processes_joined_by_jax_distributed_equal_one(one_device, tmp_path):
    out, port = tmp_path / "mesh.npz", _free_port()
    procs = [subprocess.Popen([sys.executable, "-m", "tests._mesh_run", "process", str(out),
                               str(rank), "2", str(port)], cwd=REPO, env=_env())
             for rank in range(2)]
    try:
        codes = [p.wait(timeout=TIMEOUT_S) for p in procs]
    finally:
        for p in procs:
            p.kill()
    assert codes == [0, 0]
    _agrees(np.load(out), one_device, devices=2, processes=2)


@pytest.mark.slow
def test_lift_parallel_equals_one_process(one_device):
    x2d, d, kw = lift_problem()
    two = lift_parallel(x2d, d, n_workers=2, timeout=TIMEOUT_S, **kw)
    res = one_device[0]
    _same_lift(two.iterations, two.objective, two.pose3d, res)


def test_lift_parallel_refuses_its_own_settings():
    x2d, d, _ = lift_problem()
    with pytest.raises(TypeError, match="mesh"):
        lift_parallel(x2d, d, n_workers=2, mesh="all")


def test_mesh_argument_is_checked():
    x2d, d, _ = lift_problem()
    with pytest.raises(ValueError, match="mesh must be"):
        lift(x2d, d, mesh="gpus")
