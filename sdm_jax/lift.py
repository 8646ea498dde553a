"""The front door: ``lift`` 2D joints to 3D with a :class:`~sdm_jax.Dictionary`.

Validation (NumPy, before any tracing), normalisation, batching and the batch scheduler live
here; the mathematics lives in :mod:`sdm_jax.solvers`.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from sdm_jax._checks import as_array, nonneg_scalar, positive_int
from sdm_jax._scheduler import default_threads, schedule
from sdm_jax.camera import complete_rotation, residual_operator
from sdm_jax.dictionary import DEFAULT_INIT, Dictionary, resolve_hyperparameters
from sdm_jax.solvers import alternating as alt
from sdm_jax.solvers.rotation import shape_camera

METHODS = ("sdm", "sr", "convex", "pmp")
INITS = ("auto", "mean", "identity", "multistart", "convex")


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


def _refuse_tracers(*args):
    """``lift`` is a NumPy-in, NumPy-out front door (validation, scheduling, early stopping per
    frame), so it cannot run under ``jax.grad`` / ``jit`` / ``vmap``: say where to go instead of
    failing deep inside with a tracer conversion error."""
    if any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree.leaves(args)):
        raise TypeError(
            "sdm_jax.lift cannot be traced by jax.grad, jax.jit or jax.vmap (it validates and "
            "schedules frames in NumPy). For a differentiable solve use "
            "sdm_jax.solve_differentiable (one frame; vmap it) or the layer sdm_jax.SDMLayer.")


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
    wn = w / w.sum(axis=1, keepdims=True)
    c = np.einsum("fdp,fp->fd", X, wn)
    spread = np.einsum("fdp,fp->f", (X - c[..., None]) ** 2, wn)
    flat = np.flatnonzero(spread <= 1e-12 * np.maximum(np.abs(X).max(axis=(1, 2)) ** 2, 1e-300))
    if flat.size:
        raise ValueError(f"{flat.size} frame(s) have all (weighted) joints coincident (first: frame "
                         f"{flat[0]}); a 2D pose needs spread to be lifted")
    return X, np.ascontiguousarray(w), single


def _normalise(X, w):
    """Per-frame weighted centring and scale (mean of the two axis stds), in NumPy float64."""
    wn = w / w.sum(axis=1, keepdims=True)
    c = np.einsum("fdp,fp->fd", X, wn)
    Xc = X - c[..., None]
    var = np.einsum("fdp,fp->fd", Xc**2, wn)
    s = np.sqrt(var).mean(axis=1)
    return Xc / s[:, None, None], c, s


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


def _check_cameras(R0, F):
    R0 = as_array(R0, "init", ndim=(2, 3))
    if R0.ndim == 2:
        R0 = np.broadcast_to(R0, (F, 2, 3))
    if R0.shape != (F, 2, 3):
        raise ValueError(f"init cameras must have shape (F, 2, 3) = {(F, 2, 3)}, got {R0.shape}")
    err = np.abs(np.einsum("fij,fkj->fik", R0, R0) - np.eye(2)).max()
    if err > 1e-4:
        raise ValueError(f"init cameras must have orthonormal rows (max deviation {err:.2g})")
    return np.ascontiguousarray(R0)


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


@jax.jit
def _shape_cameras_unit(X, Y, starts):
    return jax.vmap(lambda x: shape_camera(x, Y, None, starts))(X)


@jax.jit
def _shape_cameras_weighted(X, w, Y, starts):
    return jax.vmap(lambda x, wi: shape_camera(x, Y, residual_operator(wi), starts))(X, w)


def mean_shape_cameras(Xn, w, Ybar, starts=None, dtype=None):
    """``(F, 2, 3)`` float64 cameras fitting the shape ``Ybar`` to each frame (``init="mean"``).

    Per frame, :func:`~sdm_jax.solvers.rotation.shape_camera` (rotation and scale) from each of
    ``starts`` ``(n, 2, 3)`` (default: the identity alone, as ``lift`` uses: the rotation step
    adds the Procrustes and least-squares cameras of the data itself, and 8 yaw starts were no
    better on Human3.6M and HumanEva, 0.4 mm on CMU, at 8x the cost; README,
    "Initialisation"), computed in ``dtype`` (default float32, or float64 under x64). Runs in chunks of 1024 frames (fewer frames: padded to 64 or 256)
    so that repeated calls do not compile again; the rows are re-orthonormalised in float64.

    Args:
      Xn: ``(F, 2, P)`` 2D joints; w: ``(F, P)`` weights; Ybar: ``(3, P)`` shape.
    """
    F = Xn.shape[0]
    unit = bool(np.all(w == 1.0))
    dtype = jnp.result_type(float) if dtype is None else dtype
    starts = yaw_starts(1) if starts is None else starts
    starts, Y = jnp.asarray(starts, dtype), jnp.asarray(Ybar, dtype)
    out = np.empty((F, 2, 3))
    B = min(_bucket_size(F), 1024)

    def chunk(a, i, n):  # padded with its first frame: same program, no recompilation
        a = a[i:i + n]
        return jnp.asarray(np.concatenate([a, np.repeat(a[:1], B - n, axis=0)]) if n < B else a,
                           dtype)

    for i in range(0, F, B):
        n = min(B, F - i)
        X = chunk(Xn, i, n)
        R = (_shape_cameras_unit(X, Y, starts) if unit else
             _shape_cameras_weighted(X, chunk(w, i, n), Y, starts))
        out[i:i + n] = np.asarray(R, np.float64)[:n]
    U, _, Vt = np.linalg.svd(out, full_matrices=False)
    return U @ Vt


def _map_frames(fn, arrays, batch_size):
    """``jit(vmap(fn))`` over frames in fixed-size chunks (the last padded) -> NumPy pytree.

    One thread, unlike the SDM scheduler: these baselines batch LAPACK calls (Cholesky,
    inverse), and on XLA CPU (jax 0.10.2) two threads running a program with a batched Cholesky
    at the same time can hang for good (benchmarks/lapack_threads_hang.py reproduces it;
    benchmarks/results/throughput.md, "Multi-core").
    """
    F = arrays[0].shape[0]
    B = min(_bucket_size(F), batch_size)
    f = jax.jit(jax.vmap(fn))  # baselines are compiled per call: their closures hold the atoms
    outs = []
    for i in range(0, F, B):
        chunk = [a[i:i + B] for a in arrays]
        n = chunk[0].shape[0]
        if n < B:  # pad by repeating the first frame: same program, no recompilation
            chunk = [np.concatenate([c, np.repeat(c[:1], B - n, axis=0)]) for c in chunk]
        out = jax.device_get(f(*map(jnp.asarray, chunk)))
        outs.append(jax.tree.map(lambda a, n=n: np.asarray(a)[:n], out))
    return jax.tree.map(lambda *a: np.concatenate(a), *outs)


def _bucket_size(F):
    b = 64
    while b < F:
        b *= 4
    return b


def _lift_baseline(method, Xn, w, d, alpha, scale, centre, dtype, batch_size, max_iter, n_bases):
    """The paper's baselines on ``Bu``: convex relaxation (Zhou et al.) and PMP (Ramakrishna)."""
    from sdm_jax.skeletons import get_skeleton

    Xn, w = Xn.astype(dtype), w.astype(dtype)
    F = Xn.shape[0]
    if method == "convex":
        from sdm_jax.solvers.convex import convex_relaxation

        r = _map_frames(lambda x, wi: convex_relaxation(x, d.Bu, alpha, weights=wi,
                                                        max_iter=max_iter),
                        (Xn, w), batch_size)
        Y, Q, R, coef = r.Y, r.rotation, r.R, r.coef_signed
        obj, its, conv = r.objective, r.iterations, r.converged
        cam_scale = np.ones(F, dtype)
    else:
        from sdm_jax.solvers.pmp import pmp

        parents = get_skeleton(d.skeleton).parents if d.skeleton != "unknown" else None
        if parents is None:
            raise ValueError("method='pmp' needs the dictionary's skeleton (limb lengths)")
        mean = d.metadata.get("normalisation", {}).get("mean_shape")
        mean = None if mean is None else jnp.asarray(mean, dtype)
        r = _map_frames(lambda x, wi: pmp(x, d.Bu, parents, mean=mean, n_bases=n_bases,
                                          weights=wi), (Xn, w), batch_size)
        Y, Q, R, coef = r.Y, r.rotation, r.R, r.coef
        obj, its = r.reprojection_error, np.asarray(r.n_selected)
        conv = np.ones(F, bool)
        cam_scale = np.asarray(r.scale, dtype)
    s = scale.astype(dtype)[:, None, None]
    pose3d = (np.asarray(Y) * s * cam_scale[:, None, None]).astype(dtype)
    return LiftResult(
        pose3d=pose3d, pose3d_camera=np.einsum("fij,fjp->fip", np.asarray(Q), pose3d).astype(dtype),
        rotation=np.asarray(R, dtype), coef_sparse=np.asarray(coef, dtype),
        coef_dense=np.zeros((F, 0), dtype), objective=np.asarray(obj, dtype),
        iterations=np.asarray(its), converged=np.asarray(conv, bool), scale=scale.astype(dtype),
        centre=centre.astype(dtype))


def lift(x2d, dictionary: Dictionary, *, alpha: float | None = None, beta: float | None = None,
         method: str = "sdm", init: str = DEFAULT_INIT, weights=None, max_iter: int = 1000,
         tol: float = 1e-6, inner_max_iter: int = 50, inner_tol: float = 1e-6,
         rotation: str = "exact", normalize: bool = True, dtype=None, batch_size: int | None = None,
         block: int = 10, n_starts: int = 8, n_bases: int = 10, working_set: int | None = None,
         anderson: int = 3, threads: int | None = None, progress: bool = False) -> LiftResult:
    """Lift 2D joints to 3D with the SDM (or the SR baseline).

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
      init: ``"mean"`` (the camera and scale that best fit the dictionary's mean training
        shape to each frame, :func:`mean_shape_cameras`: a weak-perspective PnP of about 30 us
        a frame, then one solve; on Human3.6M S9 within 0.2 mm of ``"multistart"`` at a
        quarter of its cost, 61 mm better than ``"identity"``: README, "Initialisation");
        ``"auto"`` (the default: ``"mean"`` when the dictionary records its mean shape, see
        :func:`mean_shape`, otherwise ``"identity"``); ``"identity"`` (``R = [I|0]``, codes
        0: the paper's "Ours"); ``"multistart"``
        (``n_starts`` cameras yawed about the body's vertical axis, all solved in one batch,
        the lowest objective kept per frame); or an ``(F, 2, 3)`` / ``(2, 3)`` array of
        starting cameras (orthonormal rows); ``"convex"`` (the convex relaxation's camera and
        codes, with ``lam = alpha``: the paper's "Ours+refined").
      weights: ``(F, P)`` or ``(P,)`` per-joint confidences >= 0 (0 = missing).
      max_iter, tol: outer iterations and relative objective tolerance (paper: 1e-6).
      inner_max_iter, inner_tol: FISTA budget per outer iteration.
      working_set: atoms in the lasso's working set (default ``2P + 8``: FISTA on their small
        Gram, 3x faster at K = 258 with the same accuracy); 0 runs FISTA on all atoms.
      anderson: memory of the safeguarded Anderson acceleration of the outer (camera)
        iteration (default 3: about 1.5x fewer outer iterations on Human3.6M, objectives as low
        or lower); 0 is the paper's plain alternation.
      rotation: ``"exact"``, ``"svd"`` or ``"ls"`` (see :mod:`sdm_jax.solvers.rotation`).
      normalize: centre and scale each frame (undone on output). With ``False`` the objective
        is solved on ``x2d`` exactly as given.
      dtype: float32 (default) or float64 (needs ``jax_enable_x64``).
      batch_size: frames solved at once (default: 256 on CPU, where smaller batches let the
        scheduler refill slots sooner (1,000 Human3.6M frames: 195 frames/s at 256 vs 147 at
        1024), and 4096 on accelerators); block: outer iterations between scheduler checks.
      n_starts: cameras tried by ``init="multistart"``; n_bases: atoms chosen by ``"pmp"``.
      threads: scheduler threads, each with its own batch of ``batch_size`` slots (default: one
        per usable core on CPU, 1 on accelerators). On 2 cores, 10,000 Human3.6M frames: 276
        frames/s on 1 thread, 563 on 2 (README, Throughput).
      progress: show a progress bar.
    Returns:
      :class:`LiftResult` (NumPy arrays; a leading axis of 1 is kept for a single frame input).
    """
    _refuse_tracers(x2d, dictionary, alpha, beta, weights)
    X, w, _single = validate_inputs(x2d, dictionary, weights)
    alpha, beta = resolve_hyperparameters(dictionary, alpha, beta)
    alpha = nonneg_scalar(alpha, "alpha")
    beta = nonneg_scalar(beta, "beta")
    positive_int(max_iter, "max_iter")
    if batch_size is None:
        batch_size = 256 if jax.default_backend() == "cpu" else 4096
    positive_int(batch_size, "batch_size")
    positive_int(block, "block")
    threads = default_threads() if threads is None else positive_int(threads, "threads")
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; choose one of {METHODS}")
    R0 = None
    if isinstance(init, str):
        if init not in INITS:
            raise ValueError(f"unknown init {init!r}; choose one of {INITS} or pass an "
                             "(F, 2, 3) array of starting cameras")
    else:
        R0 = _check_cameras(init, X.shape[0])
        init = "given"
    positive_int(n_starts, "n_starts")
    if method in ("convex", "pmp") and (not isinstance(init, str) or
                                        init not in ("auto", "identity")):
        raise ValueError(f"method={method!r} has no init option (it is an initialiser itself)")
    Ybar = (mean_shape(dictionary) if init in ("auto", "mean") and method in ("sdm", "sr")
            else None)
    if init == "mean" and Ybar is None:
        raise ValueError("init='mean' needs the dictionary's mean training shape "
                         "(metadata['normalisation']['mean_shape'], recorded by "
                         "prepare_training_poses); this dictionary has none: use init='identity', "
                         "'multistart' or 'convex'")
    if init == "auto":
        init = "identity" if Ybar is None else "mean"
    if method == "sdm" and dictionary.Bv is None:
        raise ValueError("method='sdm' needs a dictionary with a deformation part Bv; this one is "
                         "an SR dictionary (use method='sr')")
    if tol < 0 or not np.isfinite(tol):
        raise ValueError(f"tol must be a finite number >= 0, got {tol}")
    dtype = _resolve_dtype(dtype)
    if normalize:
        Xn, centre, scale = _normalise(X, w)
    else:
        Xn, centre, scale = X, np.zeros((X.shape[0], 2)), np.ones(X.shape[0])
    F = X.shape[0]
    d = dictionary.astype(dtype)
    atoms = alt.Atoms.build(d.Bu, d.Bv if method == "sdm" else None)
    config = alt.Config(max_iter=int(max_iter), tol=float(tol), inner_max_iter=int(inner_max_iter),
                        inner_tol=float(inner_tol), rotation=rotation,
                        working_set=None if working_set is None else _nonneg_int(working_set,
                                                                                 "working_set"),
                        anderson=_nonneg_int(anderson, "anderson"))
    if rotation not in ("exact", "svd", "ls"):
        raise ValueError(f"unknown rotation {rotation!r}; use 'exact', 'svd' or 'ls'")
    if method in ("convex", "pmp"):
        return _lift_baseline(method, Xn, w, d, alpha, scale, centre, dtype, int(batch_size),
                              int(max_iter), n_bases)
    if init == "convex":
        from sdm_jax.solvers.convex import convex_init

        R0, cu0 = _map_frames(lambda x, wi: convex_init(x, d.Bu, alpha, weights=wi),
                              (Xn.astype(dtype), w.astype(dtype)), int(batch_size))
        cu0 = np.asarray(cu0, dtype)
    if init == "mean":
        R0 = mean_shape_cameras(Xn, w, Ybar, dtype=dtype)
    if init == "multistart":
        starts = yaw_starts(n_starts, dictionary.metadata.get("vertical_axis", 1))  # (n, 2, 3)
        R0 = np.repeat(starts[None], F, axis=0).reshape(-1, 2, 3)                  # frame-major
        Xj, wj = np.repeat(Xn, n_starts, axis=0), np.repeat(w, n_starts, axis=0)
    else:
        Xj, wj = Xn, w
    start = None
    if R0 is not None:
        start = (np.asarray(R0, dtype), cu0 if init == "convex" else
                 np.zeros((Xj.shape[0], atoms.Bu.shape[0]), dtype),
                 np.zeros((Xj.shape[0], atoms.Bv.shape[0]), dtype))
    st = schedule(Xj.astype(dtype), wj.astype(dtype), atoms, jnp.asarray(alpha, dtype),
                  jnp.asarray(beta, dtype), config, dtype, int(batch_size), int(block), progress,
                  init=start, threads=threads)
    if init == "multistart":
        best = st.objective.reshape(F, n_starts).argmin(axis=1) + n_starts * np.arange(F)
        st = alt.State(*[a[best] for a in st])
    Y = np.einsum("fk,kj->fj", st.cu, np.asarray(atoms.Bu))
    if atoms.Bv.shape[0]:
        Y = Y + np.einsum("fk,kj->fj", st.cv, np.asarray(atoms.Bv))
    Y = Y.reshape(X.shape[0], 3, -1)
    Q = np.asarray(jax.vmap(complete_rotation)(jnp.asarray(st.R)))
    s = scale.astype(dtype)[:, None, None]
    pose3d = (Y * s).astype(dtype)
    return LiftResult(
        pose3d=pose3d, pose3d_camera=np.einsum("fij,fjp->fip", Q, pose3d).astype(dtype),
        rotation=st.R, coef_sparse=st.cu, coef_dense=st.cv, objective=st.objective,
        iterations=st.iterations, converged=st.converged, scale=scale.astype(dtype),
        centre=centre.astype(dtype))
