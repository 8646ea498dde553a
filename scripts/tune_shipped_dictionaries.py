"""Choose the shipped dictionaries' alpha / beta on CMU training-split frames and record them.

    python scripts/tune_shipped_dictionaries.py [--data ../shared/data/cmu/positions_3d.npz]
        [--frames 200] [--write]

For ``sdm_jax/assets/cmu15_sdm.npz`` a grid alpha x beta, for ``cmu15_sr.npz`` (no dense codes)
a grid over alpha, each lifted with ``init="auto"`` on ``--frames`` evenly spaced frames of the
CMU *train* split seen by the CMU protocol's orbiting orthographic camera
(:func:`sdm_jax.protocols.build_cmu`); the test split is never looked at. Prints every grid
point's mean PA-MPJPE as a Markdown table (docs/shipped-dictionaries.md) and, with ``--write``,
records the best pair in each file's ``metadata["solver"]``
(:meth:`sdm_jax.dictionary.Dictionary.with_hyperparameters`): only the metadata entry of the
npz changes, the atoms are copied byte for byte.
"""

from __future__ import annotations

import argparse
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

ALPHAS = (0.001, 0.003, 0.01, 0.03, 0.1, 0.3)
BETAS = (0.1, 0.3, 1.0, 3.0, 10.0)
ASSETS = REPO / "sdm_jax" / "assets"


def _default_data() -> Path:
    shared = Path(os.environ.get("SDM_SHARED", REPO.parent / "shared"))
    return shared / "data" / "cmu" / "positions_3d.npz"


def grid(ps, d, method, alphas, betas):
    """``[{"alpha", "beta", "pa_mpjpe_mm", "converged", "wall_s"}]`` over the grid."""
    out = []
    for a in alphas:
        for b in betas:
            r = evaluate(ps, d, method, a, b, "auto")
            out.append({"alpha": a, "beta": b, "pa_mpjpe_mm": round(r["pa_mpjpe_mm"], 3),
                        "converged": r["converged_fraction"],
                        "mean_iterations": round(r["mean_iterations"], 1),
                        "wall_s": round(r["lift_time_s"], 2)})
            print(f"  {method} alpha={a:g} beta={b:g}: PA-MPJPE {r['pa_mpjpe_mm']:.2f} mm, "
                  f"{r['mean_iterations']:.0f} outer iterations per frame, converged "
                  f"{r['converged_fraction']:.1%} ({r['lift_time_s']:.1f} s)", flush=True)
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
    ap.add_argument("--alphas", type=float, nargs="+", default=list(ALPHAS))
    ap.add_argument("--betas", type=float, nargs="+", default=list(BETAS),
                    help="the sdm dictionary's betas (SR has no dense codes: beta 0)")
    ap.add_argument("--write", action="store_true",
                    help="record the chosen values in sdm_jax/assets/cmu15_{sdm,sr}.npz")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    ps = build_cmu(args.data, split="train", max_frames=args.frames)
    print(f"validation: {ps.num_frames} frames of the CMU train split ({args.data}), "
          f"{len(set(ps.keys))} sequences, orbiting orthographic camera")
    report = {"frames": ps.num_frames, "data": str(args.data), "split": "train",
              "init": "auto", "grids": {}}
    alphas = tuple(args.alphas)
    for method, betas in (("sdm", tuple(args.betas)), ("sr", (0.0,))):
        path = ASSETS / f"cmu15_{method}.npz"
        d = Dictionary.load(path)
        pts = grid(ps, d, method, alphas, betas)
        best = min(pts, key=lambda p: p["pa_mpjpe_mm"])
        report["grids"][method] = {"points": pts, "best": best}
        print(f"{method}: best alpha={best['alpha']:g} beta={best['beta']:g}, "
              f"PA-MPJPE {best['pa_mpjpe_mm']:.2f} mm")
        source = (f"scripts/tune_shipped_dictionaries.py: best mean PA-MPJPE of the grid alpha "
                  f"{alphas} x beta {betas}, init auto, on {ps.num_frames} evenly spaced frames "
                  f"of the CMU train split (positions_3d.npz, split train, orbiting orthographic "
                  f"camera)")
        if args.write:
            tuned = d.with_hyperparameters(best["alpha"], best["beta"], source)
            rewrite_metadata(path, tuned.metadata_json)
            check = Dictionary.load(path)
            assert check.hyperparameters["alpha"] == best["alpha"]
            np.testing.assert_array_equal(np.asarray(check.Bu), np.asarray(d.Bu))
            print(f"wrote {path}")
    print("\n| dictionary | alpha | beta | PA-MPJPE (mm) | outer iterations | converged |\n"
          "|---|---|---|---|---|---|")
    for method, g in report["grids"].items():
        for p in g["points"]:
            star = " (chosen)" if p is g["best"] else ""
            print(f"| cmu15_{method} | {p['alpha']:g} | {p['beta']:g} | "
                  f"{p['pa_mpjpe_mm']:.2f}{star} | {p['mean_iterations']:.0f} | "
                  f"{p['converged']:.1%} |")
    report["wall_s"] = round(time.perf_counter() - t0, 1)
    print(json.dumps(report))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
