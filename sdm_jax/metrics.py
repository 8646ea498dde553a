"""3D pose error metrics in ``jax.numpy``: differentiable, batched over frames.

Inputs are predicted and ground-truth poses ``(F, 3, P)`` (or a single ``(3, P)`` pose, treated
as ``F = 1``) in any length unit; the errors come out in the same unit (the protocols pass mm).
Each metric is a one-frame kernel ``(3, P), (3, P) -> (P,)`` of per-joint distances, batched with
``vmap``:

* ``mpjpe``: plain Euclidean distance. The caller root-centres both poses (as every protocol
  does); nothing is aligned here.
* ``n_mpjpe``: after the least-squares scale ``s = <gt, pred> / <pred, pred>`` (VideoPose3D's
  ``n_mpjpe``: no translation, so also on root-centred poses).
* ``pa_mpjpe``: after the similarity Procrustes alignment (translation, rotation with the
  reflection fix, scale), VideoPose3D's ``p_mpjpe``.

``per_joint_*`` return ``(F, P)``; the plain names average over joints and return ``(F,)``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

_EPS = 1e-12


# -- one-frame kernels ------------------------------------------------------------------------
def _joint_dist(a, b):
    """(3, P), (3, P) -> (P,) Euclidean distance per joint."""
    # sqrt of a sum with a floor keeps the gradient finite at exact zero error.
    d2 = jnp.sum((a - b) ** 2, axis=0)
    return jnp.where(d2 > 0, jnp.sqrt(jnp.where(d2 > 0, d2, 1.0)), 0.0)


def _scale_align(pred, gt):
    """(3, P), (3, P) -> (3, P): ``s * pred`` with the least-squares scale s."""
    s = jnp.sum(pred * gt) / jnp.maximum(jnp.sum(pred * pred), _EPS)
    return s * pred


def _procrustes_align(pred, gt):
    """(3, P), (3, P) -> (3, P): ``s R pred + t`` closest to ``gt`` with R a proper rotation.

    Umeyama: with centred X (pred) and Y (gt), ``Y X^T = U S V^T``; ``R = U D V^T`` with
    ``D = diag(1, 1, sign det(U V^T))`` so a mirror image is never produced, and
    ``s = tr(S D) / ||X||^2``.
    """
    mu_p = jnp.mean(pred, axis=1, keepdims=True)
    mu_g = jnp.mean(gt, axis=1, keepdims=True)
    X, Y = pred - mu_p, gt - mu_g
    U, S, Vt = jnp.linalg.svd(Y @ X.T)
    d = jnp.sign(jnp.linalg.det(U @ Vt))
    d = jnp.where(d == 0, 1.0, d)
    D = jnp.concatenate([jnp.ones(2, X.dtype), d[None].astype(X.dtype)])
    R = (U * D) @ Vt
    s = jnp.sum(S * D) / jnp.maximum(jnp.sum(X * X), _EPS)
    return s * (R @ X) + mu_g


def _pj_mpjpe(pred, gt):
    return _joint_dist(pred, gt)


def _pj_n_mpjpe(pred, gt):
    return _joint_dist(_scale_align(pred, gt), gt)


def _pj_pa_mpjpe(pred, gt):
    return _joint_dist(_procrustes_align(pred, gt), gt)


# One compiled program per input shape: eager op-by-op dispatch of the SVD path is much slower.
_BATCHED = {name: jax.jit(jax.vmap(k)) for name, k in
            (("mpjpe", _pj_mpjpe), ("n_mpjpe", _pj_n_mpjpe), ("pa_mpjpe", _pj_pa_mpjpe))}


# -- front door -------------------------------------------------------------------------------
def _check_pair(pred, gt):
    """Shape (and, outside tracing, finiteness) checks; returns (F, 3, P) jnp arrays."""
    pred = pred if isinstance(pred, jax.Array) else jnp.asarray(np.asarray(pred, dtype=float))
    gt = gt if isinstance(gt, jax.Array) else jnp.asarray(np.asarray(gt, dtype=float))
    if pred.shape != gt.shape:
        raise ValueError(f"pred and gt shapes differ: {pred.shape} vs {gt.shape}")
    if pred.ndim == 2:
        pred, gt = pred[None], gt[None]
    if pred.ndim != 3 or pred.shape[1] != 3:
        raise ValueError(f"poses must have shape (F, 3, P) or (3, P), got {pred.shape}")
    if pred.shape[2] < 1:
        raise ValueError("poses have no joints (P = 0)")
    for name, a in (("pred", pred), ("gt", gt)):
        # NumPy, not jnp: inside a jit trace even a concrete array's jnp.isfinite is a tracer
        if not isinstance(a, jax.core.Tracer) and not np.all(np.isfinite(np.asarray(a))):
            raise ValueError(f"{name} contains NaN or inf")
    dtype = jnp.result_type(pred.dtype, gt.dtype, jnp.float32)
    return pred.astype(dtype), gt.astype(dtype)


def per_joint_mpjpe(pred, gt):
    """Per-joint position error. ``(F, 3, P), (F, 3, P) -> (F, P)``."""
    pred, gt = _check_pair(pred, gt)
    return _BATCHED["mpjpe"](pred, gt)


def per_joint_n_mpjpe(pred, gt):
    """Per-joint error after least-squares scaling of ``pred``. ``(F,3,P), (F,3,P) -> (F, P)``."""
    pred, gt = _check_pair(pred, gt)
    return _BATCHED["n_mpjpe"](pred, gt)


def per_joint_pa_mpjpe(pred, gt):
    """Per-joint error after similarity Procrustes. ``(F, 3, P), (F, 3, P) -> (F, P)``."""
    pred, gt = _check_pair(pred, gt)
    return _BATCHED["pa_mpjpe"](pred, gt)


def mpjpe(pred, gt):
    """Mean per-joint position error per frame. ``(F, 3, P), (F, 3, P) -> (F,)``."""
    return jnp.mean(per_joint_mpjpe(pred, gt), axis=-1)


def n_mpjpe(pred, gt):
    """MPJPE after least-squares scale (N-MPJPE) per frame. ``-> (F,)``."""
    return jnp.mean(per_joint_n_mpjpe(pred, gt), axis=-1)


def pa_mpjpe(pred, gt):
    """MPJPE after similarity Procrustes alignment (PA-MPJPE) per frame. ``-> (F,)``."""
    return jnp.mean(per_joint_pa_mpjpe(pred, gt), axis=-1)


PER_JOINT = {"mpjpe": per_joint_mpjpe, "n_mpjpe": per_joint_n_mpjpe,
             "pa_mpjpe": per_joint_pa_mpjpe}


# -- summaries --------------------------------------------------------------------------------
def per_action(values, labels) -> dict[str, float | np.ndarray]:
    """Mean of ``values`` over the frames of each label.

    Args:
      values: ``(F,)`` or ``(F, ...)`` (for example per-joint ``(F, P)``).
      labels: ``F`` hashable labels (action names).
    Returns:
      ``{label: mean}`` in order of first appearance; a float for ``(F,)`` input, else an
      ``(...)`` NumPy array.
    """
    v = np.asarray(values, dtype=np.float64)
    labels = list(labels)
    if v.ndim < 1 or v.shape[0] != len(labels):
        raise ValueError(f"values has {v.shape[0] if v.ndim else 0} frames but labels has "
                         f"{len(labels)}")
    out: dict = {}
    arr = np.array(labels, dtype=object)
    for lab in dict.fromkeys(labels):
        m = v[arr == lab].mean(axis=0)
        out[lab] = float(m) if v.ndim == 1 else m
    return out


def error_cdf(errors, thresholds):
    """Fraction of errors ``<= t`` for each threshold (the error CDF of the paper's Fig. 4b).

    Args:
      errors: any shape (flattened), for example ``(F,)`` or per-joint ``(F, P)``.
      thresholds: ``(T,)``.
    Returns:
      ``(T,)`` fractions in ``[0, 1]`` (jnp).
    """
    e = jnp.ravel(jnp.asarray(errors))
    t = jnp.atleast_1d(jnp.asarray(thresholds))
    if t.ndim != 1:
        raise ValueError(f"thresholds must be 1-D, got shape {t.shape}")
    if e.size == 0:
        raise ValueError("errors is empty")
    return jnp.mean(e[None, :] <= t[:, None], axis=1)


__all__ = [
    "PER_JOINT",
    "error_cdf",
    "mpjpe",
    "n_mpjpe",
    "pa_mpjpe",
    "per_action",
    "per_joint_mpjpe",
    "per_joint_n_mpjpe",
    "per_joint_pa_mpjpe",
]
