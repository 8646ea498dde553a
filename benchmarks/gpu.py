"""Large batches on an accelerator: ``lift`` of 10^5 and 10^6 frames, compile timed apart.

    python -m benchmarks.gpu                              # 100,000 and 1,000,000 frames
    python -m benchmarks.gpu --sizes 256 --out /tmp/g.json  # a small run (the slow tests, CPU)
    python -m benchmarks.gpu --mesh all                    # frames split over every device

Input: the shipped CMU walking example (120 frames of 2D joints with their camera-frame 3D),
tiled to each size with 1 % per-joint jitter so that frames differ; the shipped ``cmu15`` SDM
dictionary at its recorded alpha/beta, the default start (``init="auto"``) and settings
(float32, tol 1e-6, the backend's default batch: 4,096 slots on an accelerator, 256 on CPU).

Per size: ``compile_s``, a first ``lift`` of one full batch (it compiles the batch programs,
or loads them from JAX's persistent cache when one is configured), then ``wall_s`` and
``frames_per_s`` of the whole size, the mean PA-MPJPE in mm against the example's 3D and the
mean outer iterations. Results go to ``--out`` (``benchmarks/results/gpu.json`` and ``.md``).
The script needs nothing outside the repository, so it runs on a bare accelerator machine.
"""

from __future__ import annotations

import argparse
import datetime
import json
import platform
import sys
import time
from pathlib import Path

import jax
import numpy as np

from benchmarks import _report

RESULTS = Path(__file__).resolve().parent / "results"
EXAMPLE = Path(__file__).resolve().parents[1] / "sdm_jax" / "assets" / "example_cmu_walking.npz"


def frames(n: int, seed: int = 0):
    """``(x2d (n, 2, 15), gt3d (n, 3, 15) in mm)``: the example tiled, 2D jittered by 1 %."""
    with np.load(EXAMPLE) as z:
        x, gt = z["x2d"].astype(np.float32), 1000.0 * z["pose3d_camera_m"]
    idx = np.arange(n) % len(x)
    spread = x.std(axis=(0, 2), keepdims=True)
    jitter = 0.01 * spread * np.random.default_rng(seed).standard_normal((n, 2, x.shape[2]))
    return (x[idx] + jitter).astype(np.float32), gt[idx]


def case(n: int, mesh, d) -> dict:
    from sdm_jax import lift, pa_mpjpe
    from sdm_jax.lift import LiftOptions

    x, gt = frames(n)
    batch = LiftOptions(mesh=mesh).checked().batch_size
    t = time.perf_counter()
    lift(x[:batch], d, mesh=mesh)
    compile_s = time.perf_counter() - t
    t = time.perf_counter()
    res = lift(x, d, mesh=mesh)
    wall = time.perf_counter() - t
    err = np.asarray(pa_mpjpe(res.pose3d_camera, gt))
    return {"frames": n, "batch_size": batch, "compile_s": round(compile_s, 2),
            "wall_s": round(wall, 2), "frames_per_s": round(n / wall, 1),
            "pa_mpjpe_mm": round(float(np.mean(err)), 2),
            "mean_iterations": round(float(res.iterations.mean()), 1)}


def markdown(doc: dict) -> str:
    rows = [("| frames | batch | compile + first batch (s) | wall (s) | frames/s | PA-MPJPE (mm) "
             "| outer iterations |"), "|---|---|---|---|---|---|---|"]
    rows += [f"| {r['frames']:,} | {r['batch_size']} | {r['compile_s']} | {r['wall_s']} | "
             f"{r['frames_per_s']:,} | {r['pa_mpjpe_mm']} | {r['mean_iterations']} |"
             for r in doc["results"]]
    return "\n".join(["# `lift` on large batches", "",
                      f"Command: `{doc['command']}`; {doc['hardware']}; {doc['date']}.", "",
                      *rows, ""])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[100_000, 1_000_000])
    ap.add_argument("--mesh", choices=["all"], default=None,
                    help="split the frames over every device (default: the default device)")
    ap.add_argument("--out", type=Path, default=RESULTS / "gpu.json")
    args = ap.parse_args(argv)
    from sdm_jax import Dictionary

    d = Dictionary.default("sdm")
    devices = jax.devices()
    results = []
    for n in args.sizes:
        results.append(case(n, args.mesh, d))
        print(json.dumps(results[-1]), flush=True)
    doc = {"command": " ".join(["python -m benchmarks.gpu", *(argv or sys.argv[1:])]),
           "hardware": (f"{len(devices)} x {devices[0].device_kind} ({jax.default_backend()}), "
                        f"{platform.machine()} host"),
           "date": datetime.date.today().isoformat(), "mesh": args.mesh, "results": results}
    _report.write(doc, args.out, markdown)
    return 0


if __name__ == "__main__":
    sys.exit(main())
