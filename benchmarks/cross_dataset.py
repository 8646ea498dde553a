"""CMU-learned dictionaries on three datasets: the shipped default against joint-definition jitter.

    python benchmarks/cross_dataset.py [--data-root ../shared/data] [--out benchmarks/results]
        [--extra NAME=PATH ...]

Learns, with ``sdm learn`` on the CMU train split (the shipped dictionary's optimiser settings:
1,500 Adam steps of 256 poses at 3e-3; the recipe's recorded alpha 0.03, beta 3):

* ``learned``: the CMU poses alone (the control);
* ``jitter2``: plus 2 copies of every pose under random joint definitions
  (``--jitter-definitions 2``, :mod:`sdm_jax.augment`);
* ``jitter2_K316``: the same with twice the atoms.

Each of them, the shipped ``cmu15_sdm.npz`` and every ``--extra`` dictionary is lifted with its
recorded alpha/beta from the mean-shape start (what ``sdm eval --dictionary D`` does) on
ground-truth 2D of

* validation sets (the choice is made here): 1,000 frames each of the CMU train split,
  Human3.6M S8 (a training subject) and HumanEva-I Train S1-S3;
* test sets: 2,000 frames of the CMU test split and of Human3.6M S9, all 2,509 HumanEva-I
  Validate frames (camera C1).

Writes ``cross_dataset.json``, ``cross_dataset.md`` and ``cross_dataset.png``. About 8 minutes on
2 CPU cores (3 when the learned dictionaries are already in ``--work``).
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

LEARN_FLAGS = ["--K", "158", "--steps", "1500", "--batch-size", "256", "--lr", "3e-3"]
VARIANTS = {"learned": [], "jitter2": ["--jitter-definitions", "2"],
            "jitter2_K316": ["--jitter-definitions", "2", "--K", "316"]}


def sets(root: Path) -> dict:
    """``{name: (split, protocol, build options)}``."""
    cmu = root / "cmu" / "positions_3d.npz"
    h36m = {"data": root / "h36m" / "positions_3d_10hz.npz",
            "cameras": root / "h36m" / "cameras.h5"}
    he = {"data": root / "humaneva" / "data_3d_humaneva15.npz", "allow_pickle": True}
    return {
        "CMU train": ("validation", "cmu", {"data": cmu, "split": "train", "max_frames": 1000}),
        "H3.6M S8": ("validation", "h36m", {**h36m, "subjects": ["S8"], "max_frames": 1000}),
        "HumanEva Train": ("validation", "humaneva",
                           {**he, "subjects": ["Train/S1", "Train/S2", "Train/S3"],
                            "max_frames": 1000}),
        "CMU test": ("test", "cmu", {"data": cmu, "split": "test", "max_frames": 2000}),
        "H3.6M S9": ("test", "h36m", {**h36m, "subjects": ["S9"], "max_frames": 2000}),
        "HumanEva Validate": ("test", "humaneva", dict(he)),
    }


def learn(root: Path, work: Path) -> dict:
    from sdm_jax.cli import main

    paths = {}
    for name, flags in VARIANTS.items():
        path = work / f"cmu15_{name}.npz"
        if not path.is_file():
            rc = main(["learn", "--protocol", "cmu", "--data", str(root / "cmu" /
                                                                    "positions_3d.npz"),
                       *LEARN_FLAGS, *flags, "--quiet", "--out", str(path)])
            if rc:
                raise SystemExit(f"sdm learn failed for {name}")
        paths[name] = path
    return paths


def plot(report: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(report["dictionaries"])
    tests = [s for s, v in report["sets"].items() if v["role"] == "test"]
    fig, ax = plt.subplots(figsize=(8, 3.8))
    w = 0.8 / len(names)
    for i, n in enumerate(names):
        vals = [report["results"][n][s]["pa_mpjpe_mm"] for s in tests]
        ax.bar(np.arange(len(tests)) + (i - (len(names) - 1) / 2) * w, vals, w, label=n)
    ax.set_xticks(np.arange(len(tests)), tests)
    ax.set_ylabel("PA-MPJPE, action average (mm)")
    ax.set_title("CMU-learned dictionaries on three datasets (ground-truth 2D)")
    ax.legend(fontsize=8)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def table(report: dict) -> str:
    names = list(report["dictionaries"])
    lines = []
    for split in ("validation", "test"):
        cols = [s for s, v in report["sets"].items() if v["role"] == split]
        lines += [f"**{split}** (PA-MPJPE, action average, mm; pelvis PA error in brackets)", "",
                  "| dictionary | alpha | beta | " + " | ".join(cols) + " | mean |",
                  "|---|---|---|" + "---|" * (len(cols) + 1)]
        for n in names:
            r = report["results"][n]
            vals = [r[c]["pa_mpjpe_mm"] for c in cols]
            cells = [f"{r[c]['pa_mpjpe_mm']:.1f} ({r[c]['pelvis_pa_mm']:.0f})" for c in cols]
            hp = report["dictionaries"][n]
            lines.append(f"| {n} | {hp['alpha']:g} | {hp['beta']:g} | " + " | ".join(cells)
                         + f" | {np.mean(vals):.1f} |")
        lines.append("")
    lines += ["**dictionaries**", ""]
    for n, hp in report["dictionaries"].items():
        what = f"K = Kv = {hp['K']}; learned on {hp['training_set']}"
        ft = hp["fine_tuned"]
        if ft:
            vc = ft.get("virtual_cameras") or {}
            what += (f"; then `sdm finetune --protocol {ft['protocol']}` ({ft['cameras']} "
                     f"cameras, {ft['steps']} steps, {ft['train_frames']} frames"
                     + (", --jitter-definitions" if vc.get("jitter_definitions") else "") + ")")
        lines.append(f"* `{n}`: {what}.")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    shared = Path(os.environ.get("SDM_SHARED", REPO.parent / "shared"))
    ap.add_argument("--data-root", type=Path, default=shared / "data")
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results")
    ap.add_argument("--work", type=Path, default=Path("/tmp/sdm_cross_dataset"),
                    help="where the learned dictionaries go (reused when present)")
    ap.add_argument("--extra", nargs="*", default=[], metavar="NAME=PATH",
                    help="more dictionaries to evaluate")
    args = ap.parse_args(argv)

    from sdm_jax import Dictionary
    from sdm_jax.protocols import evaluate

    t0 = time.perf_counter()
    args.work.mkdir(parents=True, exist_ok=True)
    paths = {"shipped": REPO / "sdm_jax" / "assets" / "cmu15_sdm.npz", **learn(args.data_root,
                                                                              args.work)}
    for spec in args.extra:
        name, _, path = spec.partition("=")
        paths[name] = Path(path)
    report = {"command": "python benchmarks/cross_dataset.py " + " ".join(argv or sys.argv[1:]),
              "date": datetime.date.today().isoformat(),
              "machine": f"{platform.machine()}, {os.cpu_count()} cores",
              "init": "auto (mean-shape start)", "two_d": "ground truth",
              "sets": {}, "dictionaries": {}, "results": {}}
    all_sets = sets(args.data_root)
    for s, (split, protocol, opts) in all_sets.items():
        report["sets"][s] = {"role": split, "protocol": protocol,
                             **{k: (str(v) if isinstance(v, Path) else v)
                                for k, v in opts.items()}}
    for name, path in paths.items():
        d = Dictionary.load(path)
        ft = d.metadata.get("fine_tuned")
        report["dictionaries"][name] = {
            "path": str(path), "K": d.K, "Kv": d.Kv,
            **{k: d.hyperparameters[k] for k in ("alpha", "beta")},
            "training_set": d.metadata.get("training_set"),
            "fine_tuned": None if ft is None else {
                k: ft.get(k) for k in ("protocol", "cameras", "steps", "train_frames",
                                       "virtual_cameras")}}
        report["results"][name] = {}
        for s, (_, protocol, opts) in all_sets.items():
            r = evaluate(protocol, d, lift_options={"bone_prior": None, "flip_average": False}, **opts)
            report["results"][name][s] = {
                "pa_mpjpe_mm": r["action_average"]["pa_mpjpe_mm"], "frames": r["frames"],
                "pelvis_pa_mm": r["per_joint"]["pa_mpjpe_mm"]["Pelvis"],
                "lift_time_s": r["lift_time_s"]}
            print(f"{name:14s} {s:18s} {r['action_average']['pa_mpjpe_mm']:6.1f} mm "
                  f"({r['frames']} frames, {r['lift_time_s']:.0f} s)", flush=True)
    report["wall_s"] = round(time.perf_counter() - t0, 1)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "cross_dataset.json").write_text(json.dumps(report, indent=1))
    (args.out / "cross_dataset.md").write_text(
        f"# CMU-learned dictionaries on three datasets\n\n`{report['command']}`, "
        f"{report['date']}, {report['machine']}, {report['wall_s'] / 60:.0f} min.\n\n"
        + table(report))
    plot(report, args.out / "cross_dataset.png")
    print(table(report))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
