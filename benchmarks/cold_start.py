"""Cold start and latency: how long a user waits for ``sdm lift``, and one frame once compiled.

    python -m benchmarks.cold_start [--frames 100] [--repeats 50] [--baseline DIR]

Three numbers, on the shipped ``cmu15`` SDM dictionary with its recorded alpha/beta and the
default start (``init="auto"``: the learned start camera the file holds since commit 379d909,
the mean-shape camera before):

* ``sdm lift`` of ``--frames`` frames (the shipped CMU walking example, tiled) in a fresh
  process with an empty XLA cache (``SDM_JAX_CACHE`` pointed at a new folder): what a first
  run costs, nearly all of it compiling;
* the same command again, with the cache that run wrote: every later run;
* ``sdm_jax.lift`` of one frame in a process that has lifted one frame before (median and 90th
  percentile of ``--repeats`` calls): the latency of real-time use.

``python -c "import sdm_jax"`` is timed too, the floor of any command. ``--baseline DIR`` (a
checkout of another commit, e.g. ``git worktree add /tmp/base HEAD~3``) measures that code the
same way first (``PYTHONPATH=DIR``), for a side-by-side comparison on the same machine in one
run. Results go to ``benchmarks/results/cold_start.{json,md}``.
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

from benchmarks import _report

RESULTS = Path(__file__).resolve().parent / "results"
EXAMPLE = Path(__file__).resolve().parents[1] / "sdm_jax" / "assets" / "example_cmu_walking.npz"


def _timed(cmd, env, cwd) -> float:
    t = time.perf_counter()
    subprocess.run(cmd, env=env, cwd=cwd, check=True, stdout=subprocess.DEVNULL,
                   stderr=subprocess.PIPE)
    return time.perf_counter() - t


def command_times(frames: int, work: Path, code: Path | None = None) -> dict:
    """Wall seconds of ``import sdm_jax`` and of a first and a second ``sdm lift`` run (of the
    package in ``code``, a checkout, when given)."""
    x = np.load(EXAMPLE)["x2d"]
    x = np.concatenate([x] * (-(-frames // len(x))))[:frames].astype(np.float32)
    inp, out = work / "frames.npy", work / "poses.npz"
    np.save(inp, x)
    env = _env(code, SDM_JAX_CACHE=str(work / "xla"), MPLBACKEND="Agg")
    lift_cmd = ["sdm", "lift", str(inp), "--out", str(out), "--quiet"]
    # run from the scratch folder: `python -c` puts the working directory first on sys.path,
    # which would import a checkout found there instead of the one measured
    res = {"import_s": _timed([sys.executable, "-c", "import sdm_jax"], env, work),
           "first_lift_s": _timed(lift_cmd, env, work)}
    res["repeat_lift_s"] = _timed(lift_cmd, env, work)
    with np.load(out) as r:
        res["output_frames"] = int(r["pose3d"].shape[0])
    return res


def _env(code: Path | None, **extra) -> dict:
    env = dict(os.environ, **extra)
    if code is not None:   # that checkout's sdm_jax, and the console script runs it too
        env["PYTHONPATH"] = os.pathsep.join([str(code), env.get("PYTHONPATH", "")])
    return env


_LATENCY = """
import json, sys, time
import numpy as np
import sdm_jax
d = sdm_jax.Dictionary.default("sdm")
x = np.load(sys.argv[1])["x2d"].astype(np.float32)
sdm_jax.lift(x[:1], d)   # compiles (or loads) the one-frame programs
ms = []
for i in range(int(sys.argv[2])):
    t = time.perf_counter()
    sdm_jax.lift(x[i % len(x)][None], d)
    ms.append(1e3 * (time.perf_counter() - t))
print(json.dumps({"one_frame_ms_median": float(np.median(ms)),
                  "one_frame_ms_p90": float(np.percentile(ms, 90))}))
"""


def one_frame_latency(repeats: int, code: Path | None = None) -> dict:
    """Median and 90th percentile milliseconds of ``lift`` on one frame, once compiled (in a
    fresh process of its own, without a persistent cache)."""
    out = subprocess.run([sys.executable, "-c", _LATENCY, str(EXAMPLE), str(repeats)],
                         env=_env(code), cwd=tempfile.gettempdir(), check=True,
                         capture_output=True, text=True).stdout
    return {**json.loads(out.strip().splitlines()[-1]), "repeats": repeats}


def measure(frames: int, repeats: int, code: Path | None = None) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        res = command_times(frames, Path(tmp), code)
    res.update(one_frame_latency(repeats, code))
    return res


def markdown(res: dict) -> str:
    r, base = res["results"], res.get("baseline")
    cols = ["what", "time"] if base is None else ["what", f"baseline ({base['code']})", "this code"]

    def row(label, key, fmt, unit):
        cells = [fmt.format(r[key]) + unit]
        if base is not None:
            cells.insert(0, fmt.format(base["results"][key]) + unit)
        return f"| {label} | " + " | ".join(cells) + " |"

    lat = (f"`lift` of one frame, compiled (median / 90th percentile of {r['repeats']})")
    lines = [
        "# Cold start and one-frame latency",
        "",
        f"Command: `{res['command']}`; {res['hardware']}; {res['date']}.",
        (f"Input: {r['output_frames']} frames of the shipped CMU walking example, shipped `cmu15` "
         "SDM dictionary, default settings (`init=auto`: the learned start camera where the "
         "shipped file holds one, as since commit 379d909, else the mean-shape camera)."),
        "",
        "| " + " | ".join(cols) + " |",
        "|" + "---|" * len(cols),
        row('`python -c "import sdm_jax"`', "import_s", "{:.1f}", " s"),
        row(f"first `sdm lift` ({r['output_frames']} frames, empty XLA cache)", "first_lift_s",
            "{:.1f}", " s"),
        row("the same command again (programs from the cache)", "repeat_lift_s", "{:.1f}", " s"),
    ]
    cells = [f"{r['one_frame_ms_median']:.1f} / {r['one_frame_ms_p90']:.1f} ms"]
    if base is not None:
        b = base["results"]
        cells.insert(0, f"{b['one_frame_ms_median']:.1f} / {b['one_frame_ms_p90']:.1f} ms")
    lines += [f"| {lat} | " + " | ".join(cells) + " |", ""]
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--repeats", type=int, default=50)
    ap.add_argument("--baseline", type=Path, default=None,
                    help="a checkout of other code, measured the same way first")
    ap.add_argument("--out", type=Path, default=RESULTS / "cold_start.json")
    args = ap.parse_args(argv)
    doc = {"command": " ".join(["python -m benchmarks.cold_start", *(argv or sys.argv[1:])]),
           "hardware": f"{os.cpu_count()}-core {platform.machine()} CPU",
           "date": datetime.date.today().isoformat()}
    if args.baseline is not None:
        doc["baseline"] = {"code": f"commit {_report.short_rev(args.baseline)}",
                           "results": measure(args.frames, args.repeats, args.baseline)}
    doc["results"] = measure(args.frames, args.repeats)
    _report.write(doc, args.out, markdown)
    return 0


if __name__ == "__main__":
    sys.exit(main())
