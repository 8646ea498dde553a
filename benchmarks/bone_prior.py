"""The bone-length prior (``lift(..., bone_prior=...)``) on Human3.6M, HumanEva-I and CMU.

    python benchmarks/bone_prior.py --dictionary NAME=PATH [--dictionary NAME=PATH ...]
        [--data-root ../shared/data] [--out benchmarks/results/bone_prior.json]

Every ``--dictionary`` (a Human3.6M h36m17 dictionary) is lifted with its recorded alpha/beta on
ground-truth 2D, four studio cameras, with three priors:

* ``none``: the SDM alone;
* ``sequence``: each sequence's proportions estimated from its own SDM solutions (a sequence is
  one subject and action, seen by four cameras: one person);
* ``training``: the mean proportions of the training subjects S1 S5 S6 S7
  (:func:`sdm_jax.skeletons.bone_proportions` of their 3D), a population prior.

The weight of each prior is chosen on 2,000 frames of S8 (validation; mean-shape start) from
``WEIGHTS``; the chosen weights are then scored on the reproduction's 2,000 S9 test frames with
the mean-shape and multistart (8 starts) starts, and, for each ``--start-dictionary NAME=PATH``
(dictionary NAME with a start network, ``sdm learn-start``), from its learned start. The shipped
CMU default is also scored with and
without the sequence prior at the package default weight (Human3.6M S9, HumanEva-I Validate C1,
the CMU test split). Writes ``bone_prior.json``, ``.md`` and ``.png``. About 15 minutes on
2 CPU cores.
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
from benchmarks import reproduce as rep

WEIGHTS = (0.3, 1.0, 3.0, 10.0, 30.0)
PRIORS = ("none", "sequence", "training")


def _score(ps, d, init, prior, weight, training):
    from sdm_jax.dictionary import resolve_hyperparameters

    alpha, beta = resolve_hyperparameters(d, None, None)
    opts = {}
    if prior != "none":
        opts = {"bone_prior": training.tolist() if prior == "training" else prior,
                "bone_weight": weight}
    t = time.perf_counter()
    r, _ = rep.run(ps, d, "sdm", alpha, beta, init, lift_options=opts)
    return {"prior": prior, "weight": None if prior == "none" else weight, "init": init,
            "alpha": float(alpha), "beta": float(beta),
            "action_average_mm": round(r["action_average"]["pa_mpjpe_mm"], 2),
            "frame_mean_mm": round(r["pa_mpjpe_mm"], 2), "frames": r["frames"],
            "wall_s": round(time.perf_counter() - t, 1)}


def main(argv=None) -> int:
    from sdm_jax import Dictionary, protocols
    from sdm_jax.lift import BONE_WEIGHTS
    from sdm_jax.skeletons import bone_proportions

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--dictionary", action="append", required=True, metavar="NAME=PATH")
    ap.add_argument("--start-dictionary", action="append", default=[], metavar="NAME=PATH",
                    help="NAME's dictionary with a start network: S9 from its learned start")
    ap.add_argument("--data-root", type=Path, default=REPO.parent / "shared" / "data")
    ap.add_argument("--frames", type=int, default=None,
                    help="frames per set (default: 2,000; every HumanEva-I Validate frame)")
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" /
                    "bone_prior.json")
    args = ap.parse_args(argv)
    root = args.data_root
    dics, starts = {}, {}
    for item in args.dictionary:
        name, _, path = item.partition("=")
        dics[name] = {"path": path, "dictionary": Dictionary.load(path)}
    for item in args.start_dictionary:
        name, _, path = item.partition("=")
        if name not in dics:
            raise SystemExit(f"--start-dictionary {name}: no --dictionary of that name")
        starts[name] = path
    h36m = root / "h36m" / "positions_3d_10hz.npz"
    train = [protocols.build_h36m(h36m, subjects=[s], max_frames=500).gt3d
             for s in ("S1", "S5", "S6", "S7")]
    training = bone_proportions(np.concatenate(train), "h36m17")
    n = args.frames or 2000
    s8 = rep.build_set("h36m", root, stride=1, max_frames=n, subjects=["S8"])
    s9 = rep.build_set("h36m", root, **{**rep.SETTINGS["h36m"]["test"], "max_frames": n})
    doc = {"command": "python benchmarks/bone_prior.py " + " ".join(
               [f"--dictionary {k}={v['path']}" for k, v in dics.items()]
               + [f"--start-dictionary {k}={v}" for k, v in starts.items()]
               + ([f"--frames {args.frames}"] if args.frames else [])),
           "date": datetime.date.today().isoformat(), "machine": platform.processor() or
           platform.machine(), "commit": _report.short_rev(REPO),
           "training_proportions": training.round(5).tolist(), "weights": list(WEIGHTS),
           "dictionaries": {}}
    for name, entry in dics.items():
        d = entry["dictionary"]
        val = [_score(s8, d, "mean", "none", None, training)]
        for prior in PRIORS[1:]:
            val += [_score(s8, d, "mean", prior, w, training) for w in WEIGHTS]
        for row in val:
            print(name, "S8", row, flush=True)
        chosen = {p: min((r for r in val if r["prior"] == p),
                         key=lambda r: r["action_average_mm"])["weight"] for p in PRIORS}
        test = []
        if name in starts:
            ds = Dictionary.load(starts[name])
            for prior in PRIORS:
                test.append({**_score(s9, ds, "auto", prior, chosen[prior], training),
                             "dictionary": starts[name]})
                print(name, "S9", test[-1], flush=True)
        for init in ("mean", "multistart"):
            for prior in PRIORS:
                test.append(_score(s9, d, init, prior, chosen[prior], training))
                print(name, "S9", test[-1], flush=True)
        doc["dictionaries"][name] = {"path": entry["path"], "repr": repr(d),
                                     "validation_S8": val, "chosen_weight": chosen,
                                     "test_S9": test}
    shipped = Dictionary.default("sdm")
    cross = []
    for label, ps in (("Human3.6M S9", s9),
                      ("HumanEva-I Validate C1", rep.build_set("humaneva", root, stride=1,
                                                               max_frames=args.frames,
                                                               allow_pickle=True)),
                      ("CMU test", rep.build_set("cmu", root, stride=1, max_frames=n))):
        for prior in ("none", "sequence"):
            row = _score(ps, shipped, "auto", prior, BONE_WEIGHTS["sequence"], training)
            cross.append({"set": label, **row})
            print("shipped", cross[-1], flush=True)
    doc["shipped_default"] = {"repr": repr(shipped), "rows": cross}
    _report.write(doc, args.out, markdown)
    _plot(doc, args.out.with_suffix(".png"))
    return 0


def markdown(doc: dict) -> str:
    lines = ["# The bone-length prior", "",
             f"`{doc['command']}` ({doc['date']}, commit {doc['commit']}, {doc['machine']}).",
             "PA-MPJPE, mm, action average (frame mean in brackets), ground-truth 2D.", ""]
    for name, e in doc["dictionaries"].items():
        lines += [f"## {name}: `{e['path']}`", "",
                  "Validation, 2,000 S8 frames, mean-shape start:", "",
                  "| prior | weight | S8 |", "|---|---|---|"]
        for r in e["validation_S8"]:
            lines.append(f"| {r['prior']} | {r['weight'] or '-'} | {r['action_average_mm']} "
                         f"({r['frame_mean_mm']}) |")
        by = {(r["prior"], r["init"]): r for r in e["test_S9"]}
        inits = [i for i in ("mean", "multistart", "auto") if ("none", i) in by]
        head = {"mean": "mean-shape start", "multistart": "multistart",
                "auto": "learned start"}
        lines += ["", "Test, the reproduction's 2,000 S9 frames, at the weights chosen on S8"
                  + (f" (learned start: `{by[('none', 'auto')]['dictionary']}`)"
                     if "auto" in inits else "") + ":", "",
                  "| prior | weight | " + " | ".join(head[i] for i in inits) + " |",
                  "|---|---|" + "---|" * len(inits)]
        for p in PRIORS:
            cells = [f"{by[(p, i)]['action_average_mm']} ({by[(p, i)]['frame_mean_mm']})"
                     for i in inits]
            lines.append(f"| {p} | {by[(p, 'mean')]['weight'] or '-'} | " + " | ".join(cells)
                         + " |")
        lines.append("")
    sd = doc["shipped_default"]
    lines += [f"## The shipped default ({sd['repr']}), its own start", "",
              "| test set | frames | none | sequence prior |", "|---|---|---|---|"]
    rows = sd["rows"]
    for a, b in zip(rows[::2], rows[1::2], strict=True):
        lines.append(f"| {a['set']} | {a['frames']} | {a['action_average_mm']} "
                     f"({a['frame_mean_mm']}) | {b['action_average_mm']} ({b['frame_mean_mm']}) |")
    return "\n".join(lines) + "\n"


def _plot(doc: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(doc["dictionaries"])
    fig, ax = plt.subplots(figsize=(7, 3.5))
    width = 0.8 / len(PRIORS)
    for i, p in enumerate(PRIORS):
        vals = [next(r["action_average_mm"] for r in doc["dictionaries"][n]["test_S9"]
                     if r["prior"] == p and r["init"] == "mean") for n in names]
        ax.bar(np.arange(len(names)) + (i - 1) * width, vals, width, label=p)
    ax.set_xticks(np.arange(len(names)), names)
    ax.set_ylabel("PA-MPJPE, mm (S9, mean-shape start)")
    ax.set_ylim(30, None)
    ax.legend(title="bone prior")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    raise SystemExit(main())
