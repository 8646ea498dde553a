"""Learn the shipped default dictionaries on the CMU training split (cmu15 skeleton).

    python scripts/make_default_dictionaries.py [--data ../shared/data/cmu/positions_3d.npz]

Writes ``sdm_jax/assets/cmu15_sdm.npz`` (K = 158 sparse + 158 dense, the paper's K for CMU) and
``sdm_jax/assets/cmu15_sr.npz`` (K = 158), each about 60-120 kB, and prints the held-out (CMU
test split) reconstruction error. CMU mocap is free to redistribute; Human3.6M/HumanEva-learned
files must never be written here. Takes a few minutes on two CPU cores. The SDM file then gets
its start camera network (about 100 kB more) from ``sdm learn-start --protocol cmu --data
../shared/data/cmu/positions_3d.npz --dictionary sdm_jax/assets/cmu15_sdm.npz --out
sdm_jax/assets/cmu15_sdm.npz`` (docs/shipped-dictionaries.md), and both their alpha/beta from
``scripts/tune_shipped_dictionaries.py --write``.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from sdm_jax.learn import (
    align_to_reference,
    learn_dictionary,
    prepare_training_poses,
    reconstruction_error,
)
from sdm_jax.recipes import load_training_poses


def _default_data() -> Path:
    shared = Path(os.environ.get("SDM_SHARED", REPO.parent / "shared"))
    return shared / "data" / "cmu" / "positions_3d.npz"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(_default_data()))
    ap.add_argument("--every", type=int, default=4, help="frame subsampling (120 Hz source)")
    ap.add_argument("--K", type=int, default=158)
    ap.add_argument("--steps", type=int, default=1500)
    ap.add_argument("--batch-size", type=int, default=256)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out-dir", default=str(REPO / "sdm_jax" / "assets"))
    args = ap.parse_args(argv)

    poses, skeleton, desc = load_training_poses("cmu", args.data, every=args.every)
    test, _, _ = load_training_poses("cmu", args.data, subjects=["test"], every=args.every)
    D, info = prepare_training_poses(poses, skeleton=skeleton)
    # the shipped files record no bone proportions, so lift's default prior stays off for them:
    # it gains 0.7-1.3 mm on their validation sets but triples one frame's latency
    # (docs/accuracy-gap.md, 5g)
    info.pop("bone_proportions", None)
    Dte = align_to_reference(test, info["mean_shape"])
    scale_mm = 1000.0 * info["input_scale_mean"]
    print(desc)
    out = Path(args.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    for method in ("sdm", "sr"):
        dic, hist = learn_dictionary(
            D, K=args.K, method=method, gamma=0.01, eta=1.0, steps=args.steps,
            batch_size=args.batch_size, seed=args.seed, skeleton=skeleton,
            metadata={"normalisation": info, "training_set": desc, "protocol": "cmu",
                      "made_by": "scripts/make_default_dictionaries.py"})
        path = dic.save(out / f"cmu15_{method}.npz")
        err = reconstruction_error(dic, Dte, 0.01, 1.0)
        obj = hist["objective"]
        print(f"{method}: {path} ({path.stat().st_size / 1024:.0f} kB), {hist['time_s']:.0f} s; "
              f"objective {obj[0]:.4f} -> {hist['final_objective']:.4f}; mean active atoms "
              f"{hist['nnz_mean']:.1f}; KKT {hist['final_kkt']:.1e}; held-out RMS "
              f"{np.mean(err):.4f} (~{np.mean(err) * scale_mm:.1f} mm per coordinate)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
