"""A learned judge of depth order: which way each bone points, read from the 2D joints.

Under weak perspective, reflecting a bone's depth about its parent joint (the joints below it
moving with it) changes neither the 2D nor any bone length, and the SDM objective is nearly flat
across such flips (docs/accuracy-gap.md section 5d): the model alone cannot tell a knee bent
toward the camera from one bent away. This module learns, from 3D mocap seen by random virtual
cameras (no dataset calibration, the regime of the dictionary), a small network from the 2D
joints to the probability that each bone's child joint lies farther from the camera than its
parent; :func:`correct` flips the bones of a lifted pose that the network contradicts with a
confidence above :data:`THRESHOLD`.

A :class:`~sdm_jax.dictionary.Dictionary` stores the network (``depth_order``, trained by
``sdm learn-start`` with the start camera network) and :func:`sdm_jax.lift.lift` applies it
after the solve (``depth_order="auto"``, the default). A corrected pose keeps its 2D and its
bone lengths; it is no longer exactly a combination of the atoms.

The network is a tuple ``(W0, b0, ..., Wn, bn)`` (:func:`sdm_jax.start.mlp`) from
:func:`sdm_jax.start.features` ``(3P,)`` to ``P - 1`` logits, one per bone in the order of
:func:`sdm_jax.skeletons.bone_matrix`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax

from sdm_jax.skeletons import bone_matrix, get_skeleton
from sdm_jax.start import FitResult, check_layers, features, mlp, train_network, training_views

#: The training settings of :func:`fit` (docs/accuracy-gap.md section 5e).
FIT_DEFAULTS = {"hidden": (256, 256), "steps": 4000, "batch_size": 1024,
                "learning_rate": 1e-3, "dropout": 0.2, "seed": 0}

#: A bone is flipped when the network contradicts its depth sign with a confidence
#: ``|2 p - 1|`` above this (chosen on Human3.6M S8 from 0.5, 0.8, 0.9 and 0.95;
#: docs/accuracy-gap.md section 5e).
THRESHOLD = 0.8


def depth_labels(gt3d, skeleton) -> np.ndarray:
    """``(N, P - 1)`` float32: 1 where a bone's child joint is farther from the camera than its
    parent (larger depth, row 2 of the camera-frame poses ``gt3d`` ``(N, 3, P)``), else 0."""
    dz = np.asarray(gt3d)[:, 2, :] @ bone_matrix(skeleton)
    return (dz > 0).astype(np.float32)


def logits(layers, X, w):
    """``(P - 1,)`` logits of one frame ``X`` ``(2, P)`` with weights ``w`` ``(P,)``: positive
    where the network judges the bone's child joint farther from the camera than its parent."""
    return mlp(layers, features(X, w))


def check(layers, num_joints: int) -> tuple:
    """``layers`` validated as a depth-order network for ``num_joints`` joints
    (:func:`sdm_jax.start.check_layers` with ``P - 1`` outputs)."""
    return check_layers(layers, num_joints, "depth_order", outputs=int(num_joints) - 1)


def _subtrees(skeleton) -> np.ndarray:
    """``(P - 1, P)`` float: row ``b`` is 1 on bone ``b``'s child joint and every joint below."""
    sk = get_skeleton(skeleton)
    children = [j for j, p in enumerate(sk.parents) if p >= 0]
    M = np.zeros((len(children), sk.num_joints))
    for b, j in enumerate(children):
        todo = [j]
        while todo:
            k = todo.pop()
            M[b, k] = 1.0
            todo += [c for c, p in enumerate(sk.parents) if p == k]
    return M


def correct(pose_camera, bone_logits, skeleton, weights=None,
            threshold: float = THRESHOLD) -> tuple[np.ndarray, np.ndarray]:
    """Flip the bones whose depth sign the network contradicts.

    A flipped bone has its depth relative to its parent negated, and every joint below it moves
    with it in depth, so the 2D (under weak perspective) and every bone length stay as they
    were; the flips of different bones commute.

    Args:
      pose_camera: ``(F, 3, P)`` camera-frame poses (rows u, v, depth), any unit.
      bone_logits: ``(F, P - 1)`` the network's logits (:func:`logits`).
      skeleton: the joint set (name or :class:`~sdm_jax.skeletons.Skeleton`).
      weights: ``(F, P)`` joint weights or ``None``; a bone with a zero-weight joint is never
        flipped (the network did not see it).
      threshold: confidence ``|2 p - 1|`` in ``[0, 1)`` above which a contradicted bone flips.
    Returns:
      ``(poses (F, 3, P) float64, flipped (F, P - 1) bool)``.
    """
    Z = np.array(pose_camera, np.float64)
    lg = np.asarray(bone_logits, np.float64)
    F, _, P = Z.shape
    if lg.shape != (F, P - 1):
        raise ValueError(f"bone_logits must be (F, P - 1) = ({F}, {P - 1}), got {lg.shape}")
    if not 0.0 <= float(threshold) < 1.0:
        raise ValueError(f"threshold must be in [0, 1), got {threshold}")
    D = bone_matrix(skeleton)
    dz = Z[:, 2, :] @ D
    flip = (np.sign(dz) * np.sign(lg) < 0) & (np.abs(np.tanh(lg / 2.0)) > float(threshold))
    if weights is not None:
        seen = (np.asarray(weights) > 0).astype(np.float64)
        flip &= (seen @ np.abs(D)) == 2.0       # both joints of the bone seen
    Z[:, 2, :] -= 2.0 * (flip * dz) @ _subtrees(skeleton)
    return Z, flip


def _loss(layers, batch, carry):
    X, w, y = batch
    lg = jax.vmap(lambda x, wi: logits(layers, x, wi))(X, w)
    loss = jnp.mean(optax.sigmoid_binary_cross_entropy(lg, y))
    return loss, loss, carry


def fit(x2d, gt3d, skeleton, *, hidden=FIT_DEFAULTS["hidden"],
        steps: int = FIT_DEFAULTS["steps"], batch_size: int = FIT_DEFAULTS["batch_size"],
        learning_rate: float = FIT_DEFAULTS["learning_rate"],
        dropout: float = FIT_DEFAULTS["dropout"], seed: int = FIT_DEFAULTS["seed"],
        progress: bool = False) -> FitResult:
    """Train the depth-order network on training views (Adam, cosine-decayed step, minibatches;
    binary cross-entropy against :func:`depth_labels`).

    Args:
      x2d: ``(N, 2, P)`` training 2D views (any unit; each frame is normalised);
      gt3d: ``(N, 3, P)`` the same views' camera-frame 3D poses (depth in row 2);
      skeleton: their joint set; hidden, steps, batch_size, learning_rate, dropout (fraction of
        views given 1 to 3 missing joints), seed: as :func:`sdm_jax.start.fit`.
    Returns:
      :class:`~sdm_jax.start.FitResult`; ``layers`` float32.
    """
    x2d, gt3d = training_views(x2d, gt3d)
    sk = get_skeleton(skeleton)
    if sk.num_joints != x2d.shape[2]:
        raise ValueError(f"skeleton {sk.name!r} has {sk.num_joints} joints, the views "
                         f"{x2d.shape[2]}")
    return train_network(_loss, x2d, depth_labels(gt3d, sk), sk.num_joints - 1, hidden=hidden,
                         steps=steps, batch_size=batch_size, learning_rate=learning_rate,
                         dropout=dropout, seed=seed, progress=progress, desc="depth order")


__all__ = ["FIT_DEFAULTS", "THRESHOLD", "check", "correct", "depth_labels", "fit", "logits"]
