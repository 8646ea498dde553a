"""The SDM solver as a trainable layer: an Equinox module mapping (F, 2, P) to (F, 3, P).

Parameters are the two dictionaries and ``(log alpha, log beta)``; gradients reach them by
implicit differentiation through the converged solution (:mod:`sdm_jax.implicit`), so the
layer drops into ``jax.grad`` / ``optax`` loops like any other Equinox module::

    layer = SDMLayer.from_dictionary(Dictionary.default("sdm"))
    pose = layer(x2d)                                  # (F, 3, P), camera frame
    loss, grads = eqx.filter_value_and_grad(loss_fn)(layer, x2d, gt)

:func:`fit` is supervised fine-tuning on the shared training loop (:mod:`sdm_jax.train`): 3D
supervision, PA-MPJPE loss, Adam, atoms projected back to the dictionary constraint after
every step (:func:`sdm_jax.learn.project_atoms`, as in dictionary learning).
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from sdm_jax._checks import as_array, positive_int
from sdm_jax.camera import residual_operator
from sdm_jax.dictionary import Dictionary, resolve_hyperparameters
from sdm_jax.engine import resolve_mesh
from sdm_jax.implicit import DiffSolution, solve_differentiable
from sdm_jax.learn import project_atoms
from sdm_jax.lift import mean_shape
from sdm_jax.metrics import pa_mpjpe
from sdm_jax.solvers import alternating as alt
from sdm_jax.solvers.rotation import shape_camera
from sdm_jax.start import predict_one
from sdm_jax.train import ADAM, epoch_batches, optimize

OUTPUTS = ("camera", "canonical")


class SDMLayer(eqx.Module):
    """Differentiable SDM lifting layer.

    Attributes:
      Bu: ``(K, 3, P)`` sparse atoms; Bv: ``(Kv, 3, P)`` dense atoms.
      log_alpha, log_beta: ``()`` log hyperparameters (normalised problem, as in ``lift``).
      config: static primal solver settings; polish: Newton polish steps.
      output: ``"camera"`` (``pose3d_camera``) or ``"canonical"`` (``pose3d``).
      mean_shape: ``(3, P)`` centred mean training shape or ``None``. With it, frames given no
        start camera start from the camera fitted to this shape (``lift``'s ``init="mean"``);
        without it, from the identity. It is a constant of the layer: no gradient reaches it.
      camera_start: the dictionary's start network (:mod:`sdm_jax.start`) or ``None``; when
        present it predicts the start cameras instead (``lift``'s ``init="learned"``, which
        ``"auto"`` picks). A constant too.
    """

    Bu: jax.Array
    Bv: jax.Array
    log_alpha: jax.Array
    log_beta: jax.Array
    config: alt.Config = eqx.field(static=True, default=alt.Config())
    polish: int = eqx.field(static=True, default=1)
    output: str = eqx.field(static=True, default="camera")
    mean_shape: jax.Array | None = None
    camera_start: tuple | None = None

    def __check_init__(self):
        if self.output not in OUTPUTS:
            raise ValueError(f"output must be one of {OUTPUTS}, got {self.output!r}")
        if jnp.ndim(self.Bu) != 3 or jnp.shape(self.Bu)[1] != 3:
            raise ValueError(f"Bu must have shape (K, 3, P), got {jnp.shape(self.Bu)}")
        if jnp.ndim(self.Bv) != 3 or jnp.shape(self.Bv)[1:] != jnp.shape(self.Bu)[1:]:
            raise ValueError(f"Bv must have shape (Kv, 3, {jnp.shape(self.Bu)[2]}), got "
                             f"{jnp.shape(self.Bv)}")
        if self.mean_shape is not None and jnp.shape(self.mean_shape) != jnp.shape(self.Bu)[1:]:
            raise ValueError(f"mean_shape must have shape {jnp.shape(self.Bu)[1:]}, got "
                             f"{jnp.shape(self.mean_shape)}")

    @classmethod
    def from_dictionary(cls, dictionary: Dictionary, alpha: float | None = None,
                        beta: float | None = None, init: str = "auto", **kwargs) -> SDMLayer:
        """Start from an SDM :class:`Dictionary` (its dtype is kept) and hyperparameters > 0.

        ``alpha``/``beta`` default to the values the dictionary records
        (:func:`sdm_jax.dictionary.resolve_hyperparameters`), else the package defaults.
        ``init``: ``"auto"`` (as in ``lift``) keeps the dictionary's start network or, without
        one, its mean training shape, when it records one, for the start cameras;
        ``"identity"`` starts every frame from ``[I | 0]``.
        """
        if init not in ("auto", "identity"):
            raise ValueError(f"init must be 'auto' or 'identity', got {init!r}")
        if not isinstance(dictionary, Dictionary) or dictionary.Bv is None:
            raise ValueError("SDMLayer needs an SDM Dictionary (with Bv)")
        alpha, beta = resolve_hyperparameters(dictionary, alpha, beta)
        if not (alpha > 0 and beta > 0):
            raise ValueError(f"alpha and beta must be > 0 (log-parametrised), got {alpha}, {beta}")
        dt = dictionary.Bu.dtype
        m = mean_shape(dictionary) if init == "auto" else None
        net = dictionary.camera_start if init == "auto" else None
        return cls(Bu=dictionary.Bu, Bv=dictionary.Bv, log_alpha=jnp.log(jnp.asarray(alpha, dt)),
                   log_beta=jnp.log(jnp.asarray(beta, dt)),
                   mean_shape=None if m is None else jnp.asarray(m, dt),
                   camera_start=None if net is None else tuple(jnp.asarray(a, dt) for a in net),
                   **kwargs)

    @property
    def alpha(self):
        return jnp.exp(self.log_alpha)

    @property
    def beta(self):
        return jnp.exp(self.log_beta)

    def start_cameras(self, x2d, weights=None):
        """``(F, 2, 3)`` start cameras for ``(F, 2, P)`` frames: the :attr:`camera_start`
        network's (as ``lift``'s ``init="learned"``), else the weak-perspective fit of
        :attr:`mean_shape` (:func:`~sdm_jax.solvers.rotation.shape_camera` from the identity,
        as ``lift``'s ``init="mean"``), or ``None`` (the identity) without either.
        Gradients do not flow through them."""
        w = jnp.ones(x2d.shape[::2], x2d.dtype) if weights is None else jnp.asarray(weights)
        if self.camera_start is not None:
            net = jax.lax.stop_gradient(self.camera_start)
            return jax.lax.stop_gradient(
                jax.vmap(lambda x, wi: predict_one(net, x, wi))(x2d, w))
        if self.mean_shape is None:
            return None
        return jax.lax.stop_gradient(_mean_shape_starts(
            x2d, w, jax.lax.stop_gradient(self.mean_shape), weighted=weights is not None))

    def solve(self, x2d, weights=None, R0=None) -> DiffSolution:
        """Full solutions for ``(F, 2, P)`` input (optional ``(F, P)`` weights and ``(F, 2, 3)``
        start cameras; :meth:`start_cameras` when ``None``), batched."""
        x2d = jnp.asarray(x2d)
        if x2d.ndim != 3 or x2d.shape[1] != 2 or x2d.shape[2] != self.Bu.shape[2]:
            raise ValueError(f"x2d must have shape (F, 2, {self.Bu.shape[2]}), got {x2d.shape}")

        if R0 is not None and tuple(jnp.shape(R0)) != (x2d.shape[0], 2, 3):
            raise ValueError(f"R0 must have shape ({x2d.shape[0]}, 2, 3), got {jnp.shape(R0)}")

        def one(x, w, r):
            return solve_differentiable(x, self.Bu, self.Bv, self.alpha, self.beta, weights=w,
                                        config=self.config, polish=self.polish, R0=r)

        w = None if weights is None else jnp.asarray(weights)
        r = self.start_cameras(x2d, w) if R0 is None else jnp.asarray(R0)
        return jax.vmap(one, in_axes=(0, None if w is None else 0, None if r is None else 0))(
            x2d, w, r)

    def __call__(self, x2d, weights=None, R0=None):
        """``(F, 2, P)`` 2D joints -> ``(F, 3, P)`` 3D poses (``(2, P)`` -> ``(3, P)``); optional
        weights ``(F, P)`` and start cameras ``(F, 2, 3)`` (see :meth:`solve`)."""
        single = jnp.ndim(x2d) == 2
        lead = (lambda a: None if a is None else jnp.asarray(a)[None]) if single else (
            lambda a: a)
        x, w, r = lead(x2d), lead(weights), lead(R0)
        s = self.solve(x, w, r)
        out = s.pose3d_camera if self.output == "camera" else s.pose3d
        return out[0] if single else out

    def project(self) -> SDMLayer:
        """Atoms back to the dictionary constraint: zero mean over joints, ``||atom||_F <= 1``
        (:func:`sdm_jax.learn.project_atoms`, the projection dictionary learning uses)."""
        return eqx.tree_at(lambda m: (m.Bu, m.Bv), self,
                           (project_atoms(self.Bu), project_atoms(self.Bv)))

    def to_dictionary(self, skeleton: str = "unknown", metadata: dict | None = None) -> Dictionary:
        """The current atoms as a :class:`Dictionary` (for ``lift`` or ``save``), recording the
        layer's alpha/beta (``metadata["solver"]``) and its mean shape, so that ``lift`` with
        the dictionary's defaults solves what the layer solves."""
        meta = dict(metadata or {})
        if self.mean_shape is not None and "normalisation" not in meta:
            meta["normalisation"] = {"mean_shape": np.asarray(self.mean_shape, float).tolist()}
        d = Dictionary.from_arrays(np.asarray(self.Bu), np.asarray(self.Bv), skeleton=skeleton,
                                   metadata=meta, dtype=self.Bu.dtype,
                                   camera_start=self.camera_start)
        if "solver" in meta:
            return d
        return d.with_hyperparameters(float(self.alpha), float(self.beta), "SDMLayer")


@partial(jax.jit, static_argnames=("weighted",))
def _mean_shape_starts(x2d, w, Y, weighted):
    """``(F, 2, 3)`` cameras fitting ``Y`` ``(3, P)`` to each frame (``SDMLayer.start_cameras``),
    one compiled program: called eagerly (as ``fit`` does), the fit's unrolled 3x3 algebra would
    dispatch thousands of small operations."""
    start = jnp.eye(2, 3, dtype=Y.dtype)[None]
    S = residual_operator if weighted else (lambda wi: None)
    return jax.vmap(lambda x, wi: shape_camera(x, Y, S(wi), start))(x2d, w)


def pa_mpjpe_loss(layer: SDMLayer, x2d, gt3d, R0=None):
    """Mean PA-MPJPE ``()`` of ``layer(x2d, R0=R0)`` for ``(F, 2, P)`` input against ``gt3d``
    ``(F, 3, P)`` (``R0``: optional ``(F, 2, 3)`` start cameras)."""
    return jnp.mean(pa_mpjpe(layer(x2d, R0=R0), gt3d))


class FitResult(NamedTuple):
    """Outcome of :func:`fit`.

    Attributes:
      layer: the trained layer (with ``validation``: the checkpoint of lowest validation loss).
      losses: per-step training losses.
      wall_s: seconds.
      validation: ``(step, loss)`` pairs, one per evaluation (empty without ``validation``);
        step 0 is the starting layer.
      best_step: the step whose parameters ``layer`` holds (``steps`` without ``validation``).
    """

    layer: SDMLayer
    losses: list
    wall_s: float
    validation: list
    best_step: int


def _pairs(x2d, gt3d, R0, what):
    """Checked ``(F, 2, P)`` / ``(F, 3, P)`` arrays and optional ``(F, 2, 3)`` cameras."""
    X = as_array(x2d, f"{what} x2d", ndim=3)
    G = as_array(gt3d, f"{what} gt3d", ndim=3)
    if X.shape[0] != G.shape[0] or X.shape[1] != 2 or G.shape[1] != 3 or X.shape[2] != G.shape[2]:
        raise ValueError(f"{what} x2d (F, 2, P) and gt3d (F, 3, P) disagree: {X.shape} vs "
                         f"{G.shape}")
    R = None
    if R0 is not None:
        R = as_array(R0, f"{what} R0", ndim=3)
        if R.shape != (X.shape[0], 2, 3):
            raise ValueError(f"{what} R0 must have shape ({X.shape[0]}, 2, 3), got {R.shape}")
        gram = np.einsum("fij,fkj->fik", R, R)
        if np.abs(gram - np.eye(2)).max() > 1e-3:
            raise ValueError(f"{what} R0 must hold cameras with orthonormal rows")
    return X, G, R


def fit(layer: SDMLayer, x2d, gt3d, *, steps: int = 30,
        learning_rate: float | optax.Schedule = 1e-3, batch_size: int = 32,
        train_hyper: bool = True, seed: int = 0, progress: bool = True, R0=None,
        validation: tuple | None = None, eval_every: int = 100, mesh=None) -> FitResult:
    """Supervised fine-tuning with Adam: minibatches of ``(F, 2, P)`` / ``(F, 3, P)`` pairs.

    Args:
      layer: the starting :class:`SDMLayer`.
      x2d, gt3d: training data; the loss is PA-MPJPE in ``gt3d``'s unit.
      steps, batch_size, seed: Adam on minibatches drawn without replacement.
      learning_rate: a constant step or an optax schedule (step count -> step), e.g.
        ``optax.cosine_decay_schedule``: a decaying step makes the last iterate far less noisy.
      train_hyper: also learn ``log_alpha``/``log_beta`` (else only the dictionaries).
      progress: tqdm bar.
      R0: optional ``(F, 2, 3)`` start cameras of the training frames (e.g. the true cameras:
        the gradient is then that of the solution in the right basin); the layer's
        :meth:`SDMLayer.start_cameras` otherwise.
      validation: optional ``(x2d, gt3d)`` or ``(x2d, gt3d, R0)`` held-out frames, shapes as
        above. Their mean PA-MPJPE is measured before the first step, every ``eval_every``
        steps and after the last, and the parameters of the lowest one are returned (early
        stopping by checkpoint selection, so a noisy late step cannot spoil the result).
      mesh: ``None`` or a :class:`jax.sharding.Mesh` (``"all"``: every device): data
        parallelism, each minibatch split over its devices (``batch_size`` a multiple of their
        number) and the gradients summed across them (:mod:`sdm_jax.train`).
    Returns:
      :class:`FitResult`.
    """
    X, G, R = _pairs(x2d, gt3d, R0, "training")
    if X.shape[2] != layer.Bu.shape[2]:
        raise ValueError(f"training x2d has {X.shape[2]} joints, the layer {layer.Bu.shape[2]}")
    positive_int(steps, "steps")
    positive_int(batch_size, "batch_size")
    positive_int(eval_every, "eval_every")
    val = None
    if validation is not None:
        if not isinstance(validation, tuple | list) or len(validation) not in (2, 3):
            raise ValueError("validation must be (x2d, gt3d) or (x2d, gt3d, R0)")
        val = _pairs(*validation, None, "validation") if len(validation) == 2 else _pairs(
            *validation, "validation")
        if val[0].shape[2] != X.shape[2]:
            raise ValueError(f"validation has {val[0].shape[2]} joints, training {X.shape[2]}")
    dt = layer.Bu.dtype
    F = X.shape[0]
    # Missing start cameras are the layer's (SDMLayer.start_cameras, computed once: they do
    # not change during training), and train_hyper is a traced flag: every fit call at given
    # shapes then runs one compiled step.
    R = _starts(layer, X, dt) if R is None else R
    hyper = jnp.asarray(bool(train_hyper))
    rng = np.random.default_rng(seed)
    batches = ((jnp.asarray(X[b], dt), jnp.asarray(G[b], dt), jnp.asarray(R[b], dt), hyper)
               for b in epoch_batches(F, min(int(batch_size), F), rng))
    validate = None
    if val is not None:
        vx, vg = jnp.asarray(val[0], dt), jnp.asarray(val[1], dt)
        vr = jnp.asarray(_starts(layer, val[0], dt) if val[2] is None else val[2], dt)
        validate = lambda m: _mean_pa_mpjpe(m, _solve_frames(m, vx, vr), vg)
    res = optimize(_fit_loss, layer, ADAM, int(steps), learning_rate=learning_rate,
                   batches=batches,
                   projection=SDMLayer.project, validate=validate, validate_every=int(eval_every),
                   nonfinite="skip", mesh=resolve_mesh(mesh), split=(True, True, True, False),
                   progress=progress, desc="fit SDMLayer")
    return FitResult(layer=res.params, losses=res.history.tolist(), wall_s=res.wall_s,
                     validation=res.validation, best_step=res.best_step)


def _starts(layer: SDMLayer, X, dt) -> np.ndarray:
    """``(F, 2, 3)`` start cameras of ``(F, 2, P)`` frames: the layer's, else the identity."""
    R = layer.start_cameras(jnp.asarray(X, dt))
    return np.broadcast_to(np.eye(2, 3), (len(X), 2, 3)) if R is None else np.asarray(R)


def _fit_loss(layer, batch, carry):
    """Training loss of :func:`fit`: mean PA-MPJPE of a batch ``(x2d (B, 2, P), gt3d (B, 3, P),
    R0 (B, 2, 3), train_hyper ())``; without ``train_hyper`` the gradient in ``log_alpha`` and
    ``log_beta`` is exactly 0 (``where``, not a product, so a non-finite one cannot leak)."""
    x, g, r, hyper = batch
    gate = lambda a: jnp.where(hyper, a, jax.lax.stop_gradient(a))
    layer = eqx.tree_at(lambda m: (m.log_alpha, m.log_beta), layer, replace_fn=gate)
    return pa_mpjpe_loss(layer, x, g, r), None, carry


@jax.jit
def _solve_frames(layer: SDMLayer, x2d, R0) -> DiffSolution:
    """``layer.solve`` of ``(F, 2, P)`` frames from ``(F, 2, 3)`` start cameras, jit-compiled
    once per shape and shared by every :func:`fit` call (its validation)."""
    return layer.solve(x2d, R0=R0)


def _mean_pa_mpjpe(layer: SDMLayer, sol: DiffSolution, gt3d) -> float:
    """Mean PA-MPJPE of the layer's output pose in ``sol`` against ``(F, 3, P)`` ``gt3d``."""
    pose = sol.pose3d_camera if layer.output == "camera" else sol.pose3d
    return float(jnp.mean(pa_mpjpe(pose, gt3d)))


__all__ = ["FitResult", "SDMLayer", "fit", "pa_mpjpe_loss"]
