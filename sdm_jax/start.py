"""A learned start camera: a small network from 2D joints to the camera (``init="learned"``).

The outer loop of Algorithm 1 is a fixed-point iteration on the camera alone (the codes are a
function of it), so where it ends depends on where the camera starts. The mean-shape start fits
one average body to each frame; this module regresses the camera from the 2D pose itself,
trained on 3D mocap seen by random virtual cameras (no dataset calibration): the regime of the
dictionary, 3D poses only.

The target camera of a training view is the rotation that best maps the dictionary's mean
training shape onto that view's camera-frame pose (:func:`~sdm_jax.camera.kabsch_cameras`),
so the network predicts cameras in the dictionary's own frame and its output is a start that
``lift`` takes as it takes any ``(F, 2, 3)`` camera.

The network is a tuple of arrays ``(W0, b0, W1, b1, ..., Wn, bn)``: an MLP with ReLU hidden
layers from :func:`features` ``(3P,)`` to six numbers, two 3-vectors that Gram-Schmidt turns
into the camera's orthonormal rows (the continuous 6D rotation representation of Zhou et al.,
CVPR 2019). A :class:`~sdm_jax.dictionary.Dictionary` stores it (``camera_start``) and
:func:`sdm_jax.lift.lift` uses it with ``init="learned"`` (and by default, when present).
"""

from __future__ import annotations

import itertools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from sdm_jax._checks import as_array, positive_int
from sdm_jax.camera import kabsch_cameras
from sdm_jax.train import ADAM, epoch_batches, optimize

#: The training settings of :func:`fit` (chosen on Human3.6M S8 with S1, S5, S6, S7 views;
#: docs/accuracy-gap.md section 2b).
FIT_DEFAULTS = {"hidden": (128, 128), "steps": 4000, "batch_size": 1024,
                "learning_rate": 1e-3, "dropout": 0.2, "seed": 0}


def features(X, w):
    """``(3P,)`` network input of one frame: the 2D joints centred (weighted) and scaled to unit
    RMS, times the weights, then the weights themselves (so a missing joint, weight 0, reads as
    missing rather than as a joint at the centre).

    Args:
      X: ``(2, P)`` 2D joints, any unit; w: ``(P,)`` weights >= 0 with a positive sum.
    """
    c = (X @ w) / jnp.sum(w)
    Xc = (X - c[:, None]) * w[None, :]
    s = jnp.sqrt(jnp.sum(Xc * Xc) / jnp.maximum(jnp.sum(w), 1e-12))
    return jnp.concatenate([(Xc / jnp.maximum(s, 1e-12)).reshape(-1), w])


def mlp(layers, x):
    """The network ``layers`` ``(W0, b0, ..., Wn, bn)`` (ReLU hidden layers, linear output) at
    ``x`` ``(..., W0.shape[0])``."""
    h = x
    for i in range(0, len(layers) - 2, 2):
        h = jax.nn.relu(h @ layers[i] + layers[i + 1])
    return h @ layers[-2] + layers[-1]


def _gram_schmidt(o):
    """``(2, 3)`` orthonormal rows from six numbers ``(6,)``."""
    a, b = o[:3], o[3:]
    r1 = a / jnp.linalg.norm(a)
    b = b - jnp.dot(b, r1) * r1
    return jnp.stack([r1, b / jnp.linalg.norm(b)])


def predict_one(layers, X, w):
    """``(2, 3)`` camera of one frame ``X`` ``(2, P)`` with weights ``w`` ``(P,)``."""
    return _gram_schmidt(mlp(layers, features(X, w)))


def check_layers(layers, num_joints: int, what: str = "camera_start", outputs: int = 6) -> tuple:
    """``layers`` as a tuple of float arrays, validated: an MLP from ``3 P`` inputs to
    ``outputs`` outputs (6 for a start network), consecutive shapes matching, every value
    finite. Raises ``ValueError`` naming the problem."""
    if not isinstance(layers, (tuple, list)) or len(layers) < 2 or len(layers) % 2:
        raise ValueError(f"{what} must be a sequence (W0, b0, ..., Wn, bn) of arrays, got "
                         f"{type(layers).__name__} of length "
                         f"{len(layers) if hasattr(layers, '__len__') else '?'}")
    out = []
    width = 3 * int(num_joints)
    for i in range(0, len(layers), 2):
        W = as_array(layers[i], f"{what} W{i // 2}", ndim=2)
        b = as_array(layers[i + 1], f"{what} b{i // 2}", ndim=1)
        if W.shape[0] != width or b.shape != (W.shape[1],):
            raise ValueError(f"{what} layer {i // 2}: weights {W.shape} and bias {b.shape} do "
                             f"not follow from an input of width {width}")
        if not (np.all(np.isfinite(W)) and np.all(np.isfinite(b))):
            raise ValueError(f"{what} layer {i // 2} holds NaN or inf")
        out += [W, b]
        width = W.shape[1]
    if width != outputs:
        raise ValueError(f"{what} must end in {outputs} outputs, got {width}")
    return tuple(out)


def rotate_layers(layers, Q) -> tuple:
    """The network for a dictionary rotated by ``Q`` ``(3, 3)`` (atoms ``Q Y``): its cameras
    become ``R Q^T``. Rotating both output 3-vectors commutes with Gram-Schmidt, so this is
    exact: only the last layer changes."""
    Q = np.asarray(Q, np.float64)
    T = np.kron(np.eye(2), Q.T)                 # (6, 6): each 3-vector row times Q^T
    W, b = np.asarray(layers[-2], np.float64), np.asarray(layers[-1], np.float64)
    dt = np.asarray(layers[-2]).dtype
    return tuple(layers[:-2]) + ((W @ T).astype(dt), (b @ T).astype(dt))


class FitResult(NamedTuple):
    """Outcome of :func:`fit`: ``layers`` the trained network, ``history`` ``(steps,)`` the
    training loss, ``wall_s`` seconds."""

    layers: tuple
    history: np.ndarray
    wall_s: float


def init_layers(key, sizes, dtype):
    """He-initialised ``(W0, b0, ..., Wn, bn)`` for layer widths ``sizes`` (input first)."""
    layers = []
    for a, b in itertools.pairwise(sizes):
        key, k = jax.random.split(key)
        layers += [jax.random.normal(k, (a, b), dtype) * np.sqrt(2.0 / a), jnp.zeros(b, dtype)]
    return tuple(layers)


def _loss(layers, batch, carry):
    X, w, R = batch
    pred = jax.vmap(lambda x, wi: predict_one(layers, x, wi))(X, w)
    loss = jnp.mean(jnp.sum((pred - R) ** 2, axis=(1, 2)))
    return loss, loss, carry


def dropout_weights(rng, n: int, P: int, rate: float) -> np.ndarray:
    """``(n, P)`` weights: ones, except that a ``rate`` fraction of the frames lose 1 to 3
    random joints (weight 0), as a detector's missing keypoints."""
    w = np.ones((n, P), np.float32)
    hit = np.flatnonzero(rng.random(n) < rate)
    for i, k in zip(hit, rng.integers(1, 4, hit.size)):
        w[i, rng.choice(P, size=min(int(k), P - 3), replace=False)] = 0.0
    return w


def training_views(x2d, gt3d) -> tuple[np.ndarray, np.ndarray]:
    """``x2d`` ``(N, 2, P)`` and ``gt3d`` ``(N, 3, P)`` as arrays, checked: matching shapes,
    finite values. Raises ``ValueError`` naming the problem."""
    x2d = as_array(x2d, "x2d", ndim=3)
    gt3d = as_array(gt3d, "gt3d", ndim=3)
    N, _, P = x2d.shape
    if x2d.shape[1] != 2 or gt3d.shape != (N, 3, P):
        raise ValueError(f"x2d must be (N, 2, P) and gt3d (N, 3, P) with the same N and P, got "
                         f"{x2d.shape} and {gt3d.shape}")
    if not (np.all(np.isfinite(x2d)) and np.all(np.isfinite(gt3d))):
        raise ValueError("x2d and gt3d must be finite")
    return x2d, gt3d


def train_network(loss, x2d, targets, outputs: int, *, hidden, steps: int, batch_size: int,
                  learning_rate: float, dropout: float, seed: int, progress: bool,
                  desc: str) -> FitResult:
    """The training loop of :func:`fit` and :func:`sdm_jax.depth.fit`: an MLP from
    :func:`features` ``(3P,)`` to ``outputs``, Adam with a cosine-decayed step over shuffled
    minibatches ``(X (B, 2, P), w (B, P), targets (B, ...))``, ``dropout`` of the views given 1
    to 3 missing joints (:func:`dropout_weights`); ``loss(layers, batch, carry)`` as
    :func:`sdm_jax.train.optimize` takes it.

    Args:
      x2d: ``(N, 2, P)`` checked views (:func:`training_views`); targets: ``(N, ...)`` float32.
    """
    steps, batch_size = positive_int(steps, "steps"), positive_int(batch_size, "batch_size")
    if not 0.0 <= float(dropout) < 1.0:
        raise ValueError(f"dropout must be in [0, 1), got {dropout}")
    hidden = tuple(positive_int(h, "hidden width") for h in hidden)
    N, _, P = x2d.shape
    X = x2d.astype(np.float32)
    rng = np.random.default_rng(seed)
    W = dropout_weights(rng, N, P, float(dropout))
    layers = init_layers(jax.random.PRNGKey(seed), (3 * P, *hidden, outputs), jnp.float32)
    schedule = optax.cosine_decay_schedule(float(learning_rate), steps)
    batches = ((X[i], W[i], targets[i]) for i in epoch_batches(N, min(batch_size, N), rng))
    res = optimize(loss, layers, ADAM, steps, learning_rate=schedule, batches=batches,
                   select="last", progress=progress, desc=desc)
    return FitResult(tuple(np.asarray(a, np.float32) for a in res.params),
                     np.asarray(res.history), float(res.wall_s))


def fit(x2d, gt3d, mean_shape, *, hidden=FIT_DEFAULTS["hidden"], steps: int = FIT_DEFAULTS["steps"],
        batch_size: int = FIT_DEFAULTS["batch_size"],
        learning_rate: float = FIT_DEFAULTS["learning_rate"],
        dropout: float = FIT_DEFAULTS["dropout"], seed: int = FIT_DEFAULTS["seed"],
        progress: bool = False) -> FitResult:
    """Train the start network on training views (Adam, cosine-decayed step, minibatches).

    The loss is the squared Frobenius distance between the predicted camera and the target
    camera (:func:`~sdm_jax.camera.kabsch_cameras` of ``mean_shape`` onto ``gt3d``), averaged
    over the batch.

    Args:
      x2d: ``(N, 2, P)`` training 2D views (any unit; each frame is normalised);
      gt3d: ``(N, 3, P)`` the same views' camera-frame 3D poses;
      mean_shape: ``(3, P)`` the dictionary's mean training shape (its frame defines the
        cameras; ``sdm_jax.lift.mean_shape``);
      hidden: widths of the hidden layers; steps, batch_size, learning_rate (Adam's peak),
      dropout: fraction of training frames given 1 to 3 missing joints; seed: initial weights
        and minibatch order.
    Returns:
      :class:`FitResult`; ``layers`` float32.
    """
    x2d, gt3d = training_views(x2d, gt3d)
    if x2d.shape[2] < 3:
        raise ValueError(f"at least 3 joints are needed, got P={x2d.shape[2]}")
    R = kabsch_cameras(gt3d, mean_shape).astype(np.float32)
    return train_network(_loss, x2d, R, 6, hidden=hidden, steps=steps, batch_size=batch_size,
                         learning_rate=learning_rate, dropout=dropout, seed=seed,
                         progress=progress, desc="camera start")
