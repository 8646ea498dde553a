"""HumanEva-I readers for the VideoPose3D npz files (pickled dicts: opt-in only).

* ``data_3d_humaneva15.npz``: ``positions_3d[subject][action]`` -> ``(N, 15, 3)`` world metres,
  z up, subjects ``"Train/S1"`` ... ``"Validate/S3"``, actions ``"Walking 1 chunk0"``...
* ``data_2d_humaneva15_gt.npz``: ``positions_2d[subject][action]`` -> list of 3 ``(N, 15, 2)``
  pixel arrays (cameras C1, C2, C3).

Joints are in the ``humaneva15`` order of :mod:`sdm_jax.skeletons`; 60 Hz.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sdm_jax.data._common import (
    MocapSequence,
    action_of,
    check_positions,
    open_npz,
    to_fcp,
    unpickle_dict,
)

NUM_JOINTS = 15
FPS = 60.0
CAMERAS = ("C1", "C2", "C3")


def _read_dict(path, key: str, allow_pickle: bool) -> dict:
    path = Path(path)
    with open_npz(path, what="HumanEva npz") as f:
        files = list(f.files)
    if key not in files:
        raise ValueError(f"{path}: missing key {key!r} (has {files}); not a VideoPose3D "
                         f"HumanEva file of this kind")
    if not allow_pickle:
        raise ValueError(f"{path}: {key!r} is a pickled dict; pickles can run arbitrary code, so "
                         "pass allow_pickle=True (--allow-pickle) only if you trust this file")
    with open_npz(path, allow_pickle=True, what="HumanEva npz") as f:
        d = unpickle_dict(f, key, path)
    for subj, acts in d.items():
        if not isinstance(acts, dict):
            raise ValueError(f"{path}: {key}[{subj!r}] should be a dict of actions, got "  # noqa: TRY004
                             f"{type(acts).__name__}")
    return d


def load_positions_3d(path, *, allow_pickle: bool = False) -> dict[str, np.ndarray]:
    """``{"Validate/S1/Walking 1 chunk0": (N, 15, 3) world metres, ...}`` (stored layout)."""
    d = _read_dict(path, "positions_3d", allow_pickle)
    out = {}
    for subj, acts in d.items():
        for take, arr in acts.items():
            out[f"{subj}/{take}"] = check_positions(arr, f"{path}: positions_3d[{subj!r}]"
                                                    f"[{take!r}]", NUM_JOINTS)
    return out


def load_positions_2d(path, *, allow_pickle: bool = False) -> dict[str, np.ndarray]:
    """``{"Validate/S1/Walking 1 chunk0": (3, N, 15, 2) pixels (C1, C2, C3), ...}``."""
    d = _read_dict(path, "positions_2d", allow_pickle)
    out = {}
    for subj, acts in d.items():
        for take, views in acts.items():
            where = f"{path}: positions_2d[{subj!r}][{take!r}]"
            if not isinstance(views, list | tuple) or len(views) != len(CAMERAS):
                raise ValueError(f"{where}: expected a list of {len(CAMERAS)} camera arrays")
            arrs = [check_positions(v, f"{where}[{i}]", NUM_JOINTS, 2)
                    for i, v in enumerate(views)]
            if len({a.shape for a in arrs}) != 1:
                raise ValueError(f"{where}: camera arrays differ in shape "
                                 f"{[a.shape for a in arrs]}")
            out[f"{subj}/{take}"] = np.stack(arrs)
    return out


def split_key(key: str) -> tuple[str, str]:
    """``"Validate/S1/Walking 1 chunk0"`` -> (``"Validate/S1"``, ``"Walking 1 chunk0"``)."""
    parts = key.split("/")
    if len(parts) < 3:
        raise ValueError(f"HumanEva key {key!r} is not '<split>/<subject>/<take>'")
    return "/".join(parts[:2]), "/".join(parts[2:])


def load_sequences(path, *, subjects=None, actions=None,
                   allow_pickle: bool = False) -> list[MocapSequence]:
    """Sequences (one per chunk) in ``humaneva15``, ``(F, 3, 15)`` world metres.

    Args:
      subjects: e.g. ``["Validate/S1", "Validate/S2", "Validate/S3"]``; None = all.
      actions: merged action names, e.g. ``["Walking", "Jog"]``; None = all.
    """
    pos = load_positions_3d(path, allow_pickle=allow_pickle)
    subjects = None if subjects is None else set(subjects)
    actions = None if actions is None else set(actions)
    out = []
    for key in sorted(pos):
        subj, take = split_key(key)
        act = action_of(take)
        if (subjects is not None and subj not in subjects) or (
                actions is not None and act not in actions):
            continue
        out.append(MocapSequence(key=key, subject=subj, action=act, positions=to_fcp(pos[key]),
                                 skeleton="humaneva15", fps=FPS))
    if subjects is not None and not out:
        raise ValueError(f"{path}: no sequences for subjects {sorted(subjects)} and actions "
                         f"{None if actions is None else sorted(actions)}")
    return out


__all__ = ["CAMERAS", "load_positions_2d", "load_positions_3d", "load_sequences", "split_key"]
