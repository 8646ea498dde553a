"""Start of the SDM solver: mean-shape camera vs identity vs multistart vs convex, three datasets.

    python benchmarks/init_compare.py --data-root ../shared/data --out benchmarks/results/

The reproduction's test sets (500 frames each: Human3.6M S9, HumanEva-I Validate S1-S3, CMU
test; ``benchmarks/reproduce.py``), its SDM dictionaries (learned or reused from ``--cache``) and
its tuned alpha / beta (``reproduce_<protocol>.json``). Per start: PA-MPJPE (frame mean and
action average), N-MPJPE (action average), mean outer iterations and wall time (a second
run, so without compilation), on one scheduler thread. ``init="mean"`` fits each frame's camera
to the dictionary's mean training shape (``sdm_jax.lift.mean_shape_cameras``) and then solves
once; ``"multistart"`` solves from 4 yaws and keeps the lowest objective. Writes
``init_compare.{json,md}``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

# (row, lift init, extra lift options)
INITS = (("identity", "identity", {}), ("mean", "mean", {}), ("multistart", "multistart", {}),
         ("convex", "convex", {}))
PROTOCOLS = ("h36m", "humaneva", "cmu")


def run(protocol, data_root, cache, max_frames, dictionary=None):
    from benchmarks import reproduce as rep

    s = rep.SETTINGS[protocol]
    if dictionary is None:
        learn = dict(rep.LEARN, **s.get("learn", {}))
        D, info, skeleton, desc = rep.training_set(protocol, data_root, s["train_every"], True)
        dic, _ = rep.learn_or_load(protocol, D, info, skeleton, desc, method="sdm", K=s["K"],
                                   Kv=s["K"], learn=learn, cache=cache)
    else:
        from sdm_jax import Dictionary
        dic = Dictionary.load(dictionary)
    test = rep.build_set(protocol, data_root, stride=1, max_frames=max_frames, allow_pickle=True)
    tuned = json.loads((REPO / "benchmarks" / "results" /
                        f"reproduce_{protocol}.json").read_text())["tuned_hyperparameters"]
    a, b = tuned["alpha"], tuned["beta"]
    rows = {}
    for row, init, extra in INITS:
        opts = dict(extra, threads=1)
        rep.run(test, dic, "sdm", a, b, init, lift_options=opts)  # compiles
        t = time.perf_counter()
        r, _ = rep.run(test, dic, "sdm", a, b, init, lift_options=opts)
        rows[row] = {"pa_mpjpe_mm": r["pa_mpjpe_mm"],
                      "pa_mpjpe_action_mm": r["action_average"]["pa_mpjpe_mm"],
                      "n_mpjpe_action_mm": r["action_average"]["n_mpjpe_mm"],
                      "mean_iterations": r.get("mean_iterations"),
                      "converged_fraction": r.get("converged_fraction"),
                      "wall_s": time.perf_counter() - t}
        print(protocol, row, rows[row], flush=True)
    return {"frames": test.num_frames, "alpha": a, "beta": b, "K": s["K"], "rows": rows}


def markdown(res, command):
    names = {"h36m": "Human3.6M S9", "humaneva": "HumanEva-I", "cmu": "CMU",
             "h36m_finetuned": "Human3.6M S9, fine-tuned dictionary"}
    lines = ["# Where the SDM solver starts", "", f"Command: `{command}`  ",
             ("The reproduction's test sets, SDM dictionaries and tuned alpha / beta; one "
              "scheduler thread, a second run (no compilation). PA-MPJPE in mm as frame mean / "
              "action average; outer iterations per solve (multistart: per start, 4 starts a "
              "frame); wall time of the whole set (convex: including the convex relaxation)."),
             "",
             "| dataset | start | PA-MPJPE | N-MPJPE | outer its | wall |",
             "|---|---|---|---|---|---|"]
    for p, r in res["protocols"].items():
        for init, row in r["rows"].items():
            lines.append(f"| {names[p]} ({r['frames']}) | {init} | {row['pa_mpjpe_mm']:.1f} / "
                         f"{row['pa_mpjpe_action_mm']:.1f} | {row['n_mpjpe_action_mm']:.1f} | "
                         f"{row['mean_iterations']:.1f} | {row['wall_s']:.1f} s |")
    return "\n".join(lines) + "\n"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--data-root", type=Path, default=REPO.parent / "shared" / "data")
    ap.add_argument("--cache", type=Path, default=REPO / "benchmarks" / "cache")
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results")
    ap.add_argument("--protocols", nargs="*", default=list(PROTOCOLS), choices=PROTOCOLS)
    ap.add_argument("--max-frames", type=int, default=500)
    ap.add_argument("--h36m-finetuned", type=Path, default=None,
                    help="also the Human3.6M test set with this dictionary (for example "
                         "h36m_finetune.py --save-dictionary's), at the same alpha / beta")
    a = ap.parse_args(argv)
    res = {"protocols": {p: run(p, a.data_root, a.cache, a.max_frames) for p in a.protocols}}
    if a.h36m_finetuned is not None:
        res["protocols"]["h36m_finetuned"] = run("h36m", a.data_root, a.cache, a.max_frames,
                                                 dictionary=a.h36m_finetuned)
    command = "python benchmarks/init_compare.py " + " ".join(argv or sys.argv[1:])
    res["command"] = command
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "init_compare.json").write_text(json.dumps(res, indent=1))
    (a.out / "init_compare.md").write_text(markdown(res, command))
    print(markdown(res, command))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
