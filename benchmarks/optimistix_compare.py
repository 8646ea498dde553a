"""Hand-written camera solvers vs optimistix on the same problems (CPU, ``jax.vmap`` over frames).

    python benchmarks/optimistix_compare.py --out benchmarks/results/optimistix_compare.json

Results and the conclusions drawn from them: docs/optimistix.md.

Two problems, each solved per frame under ``jit(vmap(.))``:

* **rotation step** (``sdm_jax.solvers.rotation.rotation_step``, ``method="exact"``): minimise
  ``-tr(R N) + 1/2 tr(R C R^T)`` over cameras ``R`` (orthonormal rows) for fixed moments
  ``(C, N)``. The optimistix versions solve for ``omega`` in the chart
  ``Q(omega) = expm([omega]_x) Q0`` from the same three starts (previous camera, Procrustes,
  least squares) and keep the lowest cost, as the hand-written step does: ``optx.minimise``
  with ``BFGS`` / ``NonlinearCG`` on the cost, ``optx.least_squares`` with ``GaussNewton`` /
  ``LevenbergMarquardt`` on the residual ``R L - N^T L^-T`` (``C = L L^T``; equal to the cost up
  to a constant because ``R R^T = I``), and ``optx.root_find`` with ``Newton`` on the gradient
  (optimistix 0.1.0 has no Newton minimiser; this one has the exact Hessian, like the
  hand-written step, but none of its safeguards).
* **start camera** (``sdm_jax.solvers.rotation.shape_camera``): the weak-perspective camera and
  scale ``k`` fitting the dictionary's mean shape to each frame. The optimistix versions run
  ``optx.least_squares`` on ``(omega, log k)`` with the residual ``k R L - N^T L^-T`` from the
  same three starting cameras, and keep the lowest scale-optimal cost
  ``-tr(R N)^2 / (2 tr(R C R^T))``.

Inputs: the 120 frames of the shipped CMU example (``sdm_jax/assets/example_cmu_walking.npz``,
``pose3d_camera_m`` taken to the canonical body frame), tiled to 256 / 4096 frames, each seen
by a random camera (yaw uniform, pitch sd 15 deg, roll sd 5 deg; the first 120 by the
example's own camera), projected with 1% Gaussian 2D noise and normalised like ``lift``. The
rotation step gets two kinds of moments (``moments(X, Y, S)``, ``S`` the centring operator),
half the frames each: *pose*: ``Y`` the true pose with 10% Gaussian joint noise, previous
camera the true one turned 20 deg about a random axis (a step in the middle of a solve);
*mean shape*: ``Y`` the shipped SDM dictionary's mean shape at the 2D scale, previous camera
the identity (the first step of a solve, where local minima matter). The start camera fits
the mean shape of ``Dictionary.default("sdm")`` to every frame from the identity camera.

Measured (``PLAN``: every method in float32 at 256 frames, the main ones also in float64 and
at 4096 frames; ``--all`` for the full matrix): compile time (``jit(...).lower(...).compile()``),
time per frame with the compiled program warm (wall and process CPU time, the median of 3
repeats), steps, and the objective reached. The objective gap is
``(cost - best) / (1/2 ||X S||^2)`` in float64 (the cost as a fraction of the frame's 2D
energy), ``best`` the lowest cost any method or a multi-start float64 reference reached.
float32 runs in its own process without ``jax_enable_x64``.

Third, the implicit derivative (``sdm_jax.adjoint.implicit_point``) against
``optx.root_find(..., adjoint=optx.ImplicitAdjoint())`` on the SDM's support-restricted
objective at a stationary point (8 frames, float64): gradient agreement and cost.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from importlib import resources
from pathlib import Path

import jax

# float64 and float32 run in separate processes: float32 without x64, as a float32 user runs it
# (under x64 optx.LevenbergMarquardt does not trace in float32: its trust-region step size is a
# float64 scalar that meets the float32 residual in lineax)
jax.config.update("jax_enable_x64", os.environ.get("SDM_BENCH_DTYPE", "float64") == "float64")

import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx
from tqdm import tqdm

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from sdm_jax import Dictionary
from sdm_jax.adjoint import implicit_point, restricted_objective
from sdm_jax.camera import body_frame, complete_rotation, residual_operator
from sdm_jax.lift import mean_shape, yaw_starts
from sdm_jax.skeletons import get_skeleton
from sdm_jax.solvers import rotation as rot

DATE = "2026-12-18"
HARDWARE = "2-core x86-64 CPU"
SIZES = (256, 4096)
DTYPES = ("float64", "float32")
REPEATS = 3
MAX_STEPS = 64


def tolerance(dtype):
    """optimistix ``rtol = atol``: near the attainable accuracy of each dtype."""
    return 1e-8 if jnp.dtype(dtype) == jnp.float64 else 1e-6


# -- inputs ---------------------------------------------------------------------------------------
def _axis_rot(axis, t):
    c, s = np.cos(t), np.sin(t)
    a, b = [i for i in range(3) if i != axis]
    Q = np.eye(3)
    Q[a, a], Q[a, b], Q[b, a], Q[b, b] = c, -s, s, c
    return Q


def _random_axis_rotation(rng, angle):
    ax = rng.normal(size=3)
    ax /= np.linalg.norm(ax)
    K = np.array([[0, -ax[2], ax[1]], [ax[2], 0, -ax[0]], [-ax[1], ax[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def make_frames(F, seed=0):
    """Normalised 2D ``(F, 2, P)``, canonical-frame poses in the same units ``(F, 3, P)``, true
    cameras ``(F, 2, 3)`` and the generator (later draws continue from it); float64."""
    with resources.as_file(resources.files("sdm_jax") / "assets" / "example_cmu_walking.npz") as p:
        ex = dict(np.load(p, allow_pickle=False))
    poses = ex["pose3d_camera_m"].astype(np.float64)
    keys = get_skeleton("cmu15").keys
    frames = np.stack([body_frame(Yc, keys) for Yc in poses])             # camera -> body
    body = np.einsum("fij,fjp->fip", frames, poses - poses.mean(axis=2, keepdims=True))
    rng = np.random.default_rng(seed)
    idx = np.arange(F) % len(poses)
    Yb = body[idx]
    G = np.empty((F, 3, 3))
    for i in range(F):
        if i < len(poses):
            G[i] = frames[i].T                                             # the example's view
        else:
            G[i] = (_axis_rot(2, rng.normal(0, np.radians(5))) @
                    _axis_rot(0, rng.normal(0, np.radians(15))) @
                    _axis_rot(1, rng.uniform(0, 2 * np.pi)))
    X = np.einsum("fij,fjp->fip", G[:, :2], Yb)
    X = X + 0.01 * X.std(axis=2, keepdims=True).mean(axis=1, keepdims=True) * rng.normal(
        size=X.shape)
    Xc = X - X.mean(axis=2, keepdims=True)
    s = Xc.std(axis=2).mean(axis=1)[:, None, None]
    return Xc / s, Yb / s, G[:, :2], rng


def _centred_moments(X, Y):
    """``moments(X, Y, S)`` with ``S`` the centring operator, in NumPy float64 (any process)."""
    Yt = Y - Y.mean(axis=-1, keepdims=True)
    Xt = X - X.mean(axis=-1, keepdims=True)
    return np.einsum("...ip,...jp->...ij", Yt, Yt), np.einsum("...ip,...jp->...ij", Yt, Xt)


def rotation_inputs(F, mean, seed=0):
    """Moments ``C (F,3,3)``, ``N (F,3,2)``, previous cameras ``(F,2,3)``, 2D energy ``(F,)``,
    kind ``(F,)`` (0: pose, 1: mean shape), normalised 2D ``(F,2,P)``; all float64."""
    X, Y, Rt, rng = make_frames(F, seed)
    kind = np.arange(F) % 2
    Yin = Y + 0.1 * rng.normal(size=Y.shape)
    R_prev = np.empty((F, 2, 3))
    for i in range(F):
        if kind[i] == 0:
            R_prev[i] = (_random_axis_rotation(rng, np.radians(20)) @ _complete(Rt[i]))[:2]
        else:
            Yin[i] = np.sqrt(1.5 * np.sum(X[i] ** 2) / np.sum(mean ** 2)) * mean
            R_prev[i] = np.eye(2, 3)
    C, N = _centred_moments(X, Yin)
    energy = 0.5 * np.sum(X ** 2, axis=(1, 2))
    return C, N, R_prev, energy, kind, X


def _complete(R):
    return np.concatenate([R, np.cross(R[0], R[1])[None]])


# -- shared pieces for the optimistix versions ----------------------------------------------------
def _chol3(C):
    """Lower Cholesky factor of a (3, 3) SPD matrix, closed form (vectorises under vmap)."""
    l00 = jnp.sqrt(C[0, 0])
    l10, l20 = C[1, 0] / l00, C[2, 0] / l00
    l11 = jnp.sqrt(C[1, 1] - l10 * l10)
    l21 = (C[2, 1] - l20 * l10) / l11
    l22 = jnp.sqrt(C[2, 2] - l20 * l20 - l21 * l21)
    z = jnp.zeros_like(l00)
    return jnp.stack([jnp.stack([l00, z, z]), jnp.stack([l10, l11, z]),
                      jnp.stack([l20, l21, l22])])


def _residual_factors(C, N):
    """``L (3,3)`` and ``B (2,3)`` with ``1/2||R L - B||^2 = cost(R) + const`` for ``R R^T = I``.

    A ridge ``r I`` on ``C`` only adds the constant ``r tr(R R^T) = 2 r``, so it is exact and
    keeps the factorisation safe for a nearly planar shape.
    """
    Cr = C + 1e-3 * (C[0, 0] + C[1, 1] + C[2, 2]) * jnp.eye(3, dtype=C.dtype)
    L = _chol3(Cr)
    # forward substitution L W = N, W = L^-1 N (3, 2); B = W^T
    w0 = N[0] / L[0, 0]
    w1 = (N[1] - L[1, 0] * w0) / L[1, 1]
    w2 = (N[2] - L[2, 0] * w0 - L[2, 1] * w1) / L[2, 2]
    return L, jnp.stack([w0, w1, w2], axis=1)


def _starts(C, N, R):
    """The hand-written step's three starts as full rotations ``(3, 3, 3)`` (start axis first)."""
    return jnp.stack([complete_rotation(R), complete_rotation(rot.polar_rows(N.T, R)),
                      complete_rotation(rot._rotation_ls_fast(C, N, R))])


def _cost(Q, C, N):
    return rot._cost_q(Q, C, N)        # the same elementwise cost the hand-written step uses


def _chart(w, Q0):
    return rot._mm(rot.expm_so3(w), Q0)


# -- rotation step: methods -----------------------------------------------------------------------
# every method maps one frame to (camera (2, 3), steps taken (), converged ()); steps is the
# largest over the starts, because under vmap a frame costs as much as its slowest start


def rot_hand(n_newton):
    def f(C, N, R):
        return (rot.rotation_step(C, N, R, method="exact", n_newton=n_newton),
                jnp.int32(n_newton), jnp.bool_(True))
    return f


def rot_optx(kind, solver_fn):
    """optimistix version of the rotation step; ``kind``: minimise, least_squares or root."""

    def f(C, N, R):
        solver = solver_fn(tolerance(C.dtype))
        L, B = _residual_factors(C, N)
        w0 = jnp.zeros(3, C.dtype)

        def cost(w, Q0):
            return _cost(_chart(w, Q0), C, N)

        def residual(w, Q0):
            return rot._mm(_chart(w, Q0)[:2], L) - B

        def one(Q0):
            if kind == "minimise":
                sol = optx.minimise(cost, solver, w0, args=Q0, max_steps=MAX_STEPS, throw=False)
            elif kind == "least_squares":
                sol = optx.least_squares(residual, solver, w0, args=Q0, max_steps=MAX_STEPS,
                                         throw=False)
            else:
                sol = optx.root_find(jax.grad(cost), solver, w0, args=Q0, max_steps=MAX_STEPS,
                                     throw=False)
            w = jnp.where(jnp.all(jnp.isfinite(sol.value)), sol.value, 0.0)
            Q = _chart(w, Q0)
            return (Q, _cost(Q, C, N), sol.stats["num_steps"],
                    sol.result == optx.RESULTS.successful)

        Q, c, n, ok = jax.vmap(one)(_starts(C, N, R))
        # an iterate that overflowed (seen with the undamped Gauss-Newton in float32) must not
        # win the selection through a NaN cost
        c = jnp.where(jnp.isfinite(c), c, jnp.inf)
        return Q[jnp.argmin(c)][:2], jnp.max(n), jnp.all(ok & jnp.isfinite(c))

    return f


ROTATION_METHODS = {
    "hand-written Newton, n_newton=4": rot_hand(4),
    "hand-written Newton, n_newton=8": rot_hand(8),
    "optx.minimise BFGS": rot_optx("minimise", lambda t: optx.BFGS(rtol=t, atol=t)),
    "optx.minimise NonlinearCG": rot_optx("minimise", lambda t: optx.NonlinearCG(rtol=t, atol=t)),
    "optx.least_squares GaussNewton": rot_optx(
        "least_squares", lambda t: optx.GaussNewton(rtol=t, atol=t)),
    "optx.least_squares LevenbergMarquardt": rot_optx(
        "least_squares", lambda t: optx.LevenbergMarquardt(rtol=t, atol=t)),
    "optx.root_find Newton on the gradient": rot_optx(
        "root", lambda t: optx.Newton(rtol=t, atol=t)),
}


def rotation_reference(C, N, R_prev, n_extra=7, seed=1):
    """float64 best cost per frame ``(F,)``: the hand-written Newton (12 steps) from the
    previous camera and 7 random ones (each adds its Procrustes and least-squares starts)."""
    rng = np.random.default_rng(seed)
    extra = jnp.asarray(np.stack([_random_axis_rotation(rng, rng.uniform(0, np.pi))[:2]
                                  for _ in range(n_extra)]))

    def one(C, N, R):
        Rs = jnp.concatenate([R[None], extra])
        out = jax.vmap(lambda r: rot.rotation_step(C, N, r, n_newton=12))(Rs)
        return jnp.min(jax.vmap(lambda r: rot.rotation_cost(r, C, N))(out))

    return np.array(jax.jit(jax.vmap(one))(jnp.asarray(C), jnp.asarray(N), jnp.asarray(R_prev)))


def _orthonormal(R):
    """Rows re-orthonormalised in float64; a camera with NaN/inf entries stays NaN."""
    R = np.asarray(R, np.float64)
    bad = ~np.all(np.isfinite(R), axis=(1, 2))
    U, _, Vt = np.linalg.svd(np.where(bad[:, None, None], np.eye(2, 3), R), full_matrices=False)
    return np.where(bad[:, None, None], np.nan, U @ Vt)


def rotation_costs(R, C, N):
    """float64 rotation cost ``(F,)`` of cameras ``(F, 2, 3)`` (rows re-orthonormalised)."""
    R = _orthonormal(R)
    return -np.einsum("fij,fji->f", R, N) + 0.5 * np.einsum("fij,fjk,fik->f", R, C, R)


# -- start camera: methods ------------------------------------------------------------------------
def cam_hand(n_scale):
    def f(X, Y, S, starts):
        return (rot.shape_camera(X, Y, S, starts, n_newton=4, n_scale=n_scale),
                jnp.int32(4 * (n_scale + 1)), jnp.bool_(True))
    return f


def cam_optx(solver_fn):
    def f(X, Y, S, starts):
        C, N = rot.moments(X, Y, S)
        Xt = X @ S
        solver = solver_fn(tolerance(C.dtype))
        tiny = jnp.finfo(C.dtype).tiny
        k0 = jnp.sqrt(1.5 * jnp.sum(Xt * Xt) / jnp.maximum(C[0, 0] + C[1, 1] + C[2, 2], tiny))
        L, B = _residual_factors(C, N)
        # the given starts plus the Procrustes and least-squares cameras, which the
        # hand-written fit adds inside every rotation step
        Qs = jnp.concatenate([complete_rotation(jnp.moveaxis(starts, 0, -1)).transpose(2, 0, 1),
                              _starts(C, N, starts[0])[1:]])

        def residual(y, Q0):
            w, logk = y
            return jnp.exp(logk) * rot._mm(_chart(w, Q0)[:2], L) - B

        def one(Q0):
            y0 = (jnp.zeros(3, C.dtype), jnp.log(k0))
            sol = optx.least_squares(residual, solver, y0, args=Q0, max_steps=MAX_STEPS,
                                     throw=False)
            w = jnp.where(jnp.all(jnp.isfinite(sol.value[0])), sol.value[0], 0.0)
            R = _chart(w, Q0)[:2]
            t = jnp.maximum(jnp.sum(R * N.T), 0.0)
            q = jnp.sum(rot._mm(R, C) * R)
            return (R, -0.5 * t * t / jnp.maximum(q, tiny), sol.stats["num_steps"],
                    sol.result == optx.RESULTS.successful)

        R, c, n, ok = jax.vmap(one)(Qs)
        c = jnp.where(jnp.isfinite(c), c, jnp.inf)            # see rot_optx
        return R[jnp.argmin(c)], jnp.max(n), jnp.all(ok & jnp.isfinite(c))

    return f


CAMERA_METHODS = {
    "hand-written shape_camera, n_newton=4, n_scale=3": cam_hand(3),
    "hand-written shape_camera, n_newton=4, n_scale=10": cam_hand(10),
    "optx.least_squares GaussNewton": cam_optx(lambda t: optx.GaussNewton(rtol=t, atol=t)),
    "optx.least_squares LevenbergMarquardt": cam_optx(
        lambda t: optx.LevenbergMarquardt(rtol=t, atol=t)),
}


# which (dtype, batch size) each method runs in by default: every method in float32 (the
# production dtype) at the small batch; the main ones also in float64 and the fastest at the
# large batch (--all: everything everywhere). Compiling the optimistix programs dominates the
# run time (15-40 s each), so the matrix is trimmed to stay within a few minutes.
SMALL, LARGE = "small", "large"
PLAN = {
    ("rotation_step", "hand-written Newton, n_newton=4"):
        {"float32": (SMALL, LARGE), "float64": (SMALL, LARGE)},
    ("rotation_step", "hand-written Newton, n_newton=8"): {"float32": (SMALL,)},
    ("rotation_step", "optx.minimise BFGS"): {"float32": (SMALL,), "float64": (SMALL,)},
    ("rotation_step", "optx.minimise NonlinearCG"): {"float32": (SMALL,)},
    ("rotation_step", "optx.least_squares GaussNewton"):
        {"float32": (SMALL, LARGE), "float64": (SMALL,)},
    ("rotation_step", "optx.least_squares LevenbergMarquardt"):
        {"float32": (SMALL,), "float64": (SMALL,)},
    ("rotation_step", "optx.root_find Newton on the gradient"): {"float32": (SMALL,)},
    ("shape_camera", "hand-written shape_camera, n_newton=4, n_scale=3"):
        {"float32": (SMALL, LARGE), "float64": (SMALL, LARGE)},
    ("shape_camera", "hand-written shape_camera, n_newton=4, n_scale=10"):
        {"float32": (SMALL, LARGE), "float64": (SMALL,)},
    ("shape_camera", "optx.least_squares GaussNewton"):
        {"float32": (SMALL, LARGE), "float64": (SMALL,)},
    ("shape_camera", "optx.least_squares LevenbergMarquardt"): {"float32": (SMALL,)},
}


def camera_costs(R, C, N):
    """float64 scale-optimal cost ``-max(tr(R N), 0)^2 / (2 tr(R C R^T))`` ``(F,)``."""
    R = _orthonormal(R)
    t = np.maximum(np.einsum("fij,fji->f", R, N), 0.0)
    return -0.5 * t * t / np.einsum("fij,fjk,fik->f", R, C, R)


def camera_reference(X, Y):
    """float64 best scale-optimal cost ``(F,)``: the hand-written fit from 4 yaws, 20 rounds."""
    starts = jnp.asarray(yaw_starts(4))
    S = residual_operator(jnp.ones(X.shape[2]))
    f = jax.jit(jax.vmap(lambda x: rot.shape_camera(x, jnp.asarray(Y), S, starts, n_newton=4,
                                                    n_scale=20)))
    C, N = _centred_moments(X, Y[None])
    return camera_costs(f(jnp.asarray(X)), C, N)


# -- timing ---------------------------------------------------------------------------------------
def bench(fn, args, repeats=REPEATS):
    """Compile time (s) and per-call wall / CPU time (s, median and min of ``repeats``) of
    ``jit(fn)``."""
    t0, c0 = time.perf_counter(), time.process_time()
    compiled = jax.jit(fn).lower(*args).compile()
    compile_wall, compile_cpu = time.perf_counter() - t0, time.process_time() - c0
    walls, cpus, n_calls, out = [], [], 1, None
    while len(walls) < repeats:
        t0, c0 = time.perf_counter(), time.process_time()
        for _ in range(n_calls):
            out = jax.block_until_ready(compiled(*args))
        wall = time.perf_counter() - t0
        if not walls and wall < 0.2 and n_calls == 1:   # first call: warm-up and call count
            n_calls = int(np.ceil(0.2 / max(wall, 1e-6)))
            continue
        walls.append(wall / n_calls)
        cpus.append((time.process_time() - c0) / n_calls)
    return {"compile_wall_s": compile_wall, "compile_cpu_s": compile_cpu,
            "call_wall_s": float(np.median(walls)), "call_cpu_s": float(np.median(cpus)),
            "call_wall_min_s": float(np.min(walls)), "call_cpu_min_s": float(np.min(cpus)),
            "repeats": repeats, "calls_per_repeat": n_calls}, out


# -- implicit adjoint: hand-written IFT vs optx.ImplicitAdjoint -----------------------------------
def adjoint_compare(n_frames=8, support=12, seed=0):
    """Derivative of a stationary point of the restricted objective two ways (float64).

    The point: the example's first frames, the true camera as chart centre, a support of the
    ``support`` atoms most correlated with the frame's pose (their signs), then Newton on the
    restricted objective to a stationary point. Both ways give ``d(w . z*)/d(X, Bu)``; timed
    under ``jit(vmap(value_and_grad))``.
    """

    d = Dictionary.default("sdm")
    Bu = np.asarray(d.Bu, np.float64)
    Bv = np.asarray(d.Bv, np.float64)
    K, _, P = Bu.shape
    with resources.as_file(resources.files("sdm_jax") / "assets" / "example_cmu_walking.npz") as p:
        poses = np.load(p, allow_pickle=False)["pose3d_camera_m"][:n_frames].astype(np.float64)
    keys = get_skeleton("cmu15").keys
    poses = poses - poses.mean(axis=2, keepdims=True)
    Fb = np.stack([body_frame(Yc, keys) for Yc in poses])
    X = poses[:, :2] / poses[:, :2].std(axis=2).mean(axis=1)[:, None, None]
    corr = np.einsum("kc,fc->fk", Bu.reshape(K, -1),
                     np.einsum("fij,fjp->fip", Fb, poses).reshape(n_frames, -1))
    mask = np.zeros((n_frames, K))
    for i in range(n_frames):
        mask[i, np.argsort(-np.abs(corr[i]))[:support]] = 1.0
    sign = np.sign(corr) * mask
    Bu_f, Bv_f = jnp.asarray(Bu.reshape(K, -1)), jnp.asarray(Bv.reshape(Bv.shape[0], -1))
    alpha, beta = jnp.asarray(0.1), jnp.asarray(1.0)
    S = residual_operator(jnp.ones(P))
    grad, hess = jax.grad(restricted_objective), jax.hessian(restricted_objective)

    def stationary(x, Q0, m, s):
        theta = (x, Bu_f, Bv_f, alpha, beta)

        def body(_, c):
            z, Q0 = c
            z = z - jnp.linalg.solve(hess(z, Q0, theta, S, m, s), grad(z, Q0, theta, S, m, s))
            return z.at[:3].set(0.0), rot.expm_so3(z[:3]) @ Q0

        z, Q0 = jax.lax.fori_loop(0, 12, body, (jnp.zeros(3 + K + Bv.shape[0]), Q0))
        return z, Q0, jnp.linalg.norm(grad(z, Q0, theta, S, m, s))

    args0 = tuple(jnp.asarray(a) for a in (X, np.transpose(Fb, (0, 2, 1)), mask, sign))
    z, Q0, stat = jax.jit(jax.vmap(stationary))(*args0)
    w = jnp.asarray(np.random.default_rng(seed).normal(size=z.shape[1]))

    def hand(x, Bu_f, z0, Q0, m, s):
        theta = (x, Bu_f, Bv_f, alpha, beta)
        obj = lambda z, th: restricted_objective(z, Q0, th, S, m, s)
        return jnp.sum(w * implicit_point(z0, obj, theta))

    def rewrite(z, a):
        theta, Q0, m, s = a
        return grad(z, Q0, theta, S, m, s)

    def with_optx(x, Bu_f, z0, Q0, m, s):
        theta = (x, Bu_f, Bv_f, alpha, beta)
        sol = optx.root_find(rewrite, optx.Newton(rtol=1e-12, atol=1e-12, linear_solver=lx.LU()),
                             jax.lax.stop_gradient(z0), args=(theta, Q0, m, s),
                             adjoint=optx.ImplicitAdjoint(linear_solver=lx.LU()),
                             tags=frozenset({lx.symmetric_tag}), max_steps=4, throw=False)
        return jnp.sum(w * sol.value), (sol.stats["num_steps"],
                                        jnp.max(jnp.abs(sol.value - z0)))

    args = (args0[0], jnp.broadcast_to(Bu_f, (n_frames,) + Bu_f.shape), z, Q0,
            args0[2], args0[3])
    out = {"frames": n_frames, "support": support, "unknowns": int(z.shape[1]),
           "stationarity_max": float(jnp.max(stat))}
    grads = {}
    for name, fn, has_aux in (("hand-written sdm_jax.adjoint.implicit_point", hand, False),
                              ("optx.root_find Newton + optx.ImplicitAdjoint", with_optx, True)):
        vg = jax.vmap(jax.value_and_grad(fn, argnums=(0, 1), has_aux=has_aux))
        timing, res = bench(vg, args, repeats=7)    # about 1 s calls: more repeats, and the min
        grads[name] = res[1]
        entry = dict(timing, us_per_frame_wall=1e6 * timing["call_wall_s"] / n_frames,
                     us_per_frame_cpu=1e6 * timing["call_cpu_s"] / n_frames,
                     us_per_frame_wall_min=1e6 * timing["call_wall_min_s"] / n_frames,
                     us_per_frame_cpu_min=1e6 * timing["call_cpu_min_s"] / n_frames)
        if has_aux:
            steps, moved = res[0][1]
            entry["newton_steps_max"] = int(jnp.max(steps))
            entry["value_moved_max"] = float(jnp.max(moved))
        out[name] = entry
    (gx_h, gb_h), (gx_o, gb_o) = grads.values()
    out["grad_X_max_rel_diff"] = float(jnp.max(jnp.abs(gx_o - gx_h)) / jnp.max(jnp.abs(gx_h)))
    out["grad_Bu_max_rel_diff"] = float(jnp.max(jnp.abs(gb_o - gb_h)) / jnp.max(jnp.abs(gb_h)))
    return out


def planned(dtype, sizes, methods_filter, everything):
    """``[(problem, method, F)]`` this dtype runs."""
    names = {SMALL: sizes[0], LARGE: sizes[-1]}
    jobs = []
    for (problem, name), where in PLAN.items():
        if methods_filter is not None and not any(f in name for f in methods_filter):
            continue
        chosen = sizes if everything else sorted({names[w] for w in where.get(dtype, ())})
        jobs += [(problem, name, F) for F in chosen]
    return jobs


def child(dtype, sizes, methods_filter, everything, tmp, progress):
    """Time every selected method in ``dtype`` (this process's x64 setting matches it)."""
    d = Dictionary.default("sdm")
    mean = mean_shape(d)
    Fmax = max(sizes)
    C, N, R_prev, _, _, X = rotation_inputs(Fmax, mean)
    arrays, timings = {}, {}
    done = Path(tmp) / f"{dtype}.json"
    if done.exists():            # resume an interrupted run kept with --tmp
        timings = json.loads(done.read_text())
        with np.load(Path(tmp) / f"{dtype}.npz") as z:
            arrays = {k: z[k] for k in z.files}
    if dtype == "float64" and "reference_wall_s" not in timings:
        t0 = time.perf_counter()
        arrays["reference|rotation_step"] = rotation_reference(C, N, R_prev)
        arrays["reference|shape_camera"] = camera_reference(X, mean)
        timings["reference_wall_s"] = time.perf_counter() - t0
    t_start, c_start = time.perf_counter(), time.process_time()
    jobs = planned(dtype, sizes, methods_filter, everything)
    dt = jnp.dtype(dtype)
    S = residual_operator(jnp.ones(X.shape[2], dt))
    Yd, starts = jnp.asarray(mean, dt), jnp.asarray(yaw_starts(1), dt)
    bar = tqdm(total=len(jobs), disable=not progress, desc=dtype)
    for problem, name, F in jobs:
        key = f"{problem}|{name}|{F}"
        if key in timings:
            bar.update()
            continue
        bar.set_postfix_str(f"{problem}: {name}, {F} frames")
        if problem == "rotation_step":
            fn = jax.vmap(ROTATION_METHODS[name])
            args = tuple(jnp.asarray(a[:F], dt) for a in (C, N, R_prev))
        else:
            m = CAMERA_METHODS[name]
            fn = jax.vmap(lambda x, m=m: m(x, Yd, S, starts))
            args = (jnp.asarray(X[:F], dt),)
        timing, (R, steps, ok) = bench(fn, args)
        arrays[key + "|R"] = np.asarray(R, np.float64)
        arrays[key + "|steps"] = np.asarray(steps)
        arrays[key + "|converged"] = np.asarray(ok)
        timings[key] = timing
        np.savez(Path(tmp) / f"{dtype}.npz", **arrays)     # after every job: resumable
        done.write_text(json.dumps(timings))
        bar.update()
    bar.close()
    if dtype == "float64" and "adjoint" not in timings and (
            methods_filter is None or any("adjoint" in f for f in methods_filter)):
        timings["adjoint"] = adjoint_compare()
    # accumulated over resumed runs
    timings["process_wall_s"] = timings.get("process_wall_s", 0.0) + time.perf_counter() - t_start
    timings["process_cpu_s"] = timings.get("process_cpu_s", 0.0) + time.process_time() - c_start
    done.write_text(json.dumps(timings))
    (Path(tmp) / f"{dtype}.done").write_text("")


def gap_stats(cost, best, energy):
    """Gap quantiles; a non-finite cost (the method returned NaN) counts as an infinite gap."""
    g = np.where(np.isfinite(cost), (cost - best) / energy, np.inf)
    return {"median": float(np.median(g)), "p99": float(np.quantile(g, 0.99)),
            "max": float(np.max(g)), "frac_above_1e-6": float(np.mean(g > 1e-6)),
            "frac_above_1e-3": float(np.mean(g > 1e-3)),
            "frac_nan": float(np.mean(~np.isfinite(cost)))}


def analyse(tmp, sizes):
    """Merge both processes' outputs: timings, steps and float64 objective gaps."""
    mean = mean_shape(Dictionary.default("sdm"))
    Fmax = max(sizes)
    C, N, _, energy, kind, X = rotation_inputs(Fmax, mean)
    Cm, Nm = _centred_moments(X, mean[None])
    arrays, timings = {}, {}
    for dt in DTYPES:
        with np.load(Path(tmp) / f"{dt}.npz") as z:
            arrays[dt] = {k: z[k] for k in z.files}
        timings[dt] = json.loads((Path(tmp) / f"{dt}.json").read_text())
    costs = {}
    best = {"rotation_step": arrays["float64"]["reference|rotation_step"].copy(),
            "shape_camera": arrays["float64"]["reference|shape_camera"].copy()}
    for dt in DTYPES:
        for key, R in arrays[dt].items():
            if not key.endswith("|R"):
                continue
            problem, name, F = key.split("|")[:3]
            F = int(F)
            c = (rotation_costs(R, C[:F], N[:F]) if problem == "rotation_step"
                 else camera_costs(R, Cm[:F], Nm[:F]))
            costs[(dt, problem, name, F)] = c
            best[problem][:F] = np.fmin(best[problem][:F], c)
    results = {"rotation_step": {}, "shape_camera": {}}
    for (dt, problem, name, F), c in costs.items():
        key = f"{problem}|{name}|{F}"
        t = timings[dt][key]
        steps, ok = arrays[dt][key + "|steps"], arrays[dt][key + "|converged"]
        e = dict(t, us_per_frame_wall=1e6 * t["call_wall_s"] / F,
                 us_per_frame_cpu=1e6 * t["call_cpu_s"] / F,
                 steps_mean=float(steps.mean()), steps_max=int(steps.max()),
                 converged_fraction=float(ok.mean()))
        b, en = best[problem][:F], energy[:F]
        if problem == "rotation_step":
            e["gap"] = {"all": gap_stats(c, b, en),
                        "pose": gap_stats(c[kind[:F] == 0], b[kind[:F] == 0], en[kind[:F] == 0]),
                        "mean_shape": gap_stats(c[kind[:F] == 1], b[kind[:F] == 1],
                                                en[kind[:F] == 1])}
        else:
            e["gap"] = {"all": gap_stats(c, b, en)}
        results[problem].setdefault(name, {}).setdefault(dt, {})[str(F)] = e
    totals = {dt: {"wall_s": timings[dt].get("process_wall_s"),
                   "cpu_s": timings[dt].get("process_cpu_s")} for dt in DTYPES}
    return results, timings["float64"].get("adjoint"), timings["float64"].get(
        "reference_wall_s"), totals


def _fmt_gap(x):
    if x == float("inf"):
        return "inf"
    return "<1e-12" if abs(x) < 1e-12 else f"{x:.1e}"


def _pct(x):
    return f"{100 * x:.1f}%"


def markdown(res):
    """The Markdown tables of a results dict (``--report``; docs/optimistix.md shows them)."""
    lines = []
    titles = {"rotation_step": "Rotation step (`rotation_step`, three starts)",
              "shape_camera": "Start camera (`shape_camera`, mean shape, identity start)"}
    head = ("| method | dtype | frames | compile s (CPU / wall) | us per frame (CPU / wall) "
            "| steps mean / max | converged | gap median | gap p99 | gap max "
            "| frames gap > 1e-6 | frames gap > 1e-3 |")
    for problem, title in titles.items():
        lines += [f"### {title}", "", head, "|---|---|" + "---:|" * 10]
        for name, by_dt in res["results"][problem].items():
            for dt in DTYPES[::-1]:
                for F, e in sorted(by_dt.get(dt, {}).items(), key=lambda kv: int(kv[0])):
                    g = e["gap"]
                    fr = {t: _pct(g["all"][f"frac_above_{t}"]) for t in ("1e-6", "1e-3")}
                    if problem == "rotation_step":   # (pose / mean shape)
                        fr = {t: f"{v} ({_pct(g['pose'][f'frac_above_{t}'])} / "
                                 f"{_pct(g['mean_shape'][f'frac_above_{t}'])})"
                              for t, v in fr.items()}
                    lines.append(
                        f"| {name} | {dt} | {F} "
                        f"| {e['compile_cpu_s']:.1f} / {e['compile_wall_s']:.1f} "
                        f"| {e['us_per_frame_cpu']:.0f} / {e['us_per_frame_wall']:.0f} "
                        f"| {e['steps_mean']:.1f} / {e['steps_max']} "
                        f"| {_pct(e['converged_fraction'])} | {_fmt_gap(g['all']['median'])} "
                        f"| {_fmt_gap(g['all']['p99'])} | {_fmt_gap(g['all']['max'])} "
                        f"| {fr['1e-6']} | {fr['1e-3']} |")
        lines.append("")
    a = res.get("implicit_adjoint")
    if a:
        lines += [(f"### Implicit derivative (restricted SDM objective, {a['unknowns']} "
                   f"unknowns, {a['frames']} frames, float64)"), "",
                  ("| method | compile s (CPU / wall) | ms per frame, value and gradient, "
                   "median (CPU / wall) | min (CPU / wall) |"), "|---|---:|---:|---:|"]
        for k, v in a.items():
            if isinstance(v, dict):
                lines.append(f"| {k} | {v['compile_cpu_s']:.1f} / {v['compile_wall_s']:.1f} "
                             f"| {v['us_per_frame_cpu'] / 1e3:.0f} / "
                             f"{v['us_per_frame_wall'] / 1e3:.0f} "
                             f"| {v.get('us_per_frame_cpu_min', float('nan')) / 1e3:.0f} / "
                             f"{v.get('us_per_frame_wall_min', float('nan')) / 1e3:.0f} |")
        o = next(v for k, v in a.items() if k.startswith("optx"))
        lines += ["", (f"Largest relative difference of the gradients: d/dX "
                       f"{a['grad_X_max_rel_diff']:.1e}, d/dBu {a['grad_Bu_max_rel_diff']:.1e}. "
                       f"The optimistix primal took {o['newton_steps_max']} Newton step(s) from "
                       f"the stationary point and moved it by {o['value_moved_max']:.1e}."), ""]
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" /
                    "optimistix_compare.json")
    ap.add_argument("--sizes", type=int, nargs="+", default=list(SIZES))
    ap.add_argument("--methods", nargs="+", default=None,
                    help="run only methods whose name contains one of these strings")
    ap.add_argument("--all", action="store_true",
                    help="every method in both dtypes at every size (much slower)")
    ap.add_argument("--no-progress", action="store_true")
    ap.add_argument("--report", type=Path, metavar="JSON",
                    help="print the Markdown tables of a results file and exit")
    ap.add_argument("--child", choices=DTYPES, help=argparse.SUPPRESS)
    ap.add_argument("--tmp", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if any(s < 2 for s in a.sizes):
        raise ValueError(f"--sizes must be >= 2 frames, got {a.sizes}")
    sizes = sorted(set(a.sizes))
    if a.report:
        print(markdown(json.loads(a.report.read_text())))
        return
    if a.child:
        child(a.child, sizes, a.methods, a.all, a.tmp, not a.no_progress)
        return
    with tempfile.TemporaryDirectory() as tmp:
        tmp = a.tmp or tmp   # --tmp DIR: keep the per-dtype outputs there, reuse finished ones
        for dt in DTYPES:
            if a.tmp and (Path(tmp) / f"{dt}.done").exists():
                continue
            cmd = [sys.executable, str(Path(__file__).resolve()), "--child", dt, "--tmp", tmp,
                   "--sizes", *map(str, sizes)]
            cmd += ["--methods", *a.methods] if a.methods else []
            cmd += ["--no-progress"] if a.no_progress else []
            cmd += ["--all"] if a.all else []
            subprocess.run(cmd, check=True, env=dict(os.environ, SDM_BENCH_DTYPE=dt))
        t1 = time.perf_counter()
        results, adjoint, ref_s, totals = analyse(tmp, sizes)
    out = {
        "command": "python benchmarks/optimistix_compare.py --out "
                   "benchmarks/results/optimistix_compare.json",
        "date": DATE, "hardware": HARDWARE, "machine": platform.machine(),
        "versions": {"jax": jax.__version__, "optimistix": optx.__version__,
                     "python": platform.python_version()},
        "settings": {"max_steps": MAX_STEPS, "rtol_atol": {"float64": tolerance(np.float64),
                                                           "float32": tolerance(np.float32)},
                     "repeats": REPEATS, "sizes": sizes,
                     "float32": "separate process without jax_enable_x64",
                     "timing": "jit(vmap(method)) compiled ahead of time; per call median of "
                               f"{REPEATS} repeats (each >= 0.2 s of calls or one call)"},
        "gap_definition": "(cost - best) / (1/2 ||X S||^2) in float64; best = lowest cost of any "
                          "method in any dtype or the float64 multi-start reference; rotation "
                          "cost -tr(R N) + 1/2 tr(R C R^T), start-camera cost the scale-optimal "
                          "-tr(R N)^2 / (2 tr(R C R^T))",
        "results": results,
        "implicit_adjoint": adjoint,
        "reference_wall_s": ref_s,
        "per_dtype_process": totals,
        # the two processes (summed over resumed runs with --tmp), plus this one's analysis
        "total_wall_s": sum(t["wall_s"] or 0.0 for t in totals.values()) + time.perf_counter() - t1,
    }
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(out, indent=1))
    print("wrote", a.out, f"({out['total_wall_s']:.0f} s)")


if __name__ == "__main__":
    main()
