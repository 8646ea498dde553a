"""Random and planted SDM problems shared by the solver tests (float64 NumPy)."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def unit_atoms(rng, K, P):
    """``(K, 3, P)`` zero-mean atoms with unit Frobenius norm."""
    B = rng.normal(size=(K, 3, P))
    B -= B.mean(axis=2, keepdims=True)
    return B / np.linalg.norm(B.reshape(K, -1), axis=1)[:, None, None]


def planted(rng, K=24, Kv=12, P=12, n_active=3, noise=0.0):
    """A planted frame: sparse cu*, dense cv*, random rotation, X = R* Y* (+ noise)."""
    Bu, Bv = unit_atoms(rng, K, P), unit_atoms(rng, Kv, P)
    cu = np.zeros(K)
    cu[rng.choice(K, n_active, replace=False)] = rng.uniform(1.0, 3.0, n_active) * rng.choice(
        [-1, 1], n_active)
    cv = 0.3 * rng.normal(size=Kv)
    Q = Rotation.random(random_state=rng).as_matrix()
    Y = np.tensordot(cu, Bu, 1) + np.tensordot(cv, Bv, 1)
    X = Q[:2] @ Y + noise * rng.normal(size=(2, P))
    return {"X": X, "Bu": Bu, "Bv": Bv, "cu": cu, "cv": cv, "R": Q[:2], "Y": Y}


def planted_frames(rng, Bu, Bv, F, n_active=3):
    """``F`` planted frames of one dictionary, each drawn like :func:`planted`: ``X (F, 2, P)``,
    ``cu (F, K)``, ``cv (F, Kv)``, ``R (F, 2, 3)``."""
    frames = []
    for _ in range(F):
        K = Bu.shape[0]
        cu = np.zeros(K)
        cu[rng.choice(K, n_active, replace=False)] = rng.uniform(1.0, 3.0, n_active) * rng.choice(
            [-1, 1], n_active)
        cv = 0.3 * rng.normal(size=Bv.shape[0])
        Q = Rotation.random(random_state=rng).as_matrix()
        Y = np.tensordot(cu, Bu, 1) + np.tensordot(cv, Bv, 1)
        frames.append((Q[:2] @ Y, cu, cv, Q[:2]))
    X, cu, cv, R = (np.stack(a) for a in zip(*frames, strict=True))
    return {"X": X, "cu": cu, "cv": cv, "R": R}


def synthetic_frames(seed=0, K=8, Kv=3, P=9, F=8, noise=0.02):
    """Frames from a known dictionary: ``(x2d (F,2,P), gt3d (F,3,P), Bu, Bv)``; 2 active atoms,
    small dense part, a random rotation per frame."""
    rng = np.random.default_rng(seed)

    def atoms(n):
        B = rng.standard_normal((n, 3, P))
        B -= B.mean(2, keepdims=True)
        return B / np.linalg.norm(B, axis=(1, 2), keepdims=True)

    Bu, Bv = atoms(K), atoms(Kv)
    gt = []
    for f in range(F):
        cu = np.zeros(K)
        cu[rng.choice(K, 2, replace=False)] = 2 + rng.standard_normal(2)
        Y = np.einsum("k,kdp->dp", cu, Bu) + 0.3 * np.einsum("k,kdp->dp",
                                                              rng.standard_normal(Kv), Bv)
        gt.append(Rotation.random(random_state=seed * 100 + f).as_matrix() @ Y)
    gt = np.stack(gt)
    return gt[:, :2] + noise * rng.standard_normal((F, 2, P)), gt, Bu, Bv


def write_tiny_cmu(path, frames: int = 16):
    """A CMU-layout ``positions_3d.npz`` at ``path`` (38 joints, metres, z up) made from the
    shipped example: three short train sequences and a test sequence of NaN that must never be
    read. Returns ``path``."""
    from importlib import resources

    from sdm_jax.data.cmu import CMU15_INDICES, NUM_JOINTS

    ref = resources.files("sdm_jax") / "assets" / "example_cmu_walking.npz"
    with resources.as_file(ref) as p, np.load(p) as f:
        gt = f["pose3d_camera_m"][:frames].astype(np.float64)                  # (F, 3, 15) m
    world = np.swapaxes(gt, 1, 2)[:, :, [0, 2, 1]] * [1, 1, -1]               # (F, 15, 3)
    full = np.repeat(world[:, :1], NUM_JOINTS, axis=1)
    full[:, list(CMU15_INDICES)] = world
    rng = np.random.default_rng(0)
    seqs = {f"train/walking/{k}": full[::s] + rng.normal(0, 0.01, full[::s].shape)
            for k, s in (("a", 1), ("b", -1), ("c", 1))}
    seqs["test/walking/d"] = full * np.nan
    np.savez(path, **{k: v.astype(np.float32) for k, v in seqs.items()})
    return path


def example_frames(frames: int, seed: int = 0) -> np.ndarray:
    """``(frames, 2, 15)`` float32 2D joints (pixels): the shipped CMU walking example tiled,
    each copy moved by 1-pixel noise so that no two frames are equal."""
    from importlib import resources

    ref = resources.files("sdm_jax") / "assets" / "example_cmu_walking.npz"
    with resources.as_file(ref) as p, np.load(p) as f:
        x = f["x2d"].astype(np.float64)
    x = np.concatenate([x] * (-(-frames // len(x))))[:frames]
    return (x + np.random.default_rng(seed).normal(0.0, 1.0, x.shape)).astype(np.float32)
