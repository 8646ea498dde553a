"""Mirror images in training and the flip average at test time: the per-protocol choice.

    python benchmarks/mirror_default.py --validation-dictionary V.npz
        --mirrored-validation-dictionary VM.npz [--data-root ../shared/data] [--work DIR]
        [--frames 2000] [--out benchmarks/results/mirror_default.json] [--quick]

Two switches, both chosen per protocol on its validation set (:data:`sdm_jax.recipes.MIRROR`,
:data:`~sdm_jax.recipes.FLIP_AVERAGE`):

* *mirror images in training* (``sdm learn`` / ``sdm finetune`` / ``sdm learn-start
  --mirror``): the training poses and their mirror images (left and right swapped);
* *the flip average* (``lift(flip_average=True)``, ``--flip-average on``): each frame lifted
  as it is and as its mirror image, the second mirrored back, the two poses averaged.

Every validation set is lifted with and without the flip average, from the learned and the
mean-shape start, by a dictionary learned without and one learned with mirror images, none of
whose parts saw the set (no test set is read):

* Human3.6M S8 (``--frames`` frames, four cameras): ``--validation-dictionary`` V.npz (``sdm
  learn``, ``sdm finetune``, ``sdm learn-start``, each ``--subjects S1 S5 S6 S7``) and
  ``--mirrored-validation-dictionary`` VM.npz (the same with ``--mirror`` at every step);
  refused when any part saw S8.
* HumanEva-I Train/S3 and CMU held-out train takes: ``sdm learn`` and ``sdm learn-start``
  (``--mirror`` or ``--no-mirror``) made in ``--work``, as in benchmarks/bone_prior_default.py.

Everything else at the defaults (the bone prior of the training proportions, the depth judge).
Writes ``.json``, ``.md`` and ``.png``. About 8 minutes on 2 CPU cores. ``--quick`` (for the
tests) makes small dictionaries, as bone_prior_default's.
"""

from __future__ import annotations

import argparse
import datetime
import platform
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks import _report
from benchmarks.bone_prior_default import (
    add_arguments,
    builds,
    dictionaries,
    dictionaries_line,
    refuse_if_saw_s8,
)

TRAINING = ("plain", "mirrored")
FLIPS = (False, True)
INITS = ("auto", "mean")


def _score(protocol, d, training, init, flip, build, repeat):
    from sdm_jax import evaluate

    for _ in range(repeat):
        r = evaluate(protocol, d, init=init, lift_options={"flip_average": flip}, **build)
    return {"training": training, "init": init, "flip_average": flip, "frames": r["frames"],
            "applied": r["settings"]["flip_average_applied"],
            "action_average_mm": round(r["action_average"]["pa_mpjpe_mm"], 2),
            "lift_s": round(r["lift_time_s"], 2)}


def markdown(doc: dict) -> str:
    lines = [f"# Mirror images in training, and the flip average: validation sets ({doc['date']})",
             "", (f"`{doc['command']}`, commit {doc['commit']}, {doc['machine']}, 2 CPU cores, "
                  "ground-truth 2D, every other setting at its default (bone prior of the "
                  "training proportions, depth judge). PA-MPJPE action averages, mm. *plain*: "
                  "learned without mirror images; *mirrored*: with them at every step."), "",
             ("| validation set | frames | start | plain | plain + flip average | mirrored | "
              "mirrored + flip average |"), "|---|---|---|---|---|---|---|"]
    names = {"auto": "learned", "mean": "mean shape"}
    for name, rows in doc["sets"].items():
        by = {(r["training"], r["init"], r["flip_average"]): r for r in rows}
        for init in INITS:
            cells = [by[(t, init, f)]["action_average_mm"] for t in TRAINING for f in FLIPS]
            best = min(cells)
            lines.append(f"| {name} | {by[('plain', init, False)]['frames']} | {names[init]} | "
                         + " | ".join(f"**{c}**" if c == best else str(c) for c in cells)
                         + " |")
    return "\n".join(lines + ["", dictionaries_line(doc)]) + "\n"


def plot(doc: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = [(s, i) for s in doc["sets"] for i in INITS]
    by = {(s, r["training"], r["init"], r["flip_average"]): r["action_average_mm"]
          for s, rows in doc["sets"].items() for r in rows}
    x = np.arange(len(keys))
    fig, ax = plt.subplots(figsize=(8, 3.6))
    # each set relative to its plain dictionary without the flip average (the zero line)
    combos = [(t, f) for t in TRAINING for f in FLIPS if (t, f) != ("plain", False)]
    for j, (t, f) in enumerate(combos):
        ax.bar(x + (j - 1) * 0.27, [by[(s, t, i, f)] - by[(s, "plain", i, False)]
                                    for s, i in keys], 0.27,
               label=f"{t}" + (" + flip average" if f else ""))
    ax.axhline(0.0, color="k", lw=0.8)
    short = lambda s: s.replace(" held-out train takes", " held-out").replace("-I Train/", " ")
    ax.set_xticks(x, [f"{short(s)}\n{'learned' if i == 'auto' else 'mean'} start"
                      for s, i in keys], fontsize=7)
    ax.set_ylabel("PA-MPJPE change, mm\n(against plain, no flip average)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--validation-dictionary", type=Path, required=True)
    ap.add_argument("--mirrored-validation-dictionary", type=Path, required=True)
    add_arguments(ap, "mirror_default.json")
    args = ap.parse_args(argv)
    from sdm_jax import Dictionary

    v = {t: Dictionary.load(p) for t, p in (("plain", args.validation_dictionary),
                                            ("mirrored", args.mirrored_validation_dictionary))}
    refuse_if_saw_s8(args.validation_dictionary, v["plain"])
    refuse_if_saw_s8(args.mirrored_validation_dictionary, v["mirrored"])
    root = args.data_root
    t0 = time.perf_counter()
    made = {t: dictionaries(root, args.work, args.quick, mirror=t == "mirrored")
            for t in TRAINING}
    dics = {t: {"Human3.6M S8": v[t],
                "HumanEva-I Train/S3": Dictionary.load(made[t]["humaneva"][0]),
                "CMU held-out train takes": Dictionary.load(made[t]["cmu"][0])}
            for t in TRAINING}
    # the validation frames are the same for both (the plain dictionaries' build options)
    sets = {name: [_score(p, dics[t][name], t, init, flip, build, 2 if p == "h36m" else 1)
                   for t in TRAINING for init in INITS for flip in FLIPS]
            for name, (p, build) in builds(root, made["plain"], args.frames).items()}
    paths = {"Human3.6M S8": args.validation_dictionary,
             "Human3.6M S8, mirrored": args.mirrored_validation_dictionary}
    for t in TRAINING:
        suffix = ", mirrored" if t == "mirrored" else ""
        paths[f"HumanEva-I Train/S3{suffix}"] = made[t]["humaneva"][0]
        paths[f"CMU held-out train takes{suffix}"] = made[t]["cmu"][0]
    doc = {"command": "python benchmarks/mirror_default.py --validation-dictionary V.npz "
                      "--mirrored-validation-dictionary VM.npz"
                      + ("" if args.frames == 2000 else f" --frames {args.frames}")
                      + (" --quick" if args.quick else ""),
           "date": datetime.date.today().isoformat(), "commit": _report.short_rev(REPO),
           "machine": platform.processor() or platform.machine(),
           "dictionaries": {k: str(p) for k, p in paths.items()}, "sets": sets,
           "wall_s": round(time.perf_counter() - t0, 1)}
    _report.write(doc, args.out, markdown)
    plot(doc, args.out.with_suffix(".png"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
