"""CMU mocap reader: ``positions_3d.npz`` (38 joints, metres, z up) and ``joints.json``.

Keys are ``"<split>/<action>/<file stem>"`` (``"test/walking/walking_1"``); the split is the key
prefix and the action the middle part. :func:`load_sequences` returns ``cmu15`` poses in the
package layout ``(F, 3, 15)``. The frame rate is not stored; it is about 120 Hz.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from sdm_jax.data._common import MocapSequence, check_positions, open_npz, read_member, to_fcp

NUM_JOINTS = 38
FPS = 120.0
#: cmu15 (Pelvis, RHip, RKnee, RAnkle, LHip, LKnee, LAnkle, Neck, Head, RShoulder, RElbow,
#: RWrist, LShoulder, LElbow, LWrist) as indices among the 38 joints.
CMU15_INDICES = (0, 8, 9, 10, 2, 3, 4, 16, 19, 30, 31, 32, 21, 22, 23)


def load_joints(path) -> dict:
    """Read and validate ``joints.json`` (needs ``names`` (38) and ``cmu15.indices`` (15))."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"joints file not found: {path}")
    try:
        meta = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"{path}: not valid JSON ({exc})") from None
    for key in ("names", "parents"):
        if not isinstance(meta.get(key), list) or len(meta[key]) != NUM_JOINTS:
            raise ValueError(f"{path}: {key!r} must be a list of {NUM_JOINTS} entries")
    idx = meta.get("cmu15", {}).get("indices") if isinstance(meta.get("cmu15"), dict) else None
    if not isinstance(idx, list) or len(idx) != 15 or not all(
            isinstance(i, int) and 0 <= i < NUM_JOINTS for i in idx):
        raise ValueError(f"{path}: 'cmu15.indices' must list 15 joint indices in [0, 38)")
    return meta


def load_positions(path, *, split: str | None = None) -> dict[str, np.ndarray]:
    """``{"test/walking/walking_1": (N, 38, 3) world metres z up, ...}`` (stored layout).

    Args:
      split: keep only keys starting with ``"<split>/"`` (``"train"`` or ``"test"``).
    """
    path = Path(path)
    out = {}
    with open_npz(path, what="CMU positions npz") as f:
        keys = sorted(f.files)
        if not keys:
            raise ValueError(f"{path}: empty npz")
        for key in keys:
            if key.count("/") < 2:
                raise ValueError(f"{path}: key {key!r} is not '<split>/<action>/<file>'")
            if split is not None and not key.startswith(split + "/"):
                continue
            arr = read_member(f, key, path, allow_pickle=False)
            out[key] = check_positions(arr, f"{path}[{key!r}]", NUM_JOINTS)
    if split is not None and not out:
        splits = sorted({k.split("/")[0] for k in keys})
        raise ValueError(f"{path}: no sequences in split {split!r} (splits: {splits})")
    return out


def to_cmu15(positions, indices=CMU15_INDICES) -> np.ndarray:
    """``(N, 38, C)`` -> ``(N, 15, C)`` (stored layout)."""
    a = np.asarray(positions)
    if a.ndim != 3 or a.shape[1] != NUM_JOINTS:
        raise ValueError(f"expected (N, 38, C) CMU positions, got {a.shape}")
    return a[:, list(indices)]


def load_sequences(path, *, split: str | None = "test", actions=None,
                   joints=None) -> list[MocapSequence]:
    """``cmu15`` sequences ``(F, 3, 15)`` world metres of one split.

    Args:
      path: ``positions_3d.npz``.
      split: ``"train"``, ``"test"`` or None for all.
      actions: keep these actions (``["walking", "running"]``); None = all.
      joints: ``joints.json`` to take the cmu15 indices from; by default the one next to
        ``path`` when present, else the built-in :data:`CMU15_INDICES`.
    """
    path = Path(path)
    indices = CMU15_INDICES
    jpath = Path(joints) if joints is not None else path.with_name("joints.json")
    if joints is not None or jpath.is_file():
        indices = tuple(load_joints(jpath)["cmu15"]["indices"])
    pos = load_positions(path, split=split)
    actions = None if actions is None else set(actions)
    out = []
    for key in sorted(pos):
        sp, act, _ = key.split("/", 2)
        if actions is not None and act not in actions:
            continue
        out.append(MocapSequence(key=key, subject=sp, action=act,
                                 positions=to_fcp(to_cmu15(pos[key], indices)),
                                 skeleton="cmu15", fps=FPS))
    if actions is not None and not out:
        raise ValueError(f"{path}: no sequences for actions {sorted(actions)} in split {split!r}")
    return out


__all__ = ["CMU15_INDICES", "load_joints", "load_positions", "load_sequences", "to_cmu15"]
