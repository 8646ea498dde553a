"""Latency of small batches: ``lift`` of 1, 2, 3, 10 and 100 frames once compiled, with the
flip average off and on.

    python -m benchmarks.small_batches [--dictionary D.npz] [--protocol h36m --data FILE
        --cameras FILE --subjects S8] [--sizes 1 2 3 10 100] [--repeats 20] [--rounds 2]
        [--baseline DIR]

Real-time use lifts one frame at a time (two with the flip average: the frame and its mirror
image), a video tool a few, ``sdm lift --people all`` one per person. Each size is lifted
``--repeats`` times in a process that has lifted that size before (the median and the 90th
percentile are reported), with the dictionary's defaults (``init="auto"``, ``bone_prior="auto"``)
and ``flip_average=False`` / ``True``. The input is the shipped CMU walking example with the
shipped SDM dictionary, or, with ``--data``, a protocol's frames (``build_protocol``) for
``--dictionary``. ``--baseline DIR`` (a checkout of other code) is measured the same way, in
processes of its own. Each of ``--rounds`` rounds measures the baseline, then this code, in
fresh processes; a cell reports the round with the lower median (this machine's speed drifts
by tens of percent within minutes). Results go to ``benchmarks/results/small_batches.{json,md}``.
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

from benchmarks import _report
from benchmarks.cold_start import EXAMPLE, _env

RESULTS = Path(__file__).resolve().parent / "results"

_MEASURE = """
import json, sys, time
import numpy as np
import sdm_jax
path, x2d, sizes, repeats = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4])
d = sdm_jax.Dictionary.default("sdm") if path == "default" else sdm_jax.Dictionary.load(path)
x = np.load(x2d)
out = {}
for flip in (False, True):
    for n in map(int, sizes.split(",")):
        sdm_jax.lift(x[:n], d, flip_average=flip)   # compiles (or loads) this size's programs
        ms = []
        for i in range(repeats):
            part = np.take(x, np.arange(i * n, (i + 1) * n), axis=0, mode="wrap")
            t = time.perf_counter()
            sdm_jax.lift(part, d, flip_average=flip)
            ms.append(1e3 * (time.perf_counter() - t))
        out[f"{'on' if flip else 'off'} {n}"] = [float(np.median(ms)), float(np.percentile(ms, 90))]
print(json.dumps(out))
"""


def best(rounds: list[dict]) -> dict:
    """Per cell, the ``[median, p90]`` of the round with the lowest median."""
    return {k: min((r[k] for r in rounds), key=lambda v: v[0]) for k in rounds[0]}


def measure(dictionary: str, x2d: Path, sizes, repeats: int, code: Path | None = None) -> dict:
    """``{"off N" | "on N": [median ms, 90th percentile ms]}`` for each size ``N``, in a fresh
    process (of the package in ``code``, a checkout, when given)."""
    out = subprocess.run([sys.executable, "-c", _MEASURE, dictionary, str(x2d),
                          ",".join(map(str, sizes)), str(repeats)],
                         env=_env(code), cwd=tempfile.gettempdir(), check=True,
                         capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def frames(args) -> tuple[np.ndarray, str]:
    """The input 2D ``(F, 2, P)`` float32 and a line saying what it is."""
    if args.data is None:
        x = np.load(EXAMPLE)["x2d"].astype(np.float32)
        return x, f"the shipped CMU walking example ({len(x)} frames, repeated as needed)"
    from sdm_jax import protocols
    kw = {"cameras": str(args.cameras)} if args.cameras is not None else {}
    ps = protocols.build_protocol(args.protocol, data=str(args.data), subjects=args.subjects,
                                  max_frames=max(args.sizes) * args.repeats, **kw)
    return ps.x2d.astype(np.float32), (f"{ps.num_frames} {args.protocol} frames of "
                                       f"{', '.join(args.subjects)}")


def markdown(res: dict) -> str:
    r, base = res["results"], res.get("baseline")
    head = ["frames", "flip average off", "on"]
    if base is not None:
        head = ["frames", f"off, baseline ({base['code']})", "off, this code",
                "on, baseline", "on, this code"]
    lines = ["# Latency of small batches", "",
             f"Command: `{res['command']}`; {res['hardware']}; {res['date']}.",
             (f"Input: {res['input']}; dictionary: {res['dictionary']}, its defaults "
              f"otherwise. Milliseconds per `lift` call once compiled, median / 90th "
              f"percentile of {res['repeats']} calls, the better of {res['rounds']} rounds."), "",
             "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]

    def cell(table, key):
        return "{:.1f} / {:.1f}".format(*table[key])

    for n in res["sizes"]:
        if base is None:
            cells = [cell(r, f"off {n}"), cell(r, f"on {n}")]
        else:
            b = base["results"]
            cells = [cell(b, f"off {n}"), cell(r, f"off {n}"), cell(b, f"on {n}"),
                     cell(r, f"on {n}")]
        lines.append(f"| {n} | " + " | ".join(cells) + " |")
    return "\n".join(lines + [""])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dictionary", default=None, help="an .npz dictionary (default: shipped)")
    ap.add_argument("--protocol", default="h36m", choices=("h36m", "humaneva", "cmu"))
    ap.add_argument("--data", type=Path, default=None, help="the protocol's 3D file")
    ap.add_argument("--cameras", type=Path, default=None)
    ap.add_argument("--subjects", nargs="+", default=["S8"])
    ap.add_argument("--sizes", type=int, nargs="+", default=[1, 2, 3, 10, 100])
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--baseline", type=Path, default=None,
                    help="a checkout of other code, measured the same way first")
    ap.add_argument("--out", type=Path, default=RESULTS / "small_batches.json")
    args = ap.parse_args(argv)
    if args.data is not None and args.dictionary is None:
        ap.error("--data needs --dictionary (the shipped one has the cmu15 skeleton)")
    x, what = frames(args)
    dictionary = "default" if args.dictionary is None else str(Path(args.dictionary).resolve())
    doc = {"command": " ".join(["python -m benchmarks.small_batches", *(argv or sys.argv[1:])]),
           "hardware": f"{os.cpu_count()}-core {platform.machine()} CPU",
           "date": datetime.date.today().isoformat(), "input": what,
           "dictionary": ("the shipped `cmu15` SDM dictionary" if args.dictionary is None
                          else f"`{Path(args.dictionary).name}`"),
           "sizes": args.sizes, "repeats": args.repeats, "rounds": args.rounds}
    runs = {"baseline": [], "results": []}
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "x2d.npy"
        np.save(path, x)
        for _ in range(args.rounds):
            if args.baseline is not None:
                runs["baseline"].append(measure(dictionary, path, args.sizes, args.repeats,
                                                args.baseline))
            runs["results"].append(measure(dictionary, path, args.sizes, args.repeats))
    if args.baseline is not None:
        doc["baseline"] = {"code": f"commit {_report.short_rev(args.baseline)}",
                           "results": best(runs["baseline"]), "rounds": runs["baseline"]}
    doc["results"], doc["each_round"] = best(runs["results"]), runs["results"]
    _report.write(doc, args.out, markdown)
    return 0


if __name__ == "__main__":
    sys.exit(main())
