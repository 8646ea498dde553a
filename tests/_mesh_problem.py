"""The problems tests/test_sharding.py solves on one device and on a mesh (tests/_mesh_run.py).

float64: a frame's arithmetic depends on the batch only through the rounding of batched
products (about 1e-16), which 60 alternations amplify to about 1e-9.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from sdm_jax import Dictionary

#: frames lifted: not a multiple of the slot buckets, so padding slots are exercised
FRAMES = 37


def lift_problem():
    """``(x2d (37, 2, 15), dictionary, lift keywords)``: views of sparse combinations of the
    shipped atoms, with noise and per-joint weights. The shipped start network is removed: the
    tolerances below were set for the mean-shape start's paths (another start moves which frames
    creep along flat valleys after 60 iterations, and so how far rounding carries)."""
    d = Dictionary.default("sdm").with_camera_start(None)
    Bu = np.asarray(d.Bu, np.float64)
    P = Bu.shape[2]
    rng = np.random.default_rng(1)
    codes = rng.uniform(0, 1, (FRAMES, d.K)) * (rng.uniform(size=(FRAMES, d.K)) < 0.03)
    Q = Rotation.random(FRAMES, random_state=1).as_matrix()
    x2d = (Q[:, :2] @ np.einsum("fk,kdp->fdp", codes, Bu)
           + 0.05 * rng.standard_normal((FRAMES, 2, P)))
    w = rng.uniform(0.5, 1.0, (FRAMES, P))
    # tol = 0: every frame runs all 60 iterations, so the meshes are compared on the same
    # arithmetic (a stop at a relative change of 1e-6 can move by an iteration with rounding)
    return x2d, d, {"max_iter": 60, "tol": 0.0, "dtype": "float64", "weights": w}


def with_proportions(d: Dictionary) -> Dictionary:
    """``d`` recording bone proportions (its mean shape's), so that ``lift``'s default applies
    the bone prior after the solve."""
    from sdm_jax.skeletons import bone_proportions

    norm = d.metadata["normalisation"]
    props = bone_proportions(np.asarray(norm["mean_shape"], np.float64)[None], d.skeleton)
    return d.with_metadata(normalisation={**norm, "bone_proportions": props.tolist()})


def learn_kwargs():
    """``(poses (64, 3, 15), learn_dictionary keywords)``: a short run on shipped atoms'
    combinations, batches of 16 (split 8 + 8 over two devices)."""
    d = Dictionary.default("sdm")
    rng = np.random.default_rng(2)
    B = np.asarray(d.Bu, np.float64)
    poses = np.einsum("nk,kdp->ndp", rng.normal(size=(64, d.K)) * (rng.random((64, d.K)) < 0.05),
                      B)
    poses /= np.sqrt((poses ** 2).mean(axis=(1, 2)))[:, None, None]
    return poses, {"K": 8, "Kv": 4, "steps": 6, "batch_size": 16, "eval_size": 16,
                   "progress": False, "seed": 0}


def regression():
    """``(loss_fn, params, batches)`` of a least-squares fit for ``sdm_jax.train.optimize``:
    batches ``(X (16, 3), y (16,), weight)``, the weight a Python float (replicated, static)."""
    import jax.numpy as jnp

    rng = np.random.default_rng(3)
    X = rng.normal(size=(5, 16, 3)).astype(np.float32)
    y = (X @ np.array([1.0, -2.0, 0.5], np.float32)).astype(np.float32)

    def loss(w, batch, carry):
        Xb, yb, weight = batch
        return weight * jnp.mean((Xb @ w - yb) ** 2), None, carry

    return loss, jnp.zeros(3, jnp.float32), [(X[i], y[i], 0.5) for i in range(5)]
