"""The learned depth-order judge (``lift(..., depth_order=)``, :mod:`sdm_jax.depth`) on Human3.6M.

    python benchmarks/depth_order.py --dictionary D.npz [--validation-dictionary V.npz]
        [--frames 2000] [--data-root ../shared/data] [--out benchmarks/results/depth_order.json]
    python benchmarks/depth_order.py --shipped [--out benchmarks/results/depth_order_shipped.json]

``D.npz``: the Human3.6M h36m17 dictionary to test on S9, holding a depth-order network
(``sdm learn-start``). ``V.npz`` (default ``D.npz``): the one whose S8 scores choose the
threshold; no part of it may have seen S8, the validation subject (``sdm learn``, ``sdm
finetune`` and ``sdm learn-start``, each with ``--subjects S1 S5 S6 S7``): a dictionary whose
atoms were learned on S8 lifts S8 better than a subject it never saw, which favours fewer flips
(docs/accuracy-gap.md section 5e). Every lift uses the dictionary's recorded alpha/beta on
ground-truth 2D from the four studio cameras, without a bone prior (``none``) or with the
training-mean one (``training``: the proportions of S1 S5 S6 S7 at ``lift``'s default weight).

The confidence threshold is chosen with ``V.npz`` on 2,000 S8 frames (mean-shape start,
training-mean prior) from ``THRESHOLDS``; then the reproduction's 2,000 S9 test frames are
scored with ``D.npz``, the judge off and at that threshold, from the mean-shape start and from
the learned start (when the dictionary holds a start network), with the priors ``none``,
``training`` and ``sequence``.
Writes ``.json``, ``.md`` and ``.png``. About 5 minutes on 2 CPU cores.

``--shipped``: the shipped CMU dictionary given a depth-order network trained on the CMU train
split (:func:`sdm_jax.fit_start`, the CMU recipe: orthographic virtual views; only the depth
network is kept, the shipped start network stays), each set of
``benchmarks/cross_dataset.py`` (validation: CMU train, Human3.6M S8, HumanEva-I Train; test:
CMU test, S9, HumanEva-I Validate) lifted with the judge off and on, from the learned start.
Writes ``.json`` and ``.md``. About 5 minutes on 2 CPU cores.
"""

from __future__ import annotations

import argparse
import datetime
import platform
import re
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks import _report
from benchmarks import reproduce as rep

THRESHOLDS = (0.5, 0.6, 0.7, 0.8, 0.9, 0.95)
PRIORS = ("none", "training", "sequence")


def subjects_of(d) -> dict:
    """The subjects each trained part of a dictionary saw, as its metadata records them."""
    m = d.metadata
    learned = m.get("recipe", {}).get("subjects")
    if learned is None:     # dictionaries made by the benchmarks record the set as a sentence
        learned = re.findall(r"\bS\d+\b", str(m.get("training_set", "")).split(";")[0])
    ft = m.get("fine_tuned", {}).get("train_subjects")
    parts = {"atoms": learned,
             "fine-tuning": None if ft is None else re.findall(r"\bS\d+\b", str(ft)),
             "start network": m.get("camera_start", {}).get("subjects"),
             "depth-order network": m.get("depth_order", {}).get("subjects")}
    return {k: [str(s) for s in v] for k, v in parts.items() if v is not None}


def saw_s8(d) -> list[str]:
    """The parts of ``d`` (:func:`subjects_of`) trained on S8."""
    return [part for part, subjects in subjects_of(d).items() if "S8" in subjects]


def _score(ps, d, init, prior, threshold, training):
    from sdm_jax.dictionary import resolve_hyperparameters

    alpha, beta = resolve_hyperparameters(d, None, None)
    opts = {"depth_order": threshold is not None}
    if threshold is not None:
        opts["depth_threshold"] = threshold
    if prior != "none":
        opts["bone_prior"] = training.tolist() if prior == "training" else prior
    t = time.perf_counter()
    r, _ = rep.run(ps, d, "sdm", alpha, beta, init, lift_options=opts)
    return {"prior": prior, "threshold": threshold, "init": init,
            "action_average_mm": round(r["action_average"]["pa_mpjpe_mm"], 2),
            "frame_mean_mm": round(r["pa_mpjpe_mm"], 2), "frames": r["frames"],
            "wall_s": round(time.perf_counter() - t, 1)}


def shipped(root: Path, out: Path) -> int:
    """The ``--shipped`` study (module docstring)."""
    from benchmarks.cross_dataset import sets
    from sdm_jax import Dictionary, evaluate, fit_start

    d0 = Dictionary.default("sdm")
    t = time.perf_counter()
    trained, info = fit_start(d0, root / "cmu" / "positions_3d.npz", protocol="cmu")
    d = d0.with_depth_order(trained.depth_order, info["depth_order"])
    rows = []
    for name, (role, protocol, build) in sets(root).items():
        for on in (False, True):
            r = evaluate(protocol, d, lift_options={"depth_order": on}, **build)
            rows.append({"set": name, "role": role, "judge": on, "frames": r["frames"],
                         "action_average_mm": round(r["action_average"]["pa_mpjpe_mm"], 2)})
            print(rows[-1], flush=True)
    doc = {"command": "python benchmarks/depth_order.py --shipped",
           "date": datetime.date.today().isoformat(), "commit": _report.short_rev(REPO),
           "machine": platform.processor() or platform.machine(), "dictionary": repr(d),
           "depth_order": info["depth_order"], "rows": rows,
           "wall_s": round(time.perf_counter() - t, 1)}
    _report.write(doc, out, shipped_markdown)
    return 0


def shipped_markdown(doc: dict) -> str:
    lines = ["# The shipped CMU dictionary with a depth-order network", "",
             (f"`{doc['command']}` ({doc['date']}, commit {doc['commit']}, {doc['machine']}); "
              f"the network trained on {doc['depth_order']['views']} orthographic virtual views "
              "of the CMU train split. PA-MPJPE, action average, mm, learned start."), "",
             "| set | role | frames | judge off | judge on |", "|---|---|---|---|---|"]
    rows = doc["rows"]
    for off, on in zip(rows[::2], rows[1::2], strict=True):
        lines.append(f"| {off['set']} | {off['role']} | {off['frames']} | "
                     f"{off['action_average_mm']} | {on['action_average_mm']} |")
    for role in ("validation", "test"):
        m = [np.mean([r["action_average_mm"] for r in rows if r["role"] == role and r["judge"]
                      == on]) for on in (False, True)]
        lines.append(f"| {role} mean | | | {m[0]:.2f} | {m[1]:.2f} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    from sdm_jax import Dictionary, protocols
    from sdm_jax.skeletons import bone_proportions

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--dictionary", type=Path, help="the dictionary tested on S9")
    ap.add_argument("--validation-dictionary", type=Path, default=None,
                    help="the dictionary whose S8 scores choose the threshold (default "
                         "--dictionary); none of its parts may have seen S8")
    ap.add_argument("--shipped", action="store_true",
                    help="the shipped CMU dictionary with a depth-order network instead")
    ap.add_argument("--data-root", type=Path, default=REPO.parent / "shared" / "data")
    ap.add_argument("--frames", type=int, default=2000)
    ap.add_argument("--out", type=Path, default=None,
                    help="default: benchmarks/results/depth_order.json (depth_order_shipped.json)")
    args = ap.parse_args(argv)
    results = REPO / "benchmarks" / "results"
    if args.shipped:
        return shipped(args.data_root, args.out or results / "depth_order_shipped.json")
    if args.dictionary is None:
        raise SystemExit("give --dictionary D.npz or --shipped")
    args.out = args.out or results / "depth_order.json"
    d = Dictionary.load(args.dictionary)
    vpath = args.validation_dictionary or args.dictionary
    v = Dictionary.load(vpath) if args.validation_dictionary else d
    for path, dic in ((args.dictionary, d), (vpath, v)):
        if dic.depth_order is None:
            raise SystemExit(f"{path}: no depth-order network (sdm learn-start makes one)")
    seen = saw_s8(v)
    if seen:
        raise SystemExit(f"{vpath}: its {', '.join(seen)} saw S8, the validation subject here; "
                         "make the validation dictionary with --subjects S1 S5 S6 S7 at every "
                         "step and pass it as --validation-dictionary")
    root = args.data_root
    h36m = root / "h36m" / "positions_3d_10hz.npz"
    training = bone_proportions(np.concatenate(
        [protocols.build_h36m(h36m, subjects=[s], max_frames=500).gt3d
         for s in ("S1", "S5", "S6", "S7")]), "h36m17")
    s8 = rep.build_set("h36m", root, stride=1, max_frames=args.frames, subjects=["S8"])
    s9 = rep.build_set("h36m", root, **{**rep.SETTINGS["h36m"]["test"],
                                        "max_frames": args.frames})
    val = []
    for prior in ("none", "training"):
        for thr in (None, *THRESHOLDS):
            val.append(_score(s8, v, "mean", prior, thr, training))
            print("S8", val[-1], flush=True)
    chosen = min((r for r in val if r["prior"] == "training" and r["threshold"] is not None),
                 key=lambda r: r["action_average_mm"])["threshold"]
    test = []
    for init in ("mean", "auto") if d.camera_start is not None else ("mean",):
        for prior in PRIORS:
            for thr in (None, chosen):
                test.append(_score(s9, d, init, prior, thr, training))
                print("S9", test[-1], flush=True)
    doc = {"command": f"python benchmarks/depth_order.py --dictionary {args.dictionary}"
                      + (f" --validation-dictionary {vpath}" if args.validation_dictionary
                         else "")
                      + ("" if args.frames == 2000 else f" --frames {args.frames}"),
           "date": datetime.date.today().isoformat(), "commit": _report.short_rev(REPO),
           "machine": platform.processor() or platform.machine(), "dictionary": repr(d),
           "depth_order": d.metadata.get("depth_order"),
           "validation_dictionary": {"path": str(vpath), "subjects": subjects_of(v)},
           "thresholds": list(THRESHOLDS),
           "chosen_threshold": chosen, "validation_S8": val, "test_S9": test}
    _report.write(doc, args.out, markdown)
    _plot(doc, args.out.with_suffix(".png"))
    return 0


def markdown(doc: dict) -> str:
    info = doc["depth_order"] or {}
    lines = ["# The learned depth-order judge", "",
             (f"`{doc['command']}` ({doc['date']}, commit {doc['commit']}, {doc['machine']}), "
             f"{doc['dictionary']}; the network trained on {info.get('views', '?')} virtual views "
             f"of {' '.join(info.get('subjects', []))}. PA-MPJPE, mm, action average (frame "
             "mean in brackets), ground-truth 2D."), "",
             ("Validation, S8, mean-shape start, by confidence threshold (`-`: the judge off), "
              f"with {val_name(doc)}:"),
             "", "| prior | threshold | S8 |", "|---|---|---|"]
    for r in doc["validation_S8"]:
        lines.append(f"| {r['prior']} | {r['threshold'] or '-'} | {r['action_average_mm']} "
                     f"({r['frame_mean_mm']}) |")
    by = {(r["init"], r["prior"], r["threshold"]): r for r in doc["test_S9"]}
    t = doc["chosen_threshold"]
    head = {"mean": "mean-shape start", "auto": "learned start"}
    lines += ["", f"Test, the reproduction's S9 frames, the judge off and at the S8 choice {t}:",
              "", "| start | prior | off | on | change |", "|---|---|---|---|---|"]
    for init in dict.fromkeys(r["init"] for r in doc["test_S9"]):
        for p in PRIORS:
            off, on = by[(init, p, None)], by[(init, p, t)]
            lines.append(f"| {head[init]} | {p} | {off['action_average_mm']} "
                         f"({off['frame_mean_mm']}) | {on['action_average_mm']} "
                         f"({on['frame_mean_mm']}) | "
                         f"{on['action_average_mm'] - off['action_average_mm']:+.2f} |")
    return "\n".join(lines) + "\n"


def val_name(doc: dict) -> str:
    """How the markdown names the validation dictionary and what it was trained on."""
    v = doc.get("validation_dictionary") or {}
    seen = "; ".join(f"{k} {' '.join(s)}" for k, s in v.get("subjects", {}).items())
    return f"`{v.get('path', '?')}` ({seen})"


def _plot(doc: dict, path: Path) -> None:
    """Bars: S9 PA-MPJPE with the judge off and on, per start and prior."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = doc["chosen_threshold"]
    by = {(r["init"], r["prior"], r["threshold"]): r["action_average_mm"]
          for r in doc["test_S9"]}
    keys = [(i, p) for i in dict.fromkeys(r["init"] for r in doc["test_S9"]) for p in PRIORS]
    x = np.arange(len(keys))
    fig, ax = plt.subplots(figsize=(7.5, 3.6))
    ax.bar(x - 0.2, [by[(i, p, None)] for i, p in keys], 0.4, label="judge off")
    ax.bar(x + 0.2, [by[(i, p, t)] for i, p in keys], 0.4, label=f"judge on ({t})")
    names = {"mean": "mean start", "auto": "learned start"}
    ax.set_xticks(x, [f"{names[i]}\n{p}" for i, p in keys], fontsize=8)
    ax.set_ylabel("PA-MPJPE, mm (S9, action average)")
    ax.set_ylim(min(by.values()) - 4.0, max(by.values()) + 1.0)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    raise SystemExit(main())
