"""A wider alpha/beta search for Human3.6M than benchmarks/reproduce.py's 2x2 grid.

Tuned on validation frames of a training subject (S8), scored once on the same 100 S9 test
frames as the reproduction, SDM with multistart (4 yaw starts). Uses the reproduction's cached
H3.6M SDM dictionary (run ``python -m benchmarks.reproduce --protocol h36m`` first)::

    python -m benchmarks.h36m_grid        # -> benchmarks/results/h36m_grid.json
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from sdm_jax import Dictionary
from sdm_jax.protocols import build_h36m, evaluate

REPO = Path(__file__).resolve().parents[1]
DATA = REPO.parent / "shared" / "data" / "h36m" / "positions_3d_10hz.npz"
ALPHAS = (0.003, 0.01, 0.03, 0.1)
BETAS = (1.0, 3.0, 10.0)
LIFT = {"n_starts": 4, "max_iter": 300, "bone_prior": None, "flip_average": False}


def main():
    cached = sorted((REPO / "benchmarks" / "cache").glob("h36m_sdm_K258_Kv258_*.npz"))
    if not cached:
        raise SystemExit("no cached H3.6M SDM dictionary: run benchmarks.reproduce first")
    d = Dictionary.load(cached[0])
    val = build_h36m(DATA, subjects=["S8"], max_frames=30)
    test = build_h36m(DATA, subjects=["S9"], max_frames=100)
    t0 = time.perf_counter()
    grid = {}
    for a in ALPHAS:
        for b in BETAS:
            r = evaluate(val, d, "sdm", a, b, "multistart", lift_options=LIFT)
            grid[f"{a},{b}"] = r["pa_mpjpe_mm"]
            print(f"val alpha={a} beta={b}: PA-MPJPE {r['pa_mpjpe_mm']:.1f} mm", flush=True)
    best = min(grid, key=grid.get)
    a, b = map(float, best.split(","))
    r = evaluate(test, d, "sdm", a, b, "multistart", lift_options=LIFT)
    out = {"dictionary": cached[0].name, "validation": "S8, 30 frames", "test": "S9, 100 frames",
           "lift": LIFT, "grid_val_pa_mpjpe_mm": grid, "best": {"alpha": a, "beta": b},
           "test_pa_mpjpe_mm": r["pa_mpjpe_mm"], "test_n_mpjpe_mm": r["n_mpjpe_mm"],
           "test_action_average_pa": r.get("action_average", {}),
           "wall_s": time.perf_counter() - t0}
    print(f"best on validation: alpha={a} beta={b}; S9 test PA-MPJPE {r['pa_mpjpe_mm']:.1f} mm, "
          f"N-MPJPE {r['n_mpjpe_mm']:.1f} mm")
    (REPO / "benchmarks" / "results" / "h36m_grid.json").write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
