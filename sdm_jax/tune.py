"""Hyperparameter tuning: gradient descent on (log alpha, log beta) versus a grid search.

The validation loss is the mean PA-MPJPE of the lifted poses, differentiated through the
solver by implicit differentiation (:mod:`sdm_jax.implicit`): one solver call (all validation
frames, primal + implicit gradient) per optimiser step of the shared training loop
(:mod:`sdm_jax.train`). The grid search evaluates the same
loss with the production front door :func:`sdm_jax.lift` at every grid point. Both report the
number of solver calls they needed, a call being one solve of the whole validation set.

Data helper :func:`cmu_frames` builds the paper's CMU protocol (orthographic camera circling
the subject) from ``positions_3d.npz``.
"""

from __future__ import annotations

import functools
import itertools
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from sdm_jax._checks import as_array, nonneg_scalar, positive_int
from sdm_jax.dictionary import DEFAULT_INIT, Dictionary, resolve_hyperparameters
from sdm_jax.implicit import solve_differentiable
from sdm_jax.lift import learned_cameras, lift, mean_shape, mean_shape_cameras, resolved_init
from sdm_jax.metrics import pa_mpjpe
from sdm_jax.solvers import alternating as alt
from sdm_jax.train import ADAM, optimize

#: The paper's ranges, alpha in [0, 5] and beta in [0, 20], sampled densely near 0 where the
#: error changes fastest.
GRID_ALPHAS = (0.0, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0)
GRID_BETAS = (0.0, 0.5, 1.0, 2.0, 5.0, 10.0, 20.0)


class TuneResult(NamedTuple):
    """Outcome of :func:`tune_gradient`.

    alpha, beta: best iterate (lowest validation loss seen). loss: its validation PA-MPJPE.
    history: per step ``{"step", "alpha", "beta", "loss", "grad_log_alpha", "grad_log_beta"}``.
    solver_calls: validation-set solves (one per step). wall_s: seconds.
    """

    alpha: float
    beta: float
    loss: float
    history: list
    solver_calls: int
    wall_s: float


class GridResult(NamedTuple):
    """Outcome of :func:`grid_search`: ``errors`` ``(A, B)`` over ``alphas x betas``."""

    alphas: np.ndarray
    betas: np.ndarray
    errors: np.ndarray
    alpha: float
    beta: float
    loss: float
    solver_calls: int
    wall_s: float


def _check_data(x2d, gt3d, dictionary):
    if not isinstance(dictionary, Dictionary):
        raise TypeError(f"dictionary must be an sdm_jax.Dictionary, got {type(dictionary).__name__}")
    X = as_array(x2d, "x2d", ndim=3)
    G = as_array(gt3d, "gt3d", ndim=3)
    if X.shape[1] != 2 or G.shape[1] != 3 or X.shape[0] != G.shape[0] or X.shape[2] != G.shape[2]:
        raise ValueError(f"x2d must be (F, 2, P) and gt3d (F, 3, P) with the same F and P, got "
                         f"{X.shape} and {G.shape}")
    if X.shape[0] == 0:
        raise ValueError("empty validation set (F = 0)")
    if X.shape[2] != dictionary.num_joints:
        raise ValueError(f"data has P = {X.shape[2]} joints, the dictionary "
                         f"{dictionary.num_joints}")
    if dictionary.Bv is None:
        raise ValueError("tuning needs an SDM dictionary (with Bv); this is an SR dictionary")
    return X, G


def validation_loss(log_params, x2d, gt3d, Bu, Bv, R0=None, *, config: alt.Config | None = None,
                    polish: int = 1):
    """Mean PA-MPJPE of the lifted validation frames, differentiable in every argument.

    Args:
      log_params: ``(2,)`` ``(log alpha, log beta)``.
      x2d: ``(F, 2, P)``; gt3d: ``(F, 3, P)`` camera-frame ground truth (the loss is in its
        unit); Bu ``(K, 3, P)``, Bv ``(Kv, 3, P)``.
      R0: optional ``(F, 2, 3)`` start cameras (for example :func:`start_cameras`); the
        identity otherwise.
    Returns:
      ``()`` mean PA-MPJPE of ``pose3d_camera``.
    """
    alpha, beta = jnp.exp(log_params[0]), jnp.exp(log_params[1])

    def one(x, r):
        return solve_differentiable(x, Bu, Bv, alpha, beta, config=config, polish=polish,
                                    R0=r).pose3d_camera

    poses = jax.vmap(one, in_axes=(0, None if R0 is None else 0))(x2d, R0)
    return jnp.mean(pa_mpjpe(poses, gt3d))


def start_cameras(x2d, dictionary: Dictionary, init: str = DEFAULT_INIT):
    """``(F, 2, 3)`` start cameras for the validation frames ``x2d`` ``(F, 2, P)``, as ``lift``
    chooses them: ``"auto"`` is the dictionary's start network when it has one
    (``"learned"``, :func:`sdm_jax.lift.learned_cameras`), else the mean-shape fit when it
    records a mean shape (``"mean"``, :func:`sdm_jax.lift.mean_shape_cameras`), else ``None``
    (the identity), like ``"identity"``. They do not depend on alpha and beta, so the tuning
    computes them once."""
    if init not in ("auto", "learned", "mean", "identity"):
        raise ValueError(f"init must be 'auto', 'learned', 'mean' or 'identity', got {init!r}")
    if init == "learned" and dictionary.camera_start is None:
        raise ValueError("init='learned' needs a dictionary with a start camera network "
                         "(Dictionary.camera_start, made by `sdm learn-start` or "
                         "sdm_jax.fit_start)")
    init = resolved_init(init, dictionary)
    X = np.asarray(x2d, np.float64)
    w = np.ones((X.shape[0], X.shape[2]))
    if init == "learned":
        return learned_cameras(X, w, dictionary.camera_start, dtype=dictionary.Bu.dtype)
    Ybar = None if init == "identity" else mean_shape(dictionary)
    if Ybar is None:
        if init == "mean":
            raise ValueError("init='mean' needs the dictionary's mean training shape "
                             "(metadata['normalisation']['mean_shape'])")
        return None
    return mean_shape_cameras(X, w, Ybar, dtype=dictionary.Bu.dtype)


def evaluate(x2d, gt3d, dictionary: Dictionary, alpha: float | None = None,
             beta: float | None = None, **lift_kwargs):
    """Mean PA-MPJPE of :func:`sdm_jax.lift` on ``(F, 2, P)`` input against ``(F, 3, P)``.

    ``alpha``/``beta``: ``None`` means the dictionary's recorded values (as in ``lift``).
    """
    res = lift(x2d, dictionary, alpha=alpha, beta=beta, **lift_kwargs)
    return float(np.mean(np.asarray(pa_mpjpe(res.pose3d_camera, gt3d))))


def _tune_loss_fn(config, polish):
    """``(log_params (2,), (x2d, gt3d, Bu, Bv, R0), carry) -> (loss, None, carry)`` for the
    loop."""

    def loss(log_params, batch, carry):
        return validation_loss(log_params, *batch, config=config, polish=polish), None, carry

    return loss


_tune_loss_cached = functools.lru_cache(maxsize=16)(_tune_loss_fn)


def _tune_loss(config, polish):
    try:  # the same function for equal settings, so the compiled step is reused
        return _tune_loss_cached(config, polish)
    except TypeError:  # unhashable settings
        return _tune_loss_fn(config, polish)


def _params_and_grads(params, grads, aux):
    return params, grads


def tune_gradient(x2d, gt3d, dictionary: Dictionary, *, alpha0: float | None = None,
                  beta0: float | None = None, steps: int = 25, learning_rate: float = 0.15,
                  optimizer=None, config: alt.Config | None = None, polish: int = 1,
                  init: str = DEFAULT_INIT, progress: bool = True) -> TuneResult:
    """Learn ``(log alpha, log beta)`` by an Optax optimiser on the validation PA-MPJPE.

    Args:
      x2d: ``(F, 2, P)`` validation 2D; gt3d: ``(F, 3, P)`` camera-frame ground truth.
      dictionary: SDM :class:`Dictionary` (its dtype sets the computation dtype).
      alpha0, beta0: start (> 0); ``None`` means the dictionary's recorded values
        (:func:`sdm_jax.dictionary.resolve_hyperparameters`). steps: optimiser steps (= solver
        calls).
      learning_rate: Adam step on the log parameters (ignored when ``optimizer`` is given).
      optimizer: any ``optax.GradientTransformation``.
      config: primal solver settings (default: those of :func:`sdm_jax.lift`).
      init: the primal's start cameras, as in ``lift`` (:func:`start_cameras`): the default
        ``"auto"`` fits them to the dictionary's mean shape, so the loss is that of the
        solutions ``lift`` finds, not of the identity start's (often a wrong basin).
      progress: tqdm bar.
    Returns:
      :class:`TuneResult` with the best iterate seen. A non-finite gradient (a degenerate
      support at that iterate) ends the search there.
    """
    X, G = _check_data(x2d, gt3d, dictionary)
    positive_int(steps, "steps")
    alpha0, beta0 = resolve_hyperparameters(dictionary, alpha0, beta0)
    for v, n in ((alpha0, "alpha0"), (beta0, "beta0")):
        if nonneg_scalar(v, n) <= 0:
            raise ValueError(f"{n} must be > 0 (the search is over its logarithm)")
    dtype = dictionary.Bu.dtype
    config = alt.Config() if config is None else config
    # Adam's direction with a traced step: one compiled program for every learning_rate
    opt, lr = (ADAM, learning_rate) if optimizer is None else (optimizer, None)
    R0 = start_cameras(X, dictionary, init)
    batch = (jnp.asarray(X, dtype), jnp.asarray(G, dtype), dictionary.Bu, dictionary.Bv,
             None if R0 is None else jnp.asarray(R0, dtype))
    res = optimize(_tune_loss(config, int(polish)), jnp.log(jnp.asarray([alpha0, beta0], dtype)),
                   opt, int(steps), learning_rate=lr, batches=itertools.repeat(batch),
                   select="loss", nonfinite="stop", record=_params_and_grads, progress=progress,
                   desc="tune (gradient)")
    history = [{"step": k, "alpha": float(jnp.exp(p[0])), "beta": float(jnp.exp(p[1])),
                "loss": float(loss), "grad_log_alpha": float(g[0]), "grad_log_beta": float(g[1])}
               for k, (loss, (p, g)) in enumerate(zip(res.history, res.records, strict=True))]
    best = res.history[res.best_step]
    p = res.params
    return TuneResult(alpha=float(jnp.exp(p[0])), beta=float(jnp.exp(p[1])),
                      loss=float(best) if np.isfinite(best) else float("inf"), history=history,
                      solver_calls=len(history), wall_s=res.wall_s)


def grid_search(x2d, gt3d, dictionary: Dictionary, alphas=GRID_ALPHAS, betas=GRID_BETAS, *,
                progress: bool = True, **lift_kwargs) -> GridResult:
    """Validation PA-MPJPE at every ``(alpha, beta)`` of a grid, with :func:`sdm_jax.lift`.

    Args:
      x2d, gt3d: as :func:`tune_gradient`. alphas ``(A,)``, betas ``(B,)``: values >= 0.
      lift_kwargs: solver settings passed to :func:`sdm_jax.lift`.
    Returns:
      :class:`GridResult` (``errors`` is ``(A, B)``).
    """
    X, G = _check_data(x2d, gt3d, dictionary)
    a = np.array([nonneg_scalar(v, "alphas") for v in np.atleast_1d(alphas)])
    b = np.array([nonneg_scalar(v, "betas") for v in np.atleast_1d(betas)])
    if a.size == 0 or b.size == 0:
        raise ValueError("alphas and betas must be non-empty")
    errors = np.full((a.size, b.size), np.nan)
    t0 = time.perf_counter()
    pairs = [(i, j) for i in range(a.size) for j in range(b.size)]
    for i, j in _progress(pairs, progress, "tune (grid)"):
        errors[i, j] = evaluate(X, G, dictionary, float(a[i]), float(b[j]), **lift_kwargs)
    i, j = np.unravel_index(np.nanargmin(errors), errors.shape)
    return GridResult(alphas=a, betas=b, errors=errors, alpha=float(a[i]), beta=float(b[j]),
                      loss=float(errors[i, j]), solver_calls=len(pairs),
                      wall_s=time.perf_counter() - t0)


def cmu_frames(path, split: str = "train", n_frames: int = 48, *, elevation_deg: float = 0.0):
    """Evenly spaced frames of a CMU split under the paper's orbiting orthographic camera.

    Args:
      path: CMU ``positions_3d.npz``. split: ``"train"`` or ``"test"``.
      n_frames: how many frames, spread evenly over the concatenated sequences.
    Returns:
      ``(x2d (F, 2, 15) metres, gt3d (F, 3, 15) camera frame in mm)``.
    """
    from sdm_jax.data.cmu import load_sequences
    from sdm_jax.data.projection import orbit_orthographic

    positive_int(n_frames, "n_frames")
    poses = np.concatenate([s.positions for s in load_sequences(path, split=split)])
    if n_frames > poses.shape[0]:
        raise ValueError(f"n_frames={n_frames} exceeds the {poses.shape[0]} frames of {split!r}")
    idx = np.linspace(0, poses.shape[0] - 1, n_frames).round().astype(int)
    x2d, cam, _ = orbit_orthographic(poses[idx], elevation_deg=elevation_deg)
    return x2d, cam * 1000.0


def _progress(iterable, enabled, desc):
    if not enabled:
        return iterable
    from tqdm import tqdm

    return tqdm(iterable, desc=desc, leave=False)


__all__ = ["GRID_ALPHAS", "GRID_BETAS", "GridResult", "TuneResult", "cmu_frames", "evaluate",
           "grid_search", "start_cameras", "tune_gradient", "validation_loss"]
