"""The front door: ``lift`` 2D joints to 3D with a :class:`~sdm_jax.Dictionary`.

Validate (NumPy, before any tracing, with messages a user can act on) -> plan (normalise, pick
the start, build the batched programs) -> execute (:mod:`sdm_jax.engine` over the per-frame
kernels of :mod:`sdm_jax.solvers`) -> assemble a :class:`LiftResult`; with a ``mesh``, over
several devices and ``jax.distributed`` processes. Also here: :func:`lift_stream` (inputs larger
than memory) and :func:`lift_parallel` (local processes joined by ``jax.distributed``).
"""

from __future__ import annotations

import dataclasses
import multiprocessing as mp
import os
import queue
import socket
import tempfile
import time
from collections.abc import Iterable, Iterator
from functools import lru_cache
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import Mesh

from sdm_jax import depth, engine
from sdm_jax._checks import as_array, check_cameras, nonneg_scalar, positive_int
from sdm_jax.augment import mirror
from sdm_jax.camera import complete_rotation, residual_operator
from sdm_jax.dictionary import DEFAULT_INIT, Dictionary, resolve_hyperparameters
from sdm_jax.programs import jit, persistent
from sdm_jax.skeletons import SKELETONS, bone_matrix, bone_proportions, get_skeleton
from sdm_jax.solvers import alternating as alt
from sdm_jax.solvers import bones, temporal
from sdm_jax.solvers.convex import convex_init, convex_relaxation
from sdm_jax.solvers.pmp import pmp
from sdm_jax.solvers.rotation import shape_camera
from sdm_jax.start import predict_one

METHODS = ("sdm", "sr", "convex", "pmp")
# The bone prior's default weights, chosen on Human3.6M S8 (docs/accuracy-gap.md, 5d): a
# person's own proportions ("sequence") bear a firmer pull than a population's ("dictionary" or
# an array), which are only near any one person's.
BONE_WEIGHTS = {"sequence": 10.0, "population": 0.3}
BONE_PRIORS = ("auto", "sequence", "dictionary")
INITS = ("auto", "learned", "mean", "identity", "multistart", "convex")
ROTATIONS = ("exact", "svd", "ls")


class LiftResult(NamedTuple):
    """Output of :func:`lift` (a pytree; every field has a leading frame axis F).

    pose3d: ``(F, 3, P)`` 3D joints in the dictionary's canonical frame, centred, in the input's
      2D units (the per-frame normalisation is undone).
    pose3d_camera: ``(F, 3, P)`` the same pose rotated into the camera frame with the full 3x3
      rotation (rows: image u, image v, depth).
    rotation: ``(F, 2, 3)`` weak-perspective camera (orthonormal rows).
    coef_sparse: ``(F, K)`` sparse codes (normalised units). coef_dense: ``(F, Kv)``.
    objective: ``(F,)`` final objective (normalised problem). iterations: ``(F,)`` int.
    converged: ``(F,)`` bool. scale: ``(F,)`` 2D normalisation scale. centre: ``(F, 2)``.
    result: ``(F,)`` int8 why each solve stopped
      (:class:`sdm_jax.solvers.alternating.RESULTS`: 0 converged, 1 iteration cap, 2 non-finite).
    """

    pose3d: np.ndarray
    pose3d_camera: np.ndarray
    rotation: np.ndarray
    coef_sparse: np.ndarray
    coef_dense: np.ndarray
    objective: np.ndarray
    iterations: np.ndarray
    converged: np.ndarray
    scale: np.ndarray
    centre: np.ndarray
    result: np.ndarray


@dataclasses.dataclass(frozen=True)
class LiftOptions:
    """Solver and batching settings of :func:`lift` (every keyword of ``lift`` but the model).

    max_iter, tol: outer iterations and relative objective tolerance (paper: 1e-6); traced, so
      changing them compiles nothing new. inner_max_iter, inner_tol: FISTA budget per outer step.
    rotation: ``"exact"``, ``"svd"`` or ``"ls"`` (see :mod:`sdm_jax.solvers.rotation`).
    working_set: atoms in the lasso's working set (``None``: ``2P + 8``; 0: FISTA on all atoms).
    anderson: memory of the safeguarded Anderson acceleration of the outer (camera) iteration;
      0 is the paper's plain alternation.
    normalize: centre and scale each frame (undone on output); ``False`` solves the objective on
      ``x2d`` exactly as given.
    dtype: float32 (default) or float64 (needs ``jax_enable_x64``).
    batch_size: slots solved at once per engine thread (default: 256 on CPU, where smaller
      batches refill sooner, 4096 on accelerators); block: outer iterations between refills
      (default: 3 on CPU, where a finished frame's slot then idles for at most two steps, 10
      on accelerators; a single frame runs to its end in one program call).
    n_starts: cameras tried by ``init="multistart"``; n_bases: atoms chosen by ``"pmp"``.
    threads: engine threads (default: one per usable core on CPU, 1 on accelerators).
    mesh: ``None`` (the default device, engine threads), a :class:`jax.sharding.Mesh` or
      ``"all"`` (``jax.devices()``: every device of every process): frames are split over its
      devices, one program driving them all. A mesh over several processes (after
      ``jax.distributed.initialize``; every process calls ``lift`` with the same inputs) gives
      each process a contiguous share of the frames (``np.array_split``) to lift on its own
      devices (and the bone prior and depth judge on that share, but ``"sequence"`` after the
      gather); gather: then every process gets every frame's result (``True``) or only its
      share (``False``).
    bone_prior: ``"auto"`` (the default: ``"dictionary"`` with ``method="sdm"`` when the
      dictionary records its training poses' proportions, else ``None``;
      :func:`resolved_bone_prior`), ``None`` (the SDM alone), ``"sequence"``, ``"dictionary"`` or
      ``(P - 1,)`` bone proportions (:func:`~sdm_jax.skeletons.bone_proportions` of mocap, or a
      subject's bone lengths in any unit). With a prior, each frame's SDM solution is refined
      under the objective plus ``bone_weight/2 sum_b (|bone_b| - l_b)^2``
      (:mod:`sdm_jax.solvers.bones`),
      ``l`` the proportions times the frame's summed bone length. ``"sequence"`` estimates the
      proportions from the SDM solutions themselves (their median, left/right symmetric), per
      person: all frames, or each label of ``lift``'s ``bone_groups``. ``"dictionary"`` takes
      the proportions its training poses had (``metadata["normalisation"]["bone_proportions"]``,
      recorded by :func:`~sdm_jax.learn.prepare_training_poses`): a population prior for
      single images. Needs the dictionary's skeleton and ``method`` ``"sdm"`` or ``"sr"``.
    bone_weight: the prior's weight (normalised units); ``None``: :data:`BONE_WEIGHTS`, by the
      kind of prior. bone_iterations: MFISTA iterations of each of the refinement's code
      updates (:data:`sdm_jax.solvers.bones.ITERATIONS`; fewer trade accuracy for time,
      docs/performance.md).
    depth_order: ``"auto"`` (the default: with ``method="sdm"``, when the dictionary holds a
      depth-order network, :mod:`sdm_jax.depth`), ``True`` (required; ``"sdm"`` or ``"sr"``) or
      ``False``: after the solve (and the bone prior), flip the bones whose depth sign the
      network contradicts (:func:`sdm_jax.depth.correct`; 2D and bone lengths unchanged, so
      ``pose3d`` is then no longer exactly ``B c``). depth_threshold: its confidence threshold;
      ``None``: :data:`sdm_jax.depth.THRESHOLD`.
    flip_average: ``"auto"`` (the default: with ``method="sdm"``, when the dictionary's
      learning recipe asks for it, ``metadata["recipe"]["flip_average"]``, which ``sdm learn``
      records from :data:`sdm_jax.recipes.FLIP_AVERAGE`: Human3.6M and HumanEva-I),
      ``True`` (``"sdm"`` or ``"sr"``, a known skeleton) or ``False``: also lift every frame's
      mirror image (u negated, left and right joints swapped; the whole pipeline, bone prior and
      depth judge included), mirror that 3D back and average it with the frame's own
      (:func:`uses_flip_average`). The frames and their mirror images are lifted as one batch
      (``2F`` frames; across processes, two lifts); ``pose3d`` is then the mean of the two
      poses, not exactly ``B c`` (the other fields stay the frame's own solve's).
    """

    max_iter: int = 1000
    tol: float = 1e-6
    inner_max_iter: int = 50
    inner_tol: float = 1e-6
    rotation: str = "exact"
    working_set: int | None = None
    anderson: int = 3
    normalize: bool = True
    dtype: object = None
    batch_size: int | None = None
    block: int | None = None
    n_starts: int = 8
    n_bases: int = 10
    threads: int | None = None
    mesh: object = None
    gather: bool = True
    bone_prior: object = "auto"
    bone_weight: float | None = None
    bone_iterations: int = bones.ITERATIONS
    depth_order: object = "auto"
    depth_threshold: float | None = None
    flip_average: object = "auto"

    def checked(self) -> LiftOptions:
        """A copy with every field validated and the ``None`` defaults resolved."""
        positive_int(self.max_iter, "max_iter")
        positive_int(self.inner_max_iter, "inner_max_iter")
        for v, name in ((self.tol, "tol"), (self.inner_tol, "inner_tol")):
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {v}")
        if self.rotation not in ROTATIONS:
            raise ValueError(f"unknown rotation {self.rotation!r}; use one of {ROTATIONS}")
        sequence = isinstance(self.bone_prior, str) and self.bone_prior == "sequence"
        weight = (BONE_WEIGHTS["sequence" if sequence else "population"]
                  if self.bone_weight is None else self.bone_weight)
        if not (np.isfinite(weight) and weight > 0):
            raise ValueError(f"bone_weight must be a finite number > 0, got {weight}")
        prior = self.bone_prior
        if isinstance(prior, str):
            if prior not in BONE_PRIORS:
                raise ValueError(f"unknown bone_prior {prior!r}; use 'auto', None, 'sequence', "
                                 "'dictionary' or an array of bone proportions")
        elif prior is not None:
            prior = as_array(prior, "bone_prior")
            if prior.ndim != 1 or np.any(prior <= 0):
                raise ValueError(f"bone_prior must be a 1-D array of positive bone proportions "
                                 f"or lengths, got shape {prior.shape}")
            prior = tuple(float(v) for v in prior / prior.sum())
        if not (self.depth_order == "auto" or isinstance(self.depth_order, bool)):
            raise ValueError(f"depth_order must be 'auto', True or False, got "
                             f"{self.depth_order!r}")
        if not (self.flip_average == "auto" or isinstance(self.flip_average, bool)):
            raise ValueError(f"flip_average must be 'auto', True or False, got "
                             f"{self.flip_average!r}")
        threshold = depth.THRESHOLD if self.depth_threshold is None else self.depth_threshold
        if not (np.isfinite(threshold) and 0.0 <= threshold < 1.0):
            raise ValueError(f"depth_threshold must be in [0, 1), got {threshold}")
        cpu = jax.default_backend() == "cpu"
        batch = (256 if cpu else 4096) if self.batch_size is None else self.batch_size
        # a frame that stops inside a block holds its slot to the block's end: short blocks
        # on CPU, where a round trip is cheap (docs/performance.md, "Blocks of 3");
        # accelerators keep 10, not measured there
        block = (3 if cpu else 10) if self.block is None else self.block
        return dataclasses.replace(
            self, batch_size=positive_int(batch, "batch_size"),
            block=positive_int(block, "block"),
            n_starts=positive_int(self.n_starts, "n_starts"),
            n_bases=positive_int(self.n_bases, "n_bases"),
            bone_iterations=positive_int(self.bone_iterations, "bone_iterations"),
            threads=(engine.default_threads() if self.threads is None
                     else positive_int(self.threads, "threads")),
            working_set=(None if self.working_set is None
                         else _nonneg_int(self.working_set, "working_set")),
            anderson=_nonneg_int(self.anderson, "anderson"), dtype=_resolve_dtype(self.dtype),
            mesh=engine.resolve_mesh(self.mesh), gather=bool(self.gather), bone_prior=prior,
            bone_weight=float(weight), depth_threshold=float(threshold))

    def config(self) -> alt.Config:
        return alt.Config(max_iter=int(self.max_iter), tol=float(self.tol),
                          inner_max_iter=int(self.inner_max_iter),
                          inner_tol=float(self.inner_tol), rotation=self.rotation,
                          working_set=self.working_set, anderson=self.anderson)


_OPTION_NAMES = frozenset(f.name for f in dataclasses.fields(LiftOptions))


def _refuse_tracers(*args):
    """``lift`` is a NumPy-in, NumPy-out front door (validation, scheduling, early stopping per
    frame), so it cannot run under ``jax.grad`` / ``jit`` / ``vmap``: say where to go instead of
    failing deep inside with a tracer conversion error."""
    if any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree.leaves(args)):
        raise TypeError(
            "sdm_jax.lift cannot be traced by jax.grad, jax.jit or jax.vmap (it validates and "
            "schedules frames in NumPy). For a differentiable solve use "
            "sdm_jax.solve_differentiable (one frame; vmap it) or the layer sdm_jax.SDMLayer.")


def _mesh_processes(mesh: Mesh) -> list[int]:
    return sorted({dev.process_index for dev in mesh.devices.flat})


def _nonneg_int(value, name: str) -> int:
    if isinstance(value, bool) or int(value) != value or int(value) < 0:
        raise ValueError(f"{name} must be an integer >= 0, got {value!r}")
    return int(value)


def _resolve_dtype(dtype):
    if dtype is None:
        return jnp.dtype(jnp.result_type(float))
    dtype = jnp.dtype(dtype)
    if dtype == jnp.float64 and not jax.config.jax_enable_x64:
        raise ValueError("dtype=float64 needs 64-bit JAX: call "
                         "jax.config.update('jax_enable_x64', True) before creating any array")
    if dtype not in (jnp.float32, jnp.float64):
        raise ValueError(f"dtype must be float32 or float64, got {dtype}")
    return dtype


def _weighted_moments(X, w):
    """Per-frame weighted centre ``(F, 2)`` and per-axis variance ``(F, 2)`` (NumPy float64)."""
    wn = w / w.sum(axis=1, keepdims=True)
    c = np.einsum("fdp,fp->fd", X, wn)
    var = np.einsum("fdp,fp->fd", (X - c[..., None]) ** 2, wn)
    return c, var


def validate_inputs(x2d, dictionary, weights):
    """Check and reshape user input. Returns ``(X (F,2,P), w (F,P), single_frame)`` as float64."""
    if not isinstance(dictionary, Dictionary):
        raise TypeError(f"dictionary must be an sdm_jax.Dictionary, got {type(dictionary).__name__}")
    X = as_array(x2d, "x2d", ndim=(2, 3))
    single = X.ndim == 2
    if single:
        X = X[None]
    if X.shape[1] != 2:
        hint = (" (it looks like (F, P, 2): pass x2d.transpose(0, 2, 1))"
                if X.shape[2] == 2 else "")
        raise ValueError(f"x2d must have shape (F, 2, P) or (2, P), got {tuple(np.shape(x2d))}"
                         + hint)
    F, _, P = X.shape
    if F == 0:
        raise ValueError("x2d is an empty batch (F = 0)")
    if P < 3:
        raise ValueError(f"x2d has P = {P} joints; at least 3 are needed")
    if P != dictionary.num_joints:
        raise ValueError(f"x2d has P = {P} joints but the dictionary ({dictionary.skeleton}) has "
                         f"{dictionary.num_joints}")
    if weights is None:
        w = np.ones((F, P))
    else:
        w = as_array(weights, "weights", ndim=(1, 2))
        if w.ndim == 1:
            w = np.broadcast_to(w, (F, P)) if w.shape[0] == P else w
        if w.shape != (F, P):
            raise ValueError(f"weights must have shape (F, P) = {(F, P)} or (P,), got {w.shape}")
        if np.any(w < 0):
            raise ValueError("weights must be >= 0 (use 0 for missing joints)")
        few = np.flatnonzero((w > 0).sum(axis=1) < 3)
        if few.size:
            raise ValueError(f"{few.size} frame(s) have fewer than 3 joints with positive weight "
                             f"(first: frame {few[0]}); such frames cannot be lifted")
    # coincident joints leave the scale undefined
    _, var = _weighted_moments(X, w)
    spread = var.sum(axis=1)
    flat = np.flatnonzero(spread <= 1e-12 * np.maximum(np.abs(X).max(axis=(1, 2)) ** 2, 1e-300))
    if flat.size:
        raise ValueError(f"{flat.size} frame(s) have all (weighted) joints coincident (first: frame "
                         f"{flat[0]}); a 2D pose needs spread to be lifted")
    return X, np.ascontiguousarray(w), single


def _normalise(X, w):
    """Per-frame weighted centring and scale (mean of the two axis stds), in NumPy float64."""
    c, var = _weighted_moments(X, w)
    s = np.sqrt(var).mean(axis=1)
    return (X - c[..., None]) / s[:, None, None], c, s


def yaw_starts(n, vertical_axis=1):
    """``(n, 2, 3)`` cameras: the identity view turned by ``2 pi j / n`` about the canonical
    vertical axis (``y`` for sdm_jax dictionaries: x = subject's left, y = down, z = back)."""
    out = np.zeros((n, 2, 3))
    a, b = [i for i in range(3) if i != vertical_axis]
    for j in range(n):
        t = 2 * np.pi * j / n
        Q = np.eye(3)
        Q[a, a], Q[a, b], Q[b, a], Q[b, b] = np.cos(t), np.sin(t), -np.sin(t), np.cos(t)
        out[j] = Q[:2]
    return out


def mean_shape(dictionary: Dictionary) -> np.ndarray | None:
    """The dictionary's mean training shape ``(3, P)`` float64, centred, or ``None``.

    ``metadata["normalisation"]["mean_shape"]``, recorded by
    :func:`~sdm_jax.learn.prepare_training_poses` (so by every dictionary ``learn`` makes and the
    shipped ones) and kept in the atoms' frame by :meth:`Dictionary.rotated`.
    """
    mean = dictionary.metadata.get("normalisation", {}).get("mean_shape")
    if mean is None:
        return None
    try:
        mean = np.asarray(mean, np.float64)
    except (TypeError, ValueError):
        raise ValueError("the dictionary's metadata['normalisation']['mean_shape'] is not a "
                         "numeric (3, P) array") from None
    if mean.shape != (3, dictionary.num_joints) or not np.all(np.isfinite(mean)):
        raise ValueError(f"the dictionary's mean_shape must be a finite (3, "
                         f"{dictionary.num_joints}) array, got shape {mean.shape}")
    return mean - mean.mean(axis=1, keepdims=True)


# -- batched programs (module level, so every call with the same shapes reuses them) -----------
@persistent(static_argnames=("unit",))
def _shape_cameras(X, w, Y, starts, unit):
    S = (lambda wi: None) if unit else residual_operator
    return jax.vmap(lambda x, wi: shape_camera(x, Y, S(wi), starts))(X, w)


def mean_shape_cameras(Xn, w, Ybar, starts=None, dtype=None):
    """``(F, 2, 3)`` float64 cameras fitting the shape ``Ybar`` to each frame (``init="mean"``).

    Per frame, :func:`~sdm_jax.solvers.rotation.shape_camera` (rotation and scale) from each of
    ``starts`` ``(n, 2, 3)`` (default: the identity alone, as ``lift`` uses: the rotation step
    adds the Procrustes and least-squares cameras of the data itself; docs/performance.md),
    computed in ``dtype`` (default float32, or float64 under x64) in fixed-size chunks; the rows
    are re-orthonormalised in float64.

    Args:
      Xn: ``(F, 2, P)`` 2D joints; w: ``(F, P)`` weights; Ybar: ``(3, P)`` shape.
    """
    dtype = jnp.result_type(float) if dtype is None else dtype
    starts = jnp.asarray(yaw_starts(1) if starts is None else starts, dtype)
    Y, unit = jnp.asarray(Ybar, dtype), bool(np.all(w == 1.0))
    fn = lambda X, wi: _shape_cameras(X, wi, Y, starts, unit)
    R = engine.map_chunks(fn, (np.asarray(Xn, dtype), np.asarray(w, dtype)), 1024)
    U, _, Vt = np.linalg.svd(np.asarray(R, np.float64), full_matrices=False)
    return U @ Vt


@persistent
def _learned_cameras(X, w, layers):
    return jax.vmap(lambda x, wi: predict_one(layers, x, wi))(X, w)


def learned_cameras(Xn, w, layers, dtype=None):
    """``(F, 2, 3)`` float64 cameras predicted by a start network ``layers`` (``init="learned"``,
    :mod:`sdm_jax.start`), in fixed-size chunks; the rows are re-orthonormalised in float64.

    Args:
      Xn: ``(F, 2, P)`` 2D joints; w: ``(F, P)`` weights; layers: a dictionary's
        ``camera_start``.
    """
    dtype = jnp.result_type(float) if dtype is None else dtype
    layers = tuple(np.asarray(a, dtype) for a in layers)
    fn = lambda X, wi: _learned_cameras(X, wi, layers)
    R = engine.map_chunks(fn, (np.asarray(Xn, dtype), np.asarray(w, dtype)), 1024)
    U, _, Vt = np.linalg.svd(np.asarray(R, np.float64), full_matrices=False)
    return U @ Vt


@jit(static_argnames=("max_iter",))
def _convex_frames(X, w, Bu, lam, max_iter):
    return jax.vmap(lambda x, wi: convex_relaxation(x, Bu, lam, weights=wi,
                                                    max_iter=max_iter))(X, w)


@jit
def _convex_init_frames(X, w, Bu, lam):
    return jax.vmap(lambda x, wi: convex_init(x, Bu, lam, weights=wi))(X, w)


@jit(static_argnames=("parents", "n_bases"))
def _pmp_frames(X, w, Bu, mean, parents, n_bases):
    return jax.vmap(lambda x, wi: pmp(x, Bu, parents, mean=mean, n_bases=n_bases,
                                      weights=wi))(X, w)


# XLA CPU's loop emitters (sdm_jax.programs.compiler_options) compile the block faster, but
# with per-joint weights they make a slot's rounding depend on its position in the batch, so
# results would depend on the batch's composition and the threads' timing (docs/performance.md)
@persistent(static_argnames=("n_steps", "unit"), options=lambda statics: statics["unit"])
def _sdm_block(state, X, w, atoms, alpha, beta, config, n_steps, unit):
    """Up to ``n_steps`` steps of every slot, stopping as soon as every slot has stopped.

    ``state``: :class:`~alt.State` with a leading slot axis ``B``; ``X`` ``(B, 2, P)``; ``w``
    ``(B, P)``. Returns ``(state, done (B,) bool, steps () int32)``."""
    # unit weights: S is the centring operator, applied as a mean subtraction (S = None)
    S = None if unit else jax.vmap(residual_operator)(w)
    one = jax.vmap(alt.step_unless_done, in_axes=(0, 0, None if unit else 0) + (None,) * 4)
    done = jax.vmap(lambda s: alt.terminate(s, config)[0])

    def body(carry):
        i, s = carry
        return i + 1, one(s, X, S, atoms, alpha, beta, config)

    steps, state = jax.lax.while_loop(lambda c: (c[0] < n_steps) & ~jnp.all(done(c[1])), body,
                                      (jnp.zeros((), jnp.int32), state))
    return state, done(state), steps


@persistent
def _finish(state, atoms, config):
    sol = jax.vmap(lambda s: alt.postprocess(s, atoms, config))(state)
    return sol.Y, sol.result, jax.vmap(complete_rotation)(sol.R)


_ONE_FRAME_STEPS = LiftOptions.max_iter   # a block's steps when one or two frames are lifted


def needs_lapack(atoms: alt.Atoms, beta, config: alt.Config) -> bool:
    """Whether a solver step calls batched LAPACK (the metric's ``eigh`` at ``beta`` ~ 0, or the
    ``"svd"`` / ``"ls"`` rotation steps): such programs must not run on two engine threads at
    once (XLA CPU can deadlock; ``benchmarks/lapack_threads_hang.py``)."""
    return config.rotation != "exact" or (
        atoms.Bv.shape[0] > 0 and not bool(alt.gauss_jordan_metric(beta, atoms.Gv)))


def _decided_metric(atoms: alt.Atoms, beta, config: alt.Config) -> alt.Config:
    """``config`` with the ridge metric's branch decided on the host (:attr:`alt.Config.metric`):
    the block program then holds that branch alone, and traces faster."""
    if config.metric != "auto" or atoms.Bv.shape[0] == 0:
        return config
    fast = bool(alt.gauss_jordan_metric(np.asarray(beta), np.asarray(atoms.Gv)))
    return config.replace(metric="gauss_jordan" if fast else "spectral")


@lru_cache(maxsize=64)
def _start_row(K: int, Kv: int, dtype: str, anderson: int) -> alt.State:
    """:func:`alt.init`'s identity start for one frame as read-only NumPy arrays, built once per
    shape: built eagerly on every call it is a dozen dispatched operations, a share of a
    one-frame lift worth saving (docs/performance.md)."""
    shapes = alt.Atoms(np.zeros((K, 0)), np.zeros((Kv, 0)), None, None)   # init reads K, Kv
    row = jax.tree.map(np.array, alt.init(shapes, dtype, alt.Config(anderson=anderson)))
    for a in row:
        a.setflags(write=False)
    return row


def solve_frames(Xn, w, atoms: alt.Atoms, alpha, beta, config: alt.Config, *, dtype,
                 batch_size: int, block: int, threads: int = 1, mesh: Mesh | None = None,
                 start=None, progress: bool = False, bar=None,
                 stats: dict | None = None) -> alt.State:
    """Algorithm 1 on every frame through the engine (slot refilling, threads).

    Args:
      Xn: ``(F, 2, P)`` normalised 2D joints; w: ``(F, P)`` weights (all ones selects the
        unit-weight kernel, which never forms ``S``); atoms: :class:`~alt.Atoms`; alpha, beta:
        ``()``; config: :class:`~alt.Config`; batch_size, block, threads: engine settings
        (one thread whenever :func:`needs_lapack`); mesh: this process's devices to split
        every batch over (:func:`sdm_jax.engine.run`).
      start: optional per-frame start ``(R0 (F,2,3), cu0 (F,K), cv0 (F,Kv))`` (NumPy); the
        identity start of :func:`alt.init` otherwise.
      stats: if a dict, receives ``slot_iterations`` (outer iterations executed, padding and
        frozen slots included), ``frame_iterations``, ``blocks`` and ``threads``.
    Returns:
      :class:`~alt.State` with a leading frame axis ``F`` (NumPy arrays).
    """
    unit = bool(np.all(w == 1))
    alpha, beta = np.asarray(alpha, dtype), np.asarray(beta, dtype)
    if needs_lapack(atoms, beta, config):
        threads = 1
    config = _decided_metric(atoms, beta, config)
    row = _start_row(atoms.Bu.shape[0], atoms.Bv.shape[0], np.dtype(dtype).name, config.anderson)

    def starts(idx):
        st = alt.State(*[np.repeat(a[None], idx.size, 0) for a in row])
        if start is not None:
            st = st._replace(R=start[0][idx].astype(dtype), cu=start[1][idx].astype(dtype),
                             cv=start[2][idx].astype(dtype))
        return st

    # one frame (or a frame and its mirror image): one program call to the end (the block
    # stops when its frames do), not a host round trip every `block` steps; with nothing
    # waiting to fill a slot, stopping early would save nothing
    n_steps = _ONE_FRAME_STEPS if Xn.shape[0] <= 2 else block

    def run(state, X, w):
        return _sdm_block(state, X, w, atoms, alpha, beta, config, n_steps, unit)

    own = {}
    out = engine.run(run, starts, (np.asarray(Xn, dtype), np.asarray(w, dtype)),
                     batch_size=batch_size, threads=threads, mesh=mesh, progress=progress,
                     bar=bar, stats=own, desc="lift")
    if stats is not None:
        stats.update(slot_iterations=own["slot_steps"],
                     frame_iterations=int(out.iterations.sum()), blocks=own["blocks"],
                     threads=own["threads"])
    return out


# -- plan and execute -------------------------------------------------------------------------
def _result(pose_norm, Q, R, cu, cv, obj, its, conv, code, scale, centre, dtype) -> LiftResult:
    pose3d = (pose_norm * scale[:, None, None]).astype(dtype)
    return LiftResult(
        pose3d=pose3d, pose3d_camera=np.einsum("fij,fjp->fip", Q, pose3d).astype(dtype),
        rotation=np.asarray(R, dtype), coef_sparse=np.asarray(cu, dtype),
        coef_dense=np.asarray(cv, dtype), objective=np.asarray(obj, dtype),
        iterations=np.asarray(its), converged=np.asarray(conv, bool),
        scale=scale.astype(dtype), centre=centre.astype(dtype),
        result=np.asarray(code, np.int8))


def _lift_baseline(method, Xn, w, d, alpha, scale, centre, opts: LiftOptions) -> LiftResult:
    """The paper's baselines on ``Bu``: convex relaxation (Zhou et al.) and PMP (Ramakrishna).

    One engine thread: both batch LAPACK calls (see :func:`needs_lapack`)."""
    dtype, F = opts.dtype, Xn.shape[0]
    arrays = (Xn.astype(dtype), w.astype(dtype))
    if method == "convex":
        fn = lambda X, wi: _convex_frames(X, wi, d.Bu, jnp.asarray(alpha, dtype), opts.max_iter)
        r = engine.map_chunks(fn, arrays, opts.batch_size, opts.mesh)
        Y, Q, R, coef = r.Y, r.rotation, r.R, r.coef_signed
        obj, its, conv = r.objective, r.iterations, r.converged
        cam_scale = np.ones(F, dtype)
    else:
        if d.skeleton == "unknown":
            raise ValueError("method='pmp' needs the dictionary's skeleton (limb lengths)")
        parents = tuple(int(p) for p in get_skeleton(d.skeleton).parents)
        m = mean_shape(d)
        mean = None if m is None else jnp.asarray(m, dtype)
        fn = lambda X, wi: _pmp_frames(X, wi, d.Bu, mean, parents, opts.n_bases)
        r = engine.map_chunks(fn, arrays, opts.batch_size, opts.mesh)
        Y, Q, R, coef = r.Y, r.rotation, r.R, r.coef
        obj, its = r.reprojection_error, np.asarray(r.n_selected)
        conv = np.ones(F, bool)
        cam_scale = np.asarray(r.scale, dtype)
    code = np.where(conv, alt.RESULTS.successful, alt.RESULTS.max_steps_reached)
    return _result(np.asarray(Y) * cam_scale[:, None, None], np.asarray(Q), R, coef,
                   np.zeros((F, 0), dtype), obj, its, conv, code, scale, centre, dtype)


def _start(init, Xn, w, d, atoms, alpha, Ybar, opts: LiftOptions):
    """``(Xj, wj, start, n)``: the frames to solve (each repeated ``n`` times for multistart)
    and their start ``(R0, cu0, cv0)`` (``None``: the identity camera, codes 0)."""
    dtype, F = opts.dtype, Xn.shape[0]
    K, Kv = atoms.Bu.shape[0], atoms.Bv.shape[0]
    zeros = lambda n: (np.zeros((n, K), dtype), np.zeros((n, Kv), dtype))
    if isinstance(init, np.ndarray):
        return Xn, w, (init, *zeros(F)), 1
    if init == "identity":
        return Xn, w, None, 1
    if init == "mean":
        return Xn, w, (mean_shape_cameras(Xn, w, Ybar, dtype=dtype), *zeros(F)), 1
    if init == "learned":
        return Xn, w, (learned_cameras(Xn, w, d.camera_start, dtype=dtype), *zeros(F)), 1
    if init == "convex":
        fn = lambda X, wi: _convex_init_frames(X, wi, d.Bu, jnp.asarray(alpha, dtype))
        R0, cu0 = engine.map_chunks(fn, (Xn.astype(dtype), w.astype(dtype)), opts.batch_size,
                                    opts.mesh)
        return Xn, w, (np.asarray(R0), np.asarray(cu0, dtype), zeros(F)[1]), 1
    n = opts.n_starts  # multistart: frame-major copies, one per yawed camera
    starts = yaw_starts(n, d.metadata.get("vertical_axis", 1))
    R0 = np.repeat(starts[None], F, axis=0).reshape(-1, 2, 3)
    return (np.repeat(Xn, n, axis=0), np.repeat(w, n, axis=0), (R0, *zeros(F * n)), n)


def resolved_init(init, dictionary: Dictionary, method: str = "sdm"):
    """The start ``lift`` uses for ``init`` with ``dictionary``: ``"auto"`` resolved to
    ``"learned"``, ``"mean"`` or ``"identity"`` (for printing; other values as given)."""
    if isinstance(init, str) and init == "auto" and method not in ("convex", "pmp"):
        if dictionary.camera_start is not None:
            return "learned"
        return "identity" if mean_shape(dictionary) is None else "mean"
    return init


def _plan_init(init, method, dictionary, F):
    """Validated ``(init, Ybar)``: a start name (``"auto"`` resolved) or an ``(F, 2, 3)`` array
    of cameras, and the mean shape when the start needs it."""
    if not isinstance(init, str):
        if method in ("convex", "pmp"):
            raise ValueError(f"method={method!r} has no init option (it is an initialiser itself)")
        return check_cameras(init, F, "init"), None
    if init not in INITS:
        raise ValueError(f"unknown init {init!r}; choose one of {INITS} or pass an (F, 2, 3) "
                         "array of starting cameras")
    if method in ("convex", "pmp"):
        if init not in ("auto", "identity"):
            raise ValueError(f"method={method!r} has no init option (it is an initialiser itself)")
        return init, None
    if init == "learned" and dictionary.camera_start is None:
        raise ValueError("init='learned' needs a dictionary with a start camera network "
                         "(Dictionary.camera_start, made by `sdm learn-start` or "
                         "sdm_jax.fit_start); this one has none: use init='mean' or 'auto'")
    init = resolved_init(init, dictionary, method)
    Ybar = mean_shape(dictionary) if init == "mean" else None
    if init == "mean" and Ybar is None:
        raise ValueError("init='mean' needs the dictionary's mean training shape "
                         "(metadata['normalisation']['mean_shape'], recorded by "
                         "prepare_training_poses); this dictionary has none: use init='identity', "
                         "'multistart' or 'convex'")
    return init, Ybar


def lift(x2d, dictionary: Dictionary, *, alpha: float | None = None, beta: float | None = None,
         method: str = "sdm", init=DEFAULT_INIT, weights=None, options: LiftOptions | None = None,
         progress: bool = False, bone_groups=None, **option_overrides) -> LiftResult:
    """Lift 2D joints to 3D with the SDM (or a baseline).

    Args:
      x2d: ``(F, 2, P)`` or ``(2, P)`` 2D joints (pixels or any unit), columns in the
        dictionary's joint order.
      dictionary: a :class:`Dictionary` with ``P`` joints.
      alpha: l1 weight on the sparse codes (normalised units); ``None``: the dictionary's
        recorded value, else :data:`~sdm_jax.dictionary.DEFAULT_ALPHA`
        (:func:`~sdm_jax.dictionary.resolve_hyperparameters`).
      beta: ridge weight on the dense codes, as ``beta/2 ||cv||^2`` (docs/ALGORITHM.md);
        ``None`` as for ``alpha``.
      method: ``"sdm"`` (needs ``dictionary.Bv``), ``"sr"`` (uses ``Bu`` only), ``"convex"``
        (Zhou et al.'s convex relaxation on ``Bu`` with ``lam = alpha``) or ``"pmp"``
        (Ramakrishna et al.'s projected matching pursuit on ``Bu``).
      init: ``"auto"`` (the default, :func:`resolved_init`: ``"learned"`` when the dictionary
        holds a start network, else ``"mean"`` when it records its mean shape, see
        :func:`mean_shape`, otherwise ``"identity"``); ``"learned"`` (each frame's camera
        predicted from its 2D joints by the dictionary's start network,
        :func:`learned_cameras`, then one solve); ``"mean"`` (each frame's camera and scale
        fitted to the dictionary's mean training shape, :func:`mean_shape_cameras`, then one
        solve); ``"identity"`` (``R = [I|0]``, codes 0: the paper's "Ours");
        ``"multistart"`` (``n_starts`` cameras yawed about the body's vertical axis, solved in
        one batch, the lowest objective kept per frame); ``"convex"`` (the convex relaxation's
        camera and codes: the paper's "Ours+refined"); or an ``(F, 2, 3)`` / ``(2, 3)`` array
        of starting cameras (orthonormal rows).
      weights: ``(F, P)`` or ``(P,)`` per-joint confidences >= 0 (0 = missing).
      options: :class:`LiftOptions` (solver and batching settings); ``option_overrides``: any
        of its fields as keywords (``max_iter=300``, ``dtype=jnp.float64``, ...), applied on top.
      progress: show a progress bar.
      bone_groups: ``(F,)`` labels (any hashable values): frames with the same label are one
        person, for ``bone_prior="sequence"`` (default: all frames are one person).
    Returns:
      :class:`LiftResult` (NumPy arrays; a leading axis of 1 is kept for a single frame input).
      With a ``bone_prior``, ``objective`` includes the bone term.
    Raises:
      ValueError: bad shapes, NaN/inf, unknown options (before anything is traced);
      TypeError: called under ``jax.grad`` / ``jit`` / ``vmap`` (use
        :func:`~sdm_jax.adjoint.solve_differentiable` or :class:`~sdm_jax.nn.SDMLayer`).
    """
    _refuse_tracers(x2d, dictionary, alpha, beta, weights)
    unknown = sorted(set(option_overrides) - _OPTION_NAMES)
    if unknown:
        raise TypeError(f"lift() got unknown option(s) {unknown}; the options are "
                        f"{sorted(_OPTION_NAMES)}")
    opts = dataclasses.replace(options or LiftOptions(), **option_overrides).checked()
    X, w, _ = validate_inputs(x2d, dictionary, weights)
    alpha, beta = resolve_hyperparameters(dictionary, alpha, beta)
    alpha, beta = nonneg_scalar(alpha, "alpha"), nonneg_scalar(beta, "beta")
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; choose one of {METHODS}")
    if method == "sdm" and dictionary.Bv is None:
        raise ValueError("method='sdm' needs a dictionary with a deformation part Bv; this one is "
                         "an SR dictionary (use method='sr')")
    init, Ybar = _plan_init(init, method, dictionary, X.shape[0])
    prior = _plan_bone_prior(opts, method, dictionary, bone_groups, X.shape[0])
    across = opts.mesh is not None and _mesh_processes(opts.mesh) != [jax.process_index()]
    if uses_flip_average(dictionary, method, opts.flip_average):
        kw = {"alpha": alpha, "beta": beta, "method": method,
              "options": dataclasses.replace(opts, flip_average=False), "progress": progress}
        sk = get_skeleton(dictionary.skeleton)
        Xm, wm, init_m = mirror(X, sk), w[:, sk.mirror_permutation()], init
        if isinstance(init, np.ndarray):    # the mirror negates u and the body's x axis
            init_m = init * np.array([[-1.0], [1.0]]) * np.array([-1.0, 1.0, 1.0])
        if across:
            # each process lifts its own share of the frames, and its share of the mirror
            # images must be the mirrors of that share: two lifts
            res = lift(X, dictionary, weights=w, init=init, bone_groups=bone_groups, **kw)
            twin = lift(Xm, dictionary, weights=wm, init=init_m, bone_groups=bone_groups, **kw)
            return _with_flip_average(res, twin, sk)
        # one lift of 2F frames: a frame and its mirror image cost about one lift's overhead
        # (docs/performance.md); for the sequence prior the mirror images are other people
        F = X.shape[0]
        if prior is not None and isinstance(prior[1], str):
            kw["bone_groups"] = np.concatenate([prior[2], prior[2] + prior[2].max() + 1])
        both = lift(np.concatenate([X, Xm]), dictionary, weights=np.concatenate([w, wm]),
                    init=np.concatenate([init, init_m]) if isinstance(init, np.ndarray) else init,
                    **kw)
        return _with_flip_average(LiftResult(*[a[:F] for a in both]),
                                  LiftResult(*[a[F:] for a in both]), sk)
    # the per-frame steps after the solve run on each process's own share of the frames (in
    # _lift_across_processes); the sequence prior needs every frame of a person, so it runs
    # after the gather
    per_process = across and (prior is None or not isinstance(prior[1], str))
    if not per_process and uses_depth_order(dictionary, method, opts.depth_order):
        res = lift(X, dictionary, alpha=alpha, beta=beta, method=method, init=init, weights=w,
                   options=dataclasses.replace(opts, depth_order=False), progress=progress,
                   bone_groups=bone_groups)
        return _with_depth_order(res, X, w, dictionary, opts)
    if not per_process and prior is not None:
        res = lift(X, dictionary, alpha=alpha, beta=beta, method=method, init=init, weights=w,
                   options=dataclasses.replace(opts, bone_prior=None), progress=progress)
        return _with_bone_prior(res, X, w, dictionary, alpha, beta, method, opts, progress,
                                *prior)
    if across:
        return _lift_across_processes(X, w, dictionary, alpha, beta, method, init, opts,
                                      progress)
    F, dtype = X.shape[0], opts.dtype
    if opts.normalize:
        Xn, centre, scale = _normalise(X, w)
    else:
        Xn, centre, scale = X, np.zeros((F, 2)), np.ones(F)
    d = dictionary.astype(dtype)
    if method in ("convex", "pmp"):
        return _lift_baseline(method, Xn, w, d, alpha, scale, centre, opts)
    # on the host: built with jnp, the atoms and their Grams were a handful of dispatched
    # operations on every call (docs/performance.md, one-frame latency)
    atoms = alt.Atoms.build(np.asarray(d.Bu), np.asarray(d.Bv) if method == "sdm" else None)
    Xj, wj, start, n = _start(init, Xn, w, d, atoms, alpha, Ybar, opts)
    config = opts.config()
    st = solve_frames(Xj, wj, atoms, alpha, beta, config, dtype=dtype,
                      batch_size=opts.batch_size, block=opts.block, threads=opts.threads,
                      mesh=opts.mesh, start=start, progress=progress)
    if n > 1:  # multistart: keep each frame's lowest objective
        best = st.objective.reshape(F, n).argmin(axis=1) + n * np.arange(F)
        st = alt.State(*[a[best] for a in st])
    # in the engine's fixed chunk sizes: one program per bucket, not one per frame count
    Y, code, Q = engine.map_chunks(lambda *leaves: _finish(alt.State(*leaves), atoms, config),
                                   tuple(st), opts.batch_size)
    return _result(Y, Q, st.R, st.cu, st.cv, st.objective, st.iterations, st.converged, code,
                   scale, centre, dtype)


def resolved_bone_prior(bone_prior, dictionary: Dictionary, method: str = "sdm"):
    """The prior ``lift`` uses for ``bone_prior`` with ``dictionary``: ``"auto"`` resolved to
    ``"dictionary"`` (``method="sdm"``, a known skeleton and recorded training proportions,
    ``metadata["normalisation"]["bone_proportions"]``) or ``None``; other values as given."""
    if isinstance(bone_prior, str) and bone_prior == "auto":
        recorded = dictionary.metadata.get("normalisation", {}).get("bone_proportions")
        ok = method == "sdm" and dictionary.skeleton != "unknown" and recorded is not None
        return "dictionary" if ok else None
    return bone_prior


def _plan_bone_prior(opts: LiftOptions, method, dictionary, groups, F):
    """``None`` without a prior, else ``(skeleton, proportions, groups)``: proportions
    ``(P - 1,)`` or ``"sequence"``, groups ``(F,)`` int labels."""
    opts = dataclasses.replace(opts, bone_prior=resolved_bone_prior(opts.bone_prior, dictionary,
                                                                    method))
    if opts.bone_prior is None:
        if groups is not None:
            raise ValueError("bone_groups applies only with bone_prior='sequence'")
        return None
    if method not in ("sdm", "sr"):
        raise ValueError(f"bone_prior applies to method 'sdm' or 'sr', not {method!r}")
    if dictionary.skeleton == "unknown":
        raise ValueError("bone_prior needs the dictionary's skeleton (its bones); this "
                         "dictionary has none")
    sk = get_skeleton(dictionary.skeleton)
    props = opts.bone_prior
    if (props == "sequence" and opts.mesh is not None and not opts.gather
            and len(_mesh_processes(opts.mesh)) > 1):
        raise ValueError("bone_prior='sequence' over several processes needs gather=True (a "
                         "person's proportions come from all of its frames)")
    if props == "dictionary":
        props = dictionary.metadata.get("normalisation", {}).get("bone_proportions")
        if props is None:
            raise ValueError("bone_prior='dictionary': this dictionary records no bone proportions "
                             "(metadata['normalisation']['bone_proportions'], written by sdm "
                             "learn); pass bone_prior=sdm_jax.bone_proportions(training_3d, "
                             "skeleton) instead")
        props = dataclasses.replace(opts, bone_prior=props).checked().bone_prior
    if not isinstance(props, str) and len(props) != sk.num_joints - 1:
        raise ValueError(f"bone_prior has {len(props)} entries; skeleton {sk.name!r} has "
                         f"{sk.num_joints - 1} bones (sdm_jax.skeletons.bone_matrix's order)")
    if groups is None:
        labels = np.zeros(F, np.int64)
    else:
        if props != "sequence":
            raise ValueError("bone_groups applies only with bone_prior='sequence'")
        g = np.asarray(groups)
        if g.shape != (F,):
            raise ValueError(f"bone_groups must have one label per frame, shape ({F},), got "
                             f"{g.shape}")
        labels = np.unique(g, return_inverse=True)[1].reshape(F)
    return sk, props, labels


def uses_depth_order(dictionary: Dictionary, method: str = "sdm", depth_order="auto") -> bool:
    """Whether :func:`lift` with these settings corrects depth order (:mod:`sdm_jax.depth`);
    raises ``ValueError`` where ``depth_order=True`` cannot be done."""
    if depth_order is False:
        return False
    if depth_order == "auto":
        return (method == "sdm" and dictionary.depth_order is not None
                and dictionary.skeleton != "unknown")
    if dictionary.depth_order is None:
        raise ValueError("depth_order=True: this dictionary holds no depth-order network "
                         "(Dictionary.depth_order, made by `sdm learn-start`)")
    if method not in ("sdm", "sr"):
        raise ValueError(f"depth_order applies to method 'sdm' or 'sr', not {method!r}")
    if dictionary.skeleton == "unknown":
        raise ValueError("depth_order needs the dictionary's skeleton (its bones); this "
                         "dictionary has none")
    return True


def uses_flip_average(dictionary: Dictionary, method: str = "sdm", flip_average="auto") -> bool:
    """Whether :func:`lift` with these settings averages each frame with its mirror image's
    lift (``LiftOptions.flip_average``); raises ``ValueError`` where ``True`` cannot be done."""
    if flip_average is False:
        return False
    known = dictionary.skeleton in SKELETONS
    if flip_average == "auto":
        recipe = dictionary.metadata.get("recipe")
        return (method == "sdm" and known and isinstance(recipe, dict)
                and recipe.get("flip_average") is True)
    if method not in ("sdm", "sr"):
        raise ValueError(f"flip_average applies to method 'sdm' or 'sr', not {method!r}")
    if not known:
        raise ValueError(f"flip_average needs a known skeleton (which joints are left and "
                         f"right), not {dictionary.skeleton!r}; known: {sorted(SKELETONS)}")
    return True


def _with_flip_average(res: LiftResult, twin: LiftResult, sk) -> LiftResult:
    """``res`` with its pose averaged with ``twin``'s (the lift of the mirror-image 2D),
    mirrored back. Both are centred in the input's units, so they average as they are."""
    Z = 0.5 * (np.asarray(res.pose3d_camera, np.float64)
               + mirror(np.asarray(twin.pose3d_camera, np.float64), sk))
    return _with_camera_pose(res, Z)


def _with_camera_pose(res: LiftResult, Z) -> LiftResult:
    """``res`` with the camera-frame pose ``Z`` ``(F, 3, P)`` and its body-frame twin."""
    R = np.asarray(res.rotation, np.float64)
    Q = np.concatenate([R, np.cross(R[:, 0], R[:, 1])[:, None]], axis=1)   # complete_rotation
    Y = np.einsum("fji,fjp->fip", Q, Z)          # back to the body frame: Q^T Z
    dt = res.pose3d.dtype
    return res._replace(pose3d=Y.astype(dt), pose3d_camera=np.asarray(Z).astype(dt))


@persistent
def _depth_logits(X, w, layers):
    return jax.vmap(lambda x, wi: depth.logits(layers, x, wi))(X, w)


def depth_logits(x2d, w, layers, dtype=None) -> np.ndarray:
    """``(F, P - 1)`` bone logits of a depth-order network ``layers`` (:mod:`sdm_jax.depth`)
    for 2D joints ``x2d`` ``(F, 2, P)`` with weights ``w`` ``(F, P)``, in fixed-size chunks."""
    dtype = jnp.result_type(float) if dtype is None else dtype
    layers = tuple(np.asarray(a, dtype) for a in layers)
    fn = lambda X, wi: _depth_logits(X, wi, layers)
    return np.asarray(engine.map_chunks(fn, (np.asarray(x2d, dtype), np.asarray(w, dtype)),
                                        1024))


def _with_depth_order(res: LiftResult, X, w, dictionary, opts: LiftOptions) -> LiftResult:
    """``res`` with the bones its dictionary's depth-order network contradicts flipped."""
    lg = depth_logits(X, w, dictionary.depth_order, opts.dtype)
    Z, _ = depth.correct(res.pose3d_camera, lg, dictionary.skeleton, weights=w,
                         threshold=opts.depth_threshold)
    return _with_camera_pose(res, Z)


@jit(static_argnames=("unit", "iterations"))
def _bone_frames(X, w, R, cu, cv, props, atoms, alpha, beta, D, weight, step, unit, iterations):
    def one(x, wi, r, u, v, p):
        S = None if unit else residual_operator(wi)
        R1, cu1, cv1, F = bones.refine(x, S, r, u, v, atoms, alpha, beta, D, p, weight, step,
                                       iterations=iterations)
        # the pose and full rotation in the same program: as eager vmaps after it, they cost
        # more than a frame's refinement (docs/performance.md)
        return R1, cu1, cv1, F, alt.shape(atoms, cu1, cv1), complete_rotation(R1)
    return jax.vmap(one)(X, w, R, cu, cv, props)


def _with_bone_prior(res: LiftResult, X, w, dictionary, alpha, beta, method, opts: LiftOptions,
                     progress, sk, props, labels) -> LiftResult:
    """``res`` (an SDM or SR lift of ``X`` ``(F, 2, P)``) refined under the bone prior."""
    dtype, F = opts.dtype, X.shape[0]
    d = dictionary.astype(dtype)
    atoms = alt.Atoms.build(np.asarray(d.Bu), np.asarray(d.Bv) if method == "sdm" else None)
    D = bone_matrix(sk)
    if isinstance(props, str):
        ok = res.result != alt.RESULTS.nonfinite
        per = np.empty((F, D.shape[1]))
        for g in np.unique(labels):
            sel = labels == g
            keep = sel & ok
            # a person with no finite solve keeps its frames (the refine leaves them as they are)
            per[sel] = (bone_proportions(res.pose3d[keep], sk) if keep.any()
                        else np.full(D.shape[1], 1.0 / D.shape[1]))
    else:
        per = np.broadcast_to(np.asarray(props), (F, D.shape[1]))
    Xn = ((X - res.centre[:, :, None]) / res.scale[:, None, None]).astype(dtype)
    step = bones.initial_step(atoms, D, beta, opts.bone_weight)
    unit = bool(np.all(w == 1))
    scalars = [np.asarray(v, dtype) for v in (alpha, beta, opts.bone_weight, step)]
    fn = lambda *a: _bone_frames(*a, atoms, scalars[0], scalars[1], D.astype(dtype), scalars[2],
                                 scalars[3], unit, opts.bone_iterations)
    # the solver's bucket sizes: each slot runs the whole refinement, so a few frames should
    # not fill the 64 slots of map_chunks' smallest bucket
    R, cu, cv, obj, Y, Q = engine.map_chunks(
        fn, (Xn, w.astype(dtype), res.rotation, res.coef_sparse, res.coef_dense,
             per.astype(dtype)), opts.batch_size, progress="bone prior" if progress else None,
        smallest=16)
    return _result(np.asarray(Y), np.asarray(Q), R, cu, cv, obj, res.iterations, res.converged,
                   res.result, res.scale, res.centre, dtype)


def _lift_across_processes(X, w, dictionary, alpha, beta, method, init, opts: LiftOptions,
                           progress) -> LiftResult:
    """:func:`lift` over a mesh that spans processes: this process lifts its contiguous share
    of the frames on its own devices of the mesh; the shares are then gathered (every process
    must call this, with the same inputs)."""
    procs, me = _mesh_processes(opts.mesh), jax.process_index()
    if procs != list(range(jax.process_count())):
        raise ValueError(f"a mesh over several processes must hold devices of every process "
                         f"(0 .. {jax.process_count() - 1}); this one has processes {procs}")
    parts = np.array_split(np.arange(X.shape[0]), len(procs))
    mine = parts[me]
    take = mine if mine.size else np.arange(1)   # fewer frames than processes: lift a stand-in
    local = Mesh(np.asarray([d for d in opts.mesh.devices.flat if d.process_index == me]),
                 ("frames",))
    res = lift(X[take], dictionary, alpha=alpha, beta=beta, method=method,
               init=init if isinstance(init, str) else init[take], weights=w[take],
               options=dataclasses.replace(opts, mesh=local), progress=progress)
    if not opts.gather:
        return LiftResult(*[a[:mine.size] for a in res])
    # every process sends equal shapes: its share padded to the largest
    n = max(p.size for p in parts)
    padded = tuple(np.concatenate([a, np.repeat(a[:1], n - a.shape[0], 0)]) for a in res)
    every = multihost_utils.process_allgather(padded)      # each (processes, n, ...)
    return LiftResult(*[np.concatenate([g[i, :p.size] for i, p in enumerate(parts)])
                        for g in every])


# -- streaming and local processes ------------------------------------------------------------
def lift_stream(chunks: Iterable, dictionary, *, total: int | None = None,
                progress: bool = True, **lift_kwargs) -> Iterator[LiftResult]:
    """Lift an iterable of ``(F_i, 2, P)`` chunks (e.g. a generator reading from disk), yielding
    one :class:`LiftResult` per chunk.

    Memory is bounded by one chunk and its result (the compiled programs are shared, so later
    chunks do not compile again). ``total`` (frames, if known) sizes the progress bar. Chunks
    of a few thousand frames keep the engine's batches full; each chunk's last blocks run on a
    shrinking batch, so very small chunks waste some work.
    """
    bar = None
    if progress:
        from tqdm.auto import tqdm
        bar = tqdm(total=total, desc="lift", unit="frame")
    try:
        for chunk in chunks:
            res = lift(chunk, dictionary, progress=False, **lift_kwargs)
            if bar is not None:
                bar.update(res.iterations.shape[0])
            yield res
    finally:
        if bar is not None:
            bar.close()


def concat_results(results: Iterable[LiftResult]) -> LiftResult:
    """Concatenate :class:`LiftResult` s along frames."""
    results = list(results)
    return LiftResult(*[np.concatenate(f) for f in zip(*results)])


_SINGLE_CORE_FLAGS = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _worker(rank, n, port, x2d, dict_path, kwargs, cache_dir, cpu, out):
    """One process of :func:`lift_parallel`: joins the others through ``jax.distributed`` and
    runs ``lift(mesh="all")``; rank 0 sends the gathered result back."""
    try:
        if cpu is not None:
            # one core per worker: unpinned, single-threaded workers share cores part of the time
            os.sched_setaffinity(0, {cpu})
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
        if str(kwargs.get("dtype")) == "float64":
            jax.config.update("jax_enable_x64", True)   # this worker's own process
        if cache_dir:  # the parent's persistent compilation cache: workers then skip compiling
            jax.config.update("jax_compilation_cache_dir", cache_dir)
        jax.distributed.initialize(f"127.0.0.1:{port}", num_processes=n, process_id=rank,
                                   initialization_timeout=120)
        res = lift(x2d, Dictionary.load(dict_path), mesh="all", **kwargs)
        out.put((rank, True, tuple(res) if rank == 0 else None))
        jax.distributed.shutdown()
    except BaseException:  # noqa: BLE001 - reported to the parent, which raises it
        import traceback

        out.put((rank, False, traceback.format_exc()))


def lift_parallel(x2d, dictionary, *, n_workers: int | None = None, timeout: float = 3600.0,
                  **lift_kwargs) -> LiftResult:
    """:func:`lift` on ``n_workers`` local processes joined by ``jax.distributed`` (over the
    loopback address, CPU collectives by gloo), each on one XLA CPU thread pinned to its own
    core when there are enough (default: one process per core).

    Each process lifts its share of the frames, as every process of a multi-host job does with
    ``lift(..., mesh="all")``; this function starts such a job on this machine. :func:`lift`
    itself uses every core through its engine threads, without the processes' start-up cost
    (several seconds: each imports JAX and loads or compiles its programs); this is for
    workloads that must be isolated per process. A frame's iterates do not depend on the other
    frames, so the result equals one process's up to float rounding of batched products. The
    workers share this process's persistent compilation cache (``jax_compilation_cache_dir``;
    the ``sdm`` CLI sets one) when it has one.

    Args:
      x2d, dictionary, lift_kwargs: as for :func:`lift` (``mesh`` and ``gather`` are set here).
      n_workers: processes; timeout: seconds to wait for the result before the workers are
        stopped and ``TimeoutError`` is raised.
    Returns:
      one :class:`LiftResult` for all frames, in input order.
    Raises:
      RuntimeError: a worker failed (its traceback is in the message) or died.
    """
    x = np.asarray(x2d)
    n_workers = engine.usable_cores() if n_workers is None else positive_int(n_workers,
                                                                             "n_workers")
    n_workers = min(n_workers, x.shape[0] if x.ndim == 3 else 1)
    clash = sorted({"mesh", "gather"} & set(lift_kwargs))
    if clash:
        raise TypeError(f"lift_parallel sets {clash} itself")
    if n_workers == 1 or x.ndim != 3:
        return lift(x, dictionary, **lift_kwargs)
    cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    kw = dict(lift_kwargs, progress=False, threads=1)  # each worker has one core
    ctx = mp.get_context("spawn")
    out = ctx.Queue()
    port, cache = _free_port(), jax.config.jax_compilation_cache_dir
    with tempfile.TemporaryDirectory() as tmp:
        path = str(dictionary.save(os.path.join(tmp, "dictionary.npz")))
        procs = [ctx.Process(target=_worker, daemon=True, args=(
            i, n_workers, port, x, path, kw, cache,
            cpus[i] if len(cpus) >= n_workers else None, out)) for i in range(n_workers)]
        old = os.environ.get("XLA_FLAGS")
        # children read XLA_FLAGS when they import jax; spawn gives each a fresh interpreter
        os.environ["XLA_FLAGS"] = ((old + " ") if old else "") + _SINGLE_CORE_FLAGS
        try:
            for p in procs:
                p.start()
        finally:
            if old is None:
                os.environ.pop("XLA_FLAGS", None)
            else:
                os.environ["XLA_FLAGS"] = old
        try:
            return _collect(out, procs, timeout)
        finally:
            for p in procs:
                if p.is_alive():
                    p.terminate()
                p.join(10)


def _collect(out, procs, timeout) -> LiftResult:
    """Wait for every worker's message; rank 0's holds the result. Never hangs on a worker that
    died (a killed process sends nothing) or on a deadlocked job (``timeout``)."""
    deadline, got = time.monotonic() + timeout, {}
    while len(got) < len(procs):
        try:
            rank, ok, value = out.get(timeout=1.0)
        except queue.Empty:
            # a worker that exits 0 has sent its message (the queue flushes before exit)
            dead = [(i, p.exitcode) for i, p in enumerate(procs)
                    if p.exitcode not in (None, 0) and i not in got]
            if dead:
                raise RuntimeError(f"lift_parallel: worker {dead[0][0]} exited with code "
                                   f"{dead[0][1]} without a result") from None
            if time.monotonic() > deadline:
                raise TimeoutError(f"lift_parallel: no result after {timeout:g} s") from None
            continue
        if not ok:
            raise RuntimeError(f"lift_parallel: worker {rank} failed:\n{value}")
        got[rank] = value
    return LiftResult(*got[0])


# -- sequences: the temporal SDM --------------------------------------------------------------
#: Default weight of :func:`lift_sequence`'s temporal prior (second differences of the pose and
#: camera, per frame at :data:`REFERENCE_FPS`): the value the benchmark chooses on CMU training
#: sequences (docs/temporal.md). The ``sdm lift --temporal`` default reads it from here.
DEFAULT_SMOOTHNESS = 1.0
#: The frame rate ``smoothness`` refers to when ``fps`` is given: the prior's weight is
#: ``smoothness * (fps / REFERENCE_FPS) ** 4``: a motion's second differences per frame shrink
#: as ``1 / fps^2``, their squares as ``fps^-4``, against the same data term per frame, so one
#: value then smooths the same motion (the same cut-off in Hz) at any frame rate.
REFERENCE_FPS = 30.0
#: Camera term weight per unit pose weight and joint: ``mu = CAMERA_WEIGHT * P * lam``, because
#: ``||D2(R) Y||^2`` is about ``P ||D2(R)||^2`` for a normalised (unit RMS) shape.
CAMERA_WEIGHT = 1.0
#: Block sweeps (codes, then cameras) of the joint solve, FISTA iterations per sweep, and the
#: relative objective tolerance (docs/temporal.md: accuracy against this budget).
SEQUENCE_SWEEPS = 20
SEQUENCE_INNER = 40
SEQUENCE_TOL = 1e-5
#: The per-frame start's relative tolerance when ``smoothness > 0`` (``lift``'s is 1e-6): the
#: joint solve refines the start anyway, and a looser start halves its cost at no loss of
#: accuracy (docs/temporal.md).
SEQUENCE_START_TOL = 1e-4
#: Sweeps of Anderson history in the joint solve (0: plain sweeps; docs/temporal.md).
SEQUENCE_ANDERSON = 5


@jit(static_argnames=("n_newton", "memory"))
def _temporal_solve(problem, atoms, R0, c0, weights, budget, n_newton=4,
                    memory=SEQUENCE_ANDERSON):
    st = temporal.solve(problem, atoms, R0, c0, weights, budget, n_newton, memory)
    return st, temporal.frame_objective(problem, atoms, st.R, st.c, weights)


def _sequence_slots(n: int) -> int:
    """Frame slots of a joint solve: 16 times a power of 2 up to 1024, then multiples of 1024,
    so few programs get compiled and padding wastes at most about half."""
    b = 16
    while b < n and b < 1024:
        b *= 2
    return b if n <= b else -(-n // 1024) * 1024


def _split_sequences(x2d, weights):
    """``([X_i (T_i, 2, P)], [w_i or None], is_list)`` from one array or a list of them."""
    is_list = isinstance(x2d, (list, tuple))
    seqs = list(x2d) if is_list else [x2d]
    if is_list and not seqs:
        raise ValueError("x2d is an empty list of sequences")
    if weights is None:
        ws = [None] * len(seqs)
    elif is_list:
        if not isinstance(weights, (list, tuple)) or len(weights) != len(seqs):
            raise ValueError(f"weights must be a list of {len(seqs)} arrays (one per sequence) "
                             "or None")
        ws = list(weights)
    else:
        ws = [weights]
    for i, s in enumerate(seqs):
        if np.ndim(s) != 3:
            what = f"x2d[{i}]" if is_list else "x2d"
            raise ValueError(f"{what} must be one sequence of shape (T, 2, P), got shape "
                             f"{tuple(np.shape(s))}")
    return seqs, ws, is_list


def lift_sequence(x2d, dictionary: Dictionary, *, smoothness: float = DEFAULT_SMOOTHNESS,
                  weights=None, fps: float | None = None, sweeps: int = SEQUENCE_SWEEPS,
                  sweep_inner: int = SEQUENCE_INNER, sweep_tol: float = SEQUENCE_TOL,
                  start_tol: float = SEQUENCE_START_TOL, **lift_options):
    """Lift video: every frame of a sequence jointly, with a temporal prior (docs/temporal.md).

    Minimises the SDM objective of all frames plus ``lam/2 ||D2(pose)||^2 + mu/2 ||D2(R)||^2``
    (second differences along time of the canonical-frame 3D pose and of the camera), so a
    frame with missing or noisy joints borrows from its neighbours and the camera cannot flip
    between frames. Starts from :func:`lift`'s per-frame answer, then block-coordinate sweeps
    over all frames at once (:mod:`sdm_jax.solvers.temporal`).

    Args:
      x2d: one sequence ``(T, 2, P)`` (frames in time order) or a list of them (any lengths;
        they are solved together but never coupled).
      dictionary: a :class:`Dictionary` with ``P`` joints.
      smoothness: prior weight ``>= 0`` (default :data:`DEFAULT_SMOOTHNESS`); 0 returns
        :func:`lift`'s per-frame answer. Per frame when ``fps`` is None, else per frame at
        :data:`REFERENCE_FPS` (``lam = smoothness (fps / 30)^4``).
      weights: ``(T, P)`` / ``(P,)`` per-joint confidences (0 = missing), or a list like x2d.
      fps: the frame rate of the input, or None.
      sweeps, sweep_inner, sweep_tol: joint block sweeps at most, FISTA iterations per sweep
        at most, and the sweeps' relative objective tolerance (all traced: no new program).
      start_tol: ``lift``'s ``tol`` for the per-frame start when ``smoothness > 0`` and neither
        ``tol`` nor ``options`` is given (default :data:`SEQUENCE_START_TOL`).
      lift_options: keywords of :func:`lift` (``alpha``, ``beta``, ``method`` ``"sdm"`` or
        ``"sr"``, ``init``, ``options``, ``progress``, any :class:`LiftOptions` field), used for
        the per-frame start (``inner_tol`` also for the joint FISTA). With ``smoothness >
        0`` the start has no bone prior or flip average unless ``bone_prior`` /
        ``flip_average`` is given.
    Returns:
      a :class:`LiftResult` per sequence (a list for a list). ``objective`` is each frame's own
      SDM objective (without the prior); ``iterations`` and ``converged`` are the joint
      solve's, the same for every frame (for ``smoothness = 0``: ``lift``'s). ``result`` is
      ``nonfinite`` when a sweep broke down (a very stiff prior in float32 can overflow): the
      poses are then the last finite sweep's.
    Raises:
      ValueError: bad shapes, NaN/inf, negative smoothness, bad fps (before anything is traced).
    """
    _refuse_tracers(x2d, dictionary, weights)
    seqs, ws, is_list = _split_sequences(x2d, weights)
    smoothness = nonneg_scalar(smoothness, "smoothness")
    if fps is not None and not (np.isfinite(fps) and fps > 0):
        raise ValueError(f"fps must be a positive number or None, got {fps!r}")
    sweeps = positive_int(sweeps, "sweeps")
    sweep_inner = positive_int(sweep_inner, "sweep_inner")
    sweep_tol = nonneg_scalar(sweep_tol, "sweep_tol")
    start_tol = nonneg_scalar(start_tol, "start_tol")
    checked = [validate_inputs(s, dictionary, w)[:2] for s, w in zip(seqs, ws)]
    lengths = [X.shape[0] for X, _ in checked]
    X = np.concatenate([X for X, _ in checked])
    w = np.concatenate([w for _, w in checked])
    method = lift_options.get("method", "sdm")
    if smoothness > 0 and method not in ("sdm", "sr"):
        raise ValueError(f"lift_sequence solves the SDM or SR objective (method 'sdm' or 'sr'), "
                         f"got method={method!r}")
    start_options = dict(lift_options)
    if smoothness > 0 and "bone_prior" not in lift_options and "options" not in lift_options:
        # the joint solve's objective has no bone term: it would undo the start's refinement
        start_options["bone_prior"] = None
    if smoothness > 0 and "flip_average" not in lift_options and "options" not in lift_options:
        # the joint solve starts from the codes and cameras, which the average leaves alone
        start_options["flip_average"] = False
    if smoothness > 0 and "tol" not in lift_options and "options" not in lift_options:
        start_options["tol"] = start_tol
    start = lift(X, dictionary, weights=w, **start_options)
    if smoothness > 0:
        start = _refine_sequences(start, X, w, lengths, dictionary, smoothness, fps,
                                  (sweeps, sweep_inner, sweep_tol), lift_options)
    cuts = np.cumsum(lengths)[:-1]
    out = [LiftResult(*parts) for parts in zip(*[np.split(f, cuts) for f in start])]
    return out if is_list else out[0]


def _refine_sequences(start: LiftResult, X, w, lengths, d, smoothness, fps, budget,
                      lift_options) -> LiftResult:
    """The joint solve from ``lift``'s per-frame answer ``start`` over the concatenated
    sequences ``X`` ``(F, 2, P)``, ``w`` ``(F, P)`` of ``lengths``."""
    overrides = {k: v for k, v in lift_options.items() if k in _OPTION_NAMES}
    opts = dataclasses.replace(lift_options.get("options") or LiftOptions(), **overrides)
    opts = opts.checked()
    dtype, F, P = opts.dtype, X.shape[0], X.shape[2]
    alpha, beta = resolve_hyperparameters(d, lift_options.get("alpha"), lift_options.get("beta"))
    method = lift_options.get("method", "sdm")
    if opts.normalize:
        Xn, centre, scale = _normalise(X, w)
    else:
        Xn, centre, scale = X, np.zeros((F, 2)), np.ones(F)
    ids = np.repeat(np.arange(len(lengths)), lengths)
    seq_scale = np.array([np.median(scale[ids == i]) for i in range(len(lengths))])
    ratio = scale / seq_scale[ids]
    lam = smoothness * (1.0 if fps is None else (float(fps) / REFERENCE_FPS) ** 4)
    # padding: copies of frame 0, each its own sequence (never linked), dropped afterwards
    n = _sequence_slots(F)
    pad = np.zeros(n - F, int)
    ids = np.concatenate([ids, -1 - np.arange(n - F)])
    link = np.zeros(n)
    link[1:-1] = (ids[:-2] == ids[1:-1]) & (ids[1:-1] == ids[2:])
    take = lambda a: np.concatenate([a, a[pad]]).astype(dtype)
    Bu = np.asarray(d.Bu, np.float64)
    # The dense codes enter only through cv Bv and the ridge, and the optimal cv lies in the
    # range of Bv = U s V^T. So they are solved as y = cv U s on the orthonormal atoms V^T (at
    # most 3P instead of Kv), the ridge beta/2 ||cv||^2 becoming 1/2 sum beta / s_k^2 y_k^2: the
    # same problem, fewer flops, and FISTA's per-coordinate steps then move every pose
    # direction at its own rate instead of at the rate the atoms' largest direction allows.
    ridge = beta
    if method == "sdm":
        U, sv, Vt = np.linalg.svd(np.asarray(d.Bv, np.float64).reshape(d.Bv.shape[0], -1),
                                  full_matrices=False)
        keep = sv > 1e-6 * sv[0]         # directions carrying (numerically) no pose are dropped
        U, sv, Vt = U[:, keep], sv[keep], Vt[keep]
        By = Vt.reshape(-1, 3, P)
        cv0 = start.coef_dense.astype(np.float64) @ U * sv
        ridge = beta / sv ** 2
    else:
        U, By, cv0 = None, None, np.zeros((F, 0))
    atoms = alt.Atoms.build(jnp.asarray(Bu, dtype),
                            None if By is None else jnp.asarray(By, dtype))
    problem = temporal.Problem(
        X=jnp.asarray(take(Xn)), w=jnp.asarray(take(w)),
        ratio=jnp.asarray(take(ratio)), link=jnp.asarray(link, dtype))
    weights = temporal.Weights(*[jnp.asarray(v, dtype) for v in
                                 (alpha, ridge, lam, CAMERA_WEIGHT * P * lam)])
    sweeps, inner, tol = budget
    budget = temporal.Budget(jnp.asarray(sweeps, jnp.int32), jnp.asarray(tol, dtype),
                             jnp.asarray(inner, jnp.int32), jnp.asarray(opts.inner_tol, dtype))
    c0 = np.concatenate([start.coef_sparse, cv0], axis=1)
    st, per_frame = _temporal_solve(problem, atoms, jnp.asarray(take(start.rotation)),
                                    jnp.asarray(take(c0)), weights, budget)
    R, c = np.asarray(st.R)[:F], np.asarray(st.c)[:F]
    K = atoms.Bu.shape[0]
    Y = np.asarray(temporal._shapes(jnp.asarray(c), atoms))
    Q = np.asarray(jax.vmap(complete_rotation)(jnp.asarray(R)))
    obj = np.asarray(per_frame)[:F]
    finite = bool(np.isfinite(np.asarray(st.objective))) and not bool(st.broke_down)
    conv = np.full(F, bool(st.converged))
    code = np.full(F, alt.RESULTS.successful if conv[0] else (
        alt.RESULTS.max_steps_reached if finite else alt.RESULTS.nonfinite))
    cv = (c[:, K:].astype(np.float64) / sv @ U.T) if method == "sdm" else start.coef_dense
    return _result(Y, Q, R, c[:, :K], cv, obj,
                   np.full(F, int(st.iterations)), conv, code, scale, centre, dtype)
