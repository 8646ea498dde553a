"""Differentiable-SDM benchmarks on CMU (paper's orbiting orthographic camera).

Parts (``--part``):

* ``tune``: gradient descent on (log alpha, log beta) through the solver versus a grid search
  over the paper's ranges, same validation split (CMU train); both optima evaluated on CMU test.
  Writes ``results/tune_compare.json`` and ``.png``.
* ``unroll``: implicit versus unrolled gradients (accuracy against the implicit one, warm time
  per call, compiled temporary memory) in float64. ``results/tune_unroll.json`` and ``.png``.
* ``finetune``: fine-tune the shipped CMU dictionaries through the solver (``SDMLayer``) with
  3D supervision on CMU train frames; held-out PA-MPJPE before/after with ``lift``.
  ``results/tune_finetune.json`` and ``.png``.

Usage: ``python benchmarks/tune_compare.py --part tune`` (needs ../shared or $SDM_SHARED).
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

RESULTS = Path(__file__).resolve().parent / "results"


def _cmu_path() -> Path:
    env = os.environ.get("SDM_SHARED")
    base = Path(env) if env else Path(__file__).resolve().parents[2] / "shared"
    path = base / "data" / "cmu" / "positions_3d.npz"
    if not path.is_file():
        sys.exit(f"CMU data not found at {path} (set SDM_SHARED)")
    return path


def _env():
    import jax

    return {"jax": jax.__version__, "backend": jax.default_backend(),
            "cpu_count": os.cpu_count(), "machine": platform.machine(),
            "note": "timings are indicative: measured with the second core of a 2-core CPU busy"}


def part_tune(args):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from sdm_jax import Dictionary
    from sdm_jax.tune import cmu_frames, evaluate, grid_search, tune_gradient

    d = Dictionary.default("sdm")
    xv, gv = cmu_frames(_cmu_path(), "train", args.val_frames)
    xt, gt = cmu_frames(_cmu_path(), "test", args.test_frames)
    tr = tune_gradient(xv, gv, d, alpha0=args.alpha0, beta0=args.beta0, steps=args.steps,
                       learning_rate=args.lr, progress=True)
    gr = grid_search(xv, gv, d, progress=True)
    start = evaluate(xt, gt, d, args.alpha0, args.beta0)
    out = {
        "setup": {"dictionary": repr(d), "validation": f"CMU train, {args.val_frames} frames",
                  "test": f"CMU test, {args.test_frames} frames", "loss": "mean PA-MPJPE (mm)",
                  "gradient": f"Adam lr={args.lr} on (log alpha, log beta), {args.steps} steps, "
                              f"start alpha={args.alpha0} beta={args.beta0}",
                  "grid_alphas": gr.alphas.tolist(), "grid_betas": gr.betas.tolist(),
                  "env": _env()},
        "start": {"alpha": args.alpha0, "beta": args.beta0,
                  "val_pa_mpjpe_mm": tr.history[0]["loss"], "test_pa_mpjpe_mm": start},
        "gradient": {"alpha": tr.alpha, "beta": tr.beta, "val_pa_mpjpe_mm": tr.loss,
                     "test_pa_mpjpe_mm": evaluate(xt, gt, d, tr.alpha, tr.beta),
                     "solver_calls": tr.solver_calls, "wall_s": tr.wall_s,
                     "history": tr.history},
        "grid": {"alpha": gr.alpha, "beta": gr.beta, "val_pa_mpjpe_mm": gr.loss,
                 "test_pa_mpjpe_mm": evaluate(xt, gt, d, gr.alpha, gr.beta),
                 "solver_calls": gr.solver_calls, "wall_s": gr.wall_s,
                 "errors": gr.errors.tolist()},
    }
    (RESULTS / "tune_compare.json").write_text(json.dumps(out, indent=1))
    fig, ax = plt.subplots(1, 2, figsize=(11, 4.2))
    # grid values at alpha or beta = 0 cannot sit on log axes: plot against index positions
    im = ax[0].imshow(gr.errors, origin="lower", cmap="viridis", aspect="auto")
    ax[0].set_xticks(range(gr.betas.size), [f"{b:g}" for b in gr.betas])
    ax[0].set_yticks(range(gr.alphas.size), [f"{a:g}" for a in gr.alphas])
    ax[0].set_xlabel("beta")
    ax[0].set_ylabel("alpha")
    fig.colorbar(im, ax=ax[0], label="val PA-MPJPE (mm)")
    pa = [np.interp(h["alpha"], gr.alphas, np.arange(gr.alphas.size)) for h in tr.history]
    pb = [np.interp(h["beta"], gr.betas, np.arange(gr.betas.size)) for h in tr.history]
    ax[0].plot(pb, pa, "w.-", label="gradient path")
    i, j = np.unravel_index(np.argmin(gr.errors), gr.errors.shape)
    ax[0].plot([j], [i], "r*", ms=14, label="grid optimum")
    ax[0].legend(loc="upper right", fontsize=8)
    ax[0].set_title("validation error over the grid (index axes)")
    best = np.minimum.accumulate([h["loss"] for h in tr.history])
    ax[1].plot(np.arange(1, best.size + 1), best, "o-", label="gradient (best so far)")
    flat = gr.errors.reshape(-1)
    ax[1].plot(np.arange(1, flat.size + 1), np.minimum.accumulate(flat), "-",
               label="grid (best so far, row order)")
    ax[1].set_xlabel("solver calls (validation-set solves)")
    ax[1].set_ylabel("val PA-MPJPE (mm)")
    ax[1].legend()
    ax[1].set_title("error versus solver calls")
    fig.tight_layout()
    fig.savefig(RESULTS / "tune_compare.png", dpi=90)
    print(json.dumps({k: {kk: vv for kk, vv in v.items() if kk not in ("history", "errors")}
                      for k, v in out.items() if k != "setup"}, indent=1))


def part_unroll(args):
    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from sdm_jax import Dictionary
    from sdm_jax.implicit import solve_differentiable
    from sdm_jax.metrics import pa_mpjpe
    from sdm_jax.solvers import alternating as alt
    from sdm_jax.tune import cmu_frames

    d = Dictionary.default("sdm", dtype=jnp.float64)
    x2d, gt = cmu_frames(_cmu_path(), "test", args.frames)
    x2d, gt = jnp.asarray(x2d), jnp.asarray(gt)
    cfg = alt.Config(max_iter=3000, tol=1e-14, inner_max_iter=300, inner_tol=1e-14)

    def make(mode, n):
        def loss(alpha, beta, Bu, x2d, gt):
            f = lambda x: solve_differentiable(x, Bu, d.Bv, alpha, beta, config=cfg, mode=mode,
                                               n_unroll=n, n_inner=args.n_inner).pose3d_camera
            return jnp.mean(pa_mpjpe(jax.vmap(f)(x2d), gt))
        return jax.jit(jax.value_and_grad(loss, argnums=(0, 1, 2)))

    a, b = jnp.asarray(0.1), jnp.asarray(1.0)
    rows = []
    ref = None
    for mode, n in [("implicit", 0)] + [("unrolled", n) for n in args.unroll]:
        fn = make(mode, max(n, 1))
        lowered = fn.lower(a, b, d.Bu, x2d, gt)
        t0 = time.perf_counter()
        comp = lowered.compile()
        t_compile = time.perf_counter() - t0
        mem = comp.memory_analysis()
        temp = None if mem is None else int(mem.temp_size_in_bytes)
        jax.block_until_ready(comp(a, b, d.Bu, x2d, gt))
        t0 = time.perf_counter()
        val, grads = jax.block_until_ready(comp(a, b, d.Bu, x2d, gt))
        t_run = time.perf_counter() - t0
        flat = np.concatenate([np.ravel(np.asarray(g)) for g in grads])
        if ref is None:
            ref = (float(val), flat, [np.asarray(g) for g in grads])
        rel = [float(np.linalg.norm(np.asarray(g) - r) / np.linalg.norm(r))
               for g, r in zip(grads, ref[2], strict=True)]
        rows.append({"mode": mode, "n_unroll": n or None, "loss_mm": float(val),
                     "rel_err_grad_alpha": rel[0], "rel_err_grad_beta": rel[1],
                     "rel_err_grad_Bu": rel[2], "run_s": t_run, "compile_s": t_compile,
                     "temp_bytes": temp})
        print(rows[-1])
    out = {"setup": {"frames": args.frames, "split": "CMU test", "dtype": "float64",
                     "loss": "mean PA-MPJPE (mm) of pose3d_camera at alpha=0.1, beta=1",
                     "reference": "implicit gradient (tight primal, Newton-polished)",
                     "n_inner": args.n_inner, "env": _env()},
           "rows": rows}
    (RESULTS / "tune_unroll.json").write_text(json.dumps(out, indent=1))
    un = [r for r in rows if r["mode"] == "unrolled"]
    fig, ax = plt.subplots(1, 3, figsize=(12, 3.6))
    ns = [r["n_unroll"] for r in un]
    for key, lab in (("rel_err_grad_alpha", "d/d alpha"), ("rel_err_grad_beta", "d/d beta"),
                     ("rel_err_grad_Bu", "d/d Bu")):
        ax[0].semilogy(ns, [max(r[key], 1e-17) for r in un], "o-", label=lab)
    ax[0].set_xlabel("unrolled outer iterations")
    ax[0].set_ylabel("relative error vs implicit")
    ax[0].legend()
    ax[1].plot(ns, [r["run_s"] for r in un], "o-", label="unrolled")
    ax[1].axhline(rows[0]["run_s"], color="k", ls="--", label="implicit")
    ax[1].set_xlabel("unrolled outer iterations")
    ax[1].set_ylabel("value+grad time (s)")
    ax[1].legend()
    if all(r["temp_bytes"] is not None for r in rows):
        ax[2].plot(ns, [r["temp_bytes"] / 2**20 for r in un], "o-", label="unrolled")
        ax[2].axhline(rows[0]["temp_bytes"] / 2**20, color="k", ls="--", label="implicit")
        ax[2].set_ylabel("compiled temp memory (MiB)")
        ax[2].legend()
    ax[2].set_xlabel("unrolled outer iterations")
    fig.tight_layout()
    fig.savefig(RESULTS / "tune_unroll.png", dpi=90)


def part_finetune(args):
    import jax.numpy as jnp
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from sdm_jax import Dictionary
    from sdm_jax.nn import SDMLayer, fit
    from sdm_jax.tune import cmu_frames, evaluate

    d = Dictionary.default("sdm")
    # training frames: CMU train split, offset from the tune part's validation frames
    xtr, gtr = cmu_frames(_cmu_path(), "train", args.train_frames + 1)
    xtr, gtr = xtr[1:], gtr[1:]
    xt, gt = cmu_frames(_cmu_path(), "test", args.test_frames)
    layer = SDMLayer.from_dictionary(d, args.alpha, args.beta)
    before_test = evaluate(xt, gt, d, args.alpha, args.beta)
    before_train = evaluate(xtr, gtr, d, args.alpha, args.beta)
    res = fit(layer, xtr, gtr, steps=args.steps, learning_rate=args.ft_lr,
              batch_size=args.batch, train_hyper=True, progress=True)
    tuned = res.layer
    dn = tuned.to_dictionary(skeleton=d.skeleton, metadata={"fine_tuned_from": "cmu15_sdm"})
    a, b = float(tuned.alpha), float(tuned.beta)
    after_test = evaluate(xt, gt, dn, a, b)
    after_train = evaluate(xtr, gtr, dn, a, b)
    # the dictionaries alone (hyperparameters reset) separate the two effects
    dict_only = evaluate(xt, gt, dn, args.alpha, args.beta)
    out = {"setup": {"train": f"CMU train, {args.train_frames} frames", "test":
                     f"CMU test, {args.test_frames} frames", "steps": args.steps,
                     "batch": args.batch, "lr": args.ft_lr, "loss": "PA-MPJPE (mm), pose3d_camera",
                     "start": {"alpha": args.alpha, "beta": args.beta}, "env": _env()},
           "before": {"train_pa_mpjpe_mm": before_train, "test_pa_mpjpe_mm": before_test},
           "after": {"train_pa_mpjpe_mm": after_train, "test_pa_mpjpe_mm": after_test,
                     "alpha": a, "beta": b,
                     "test_pa_mpjpe_mm_dictionaries_only": dict_only},
           "change_in_atoms_rel": float(jnp.linalg.norm(tuned.Bu - d.Bu) / jnp.linalg.norm(d.Bu)),
           "losses": res.losses, "wall_s": res.wall_s}
    (RESULTS / "tune_finetune.json").write_text(json.dumps(out, indent=1))
    fig, ax = plt.subplots(figsize=(5, 3.5))
    ax.plot(res.losses, ".-", label="training minibatch")
    ax.axhline(before_test, color="C1", ls="--", label=f"test before {before_test:.1f}")
    ax.axhline(after_test, color="C1", label=f"test after {after_test:.1f}")
    ax.set_xlabel("Adam step")
    ax.set_ylabel("PA-MPJPE (mm)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(RESULTS / "tune_finetune.png", dpi=90)
    print(json.dumps({k: v for k, v in out.items() if k != "losses"}, indent=1))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--part", choices=("tune", "unroll", "finetune"), required=True)
    p.add_argument("--val-frames", type=int, default=32)
    p.add_argument("--test-frames", type=int, default=100)
    p.add_argument("--steps", type=int, default=15)
    p.add_argument("--lr", type=float, default=0.2)
    p.add_argument("--alpha0", type=float, default=0.1)
    p.add_argument("--beta0", type=float, default=1.0)
    p.add_argument("--frames", type=int, default=2, help="unroll: frames")
    p.add_argument("--n-inner", type=int, default=50, help="unroll: FISTA steps per iteration")
    p.add_argument("--unroll", type=int, nargs="+", default=[5, 20, 50])
    p.add_argument("--train-frames", type=int, default=96)
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--ft-lr", type=float, default=2e-3, help="finetune: Adam step")
    p.add_argument("--alpha", type=float, default=0.1, help="finetune: start alpha")
    p.add_argument("--beta", type=float, default=1.0, help="finetune: start beta")
    args = p.parse_args(argv)
    RESULTS.mkdir(parents=True, exist_ok=True)
    {"tune": part_tune, "unroll": part_unroll, "finetune": part_finetune}[args.part](args)


if __name__ == "__main__":
    main()
