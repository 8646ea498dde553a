"""Benchmark: learn K = 258 on all Human3.6M training poses (S1 S5 S6 S7 S8, 10 Hz, h36m17).

    python benchmarks/learn_bench.py [--steps 1500] [--batch-size 512] [--methods sdm sr]

Measures learning time and peak RSS (``resource.getrusage`` maxrss, whole process), and the
held-out S9 reconstruction error of the learned dictionaries against PCA of the same training
poses. Writes ``benchmarks/results/learn_bench.json``. The learned H36M dictionaries go to
``/tmp/sdm_bench`` only: Human3.6M-derived files must never be committed.

Errors are in the prepared frame (centred, unit RMS, rotation-aligned to the training mean
shape) and, multiplied back by each pose's own scale, in mm: ``rms`` (per coordinate) and
``mpjpe`` (mean per-joint Euclidean distance, after the Procrustes alignment).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from sdm_jax.learn import align_to_reference, encode, learn_dictionary, prepare_training_poses
from sdm_jax.recipes import load_training_poses


def _maxrss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # kB on Linux


def _errors(resid, scales):
    """``(N, 3, P)`` residuals in prepared units, ``(N,)`` input scales (m) -> summary dict."""
    rms = np.sqrt(np.mean(resid.reshape(len(resid), -1) ** 2, axis=1))
    mpjpe = np.mean(np.linalg.norm(resid, axis=1), axis=1) * scales * 1000.0
    return {"rms": float(rms.mean()), "rms_mm": float(np.mean(rms * scales) * 1000.0),
            "mpjpe_mm": float(mpjpe.mean()), "mpjpe_mm_median": float(np.median(mpjpe))}


def _pca_errors(D, Dte, scales, ks):
    X = D.reshape(len(D), -1).astype(np.float64)
    mu = X.mean(axis=0)
    _, _, Vt = np.linalg.svd(X - mu, full_matrices=False)
    T = Dte.reshape(len(Dte), -1).astype(np.float64)
    out = {}
    for k in ks:
        V = Vt[:k].T
        R = (T - mu) - (T - mu) @ V @ V.T
        out[int(k)] = _errors(R.reshape(Dte.shape), scales)
    return out


def _lift_probe(dicts, test_world, cameras_path, n_frames, alpha, beta):
    """PA-MPJPE (mm) of lifting ``n_frames`` evenly spaced S9 frames seen by camera 1 (px)."""
    from sdm_jax.data import h36m
    from sdm_jax.lift import lift
    from sdm_jax.metrics import pa_mpjpe

    sel = np.linspace(0, len(test_world) - 1, n_frames).round().astype(int)
    cam = h36m.load_cameras(cameras_path)["S9"][:1]
    cam3d, pix = h36m.camera_views(test_world[sel], cam)
    out = {"frames": int(n_frames), "camera": "S9 camera 1, perspective pixels, no distortion",
           "alpha": alpha, "beta": beta}
    for name, (dic, method) in dicts.items():
        t = time.perf_counter()
        res = lift(pix[0], dic, alpha=alpha, beta=beta, method=method, max_iter=300,
                   bone_prior=None, flip_average=False)
        err = np.asarray(pa_mpjpe(np.asarray(res.pose3d_camera, np.float64),
                                  cam3d[0].astype(np.float64))) * 1000.0
        out[name] = {"pa_mpjpe_mm": float(err.mean()), "pa_mpjpe_mm_median": float(np.median(err)),
                     "atoms": dic.K + dic.Kv, "lift_s": time.perf_counter() - t,
                     "converged": float(np.mean(res.converged))}
        print("lift", name, json.dumps(out[name]), flush=True)
    return out


def main(argv=None) -> int:
    shared = Path(os.environ.get("SDM_SHARED", REPO.parent / "shared"))
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(shared / "data/h36m/positions_3d_10hz.npz"))
    ap.add_argument("--K", type=int, default=258)
    ap.add_argument("--steps", type=int, default=1500)
    ap.add_argument("--batch-size", type=int, default=512)
    ap.add_argument("--methods", nargs="+", default=["sdm", "sr"])
    ap.add_argument("--gamma", type=float, default=0.01)
    ap.add_argument("--eta", type=float, default=1.0)
    ap.add_argument("--out", default=str(REPO / "benchmarks/results/learn_bench.json"))
    ap.add_argument("--dict-dir", default="/tmp/sdm_bench")
    ap.add_argument("--lift-frames", type=int, default=100,
                    help="S9 frames lifted from camera-1 pixels for PA-MPJPE (0: skip)")
    ap.add_argument("--lift-only", action="store_true",
                    help="reuse the dictionaries in --dict-dir and the JSON in --out; only add "
                         "the lifting probe")
    args = ap.parse_args(argv)
    if not Path(args.data).is_file():
        print(f"skipped: {args.data} not found")
        return 0

    t = time.perf_counter()
    poses, skel, desc = load_training_poses("h36m", args.data)
    test, _, _ = load_training_poses("h36m", args.data, subjects=["S9"])
    D, info = prepare_training_poses(poses, skeleton=skel)
    Dte = np.asarray(align_to_reference(test, info["mean_shape"]))
    c = test - test.mean(axis=2, keepdims=True)
    scales = np.sqrt(np.mean(c ** 2, axis=(1, 2)))
    prep_s = time.perf_counter() - t
    D = np.asarray(D)
    print(f"{desc}; S9 {len(test)} poses; prepared in {prep_s:.1f} s", flush=True)
    cams = Path(args.data).with_name("cameras.h5")
    if args.lift_only:
        from sdm_jax.dictionary import Dictionary
        res = json.loads(Path(args.out).read_text())
        dicts = {}
        for f in sorted(Path(args.dict_dir).glob("h36m17_*.npz")):
            dic = Dictionary.load(f)
            dicts[f.stem] = (dic, dic.method)
            if dic.method == "sdm":
                dicts[f.stem + "_Bu_only_as_sr"] = (dic, "sr")
        res["lift_S9"] = _lift_probe(dicts, test, cams, args.lift_frames, args.gamma, args.eta)
        Path(args.out).write_text(json.dumps(res, indent=1))
        return 0

    res = {"machine": f"{platform.node()} {platform.processor() or platform.machine()}, "
                      f"{os.cpu_count()} CPUs",
           "training_set": desc, "num_train": len(D), "num_test_S9": len(test),
           "prepare_s": prep_s, "K": args.K, "gamma": args.gamma, "eta": args.eta,
           "steps": args.steps, "batch_size": args.batch_size, "dictionaries": {}}
    Path(args.dict_dir).mkdir(parents=True, exist_ok=True)
    nnz = {}
    for method in args.methods:
        t = time.perf_counter()
        dic, hist = learn_dictionary(D, K=args.K, method=method, gamma=args.gamma, eta=args.eta,
                                     steps=args.steps, batch_size=args.batch_size, seed=0,
                                     skeleton=skel, progress=False,
                                     metadata={"normalisation": info, "training_set": desc})
        wall = time.perf_counter() - t
        dic.save(Path(args.dict_dir) / f"h36m17_{method}_K{args.K}.npz")
        t = time.perf_counter()
        cu, _cv, r = encode(dic, Dte, args.gamma, args.eta, max_iter=300, tol=1e-5)
        enc_s = time.perf_counter() - t
        nnz[method] = float(np.mean(np.sum(cu != 0, axis=1)))
        obj = hist["objective"]
        entry = {"learn_wall_s": wall, "learn_loop_s": hist["time_s"],
                 "peak_rss_mb_after": _maxrss_mb(), "atoms": dic.K + dic.Kv,
                 "objective_curve": {"steps": hist["step"], "objective": obj},
                 "objective_first_last": [obj[0], hist["final_objective"]],
                 "final_kkt": hist["final_kkt"], "train_nnz_mean": hist["nnz_mean"],
                 "S9_nnz_mean": nnz[method], "S9_encode_s": enc_s,
                 "S9": _errors(r, scales)}
        res["dictionaries"][method] = entry
        print(method, json.dumps({k: v for k, v in entry.items() if k != "objective_curve"}),
              flush=True)
    ks = sorted({1, 2, 5, 10, 15, 20, 25, 30, 40, D.shape[1] * D.shape[2] // 3 * 3,
                 *[round(v) for v in nnz.values()]} & set(range(1, 3 * D.shape[2] + 1)))
    res["pca_S9"] = _pca_errors(D, Dte, scales, ks)
    res["note"] = ("PCA with K = 258 components does not exist: poses have 3P = 51 "
                   "dimensions, so PCA with min(K, 51) = 51 components is exact. Compare the "
                   "dictionaries with PCA at their mean number of active sparse atoms instead.")
    if args.lift_frames:
        dicts = {}
        for f in sorted(Path(args.dict_dir).glob(f"h36m17_*_K{args.K}.npz")):
            from sdm_jax.dictionary import Dictionary
            dic = Dictionary.load(f)
            dicts[f.stem] = (dic, dic.method)
        res["lift_S9"] = _lift_probe(dicts, test, cams, args.lift_frames, 0.1, args.eta)
    res["peak_rss_mb"] = _maxrss_mb()
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(res, indent=1))
    print("PCA", json.dumps({k: round(v["mpjpe_mm"], 2) for k, v in res["pca_S9"].items()}))
    print(f"wrote {args.out}; peak RSS {res['peak_rss_mb']:.0f} MB")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
