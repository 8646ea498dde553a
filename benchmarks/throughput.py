"""Throughput of ``sdm_jax.lift`` (SDM, K = Kv = 258, P = 17, float32, tol 1e-6) on Human3.6M S9.

    python benchmarks/throughput.py                 # 1k and 10k frames, baselines, waste, FLOPs
    python benchmarks/throughput.py --with-100k     # also 100k frames streamed in chunks

Inputs: ground-truth 2D of S9 (all takes, 10 Hz, 4 cameras, perspective projection without
distortion; 58,896 views), the same frames' camera-frame 3D as ground truth for PA-MPJPE. The
100k case repeats S9 views (there are fewer than 100k) and goes through ``lift_stream``.
Dictionaries (``--dictionary``): ``repro`` (default), the reproduction's Human3.6M SDM dictionary
(S1 S5 S6 S7 S8, gamma 0.1, body frame); ``quick``, learned with
``sdm_jax.learn.learn_dictionary`` on S1 training poses only (K = Kv = 258, 300 steps, gamma 0.01).
Both are cached under /tmp/sdm_throughput (Human3.6M-derived, so never in the repository).

Each timed case runs in a fresh subprocess, so its peak RSS (``ru_maxrss``) and compile time are
its own. The NumPy baselines (tests/reference/numpy_sdm.py) run Algorithm 1 at the same outer
stopping rule (tol 1e-6, max 1000 outer iterations, the same 50-iteration FISTA budget):
``solve_batch`` vectorised over frames (float32) and ``solve_frame`` one frame at a time
(float64, its exact coefficient step, the same three rotation starts). Their lasso is FISTA on
all K atoms, which ``lift(working_set=0)`` also runs (the ``jax_full_fista`` case); ``lift``'s
default working-set lasso reaches the same objectives (each case reports the objective,
PA-MPJPE and the final lasso optimality violation). If other programs use the CPU, pin the run
to a core (``taskset -c 0``) for stable numbers.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

CACHE = Path(os.environ.get("SDM_THROUGHPUT_CACHE", "/tmp/sdm_throughput"))
SHARED = Path(os.environ.get("SDM_SHARED", REPO.parent / "shared"))
ALPHA, BETA, TOL, MAX_ITER = 0.1, 1.0, 1e-6, 1000
# FISTA budget per outer iteration (lift's default 50); SDM_INNER overrides it for experiments
INNER = int(os.environ.get("SDM_INNER", "50"))


def _maxrss_mb():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


DICTIONARIES = {
    # the reproduction's Human3.6M SDM dictionary (benchmarks/reproduce.py: S1 S5 S6 S7 S8,
    # gamma 0.1, body frame): the H36M setting of docs/results.md
    "repro": "h36m17_repro_sdm258.npz",
    # a quick dictionary: S1 only, gamma 0.01, 300 steps, principal-axes frame
    "quick": "h36m17_sdm258.npz",
    # "repro" with a start camera network (sdm_jax.finetune.fit_start's defaults, trained on
    # virtual views of S1 S5 S6 S7 S8): init="auto" is then the learned start
    "repro_start": "h36m17_repro_sdm258_start.npz",
}


def _repro_dictionary(path):
    import shutil

    from benchmarks import reproduce as rep
    s = rep.SETTINGS["h36m"]
    D, info, skeleton, desc = rep.training_set("h36m", SHARED / "data", s["train_every"], False)
    _, rec = rep.learn_or_load("h36m", D, info, skeleton, desc, method="sdm", K=s["K"],
                               Kv=s["K"], learn=dict(rep.LEARN, **s["learn"]),
                               cache=REPO / "benchmarks" / "cache")
    shutil.copyfile(rec["path"], path)


def prepare(steps: int = 300):
    """S9 2D/3D arrays and the two K=258 dictionaries, built once into CACHE."""
    CACHE.mkdir(parents=True, exist_ok=True)
    data, dpath = CACHE / "s9.npz", CACHE / DICTIONARIES["quick"]
    if not (CACHE / DICTIONARIES["repro"]).exists():
        _repro_dictionary(CACHE / DICTIONARIES["repro"])
    h = SHARED / "data" / "h36m"
    if not (CACHE / DICTIONARIES["repro_start"]).exists():
        from sdm_jax import Dictionary
        from sdm_jax.finetune import fit_start
        d, _ = fit_start(Dictionary.load(CACHE / DICTIONARIES["repro"]),
                         h / "positions_3d_10hz.npz", protocol="h36m")
        d.save(CACHE / DICTIONARIES["repro_start"])
    if not data.exists():
        from sdm_jax.data import h36m
        seqs = h36m.load_sequences(h / "positions_3d_10hz.npz", subjects=["S9"])
        cams = h36m.load_cameras(h / "cameras.h5")["S9"]
        pos = np.concatenate([s.positions for s in seqs])
        cam3d, pix = h36m.camera_views(pos, cams)
        np.savez(data, x2d=pix.reshape(-1, 2, 17).astype(np.float32),
                 gt=cam3d.reshape(-1, 3, 17).astype(np.float32))
    if not dpath.exists():
        from sdm_jax.data import h36m
        from sdm_jax.learn import learn_dictionary, prepare_training_poses
        tr = np.concatenate([s.positions for s in h36m.load_sequences(
            h / "positions_3d_10hz.npz", subjects=["S1"])])
        D, info = prepare_training_poses(tr)
        d, _ = learn_dictionary(D, K=258, steps=steps, progress=False, skeleton="h36m17",
                                metadata={"normalisation": info, "training_set": "H36M S1"})
        d.save(dpath)
    return data, dpath


def frames(n, seed=0):
    z = np.load(CACHE / "s9.npz")
    x, gt = z["x2d"], z["gt"]
    rng = np.random.default_rng(seed)
    idx = rng.permutation(len(x))
    if n > len(x):
        idx = np.concatenate([idx, rng.choice(len(x), n - len(x))])
    return x[idx[:n]], gt[idx[:n]]


def _pa_mm(pred, gt):
    from sdm_jax.metrics import pa_mpjpe
    out = []
    for i in range(0, len(pred), 20000):
        out.append(np.asarray(pa_mpjpe(pred[i:i + 20000], gt[i:i + 20000])))
    return float(np.mean(np.concatenate(out)) * 1000.0)


def _dictionary(name="repro"):
    from sdm_jax import Dictionary
    return Dictionary.load(CACHE / DICTIONARIES[name], dtype="float32")


def _kw(working_set=None, anderson=3, init="auto"):
    """lift's settings; ``working_set=None`` is lift's default lasso (2P + 8 atoms), 0 is FISTA
    on all K atoms; ``anderson=0`` is plain alternation. ``working_set=0, anderson=0`` is the
    algorithm the NumPy baselines implement. ``init="auto"`` is lift's default: the camera
    fitted to the dictionary's mean shape."""
    return {"alpha": ALPHA, "beta": BETA, "tol": TOL, "max_iter": MAX_ITER, "inner_max_iter": INNER,
            "dtype": "float32", "working_set": working_set, "anderson": anderson, "init": init,
            "bone_prior": None, "flip_average": False}


def _starts(Xn, d, init):
    """The NumPy baselines' start cameras ``(F, 2, 3)`` (``None``: identity) for lift's
    ``init``: the same mean-shape fit, so every implementation starts from the same point."""
    if init == "identity":
        return None
    from sdm_jax.lift import mean_shape, mean_shape_cameras
    return mean_shape_cameras(Xn, np.ones(Xn.shape[::2]), mean_shape(d), dtype=np.float32)


def _kkt(x, res, n=256):
    """Largest full-lasso optimality violation of the final codes over ``n`` frames, relative to
    alpha (``|g_k| <= alpha`` off the support, ``g_k = alpha sign(c_k)`` on it)."""
    import jax
    import jax.numpy as jnp

    from sdm_jax.solvers import alternating as alt
    from sdm_jax.solvers.sparse import lasso_kkt_violation
    d = _dictionary()
    Xn, _, _ = _normalised(x[:n])
    P = Xn.shape[2]
    atoms = alt.Atoms.build(jnp.asarray(d.Bu), jnp.asarray(d.Bv))
    C = jnp.eye(P) - 1.0 / P

    def one(X, R, cu):
        T = jnp.kron(R, C)                                  # vec(R Y C) = T vec(Y), row-major
        Au, Av = T @ atoms.Bu.T, T @ atoms.Bv.T
        M = BETA * jnp.linalg.inv(Av @ Av.T + BETA * jnp.eye(2 * P))
        return lasso_kkt_violation(Au, (X @ C).reshape(-1), cu, ALPHA, M) / ALPHA

    v = jax.jit(jax.vmap(one))(jnp.asarray(Xn, jnp.float32), jnp.asarray(res.rotation[:n]),
                               jnp.asarray(res.coef_sparse[:n]))
    return float(jnp.max(v)), float(jnp.median(v))


def _rotation_gradient(x, res, n=256):
    """Median and largest Riemannian gradient of the rotation cost at the final camera and
    codes over ``n`` frames, relative to the cost's scale ``tr(C)``: 0 at an exact rotation step."""
    import jax
    import jax.numpy as jnp

    from sdm_jax.solvers.rotation import moments, riemannian_gradient
    Xn, _, _ = _normalised(x[:n])
    Y = res.pose3d[:n] / res.scale[:n, None, None]

    def one(X, R, Y):
        C, N = moments(X, Y, None)
        return jnp.max(jnp.abs(riemannian_gradient(R, C, N))) / jnp.trace(C)

    g = jax.jit(jax.vmap(one))(jnp.asarray(Xn, jnp.float32), jnp.asarray(res.rotation[:n]),
                               jnp.asarray(Y, jnp.float32))
    return float(jnp.max(g)), float(jnp.median(g))


# -- cases (each runs in its own process) ---------------------------------------------------
def case_jax(n, repeats, batch_size, block, working_set=None, workers=1, anderson=3,
             threads=None, dictionary="repro", init="auto"):
    """``lift`` (``workers > 1``: ``lift_parallel``, one process per core; ``threads``: lift's
    scheduler threads, default one per core). The first call includes compilation; ``fps`` is
    from the repeats after it."""
    from sdm_jax import lift
    from sdm_jax.lift import lift_parallel
    d = _dictionary(dictionary)
    x, gt = frames(n)
    times = []
    res = None
    if workers > 1:
        # fresh worker processes compile again on every call unless they share a persistent
        # cache: with one, the first call compiles and fills it and the repeats measure solving
        import tempfile

        import jax
        jax.config.update("jax_compilation_cache_dir", tempfile.mkdtemp(prefix="sdm_tp_xla_"))
    for _ in range(repeats + 1):
        t = time.perf_counter()
        if workers > 1:
            res = lift_parallel(x, d, n_workers=workers, batch_size=batch_size, block=block,
                                **_kw(working_set, anderson, init))
        else:
            res = lift(x, d, batch_size=batch_size, block=block, threads=threads,
                       **_kw(working_set, anderson, init))
        times.append(time.perf_counter() - t)
    cold = times[0]
    warm = float(np.median(times[1:])) if repeats else times[0]
    marginal = None
    if workers > 1:
        # the same frames twice over: the extra time is solving only, without the workers'
        # start-up (interpreter, jax import, loading the cached programs), which a call pays once
        x2 = np.concatenate([x, x])
        t = time.perf_counter()
        lift_parallel(x2, d, n_workers=workers, batch_size=batch_size, block=block,
                      **_kw(working_set, anderson, init))
        t2 = time.perf_counter() - t
        marginal = {"seconds_2n": t2, "fps": n / max(t2 - warm, 1e-9),
                    "startup_s": max(2 * warm - t2, 0.0)}
    kkt_max, kkt_median = _kkt(x, res)
    rot_max, rot_median = _rotation_gradient(x, res)
    from sdm_jax.engine import default_threads
    return {"frames": n, "dictionary": dictionary, "init": init, "working_set": working_set,
            "anderson": anderson, "workers": workers,
            "threads": (threads or default_threads()) if workers == 1 else 1,
            "xla_flags": os.environ.get("XLA_FLAGS", ""), "fps": n / warm, "seconds": warm,
            "seconds_all": times, "compile_s": max(cold - warm, 0.0) if repeats else None,
            "marginal": marginal,
            "peak_rss_mb": _maxrss_mb(), "iterations_mean": float(res.iterations.mean()),
            "iterations_max": int(res.iterations.max()),
            "converged": float(res.converged.mean()),
            "objective_mean": float(res.objective.mean()), "pa_mpjpe_mm": _pa_mm(res.pose3d, gt),
            "kkt_max_rel": kkt_max, "kkt_median_rel": kkt_median,
            "rotation_grad_max_rel": rot_max, "rotation_grad_median_rel": rot_median}


def case_stream(n, chunk, batch_size, block, dictionary="repro", init="auto"):
    from sdm_jax.lift import lift_stream
    d = _dictionary(dictionary)
    x, gt = frames(n)
    chunks = (x[i:i + chunk] for i in range(0, n, chunk))
    its, objs, pa = [], [], []
    t = time.perf_counter()
    for i, r in enumerate(lift_stream(chunks, d, total=n, batch_size=batch_size, block=block,
                                      **_kw(init=init))):
        its.append(r.iterations)
        objs.append(r.objective)
        pa.append(_pa_mm(r.pose3d, gt[i * chunk:(i + 1) * chunk]) * len(r.iterations))
    sec = time.perf_counter() - t
    its = np.concatenate(its)
    return {"frames": n, "dictionary": dictionary, "init": init, "chunk": chunk, "fps": n / sec,
            "seconds": sec, "peak_rss_mb": _maxrss_mb(),
            "iterations_mean": float(its.mean()),
            "objective_mean": float(np.concatenate(objs).mean()),
            "pa_mpjpe_mm": float(np.sum(pa) / n), "note": "includes compile (first chunk)"}


def _normalised(x):
    from sdm_jax.lift import _normalise
    X = x.astype(np.float64)
    return _normalise(X, np.ones((X.shape[0], X.shape[2])))


def case_numpy_batch(n, dictionary="repro", init="auto"):
    from tests.reference import numpy_sdm as ref
    d = _dictionary(dictionary)
    x, gt = frames(n)
    Xn, _, s = _normalised(x)
    _starts(Xn[:8], d, init)  # compile the start fit outside the timing
    t = time.perf_counter()
    out = ref.solve_batch(Xn.astype(np.float32), np.asarray(d.Bu), np.asarray(d.Bv), ALPHA, BETA,
                          max_iter=MAX_ITER, tol=TOL, inner_iter=INNER, inner_tol=1e-6,
                          dtype=np.float32, R0=_starts(Xn, d, init))
    sec = time.perf_counter() - t
    pose = out["Y"] * s[:, None, None]
    return {"frames": n, "dictionary": dictionary, "init": init, "fps": n / sec, "seconds": sec,
            "peak_rss_mb": _maxrss_mb(),
            "iterations_mean": float(out["iterations"].mean()),
            "objective_mean": float(out["objective"].mean()), "pa_mpjpe_mm": _pa_mm(pose, gt)}


def case_numpy_frame(n, dictionary="repro", init="auto"):
    from tests.reference import numpy_sdm as ref
    d = _dictionary(dictionary)
    x, gt = frames(n)
    Xn, _, s = _normalised(x)
    Bu, Bv = np.asarray(d.Bu, np.float64), np.asarray(d.Bv, np.float64)
    _starts(Xn[:8], d, init)  # compile the start fit outside the timing
    t = time.perf_counter()
    R0 = _starts(Xn, d, init)
    outs = [ref.solve_frame(Xn[i], Bu, Bv, ALPHA, BETA, max_iter=MAX_ITER, tol=TOL,
                            rotation_starts="local", R0=None if R0 is None else R0[i])
            for i in range(n)]
    sec = time.perf_counter() - t
    pose = np.stack([o["Y"] for o in outs]) * s[:, None, None]
    return {"frames": n, "dictionary": dictionary, "init": init, "fps": n / sec, "seconds": sec,
            "peak_rss_mb": _maxrss_mb(),
            "iterations_mean": float(np.mean([o["iterations"] for o in outs])),
            "objective_mean": float(np.mean([o["objective"] for o in outs])),
            "pa_mpjpe_mm": _pa_mm(pose, gt)}


def _start_state(Xn, d, init, atoms):
    """lift's start for these frames as the scheduler's ``init`` triple, or ``None``."""
    R0 = _starts(Xn, d, init)
    if R0 is None:
        return None
    F = Xn.shape[0]
    return (R0.astype(np.float32), np.zeros((F, atoms.Bu.shape[0]), np.float32),
            np.zeros((F, atoms.Bv.shape[0]), np.float32))


def case_waste(n, batch_size, block, dictionary="repro", init="auto"):
    """Outer iterations executed by the scheduler and by vmap(while_loop), vs those needed."""
    import jax
    import jax.numpy as jnp

    from sdm_jax import engine
    from sdm_jax.lift import LiftOptions, solve_frames
    from sdm_jax.solvers import alternating as alt
    d = _dictionary(dictionary)
    x, _ = frames(n)
    Xn, _, _ = _normalised(x)
    Xn = Xn.astype(np.float32)
    atoms = alt.Atoms.build(jnp.asarray(d.Bu), jnp.asarray(d.Bv))
    cfg = alt.Config(max_iter=MAX_ITER, tol=TOL, inner_max_iter=INNER, inner_tol=1e-6)
    a, b = jnp.float32(ALPHA), jnp.float32(BETA)
    stats = {}
    w = np.ones((n, 17), np.float32)
    start = _start_state(Xn, d, init, atoms)
    block = LiftOptions(block=block).checked().block
    run = lambda: solve_frames(Xn, w, atoms, a, b, cfg, dtype=np.float32, batch_size=batch_size,
                               block=block, start=start, stats=stats, threads=1)
    run()
    t = time.perf_counter()
    st = run()
    t_sched = time.perf_counter() - t
    B = min(batch_size, 1024)
    R0 = np.broadcast_to(np.eye(2, 3, dtype=np.float32), (n, 2, 3)) if start is None else start[0]
    naive = jax.jit(jax.vmap(lambda X, R: alt.solve(X, None, atoms, a, b, cfg, alt.init(
        atoms, jnp.float32, cfg, R0=R))))
    jax.block_until_ready(naive(jnp.asarray(Xn[:B]), jnp.asarray(R0[:B])))
    t = time.perf_counter()
    for i in range(0, n, B):
        jax.block_until_ready(naive(jnp.asarray(Xn[i:i + B]), jnp.asarray(R0[i:i + B])))
    t_naive = time.perf_counter() - t
    need = int(st.iterations.sum())
    return {"frames": n, "dictionary": dictionary, "init": init, "needed": need,
            "scheduler_executed": stats["slot_iterations"],
            "naive_executed": engine.naive_slot_iterations(st.iterations, B), "naive_batch": B,
            "scheduler_s": t_sched, "naive_s": t_naive}


def case_flops(n, working_set=None, anderson=3, dictionary="repro", init="auto"):
    """Mean inner (FISTA) iterations per outer iteration and per frame (``State.fista``), and
    the matmul FLOPs per frame they imply."""
    import jax
    import jax.numpy as jnp

    from sdm_jax.solvers import alternating as alt
    d = _dictionary(dictionary)
    x, _ = frames(n)
    Xn, _, _ = _normalised(x)
    atoms = alt.Atoms.build(jnp.asarray(d.Bu), jnp.asarray(d.Bv))
    P = atoms.num_joints
    cfg = alt.Config(max_iter=MAX_ITER, tol=TOL, inner_max_iter=INNER, inner_tol=1e-6,
                     working_set=working_set, anderson=anderson)
    start = _start_state(Xn, d, init, atoms)
    R0 = np.broadcast_to(np.eye(2, 3, dtype=np.float32), (n, 2, 3)) if start is None else start[0]
    st = jax.jit(jax.vmap(lambda X, R: alt.solve(X, None, atoms, ALPHA, BETA, cfg, alt.init(
        atoms, jnp.float32, cfg, R0=R))))(jnp.asarray(Xn, jnp.float32),
                                                            jnp.asarray(R0))
    inner = st.fista
    outer, inner = np.asarray(st.iterations, float), np.asarray(inner, float)
    K, Kv = atoms.Bu.shape[0], atoms.Bv.shape[0]
    m, n3 = 2 * P, 3 * P
    w = alt.working_set_size(cfg, P)
    common = (2 * 4 * 9 * P * P                   # projected Gram of Bv
              + 2 * m ** 3                         # Gauss-Jordan inverse (metric)
              + 2 * (2 * K * n3) + 2 * m * m       # h = Au^T M b
              + 2 * (K * n3) + 2 * m * m           # the final Au cu and the ridge solve
              + 2 * Kv * n3                        # cv
              + 2 * ((K + Kv) * n3)                # Y for the rotation and the objective
              + 3 * cfg.n_newton * 600             # rotation: 3 starts x n_newton Newton steps
              + (1200 if anderson else 0))         # Anderson: 8 log maps, a 3 x 3 fit
    if w > 0:      # working set: one full gradient, the (w, w) Gram, FISTA on it
        per_fista = 2 * w * w + 8 * w
        per_outer = (common + 2 * (2 * K * n3) + 2 * m * m  # gradient at the warm start
                     + 2 * w * 6 * P                 # project the gathered atoms
                     + 2 * w * m * m + 2 * w * w * m  # M A_W^T and the Gram
                     + 2 * w ** 3)                   # one squaring in the lambda_max bound
    else:          # FISTA on all K atoms: two (K x 3P) products per iteration
        per_fista = 2 * (2 * K * n3) + 2 * m * m + 2 * 2 * 2 * 3 * P
        per_outer = (common + 2 * 4 * 9 * P * P     # projected Gram of Bu
                     + 2 * m ** 3                    # M @ Gu_t
                     + 2 * (2 * m ** 3))             # two squarings in the lambda_max bound
    flops = outer * per_outer + inner * per_fista
    return {"frames": n, "dictionary": dictionary, "init": init, "working_set": w,
            "anderson": anderson,
            "outer_mean": float(outer.mean()),
            "inner_per_frame_mean": float(inner.mean()),
            "inner_per_outer": float(inner.sum() / outer.sum()), "flops_per_fista_iter": per_fista,
            "flops_per_outer_fixed": per_outer, "flops_per_frame": float(flops.mean())}


def case_peak():
    import jax
    import jax.numpy as jnp
    n = 2048
    a = jnp.asarray(np.random.default_rng(0).standard_normal((n, n)), jnp.float32)
    f = jax.jit(lambda a, b: a @ b)
    f(a, a).block_until_ready()
    ts = []
    for _ in range(9):
        t = time.perf_counter()
        f(a, a).block_until_ready()
        ts.append(time.perf_counter() - t)
    return {"n": n, "gflops_median": 2 * n ** 3 / np.median(ts) / 1e9,
            "gflops_best": 2 * n ** 3 / min(ts) / 1e9}


CASES = {"jax": case_jax, "stream": case_stream, "numpy_batch": case_numpy_batch,
         "numpy_frame": case_numpy_frame, "waste": case_waste, "flops": case_flops,
         "peak": case_peak}


def _sub(name, timeout=None, single_eigen=False, **kw):
    """One case in a fresh interpreter. ``single_eigen``: with
    ``--xla_cpu_multi_thread_eigen=false`` (no measurable effect with lift's threads here)."""
    cmd = [sys.executable, __file__, "--case", name, "--args", json.dumps(kw)]
    env = dict(os.environ, SDM_XLA_SINGLE_EIGEN="1") if single_eigen else None
    print("  $", "SDM_XLA_SINGLE_EIGEN=1" if single_eigen else "", " ".join(cmd[1:]), flush=True)
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, cwd=REPO, env=env,
                       check=False)
    if p.returncode:
        print(p.stderr[-3000:], file=sys.stderr)
        return {"error": p.stderr[-500:]}
    out = json.loads(p.stdout.strip().splitlines()[-1])
    print("   ", out, flush=True)
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--case", choices=sorted(CASES))
    ap.add_argument("--args", default="{}")
    ap.add_argument("--with-100k", action="store_true")
    ap.add_argument("--sizes", type=int, nargs="*", default=[1000, 10000])
    ap.add_argument("--batch-size", type=int, default=1024)
    ap.add_argument("--block", type=int, default=None,
                    help="outer iterations between refills (default: lift's, LiftOptions)")
    ap.add_argument("--numpy-batch-frames", type=int, default=1000)
    ap.add_argument("--numpy-frame-frames", type=int, default=20)
    ap.add_argument("--stream-frames", type=int, default=0,
                    help="also stream this many frames in chunks (--with-100k sets 100000)")
    ap.add_argument("--chunk", type=int, default=10_000)
    ap.add_argument("--waste-frames", type=int, default=1000)
    ap.add_argument("--flops-frames", type=int, default=256)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--workers", type=int, default=2,
                    help="also run the largest size with lift_parallel on this many processes")
    ap.add_argument("--dictionary", choices=sorted(DICTIONARIES), default="repro",
                    help="repro: the reproduction's H36M dictionary (default); quick: a dictionary "
                         "learned on S1 only (gamma 0.01); repro_start: repro with a start "
                         "camera network (init auto = learned)")
    ap.add_argument("--init", choices=("auto", "identity"), default="auto",
                    help="lift's start for every case (auto: lift's default, the mean-shape "
                         "camera); the largest size is also run with the other dictionary and "
                         "start")
    ap.add_argument("--out", default=str(REPO / "benchmarks" / "results" / "throughput.json"))
    a = ap.parse_args(argv)
    if a.case:
        if os.environ.get("SDM_XLA_SINGLE_EIGEN"):  # the single_eigen case (set before jax runs)
            os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " "
                                       "--xla_cpu_multi_thread_eigen=false").strip()
        print(json.dumps(CASES[a.case](**json.loads(a.args))))
        return
    prepare()
    bs, blk = a.batch_size, a.block
    on = {"dictionary": a.dictionary, "init": a.init}
    res = {"machine": {"platform": platform.platform(), "processor": platform.processor(),
                       "cpus": os.cpu_count(), "python": sys.version.split()[0]},
           "setting": dict(K=258, Kv=258, P=17, dtype="float32", alpha=ALPHA, beta=BETA,
                           tol=TOL, max_iter=MAX_ITER, inner_max_iter=INNER, batch_size=bs,
                           block=blk, data="H36M S9 GT 2D, 4 cameras, 10 Hz", **on)}
    import jax
    res["machine"]["jax"] = jax.__version__
    res["peak"] = _sub("peak")  # XLA's own threading: both cores
    res["jax"] = {str(n): _sub("jax", n=n, repeats=a.repeats if n <= 1000 else 1, batch_size=bs,
                               block=blk, **on) for n in a.sizes}
    big = a.sizes[-1:]
    # the other start and the other dictionary at the largest size
    other_init = "identity" if a.init == "auto" else "auto"
    res["jax_other_init"] = {str(n): _sub("jax", n=n, repeats=1, batch_size=bs, block=blk,
                                          dictionary=a.dictionary, init=other_init) for n in big}
    res["jax_other_dictionary"] = {
        f"{n}/{init}": _sub("jax", n=n, repeats=1, batch_size=bs, block=blk, init=init,
                            dictionary=next(k for k in DICTIONARIES if k != a.dictionary))
        for n in big for init in ("auto", "identity")}
    # one scheduler thread (one core's worth), and the threads with single-threaded Eigen
    res["jax_one_thread"] = {str(n): _sub("jax", n=n, repeats=1, batch_size=bs, block=blk,
                                          threads=1, **on) for n in big}
    res["jax_single_eigen"] = {str(n): _sub("jax", n=n, repeats=1, batch_size=bs, block=blk,
                                            single_eigen=True, **on) for n in big}
    # plain alternation (no Anderson mixing), and the NumPy baselines' algorithm: that and
    # FISTA on all K atoms
    res["jax_plain"] = {str(n): _sub("jax", n=n, repeats=a.repeats, batch_size=bs, block=blk,
                                     anderson=0, **on) for n in a.sizes[:1]}
    res["jax_full_fista"] = {str(n): _sub("jax", n=n, repeats=a.repeats, batch_size=bs, block=blk,
                                          working_set=0, anderson=0, **on) for n in a.sizes[:1]}
    if a.workers > 1:
        res["jax_parallel"] = {str(n): _sub("jax", n=n, repeats=1, batch_size=bs, block=blk,
                                            workers=a.workers, **on) for n in big}
    n_stream = 100_000 if a.with_100k else a.stream_frames
    if n_stream:
        res["stream"] = _sub("stream", n=n_stream, chunk=a.chunk, batch_size=bs, block=blk, **on)
    res["numpy_batch"] = _sub("numpy_batch", n=a.numpy_batch_frames, **on)
    res["numpy_frame"] = _sub("numpy_frame", n=a.numpy_frame_frames, **on)
    res["waste"] = _sub("waste", n=a.waste_frames, batch_size=bs, block=blk, **on)
    res["flops"] = _sub("flops", n=a.flops_frames, **on)
    res["flops_plain"] = _sub("flops", n=a.flops_frames, anderson=0, **on)
    res["flops_full_fista"] = _sub("flops", n=a.flops_frames, working_set=0, anderson=0, **on)
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(res, indent=1))
    print("wrote", a.out)


if __name__ == "__main__":
    main()
