"""Multi-core lifting: frames split over worker processes give the one-process result.

float64. A frame's arithmetic depends on the batch shape only through the rounding of batched
products (about 1e-16), which 60 alternations amplify to about 1e-9: the processes see fewer
frames, so their batches shrink to the 16-frame bucket at other times. (In float32 a stop at tol
1e-6 is within a few ulps and can move by an iteration with the batch size.)
"""

from __future__ import annotations

import jax
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from sdm_jax import Dictionary, lift
from sdm_jax.lift import lift_parallel


# slow: about 40 s, two spawned interpreters each importing jax and compiling lift
@pytest.mark.slow
def test_two_processes_equal_one():
    d = Dictionary.default("sdm")
    Bu = np.asarray(d.Bu, np.float64)
    P = Bu.shape[2]
    rng = np.random.default_rng(1)
    F = 40
    codes = rng.uniform(0, 1, (F, Bu.shape[0])) * (rng.uniform(size=(F, Bu.shape[0])) < 0.03)
    Q = Rotation.random(F, random_state=1).as_matrix()
    X = Q[:, :2] @ np.einsum("fk,kdp->fdp", codes, Bu) + 0.05 * rng.standard_normal((F, 2, P))
    w = rng.uniform(0.5, 1.0, (F, P))
    kw = {"max_iter": 60, "dtype": "float64", "weights": w}
    with jax.enable_x64(True):
        one = lift(X, d, **kw)
    two = lift_parallel(X, d, n_workers=2, **kw)
    np.testing.assert_array_equal(two.iterations, one.iterations)
    np.testing.assert_allclose(two.objective, one.objective, rtol=1e-7)
    np.testing.assert_allclose(two.pose3d, one.pose3d, rtol=1e-6, atol=1e-8)
