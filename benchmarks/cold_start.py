"""Cold start and latency: how long a user waits for ``sdm lift``, and one frame once compiled.

    python -m benchmarks.cold_start [--frames 100] [--repeats 50]

Three numbers, on the shipped ``cmu15`` SDM dictionary with its recorded alpha/beta and the
default start (``init="auto"``, the mean-shape camera):

* ``sdm lift`` of ``--frames`` frames (the shipped CMU walking example, tiled) in a fresh
  process with an empty XLA cache (``SDM_JAX_CACHE`` pointed at a new folder): what a first
  run costs, nearly all of it compiling;
* the same command again, with the cache that run wrote: every later run;
* ``sdm_jax.lift`` of one frame in a process that has lifted one frame before (median and 90th
  percentile of ``--repeats`` calls): the latency of real-time use.

``python -c "import sdm_jax"`` is timed too, the floor of any command. Results go to
``benchmarks/results/cold_start.{json,md}``.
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
import time
from pathlib import Path

import numpy as np

RESULTS = Path(__file__).resolve().parent / "results"
EXAMPLE = Path(__file__).resolve().parents[1] / "sdm_jax" / "assets" / "example_cmu_walking.npz"


def _timed(cmd, env) -> float:
    t = time.perf_counter()
    subprocess.run(cmd, env=env, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    return time.perf_counter() - t


def command_times(frames: int, work: Path) -> dict:
    """Wall seconds of ``import sdm_jax`` and of a first and a second ``sdm lift`` run."""
    x = np.load(EXAMPLE)["x2d"]
    x = np.concatenate([x] * (-(-frames // len(x))))[:frames].astype(np.float32)
    inp, out = work / "frames.npy", work / "poses.npz"
    np.save(inp, x)
    env = dict(os.environ, SDM_JAX_CACHE=str(work / "xla"), MPLBACKEND="Agg")
    lift_cmd = ["sdm", "lift", str(inp), "--out", str(out), "--quiet"]
    res = {"import_s": _timed([sys.executable, "-c", "import sdm_jax"], env),
           "first_lift_s": _timed(lift_cmd, env)}
    res["repeat_lift_s"] = _timed(lift_cmd, env)
    with np.load(out) as r:
        res["output_frames"] = int(r["pose3d"].shape[0])
    return res


def one_frame_latency(repeats: int) -> dict:
    """Median and 90th percentile milliseconds of ``lift`` on one frame, once compiled."""
    import sdm_jax

    d = sdm_jax.Dictionary.default("sdm")
    x = np.load(EXAMPLE)["x2d"].astype(np.float32)
    sdm_jax.lift(x[:1], d)   # compiles (or loads) the one-frame programs
    ms = []
    for i in range(repeats):
        t = time.perf_counter()
        sdm_jax.lift(x[i % len(x)][None], d)
        ms.append(1e3 * (time.perf_counter() - t))
    return {"one_frame_ms_median": float(np.median(ms)),
            "one_frame_ms_p90": float(np.percentile(ms, 90)), "repeats": repeats}


def markdown(res: dict) -> str:
    r = res["results"]
    return "\n".join([
        "# Cold start and one-frame latency",
        "",
        f"Command: `{res['command']}`; {res['hardware']}; {res['date']}.",
        (f"Input: {r['output_frames']} frames of the shipped CMU walking example, shipped `cmu15` "
        "SDM dictionary, default settings (`init=auto`: the mean-shape camera)."),
        "",
        "| what | time |",
        "|---|---|",
        f"| `python -c \"import sdm_jax\"` | {r['import_s']:.1f} s |",
        (f"| first `sdm lift` ({r['output_frames']} frames, empty XLA cache) | "
        f"{r['first_lift_s']:.1f} s |"),
        f"| the same command again (programs from the cache) | {r['repeat_lift_s']:.1f} s |",
        (f"| `lift` of one frame, compiled (median / 90th percentile of {r['repeats']}) | "
        f"{r['one_frame_ms_median']:.1f} / {r['one_frame_ms_p90']:.1f} ms |"),
        "",
    ])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--repeats", type=int, default=50)
    ap.add_argument("--out", type=Path, default=RESULTS / "cold_start.json")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        res = command_times(args.frames, Path(tmp))
    res.update(one_frame_latency(args.repeats))
    doc = {"command": " ".join(["python -m benchmarks.cold_start", *(argv or sys.argv[1:])]),
           "hardware": f"{os.cpu_count()}-core {platform.machine()} CPU",
           "date": datetime.date.today().isoformat(), "results": res}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(doc, indent=2) + "\n")
    args.out.with_suffix(".md").write_text(markdown(doc))
    print(markdown(doc))
    return 0


if __name__ == "__main__":
    sys.exit(main())
