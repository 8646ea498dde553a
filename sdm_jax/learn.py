"""Joint dual-dictionary learning (the paper's Alg. 2): Optax steps on the atoms, exact codes.

Objective, over training poses ``D_m`` (3 x P, prepared by :func:`prepare_training_poses`)::

    F(Bu, Bv) = mean_m min_{cu, cv} 1/2 ||D_m - Bu cu - Bv cv||_F^2 + gamma ||cu||_1 + eta/2 ||cv||^2
    subject to: every atom has zero mean over joints and ||atom||_F <= 1

**eta/2, not eta.** The issue (and the paper's Eq. 4-4) writes ``eta ||Cv||^2``. Inference
(docs/ALGORITHM.md) uses ``beta/2 ||cv||^2`` because that is what the paper's closed form
``(Z^T Z + beta I)^-1 Z^T`` minimises. Learning uses the same convention, so a dictionary learned
with ``eta`` and inference run with ``beta = eta`` optimise the same per-pose problem.

**Codes.** With ``cv`` eliminated in closed form, ``cv = Bv^T (Bv Bv^T + eta I)^-1 r`` for the
residual ``r = d - Bu cu``, the ``cu`` problem is a lasso with the metric
``M = eta (Bv Bv^T + eta I)^-1`` (3P x 3P, flattened atoms as columns). ``M`` depends only on the
dictionary, so it is factorised once per dictionary update (one 3P x 3P ``eigh``), as
``M = C^T C``, and every pose in the minibatch is then a standard lasso ``1/2||C d - C Bu cu||^2``
solved by FISTA, warm-started from that pose's previous code (codes persist across epochs, one
``(N, K)`` float32 array: 300k poses x 258 atoms is 310 MB). For SR (no ``Bv``) ``M = I``.

**Atoms.** Given the codes, the objective is smooth in ``(Bu, Bv)`` and, by the envelope theorem,
its gradient with ``cv`` eliminated equals the partial gradient at the optimal ``cv``. An Optax
optimiser (default Adam with a cosine-decayed step) takes one step on the minibatch loss, then
every atom is projected onto {zero joint mean} ∩ {unit Frobenius ball}. Projecting onto the
subspace first and then the ball is the exact projection onto the intersection, because the
ball's radial shrink keeps a point in a subspace through the origin. The zero-mean part is
needed because Adam's element-wise scaling does not keep a zero-mean gradient zero-mean, and a
mean offset is invisible to inference (it profiles out translation) so it would waste the atom.
Without the ball the problem is degenerate (atoms grow, codes and penalties shrink to zero).
"""

from __future__ import annotations

import hashlib
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from sdm_jax._checks import as_array, nonneg_scalar, positive_int
from sdm_jax.dictionary import Dictionary
from sdm_jax.engine import resolve_mesh
from sdm_jax.skeletons import bone_proportions, get_skeleton
from sdm_jax.solvers.sparse import fista
from sdm_jax.train import ADAM, epoch_batches, optimize

__all__ = [
    "LearnOptions",
    "align_to_reference",
    "code_version",
    "default_optimizer",
    "encode",
    "learn_dictionary",
    "objective",
    "prepare_training_poses",
    "project_atoms",
    "reconstruction_error",
]

_TINY = 1e-12


def code_version() -> str:
    """Installed version of sdm_jax, or ``"unknown"`` in a source tree that was not installed
    (read from the package metadata, not from ``sdm_jax``, which imports this module)."""
    from importlib.metadata import PackageNotFoundError, version
    try:
        return version("sdm_jax")
    except PackageNotFoundError:
        return "unknown"


# ---------------------------------------------------------------------------------------------
# Training-pose preparation: centre, unit RMS, rotation-only generalised Procrustes
# ---------------------------------------------------------------------------------------------
def _centre_unit_rms(Y):
    """One pose ``(3, P)`` -> zero joint mean, ``sqrt(||Y||_F^2 / (3P)) = 1``; also the scale ``()``."""
    Y = Y - jnp.mean(Y, axis=1, keepdims=True)
    s = jnp.sqrt(jnp.mean(Y * Y))
    return Y / jnp.maximum(s, _TINY), s


def _kabsch(Y, ref):
    """Rotation ``Q (3, 3)``, det +1, minimising ``||Q Y - ref||_F`` for centred ``(3, P)`` poses."""
    U, _, Vt = jnp.linalg.svd(ref @ Y.T)
    # The sign fix makes it a rotation: without it a mirror image could be "aligned" by reflection.
    d = jnp.sign(jnp.linalg.det(U @ Vt))
    d = jnp.where(d == 0, 1.0, d)
    return (U * jnp.stack([jnp.ones_like(d), jnp.ones_like(d), d])) @ Vt


def _rotate_onto(Y, ref):
    """``(3, P), (3, P) -> (3, P)``: ``Y`` rotated (no reflection) onto ``ref``."""
    return _kabsch(Y, ref) @ Y


def _canonical_rotation(mean_shape):
    """Rotation ``(3, 3)`` taking a centred ``(3, P)`` shape to its principal axes.

    Axes are sorted by decreasing variance; each axis is signed so that the third moment of the
    shape along it is positive, except the axis with the least skew (a left-right symmetric
    body has none), whose sign makes the determinant +1. This depends on the shape only up to
    rotation, so a rotated copy of a training set lands in the same frame.
    """
    _, evecs = jnp.linalg.eigh(mean_shape @ mean_shape.T)
    E = evecs[:, ::-1]                       # columns: principal directions, largest first
    Z = E.T @ mean_shape
    skew = jnp.sum(Z ** 3, axis=1)
    s = jnp.where(skew >= 0, 1.0, -1.0)
    weakest = jnp.argmin(jnp.abs(skew))
    Q = s[:, None] * E.T
    fix = jnp.where(jnp.linalg.det(Q) < 0, -1.0, 1.0)
    s = s.at[weakest].multiply(fix)
    return s[:, None] * E.T


def _anatomical_rotation(mean_shape, left, right, hips, neck):
    """Rotation ``(3, 3)`` to the package's body frame: x = subject's left, y = down, z = back.

    ``left``/``right``: ``(P,)`` 0/1 masks of the left/right hips and shoulders; ``hips``,
    ``neck``: masks whose means give the pelvis and the neck (down = neck -> pelvis). This is
    the camera frame of a subject facing the camera upright (x right, y down, z into the
    scene), so lift's identity start ``R = [I | 0]`` is a frontal view.
    """
    mean_of = lambda m: mean_shape @ (m / jnp.sum(m))
    y = mean_of(hips) - mean_of(neck)
    y = y / jnp.linalg.norm(y)
    x = mean_of(left) - mean_of(right)
    x = x - jnp.dot(x, y) * y
    x = x / jnp.linalg.norm(x)
    return jnp.stack([x, y, jnp.cross(x, y)])


def _gpa(poses, n_iter: int, masks=None):
    """Generalised Procrustes: ``(N, 3, P)`` centred unit-RMS poses -> (aligned, mean shape, change).

    The reference starts at the first pose and is replaced by the (re-normalised) mean of the
    aligned poses; finally the mean shape is rotated to its canonical frame (anatomical when
    ``masks`` = (left, right, hips, neck) are given, else principal axes) and everything is
    aligned onto it once more.
    """
    rotate_all = jax.vmap(_rotate_onto, in_axes=(0, None))

    def body(_, carry):
        ref, _ = carry
        new = jnp.mean(rotate_all(poses, ref), axis=0)
        new, _ = _centre_unit_rms(new)
        return new, jnp.sqrt(jnp.mean((new - ref) ** 2))

    ref0 = poses[0]
    ref, change = jax.lax.fori_loop(0, n_iter, body, (ref0, jnp.zeros((), poses.dtype)))
    Q = _canonical_rotation(ref) if masks is None else _anatomical_rotation(ref, *masks)
    ref = Q @ ref
    return rotate_all(poses, ref), ref, change


def _skeleton_masks(skeleton, P):
    """(left, right, hips, neck) ``(P,)`` float masks from a known skeleton's semantic keys."""
    sk = get_skeleton(skeleton)
    if sk.num_joints != P:
        raise ValueError(f"skeleton {sk.name!r} has {sk.num_joints} joints, poses have {P}")
    keys = list(sk.keys)

    def mask(names):
        m = np.zeros(P, np.float32)
        for n in names:
            if n in keys:
                m[keys.index(n)] = 1.0
        return m

    masks = (mask(["lhip", "lshoulder"]), mask(["rhip", "rshoulder"]), mask(["lhip", "rhip"]),
             mask(["neck_base"]) if "neck_base" in keys else mask(["lshoulder", "rshoulder"]))
    if min(float(m.sum()) for m in masks) == 0:
        raise ValueError(f"skeleton {sk.name!r} lacks hips/shoulders for the body frame")
    return tuple(jnp.asarray(m) for m in masks)


@jax.jit
def _prepare_scale(poses):
    return jax.vmap(_centre_unit_rms)(poses)


_gpa_jit = jax.jit(_gpa, static_argnums=1)
_align_jit = jax.jit(jax.vmap(_rotate_onto, in_axes=(0, None)))


def _check_poses(poses, name="poses"):
    arr = as_array(poses, name, ndim=3)
    if arr.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3, P) (coordinates before joints), "
                         f"got {arr.shape}; transpose (N, P, 3) input with .transpose(0, 2, 1)")
    if arr.shape[0] < 1 or arr.shape[2] < 3:
        raise ValueError(f"{name} needs at least one pose of at least 3 joints, got {arr.shape}")
    return arr


def _check_scales(scales, name):
    bad = np.flatnonzero(~(scales > 1e-9 * max(float(np.max(scales)), 1e-30)))
    if bad.size:
        raise ValueError(f"{name}: {bad.size} pose(s) have all joints at one point (zero size), "
                         f"first at index {int(bad[0])}; drop them before learning")


def prepare_training_poses(poses, *, n_align_iter: int = 5, reference=None, skeleton=None):
    """Centre, scale-normalise and rotation-align 3D poses for dictionary learning.

    Args:
      poses: ``(N, 3, P)`` float, any length unit.
      n_align_iter: generalised-Procrustes iterations (the mean shape converges in 2-3).
      reference: optional ``(3, P)`` canonical shape (e.g. ``info["mean_shape"]`` of a training
        set). When given, each pose is only rotated onto it (no iteration, no new frame): use it
        to bring held-out poses into a learned dictionary's frame.
      skeleton: name of a known joint set (``"h36m17"``, ``"cmu15"``, ``"humaneva15"``): the
        canonical frame is then the body frame lift expects, x = subject's left, y = down,
        z = back (``R = [I | 0]`` is a frontal view). Without it the frame is the mean shape's
        principal axes (largest variance first, signed by skew), which lift does not expect.

    Returns:
      ``(D, info)``: ``D (N, 3, P)`` float32 poses with zero mean over joints, unit RMS per
      coordinate (``sqrt(||D_m||_F^2 / (3P)) = 1``; lift's 2D normalisation, the mean of the two
      row stds of the centred 2D joints, matches this in expectation over random views), rotated
      onto the canonical mean shape. ``info`` is JSON-serialisable: the recipe, the input scale
      statistics (input units), the mean shape and, with a ``skeleton``, the poses' median
      bone proportions (:func:`sdm_jax.skeletons.bone_proportions`; ``lift``'s
      ``bone_prior="dictionary"``), for the dictionary's metadata.
    """
    arr = _check_poses(poses)
    positive_int(n_align_iter, "n_align_iter")
    Dn, scales = _prepare_scale(jnp.asarray(arr, jnp.float32))
    scales_np = np.asarray(scales, np.float64)
    _check_scales(scales_np, "poses")
    masks = None if skeleton is None else _skeleton_masks(skeleton, arr.shape[2])
    if reference is None:
        D, mean_shape, change = _gpa_jit(Dn, int(n_align_iter), masks)
        change = float(change)
    else:
        ref = _check_poses(np.asarray(reference)[None], "reference")[0]
        if ref.shape[1] != arr.shape[2]:
            raise ValueError(f"reference has {ref.shape[1]} joints, poses have {arr.shape[2]}")
        ref, _ = _centre_unit_rms(jnp.asarray(ref, jnp.float32))
        D, mean_shape, change = _align_jit(Dn, ref), ref, None
    info = {
        "centre": "mean over joints subtracted",
        "scale": "divided by sqrt(||Y||_F^2 / (3P)) (unit RMS per coordinate)",
        "rotation": "rotation-only (det +1) generalised Procrustes onto the mean shape",
        "frame": ("principal axes of the mean shape, signed by skew" if skeleton is None
                  else "body frame: x = subject's left, y = down, z = back"),
        "frame_skeleton": None if skeleton is None else str(skeleton),
        "n_align_iter": int(n_align_iter) if reference is None else 0,
        "mean_shape_change_last_iter": change,
        "num_poses": int(arr.shape[0]),
        "num_joints": int(arr.shape[2]),
        "input_scale_mean": float(scales_np.mean()),
        "input_scale_std": float(scales_np.std()),
        "input_scale_median": float(np.median(scales_np)),
        "mean_shape": np.round(np.asarray(mean_shape, np.float64), 6).tolist(),
    }
    if skeleton is not None:
        info["bone_proportions"] = np.round(bone_proportions(arr, skeleton), 6).tolist()
    return D, info


def align_to_reference(poses, reference):
    """Held-out poses ``(N, 3, P)`` -> prepared ``(N, 3, P)`` in the frame of ``reference (3, P)``."""
    return prepare_training_poses(poses, reference=reference)[0]


# ---------------------------------------------------------------------------------------------
# Code step (shared by learning, encoding and the objective)
# ---------------------------------------------------------------------------------------------
class _Metric(NamedTuple):
    C: jax.Array        # (3P, 3P)  M = C^T C
    W: jax.Array        # (Kv, 3P)  cv = W r ; zeros((0, 3P)) for SR
    At: jax.Array       # (3P, K)   C Bu_flat
    L: jax.Array        # ()        lambda_max(At^T At)


def _flat(B):
    """Atoms ``(K, 3, P)`` -> columns ``(3P, K)``."""
    return B.reshape(B.shape[0], -1).T


def _metric(Bu, Bv, eta):
    """Factor the lasso metric once per dictionary: ``M = eta (Bv Bv^T + eta I)^-1 = C^T C``."""
    U = _flat(Bu)
    n = U.shape[0]
    if Bv is None:
        C = jnp.eye(n, dtype=U.dtype)
        W = jnp.zeros((0, n), U.dtype)
    else:
        V = _flat(Bv)
        lam, E = jnp.linalg.eigh(V @ V.T)
        lam = jnp.maximum(lam, 0.0)
        C = jnp.sqrt(eta / (lam + eta))[:, None] * E.T
        W = V.T @ (E / (lam + eta)) @ E.T       # Bv^T (Bv Bv^T + eta I)^-1, (Kv, 3P)
    At = C @ U
    # lambda_max of the 3P x 3P Gram, not the K x K one: same value, cheaper for K > 3P.
    L = jnp.linalg.eigvalsh(At @ At.T)[-1]
    return _Metric(C=C, W=W, At=At, L=L)


def _solve_cu(met, d, c0, gamma, max_iter, tol):
    """One pose: ``d (3P,)``, warm start ``c0 (K,)`` -> lasso code ``cu (K,)``."""
    b = met.C @ d
    At = met.At
    return fista(lambda c: At.T @ (At @ c - b), c0, gamma, met.L,
                 max_iter=max_iter, tol=tol).x


def _codes(Bu, Bv, met, d, c0, gamma, max_iter, tol):
    """Batch ``d (B, 3P)``, ``c0 (B, K)`` -> ``cu (B, K)``, ``cv (B, Kv)``, residual ``(B, 3P)``."""
    cu = jax.vmap(_solve_cu, in_axes=(None, 0, 0, None, None, None))(
        met, d, c0, gamma, max_iter, tol)
    r = d - cu @ _flat(Bu).T
    cv = r @ met.W.T
    if Bv is not None:
        r = r - cv @ _flat(Bv).T
    return cu, cv, r


def _per_pose_objective(r, cu, cv, gamma, eta):
    """``(B, 3P), (B, K), (B, Kv) -> (B,)``: 1/2||r||^2 + gamma||cu||_1 + eta/2||cv||^2."""
    return (0.5 * jnp.sum(r * r, axis=1) + gamma * jnp.sum(jnp.abs(cu), axis=1)
            + 0.5 * eta * jnp.sum(cv * cv, axis=1))


@jax.jit
def project_atoms(B):
    """Each atom ``(3, P)`` of ``B (K, 3, P)`` onto {zero mean over joints} ∩ {||.||_F <= 1}.

    The dictionary constraint, shared by learning and fine-tuning
    (:meth:`sdm_jax.nn.SDMLayer.project`). Subtracting the mean and then shrinking radially
    (``optax.projections.projection_l2_ball``) is the exact projection onto the intersection,
    because the shrink keeps a point in the zero-mean subspace. Returns ``B``'s shape and dtype.
    """
    B = B - jnp.mean(B, axis=2, keepdims=True)
    return jax.vmap(optax.projections.projection_l2_ball)(B)


def _project_params(params):
    """``(Bu (K, 3, P), Bv (Kv, 3, P) or None)`` -> both projected by :func:`project_atoms`."""
    return jax.tree.map(project_atoms, params)


# ---------------------------------------------------------------------------------------------
# Learning
# ---------------------------------------------------------------------------------------------
class LearnOptions(NamedTuple):
    """Settings of :func:`learn_dictionary`, with their defaults (meanings in its docstring)."""

    # the model
    K: int = 158
    Kv: int | None = None
    gamma: float = 0.01
    eta: float = 1.0
    method: str = "sdm"
    # the optimisation
    steps: int = 2000
    batch_size: int = 256
    seed: int = 0
    optimizer: optax.GradientTransformation | None = None
    learning_rate: float = 3e-3
    init: str = "data"
    # the per-step code solve
    code_iter: int = 50
    code_tol: float = 1e-5
    # monitoring and the output file
    eval_every: int | None = None
    eval_size: int = 2048
    progress: bool = True
    skeleton: str = "unknown"
    metadata: dict | None = None
    # where the steps run
    mesh: object = None


def _options(options, overrides) -> LearnOptions:
    if options is None:
        options = LearnOptions()
    if not isinstance(options, LearnOptions):
        raise TypeError(f"options must be a LearnOptions, got {type(options).__name__}")
    unknown = sorted(set(overrides) - set(LearnOptions._fields))
    if unknown:
        raise TypeError(f"learn_dictionary got unknown option(s) {unknown}; the options are "
                        f"{list(LearnOptions._fields)}")
    return options._replace(**overrides)


def _checked_options(o: LearnOptions, N: int) -> LearnOptions:
    """Validated options for ``N`` training poses (``Kv``, ``method``, ``batch_size`` and
    ``eval_every`` resolved)."""
    if o.method not in ("sdm", "sr"):
        raise ValueError(f"method must be 'sdm' or 'sr', got {o.method!r}")
    K = positive_int(o.K, "K")
    Kv = 0 if o.method == "sr" else (K if o.Kv is None else int(o.Kv))
    if Kv < 0:
        raise ValueError(f"Kv must be >= 0, got {Kv}")
    method = "sdm" if Kv > 0 else "sr"
    gamma, eta = nonneg_scalar(o.gamma, "gamma"), nonneg_scalar(o.eta, "eta")
    if method == "sdm" and eta <= 0:
        raise ValueError("eta must be > 0 for SDM: with no ridge on cv the dense atoms absorb "
                         "every pose and the sparse dictionary learns nothing")
    steps = positive_int(o.steps, "steps")
    if o.init not in ("data", "random"):
        raise ValueError(f"init must be 'data' or 'random', got {o.init!r}")
    if o.init == "data" and N < K + Kv:
        raise ValueError(f"init='data' needs at least K + Kv = {K + Kv} training poses, got {N}")
    eval_every = max(1, steps // 20) if o.eval_every is None else o.eval_every
    return o._replace(K=K, Kv=Kv, method=method, gamma=gamma, eta=eta, steps=steps,
                      batch_size=min(positive_int(o.batch_size, "batch_size"), N),
                      eval_every=positive_int(eval_every, "eval_every"),
                      eval_size=positive_int(o.eval_size, "eval_size"),
                      code_iter=positive_int(o.code_iter, "code_iter"),
                      mesh=resolve_mesh(o.mesh))


def _init_atoms(D, n, rng):
    """``n`` training poses drawn without replacement, as unit-norm zero-mean atoms ``(n, 3, P)``."""
    pick = rng.choice(D.shape[0], size=n, replace=False)
    B = D[pick] - D[pick].mean(axis=2, keepdims=True)
    norms = np.sqrt(np.sum(B * B, axis=(1, 2), keepdims=True))
    return (B / np.maximum(norms, _TINY)).astype(np.float32)


def _initial_params(D, o: LearnOptions, rng):
    """``(Bu (K, 3, P), Bv (Kv, 3, P) or None)`` float32 starting atoms, feasible."""
    if o.init == "data":
        B0 = _init_atoms(D, o.K + o.Kv, rng)
    else:
        B0 = rng.standard_normal((o.K + o.Kv, 3, D.shape[2])).astype(np.float32)
        B0 = np.asarray(project_atoms(jnp.asarray(B0 * 10.0)))
    return jnp.asarray(B0[:o.K]), jnp.asarray(B0[o.K:]) if o.Kv else None


def _default_schedule(steps: int, learning_rate: float):
    """Warm-up then cosine decay of the step to 1 % over ``steps`` (an optax schedule)."""
    warm = max(1, min(100, steps // 20))
    return optax.warmup_cosine_decay_schedule(
        init_value=learning_rate * 0.1, peak_value=learning_rate, warmup_steps=warm,
        decay_steps=max(steps, warm + 1), end_value=learning_rate * 0.01)


def default_optimizer(steps: int, learning_rate: float = 3e-3):
    """Adam with a cosine decay of the step to 1 % over ``steps`` (a short linear warm-up)."""
    return optax.adam(_default_schedule(steps, learning_rate))


def _optimizer(o: LearnOptions):
    """``(transformation, step size or None, description)`` for :func:`sdm_jax.train.optimize`.

    The default, :func:`default_optimizer`, runs as Adam's direction with its schedule traced,
    so one compiled step serves every ``steps`` and ``learning_rate``.
    """
    if o.optimizer is not None:
        return o.optimizer, None, "user-supplied optax transformation"
    return (ADAM, _default_schedule(o.steps, float(o.learning_rate)),
            f"adam, warmup-cosine step, peak {o.learning_rate:g}, end 1% after {o.steps}")


class _Solve(NamedTuple):
    """Traced settings of the code solve (one compiled program serves every value)."""

    gamma: jax.Array      # ()  l1 weight
    eta: jax.Array        # ()  ridge weight on cv
    max_iter: jax.Array   # ()  int32 FISTA cap
    tol: jax.Array        # ()  FISTA tolerance

    @classmethod
    def of(cls, gamma, eta, max_iter, tol):
        return cls(jnp.asarray(gamma, jnp.float32), jnp.asarray(eta, jnp.float32),
                   jnp.asarray(int(max_iter), jnp.int32), jnp.asarray(tol, jnp.float32))


def _batch_loss(params, batch, codes):
    """``(params, (D (N, 3P), idx (B,), _Solve), codes (N, K)) -> (loss, objective, codes)``.

    The minibatch's codes are solved first (warm-started from the persistent ``codes``) and held
    fixed: by the envelope theorem the reconstruction loss at those codes has the objective's
    gradient in the atoms. ``objective`` ``()`` is the minibatch's mean per-pose objective.
    """
    D, idx, s = batch
    d = D[idx]
    Bu, Bv = jax.lax.stop_gradient(params)
    met = _metric(Bu, Bv, s.eta)
    cu, cv, r = _codes(Bu, Bv, met, d, codes[idx], s.gamma, s.max_iter, s.tol)
    batch_obj = jnp.mean(_per_pose_objective(r, cu, cv, s.gamma, s.eta))
    Bu, Bv = params
    rec = cu @ _flat(Bu).T
    if Bv is not None:
        rec = rec + cv @ _flat(Bv).T
    return 0.5 * jnp.mean(jnp.sum((d - rec) ** 2, axis=1)), batch_obj, codes.at[idx].set(cu)


@jax.jit
def _eval_codes(params, d, c0, s: _Solve):
    """``(params, d (B, 3P), c0 (B, K), _Solve) -> (cu (B, K), cv (B, Kv), r (B, 3P))``."""
    Bu, Bv = params
    met = _metric(Bu, Bv, s.eta)
    return _codes(Bu, Bv, met, d, c0, s.gamma, s.max_iter, s.tol)


class _Monitor:
    """The full objective on a fixed subset ``(E, 3P)`` of the training poses.

    Called with the atoms, it returns the subset's mean per-pose objective and keeps the RMS
    residual; the subset's codes are warm-started from one evaluation to the next.
    """

    def __init__(self, d, K, gamma, eta):
        self.d, self.gamma, self.eta = jnp.asarray(d), gamma, eta
        self.codes = jnp.zeros((d.shape[0], K), jnp.float32)
        self.rms = []

    def __call__(self, params) -> float:
        cu, cv, r = _eval_codes(params, self.d, self.codes,
                                _Solve.of(self.gamma, self.eta, 500, 1e-6))
        self.codes = cu
        self.rms.append(float(jnp.mean(jnp.sqrt(jnp.mean(r * r, axis=1)))))
        return float(jnp.mean(_per_pose_objective(r, cu, cv, self.gamma, self.eta)))

    def certificate(self, params) -> dict:
        """Codes solved tightly for the final atoms: objective, lasso KKT violation, sparsity."""
        cu, cv, r = _eval_codes(params, self.d, self.codes,
                                _Solve.of(self.gamma, self.eta, 3000, 1e-7))
        met = _metric(*params, self.eta)
        return {
            "final_objective": float(jnp.mean(_per_pose_objective(r, cu, cv, self.gamma,
                                                                  self.eta))),
            "final_kkt": float(_max_kkt(met, self.d, cu, self.gamma)),
            "nnz_mean": float(jnp.mean(jnp.sum(cu != 0, axis=1))),
            "final_rms": float(jnp.mean(jnp.sqrt(jnp.mean(r * r, axis=1)))),
        }


def _array_hash(D) -> str:
    return "sha256:" + hashlib.sha256(np.ascontiguousarray(D, np.float32).tobytes()).hexdigest()


def _learned_dictionary(params, o: LearnOptions, Dflat, opt_desc, history, final_rms):
    """The :class:`Dictionary` with the recipe recorded in its metadata."""
    Bu, Bv = params
    meta = {
        "method": o.method, "skeleton": str(o.skeleton), "K": o.K, "Kv": o.Kv,
        "gamma": o.gamma, "eta": o.eta,
        "penalty": "1/2||D - Bu cu - Bv cv||^2 + gamma||cu||_1 + eta/2||cv||^2 per pose",
        "atom_constraint": "zero mean over joints, ||atom||_F <= 1",
        "training_hash": _array_hash(Dflat), "num_training_poses": int(Dflat.shape[0]),
        "steps": o.steps, "batch_size": o.batch_size, "seed": int(o.seed), "init": o.init,
        "optimizer": opt_desc,
        "code_version": code_version(),
        "final_objective": history["final_objective"],
        "final_rms": final_rms,
        "learning_time_s": round(history["time_s"], 3),
    }
    meta.update(dict(o.metadata or {}))
    return Dictionary.from_arrays(np.asarray(Bu), None if Bv is None else np.asarray(Bv),
                                  skeleton=o.skeleton, metadata=meta)


def learn_dictionary(D, options: LearnOptions | None = None, **overrides):
    """Learn ``Bu`` (sparse codes) and ``Bv`` (dense codes) jointly, or one SR dictionary.

    Settings come as keywords (or a :class:`LearnOptions`, keywords overriding it):

    Args:
      D: ``(N, 3, P)`` training poses, prepared by :func:`prepare_training_poses` (centred,
        unit RMS, aligned). Cast to float32.
      K: number of sparse atoms (158).
      Kv: number of dense atoms; ``None`` (default) means ``K``; ``0`` (or ``method="sr"``)
        means SR.
      gamma: l1 weight on ``cu`` (>= 0, 0.01). eta: ridge weight on ``cv`` (> 0, 1.0), penalty
        eta/2.
      method: ``"sdm"`` (default) or ``"sr"``.
      steps: minibatch steps (2000). batch_size: poses per step (256; memory is
        O(batch_size * K) besides the persistent ``(N, K)`` codes).
      seed: seeds the initial atoms and the minibatch order (0); runs are bit-reproducible.
      optimizer: an ``optax.GradientTransformation`` for ``(Bu, Bv)``; default
        :func:`default_optimizer` ``(steps, learning_rate)``. Adam's element-wise step moves
        rarely used atoms by a full ``learning_rate`` per step on noise, so a peak above ~3e-3
        made the objective *rise* with gamma >= 0.3 on Human3.6M (SGD with momentum, or Adam
        at 1e-3, decreased it); 3e-3 (the default) was best at gamma = 0.01 on CMU.
      init: ``"data"`` (default; atoms = random training poses, unit norm) or ``"random"``
        (Gaussian).
      code_iter, code_tol: FISTA cap and tolerance per step (50, 1e-5; warm-started, so few
        are used).
      eval_every: steps between evaluations of the full objective on a fixed subset of
        ``eval_size`` (2048) poses (default: about 20 evaluations per run).
      progress: show a tqdm bar with the latest loss and objective (True).
      skeleton: joint-set name stored in the dictionary ("unknown").
      metadata: extra JSON-serialisable metadata (e.g. ``{"normalisation": info,
        "training_set": "..."}``), merged into what is recorded.
      mesh: ``None`` or a :class:`jax.sharding.Mesh` (or ``"all"``: every device): data
        parallelism, each step's minibatch split over its devices (``batch_size`` a multiple of
        their number) and the gradients summed across them (:mod:`sdm_jax.train`); the same
        dictionary as on one device, to float rounding.

    Returns:
      ``(Dictionary, history)``. ``history`` holds ``step``, ``objective`` and ``rms`` (per-pose
      mean objective and RMS residual on the subset, at each evaluation), ``batch_objective``
      (every step), ``final_objective``, ``final_kkt`` (largest lasso KKT violation of the subset's
      final codes), ``nnz_mean`` (mean active sparse atoms) and ``time_s``.
    """
    arr = _check_poses(D, "D")
    N = arr.shape[0]
    o = _checked_options(_options(options, overrides), N)
    # One generator, drawn in this order: initial atoms, the monitored subset, the minibatches.
    rng = np.random.default_rng(o.seed)
    Dflat = np.ascontiguousarray(arr.reshape(N, -1), np.float32)
    params = _initial_params(arr, o, rng)
    optimizer, learning_rate, opt_desc = _optimizer(o)
    monitor = _Monitor(Dflat[np.sort(rng.choice(N, size=min(o.eval_size, N), replace=False))],
                       o.K, o.gamma, o.eta)
    Dj = jnp.asarray(Dflat)
    solve = _Solve.of(o.gamma, o.eta, o.code_iter, o.code_tol)
    res = optimize(_batch_loss, params, optimizer, o.steps, learning_rate=learning_rate,
                   batches=((Dj, jnp.asarray(i), solve)
                            for i in epoch_batches(N, o.batch_size, rng)),
                   carry=jnp.zeros((N, o.K), jnp.float32), projection=_project_params,
                   validate=monitor, validate_every=o.eval_every, select="last",
                   mesh=o.mesh, split=(False, True, False),
                   progress=o.progress, desc=f"learn {o.method} K={o.K}")
    history = {"step": [s for s, _ in res.validation],
               "objective": [v for _, v in res.validation], "rms": monitor.rms,
               "batch_objective": [float(b) for b in res.records], "time_s": res.wall_s}
    final = monitor.certificate(res.params)
    final_rms = final.pop("final_rms")
    history.update(final)
    return _learned_dictionary(res.params, o, Dflat, opt_desc, history, final_rms), history


def _signature_with_options(fn, *leading):
    """``fn``'s signature listing every :class:`LearnOptions` field as a keyword (for help())."""
    import inspect

    P = inspect.Parameter
    params = [P(n, P.POSITIONAL_OR_KEYWORD) for n in leading]
    params.append(P("options", P.POSITIONAL_OR_KEYWORD, default=None))
    params += [P(n, P.KEYWORD_ONLY, default=v) for n, v in LearnOptions._field_defaults.items()]
    fn.__signature__ = inspect.Signature(params)
    return fn


_signature_with_options(learn_dictionary, "D")


def _max_kkt(met, d, cu, gamma):
    """Largest lasso KKT violation over a batch ``d (B, 3P)``, ``cu (B, K)``, units of gamma."""
    b = d @ met.C.T
    g = (b - cu @ met.At.T) @ met.At                  # At^T (b - At cu), per pose
    on = jnp.abs(g - gamma * jnp.sign(cu))
    off = jnp.maximum(jnp.abs(g) - gamma, 0.0)
    return jnp.max(jnp.where(cu != 0, on, off))


# ---------------------------------------------------------------------------------------------
# Encoding held-out poses
# ---------------------------------------------------------------------------------------------
def _dict_params(dictionary):
    Bu = jnp.asarray(dictionary.Bu, jnp.float32)
    Bv = None if dictionary.Bv is None else jnp.asarray(dictionary.Bv, jnp.float32)
    return Bu, Bv


def encode(dictionary: Dictionary, D, gamma: float = 0.01, eta: float = 1.0, *,
           max_iter: int = 1000, tol: float = 1e-6, chunk: int = 1024):
    """Optimal codes of prepared poses for a dictionary (the learning objective's inner problem).

    Args:
      dictionary: :class:`Dictionary` with ``P`` joints.
      D: ``(N, 3, P)`` prepared poses (see :func:`align_to_reference`).
      gamma, eta: penalties (eta/2 on ``cv``; ignored for SR).
      chunk: poses per jitted call (bounds memory).

    Returns:
      ``(cu (N, K), cv (N, Kv), residual (N, 3, P))`` NumPy float32.
    """
    arr = _check_poses(D, "D")
    if arr.shape[2] != dictionary.num_joints:
        raise ValueError(f"D has {arr.shape[2]} joints, the dictionary has "
                         f"{dictionary.num_joints}")
    gamma = nonneg_scalar(gamma, "gamma")
    eta = nonneg_scalar(eta, "eta")
    if dictionary.Bv is not None and eta <= 0:
        raise ValueError("eta must be > 0 for an SDM dictionary")
    params = _dict_params(dictionary)
    solve = _Solve.of(gamma, eta, max_iter, tol)
    N, _, P = arr.shape
    flat = arr.reshape(N, 3 * P).astype(np.float32)
    out_cu, out_cv, out_r = [], [], []
    for s in range(0, N, chunk):
        d = jnp.asarray(flat[s:s + chunk])
        cu, cv, r = _eval_codes(params, d, jnp.zeros((d.shape[0], dictionary.K), jnp.float32),
                                solve)
        out_cu.append(np.asarray(cu)), out_cv.append(np.asarray(cv)), out_r.append(np.asarray(r))
    return (np.concatenate(out_cu), np.concatenate(out_cv),
            np.concatenate(out_r).reshape(N, 3, P))


def reconstruction_error(dictionary: Dictionary, D, gamma: float = 0.01, eta: float = 1.0,
                         **kwargs) -> np.ndarray:
    """Per-pose RMS residual ``(N,)`` of prepared poses ``D (N, 3, P)`` coded by ``dictionary``.

    Units are those of ``D`` (unit-RMS poses: 1.0 means "as large as the pose itself").
    """
    _, _, r = encode(dictionary, D, gamma, eta, **kwargs)
    return np.sqrt(np.mean(r.reshape(r.shape[0], -1) ** 2, axis=1))


def objective(dictionary: Dictionary, D, gamma: float = 0.01, eta: float = 1.0,
              **kwargs) -> float:
    """Mean per-pose learning objective of ``dictionary`` on prepared poses ``D (N, 3, P)``."""
    cu, cv, r = encode(dictionary, D, gamma, eta, **kwargs)
    r = r.reshape(r.shape[0], -1)
    return float(np.mean(0.5 * np.sum(r * r, 1) + gamma * np.abs(cu).sum(1)
                         + 0.5 * (eta if cv.size else 0.0) * np.sum(cv * cv, 1)))
