"""The README's Human3.6M commands, run as a user runs them, and what they give on S9.

    python benchmarks/readme_path.py [--data-root ../shared/data] [--work DIR] [--frames 2000]
        [--out benchmarks/results/h36m_readme_path.json] [--dry-run]

Runs the four commands of the README's "Learn, fine-tune and evaluate on Human3.6M" block
through the installed ``sdm`` script, in ``--work`` (default ``benchmarks/cache/readme_path``),
exactly as printed there (``$H`` the data root's ``h36m`` folder): ``sdm learn``, ``sdm
finetune`` (3D alone: virtual cameras), ``sdm learn-start`` and ``sdm eval`` on every S9 frame.
A step whose output file is already in ``--work`` is not rerun (its time comes from
``--work/timings.json``); once a step runs, every later output is made again.
Then ``sdm eval`` of the same dictionary on the reproduction's ``--frames`` S9 frames with
``--init auto|mean``, ``--bone-prior none|dictionary|sequence`` and ``--depth-order
auto|off`` (``--flip-average`` at its default), and with ``--flip-average off`` (the judge at
its default): the settings a user can pick without tuning anything. Writes ``.json``, ``.md``
and ``.png``. About 35 minutes on 2 CPU cores, most of it ``sdm finetune``.

``--dry-run`` prints the commands and runs nothing.
"""

from __future__ import annotations

import argparse
import datetime
import json
import platform
import shlex
import shutil
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks import _report

INITS = ("auto", "mean")
PRIORS = ("none", "dictionary", "sequence")
#: (--depth-order, --flip-average) pairs: each switched off alone
SWITCHES = (("auto", "auto"), ("off", "auto"), ("auto", "off"))


def readme_commands(h: str) -> list[list[str]]:
    """The README block's commands, ``$H`` replaced by ``h``; each writes its last argument."""
    data = f"{h}/positions_3d_10hz.npz"
    return [
        ["sdm", "learn", "--protocol", "h36m", "--data", data, "--out", "h36m.npz"],
        ["sdm", "finetune", "--protocol", "h36m", "--data", data, "--dictionary", "h36m.npz",
         "--out", "h36m_ft.npz"],
        ["sdm", "learn-start", "--protocol", "h36m", "--data", data, "--dictionary",
         "h36m_ft.npz", "--out", "h36m_ft_s.npz"],
        ["sdm", "eval", "--protocol", "h36m", "--data", data, "--cameras", f"{h}/cameras.h5",
         "--dictionary", "h36m_ft_s.npz", "--out", "s9.json"],
    ]


def variant_commands(h: str, frames: int) -> list[tuple[dict, list[str]]]:
    """``(settings, command)`` for every start, prior and :data:`SWITCHES` pair on ``frames`` S9
    frames."""
    out = []
    for init in INITS:
        for prior in PRIORS:
            for judge, flip in SWITCHES:
                key = {"init": init, "bone_prior": prior, "depth_order": judge,
                       "flip_average": flip}
                out.append((key, ["sdm", "eval", "--protocol", "h36m", "--data",
                                  f"{h}/positions_3d_10hz.npz", "--cameras", f"{h}/cameras.h5",
                                  "--subjects", "S9", "--max-frames", str(frames),
                                  "--dictionary", "h36m_ft_s.npz", "--init", init,
                                  "--bone-prior", prior, "--depth-order", judge,
                                  "--flip-average", flip, "--out",
                                  f"s9_{init}_{prior}_{judge}_{flip}.json"]))
    return out


def _run(cmd: list[str], work: Path, log) -> float | None:
    """Run ``cmd`` in ``work`` unless its output exists; its wall time (kept in
    ``work/timings.json`` for a later reuse), or None if it was never timed."""
    timings = work / "timings.json"
    known = json.loads(timings.read_text()) if timings.is_file() else {}
    if (work / cmd[-1]).is_file():
        print(f"[reuse] {work / cmd[-1]}", flush=True)
        return known.get(cmd[-1])
    print("[run]", shlex.join(cmd), flush=True)
    t = time.perf_counter()
    subprocess.run(cmd, cwd=work, check=True, stdout=log, stderr=subprocess.STDOUT)
    known[cmd[-1]] = round(time.perf_counter() - t, 1)
    timings.write_text(json.dumps(known, indent=1) + "\n")
    return known[cmd[-1]]


def run_all(commands: list[list[str]], work: Path) -> list[float | None]:
    """Run each command in ``work`` in order (:func:`_run`: an existing output is reused), its
    output appended to ``work/log.txt``; once one runs, every later output is made again, since
    each command may read the ones before. Returns the wall times."""
    walls = []
    with open(work / "log.txt", "a") as log:
        for i, cmd in enumerate(commands):
            fresh = not (work / cmd[-1]).is_file()
            walls.append(_run(cmd, work, log))
            if fresh:
                for later in commands[i + 1:]:
                    (work / later[-1]).unlink(missing_ok=True)
    return walls


def _row(settings: dict, result: dict, wall) -> dict:
    a = result["action_average"]
    return {**settings, "frames": result["frames"],
            "pa_mpjpe_mm": round(a["pa_mpjpe_mm"], 2), "n_mpjpe_mm": round(a["n_mpjpe_mm"], 2),
            "mpjpe_mm": round(a["mpjpe_mm"], 2), "wall_s": wall}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data-root", type=Path, default=REPO.parent / "shared" / "data")
    ap.add_argument("--work", type=Path, default=REPO / "benchmarks" / "cache" / "readme_path")
    ap.add_argument("--frames", type=int, default=2000)
    ap.add_argument("--out", type=Path,
                    default=REPO / "benchmarks" / "results" / "h36m_readme_path.json")
    ap.add_argument("--dry-run", action="store_true", help="print the commands, run nothing")
    args = ap.parse_args(argv)
    h = str((args.data_root / "h36m").resolve())
    steps = readme_commands(h)
    variants = variant_commands(h, args.frames)
    if args.dry_run:
        for cmd in steps + [c for _, c in variants]:
            print(shlex.join(cmd))
        return 0
    for name in ("positions_3d_10hz.npz", "cameras.h5"):
        if not (Path(h) / name).is_file():
            raise SystemExit(f"{h}/{name} not found (--data-root names the folder holding h36m/)")
    if shutil.which("sdm") is None:
        raise SystemExit("the sdm script is not on PATH: pip install -e . first")
    args.work.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    walls = run_all(steps + [c for _, c in variants], args.work)
    rows = [_row(settings, json.loads((args.work / cmd[-1]).read_text()), wall)
            for (settings, cmd), wall in zip(variants, walls[len(steps):], strict=True)]
    walls = walls[:len(steps)]
    full = json.loads((args.work / steps[-1][-1]).read_text())
    doc = {"command": "python benchmarks/readme_path.py"
                      + ("" if args.frames == 2000 else f" --frames {args.frames}"),
           "date": datetime.date.today().isoformat(), "commit": _report.short_rev(REPO),
           "machine": platform.processor() or platform.machine(),
           "steps": [{"command": shlex.join(c).replace(h, "$H"), "wall_s": w}
                     for c, w in zip(steps, walls, strict=True)],
           "dictionary": _dictionary_summary(args.work / "h36m_ft_s.npz"),
           "readme_eval": _row({"init": "auto", "bone_prior": "auto", "depth_order": "auto",
                                "flip_average": "auto"}, full, walls[-1]),
           "rows": rows, "wall_s": round(time.perf_counter() - t0, 1)}
    _report.write(doc, args.out, markdown)
    _plot(doc, args.out.with_suffix(".png"))
    return 0


def _dictionary_summary(path: Path) -> dict:
    from sdm_jax import Dictionary

    m = Dictionary.load(path).metadata
    ft = m.get("fine_tuned", {})
    return {"training_set": m.get("training_set"), "solver": m.get("solver"),
            "fine_tuned": {k: ft.get(k) for k in ("cameras", "train_subjects", "steps",
                                                   "best_step", "train_frames")},
            "camera_start_subjects": m.get("camera_start", {}).get("subjects"),
            "depth_order_subjects": m.get("depth_order", {}).get("subjects")}


def markdown(doc: dict) -> str:
    lines = ["# The README's Human3.6M commands on S9", "",
             (f"`{doc['command']}` ({doc['date']}, commit {doc['commit']}, {doc['machine']}, "
              "2 CPU cores): the README's four commands through the installed `sdm` script, "
              "`H=../shared/data/h36m`, in one work folder:"), ""]
    for s in doc["steps"]:
        lines.append(f"    {s['command']}" + ("" if s["wall_s"] is None
                                                 else f"    # {s['wall_s']:.0f} s"))
    r = doc["readme_eval"]
    lines += ["", (f"The last command, every S9 frame ({r['frames']}): PA-MPJPE {r['pa_mpjpe_mm']}"
                   f" mm, N-MPJPE {r['n_mpjpe_mm']}, MPJPE {r['mpjpe_mm']} (action averages). "
                   "Nothing is tuned on S9: alpha/beta, the bone prior (`auto`: the dictionary's "
                   "training proportions) and its weight, the judge's threshold and the flip "
                   "average are the defaults, chosen on S8."), "",
              (f"The same dictionary on the reproduction's {doc['rows'][0]['frames']} S9 frames, "
               "`sdm eval --subjects S9 --max-frames N` with `--init`, `--bone-prior`, "
               "`--depth-order` and `--flip-average` (PA-MPJPE / N-MPJPE, action averages, "
               "mm):"), "",
              ("| start | bone prior | defaults (judge and flip average `auto`) | judge off | "
               "flip average off |"), "|---|---|---|---|---|"]
    by = {_key(x): x for x in doc["rows"]}
    names = {"auto": "learned (`auto`)", "mean": "mean shape"}
    for init in INITS:
        for prior in PRIORS:
            cells = [by[(init, prior, *sw)] for sw in SWITCHES]
            lines.append(f"| {names[init]} | {prior} | "
                         + " | ".join(f"{c['pa_mpjpe_mm']} / {c['n_mpjpe_mm']}" for c in cells)
                         + " |")
    lines += ["", f"Dictionary: `{json.dumps(doc['dictionary'])}`"]
    return "\n".join(lines) + "\n"


def _key(row: dict) -> tuple:
    return (row["init"], row["bone_prior"], row["depth_order"], row["flip_average"])


def _plot(doc: dict, path: Path) -> None:
    """Bars: S9 PA-MPJPE per start and bone prior, the defaults and each switch off."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    by = {_key(x): x["pa_mpjpe_mm"] for x in doc["rows"]}
    keys = [(i, p) for i in INITS for p in PRIORS]
    x = np.arange(len(keys))
    fig, ax = plt.subplots(figsize=(7.5, 3.6))
    labels = ("defaults", "judge off", "flip average off")
    for j, (sw, label) in enumerate(zip(SWITCHES, labels, strict=True)):
        ax.bar(x + (j - 1) * 0.27, [by[(i, p, *sw)] for i, p in keys], 0.27, label=label)
    ax.axhline(43.6, color="k", lw=0.8, ls="--", label="paper, Ours+refined")
    names = {"auto": "learned start", "mean": "mean start"}
    ax.set_xticks(x, [f"{names[i]}\n{p}" for i, p in keys], fontsize=8)
    ax.set_ylabel("PA-MPJPE, mm (S9, action average)")
    ax.set_ylim(min(by.values()) - 4.0, max(by.values()) + 1.0)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    raise SystemExit(main())
