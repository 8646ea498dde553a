"""``lift`` throughput of this code beside another checkout, alternating, on the same machine.

    git worktree add /tmp/base <commit>
    python -m benchmarks.side_by_side --baseline /tmp/base [--frames 10000] [--repeats 2]

Input: ``benchmarks/gpu.py``'s frames (the shipped CMU walking example tiled, 1 % 2D jitter,
handed to each process in a file) and the shipped ``cmu15`` SDM dictionary at the defaults; it
needs no data outside the repository. Each measurement is a fresh process (``PYTHONPATH`` picks the code) that warms up
on 600 frames, then times one ``lift`` of ``--frames``; baseline and this code alternate
``--repeats`` times, so slow drifts of the machine hit both. The objective and PA-MPJPE show
that both solve the same problem equally well. Results: ``benchmarks/results/side_by_side.*``.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from benchmarks import _report, gpu

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "benchmarks" / "results"

_RUN = """
import json, sys, time
import numpy as np
import sdm_jax
with np.load(sys.argv[1]) as z:
    x, gt = z["x2d"], z["gt"]
d = sdm_jax.Dictionary.default("sdm")
sdm_jax.lift(x[:600], d)
t = time.perf_counter()
r = sdm_jax.lift(x, d)
wall = time.perf_counter() - t
print(json.dumps({"frames_per_s": len(x) / wall, "objective": float(r.objective.mean()),
                  "pa_mpjpe_mm": float(np.mean(np.asarray(sdm_jax.pa_mpjpe(r.pose3d_camera,
                                                                           gt)))),
                  "mean_iterations": float(r.iterations.mean())}))
"""


def run(code: Path, inputs: Path) -> dict:
    """One measurement of the package in checkout ``code`` on the frames in ``inputs``."""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(code), os.environ.get("PYTHONPATH",
                                                                                 "")]))
    # outside the repository: `python -c` puts the working directory first on sys.path
    out = subprocess.run([sys.executable, "-c", _RUN, str(inputs)], env=env,
                         cwd=inputs.parent, check=True, capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def markdown(doc: dict) -> str:
    lines = ["# `lift` throughput side by side", "",
             f"Command: `{doc['command']}`; {doc['hardware']}; {doc['date']}.",
             (f"{doc['frames']:,} frames (the shipped example tiled), shipped `cmu15` "
              "dictionary, defaults; one fresh process per row, baseline and this code "
              "alternating."), "",
             "| run | code | frames/s | mean objective | PA-MPJPE (mm) | outer iterations |",
             "|---|---|---|---|---|---|"]
    for i, r in enumerate(doc["runs"]):
        lines.append(f"| {i // 2 + 1} | {r['code']} | {r['frames_per_s']:,.0f} | "
                     f"{r['objective']:.6f} | {r['pa_mpjpe_mm']:.2f} | "
                     f"{r['mean_iterations']:.2f} |")
    return "\n".join([*lines, ""])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--baseline", type=Path, required=True, help="a checkout of other code")
    ap.add_argument("--frames", type=int, default=10_000)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--out", type=Path, default=RESULTS / "side_by_side.json")
    args = ap.parse_args(argv)
    names = {args.baseline: f"baseline {_report.short_rev(args.baseline)}",
             REPO: f"this code {_report.short_rev(REPO)}"}
    runs = []
    x2d, gt = gpu.frames(args.frames)
    with tempfile.TemporaryDirectory() as tmp:
        inputs = Path(tmp) / "frames.npz"
        np.savez(inputs, x2d=x2d, gt=gt)
        for _ in range(args.repeats):
            for code in (args.baseline, REPO):
                runs.append({"code": names[code], **run(code, inputs)})
                print(json.dumps(runs[-1]), flush=True)
    doc = {"command": " ".join(["python -m benchmarks.side_by_side", *(argv or sys.argv[1:])]),
           "hardware": f"{os.cpu_count()}-core {platform.machine()} CPU",
           "date": datetime.date.today().isoformat(), "frames": args.frames, "runs": runs}
    _report.write(doc, args.out, markdown)
    return 0


if __name__ == "__main__":
    sys.exit(main())
