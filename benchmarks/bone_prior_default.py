"""Whether the population bone prior belongs in ``lift``'s default: every validation set, 3D alone.

    python benchmarks/bone_prior_default.py --validation-dictionary V.npz
        [--data-root ../shared/data] [--work DIR] [--frames 2000]
        [--out benchmarks/results/bone_prior_default.json] [--quick]

``lift(bone_prior="auto")`` (``sdm eval`` / ``sdm lift --bone-prior auto``) refines every frame
toward the proportions of the dictionary's training poses when the dictionary records them.
This scores ``none`` against ``auto`` from the learned start (``--init auto``) and the
mean-shape start on three validation sets, each lifted by a dictionary none of whose parts saw
it (no test set is read):

* Human3.6M S8 (``--frames`` frames, four cameras): ``--validation-dictionary`` V.npz, made by
  ``sdm learn``, ``sdm finetune`` and ``sdm learn-start``, each with ``--subjects S1 S5 S6 S7``
  (refused when any part saw S8). Each setting runs twice and the second lift is timed, so
  compilation is not counted.
* HumanEva-I Train/S3 (Walking and Jog, camera C1; all 908 frames, or ``--frames``):
  ``sdm learn`` and ``sdm learn-start`` on Train/S1 Train/S2, made in ``--work``.
* CMU: every fourth train take of each action held out (``--frames`` frames). ``--work`` gets
  a CMU-layout file whose held-out takes form its ``test`` split; ``sdm learn`` and ``sdm
  learn-start`` read its train split.

Writes ``.json``, ``.md`` and ``.png``. About 5 minutes on 2 CPU cores. ``--quick`` (for the
tests) learns K = 16 atoms in 30 steps and trains the start networks for 30 steps on 400
frames.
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
from benchmarks.depth_order import saw_s8

PRIORS = ("none", "auto")
INITS = ("auto", "mean")
HE_TRAIN, HE_VALIDATION = ["Train/S1", "Train/S2"], ["Train/S3"]


def cmu_holdout(src: Path, dst: Path, every: int = 4) -> dict:
    """Write ``dst``: ``src``'s train takes, every ``every``-th of each action (sorted names)
    renamed to ``test/...``; ``src``'s own test split is left out. Returns the held-out keys."""
    with np.load(src, allow_pickle=False) as z:
        train = sorted(k for k in z.files if k.startswith("train/"))
        out, held = {}, []
        for action in sorted({k.split("/")[1] for k in train}):
            for i, k in enumerate(k for k in train if k.split("/")[1] == action):
                name = k.split("/", 1)[1]
                if i % every == every - 1:
                    held.append(name)
                out[("test/" if i % every == every - 1 else "train/") + name] = z[k]
    np.savez(dst, **out)
    return {"held_out": held, "train_takes": len(out) - len(held)}


def _make(cli: list[str], out: Path) -> Path:
    from sdm_jax.cli import main as sdm

    if not out.is_file() and sdm([*cli, "--quiet", "--out", str(out)]) != 0:
        raise SystemExit(f"sdm {' '.join(cli[:1])} failed for {out}")
    return out


def dictionaries(root: Path, work: Path, quick: bool = False, mirror: bool = False) -> dict:
    """The HumanEva-I and CMU validation dictionaries (made once in ``work``); ``mirror``:
    learned with mirror images (``--mirror`` at every step, files ending ``_m``)."""
    work.mkdir(parents=True, exist_ok=True)
    small = (["--K", "16", "--steps", "30"], ["--steps", "30", "--max-frames", "400"])
    learn, start = small if quick else ([], [])
    flag, m = (["--mirror"], "_m") if mirror else (["--no-mirror"], "")
    learn, start = [*learn, *flag], [*start, *flag]
    he = ["--protocol", "humaneva", "--data", str(root / "humaneva" / "data_3d_humaneva15.npz"),
          "--allow-pickle", "--subjects", *HE_TRAIN]
    he_d = _make(["learn", *he, *learn], work / f"humaneva_s1s2{m}.npz")
    he_s = _make(["learn-start", *he, *start, "--dictionary", str(he_d)],
                 work / f"humaneva_s1s2{m}_s.npz")
    cmu_file = work / "cmu_holdout.npz"
    split = cmu_holdout(root / "cmu" / "positions_3d.npz", cmu_file)
    cmu = ["--protocol", "cmu", "--data", str(cmu_file)]
    cmu_d = _make(["learn", *cmu, *learn], work / f"cmu_holdout{m}_d.npz")
    cmu_s = _make(["learn-start", *cmu, *start, "--dictionary", str(cmu_d)],
                  work / f"cmu_holdout{m}_s.npz")
    return {"humaneva": (he_s, {"data": root / "humaneva" / "data_3d_humaneva15.npz",
                                "subjects": HE_VALIDATION, "allow_pickle": True}, split),
            "cmu": (cmu_s, {"data": cmu_file, "split": "test"}, split)}


def _score(protocol, d, init, prior, build, repeat):
    from sdm_jax import evaluate

    # the prior alone: no flip average (benchmarks/mirror_default.py measures that)
    opts = {"bone_prior": None if prior == "none" else "auto", "flip_average": False}
    for _ in range(repeat):
        r = evaluate(protocol, d, init=init, lift_options=opts, **build)
    return {"init": init, "prior": prior, "frames": r["frames"],
            "applied": r["settings"]["bone_prior_applied"],
            "action_average_mm": round(r["action_average"]["pa_mpjpe_mm"], 2),
            "lift_s": round(r["lift_time_s"], 2)}


def markdown(doc: dict) -> str:
    lines = [f"# The population bone prior as the default: validation sets ({doc['date']})", "",
             (f"`{doc['command']}`, commit {doc['commit']}, {doc['machine']}, 2 CPU cores, "
              "ground-truth 2D. PA-MPJPE action averages, mm; `auto` applies the dictionary's "
              "recorded training proportions at the default weight. Lift seconds: Human3.6M "
              "the second of two runs (compiled), the others include compilation."), "",
             "| validation set | frames | start | none | auto | gain | lift s none / auto |",
             "|---|---|---|---|---|---|---|"]
    names = {"auto": "learned", "mean": "mean shape"}
    for name, rows in doc["sets"].items():
        by = {(r["init"], r["prior"]): r for r in rows}
        for init in INITS:
            a, b = by[(init, "none")], by[(init, "auto")]
            lines.append(f"| {name} | {a['frames']} | {names[init]} | {a['action_average_mm']} | "
                         f"{b['action_average_mm']} | "
                         f"{b['action_average_mm'] - a['action_average_mm']:+.2f} | "
                         f"{a['lift_s']} / {b['lift_s']} |")
    return "\n".join(lines + ["", dictionaries_line(doc)]) + "\n"


def add_arguments(ap: argparse.ArgumentParser, out: str) -> None:
    """The data, work-folder, size and output flags of the validation-set benchmarks."""
    ap.add_argument("--data-root", type=Path, default=REPO.parent / "shared" / "data")
    ap.add_argument("--work", type=Path,
                    default=REPO / "benchmarks" / "cache" / "bone_prior_default")
    ap.add_argument("--frames", type=int, default=2000)
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / out)
    ap.add_argument("--quick", action="store_true", help="small dictionaries (for the tests)")


def refuse_if_saw_s8(path: Path, d) -> None:
    """``SystemExit`` naming the parts of the validation dictionary ``d`` that saw S8."""
    seen = saw_s8(d)
    if seen:
        raise SystemExit(f"{path}: its {', '.join(seen)} saw S8, the validation subject here; "
                         "make it with --subjects S1 S5 S6 S7 at every step")


def dictionaries_line(doc: dict) -> str:
    """The results document's dictionaries, one markdown line."""
    return "Dictionaries: " + "; ".join(f"{k}: `{v}`" for k, v in doc["dictionaries"].items())


def builds(root: Path, made: dict, frames: int) -> dict:
    """``{set name: (protocol, build options)}`` of the three validation sets; ``made`` is
    :func:`dictionaries`' answer (the HumanEva-I and CMU sets' files)."""
    return {"Human3.6M S8": ("h36m", {"data": root / "h36m" / "positions_3d_10hz.npz",
                                      "cameras": root / "h36m" / "cameras.h5",
                                      "subjects": ["S8"], "max_frames": frames}),
            "HumanEva-I Train/S3": ("humaneva", {**made["humaneva"][1], "max_frames": frames}),
            "CMU held-out train takes": ("cmu", {**made["cmu"][1], "max_frames": frames})}


def plot(doc: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = [(s, i) for s in doc["sets"] for i in INITS]
    by = {(s, r["init"], r["prior"]): r["action_average_mm"]
          for s, rows in doc["sets"].items() for r in rows}
    x = np.arange(len(keys))
    fig, ax = plt.subplots(figsize=(7.5, 3.4))
    for j, prior in enumerate(PRIORS):
        ax.bar(x + (j - 0.5) * 0.4, [by[(s, i, prior)] for s, i in keys], 0.4,
               label=f"--bone-prior {prior}")
    ax.set_xticks(x, [f"{s}\n{'learned' if i == 'auto' else 'mean'} start" for s, i in keys],
                  fontsize=7)
    ax.set_ylabel("PA-MPJPE, mm (action average)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--validation-dictionary", type=Path, required=True)
    add_arguments(ap, "bone_prior_default.json")
    args = ap.parse_args(argv)
    from sdm_jax import Dictionary

    v = Dictionary.load(args.validation_dictionary)
    refuse_if_saw_s8(args.validation_dictionary, v)
    root = args.data_root
    t0 = time.perf_counter()
    made = dictionaries(root, args.work, args.quick)
    dics = {"Human3.6M S8": v, "HumanEva-I Train/S3": Dictionary.load(made["humaneva"][0]),
            "CMU held-out train takes": Dictionary.load(made["cmu"][0])}
    # Human3.6M runs twice, the second timed (compiled)
    sets = {name: [_score(p, dics[name], init, prior, build, 2 if p == "h36m" else 1)
                   for init in INITS for prior in PRIORS]
            for name, (p, build) in builds(root, made, args.frames).items()}
    doc = {"command": "python benchmarks/bone_prior_default.py --validation-dictionary V.npz"
                      + ("" if args.frames == 2000 else f" --frames {args.frames}")
                      + (" --quick" if args.quick else ""),
           "date": datetime.date.today().isoformat(), "commit": _report.short_rev(REPO),
           "machine": platform.processor() or platform.machine(),
           "dictionaries": {"Human3.6M S8": str(args.validation_dictionary),
                            "HumanEva-I Train/S3": str(made["humaneva"][0]),
                            "CMU held-out train takes": str(made["cmu"][0])},
           "cmu_held_out": made["cmu"][2]["held_out"], "sets": sets,
           "wall_s": round(time.perf_counter() - t0, 1)}
    _report.write(doc, args.out, markdown)
    plot(doc, args.out.with_suffix(".png"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
