"""Video lifting: per-frame ``lift``, ``lift`` + post-hoc filters, and ``lift_sequence``.

    python benchmarks/temporal.py            # the full run (results/temporal.{md,json,csv,png})
    python benchmarks/temporal.py --quick    # a small run (a couple of minutes; a smoke test)

Protocol. CMU (``sdm_jax.data.cmu``, cmu15, native ~120 Hz): every test-split sequence (at most
``--test-frames`` frames each) is seen by an orthographic camera panning slowly about the
vertical axis (a random start azimuth per sequence, then 90 degrees over the clip), put into
detector pixels as ``u = 500 + 0.4 x_mm`` (as benchmarks/robustness.py). Each condition adds
i.i.d. Gaussian 2D noise of 0, 5 or 10 px and detector-like dropouts: runs of 4-30 frames in
which one joint is missing (weight 0, coordinates (0, 0)), placed at random until about 1.5
joints a frame are missing on average, never more than 3 in one frame. With ``../shared``
holding Human3.6M, S9 (10 Hz, h36m17 joints mapped onto cmu15) is run the same way, with the
shipped CMU dictionary (a cross-dataset setting) and settings tuned on S1.

Methods (shipped default SDM dictionary, its recorded alpha and beta, ``init="auto"``):
``lift`` per frame; ``lift`` + One Euro filter; ``lift`` + Savitzky-Golay filter (scipy); and
``lift_sequence`` (fps given). The filters' parameters and ``lift_sequence``'s smoothness are
chosen per condition on TRAINING sequences (CMU train split, ``--train-seqs`` sequences of at
most ``--train-frames`` frames; H36M: S1), by the lowest root-aligned MPJPE, never on test.

Metrics on the camera-frame estimate in mm (``pose3d_camera / 0.4``): PA-MPJPE; MPJPE after
root (pelvis) alignment; acceleration error, the mean norm of the difference between the
second differences of the root-aligned estimate and truth (mm / frame^2); camera-flip
fraction (consecutive frames whose full camera rotations differ by more than 90 degrees; the
filters keep ``lift``'s cameras); throughput in frames/s (second call, compiled programs).
"""

from __future__ import annotations

import argparse
import csv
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

PX_PER_MM = 0.4
CENTRE_PX = 500.0
NOISES = (0.0, 5.0, 10.0)
SMOOTHNESS_GRID = (0.3, 1.0, 3.0, 10.0, 30.0, 100.0, 300.0, 1000.0)
ONE_EURO_GRID = [(mc, b) for mc in (0.3, 1.0, 3.0, 10.0) for b in (0.0, 0.003, 0.03)]
SAVGOL_GRID = [(wl, po) for wl in (9, 17, 33, 65) for po in (2, 3)]


def shared_dir() -> Path:
    env = os.environ.get("SDM_SHARED")
    return Path(env) if env else REPO.parent / "shared"


# -- data -------------------------------------------------------------------------------------
def cmu_sequences(split: str, n_seqs: int | None, max_frames: int):
    """``[(key, (T, 3, 15) world mm)]``, at most ``n_seqs`` sequences (spread over the split)."""
    from sdm_jax.data import cmu

    seqs = cmu.load_sequences(shared_dir() / "data" / "cmu" / "positions_3d.npz", split=split)
    if n_seqs is not None and n_seqs < len(seqs):
        seqs = [seqs[i] for i in np.linspace(0, len(seqs) - 1, n_seqs).round().astype(int)]
    return [(s.key, s.positions[:max_frames].astype(np.float64) * 1000.0) for s in seqs], cmu.FPS


def h36m_sequences(subject: str, n_seqs: int | None, max_frames: int):
    """Human3.6M (10 Hz) sequences of one subject mapped onto cmu15, or ``None`` if absent."""
    from sdm_jax.data import h36m
    from sdm_jax.skeletons import convert

    path = shared_dir() / "data" / "h36m" / "positions_3d_10hz.npz"
    if not path.is_file():
        return None
    seqs = h36m.load_sequences(path, subjects=[subject])
    if n_seqs is not None and n_seqs < len(seqs):
        seqs = [seqs[i] for i in np.linspace(0, len(seqs) - 1, n_seqs).round().astype(int)]
    return [(s.key, convert(s.positions[:max_frames].astype(np.float64) * 1000.0, "h36m17",
                            "cmu15")) for s in seqs], 10.0


def view(world, rng):
    """Camera-frame mm ``(T, 3, P)`` (root-centred) and pixels ``(T, 2, P)`` of a slow pan."""
    from sdm_jax.data.projection import orbit_orthographic

    T = world.shape[0]
    az = rng.uniform(0, 360) + np.linspace(0, 90, T)
    x2d, cam, _ = orbit_orthographic(world, az)
    return cam, CENTRE_PX + PX_PER_MM * x2d


def dropouts(T, P, rng, mean_missing=1.5, max_missing=3, run=(4, 30)):
    """``(T, P)`` bool missing mask: runs of one joint, about ``mean_missing`` a frame."""
    miss = np.zeros((T, P), bool)
    target = mean_missing * T
    tries = 0
    while miss.sum() < target and tries < 100 * T:
        tries += 1
        j, L = rng.integers(P), rng.integers(run[0], run[1] + 1)
        s = rng.integers(0, max(T - L, 0) + 1)
        new = miss.copy()
        new[s:s + L, j] = True
        if new[s:s + L].sum(axis=1).max() <= max_missing:
            miss = new
    return miss


def make_inputs(seqs, noise_px, seed):
    """Per sequence ``(x2d px, weights, gt camera mm)`` for one condition."""
    rng = np.random.default_rng(seed)
    out = []
    for _, world in seqs:
        cam, x = view(world, rng)
        x = x + noise_px * rng.standard_normal(x.shape)
        miss = dropouts(x.shape[0], x.shape[2], rng)
        x[np.broadcast_to(miss[:, None], x.shape)] = 0.0
        out.append((x, (~miss).astype(np.float64), cam))
    return out


# -- filters ----------------------------------------------------------------------------------
def one_euro(x, fps, min_cutoff, beta, d_cutoff=1.0):
    """One Euro filter (Casiez et al. 2012) along axis 0 of ``x`` ``(T, ...)``."""
    def alpha(cut):
        tau = 1.0 / (2 * np.pi * cut)
        return 1.0 / (1.0 + tau * fps)

    y = np.empty_like(x)
    y[0], dx = x[0], np.zeros_like(x[0])
    ad = alpha(d_cutoff)
    for t in range(1, x.shape[0]):
        dx = ad * (x[t] - y[t - 1]) * fps + (1 - ad) * dx
        a = alpha(min_cutoff + beta * np.abs(dx))
        y[t] = a * x[t] + (1 - a) * y[t - 1]
    return y


def savgol(x, window, order):
    from scipy.signal import savgol_filter

    w = min(window, x.shape[0] - (1 - x.shape[0] % 2))
    if w <= order:
        return x
    return savgol_filter(x, w, order, axis=0, mode="interp")


# -- metrics ----------------------------------------------------------------------------------
def root_aligned(p):
    return p - p[:, :, :1]


def metrics(est_px, gt, rotation=None):
    """Dict of PA-MPJPE, root MPJPE, acceleration error (mm) and flip fraction."""
    from sdm_jax.metrics import pa_mpjpe

    est = root_aligned(est_px / PX_PER_MM)
    g = root_aligned(gt)
    pa = np.asarray(pa_mpjpe(est.astype(np.float32), g.astype(np.float32)), np.float64)
    mp = np.linalg.norm(est - g, axis=1).mean(axis=1)
    acc = (np.linalg.norm(np.diff(est, 2, axis=0) - np.diff(g, 2, axis=0), axis=1).mean(axis=1)
           if est.shape[0] > 2 else np.zeros(0))
    out = {"pa_sum": pa.sum(), "mpjpe_sum": mp.sum(), "acc_sum": acc.sum(),
           "frames": est.shape[0], "acc_frames": acc.shape[0]}
    if rotation is not None:
        Q = np.concatenate([rotation, np.cross(rotation[:, 0], rotation[:, 1])[:, None]], 1)
        c = (np.einsum("tij,tij->t", Q[1:], Q[:-1]) - 1) / 2
        ang = np.degrees(np.arccos(np.clip(c, -1, 1)))
        out.update(flip_sum=float((ang > 90).sum()), pairs=ang.shape[0])
    return out


def summarise(parts):
    tot = {k: sum(p[k] for p in parts) for k in parts[0]}
    s = {"PA-MPJPE": tot["pa_sum"] / tot["frames"], "MPJPE": tot["mpjpe_sum"] / tot["frames"],
         "accel": tot["acc_sum"] / max(tot["acc_frames"], 1)}
    if "flip_sum" in tot:
        s["flip"] = tot["flip_sum"] / max(tot["pairs"], 1)
    return s


# -- methods ----------------------------------------------------------------------------------
def lift_all(inputs, d):
    from sdm_jax import lift

    x = np.concatenate([i[0] for i in inputs])
    w = np.concatenate([i[1] for i in inputs])
    r = lift(x, d, weights=w, bone_prior=None, flip_average=False)
    cuts = np.cumsum([i[0].shape[0] for i in inputs])[:-1]
    return list(zip(np.split(r.pose3d_camera, cuts), np.split(r.rotation, cuts)))


def sequence_all(inputs, d, smoothness, fps):
    from sdm_jax import lift_sequence

    rs = lift_sequence([i[0] for i in inputs], d, weights=[i[1] for i in inputs],
                       smoothness=smoothness, fps=fps)
    return [(r.pose3d_camera, r.rotation) for r in rs]


def score(outs, inputs, filt=None):
    parts = []
    for (pose, rot), (_, _, gt) in zip(outs, inputs):
        p = pose.astype(np.float64)
        if filt is not None:
            p = filt(p)
        parts.append(metrics(p, gt, rot))
    return summarise(parts)


def tune(name, grid, evaluate):
    """``(best value, {value: MPJPE})`` by the lowest root-aligned MPJPE on training data."""
    from tqdm.auto import tqdm

    scores = {}
    for v in tqdm(grid, desc=f"tune {name}", leave=False):
        scores[v] = evaluate(v)["MPJPE"]
    best = min(scores, key=scores.get)
    return best, {str(k): v for k, v in scores.items()}


def run_condition(name, train, test, fps, d, noise, seed, smooth_grid, oe_grid, sg_grid):
    """One noise level: tune on ``train``, score every method on ``test``."""
    tr_in = make_inputs(train, noise, seed + 1000 + int(noise))
    te_in = make_inputs(test, noise, seed + int(noise))
    tr_lift = lift_all(tr_in, d)
    oe, oe_s = tune("one euro", oe_grid, lambda v: score(
        tr_lift, tr_in, lambda p: one_euro(p, fps, *v)))
    sg, sg_s = tune("savgol", sg_grid, lambda v: score(tr_lift, tr_in, lambda p: savgol(p, *v)))
    sm, sm_s = tune("smoothness", smooth_grid, lambda v: score(
        sequence_all(tr_in, d, v, fps), tr_in))
    te_lift = lift_all(te_in, d)
    rows = {
        "lift": score(te_lift, te_in),
        "lift + One Euro": score(te_lift, te_in, lambda p: one_euro(p, fps, *oe)),
        "lift + Savitzky-Golay": score(te_lift, te_in, lambda p: savgol(p, *sg)),
        "lift_sequence": score(sequence_all(te_in, d, sm, fps), te_in),
    }
    print(f"{name} noise {noise:g} px: " + "; ".join(
        f"{k}: PA {v['PA-MPJPE']:.1f} MPJPE {v['MPJPE']:.1f} acc {v['accel']:.2f} "
        f"flip {v['flip']:.4f}" for k, v in rows.items()), flush=True)
    return {"dataset": name, "noise_px": noise, "methods": rows, "fps": fps,
            "tuned": {"one_euro": {"min_cutoff": oe[0], "beta": oe[1], "train_mpjpe": oe_s},
                      "savgol": {"window": sg[0], "order": sg[1], "train_mpjpe": sg_s},
                      "smoothness": {"value": sm, "train_mpjpe": sm_s}},
            "test_frames": int(sum(i[0].shape[0] for i in te_in)),
            "train_frames": int(sum(i[0].shape[0] for i in tr_in)),
            "missing_per_frame": float(np.mean(np.concatenate(
                [1 - i[1] for i in te_in]).sum(axis=1)))}


def run_dataset(name, train, test, fps, d, noises, seed, *grids):
    return [run_condition(name, train, test, fps, d, n, seed, *grids) for n in noises]


def throughput(inputs, d, smoothness, fps, repeats=2):
    """Frames/s of ``lift`` and ``lift_sequence`` on the same frames (best of ``repeats`` after
    one compiling call)."""
    from sdm_jax import lift, lift_sequence

    x = [i[0] for i in inputs]
    w = [i[1] for i in inputs]
    F = sum(a.shape[0] for a in x)
    out = {}
    for name, fn in (("lift", lambda: lift(np.concatenate(x), d, weights=np.concatenate(w),
                                               bone_prior=None, flip_average=False)),
                     ("lift_sequence", lambda: lift_sequence(x, d, weights=w, fps=fps,
                                                             smoothness=smoothness))):
        fn()
        best = min(_timed(fn) for _ in range(repeats))
        out[name] = F / best
    out["frames"] = F
    return out


def _timed(fn):
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


def trajectory_plot(path, inputs, outs_lift, outs_seq, sg, fps, joint, seq=0):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from sdm_jax.skeletons import get_skeleton

    gt = root_aligned(inputs[seq][2])
    pl = root_aligned(outs_lift[seq][0] / PX_PER_MM)
    ps = root_aligned(outs_seq[seq][0] / PX_PER_MM)
    pf = savgol(pl, *sg)
    j = get_skeleton("cmu15").index(joint)
    t = np.arange(gt.shape[0]) / fps
    miss = inputs[seq][1][:, j] == 0
    fig, axes = plt.subplots(3, 1, figsize=(8, 6.5), sharex=True)
    for c, ax in enumerate(axes):
        ax.plot(t, gt[:, c, j], color="k", lw=2, label="truth")
        ax.plot(t, pl[:, c, j], color="tab:red", lw=0.8, alpha=0.8, label="lift (per frame)")
        ax.plot(t, pf[:, c, j], color="tab:orange", lw=1, label="lift + Savitzky-Golay")
        ax.plot(t, ps[:, c, j], color="tab:blue", lw=1.2, label="lift_sequence")
        if miss.any():
            ax.fill_between(t, *ax.get_ylim(), where=miss, color="0.85", step="mid", zorder=0)
        ax.set_ylabel(f"{'xyz'[c]} (camera, mm)")
    axes[0].legend(fontsize=7, ncol=4, loc="upper left")
    axes[0].set_title(f"{joint}, root-aligned, 5 px noise + dropouts (grey: {joint} missing)",
                      fontsize=9)
    axes[-1].set_xlabel("time (s)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def write_md(path, doc):
    L = ["# Video lifting: per-frame `lift`, post-hoc filters and `lift_sequence`", "",
         f"Command: `{doc['command']}`  ", (f"Date: {doc['date']}; machine: {doc['hardware']}; "
         f"commit {doc['commit']}."), "",
         "Data: " + doc["data"], "",
         ("Settings per condition (filters and smoothness chosen on the training sequences by "
         "root-aligned MPJPE; see `temporal.json`). accel: acceleration error, mm/frame^2; "
         "flip: fraction of consecutive frames whose cameras differ by > 90 degrees."), ""]
    for r in doc["results"]:
        t = r["tuned"]
        L += [(f"## {r['dataset']}, noise {r['noise_px']:g} px, dropouts "
              f"({r['missing_per_frame']:.2f} missing joints/frame), {r['test_frames']} test "
              "frames"), "",
              (f"One Euro min_cutoff {t['one_euro']['min_cutoff']:g} Hz, beta "
              f"{t['one_euro']['beta']:g}; Savitzky-Golay window {t['savgol']['window']}, order "
              f"{t['savgol']['order']}; smoothness {t['smoothness']['value']:g}."), "",
              "| method | PA-MPJPE (mm) | MPJPE root-aligned (mm) | accel (mm/frame^2) | flip |",
              "|---|---|---|---|---|"]
        for k, v in r["methods"].items():
            L.append(f"| {k} | {v['PA-MPJPE']:.1f} | {v['MPJPE']:.1f} | {v['accel']:.2f} | "
                     f"{v['flip']:.4f} |")
        L.append("")
    tp = doc["throughput"]
    L += ["## Throughput", "",
          f"{tp['frames']} test frames (5 px condition), compiled programs, best of 2:", "",
          "| method | frames/s |", "|---|---|",
          f"| lift | {tp['lift']:.0f} |", f"| lift_sequence | {tp['lift_sequence']:.0f} |", "",
          f"Trajectory plot: `{doc['plot']}`.", ""]
    Path(path).write_text("\n".join(L))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="a small run (smoke test)")
    ap.add_argument("--test-frames", type=int, default=None)
    ap.add_argument("--train-seqs", type=int, default=None)
    ap.add_argument("--train-frames", type=int, default=None)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-h36m", action="store_true")
    ap.add_argument("--h36m-seqs", type=int, default=10, help="S9 sequences (spread over S9)")
    ap.add_argument("--h36m-frames", type=int, default=600, help="frames per S9 sequence")
    ap.add_argument("--out", default=str(REPO / "benchmarks" / "results" / "temporal"))
    args = ap.parse_args(argv)
    q = args.quick
    test_frames = args.test_frames or (60 if q else 1200)
    train_seqs = args.train_seqs or (1 if q else 8)
    train_frames = args.train_frames or (60 if q else 600)
    grids = ((1.0,), [(1.0, 0.003), (3.0, 0.003)], [(9, 2), (17, 2)]) if q else (
        SMOOTHNESS_GRID, ONE_EURO_GRID, SAVGOL_GRID)
    noises = (5.0,) if q else NOISES

    from sdm_jax import Dictionary

    d = Dictionary.default("sdm")
    train, fps = cmu_sequences("train", train_seqs, train_frames)
    test, _ = cmu_sequences("test", 2 if q else None, test_frames)
    results = run_dataset("CMU", train, test, fps, d, noises, args.seed, *grids)
    five = next(r for r in results if r["noise_px"] == 5.0)
    sm = five["tuned"]["smoothness"]["value"]
    te5 = make_inputs(test, 5.0, args.seed + 5)
    tp = throughput(te5, d, sm, fps, repeats=1 if q else 2)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    plot = out.with_name(out.name + "_trajectory.png")
    ol = lift_all(te5, d)
    os_ = sequence_all(te5, d, sm, fps)
    sg = (five["tuned"]["savgol"]["window"], five["tuned"]["savgol"]["order"])
    trajectory_plot(plot, te5, ol, os_, sg, fps, "LWrist")
    data = (f"CMU test split ({len(test)} sequences, at most {test_frames} frames each, "
            f"{fps:g} Hz), tuning on {len(train)} CMU train sequences (at most {train_frames} "
            "frames each); shipped dictionary cmu15_sdm")
    if not (q or args.no_h36m):
        h_test = h36m_sequences("S9", args.h36m_seqs, args.h36m_frames)
        h_train = h36m_sequences("S1", train_seqs, train_frames)
        if h_test is not None:
            results += run_dataset("Human3.6M S9", h_train[0], h_test[0], h_test[1], d, noises,
                                   args.seed, *grids)
            data += (f"; Human3.6M S9 ({len(h_test[0])} sequences spread over S9, at most "
                     f"{args.h36m_frames} frames each, 10 Hz, h36m17 mapped to cmu15), tuning on "
                     f"{len(h_train[0])} S1 sequences")
    doc = {"command": "python benchmarks/temporal.py" + (" " + " ".join(argv or sys.argv[1:])
                                                          ).rstrip(),
           "date": datetime.date.today().isoformat(),
           "hardware": f"{_cores()}-core {platform.machine()} CPU, {platform.system()}, "
                       f"Python {platform.python_version()}",
           "commit": _commit(), "data": data, "results": results, "throughput": tp,
           "plot": plot.name}
    out.with_suffix(".json").write_text(json.dumps(doc, indent=1, default=float))
    with open(out.with_suffix(".csv"), "w", newline="") as f:
        wr = csv.writer(f)
        wr.writerow(["dataset", "noise_px", "method", "pa_mpjpe_mm", "mpjpe_root_mm",
                     "accel_mm_per_frame2", "flip_fraction"])
        for r in results:
            for k, v in r["methods"].items():
                wr.writerow([r["dataset"], r["noise_px"], k, f"{v['PA-MPJPE']:.3f}",
                             f"{v['MPJPE']:.3f}", f"{v['accel']:.4f}", f"{v['flip']:.5f}"])
    write_md(out.with_suffix(".md"), doc)
    print(f"throughput: lift {tp['lift']:.0f} frames/s, lift_sequence "
          f"{tp['lift_sequence']:.0f} frames/s")
    print(f"wrote {out.with_suffix('.md')}")
    return 0


def _cores():
    from sdm_jax.engine import usable_cores

    return usable_cores()


def _commit():
    import subprocess

    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO,
                              capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return None


if __name__ == "__main__":
    sys.exit(main())
