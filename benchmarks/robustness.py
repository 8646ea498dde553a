"""Robustness of lifting to missing joints and 2D noise: weighted vs unweighted solving.

    python benchmarks/robustness.py [--frames 100] [--noise 5] [--seed 0] [--init multistart]

Protocol (CMU, the paper's orbit camera): the CMU test split (``sdm_jax.data.cmu``, cmu15),
``--frames`` frames sampled evenly over all test sequences, projected orthographically by
``sdm_jax.data.projection.orbit_orthographic`` from a camera circling the subject (azimuth
``360 i / F``), then put into image pixels as a detector would report them:
``u = 500 + 0.4 * x_mm`` (a 1.4 m subject is about 570 px tall in a 1000 px image), so a
detector's ``(0, 0)`` default for a missing joint is far from the body, as in real files.

Per frame ``k`` joints (0..3, uniformly among all 15, seeded) are removed and optionally
i.i.d. Gaussian noise of ``--noise`` px is added to every coordinate. Three ways to solve:

* ``weighted``: missing joints get weight 0 (their coordinates are set to (0, 0), which the
  weighted objective ignores); all others weight 1.
* ``centroid``: unweighted (all weights 1), missing joints placed at the 2D centroid of the
  visible ones (a common "fill in" that is at least near the body).
* ``zero``: unweighted, missing joints left at the detector's ``(0, 0)``.

Lifting: ``sdm_jax.lift`` with the shipped default SDM dictionary (``Dictionary.default("sdm")``,
learned on the CMU train split; its sha256 is recorded), ``init="multistart"``, ``alpha=0.1,
beta=10`` (the ``sdm demo`` / ``sdm lift`` defaults), default solver settings. Error: PA-MPJPE in mm of the camera-frame estimate against the ground truth,
averaged over all 15 joints (``all``) and over the removed joints only (``missing``).
Writes ``benchmarks/results/robustness.{json,md,png}``.
"""

from __future__ import annotations

import argparse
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
MISSING = (0, 1, 2, 3)
FILLS = ("weighted", "centroid", "zero")


def shared_dir() -> Path:
    env = os.environ.get("SDM_SHARED")
    return Path(env) if env else REPO.parent / "shared"


def test_frames(n_frames: int):
    """``(F, 3, 15)`` world mm of ``n_frames`` frames spread evenly over the CMU test split."""
    from sdm_jax.data import cmu

    seqs = cmu.load_sequences(shared_dir() / "data" / "cmu" / "positions_3d.npz", split="test")
    poses = np.concatenate([s.positions for s in seqs]).astype(np.float64) * 1000.0
    idx = np.linspace(0, poses.shape[0] - 1, n_frames).round().astype(int)
    return poses[idx], len(seqs), poses.shape[0]


def git_commit() -> str | None:
    import subprocess

    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True,
                              text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return None


def dictionary_sha256() -> str:
    """Which shipped dictionary the numbers belong to (it is relearned now and then)."""
    import hashlib
    from importlib import resources

    ref = resources.files("sdm_jax") / "assets" / "cmu15_sdm.npz"
    return hashlib.sha256(ref.read_bytes()).hexdigest()


def mean_shape(n_frames: int = 2000, iters: int = 5):
    """``(3, 15)`` Procrustes mean (rotation only, centred, mm) of CMU *train* poses: the
    prediction of a method that ignores the 2D input, as a reference for the errors."""
    from sdm_jax.data import cmu

    seqs = cmu.load_sequences(shared_dir() / "data" / "cmu" / "positions_3d.npz", split="train")
    poses = np.concatenate([s.positions for s in seqs]).astype(np.float64) * 1000.0
    poses = poses[np.linspace(0, poses.shape[0] - 1, n_frames).round().astype(int)]
    c = poses - poses.mean(axis=2, keepdims=True)
    ref = c[0]
    for _ in range(iters):
        U, _, Vt = np.linalg.svd(np.einsum("dp,fep->fde", ref, c))        # ref c^T per frame
        D = np.ones((c.shape[0], 3))
        D[:, 2] = np.sign(np.linalg.det(U @ Vt))
        R = np.einsum("fij,fj,fjk->fik", U, D, Vt)
        ref = np.einsum("fij,fjp->fip", R, c).mean(axis=0)
    return ref


def corrupt(x2d, k: int, fill: str, rng):
    """Remove ``k`` random joints per frame. Returns ``(x2d, weights, missing mask)``.

    x2d: ``(F, 2, P)`` px. Returns ``(F, 2, P)``, ``(F, P)``, ``(F, P)`` bool.
    """
    F, _, P = x2d.shape
    mask = np.zeros((F, P), bool)
    for f in range(F):
        mask[f, rng.choice(P, size=k, replace=False)] = True
    x = x2d.copy()
    w = np.ones((F, P))
    if fill == "weighted":
        x[np.broadcast_to(mask[:, None], x.shape)] = 0.0
        w[mask] = 0.0
    elif fill == "zero":
        x[np.broadcast_to(mask[:, None], x.shape)] = 0.0
    elif fill == "centroid":
        vis = ~mask
        c = (x2d * vis[:, None]).sum(axis=2) / vis.sum(axis=1)[:, None]   # (F, 2)
        x = np.where(mask[:, None], c[:, :, None], x2d)
    else:
        raise ValueError(fill)
    return x, w, mask


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--noise", type=float, default=5.0, help="2D noise std in px (0.4 px/mm)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--alpha", type=float, default=0.1)
    ap.add_argument("--beta", type=float, default=10.0)
    ap.add_argument("--init", default="multistart", choices=("multistart", "identity", "convex"))
    ap.add_argument("--out", default=str(REPO / "benchmarks" / "results" / "robustness"))
    args = ap.parse_args(argv)

    from sdm_jax import Dictionary, lift
    from sdm_jax.data.projection import add_noise_2d, orbit_orthographic
    from sdm_jax.metrics import per_joint_pa_mpjpe

    world, n_seq, n_total = test_frames(args.frames)
    x_mm, gt_cam, _ = orbit_orthographic(world)
    x_px = CENTRE_PX + PX_PER_MM * x_mm
    d = Dictionary.default("sdm")

    conds, xs, ws, masks = [], [], [], []
    for noise in (0.0, args.noise):
        clean = x_px if noise == 0 else add_noise_2d(x_px, noise, seed=args.seed + 1)
        for k in MISSING:
            for fill in (FILLS if k else ("weighted",)):
                # same removed joints for every fill at a given (k, noise): paired comparison
                rng = np.random.default_rng(1000 * args.seed + k)
                x, w, m = corrupt(clean, k, fill, rng)
                conds.append({"noise_px": noise, "missing": k, "fill": fill})
                xs.append(x), ws.append(w), masks.append(m)
    F = args.frames
    t0 = time.perf_counter()
    res = lift(np.concatenate(xs), d, alpha=args.alpha, beta=args.beta, method="sdm",
               init=args.init, weights=np.concatenate(ws), batch_size=4096,
               bone_prior=None, flip_average=False)
    wall = time.perf_counter() - t0
    gt_all = np.concatenate([gt_cam] * len(conds))
    from sdm_jax.metrics import pa_mpjpe

    prior_only = float(np.asarray(pa_mpjpe(np.broadcast_to(mean_shape(), gt_cam.shape),
                                           gt_cam)).mean())
    pj = np.asarray(per_joint_pa_mpjpe(res.pose3d_camera, gt_all), np.float64)  # (C F, P)
    for c, cond in enumerate(conds):
        e, m = pj[c * F:(c + 1) * F], masks[c]
        per_frame = e.mean(axis=1)
        cond.update(pa_mpjpe_mm=float(per_frame.mean()), median_mm=float(np.median(per_frame)),
                    missing_joints_mm=float(e[m].mean()) if m.any() else None,
                    converged=float(res.converged[c * F:(c + 1) * F].mean()))
    out = {
        "protocol": {"data": "CMU test split, cmu15", "sequences": n_seq, "test_frames": n_total,
                     "frames_used": F, "camera": "orbit_orthographic (azimuth 360 i / F)",
                     "pixels": f"u = {CENTRE_PX} + {PX_PER_MM} * x_mm",
                     "noise_px": args.noise, "seed": args.seed,
                     "dictionary": repr(d), "dictionary_sha256": dictionary_sha256(),
                     "init": args.init, "alpha": args.alpha, "beta": args.beta,
                     "metric": "PA-MPJPE mm, mean over frames of the mean over 15 joints"},
        "results": conds,
        "reference_mean_shape_mm": prior_only,
        "lift_wall_s": wall, "frames_lifted": F * len(conds),
        "platform": platform.platform(), "python": platform.python_version(),
        "git_commit": os.environ.get("SDM_GIT_COMMIT") or git_commit(),
    }
    base = Path(args.out)
    base.parent.mkdir(parents=True, exist_ok=True)
    base.with_suffix(".json").write_text(json.dumps(out, indent=2) + "\n")
    base.with_suffix(".md").write_text(markdown(out) + "\n")
    plot(out, base.with_suffix(".png"))
    print(markdown(out))
    print(f"lifted {F * len(conds)} frames in {wall:.0f} s; wrote {base}.{{json,md,png}}")
    return 0


def _cell(results, noise, k, fill, key="pa_mpjpe_mm"):
    for r in results:
        if r["noise_px"] == noise and r["missing"] == k and r["fill"] == (fill if k else
                                                                          "weighted"):
            return r[key]
    return None


def markdown(out) -> str:
    p, res = out["protocol"], out["results"]
    intro = (f"PA-MPJPE (mm) on {p['frames_used']} CMU test frames (orbit camera), shipped SDM "
             f"dictionary, init={p.get('init', 'identity')}, alpha={p['alpha']}, beta={p['beta']}; "
             "`k` random joints missing per "
             "frame. In brackets: the error on the missing joints alone.")
    header = ("| 2D noise | missing k | weighted (w=0) | unweighted, centroid fill | "
              "unweighted, (0,0) fill |")
    lines = [intro, "", header, "|---|---|---|---|---|"]
    tail = []
    if "reference_mean_shape_mm" in out:
        ref = (f"Reference: predicting the Procrustes mean of the CMU training poses for every "
               f"frame (ignoring the 2D input) scores {out['reference_mean_shape_mm']:.1f} mm.")
        tail = ["", ref]
    for noise in sorted({r["noise_px"] for r in res}):
        for k in MISSING:
            cells = []
            for fill in FILLS:
                v = _cell(res, noise, k, fill)
                mj = _cell(res, noise, k, fill, "missing_joints_mm")
                cells.append(f"{v:.1f}" + (f" ({mj:.0f})" if mj is not None else ""))
            lines.append(f"| {noise:g} px | {k} | " + " | ".join(cells) + " |")
    return "\n".join(lines + tail)


def plot(out, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    res = out["results"]
    noises = sorted({r["noise_px"] for r in res})
    fig, axes = plt.subplots(1, len(noises), figsize=(4.2 * len(noises), 3.4), sharey=True,
                             squeeze=False)
    for ax, noise in zip(axes[0], noises):
        for fill, style in zip(FILLS, ("o-", "s--", "^:")):
            ax.plot(MISSING, [_cell(res, noise, k, fill) for k in MISSING], style, label=fill)
        ax.set_xlabel("joints missing per frame")
        ax.set_title(f"2D noise {noise:g} px")
        ax.set_xticks(MISSING)
        if "reference_mean_shape_mm" in out:
            ax.axhline(out["reference_mean_shape_mm"], color="0.5", lw=1, ls="-.",
                       label="mean shape (no 2D)")
        ax.grid(alpha=0.3)
    axes[0, 0].set_ylabel("PA-MPJPE (mm)")
    axes[0, 0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
