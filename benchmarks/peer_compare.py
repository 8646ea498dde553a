"""Benchmark: our convex relaxation (and SR, if available) against the MonoCap Octave peer run.

    python benchmarks/peer_compare.py [--shared ../shared] [--reps 2] [--dtypes float64 float32]

Inputs are the peer's own (``shared/peers/monocap_h36m_s9``: 300 Human3.6M S9 frames, camera 1,
ground-truth 2D divided by the per-frame scale, joints in the dictionary's order) and its
dictionary (``monocap_poseDict_all_K128.npz``, ``B`` in dictionary order). For each ``lam`` in
(1, 0.5) we run :func:`sdm_jax.solvers.convex.convex_relaxation` on all frames at once
(``jit(vmap)``) and report, in mm:

* PA-MPJPE of our 3D output against the ground truth: ``S3`` (the peer's construction
  ``sum_i ||M_i|| Q_i B_i``, per-atom rotations) and ``shared`` (``rotation @ Y``, one camera);
* the same for the peer's ``S``;
* ours vs peer: both Procrustes-aligned to the ground truth, then the mean joint distance;
* speed: our batched wall time per frame (compile excluded, best of ``--reps``) against the
  peer's mean ``time_s`` (single-threaded Octave, indicative only: see the peer README).

If ``sdm_jax.lift`` exists, the alternating SR solver (``method="sr"``) is compared with the
peer's ``altern`` output in the same way, and, if ``lift`` accepts ``init="convex"``, with its
``convex+refine`` output. Writes ``benchmarks/results/peer_compare.json`` and prints Markdown.
Only aggregate numbers are written; no Human3.6M data leaves ``shared/``.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import jax

jax.config.update("jax_enable_x64", True)  # a script, not a test module: float64 like the peer

import jax.numpy as jnp

from sdm_jax.solvers.convex import convex_relaxation

RESULTS = REPO / "benchmarks" / "results" / "peer_compare.json"


def _shared(arg):
    for cand in ([Path(arg)] if arg else []) + (
            [Path(os.environ["SDM_SHARED"])] if os.environ.get("SDM_SHARED") else []) + [
            REPO.parent / "shared"]:
        if (cand / "peers" / "monocap_h36m_s9" / "inputs.npz").is_file():
            return cand
    return None


def pa_align(pred, gt):
    """(F, 3, P) similarity Procrustes of pred onto gt, reflection corrected (NumPy float64)."""
    mp, mg = pred.mean(2, keepdims=True), gt.mean(2, keepdims=True)
    X, Y = pred - mp, gt - mg
    U, S, Vt = np.linalg.svd(Y @ X.transpose(0, 2, 1))
    d = np.sign(np.linalg.det(U @ Vt))
    D = np.stack([np.ones_like(d), np.ones_like(d), d], axis=1)
    R = (U * D[:, None, :]) @ Vt
    s = np.sum(S * D, axis=1) / np.sum(X * X, axis=(1, 2))
    return s[:, None, None] * (R @ X) + mg


def pa_mpjpe(pred, gt):
    return np.linalg.norm(pa_align(pred, gt) - gt, axis=1).mean(axis=1)


def between(a, b, gt):
    """Mean joint distance (mm) between a and b after aligning each to the ground truth."""
    return np.linalg.norm(pa_align(a, gt) - pa_align(b, gt), axis=1).mean(axis=1)


def timed(fn, reps):
    out = jax.block_until_ready(fn())  # compile + warm-up
    best = np.inf
    for _ in range(reps):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn())
        best = min(best, time.perf_counter() - t0)
    return out, best


def run_convex(W, B, lam, dtype, reps):
    Wd, Bd = jnp.asarray(W, dtype), jnp.asarray(B, dtype)
    f = jax.jit(jax.vmap(lambda x: convex_relaxation(x, Bd, lam)))
    out, t = timed(lambda: f(Wd), reps)
    return jax.tree.map(np.asarray, out), t


def row(name, ours, peer, gt, t_ours, t_peer, extra=None):
    r = {"run": name,
         "pa_mpjpe_ours_mm": float(pa_mpjpe(ours, gt).mean()),
         "pa_mpjpe_peer_mm": float(pa_mpjpe(peer, gt).mean()),
         "ours_vs_peer_mm_mean": float(between(ours, peer, gt).mean()),
         "ours_vs_peer_mm_median": float(np.median(between(ours, peer, gt))),
         "ours_vs_peer_mm_max": float(between(ours, peer, gt).max()),
         "ours_s_per_frame": t_ours, "peer_s_per_frame": t_peer,
         "ours_frames_per_s": 1.0 / t_ours, "speed_ratio_peer_over_ours": t_peer / t_ours}
    r.update(extra or {})
    return r


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--shared", default=None)
    ap.add_argument("--reps", type=int, default=2)
    ap.add_argument("--dtypes", nargs="+", default=["float64", "float32"])
    ap.add_argument("--out", default=str(RESULTS))
    ap.add_argument("--no-lift", action="store_true", help="convex only (skip the SR comparison)")
    args = ap.parse_args(argv)
    shared = _shared(args.shared)
    if shared is None:
        print("peer data not found (../shared/peers/monocap_h36m_s9); nothing to compare")
        return 1
    peer = shared / "peers"
    with np.load(peer / "monocap_poseDict_all_K128.npz", allow_pickle=False) as d:
        B = d["B"]
    with np.load(peer / "monocap_h36m_s9" / "inputs.npz", allow_pickle=False) as f:
        W, perm, gt = f["W_normalised_dict_order"], f["perm_std_to_dict"], f["X3d_cam_m"] * 1e3
    F = W.shape[0]

    def load(name):
        p = peer / "monocap_h36m_s9" / f"{name}.npz"
        with np.load(p, allow_pickle=False) as f:
            return {k: f[k] for k in f.files}

    rows, notes = [], []
    for lam, suffix in ((1.0, ""), (0.5, "_lam0.5")):
        pc = load(f"outputs_convex{suffix}")
        t_peer = float(pc["time_s"].mean())
        for dt in args.dtypes:
            out, t = run_convex(W, B, lam, jnp.dtype(dt), args.reps)
            S3 = out.S3[:, :, perm].astype(np.float64)  # perm is its own inverse
            shared_rot = np.einsum("fij,fjp->fip", out.rotation, out.Y)[:, :, perm].astype(
                np.float64)
            extra = {
                "lam": lam, "dtype": dt, "frames": F,
                "pa_mpjpe_ours_shared_rotation_mm": float(pa_mpjpe(shared_rot, gt).mean()),
                "iterations_mean": float(out.iterations.mean()),
                "iterations_max": int(out.iterations.max()),
                "converged_fraction": float(out.converged.mean()),
                "objective_rel_diff_median": float(np.median(
                    (out.objective - pc["objective"]) / pc["objective"])),
                "nonzero_atoms_ours": float((out.coef > 1e-6 * out.coef.max(axis=1,
                                                                         keepdims=True)).sum(1).mean()),
                "nonzero_atoms_peer": float((pc["C"] != 0).sum(1).mean()),
                "rotation_angle_to_peer_deg_median": float(np.median(np.degrees(np.arccos(np.clip(
                    (np.einsum("fij,fij->f", out.rotation, pc["R"]) - 1) / 2, -1, 1))))),
            }
            rows.append(row(f"convex lam={lam:g} ({dt})", S3, pc["S"], gt, t / F, t_peer, extra))
            print(f"done convex lam={lam} {dt}: {t / F * 1e3:.2f} ms/frame", flush=True)

    try:
        if args.no_lift:
            raise ImportError
        import importlib

        lift_mod = importlib.import_module("sdm_jax.lift")
        from sdm_jax.dictionary import Dictionary
    except ImportError:
        notes.append("SR/altern comparison skipped (--no-lift, or sdm_jax.lift does not exist)")
        lift_mod = None
    if lift_mod is not None:
        dic = Dictionary.from_arrays(B, skeleton="monocap_dict17", dtype=jnp.float64)
        for lam, suffix in ((1.0, ""), (0.5, "_lam0.5")):
            runs = [("altern", "identity", "ls"), ("altern", "identity", "exact")]
            if "convex" in getattr(lift_mod, "INITS", ()):
                runs += [("convex+refine", "convex", "ls"), ("convex+refine", "convex", "exact")]
            else:
                if lam == 1.0:
                    notes.append("lift has no init='convex' yet: convex+refine not compared")
            for peer_name, init, rot in runs:
                pa = load(f"outputs_{peer_name}{suffix}")
                # The peer's altern tolerance is 1e-4 (relative objective change); likewise here.
                fn = functools.partial(lift_mod.lift, W, dic, alpha=lam, method="sr", init=init,
                                       rotation=rot, tol=1e-4, dtype=jnp.float64)
                t0 = time.perf_counter()
                res = fn()
                t_first = time.perf_counter() - t0
                t0 = time.perf_counter()
                res = fn()
                t = time.perf_counter() - t0
                pose = np.asarray(res.pose3d_camera)[:, :, perm].astype(np.float64)
                extra = {"lam": lam, "dtype": "float64", "frames": F, "init": init,
                         "rotation": rot, "first_call_s": t_first,
                         "objective_ours_median": float(np.median(res.objective)),
                         "objective_peer_median": float(np.median(pa["objective"]))}
                rows.append(row(f"sr lift init={init} rotation={rot} vs peer {peer_name} "
                                f"lam={lam:g}", pose, pa["S"], gt, t / F,
                                float(pa["time_s"].mean()), extra))
                print(f"done {rows[-1]['run']}", flush=True)

    result = {"device": str(jax.devices()[0]), "platform": platform.platform(),
              "cpu_count": os.cpu_count(), "jax": jax.__version__,
              "peer": "MonoCap ssr2D3D_wrapper in GNU Octave 7.3, single thread (peer README)",
              "notes": notes, "rows": rows}
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")

    print(f"\nDevice: {result['device']}; {F} H36M S9 frames; PA-MPJPE in mm\n")
    print("| run | ours vs GT | peer vs GT | ours vs peer (mean / max) | ours ms/frame | "
          "peer ms/frame | speed ratio |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['run']} | {r['pa_mpjpe_ours_mm']:.2f} | {r['pa_mpjpe_peer_mm']:.2f} | "
              f"{r['ours_vs_peer_mm_mean']:.2f} / {r['ours_vs_peer_mm_max']:.2f} | "
              f"{r['ours_s_per_frame'] * 1e3:.2f} | {r['peer_s_per_frame'] * 1e3:.0f} | "
              f"{r['speed_ratio_peer_over_ours']:.0f}x |")
    for n in notes:
        print(f"\nNote: {n}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
