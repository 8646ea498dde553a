"""Issue #6 follow-up: is the Human3.6M gap the dictionary's *learning objective*?

h36m_gap.md found that the reproduction's remaining Human3.6M error is model error (the SDM
started from the true camera scores what multistart does) and that the paper-style learning
objective (3D reconstruction + l1) does not reward what 2D lifting needs. This script tests that
directly: it fine-tunes the reproduction's SDM dictionary *through the solver*
(:func:`sdm_jax.nn.fit`, implicit gradients of PA-MPJPE) on 2D/3D pairs of the training
subjects, then lifts the reproduction's S9 test set again with the unchanged test-time methods
(Ours+refined, Ours multistart, and the true-camera diagnostic).

This is not the paper's method (its dictionaries come from the 3D learning objective alone); the
result says how much of the gap a lifting-aware dictionary of the same size closes.

Training pairs: ``--train-frames`` evenly spaced frames of ``--train-subjects`` (default S1, S5,
S6, S7, all four cameras; S8 is the reproduction's tuning subject and stays out), started from
their true cameras (a training-time choice: the gradient is then that of the solution in the
right basin). alpha and beta stay at the reproduction's tuned values. The starting dictionary is
the reproduction's (reused from its cache, or learned with its settings when absent). The
fine-tuning itself is :func:`sdm_jax.finetune.finetune` (``sdm finetune``). Settings
(``--schedule``, steps, frames, peak step; optional checkpoint selection on other S8 frames with
``--select-frames``) are compared on the reproduction's S8 validation frames, never on the test
set. ``benchmarks.reproduce`` runs the chosen recipe (``sdm_jax.recipes.FINETUNE_RECIPES``) itself.

    python benchmarks/h36m_finetune.py --data-root ../shared/data --out benchmarks/results/
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from sdm_jax.cli.finetune import parse_distance
from sdm_jax.recipes import FINETUNE_RECIPES, TUNED


def _log(msg):
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data-root", type=Path, default=REPO.parent / "shared" / "data")
    ap.add_argument("--cache", type=Path, default=REPO / "benchmarks" / "cache")
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results")
    ap.add_argument("--train-frames", type=int, default=20000)
    ap.add_argument("--steps", type=int, default=1500)
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--learning-rate", type=float, default=1e-3, help="Adam's (peak) step")
    ap.add_argument("--schedule", choices=("constant", "cosine"), default="constant",
                    help="constant step, or cosine decay from the peak to 0 over the run")
    ap.add_argument("--select-frames", type=int, default=0,
                    help="if > 0: S8 frames, disjoint from the validation frames, on which the "
                         "checkpoint of lowest PA-MPJPE (true-camera start) is kept")
    ap.add_argument("--eval-every", type=int, default=100,
                    help="steps between checkpoint evaluations (with --select-frames)")
    ap.add_argument("--seed", type=int, default=0, help="minibatch order")
    ap.add_argument("--cameras", choices=("dataset", "virtual"), default="dataset",
                    help="training 2D: the four studio cameras (paired 2D-3D, the test "
                         "cameras) or random virtual cameras on the 3D alone (sdm finetune "
                         "--cameras virtual)")
    ap.add_argument("--distance-m", nargs="+", default=None, metavar=("LOW|none", "HIGH"),
                    help="--cameras virtual: pinhole training cameras at this distance range in "
                         "metres, or 'none' for orthographic ones (sdm finetune --distance-m; "
                         "default the recipe's)")
    ap.add_argument("--stem", default=None,
                    help="results file name (default h36m_finetune, _virtual with virtual "
                         "cameras, _quick with --quick)")
    ap.add_argument("--virtual-test-seed", type=int, default=12345,
                    help="seed of the virtual cameras the S9 test poses are also seen from")
    ap.add_argument("--train-subjects", nargs="+", default=["S1", "S5", "S6", "S7"],
                    help="training subjects; adding S8 (the usual fifth training subject) "
                         "leaves no held-out validation subject, so use it only to retrain "
                         "with settings already chosen on S8")
    ap.add_argument("--test-frames", type=int, default=None,
                    help="S9 test frames (default: the reproduction's, 2000)")
    ap.add_argument("--train-hyper", action="store_true",
                    help="also learn alpha and beta (default: fixed at the tuned values)")
    ap.add_argument("--val-frames", type=int, default=100,
                    help="S8 frames (the reproduction's validation set) to compare settings on")
    ap.add_argument("--save-dictionary", type=Path, default=None,
                    help="write the fine-tuned dictionary here (H3.6M-derived: never commit it)")
    ap.add_argument("--quick", action="store_true",
                    help="smoke run: K = 16 dictionary (40 learning steps), 32 training frames, "
                         "2 steps, 12 validation / test frames; checks the plumbing only")
    ap.add_argument("--alpha", type=float, default=TUNED["h36m"][0],
                    help="the reproduction's tuned alpha (sdm_jax.recipes.TUNED)")
    ap.add_argument("--beta", type=float, default=TUNED["h36m"][1],
                    help="the reproduction's tuned beta (sdm_jax.recipes.TUNED)")
    args = ap.parse_args(argv)
    K, learn_steps = None, None
    if args.quick:
        K, learn_steps = 16, 40
        args.train_frames, args.steps, args.batch_size = 32, 2, 8
        args.test_frames, args.val_frames = 12, 12

    import jax

    from benchmarks import reproduce as rep
    from sdm_jax.finetune import check_subjects, finetune
    from sdm_jax.protocols import build_virtual

    check_subjects("h36m", args.train_subjects, "fine-tuning")   # S9, S11: before learning
    distance = (FINETUNE_RECIPES["h36m"]["distance_m"] if args.distance_m is None
                else parse_distance(args.distance_m))
    machine = rep.machine_info()     # the commit the run starts from
    t0 = time.perf_counter()
    s = rep.SETTINGS["h36m"]
    learn = dict(rep.LEARN, **s["learn"])
    learn["steps"] = learn_steps or learn["steps"]
    K = K or s["K"]
    D, info, skeleton, desc = rep.training_set("h36m", args.data_root, s["train_every"], False)
    dic, _ = rep.learn_or_load("h36m", D, info, skeleton, desc, method="sdm", K=K, Kv=K,
                               learn=learn, cache=args.cache)
    held_out = not (set(args.train_subjects) & set(s["val_subjects"]))
    if args.select_frames > 0 and not held_out:
        raise SystemExit("--select-frames needs S8 held out of --train-subjects")
    # the reproduction's own test set (same builder and subsampling)
    test = rep.build_set("h36m", args.data_root, stride=1,
                         max_frames=args.test_frames or s["test"]["max_frames"],
                         views=None, h36m_file=None, subjects=None)
    s8 = rep.build_set("h36m", args.data_root, stride=1, max_frames=None,
                       subjects=s["val_subjects"])
    val = rep._random_subset(s8, args.val_frames, seed=1)
    select = None
    if args.select_frames > 0:
        # the same draw as _random_subset's, so the selection frames can exclude it
        used = (np.random.default_rng(1).choice(s8.num_frames, size=args.val_frames,
                                                replace=False)
                if s8.num_frames > args.val_frames else np.arange(s8.num_frames))
        rest = np.setdiff1d(np.arange(s8.num_frames), used)
        pick = np.random.default_rng(2).choice(rest, size=min(args.select_frames, rest.size),
                                               replace=False)
        select = s8.take(np.sort(pick))     # true-camera starts come with it (finetune)
    # cameras no model was trained with: the same S9 poses, each seen by a random camera
    # (azimuth over 360 degrees, elevation -15..30, roll -10..10; its own seed)
    vtest = build_virtual("h36m", args.data_root / s["train_file"], subjects=["S9"],
                          views_per_pose=1, seed=args.virtual_test_seed,
                          max_frames=test.num_frames)
    _log(f"validation {val.num_frames} (S8), checkpoint selection "
         f"{0 if select is None else select.num_frames} (S8), test {test.num_frames} (S9)")

    t = time.perf_counter()
    tuned, res = finetune(
        dic, args.data_root / s["train_file"], protocol="h36m", subjects=args.train_subjects,
        validation=select, train_frames=args.train_frames, steps=args.steps,
        batch_size=args.batch_size, learning_rate=args.learning_rate, schedule=args.schedule,
        seed=args.seed, alpha=args.alpha, beta=args.beta, train_hyper=args.train_hyper,
        eval_every=args.eval_every, cameras=args.cameras,
        build_options=None if args.cameras != "virtual" else {"distance_m": distance})
    n_train = res.train_frames
    fit_s = time.perf_counter() - t
    _log(f"fit: {n_train} frames of {' '.join(args.train_subjects)}, {args.steps} steps in "
         f"{fit_s:.0f} s; loss first 10 {np.mean(res.losses[:10]):.1f}, last 10 "
         f"{np.mean(res.losses[-10:]):.1f} mm")
    if res.checkpoints:
        _log("checkpoint selection (S8, true camera): " + ", ".join(
            f"{k}: {v:.2f}" for k, v in res.checkpoints) + f"; kept step {res.best_step}")
    alpha_ft, beta_ft = res.alpha, res.beta
    if args.save_dictionary is not None:
        tuned.save(args.save_dictionary)

    rows = {}
    for name, d, a, b in (("reproduction dictionary", dic, args.alpha, args.beta),
                          ("fine-tuned through the solver", tuned, alpha_ft, beta_ft)):
        rows[name] = {"alpha": a, "beta": b}
        # settings are compared on validation frames (S8), never on the test set
        r, _ = rep.run(val, d, "sdm", a, b, "multistart")
        rows[name]["validation_multistart"] = {"pa_mpjpe_mm": r["pa_mpjpe_mm"],
                                               "held_out": held_out or d is dic}
        _log(f"  {name:30s} validation (S8) multistart PA {r['pa_mpjpe_mm']:.1f}")
        for label, init in (("Ours, mean start", "mean"), ("Ours+refined", "convex"),
                            ("Ours multistart", "multistart"),
                            ("from the true camera", rep.oracle_cameras(test, d))):
            r, _ = rep.run(test, d, "sdm", a, b, init)
            avg = r["action_average"]
            rows[name][label] = {"pa_mpjpe_mm": avg["pa_mpjpe_mm"], "n_mpjpe_mm": avg["n_mpjpe_mm"],
                                 "frame_mean_pa_mpjpe_mm": r["pa_mpjpe_mm"]}
            _log(f"  {name:30s} {label:22s} PA {avg['pa_mpjpe_mm']:.1f}  N "
                 f"{avg['n_mpjpe_mm']:.1f} (action averages; frame mean PA "
                 f"{r['pa_mpjpe_mm']:.1f})")
        for label, init in (("virtual cameras: Ours, mean start", "mean"),
                            ("virtual cameras: Ours+refined", "convex"),
                            ("virtual cameras: Ours multistart", "multistart")):
            r, _ = rep.run(vtest, d, "sdm", a, b, init)
            avg = r["action_average"]
            rows[name][label] = {"pa_mpjpe_mm": avg["pa_mpjpe_mm"], "n_mpjpe_mm": avg["n_mpjpe_mm"],
                                 "frame_mean_pa_mpjpe_mm": r["pa_mpjpe_mm"]}
            _log(f"  {name:30s} {label:34s} PA {avg['pa_mpjpe_mm']:.1f}  N "
                 f"{avg['n_mpjpe_mm']:.1f}")
        rows[name]["dictionary_3d_fit_mm"] = rep.dictionary_floor(test, d, learn)

    out = {
        "setup": {"quick": bool(args.quick), "K": K,
                  "train": " ".join(args.train_subjects) + (
                      ", all cameras" if args.cameras == "dataset" else
                      ", 4 random virtual cameras per pose" + (
                          "" if distance is None else
                          ", perspective at {:g}-{:g} m".format(*distance))),
                  "cameras": args.cameras, "virtual_test_seed": args.virtual_test_seed,
                  "distance_m": None if args.cameras != "virtual" or distance is None
                  else list(distance),
                  "train_frames": n_train,
                  "test": "the reproduction's H3.6M test set", "test_frames": test.num_frames,
                  "val_frames": val.num_frames,
                  "steps": args.steps, "batch_size": args.batch_size,
                  "learning_rate": args.learning_rate, "schedule": args.schedule,
                  "seed": args.seed, "select_frames": 0 if select is None else
                  select.num_frames, "eval_every": args.eval_every,
                  "alpha": args.alpha, "beta": args.beta,
                  "train_hyper": args.train_hyper,
                  "start": "true camera (training only)", "loss": "PA-MPJPE (mm)",
                  "jax": jax.__version__, "backend": jax.default_backend()},
        "losses": [float(v) for v in res.losses], "fit_s": fit_s, "results": rows,
        "checkpoints": [[int(k), float(v)] for k, v in res.checkpoints],
        "best_step": int(res.best_step),
        "wall_s": time.perf_counter() - t0, "machine": machine,
    }
    args.out.mkdir(parents=True, exist_ok=True)
    stem = args.stem or ("h36m_finetune" + ("_virtual" if args.cameras == "virtual" else "")
                         + ("_quick" if args.quick else ""))
    (args.out / f"{stem}.json").write_text(json.dumps(out, indent=1))
    (args.out / f"{stem}.md").write_text(markdown(out, " ".join(sys.argv)))
    plot(out, args.out / f"{stem}.png")
    _log(f"wrote {args.out}/{stem}.{{json,md,png}} ({out['wall_s']:.0f} s)")
    return 0


PAPER = {"Ours+refined": (43.6, 87.1), "Ours multistart": (47.7, 99.5)}  # paper's Ours rows


def markdown(out, command) -> str:
    st, rows = out["setup"], out["results"]
    names = list(rows)
    hyper = (f"alpha, beta learned too (from {st['alpha']:g}, {st['beta']:g} to "
             f"{rows[names[-1]]['alpha']:.3g}, {rows[names[-1]]['beta']:.3g})"
             if st.get("train_hyper") else f"alpha = {st['alpha']:g}, beta = {st['beta']:g} fixed")
    m = out.get("machine")
    machine = [(f"Machine: {m['cpu_count']}-core {m['machine']} CPU ({m['platform']}), "
                f"{m['date']}, commit {m['git_commit']}.  ")] if m else []
    lines = ["# Human3.6M: the SDM dictionary fine-tuned through the solver", "",
             f"Command: `{command}`  ",
             *machine,
             (f"Fine-tuning: {st['steps']} Adam steps of {st['batch_size']} frames (peak step "
             f"{st['learning_rate']:g}), {st['train_frames']} frames of {st['train']}, started "
             f"from their true cameras, PA-MPJPE loss through the implicit layer; {hyper}. "
             f"{out['fit_s']:.0f} s of fitting, {out['wall_s']:.0f} s in all ({st['backend']}, "
             f"jax {st['jax']}).  "),
             (f"Test: {st['test_frames']} frames, {st['test']}; action averages in mm, as in "
             "reproduce_h36m.md. The paper's \"Ours\" is its identity start; ours from the "
             "identity is not comparable (h36m_gap.md), so multistart stands beside it. The first "
             "column is rerun here (one core, one scheduler thread), so float32 rounding can move "
             "it by about 0.5 mm from reproduce_h36m.md. The \"virtual cameras\" rows lift "
             "the same number of S9 poses, each seen by a random orthographic camera (azimuth "
             "0-360, elevation -15..30, roll -10..10 degrees; seed "
             f"{st.get('virtual_test_seed')}), cameras neither dictionary was trained with."), "",
             "| method | " + " | ".join(f"{n} PA / N" for n in names) + " | paper PA / N |",
             "|---|" + "---|" * (len(names) + 1)]
    for label in ("Ours, mean start", "Ours+refined", "Ours multistart", "from the true camera",
                  "virtual cameras: Ours, mean start", "virtual cameras: Ours+refined",
                  "virtual cameras: Ours multistart"):
        if label not in rows[names[0]]:
            continue
        cells = [f"{rows[n][label]['pa_mpjpe_mm']:.1f} / {rows[n][label]['n_mpjpe_mm']:.1f}"
                 for n in names]
        paper = PAPER.get(label)
        lines.append(f"| {label} | " + " | ".join(cells) + " | "
                     + (f"{paper[0]} / {paper[1]}" if paper else "-") + " |")
    seen = any(not rows[n].get("validation_multistart", {}).get("held_out", True) for n in names)
    lines += ["", f"Validation (the reproduction's {st.get('val_frames', '?')} S8 frames, "
              "multistart, frame mean" + ("; S8 was a training subject here, so not held out"
                                          if seen else "") + "): " + ", ".join(
                  f"{n} {rows[n]['validation_multistart']['pa_mpjpe_mm']:.1f}" for n in names
                  if "validation_multistart" in rows[n]) + " mm.",
              "", "3D fit of the test poses (mean per joint, mm): " + ", ".join(
        f"{n} {rows[n]['dictionary_3d_fit_mm']:.1f}" for n in names),
        "", ("Other fine-tuning settings (training frames, steps, peak step), compared on the "
        "validation frames: h36m_gap.md, section 6."), ""]
    return "\n".join(lines)


def plot(out, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(10, 3.6))
    loss = np.asarray(out["losses"])
    k = max(1, len(loss) // 30)
    smooth = np.convolve(loss, np.ones(k) / k, mode="valid")
    ax[0].plot(loss, color="0.75", lw=0.8, label="minibatch")
    ax[0].plot(np.arange(k - 1, len(loss)), smooth, color="C0", label=f"mean of {k}")
    ax[0].set_xlabel("Adam step"), ax[0].set_ylabel("training PA-MPJPE (mm)")
    ax[0].set_title("fine-tuning (true-camera start)"), ax[0].legend()
    rows = out["results"]
    labels = ["Ours+refined", "Ours multistart", "from the true camera"]
    x = np.arange(len(labels))
    for i, n in enumerate(rows):
        ax[1].bar(x + (i - 0.5) * 0.38, [rows[n][lb]["pa_mpjpe_mm"] for lb in labels], 0.38,
                  label=n)
    for j, lb in enumerate(labels):
        if lb in PAPER:
            ax[1].hlines(PAPER[lb][0], j - 0.4, j + 0.4, colors="k", linestyles="--")
    ax[1].set_xticks(x, labels), ax[1].set_ylabel("S9 PA-MPJPE (mm), action average")
    ax[1].set_ylim(30, None), ax[1].legend(fontsize=8, loc="lower right"), ax[1].set_title("test (dashed: paper)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    raise SystemExit(main())
