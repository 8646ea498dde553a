"""``sdm learn``: read a protocol's training poses, learn a dictionary, write a pickle-free npz.

The CLI owner wires :func:`add_learn_parser` and :func:`run_learn` into ``sdm_jax.cli``.
:func:`load_training_poses` is shared with ``scripts/make_default_dictionaries.py`` and
``benchmarks/learn_bench.py``; it uses the readers in :mod:`sdm_jax.data` when they are
importable and a minimal direct npz reader otherwise.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

PROTOCOLS = {
    # protocol: (skeleton, default training subjects/split, default subsampling, paper's K)
    "h36m": ("h36m17", ["S1", "S5", "S6", "S7", "S8"], 1, 258),
    "humaneva": ("humaneva15", ["Train/S1", "Train/S2", "Train/S3"], 1, 168),
    "cmu": ("cmu15", ["train"], 4, 158),
}
H36M17 = [0, 1, 2, 3, 6, 7, 8, 12, 13, 14, 15, 17, 18, 19, 25, 26, 27]
CMU15 = [0, 8, 9, 10, 2, 3, 4, 16, 19, 30, 31, 32, 21, 22, 23]


def _direct_read(protocol: str, path: Path, subjects, allow_pickle: bool):
    """Fallback reader: ``[(key, (F, J, 3) metres)]`` of the selected subjects/split."""
    if protocol == "humaneva":
        if not allow_pickle:
            raise ValueError(f"{path}: HumanEva 3D files are pickled dicts; pass --allow-pickle "
                             "only if you trust this file")
        with np.load(path, allow_pickle=True) as f:
            pos = f["positions_3d"].item()
        return [(f"{s}/{a}", np.asarray(v)) for s in sorted(pos) if s in subjects
                for a, v in sorted(pos[s].items())]
    idx = H36M17 if protocol == "h36m" else CMU15
    if protocol == "cmu" and path.with_name("joints.json").is_file():
        idx = json.loads(path.with_name("joints.json").read_text())["cmu15"]["indices"]
    with np.load(path, allow_pickle=False) as f:
        return [(k, np.asarray(f[k])[:, idx]) for k in sorted(f.files)
                if k.split("/")[0] in subjects]


def load_training_poses(protocol: str, data, *, subjects=None, every: int | None = None,
                        allow_pickle: bool = False):
    """Training poses of a protocol in the package layout.

    Args:
      protocol: ``"h36m"``, ``"humaneva"`` or ``"cmu"``.
      data: the protocol's 3D file (``positions_3d_10hz.npz``, ``data_3d_humaneva15.npz``,
        ``positions_3d.npz``).
      subjects: H36M/HumanEva subjects, or CMU splits; default the protocol's training set.
      every: keep every ``every``-th frame of each sequence (default: CMU 4 (120 -> 30 Hz),
        others 1).
      allow_pickle: needed for the (pickled) HumanEva file only.

    Returns:
      ``(poses (N, 3, P) float32 metres, skeleton, description str)``.
    """
    if protocol not in PROTOCOLS:
        raise ValueError(f"unknown protocol {protocol!r}; choose one of {sorted(PROTOCOLS)}")
    skeleton, default_subjects, default_every, _ = PROTOCOLS[protocol]
    subjects = list(subjects or default_subjects)
    every = default_every if every is None else int(every)
    if every < 1:
        raise ValueError(f"every must be >= 1, got {every}")
    path = Path(data)
    if not path.is_file():
        raise FileNotFoundError(f"{protocol} data file not found: {path}")
    seqs = None
    try:
        if protocol == "h36m":
            from sdm_jax.data import h36m
            seqs = h36m.load_sequences(path, subjects=subjects, allow_pickle=allow_pickle)
        elif protocol == "humaneva":
            from sdm_jax.data import humaneva
            seqs = humaneva.load_sequences(path, subjects=subjects, allow_pickle=allow_pickle)
        else:
            from sdm_jax.data import cmu
            seqs = [s for sp in subjects for s in cmu.load_sequences(path, split=sp)]
        parts = [(s.key, s.positions[::every]) for s in seqs]          # (F, 3, P)
    except ImportError:
        parts = [(k, np.swapaxes(v[::every], 1, 2)) for k, v in
                 _direct_read(protocol, path, set(subjects), allow_pickle)]
    if not parts:
        raise ValueError(f"{path}: no {protocol} sequences for {subjects}")
    poses = np.ascontiguousarray(np.concatenate([p for _, p in parts]), np.float32)
    desc = (f"{protocol} {path.name}: {', '.join(subjects)}; {len(parts)} sequences, every "
            f"{every}th frame, {poses.shape[0]} poses, skeleton {skeleton}")
    return poses, skeleton, desc


def add_learn_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``learn`` on an ``argparse`` subparsers object; returns the new parser."""
    p = subparsers.add_parser(
        "learn", help="learn an SDM (or SR) dictionary from 3D mocap",
        description="Learn the dual dictionary (Bu sparse, Bv dense) of the Shape Decomposition "
                    "Model, or a single SR dictionary, from a protocol's 3D training poses.")
    p.add_argument("--protocol", required=True, choices=sorted(PROTOCOLS))
    p.add_argument("--data", required=True, help="the protocol's 3D positions file (.npz)")
    p.add_argument("--subjects", nargs="+", default=None,
                   help="training subjects (h36m: S1 S5 S6 S7 S8; humaneva: Train/S1 ...; "
                        "cmu: splits, default train)")
    p.add_argument("--every", type=int, default=None,
                   help="keep every n-th frame (default: cmu 4, others 1)")
    p.add_argument("--K", type=int, default=None,
                   help="sparse atoms (default: the paper's 258 / 168 / 158)")
    p.add_argument("--Kv", type=int, default=None, help="dense atoms (default K; SDM only)")
    p.add_argument("--gamma", type=float, default=0.01, help="l1 weight on sparse codes")
    p.add_argument("--eta", type=float, default=1.0,
                   help="ridge weight on dense codes (penalty eta/2 ||cv||^2, as inference)")
    p.add_argument("--method", choices=["sdm", "sr"], default="sdm")
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--batch-size", type=int, default=512)
    p.add_argument("--lr", type=float, default=3e-3, help="peak Adam step")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--allow-pickle", action="store_true",
                   help="allow reading pickled inputs (the HumanEva 3D file); trusted files only")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--out", required=True, help="output dictionary .npz")
    return p


def run_learn(args) -> int:
    """Execute ``sdm learn`` from parsed arguments; prints a one-line summary, returns 0."""
    from sdm_jax.learn import learn_dictionary, prepare_training_poses

    poses, skeleton, desc = load_training_poses(args.protocol, args.data,
                                                subjects=args.subjects, every=args.every,
                                                allow_pickle=args.allow_pickle)
    K = args.K if args.K is not None else PROTOCOLS[args.protocol][3]
    D, info = prepare_training_poses(poses, skeleton=skeleton)
    dic, hist = learn_dictionary(
        D, K=K, Kv=args.Kv, gamma=args.gamma, eta=args.eta, method=args.method,
        steps=args.steps, batch_size=args.batch_size, seed=args.seed, learning_rate=args.lr,
        progress=not args.quiet, skeleton=skeleton,
        metadata={"normalisation": info, "training_set": desc, "protocol": args.protocol})
    out = dic.save(args.out)
    print(f"wrote {out}: {dic!r}; final objective {hist['final_objective']:.5f} per pose, "
          f"residual RMS {dic.metadata['final_rms']:.4f} (unit-RMS poses), "
          f"{hist['time_s']:.0f} s")
    return 0


__all__ = ["PROTOCOLS", "add_learn_parser", "load_training_poses", "run_learn"]
