"""What the bone prior's refinement costs and what fewer of its iterations lose.

    python -m benchmarks.bone_budget --dictionary D.npz --data positions_3d_10hz.npz
        --cameras cameras.h5 [--subjects S8] [--frames 2000] [--iterations 25 50 100 200]
        [--flip-average auto|on|off] [--repeats 30] [--rounds 2]

For each ``bone_iterations`` (MFISTA iterations of each of the refinement's four code updates,
``LiftOptions.bone_iterations``; the default is :data:`sdm_jax.solvers.bones.ITERATIONS`) the
validation frames are scored with the dictionary's defaults otherwise (``protocols.evaluate``:
learned start, depth judge, flip average as the dictionary records them) and timed once
compiled; one frame is timed too (median of ``--repeats`` calls, the settings alternating
call by call). A row without the prior (``bone_prior=None``) gives what the refinement costs.
``--bone-prior`` chooses the prior (default the dictionary's, ``auto``), ``--flip-average`` the
flip average. Results: ``benchmarks/results/bone_budget.{json,md}``.
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

from benchmarks import _report

RESULTS = Path(__file__).resolve().parent / "results"


def one_frame_ms(x, d, settings: list[dict], repeats: int) -> list[float]:
    """Median milliseconds of ``lift`` on one frame of ``x`` ``(F, 2, P)`` once compiled, per
    setting: the frames are taken in turn and the settings alternate call by call, so a drift
    of the machine's speed reaches every setting alike."""
    from sdm_jax import lift

    for options in settings:
        lift(x[:1], d, **options)
    ms = [[] for _ in settings]
    for i in range(repeats):
        for options, out in zip(settings, ms, strict=True):
            t = time.perf_counter()
            lift(x[i % len(x)][None], d, **options)
            out.append(1e3 * (time.perf_counter() - t))
    return [float(np.median(m)) for m in ms]


def measure(ps, d, options: dict) -> dict:
    from sdm_jax import protocols

    protocols.evaluate(ps, d, lift_options=options)         # compiles this setting's programs
    r = protocols.evaluate(ps, d, lift_options=options)
    return {"options": dict(options),
            "action_average_mm": r["action_average"]["pa_mpjpe_mm"],
            "frame_mean_mm": r["pa_mpjpe_mm"], "lift_s": r["lift_time_s"]}


def best_of(rounds: list[list[dict]]) -> list[dict]:
    """Each setting's row with the lowest of its times over the rounds (the machine's speed
    drifts between minutes; the errors are the same in every round)."""
    rows = []
    for same in zip(*rounds, strict=True):
        row = dict(same[0])
        for k in ("lift_s", "one_frame_ms"):
            row[k] = min(r[k] for r in same)
        rows.append(row)
    return rows


def markdown(res: dict) -> str:
    lines = [*_report.heading("The bone prior's refinement: iterations against accuracy and "
                              "time", res),
             res["setting"], "",
             ("| bone prior | iterations per code update | PA-MPJPE action average (frame "
              f"mean) | {res['frames']} frames, s | one frame, ms |"), "|---|---|---|---|---|"]
    for r in res["rows"]:
        o = r["options"]
        lines.append(f"| {o['bone_prior']} | {o.get('bone_iterations', '-')} | {r['action_average_mm']:.2f} "
                     f"({r['frame_mean_mm']:.2f}) | {r['lift_s']:.1f} | "
                     f"{r['one_frame_ms']:.1f} |")
    return "\n".join(lines + [""])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dictionary", type=Path, required=True)
    ap.add_argument("--protocol", default="h36m")
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--cameras", type=Path, default=None)
    ap.add_argument("--subjects", nargs="+", default=None,
                    help="validation subjects (default S8), cmu: one split (default train)")
    ap.add_argument("--frames", type=int, default=2000)
    ap.add_argument("--iterations", type=int, nargs="+", default=[25, 50, 100, 200])
    ap.add_argument("--bone-prior", default="auto")
    ap.add_argument("--flip-average", choices=("auto", "on", "off"), default="auto",
                    help="the flip average (default: as the dictionary records)")
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--rounds", type=int, default=2,
                    help="every setting is measured once per round; each time is the lowest")
    ap.add_argument("--out", type=Path, default=RESULTS / "bone_budget.json")
    args = ap.parse_args(argv)
    if min(args.iterations) < 1 or min(args.frames, args.repeats, args.rounds) < 1:
        ap.error("--iterations, --frames, --repeats and --rounds must be positive")

    from sdm_jax import Dictionary, protocols

    d = Dictionary.load(args.dictionary)
    kw = {"cameras": str(args.cameras)} if args.cameras is not None else {}
    if args.protocol == "cmu":
        args.subjects = args.subjects or ["train"]
        kw["split"] = args.subjects[0]
    else:
        args.subjects = kw["subjects"] = args.subjects or ["S8"]
    ps = protocols.build_protocol(args.protocol, data=str(args.data), max_frames=args.frames,
                                  **kw)
    flip = {"auto": {}, "on": {"flip_average": True}, "off": {"flip_average": False}}[
        args.flip_average]
    settings = [{"bone_prior": None, **flip}] + [
        {"bone_prior": args.bone_prior, "bone_iterations": n, **flip} for n in args.iterations]
    rounds = []
    for _ in range(args.rounds):
        rows = [measure(ps, d, o) for o in settings]
        for r, ms in zip(rows, one_frame_ms(ps.x2d, d, settings, args.repeats), strict=True):
            r["one_frame_ms"] = ms
        rounds.append(rows)
        print(rows, flush=True)
    rows = best_of(rounds)
    doc = {"command": " ".join(["python -m benchmarks.bone_budget",
                                *(sys.argv[1:] if argv is None else argv)]),
           "hardware": f"{os.cpu_count()}-core {platform.machine()} CPU",
           "date": datetime.date.today().isoformat(), "frames": ps.num_frames,
           "setting": (f"{ps.num_frames} {args.protocol} frames of {', '.join(args.subjects)}, "
                       f"ground-truth 2D; dictionary `{args.dictionary.name}`, flip average "
                       f"{args.flip_average}, its defaults otherwise (start, depth judge). Times "
                       "once compiled: the lift of every frame, and one frame (median of "
                       f"{args.repeats} calls), the lower of {args.rounds} rounds."),
           "rows": rows}
    _report.write(doc, args.out, markdown)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
