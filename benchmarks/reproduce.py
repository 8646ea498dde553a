"""Reproduce the paper's Section 5 (Tables 1-4, Figs. 3-5) on the real data in ``../shared/data``.

    python -m benchmarks.reproduce --protocol h36m|humaneva|cmu|all --data-root ../shared/data \
        --out benchmarks/results/ [--quick]

Per protocol it

1. learns (or reuses from ``--cache``, keyed by a hash of the prepared training set and the
   learning settings) three dictionaries on the protocol's training split: SDM (K sparse + K
   dense atoms), SR with K atoms and SR with 2K atoms (the SDM's atom budget), each rotated into
   the canonical body frame (x = subject's left, y = down, z = back, ``vertical_axis = 1``) so the
   identity camera sees an upright body facing it;
2. builds the test set with :mod:`sdm_jax.protocols` (subsampled: see ``--stride``,
   ``--max-frames``, ``--views``) and a validation set of training-split frames;
3. tunes (alpha, beta) of the SDM and alpha of SR / lambda of the convex relaxation on the
   validation set (a small grid), because our normalisation differs from the paper's and its
   values need not transfer;
4. runs every method with the paper's hyperparameters and with the tuned ones: SR (K), SR (2K),
   PMP (Ramakrishna et al.), convex relaxation (Zhou et al.), SDM identity init ("Ours"), SDM +
   convex init ("Ours+refined"), SDM multistart (4 yaw starts), plus two diagnostics (SDM from
   the ground-truth camera; the dictionary's 3D reconstruction error of the test poses);
5. beyond the paper, Human3.6M only (skip with ``--no-finetune``): fine-tunes the SDM dictionary
   through the solver (Adam on PA-MPJPE through the implicit layer, ``FINETUNE``; cached like the
   dictionaries) and lifts the test set again (mean-shape start, multistart, refined, true
   camera), beside the paper's rows;
6. Fig. 3 (alpha / beta sensitivity, SDM identity init, the paper's ranges, on validation
   frames), and for CMU Fig. 4c (error vs Gaussian 2D noise);
7. writes ``reproduce_<protocol>.json`` (everything, with machine, commands and wall times),
   ``reproduce_<protocol>.md`` (our numbers beside the paper's) and PNG plots
   (``reproduce_<protocol>.png``: sensitivity, CDF, per action/motion, noise;
   ``reproduce_<protocol>_fig5.png``: 2D inputs and 3D estimates in two novel views).

Learned Human3.6M / HumanEva dictionaries are licence-restricted: they stay in the git-ignored
cache folder and must never be committed.
"""

from __future__ import annotations

import argparse
import datetime
import functools
import hashlib
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from sdm_jax.recipes import LEARN_DEFAULTS, LEARN_RECIPES, learn_overrides

PROTOCOL_NAMES = ("h36m", "humaneva", "cmu")

# The paper's hyperparameters (alpha, beta, K; gamma = 0.01, eta = 1 for learning), its Fig. 3
# ranges, and default subsampling that keeps the whole run well under an hour on 2 cores.
SETTINGS = {
    "h36m": {"alpha": 0.4, "beta": 20.0, "K": LEARN_RECIPES["h36m"]["K"],
             "train_file": "h36m/positions_3d_10hz.npz",
             "train_every": 1, "sens_beta": 18.0, "sens_alpha": 0.15,
             # 2,000 frames: the standard error of a 500-frame mean (~0.9 mm) was as large as
             # the gaps to the paper being judged; HumanEva and CMU keep 500
             "test": {"stride": 1, "max_frames": 2000, "views": None},
             "val_subjects": ["S8"],
             # gamma 0.1 (not the paper's 0.01) and Adam peak 3e-3: with unit-RMS poses and
             # unit-norm atoms, gamma 0.01 gives ~32-100 active atoms per pose and a 2 mm 3D fit,
             # a model so expressive that the 2D lifting is ambiguous; gamma 0.1 gives ~4 (SDM)
             # and lifts better on S8 validation and S9 (benchmarks/results/h36m_gap.md).
             "learn": learn_overrides("h36m"),
             "tune_grid": {"alpha": (0.03, 0.1), "beta": (1.0, 3.0, 10.0),
                           "sr_alpha": (0.03, 0.1, 0.3), "convex_lam": (0.03, 0.1, 0.3)}},
    "humaneva": {"alpha": 0.1, "beta": 10.0, "K": LEARN_RECIPES["humaneva"]["K"],
                 "train_file": "humaneva/data_3d_humaneva15.npz", "train_every": 1,
                 "sens_beta": 10.0, "sens_alpha": 0.1,
                 "test": {"stride": 1, "max_frames": 500, "views": None},
                 "val_subjects": ["Train/S1", "Train/S2", "Train/S3"]},
    "cmu": {"alpha": 1.5, "beta": 20.0, "K": LEARN_RECIPES["cmu"]["K"],
            "train_file": "cmu/positions_3d.npz",
            "train_every": 4, "sens_beta": 8.0, "sens_alpha": 1.0,
            "test": {"stride": 1, "max_frames": 500, "views": None},
            "val_subjects": ["train"]},
}
LEARN = dict(LEARN_DEFAULTS)   # the learning recipes live in sdm_jax.recipes (sdm learn's defaults)
# Sized for a 2-core CPU (the solver runs ~10 frames/s for H36M's 516 atoms there).
TUNE_GRID = {"alpha": (0.03, 0.1), "beta": (1.0, 3.0), "sr_alpha": (0.03, 0.1),
             "convex_lam": (0.1, 0.3)}
SENS_ALPHAS = (0.0, 0.5, 1.5, 5.0)
SENS_BETAS = (0.01, 5.0, 20.0)        # 0.01 stands in for the range's 0 (beta = 0 leaves the
NOISE_STD_MM = (0.0, 20.0, 40.0)      # dense codes unregularised)
MAX_ITER = 300                        # outer iterations (tol 1e-6); the converged share is reported
N_STARTS = 4                          # multistart yaw starts (90 degrees apart)

# The paper's numbers (mm). Table 1 = N-MPJPE of the camera-frame pose, Table 2 = PA-MPJPE.
PAPER = {
    "h36m": {"metric_rows": {"n_mpjpe_mm": {"Ours": 99.5, "Ours+refined": 87.1},
                             "pa_mpjpe_mm": {"Ours": 47.7, "Ours+refined": 43.6}},
             "note": "Tables 1 / 2, average over the 15 actions, S9"},
    "humaneva": {"metric_rows": {"pa_mpjpe_mm": {"Ours": 32.7, "Ours+refined": 30.6}},
                 "note": ("Table 3, Walking / Jogging, Validate S1-S3, C1. We read '32.7 / 30.6' "
                          "as the Ours / Ours+refined averages over both actions (the pattern of "
                          "the other tables: refined < Ours); the per-action columns are in the "
                          "JSON, so the other reading (Walking / Jogging of Ours) can be checked.")},
    "cmu": {"metric_rows": {"pa_mpjpe_mm": {"Ours": 47.3, "Ours+refined": 45.1,
                                            "Zhou (convex)": 52.9, "Ramakrishna (PMP)": 57.8}},
            "note": "Table 4 / Fig. 4a average over joints and motions"},
}
ROWS = ("SR (K)", "SR (2K)", "Ramakrishna (PMP)", "Zhou (convex)", "Ours", "Ours+refined",
        "Ours multistart", "SR (2K) multistart")


def _log(msg: str) -> None:
    print(f"[reproduce {time.strftime('%H:%M:%S')}] {msg}", flush=True)


# -- dictionaries -------------------------------------------------------------------------------
def canonical_frame(dic):
    """``dic`` rotated into the body frame (x left, y down, z back), ``vertical_axis = 1``.

    Returns the dictionary unchanged when its metadata already says ``vertical_axis`` (the learn
    code now does this itself); otherwise uses its stored ``normalisation.mean_shape``.
    """
    from sdm_jax.camera import body_frame
    from sdm_jax.skeletons import get_skeleton

    if "vertical_axis" in dic.metadata:
        return dic
    mean = np.asarray(dic.metadata["normalisation"]["mean_shape"], np.float64)
    Q = body_frame(mean, get_skeleton(dic.skeleton).keys)
    return dic.rotated(Q).with_metadata(vertical_axis=1,
                                        body_frame_rotation=np.round(Q, 8).tolist())


def _cache_key(D, settings: dict) -> str:
    h = hashlib.sha256(np.ascontiguousarray(D, np.float32).tobytes())
    h.update(json.dumps(settings, sort_keys=True).encode())
    return h.hexdigest()[:16]


def training_set(protocol: str, data_root: Path, every: int, allow_pickle: bool):
    """Prepared training poses ``(N, 3, P)``, their info, skeleton name and description."""
    from sdm_jax.learn import prepare_training_poses
    from sdm_jax.recipes import load_training_poses

    s = SETTINGS[protocol]
    poses, skeleton, desc = load_training_poses(protocol, data_root / s["train_file"],
                                                every=every, allow_pickle=allow_pickle)
    D, info = prepare_training_poses(poses)
    return np.asarray(D), info, skeleton, desc


def learn_or_load(protocol, D, info, skeleton, desc, *, method, K, Kv, learn, cache: Path):
    """A cached dictionary if its key matches, else learn, canonicalise and cache it.

    Returns ``(Dictionary, record)`` with ``record`` = cache path, hit or miss, wall time.
    """
    from sdm_jax.dictionary import Dictionary
    from sdm_jax.learn import code_version, learn_dictionary

    settings = {"protocol": protocol, "method": method, "K": K, "Kv": Kv, **learn,
                "code_version": code_version(), "canonical": "body_frame/1"}
    key = _cache_key(D, settings)
    path = cache / f"{protocol}_{method}_K{K}_Kv{Kv}_{key}.npz"
    t0 = time.perf_counter()
    if path.is_file():
        dic = Dictionary.load(path)
        return dic, {"path": str(path), "cached": True, "wall_s": time.perf_counter() - t0,
                     "settings": settings}
    _log(f"learning {protocol} {method} K={K} Kv={Kv} on {D.shape[0]} poses")
    dic, hist = learn_dictionary(
        D, K=K, Kv=Kv, method=method, gamma=learn["gamma"], eta=learn["eta"],
        steps=learn["steps"], batch_size=learn["batch_size"], seed=learn["seed"],
        learning_rate=learn["learning_rate"], progress=False, skeleton=skeleton,
        metadata={"normalisation": info, "training_set": desc, "protocol": protocol,
                  "made_by": "benchmarks/reproduce.py"})
    dic = canonical_frame(dic)
    cache.mkdir(parents=True, exist_ok=True)
    dic.save(path)
    return dic, {"path": str(path), "cached": False, "wall_s": time.perf_counter() - t0,
                 "settings": settings, "final_objective": hist["final_objective"],
                 "final_rms": dic.metadata.get("final_rms")}


# -- beyond the paper: the SDM dictionary fine-tuned through the solver ------------------------
# Issue #6: the paper's 3D learning objective leaves Human3.6M ~6 mm short (h36m_gap.md); Adam on
# PA-MPJPE through the implicit layer closes most of it. The recipe (cosine decay from 1e-3 over
# 1,500 steps of 32 frames, true-camera starts) was chosen with S8 held out
# (benchmarks/h36m_finetune.py, h36m_gap.md section 8); with it the last iterate is as good as the
# best checkpoint, so the final dictionary is retrained on all five training subjects, with no
# validation split. Its one home is sdm_jax.recipes.FINETUNE_RECIPES (sdm finetune's defaults).
from sdm_jax.recipes import FINETUNE_RECIPES

# The reproduction's fine-tuned rows use the dataset's cameras (paired 2D-3D of the training
# subjects), whatever the recipe's default (virtual cameras, their distance): its results and
# cache keys stay those of that setting.
FINETUNE = {"h36m": {k: v for k, v in FINETUNE_RECIPES["h36m"].items()
                     if k not in ("cameras", "distance_m", "mirror")}}
FINETUNE_QUICK = {"train_frames": 32, "steps": 2, "batch_size": 8}
FT_ROWS = (("Ours, mean start", "mean"), ("Ours multistart", "multistart"),
           ("Ours+refined", "convex"), ("from the true camera", None))


def finetune(protocol, dic, data_root, *, alpha, beta, train_subjects, train_frames, steps,
             batch_size, learning_rate, schedule, seed, train_hyper=False, validation=None,
             eval_every=100, progress=True):
    """The reproduction's fine-tuning: :func:`sdm_jax.finetune.finetune` on every frame of
    ``train_subjects`` (all cameras) of ``data_root``'s Human3.6M file, true-camera starts.

    ``validation``: ``None`` (the recipe: no held-out split, the last iterate is kept) or a
    :class:`sdm_jax.protocols.ProtocolSet` of frames for checkpoint selection.

    Returns ``(Dictionary, FinetuneReport, number of training frames)``; the dictionary keeps
    ``dic``'s metadata plus a ``fine_tuned`` record of these settings and the solver weights.
    """
    from sdm_jax.finetune import finetune as finetune_dictionary

    if protocol != "h36m":
        raise ValueError(f"the reproduction fine-tunes only h36m (the recipe was chosen there), "
                         f"not {protocol!r}")
    tuned, report = finetune_dictionary(
        dic, data_root / SETTINGS["h36m"]["train_file"], protocol="h36m",
        subjects=list(train_subjects), validation=validation, train_frames=train_frames,
        steps=steps, batch_size=batch_size, learning_rate=learning_rate, schedule=schedule,
        seed=seed, alpha=alpha, beta=beta, train_hyper=train_hyper, eval_every=eval_every,
        progress=progress, cameras="dataset")
    return tuned, report, report.train_frames


def finetune_or_load(protocol, dic, alpha, beta, data_root, cache: Path, quick=False):
    """The cached fine-tuned dictionary when its key (starting atoms, settings, alpha, beta,
    code version) matches, else :func:`finetune` with ``FINETUNE[protocol]`` and cache it.

    Returns ``(Dictionary, record)``.
    """
    from sdm_jax.dictionary import Dictionary
    from sdm_jax.learn import code_version

    settings = dict(FINETUNE[protocol], **(FINETUNE_QUICK if quick else {}))
    key_settings = {**settings, "alpha": float(alpha), "beta": float(beta),
                    "code_version": code_version()}
    atoms = np.concatenate([np.asarray(dic.Bu, np.float32).ravel(),
                            np.asarray(dic.Bv, np.float32).ravel()])
    path = cache / f"{protocol}_sdm_finetuned_{_cache_key(atoms, key_settings)}.npz"
    t0 = time.perf_counter()
    if path.is_file():
        return Dictionary.load(path), {"path": str(path), "cached": True, "settings": settings,
                                       "wall_s": time.perf_counter() - t0}
    _log(f"{protocol}: fine-tuning the SDM dictionary through the solver "
         f"({settings['steps']} steps)")
    tuned, res, n = finetune(protocol, dic, data_root, alpha=alpha, beta=beta, **settings)
    cache.mkdir(parents=True, exist_ok=True)
    tuned.save(path)
    k = min(10, len(res.losses))
    return tuned, {"path": str(path), "cached": False, "settings": settings, "train_frames": n,
                   "wall_s": time.perf_counter() - t0, "fit_s": res.wall_s,
                   "loss_first_mm": float(np.mean(res.losses[:k])),
                   "loss_last_mm": float(np.mean(res.losses[-k:]))}


# -- test and validation sets -------------------------------------------------------------------
def build_set(protocol: str, data_root: Path, *, stride: int, max_frames: int | None,
              views=None, subjects=None, split=None, noise_std: float = 0.0,
              allow_pickle: bool = False, h36m_file: Path | None = None):
    """A :class:`sdm_jax.protocols.ProtocolSet` (test set by default, or training subjects).

    ``h36m_file``: another Human3.6M positions file in the same format (for example one that
    holds S11), with ``cameras.h5`` next to it; ``subjects`` then picks its test subjects.
    """
    from sdm_jax import protocols as P

    if protocol == "h36m":
        kw = {} if subjects is None else {"subjects": subjects}
        path = h36m_file or data_root / "h36m" / "positions_3d_10hz.npz"
        return P.build_h36m(path, views=views, stride=stride, max_frames=max_frames, **kw)
    if protocol == "humaneva":
        kw = {} if subjects is None else {"subjects": tuple(subjects)}
        return P.build_humaneva(data_root / "humaneva" / "data_3d_humaneva15.npz", stride=stride,
                                max_frames=max_frames, allow_pickle=allow_pickle, **kw)
    return P.build_cmu(data_root / "cmu" / "positions_3d.npz", split=split or "test",
                       stride=stride, max_frames=max_frames, noise_std=noise_std)


def _random_subset(ps, n: int, seed: int):
    if ps.num_frames <= n:
        return ps
    rng = np.random.default_rng(seed)
    return ps.take(np.sort(rng.choice(ps.num_frames, size=n, replace=False)))


def oracle_cameras(ps, dic):
    """``(F, 2, 3)`` the true camera of each frame, relative to the dictionary's frame.

    Kabsch rotation of the dictionary's mean shape onto the camera-frame ground truth: an
    initialisation no real method has, used only to separate local minima from model error.
    """
    mean = np.asarray(dic.metadata["normalisation"]["mean_shape"], np.float64)
    mean = mean - mean.mean(axis=1, keepdims=True)
    gt = ps.gt3d - ps.gt3d.mean(axis=2, keepdims=True)
    M = np.einsum("fdp,ep->fde", gt, mean)                  # gt mean^T
    U, _, Vt = np.linalg.svd(M)
    d = np.sign(np.linalg.det(U @ Vt))
    U[:, :, 2] *= d[:, None]
    return (U @ Vt)[:, :2]


# -- running methods ----------------------------------------------------------------------------
def run(ps, dic, method, alpha, beta, init="identity", lift_options=None):
    """:func:`sdm_jax.protocols.evaluate` -> (JSON-ready summary, per-frame PA-MPJPE (F,))."""
    from sdm_jax.protocols import evaluate

    opts = {}
    if method in ("sdm", "sr"):   # convex/pmp read max_iter as their own (ADMM) budget
        # the paper's model: no bone prior or flip average unless lift_options asks for one
        opts.update(max_iter=MAX_ITER, bone_prior=None, flip_average=False)
        if isinstance(init, str) and init == "multistart":
            opts["n_starts"] = N_STARTS
    opts.update(lift_options or {})
    r = evaluate(ps, dic, method, alpha, beta, init, lift_options=opts,
                 return_per_frame=True)
    r["lift_options"] = opts
    pf = r.pop("per_frame")
    r.pop("settings", None)
    r["alpha"], r["beta"], r["method"] = float(alpha), float(beta), method
    r["init"] = init if isinstance(init, str) else "given cameras"
    return r, pf


def method_specs(dics, alpha, beta, sr_alpha, convex_lam):
    """The table's rows: name -> (dictionary, method, alpha, beta, init)."""
    return {
        "SR (K)": (dics["sr"], "sr", sr_alpha, 0.0, "identity"),
        "SR (2K)": (dics["sr2"], "sr", sr_alpha, 0.0, "identity"),
        "Ramakrishna (PMP)": (dics["sr"], "pmp", 0.0, 0.0, "identity"),
        "Zhou (convex)": (dics["sr"], "convex", convex_lam, 0.0, "identity"),
        "Ours": (dics["sdm"], "sdm", alpha, beta, "identity"),
        "Ours+refined": (dics["sdm"], "sdm", alpha, beta, "convex"),
        "Ours multistart": (dics["sdm"], "sdm", alpha, beta, "multistart"),
        "SR (2K) multistart": (dics["sr2"], "sr", sr_alpha, 0.0, "multistart"),
    }


TUNING_RULE = ("SDM: min over the grid of mean-shape start + multistart(4 starts) PA-MPJPE; "
               "SR alpha and convex lambda: min PA-MPJPE")


def tuning_score(point):
    """The SDM tuning rule's score of one grid point (a ``tune`` record), in mm."""
    return point["mean_pa"] + point["multistart4_pa"]


def tune(val, dics, grid, log):
    """Validation grid search; returns the chosen values and every measured point."""
    out = {"sdm": [], "sr": [], "convex": []}
    for a in grid["alpha"]:
        for b in grid["beta"]:
            r_id, _ = run(val, dics["sdm"], "sdm", a, b, "identity")
            r_mean, _ = run(val, dics["sdm"], "sdm", a, b, "mean")
            r_ms, _ = run(val, dics["sdm"], "sdm", a, b, "multistart",
                          lift_options={"n_starts": 4})  # = N_STARTS by default
            out["sdm"].append({"alpha": a, "beta": b, "identity_pa": r_id["pa_mpjpe_mm"],
                               "mean_pa": r_mean["pa_mpjpe_mm"],
                               "multistart4_pa": r_ms["pa_mpjpe_mm"]})
            log(f"  tune sdm alpha={a} beta={b}: identity {r_id['pa_mpjpe_mm']:.1f}, "
                f"mean start {r_mean['pa_mpjpe_mm']:.1f}, "
                f"multistart(4) {r_ms['pa_mpjpe_mm']:.1f} mm")
    for a in grid["sr_alpha"]:
        r, _ = run(val, dics["sr"], "sr", a, 0.0)
        out["sr"].append({"alpha": a, "pa": r["pa_mpjpe_mm"]})
    for lam in grid["convex_lam"]:
        r, _ = run(val, dics["sr"], "convex", lam, 0.0)
        out["convex"].append({"lam": lam, "pa": r["pa_mpjpe_mm"]})
    # One pair serves every SDM row, chosen by the sum of the errors of lift's default start
    # (the mean-shape camera) and of multistart. The identity start is recorded but not used:
    # which basin it lands in changes with float32 rounding, and with it the pick changed between
    # runs of nearly the same solver (docs/results.md, "Tuning rule").
    best = min(out["sdm"], key=tuning_score)
    chosen = {"alpha": best["alpha"], "beta": best["beta"],
              "sr_alpha": min(out["sr"], key=lambda p: p["pa"])["alpha"],
              "convex_lam": min(out["convex"], key=lambda p: p["pa"])["lam"]}
    return chosen, out


def sensitivity(val, dic, s, alphas=SENS_ALPHAS, betas=SENS_BETAS):
    """Fig. 3: PA-MPJPE (SDM, identity init) vs alpha at beta = sens_beta and vs beta."""
    curves = {"alpha": {"beta": s["sens_beta"], "values": list(alphas), "pa": [],
                        "n_mpjpe": []},
              "beta": {"alpha": s["sens_alpha"], "values": list(betas), "pa": [],
                       "n_mpjpe": []}}
    for a in alphas:
        r, _ = run(val, dic, "sdm", a, s["sens_beta"])
        curves["alpha"]["pa"].append(r["pa_mpjpe_mm"])
        curves["alpha"]["n_mpjpe"].append(r["n_mpjpe_mm"])
    for b in betas:
        r, _ = run(val, dic, "sdm", s["sens_alpha"], b)
        curves["beta"]["pa"].append(r["pa_mpjpe_mm"])
        curves["beta"]["n_mpjpe"].append(r["n_mpjpe_mm"])
    return curves


def dictionary_floor(ps, dic, learn):
    """Mean per-joint error (mm) of the test poses' best 3D fit by the dictionary (no camera)."""
    from sdm_jax.learn import align_to_reference, encode

    gt = np.asarray(ps.gt3d, np.float64)
    mean = dic.metadata["normalisation"]["mean_shape"]
    D = np.asarray(align_to_reference(gt, mean), np.float64)
    _, _, r = encode(dic, D, learn["gamma"], learn["eta"])
    c = gt - gt.mean(axis=2, keepdims=True)
    scale = np.sqrt(np.mean(c ** 2, axis=(1, 2)))           # mm per unit-RMS unit
    return float(np.mean(np.linalg.norm(r, axis=1).mean(axis=1) * scale))


# -- one protocol -------------------------------------------------------------------------------
def run_protocol(protocol, args) -> dict:
    from sdm_jax import metrics

    s = SETTINGS[protocol]
    T0 = time.perf_counter()
    timings = {}
    allow_pickle = protocol == "humaneva" and args.allow_pickle
    if protocol == "humaneva" and not allow_pickle:
        raise ValueError("the HumanEva files are pickled dicts; run with --allow-pickle (the "
                         "default of this script, for the trusted ../shared files)")
    K = args.K or s["K"]
    learn = dict(LEARN, **s.get("learn", {}))
    learn["steps"] = args.steps or learn["steps"]
    grid = s.get("tune_grid", TUNE_GRID)

    t = time.perf_counter()
    D, info, skeleton, desc = training_set(protocol, args.data_root, s["train_every"],
                                           allow_pickle)
    dics, dic_records = {}, {}
    for name, method, k, kv in (("sdm", "sdm", K, K), ("sr", "sr", K, 0), ("sr2", "sr", 2 * K, 0)):
        dics[name], dic_records[name] = learn_or_load(protocol, D, info, skeleton, desc,
                                                      method=method, K=k, Kv=kv, learn=learn,
                                                      cache=args.cache)
    timings["dictionaries_s"] = time.perf_counter() - t
    _log(f"{protocol}: dictionaries ready ({timings['dictionaries_s']:.0f} s)")

    test_kw = dict(s["test"])
    for k in ("stride", "max_frames"):
        if getattr(args, k) is not None:
            test_kw[k] = getattr(args, k)
    if args.views is not None:
        test_kw["views"] = args.views
    if protocol != "h36m":
        test_kw.pop("views")
    if protocol == "h36m":
        test_kw.update(h36m_file=args.h36m_test_file, subjects=args.test_subjects)
    test = build_set(protocol, args.data_root, allow_pickle=allow_pickle, **test_kw)
    test_kw = {k: (str(v) if isinstance(v, Path) else v) for k, v in test_kw.items()}
    val_full = build_set(protocol, args.data_root, stride=1, max_frames=None,
                         subjects=None if protocol == "cmu" else s["val_subjects"],
                         split="train" if protocol == "cmu" else None, allow_pickle=allow_pickle)
    val = _random_subset(val_full, args.val_frames, seed=1)
    sens = _random_subset(val_full, args.sens_frames, seed=2)
    _log(f"{protocol}: test {test.num_frames} frames, validation {val.num_frames}")

    t = time.perf_counter()
    tuned, tune_points = tune(val, dics, grid if not args.quick else
                              {k: v[1:2] for k, v in grid.items()}, _log)
    timings["tuning_s"] = time.perf_counter() - t
    _log(f"{protocol}: tuned {tuned} ({timings['tuning_s']:.0f} s)")

    hyper = {"paper": {"alpha": s["alpha"], "beta": s["beta"], "sr_alpha": s["alpha"],
                       "convex_lam": s["alpha"]},
             "tuned": tuned}
    results, per_frame = {}, {}
    t = time.perf_counter()
    for hname, h in hyper.items():
        results[hname] = {}
        for row, (dic, method, a, b, init) in method_specs(dics, h["alpha"], h["beta"],
                                                           h["sr_alpha"],
                                                           h["convex_lam"]).items():
            if hname == "tuned" and row == "Ramakrishna (PMP)":   # no hyperparameter to tune
                results[hname][row] = results["paper"][row]
                per_frame[(hname, row)] = per_frame[("paper", row)]
                continue
            r, pf = run(test, dic, method, a, b, init)
            results[hname][row] = r
            per_frame[(hname, row)] = pf
            _log(f"  {protocol} {hname:5s} {row:18s} PA {r['pa_mpjpe_mm']:6.1f}  N "
                 f"{r['n_mpjpe_mm']:6.1f} mm  ({r['lift_time_s']:.0f} s)")
    timings["methods_s"] = time.perf_counter() - t

    # Diagnostics: ground-truth camera init (local minima vs model error), dictionary floor.
    t = time.perf_counter()
    diag = {}
    R0 = oracle_cameras(test, dics["sdm"])
    diag["sdm_oracle_camera_tuned"], _ = run(test, dics["sdm"], "sdm", tuned["alpha"],
                                             tuned["beta"], R0)
    diag["sdm_oracle_camera_paper"], _ = run(test, dics["sdm"], "sdm", s["alpha"], s["beta"], R0)
    diag["dictionary_3d_fit_mm"] = {k: dictionary_floor(test, dics[k], learn) for k in dics}
    diag["ms_objective_vs_identity"] = None
    timings["diagnostics_s"] = time.perf_counter() - t
    _log(f"{protocol}: oracle-camera SDM PA {diag['sdm_oracle_camera_tuned']['pa_mpjpe_mm']:.1f} "
         f"(tuned) / {diag['sdm_oracle_camera_paper']['pa_mpjpe_mm']:.1f} (paper) mm; 3D fit "
         f"{diag['dictionary_3d_fit_mm']}")

    t = time.perf_counter()
    sens_curves = (sensitivity(sens, dics["sdm"], s, SENS_ALPHAS[::3], SENS_BETAS[::2])
                   if args.quick else sensitivity(sens, dics["sdm"], s))
    timings["sensitivity_s"] = time.perf_counter() - t

    noise = None
    if protocol == "cmu":
        t = time.perf_counter()
        noise = {"std_mm": list(NOISE_STD_MM), "frames": None, "pa": {}}
        nf = args.noise_frames
        levels = NOISE_STD_MM[::2] if args.quick else NOISE_STD_MM
        noise["std_mm"] = list(levels)
        for std in levels:
            nps = build_set("cmu", args.data_root, stride=test_kw["stride"],
                            max_frames=nf, noise_std=std)
            noise["frames"] = nps.num_frames
            for row in ("Ramakrishna (PMP)", "Zhou (convex)", "Ours", "Ours+refined",
                        "Ours multistart"):
                dic, method, a, b, init = method_specs(dics, tuned["alpha"], tuned["beta"],
                                                       tuned["sr_alpha"],
                                                       tuned["convex_lam"])[row]
                r, _ = run(nps, dic, method, a, b, init)
                noise["pa"].setdefault(row, []).append(r["pa_mpjpe_mm"])
        timings["noise_s"] = time.perf_counter() - t

    finetuned = None
    if args.finetune and protocol in FINETUNE:
        t = time.perf_counter()
        ft_dic, ft_record = finetune_or_load(protocol, dics["sdm"], tuned["alpha"],
                                             tuned["beta"], args.data_root, args.cache,
                                             quick=args.quick)
        finetuned = {"record": ft_record, "alpha": tuned["alpha"], "beta": tuned["beta"],
                     "rows": {}}
        for label, init in FT_ROWS:
            finetuned["rows"][label] = {}
            for which, d in (("reproduction", dics["sdm"]), ("fine-tuned", ft_dic)):
                if which == "reproduction" and label in results["tuned"]:
                    r = results["tuned"][label]
                elif which == "reproduction" and init is None:
                    r = diag["sdm_oracle_camera_tuned"]
                else:
                    r, _ = run(test, d, "sdm", tuned["alpha"], tuned["beta"],
                               oracle_cameras(test, d) if init is None else init)
                finetuned["rows"][label][which] = {
                    "pa_mpjpe_mm": r["action_average"]["pa_mpjpe_mm"],
                    "n_mpjpe_mm": r["action_average"]["n_mpjpe_mm"],
                    "frame_mean_pa_mpjpe_mm": r["pa_mpjpe_mm"]}
            f = finetuned["rows"][label]["fine-tuned"]
            _log(f"  {protocol} fine-tuned {label:22s} PA {f['pa_mpjpe_mm']:6.1f}  N "
                 f"{f['n_mpjpe_mm']:6.1f} mm")
        finetuned["dictionary_3d_fit_mm"] = dictionary_floor(test, ft_dic, learn)
        timings["finetune_s"] = time.perf_counter() - t

    # Per-joint PA-MPJPE (Table 4 analog) and CDFs come from evaluate; add the CDF on a finer grid.
    thr = np.arange(0, 301, 5, dtype=float)
    cdfs = {f"{h}/{row}": np.asarray(metrics.error_cdf(pf["pa_mpjpe_mm"], thr)).round(5).tolist()
            for (h, row), pf in per_frame.items()}
    timings["total_s"] = time.perf_counter() - T0
    out = {
        "protocol": protocol,
        "paper": PAPER[protocol],
        "paper_hyperparameters": {"alpha": s["alpha"], "beta": s["beta"], "K": s["K"],
                                  "gamma": LEARN["gamma"], "eta": LEARN["eta"]},
        "learning": learn,
        "tuned_hyperparameters": tuned,
        "tuning": {"grid": grid, "validation": val.settings, "points": tune_points,
                   "rule": TUNING_RULE},
        "test_set": test.settings,
        "subsampling": {"test": test_kw, "validation_frames": val.num_frames,
                        "sensitivity_frames": sens.num_frames},
        "dictionaries": {k: {**dic_records[k], "repr": repr(dics[k])} for k in dics},
        "training_set": desc,
        "results": results,
        "diagnostics": diag,
        "sensitivity": sens_curves,
        "noise": noise,
        "finetuned": finetuned,
        "cdf_fine": {"thresholds_mm": thr.tolist(), "curves": cdfs},
        "timings_s": timings,
        "machine": machine_info(),
        "command": " ".join([sys.executable, "-m", "benchmarks.reproduce"] + sys.argv[1:]),
        "quick": bool(args.quick),
    }
    out["diagnostics"].pop("ms_objective_vs_identity")
    fig5 = (per_frame[("tuned", "Ours multistart")], test)
    return out, fig5


def _learning_line(res) -> str:
    """Markdown line with the dictionary-learning settings (older JSON files lack them)."""
    ln = res.get("learning")
    if not ln:
        return ""
    return (f"Dictionary learning: gamma = {ln['gamma']:g} (paper "
            f"{res['paper_hyperparameters']['gamma']:g}), eta = {ln['eta']:g}, {ln['steps']} Adam "
            f"steps of {ln['batch_size']} poses, peak step {ln['learning_rate']:g}.  ")


def machine_info() -> dict:
    import jax

    try:
        load = os.getloadavg()
    except OSError:
        load = None
    return {"platform": platform.platform(), "machine": platform.machine(),
            "processor": platform.processor(), "cpu_count": os.cpu_count(),
            "python": platform.python_version(), "jax": jax.__version__,
            "jax_backend": jax.default_backend(), "load_average": load,
            "note": "wall times vary by about +-10 % from run to run on a 2-core x86-64 CPU",
            "git_commit": _git_commit(),
            "date": datetime.datetime.now(datetime.UTC).date().isoformat()}


@functools.cache
def _git_commit():
    """The commit the code ran from (``$SDM_REPRO_COMMIT`` for a snapshot without .git); read
    once, when :func:`main` starts, as a long run may outlast the checkout's state."""
    import subprocess

    if os.environ.get("SDM_REPRO_COMMIT"):
        return os.environ["SDM_REPRO_COMMIT"]
    try:
        return subprocess.run(["git", "-C", str(REPO), "rev-parse", "HEAD"], capture_output=True,
                              text=True, timeout=10, check=False).stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None


# -- outputs ------------------------------------------------------------------------------------
def _fmt(v):
    return "-" if v is None else f"{v:.1f}"


def markdown(res: dict) -> str:
    p = res["protocol"]
    paper = res["paper"]["metric_rows"]
    lines = [f"# Reproduction: {p}", "",
             f"Command: `{res['command']}`  ", (f"Machine: {res['machine']['platform']}, "
             f"{res['machine']['cpu_count']} CPUs, JAX {res['machine']['jax']} "
             f"({res['machine']['jax_backend']}); commit "
             f"{(res['machine'].get('git_commit') or '?')[:7]}, measured "
             f"{res['machine'].get('date', '?')}; total wall time "
             f"{res['timings_s']['total_s'] / 60:.1f} min.  "),
             (f"Test set: {res['test_set'].get('frames')} frames "
             f"(subsampling {json.dumps(res['subsampling']['test'])}; "
             f"{res['test_set'].get('sequences')} sequences).  "),
             f"Training: {res['training_set']}.  ",
             _learning_line(res),
             f"Paper: {res['paper']['note']}.", "",
             "Hyperparameters: paper alpha = {alpha}, beta = {beta} (SR alpha and convex lambda = "
             "alpha); tuned on {n} validation frames: alpha = {ta}, beta = {tb}, SR alpha = {sa}, "
             "convex lambda = {cl}.".format(alpha=res["paper_hyperparameters"]["alpha"],
                                            beta=res["paper_hyperparameters"]["beta"],
                                            n=res["subsampling"]["validation_frames"],
                                            ta=res["tuned_hyperparameters"]["alpha"],
                                            tb=res["tuned_hyperparameters"]["beta"],
                                            sa=res["tuned_hyperparameters"]["sr_alpha"],
                                            cl=res["tuned_hyperparameters"]["convex_lam"]), ""]
    metrics_shown = [("pa_mpjpe_mm", "PA-MPJPE"), ("n_mpjpe_mm", "N-MPJPE")]
    head = "| method | " + " | ".join(
        f"{lab} paper-hp | {lab} tuned-hp | {lab} paper" for _, lab in metrics_shown) + \
        " | conv. | s (tuned) |"
    lines += ["Averages over actions (mm):", "", head,
              "|---" * (1 + 3 * len(metrics_shown) + 2) + "|"]
    for row in ROWS:
        cells = []
        for m, _ in metrics_shown:
            a = res["results"]["paper"][row]["action_average"][m]
            b = res["results"]["tuned"][row]["action_average"][m]
            cells += [_fmt(a), _fmt(b), _fmt(paper.get(m, {}).get(row))]
        rt = res["results"]["tuned"][row]
        lines.append(f"| {row} | " + " | ".join(cells) +
                     f" | {rt['converged_fraction']:.2f} | {rt['lift_time_s']:.0f} |")
    d = res["diagnostics"]
    lines += ["", "Diagnostics: SDM started from the true camera: PA-MPJPE "
              f"{d['sdm_oracle_camera_paper']['action_average']['pa_mpjpe_mm']:.1f} (paper hp) / "
              f"{d['sdm_oracle_camera_tuned']['action_average']['pa_mpjpe_mm']:.1f} (tuned hp) mm; "
              "3D fit of the test poses by each dictionary (mean per-joint, mm): " +
              ", ".join(f"{k} {v:.1f}" for k, v in d["dictionary_3d_fit_mm"].items()) + ".", ""]
    lines += finetune_markdown(res)
    acts = list(res["results"]["tuned"]["Ours"]["per_action"])
    lines += [f"Per action, PA-MPJPE (mm), tuned hyperparameters ({'per motion' if p == 'cmu' else 'Tables 1-3 layout'}):",
              "", "| method | " + " | ".join(acts) + " | average |",
              "|---" * (len(acts) + 2) + "|"]
    for row in ROWS:
        r = res["results"]["tuned"][row]
        lines.append(f"| {row} | " + " | ".join(_fmt(r["per_action"][a]["pa_mpjpe_mm"])
                                                for a in acts) +
                     f" | {_fmt(r['action_average']['pa_mpjpe_mm'])} |")
    if p == "h36m":
        lines += ["", "Per action, N-MPJPE (mm), tuned hyperparameters (Table 1 layout):", "",
                  "| method | " + " | ".join(acts) + " | average |", "|---" * (len(acts) + 2) + "|"]
        for row in ROWS:
            r = res["results"]["tuned"][row]
            lines.append(f"| {row} | " + " | ".join(_fmt(r["per_action"][a]["n_mpjpe_mm"])
                                                    for a in acts) +
                         f" | {_fmt(r['action_average']['n_mpjpe_mm'])} |")
    if p == "cmu":
        joints = list(res["results"]["tuned"]["Ours"]["per_joint"]["pa_mpjpe_mm"])
        lines += ["", "Per joint, PA-MPJPE (mm), tuned hyperparameters (Table 4 layout):", "",
                  "| method | " + " | ".join(joints) + " |", "|---" * (len(joints) + 1) + "|"]
        for row in ROWS:
            pj = res["results"]["tuned"][row]["per_joint"]["pa_mpjpe_mm"]
            lines.append(f"| {row} | " + " | ".join(_fmt(pj[j]) for j in joints) + " |")
        n = res["noise"]
        lines += ["", (f"Fig. 4c: PA-MPJPE (mm) vs Gaussian 2D noise std, {n['frames']} frames, "
                  "tuned hyperparameters:"), "",
                  "| method | " + " | ".join(f"{s:g} mm" for s in n["std_mm"]) + " |",
                  "|---" * (len(n["std_mm"]) + 1) + "|"]
        for row, v in n["pa"].items():
            lines.append(f"| {row} | " + " | ".join(_fmt(x) for x in v) + " |")
    sc = res["sensitivity"]
    lines += ["", (f"Fig. 3 (SDM, identity init, {res['subsampling']['sensitivity_frames']} "
              "validation frames), PA-MPJPE (mm):"), "",
              f"alpha at beta = {sc['alpha']['beta']:g}: " +
              ", ".join(f"{a:g}: {v:.1f}" for a, v in zip(sc["alpha"]["values"],
                                                          sc["alpha"]["pa"], strict=True)) + "  ",
              f"beta at alpha = {sc['beta']['alpha']:g}: " +
              ", ".join(f"{b:g}: {v:.1f}" for b, v in zip(sc["beta"]["values"],
                                                         sc["beta"]["pa"], strict=True)), ""]
    t = res["timings_s"]
    lines += ["Wall times (s): " + ", ".join(f"{k[:-2]} {v:.0f}" for k, v in t.items()), ""]
    return "\n".join(lines)


def finetune_markdown(res: dict) -> list:
    """The beyond-the-paper table (fine-tuned dictionary) as Markdown lines; none without it."""
    ft = res.get("finetuned")
    if not ft:
        return []
    st, rec = ft["record"]["settings"], ft["record"]
    paper = res["paper"]["metric_rows"]
    how = ("reused from the cache" if rec["cached"] else
           f"{rec['fit_s'] / 60:.1f} min of fitting, training PA-MPJPE "
           f"{rec['loss_first_mm']:.1f} -> {rec['loss_last_mm']:.1f} mm")
    lines = [("**Beyond the paper: the SDM dictionary fine-tuned through the solver** (Adam on "
             f"PA-MPJPE through the implicit layer; {st['steps']} steps of {st['batch_size']} "
             f"frames, {st['schedule']} step from {st['learning_rate']:g}, "
             f"{st['train_frames']} frames of {' '.join(st['train_subjects'])} started from "
             f"their true cameras; alpha = {ft['alpha']:g}, beta = {ft['beta']:g} fixed; {how}). "
             "Same test frames, action averages in mm; the paper's \"Ours\" is its "
             "identity start, so the single-start mean-shape row stands beside it:"), "",
             "| method | reproduction dictionary PA / N | fine-tuned PA / N | paper PA / N |",
             "|---|---|---|---|"]
    paper_row = {"Ours, mean start": "Ours", "Ours+refined": "Ours+refined"}
    for label, row in ft["rows"].items():
        cells = [f"{row[w]['pa_mpjpe_mm']:.1f} / {row[w]['n_mpjpe_mm']:.1f}"
                 for w in ("reproduction", "fine-tuned")]
        p = paper_row.get(label)
        ref = (f"{_fmt(paper.get('pa_mpjpe_mm', {}).get(p))} / "
               f"{_fmt(paper.get('n_mpjpe_mm', {}).get(p))}") if p else "-"
        lines.append(f"| {label} | " + " | ".join(cells) + f" | {ref} |")
    lines += ["", (f"3D fit of the test poses by the fine-tuned dictionary: "
                   f"{ft['dictionary_3d_fit_mm']:.1f} mm (mean per joint)."), ""]
    return lines


def plots(res: dict, fig5, out: Path, suffix: str = ""):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from sdm_jax.viz import figure_lifts

    p = res["protocol"]
    ncol = 4 if p == "cmu" else 3
    fig, ax = plt.subplots(1, ncol, figsize=(4.6 * ncol, 3.8))
    sc = res["sensitivity"]
    ax[0].plot(sc["alpha"]["values"], sc["alpha"]["pa"], "o-", label=f"alpha (beta={sc['alpha']['beta']:g})")
    ax0b = ax[0].twiny()
    ax0b.plot(sc["beta"]["values"], sc["beta"]["pa"], "s--", color="C1",
              label=f"beta (alpha={sc['beta']['alpha']:g})")
    ax[0].set_xlabel("alpha (o)"), ax0b.set_xlabel("beta (s, dashed)")
    ax[0].set_ylabel("PA-MPJPE (mm)"), ax[0].set_title("Fig. 3: sensitivity (SDM identity)", y=1.12)
    curves = res["cdf_fine"]["curves"]
    thr = res["cdf_fine"]["thresholds_mm"]
    for row in ROWS:
        ax[1].plot(thr, curves[f"tuned/{row}"], label=row)
    ax[1].set_xlabel("PA-MPJPE threshold (mm)"), ax[1].set_ylabel("fraction of frames")
    ax[1].set_title("Fig. 4b: error CDF (tuned)"), ax[1].legend(fontsize=7)
    acts = list(res["results"]["tuned"]["Ours"]["per_action"])
    show = ("Zhou (convex)", "Ramakrishna (PMP)", "Ours", "Ours+refined", "Ours multistart")
    w = 0.8 / len(show)
    for i, row in enumerate(show):
        v = [res["results"]["tuned"][row]["per_action"][a]["pa_mpjpe_mm"] for a in acts]
        ax[2].bar(np.arange(len(acts)) + i * w, v, w, label=row)
    ax[2].set_xticks(np.arange(len(acts)) + 0.4, acts, rotation=60, fontsize=7, ha="right")
    ax[2].set_ylabel("PA-MPJPE (mm)"), ax[2].set_title("Fig. 4a: per action / motion (tuned)")
    ax[2].legend(fontsize=7)
    if p == "cmu":
        n = res["noise"]
        for row, v in n["pa"].items():
            ax[3].plot(n["std_mm"], v, "o-", label=row)
        ax[3].set_xlabel("2D noise std (mm)"), ax[3].set_ylabel("PA-MPJPE (mm)")
        ax[3].set_title("Fig. 4c: noise (tuned)"), ax[3].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / f"reproduce_{p}{suffix}.png", dpi=110)
    plt.close(fig)

    pf, test = fig5
    idx = np.linspace(0, test.num_frames - 1, min(6, test.num_frames)).round().astype(int)
    pred_mm = pf["pred"] * test.mm_per_unit[:, None, None]
    titles = [f"{test.actions[i]} ({pf['pa_mpjpe_mm'][i]:.0f} mm)" for i in idx]
    fig = figure_lifts(test.x2d, pred_mm, test.skeleton, frames=idx, gt=pf["gt"], titles=titles)
    fig.savefig(out / f"reproduce_{p}{suffix}_fig5.png", dpi=90)
    plt.close(fig)


def finetune_plot(res: dict, path: Path) -> bool:
    """Bars of the beyond-the-paper rows (reproduction vs fine-tuned dictionary, paper dashed);
    writes ``path`` and returns True, or returns False when ``res`` has no fine-tuned rows."""
    ft = res.get("finetuned")
    if not ft:
        return False
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = list(ft["rows"])
    paper = res["paper"]["metric_rows"]
    paper_row = {"Ours, mean start": "Ours", "Ours+refined": "Ours+refined"}
    fig, ax = plt.subplots(1, 2, figsize=(11, 3.8))
    x = np.arange(len(labels))
    for j, (m, lab) in enumerate((("pa_mpjpe_mm", "PA-MPJPE"), ("n_mpjpe_mm", "N-MPJPE"))):
        for i, which in enumerate(("reproduction", "fine-tuned")):
            ax[j].bar(x + (i - 0.5) * 0.38, [ft["rows"][lb][which][m] for lb in labels], 0.38,
                      label=f"{which} dictionary")
        refs = []
        for k, lb in enumerate(labels):
            ref = paper.get(m, {}).get(paper_row.get(lb))
            if ref is not None:
                ax[j].hlines(ref, k - 0.4, k + 0.4, colors="k", linestyles="--")
                refs.append(ref)
        ax[j].set_xticks(x, labels, fontsize=8)
        ax[j].set_ylabel(f"{lab} (mm), action average")
        ax[j].set_title(f"{res['protocol']}: {lab} (dashed: paper)")
        vals = [ft["rows"][lb][w][m] for lb in labels for w in ("reproduction", "fine-tuned")]
        # headroom above the bars keeps the legend off them
        ax[j].set_ylim(0.8 * min(vals + refs), 1.15 * max(vals + refs))
    ax[0].legend(fontsize=8, loc="upper right", ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def _json_default(o):
    if isinstance(o, np.integer | np.floating):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON-serialisable: {type(o).__name__}")


def parse_args(argv=None):
    ap = argparse.ArgumentParser(prog="python -m benchmarks.reproduce",
                                 description=__doc__.splitlines()[0])
    ap.add_argument("--protocol", default="all", choices=PROTOCOL_NAMES + ("all",))
    ap.add_argument("--data-root", type=Path, default=REPO.parent / "shared" / "data")
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results")
    ap.add_argument("--cache", type=Path, default=REPO / "benchmarks" / "cache",
                    help="learned dictionaries (git-ignored; never commit H36M/HumanEva ones)")
    ap.add_argument("--quick", action="store_true",
                    help="smoke run: 12 test / 12 validation frames, K=16, 40 learning steps, a "
                         "1-point tuning grid, 2-point sensitivity curves, 2 noise levels")
    ap.add_argument("--stride", type=int, default=None, help="frame stride per sequence")
    ap.add_argument("--max-frames", type=int, default=None,
                    help="test frames per protocol, evenly spaced (default 2000 for h36m, "
                         "500 for the others)")
    ap.add_argument("--views", nargs="+", default=None, help="h36m cameras (1..4; default all)")
    ap.add_argument("--h36m-test-file", type=Path, default=None,
                    help="h36m: test positions file in the same format (default the shared one)")
    ap.add_argument("--test-subjects", nargs="+", default=None,
                    help="h36m: test subjects (default S9, and S11 when the file has it)")
    ap.add_argument("--val-frames", type=int, default=500,
                    help="validation frames for tuning (with 100, one frame that lands in another "
                         "basin moves a grid point's score by about 1 mm, more than the grid's "
                         "neighbours differ on Human3.6M)")
    ap.add_argument("--sens-frames", type=int, default=100, help="Fig. 3 frames")
    ap.add_argument("--noise-frames", type=int, default=60, help="Fig. 4c frames (CMU)")
    ap.add_argument("--K", type=int, default=None, help="override the paper's K")
    ap.add_argument("--steps", type=int, default=None, help="learning steps (default 300)")
    ap.add_argument("--no-finetune", dest="finetune", action="store_false",
                    help="skip the beyond-the-paper rows of a dictionary fine-tuned through the "
                         "solver (Human3.6M only; about 20 min on 2 cores when not cached)")
    ap.add_argument("--no-allow-pickle", dest="allow_pickle", action="store_false",
                    help="refuse the pickled HumanEva files (then HumanEva cannot run)")
    args = ap.parse_args(argv)
    if args.quick:
        args.max_frames = args.max_frames or 12
        args.val_frames, args.sens_frames, args.noise_frames = 12, 12, 8
        args.steps = args.steps or 40
        args.K = args.K or 16
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    if not args.data_root.is_dir():
        raise SystemExit(f"data root not found: {args.data_root}")
    args.out.mkdir(parents=True, exist_ok=True)
    _git_commit()   # the commit the run starts from, recorded in every protocol's results
    names = PROTOCOL_NAMES if args.protocol == "all" else (args.protocol,)
    for name in names:
        res, fig5 = run_protocol(name, args)
        suffix = "_quick" if args.quick else ""
        (args.out / f"reproduce_{name}{suffix}.json").write_text(
            json.dumps(res, indent=1, default=_json_default))
        (args.out / f"reproduce_{name}{suffix}.md").write_text(markdown(res))
        plots(res, fig5, args.out, suffix)
        finetune_plot(res, args.out / f"reproduce_{name}{suffix}_finetune.png")
        _log(f"{name}: wrote {args.out}/reproduce_{name}{suffix}.* "
             f"({res['timings_s']['total_s'] / 60:.1f} min)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
