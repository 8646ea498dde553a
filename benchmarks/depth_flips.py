"""Can the model's own objective resolve the limbs' depth ambiguity?

    python benchmarks/depth_flips.py --dictionary D.npz [--subject S8] [--frames 2000]
        [--prior training|sequence] [--data-root ../shared/data]
        [--out benchmarks/results/depth_flips.json]

Each frame of one Human3.6M subject (ground-truth 2D, four studio cameras, evenly spaced
frames) is lifted from the mean-shape start with the dictionary's recorded alpha/beta and the
bone prior (``training``: the S1 S5 S6 S7 mean proportions; ``sequence``: the frames' own),
at ``lift``'s default weights (``sdm_jax.lift.BONE_WEIGHTS``). Candidates: for every knee,
foot, elbow and wrist, the solution with that bone's depth reflected about its parent joint (the
subtree below it moving with it), which keeps every bone length and, under weak perspective,
the 2D. Each candidate's codes are fitted
to its 3D (the same L1/L2 penalties, 300 FISTA steps), then refined under the bone prior like
the solution itself, and the lowest prior objective is kept (optionally only when it is lower
by a relative margin). Reports the PA-MPJPE of the kept frames, of the solution refined once
more (the same number of refinement steps as every candidate), and of an oracle that keeps the
best candidate by its true error.

Writes ``.json``, ``.md`` and ``.png``. About 6 minutes on 2 CPU cores for 2,000 frames.
"""

from __future__ import annotations

import argparse
import datetime
import importlib
import platform
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks import _report
from benchmarks import reproduce as rep

SKELETON = "h36m17"
TRAIN = ("S1", "S5", "S6", "S7")
FLIPPED = ("RKnee", "RFoot", "LKnee", "LFoot", "LElbow", "LWrist", "RElbow", "RWrist")
MARGINS = (0.0, 0.01, 0.03)
PRIORS = ("training", "sequence")


def _subtree(parents, j):
    out, todo = [], [j]
    while todo:
        k = todo.pop()
        out.append(k)
        todo += [c for c, p in enumerate(parents) if p == k]
    return out


def main(argv=None) -> int:
    import jax
    import jax.numpy as jnp

    from sdm_jax import Dictionary, lift, metrics, protocols
    from sdm_jax.camera import complete_rotation
    from sdm_jax.lift import BONE_WEIGHTS
    from sdm_jax.protocols import _root_centre, _to_dictionary_skeleton
    from sdm_jax.skeletons import bone_matrix, bone_proportions
    from sdm_jax.solvers import alternating as alt
    from sdm_jax.solvers import bones

    lift_module = importlib.import_module("sdm_jax.lift")
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--dictionary", required=True)
    ap.add_argument("--subject", default="S8")
    ap.add_argument("--frames", type=int, default=2000)
    ap.add_argument("--prior", choices=PRIORS, default="training")
    ap.add_argument("--data-root", type=Path, default=REPO.parent / "shared" / "data")
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" /
                    "depth_flips.json")
    args = ap.parse_args(argv)
    root = args.data_root
    h36m = root / "h36m" / "positions_3d_10hz.npz"
    training = bone_proportions(np.concatenate(
        [protocols.build_h36m(h36m, subjects=[s], max_frames=500).gt3d for s in TRAIN]), SKELETON)
    ps = rep.build_set("h36m", root, stride=1, max_frames=args.frames, subjects=[args.subject])
    d = Dictionary.load(args.dictionary)
    alpha, beta = d.hyperparameters["alpha"], d.hyperparameters["beta"]
    x2d, gt, sk = _to_dictionary_skeleton(ps, d)
    F, P = x2d.shape[0], x2d.shape[2]
    weight = BONE_WEIGHTS["sequence" if args.prior == "sequence" else "population"]
    acts = np.asarray(ps.actions)

    def errors(Y, R, scale):          # per-frame PA-MPJPE (mm) of normalised (F, 3, P) shapes
        Q = np.asarray(jax.vmap(complete_rotation)(jnp.asarray(R)))
        cam = np.einsum("fij,fjp->fip", Q, np.asarray(Y, np.float64)) * scale[:, None, None]
        return np.asarray(metrics.per_joint_pa_mpjpe(_root_centre(cam, sk.root),
                                                     _root_centre(gt, sk.root))).mean(1)

    def average(pf):                  # action average
        return float(np.mean([pf[acts == a].mean() for a in np.unique(acts)]))

    kw = {"alpha": alpha, "beta": beta, "init": "mean", "max_iter": rep.MAX_ITER}
    plain_kw = {"bone_prior": None, "flip_average": False}
    plain = lift(x2d, d, **kw, **plain_kw)
    props = training if args.prior == "training" else bone_proportions(plain.pose3d, sk)
    res = lift(x2d, d, **kw, bone_prior=props.tolist(), bone_weight=weight, flip_average=False)

    dt = np.float32
    dd = d.astype(dt)
    atoms = alt.Atoms.build(np.asarray(dd.Bu), np.asarray(dd.Bv))
    K, Kv = dd.K, dd.Kv
    A = np.concatenate([np.asarray(dd.Bu).reshape(K, -1), np.asarray(dd.Bv).reshape(Kv, -1)])
    lipschitz = float(np.linalg.eigvalsh(A.astype(np.float64) @ A.T.astype(np.float64))[-1]) + beta
    joints = [sk.joint_names.index(n) for n in FLIPPED]
    parent = np.array([sk.parents[j] for j in joints])
    masks = np.zeros((len(joints), P), dt)
    for i, j in enumerate(joints):
        masks[i, _subtree(sk.parents, j)] = 1.0
    C = len(joints)

    @jax.jit
    def candidates(R, cu, cv):        # (C, 3, P): each bone's depth reflected about its parent
        Q = complete_rotation(R)
        Z = Q @ alt.shape(atoms, cu, cv)
        dz = Z[2, joints] - Z[2, parent]
        Zc = jnp.broadcast_to(Z, (C, *Z.shape)).at[:, 2, :].add(-2.0 * dz[:, None] * masks)
        return jnp.einsum("ji,cjp->cip", Q, Zc)

    @jax.jit
    def fit_codes(Y, c0):             # FISTA on 1/2 |Y - B c|^2 + alpha |cu|_1 + beta/2 |cv|^2
        y, B, t = Y.reshape(-1), jnp.asarray(A), 1.0 / lipschitz

        def body(_, carry):
            x, z, tk = carry
            g = B @ (z @ B - y) + jnp.concatenate([jnp.zeros(K, z.dtype), beta * z[K:]])
            u = z - t * g
            x1 = jnp.concatenate([jnp.sign(u[:K]) * jnp.maximum(jnp.abs(u[:K]) - t * alpha, 0.0),
                                  u[K:]])
            tk1 = 0.5 * (1.0 + jnp.sqrt(1.0 + 4.0 * tk * tk))
            return x1, x1 + ((tk - 1.0) / tk1) * (x1 - x), tk1

        return jax.lax.fori_loop(0, 300, body, (c0, c0, jnp.ones((), c0.dtype)))[0]

    R0, cu0, cv0 = (jnp.asarray(v, dt) for v in (res.rotation, res.coef_sparse, res.coef_dense))
    Yc = jax.vmap(candidates)(R0, cu0, cv0)                                    # (F, C, 3, P)
    codes = np.asarray(jax.vmap(jax.vmap(fit_codes, in_axes=(0, None)))(
        Yc, jnp.concatenate([cu0, cv0], axis=1)))                             # (F, C, K + Kv)
    D = bone_matrix(sk)
    step = bones.initial_step(atoms, D, beta, weight)
    s = [jnp.asarray(v, dt) for v in (alpha, beta, weight, step)]
    Xn = jnp.asarray((x2d - res.centre[:, :, None]) / res.scale[:, None, None], dt)
    per = np.broadcast_to(props, (F, P - 1)).astype(dt)

    def refine(X, R, cu, cv, p):
        R, cu, cv, obj = lift_module._bone_frames(X, jnp.ones((X.shape[0], P), dt), R, cu, cv,
                                                  jnp.asarray(p), atoms, s[0], s[1],
                                                  D.astype(dt), s[2], s[3], True)
        Y = jax.vmap(alt.shape, in_axes=(None, 0, 0))(atoms, cu, cv)
        return np.asarray(Y), np.asarray(R), np.asarray(obj)

    rep_c = lambda v: np.repeat(np.asarray(v), C, axis=0)
    Yk, Rk, objk = refine(jnp.asarray(rep_c(Xn)), jnp.asarray(rep_c(R0)),
                          jnp.asarray(codes[..., :K].reshape(F * C, K)),
                          jnp.asarray(codes[..., K:].reshape(F * C, Kv)), rep_c(per))
    Y1, R1, obj1 = refine(Xn, R0, cu0, cv0, per)
    obj = np.concatenate([obj1[:, None], objk.reshape(F, C)], axis=1)         # (F, 1 + C)
    pf = np.stack([errors(Y1, R1, res.scale)]
                  + [errors(Yk.reshape(F, C, 3, P)[:, c], Rk.reshape(F, C, 2, 3)[:, c],
                            res.scale) for c in range(C)], axis=1)
    rel = obj / obj[:, :1]
    kept = {}
    for m in MARGINS:
        best = np.where(rel.min(1) < 1.0 - m, rel.argmin(1), 0)
        kept[str(m)] = {"switched_fraction": float(np.mean(best != 0)),
                        "pa_mpjpe_mm": average(pf[np.arange(F), best])}
    doc = {
        "command": f"python benchmarks/depth_flips.py --dictionary {args.dictionary} --subject "
                   f"{args.subject} --frames {args.frames} --prior {args.prior}",
        "date": datetime.date.today().isoformat(), "commit": _report.short_rev(REPO),
        "machine": platform.processor() or platform.machine(), "frames": F,
        "dictionary": repr(d), "prior": args.prior, "weight": weight, "flipped": list(FLIPPED),
        "pa_mpjpe_mm": {"no prior": average(errors(plain.pose3d, plain.rotation, plain.scale)),
                        "bone prior": average(errors(res.pose3d, res.rotation, res.scale)),
                        "bone prior, refined once more": average(pf[:, 0]),
                        "oracle: the best candidate by its true error": average(pf.min(1))},
        "each_candidate_pa_mpjpe_mm": dict(zip(["none", *FLIPPED],
                                               np.round(pf.mean(0).astype(np.float64), 2).tolist(), strict=True)),
        "lowest_objective": kept,
    }
    _report.write(doc, args.out, markdown)
    _plot(doc, args.out.with_suffix(".png"))
    return 0


def markdown(doc: dict) -> str:
    p = doc["pa_mpjpe_mm"]
    lines = ["# Limb depth flips chosen by the model's objective", "",
             (f"`{doc['command']}` ({doc['date']}, commit {doc['commit']}, {doc['machine']}), "
              f"{doc['frames']} frames, bone prior `{doc['prior']}` at weight {doc['weight']}. "
              "PA-MPJPE, action average, mm."), "",
             "| frames kept from | PA-MPJPE | frames switched |", "|---|---|---|"]
    lines += [f"| {k} | {v:.2f} | - |" for k, v in p.items()]
    lines += [f"| the lowest objective, relative margin {m} | {v['pa_mpjpe_mm']:.2f} | "
              f"{100 * v['switched_fraction']:.1f} % |" for m, v in doc["lowest_objective"].items()]
    lines += ["", "Each candidate alone, frame mean: " + ", ".join(
        f"{k} {v}" for k, v in doc["each_candidate_pa_mpjpe_mm"].items()), ""]
    return "\n".join(lines)


def _plot(doc: dict, path: Path) -> None:
    """Bars: PA-MPJPE of the frames each rule keeps, the oracle last."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [(k, v) for k, v in doc["pa_mpjpe_mm"].items() if not k.startswith("oracle")]
    rows += [(f"lowest objective, margin {m}", v["pa_mpjpe_mm"])
             for m, v in doc["lowest_objective"].items()]
    rows += [(k, v) for k, v in doc["pa_mpjpe_mm"].items() if k.startswith("oracle")]
    fig, ax = plt.subplots(figsize=(7, 3.8))
    y = np.arange(len(rows))[::-1]
    ax.barh(y, [v for _, v in rows], color=["C0"] * (len(rows) - 1) + ["C2"])
    ax.set_yticks(y, [k for k, _ in rows], fontsize=8)
    lo = min(v for _, v in rows)
    ax.set_xlim(lo - 2.0, max(v for _, v in rows) + 1.0)
    ax.set_xlabel(f"PA-MPJPE, mm ({doc['frames']} frames, action average)")
    ax.set_title("Limb depth flips kept by the model's objective", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    raise SystemExit(main())
