"""Choose the shipped dictionaries' alpha / beta on CMU training-split frames and record them.

    python scripts/tune_shipped_dictionaries.py [--data ../shared/data/cmu/positions_3d.npz]
        [--frames 200] [--write]

For ``sdm_jax/assets/cmu15_sdm.npz`` a grid alpha x beta, for ``cmu15_sr.npz`` (no dense codes)
a grid over alpha, each lifted with ``init="auto"`` on ``--frames`` evenly spaced frames of the
CMU *train* split seen by the CMU protocol's orbiting orthographic camera
(:func:`sdm_jax.protocols.build_cmu`); the test split is never looked at. Each point is scored
twice: on the clean 2D, and on detector-like 2D made from the same frames (:func:`detector_like`:
the frames written as COCO-17 keypoints and read back through
:func:`sdm_jax.skeletons.from_coco17`, as ``sdm lift`` reads a detector's file, so pelvis and
neck become the hip and shoulder midpoints, plus Gaussian noise of ``--noise`` times the 2D
height). The chosen pair has the lowest mean of the two, so the recorded default is not tuned to
ground-truth 2D alone. Prints every grid point's mean PA-MPJPE as a Markdown table
(docs/shipped-dictionaries.md) and, with ``--write``, records the best pair in each file's
``metadata["solver"]``
(:meth:`sdm_jax.dictionary.Dictionary.with_hyperparameters`): only the metadata entry of the
npz changes, the atoms are copied byte for byte.
"""

from __future__ import annotations

import argparse
import dataclasses
import io
import json
import os
import sys
import time
import zipfile
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from sdm_jax import Dictionary
from sdm_jax.protocols import build_cmu, evaluate
from sdm_jax.skeletons import from_coco17, get_skeleton

# the grid's diagonal of good clean-2D points (docs/shipped-dictionaries.md has the full 6 x 5 grid)
PAIRS = ((0.003, 0.3), (0.01, 1.0), (0.03, 3.0), (0.03, 10.0), (0.1, 3.0), (0.1, 10.0),
         (0.3, 10.0))
SR_ALPHAS = (0.003, 0.01, 0.03, 0.1, 0.3)
ASSETS = REPO / "sdm_jax" / "assets"


def _default_data() -> Path:
    shared = Path(os.environ.get("SDM_SHARED", REPO.parent / "shared"))
    return shared / "data" / "cmu" / "positions_3d.npz"


def detector_like(ps, noise: float, seed: int = 0):
    """``ps`` with its cmu15 2D passed through the COCO-17 layout and Gaussian noise of ``noise``
    times each frame's 2D height (weights: all joints present)."""
    coco, cmu = get_skeleton("coco17"), get_skeleton("cmu15")
    src = {k: "head" for k in ("nose", "leye", "reye", "lear", "rear")}
    idx = [cmu.keys.index(src.get(k, k)) for k in coco.keys]
    kps = np.swapaxes(ps.x2d[:, :, idx], 1, 2)                        # (F, 17, 2)
    x2d, _ = from_coco17(kps, np.ones(kps.shape[:2]), "cmu15")
    height = np.ptp(x2d[:, 1], axis=1)[:, None, None]
    x2d = x2d + noise * height * np.random.default_rng(seed).standard_normal(x2d.shape)
    return dataclasses.replace(ps, x2d=x2d)


def grid(sets, d, method, pairs):
    """``[{"alpha", "beta", "pa_mpjpe_mm": {set: mm}, "score", ...}]`` over ``pairs``; ``score``
    is the mean over the ``sets`` (name -> ProtocolSet)."""
    out = []
    for a, b in pairs:
        row = {"alpha": a, "beta": b, "pa_mpjpe_mm": {}, "mean_iterations": {}}
        for name, ps in sets.items():
            r = evaluate(ps, d, method, a, b, "auto")
            row["pa_mpjpe_mm"][name] = round(r["pa_mpjpe_mm"], 3)
            row["mean_iterations"][name] = round(r["mean_iterations"], 1)
            print(f"  {method} alpha={a:g} beta={b:g} {name}: PA-MPJPE {r['pa_mpjpe_mm']:.2f} mm, "
                  f"{r['mean_iterations']:.0f} outer iterations per frame, converged "
                  f"{r['converged_fraction']:.1%} ({r['lift_time_s']:.1f} s)", flush=True)
        row["score"] = round(float(np.mean(list(row["pa_mpjpe_mm"].values()))), 3)
        out.append(row)
    return out


def rewrite_metadata(path: Path, metadata_json: str) -> None:
    """Replace the ``metadata`` member of a dictionary npz, keeping every other member's bytes
    and the members' order."""
    with zipfile.ZipFile(path) as z:
        members = [(i, z.read(i.filename)) for i in z.infolist()]
    buf = io.BytesIO()
    np.save(buf, np.array(metadata_json), allow_pickle=False)
    with zipfile.ZipFile(path, "w") as z:
        for info, data in members:
            z.writestr(info, buf.getvalue() if info.filename == "metadata.npy" else data)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(_default_data()))
    ap.add_argument("--frames", type=int, default=200,
                    help="validation frames, evenly spaced over the CMU train split")
    ap.add_argument("--noise", type=float, default=0.02,
                    help="detector-like set: Gaussian 2D noise, a fraction of the 2D height")
    ap.add_argument("--write", action="store_true",
                    help="record the chosen values in sdm_jax/assets/cmu15_{sdm,sr}.npz")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    ps = build_cmu(args.data, split="train", max_frames=args.frames)
    print(f"validation: {ps.num_frames} frames of the CMU train split ({args.data}), "
          f"{len(set(ps.keys))} sequences, orbiting orthographic camera")
    sets = {"clean": ps, "detector": detector_like(ps, args.noise)}
    report = {"frames": ps.num_frames, "data": str(args.data), "split": "train",
              "init": "auto", "noise": args.noise, "grids": {}}
    for method, pairs in (("sdm", PAIRS), ("sr", tuple((a, 0.0) for a in SR_ALPHAS))):
        path = ASSETS / f"cmu15_{method}.npz"
        d = Dictionary.load(path)
        pts = grid(sets, d, method, pairs)
        best = min(pts, key=lambda p: p["score"])
        report["grids"][method] = {"points": pts, "best": best}
        print(f"{method}: best alpha={best['alpha']:g} beta={best['beta']:g}, "
              f"PA-MPJPE {best['pa_mpjpe_mm']}")
        source = (f"scripts/tune_shipped_dictionaries.py: lowest mean PA-MPJPE over clean and "
                  f"detector-like 2D (COCO-17 layout, noise {args.noise:g} of the 2D height) of "
                  f"the (alpha, beta) pairs {pairs}, init auto, on {ps.num_frames} evenly spaced "
                  f"frames of the CMU train split (positions_3d.npz, split train, orbiting "
                  f"orthographic camera)")
        if args.write:
            tuned = d.with_hyperparameters(best["alpha"], best["beta"], source)
            rewrite_metadata(path, tuned.metadata_json)
            check = Dictionary.load(path)
            assert check.hyperparameters["alpha"] == best["alpha"]
            np.testing.assert_array_equal(np.asarray(check.Bu), np.asarray(d.Bu))
            print(f"wrote {path}")
    print("\n| dictionary | alpha | beta | PA-MPJPE clean (mm) | detector-like (mm) | mean | "
          "outer iterations (clean) |\n|---|---|---|---|---|---|---|")
    for method, g in report["grids"].items():
        for p in g["points"]:
            star = " (chosen)" if p is g["best"] else ""
            e = p["pa_mpjpe_mm"]
            print(f"| cmu15_{method} | {p['alpha']:g} | {p['beta']:g} | {e['clean']:.2f} | "
                  f"{e['detector']:.2f} | {p['score']:.2f}{star} | "
                  f"{p['mean_iterations']['clean']:.0f} |")
    report["wall_s"] = round(time.perf_counter() - t0, 1)
    print(json.dumps(report))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
