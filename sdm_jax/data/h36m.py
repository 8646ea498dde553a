"""Human3.6M readers: 3D positions (three file layouts), cameras, per-camera views.

Positions are returned as stored, ``(N, 32, 3)`` world metres with z up, keyed
``"<subject>/<take>"`` (``"S1/Directions 1"``). Three sources are understood by
:func:`load_positions`:

* the plain npz ``positions_3d_10hz.npz`` (already 10 Hz, metres; never pickled);
* VideoPose3D's ``data_3d_h36m.npz`` (a pickled dict ``positions_3d[subject][action]``, metres,
  50 Hz): read only with ``allow_pickle=True``;
* the 3d-pose-baseline layout, a folder with ``S*/MyPoses/3D_positions/<take>.h5`` (dataset
  ``3D_positions`` of shape ``(96, N)`` in mm at 50 Hz, joint-major), or one such ``.h5`` file.

50 Hz sources are brought to 10 Hz by keeping frames 0, 5, 10, ... (as the shared npz was made).
:func:`load_sequences` then selects the 17-joint ``h36m17`` subset in the package layout
``(F, 3, 17)``, and :func:`camera_views` produces camera-frame 3D and pixels for each camera.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sdm_jax.data._common import (
    MocapSequence,
    action_of,
    check_positions,
    open_npz,
    read_member,
    to_fcp,
    unpickle_dict,
)
from sdm_jax.data.projection import perspective, world_to_camera

#: Indices of the 17 standard joints among the 32 of the mocap skeleton (3d-pose-baseline order).
H36M17_INDICES = (0, 1, 2, 3, 6, 7, 8, 12, 13, 14, 15, 17, 18, 19, 25, 26, 27)
H36M_ACTIONS = ("Directions", "Discussion", "Eating", "Greeting", "Phoning", "Photo", "Posing",
                "Purchases", "Sitting", "SittingDown", "Smoking", "Waiting", "WalkDog", "Walking",
                "WalkTogether")
# Original Human3.6M spellings of two actions (VideoPose3D renames them the same way).
_ALIASES = {"TakingPhoto": "Photo", "WalkingDog": "WalkDog"}
_SUBJECT = re.compile(r"^S\d+$")
NUM_JOINTS = 32


def h36m_action(take: str) -> str:
    """Merged action name of a take: ``"Directions 1" -> "Directions"``, aliases resolved."""
    a = action_of(take)
    return _ALIASES.get(a, a)


# -- cameras ----------------------------------------------------------------------------------
@dataclass(frozen=True)
class Camera:
    """One calibrated Human3.6M camera.

    Attributes:
      R: ``(3, 3)`` rotation as stored (camera axes are its columns: ``x_cam = R^T (x - T)``).
      T: ``(3,)`` camera centre in world **metres** (the file stores mm).
      f: ``(2,)`` focal lengths px.  c: ``(2,)`` principal point px.
      k: ``(3,)`` radial, p: ``(2,)`` tangential distortion.
      name: camera id (``"54138969"``).  subject: ``"S1"``...
    """

    R: np.ndarray
    T: np.ndarray
    f: np.ndarray
    c: np.ndarray
    k: np.ndarray
    p: np.ndarray
    name: str
    subject: str = ""

    def world_to_camera(self, points):
        """``(F, 3, P)`` world metres -> ``(F, 3, P)`` camera frame metres."""
        return world_to_camera(points, self.R, self.T)

    def project(self, points_world, *, distort: bool = False):
        """``(F, 3, P)`` world metres -> ``(F, 2, P)`` pixels."""
        cam = self.world_to_camera(points_world)
        if distort:
            return perspective(cam, self.f, self.c, self.k, self.p)
        return perspective(cam, self.f, self.c)


_CAM_SHAPES = {"R": (3, 3), "T": (3,), "f": (2,), "c": (2,), "k": (3,), "p": (2,)}


def load_cameras(path) -> dict[str, tuple[Camera, ...]]:
    """Read ``cameras.h5`` (3d-pose-baseline layout: ``subject<i>/camera<j>/{R,T,f,c,k,p,Name}``).

    Returns:
      ``{"S1": (cam1, cam2, cam3, cam4), ...}`` with cameras in ``camera1..4`` order.
    """
    import h5py

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"camera file not found: {path}")
    out: dict[str, tuple[Camera, ...]] = {}
    try:
        with h5py.File(path, "r") as h5:
            subj_groups = sorted(k for k in h5 if re.fullmatch(r"subject\d+", k))
            if not subj_groups:
                raise ValueError(f"{path}: no 'subject<i>' groups; not a Human3.6M cameras.h5 "
                                 f"(top-level keys: {sorted(h5.keys())})")
            for sg in subj_groups:
                cams = []
                cam_keys = sorted((k for k in h5[sg] if re.fullmatch(r"camera\d+", k)),
                                  key=lambda s: int(s[6:]))
                if not cam_keys:
                    raise ValueError(f"{path}: group {sg} has no 'camera<j>' groups")
                for ck in cam_keys:
                    g = h5[sg][ck]
                    vals = {}
                    for name, shape in _CAM_SHAPES.items():
                        if name not in g:
                            raise ValueError(f"{path}: {sg}/{ck} lacks dataset {name!r}")
                        v = np.asarray(g[name][()], dtype=np.float64)
                        if v.size != int(np.prod(shape)):
                            raise ValueError(f"{path}: {sg}/{ck}/{name} has shape {v.shape}, "
                                             f"expected {shape} (or a column vector)")
                        v = v.reshape(shape)
                        if not np.all(np.isfinite(v)):
                            raise ValueError(f"{path}: {sg}/{ck}/{name} contains NaN or inf")
                        vals[name] = v
                    name = ck
                    if "Name" in g:
                        codes = np.asarray(g["Name"][()]).reshape(-1)
                        name = "".join(chr(int(x)) for x in codes if 0 < int(x) < 128)
                    if not np.allclose(vals["R"].T @ vals["R"], np.eye(3), atol=1e-5):
                        raise ValueError(f"{path}: {sg}/{ck}/R is not a rotation matrix")
                    cams.append(Camera(R=vals["R"], T=vals["T"] / 1000.0, f=vals["f"],
                                       c=vals["c"], k=vals["k"], p=vals["p"], name=name,
                                       subject="S" + sg[7:]))
                out["S" + sg[7:]] = tuple(cams)
    except OSError as exc:
        raise ValueError(f"{path}: corrupt or truncated HDF5 file ({exc})") from None
    return out


# -- positions --------------------------------------------------------------------------------
def _subsample(arrays: dict, src_fps: float, fps: float, where) -> dict:
    if fps == src_fps:
        return arrays
    step = src_fps / fps
    if fps > src_fps or abs(step - round(step)) > 1e-9:
        raise ValueError(f"{where}: holds {src_fps:g} Hz data; cannot produce {fps:g} Hz "
                         f"(only integer subsampling)")
    return {k: v[:: round(step)] for k, v in arrays.items()}


def _read_plain_npz(path) -> dict[str, np.ndarray]:
    with open_npz(path, what="Human3.6M positions npz") as f:
        if "positions_3d" in f.files:
            raise ValueError(f"{path}: is a VideoPose3D file (pickled 'positions_3d' dict); "
                             "pass allow_pickle=True to read it")
        if not f.files:
            raise ValueError(f"{path}: empty npz")
        out = {}
        for key in f.files:
            subj, _, take = key.partition("/")
            if not _SUBJECT.match(subj) or not take:
                raise ValueError(f"{path}: key {key!r} is not of the form 'S<n>/<action>'")
            arr = read_member(f, key, path, allow_pickle=False)
            out[key] = check_positions(arr, f"{path}[{key!r}]", NUM_JOINTS)
    return out


def _read_videopose3d(path) -> dict[str, np.ndarray]:
    with open_npz(path, allow_pickle=True, what="VideoPose3D npz") as f:
        d = unpickle_dict(f, "positions_3d", path)
    out = {}
    for subj, acts in d.items():
        if not isinstance(subj, str) or not _SUBJECT.match(subj) or not isinstance(acts, dict):
            raise ValueError(f"{path}: positions_3d[{subj!r}] is not a subject 'S<n>' mapping to "
                             "a dict of actions")
        for take, arr in acts.items():
            out[f"{subj}/{take}"] = check_positions(arr, f"{path}: positions_3d[{subj!r}]"
                                                    f"[{take!r}]", NUM_JOINTS)
    if not out:
        raise ValueError(f"{path}: positions_3d holds no sequences")
    return out


def _read_h5_positions(file: Path, subject: str) -> np.ndarray:
    import h5py

    try:
        with h5py.File(file, "r") as h5:
            if "3D_positions" not in h5:
                raise ValueError(f"{file}: lacks dataset '3D_positions' (keys: {list(h5.keys())})")
            a = np.asarray(h5["3D_positions"][()])
    except OSError as exc:
        raise ValueError(f"{file}: corrupt or truncated HDF5 file ({exc})") from None
    if a.ndim != 2 or a.shape[0] != 3 * NUM_JOINTS:
        raise ValueError(f"{file}: 3D_positions should be (96, N) (x, y, z of 32 joints per "
                         f"column), got {a.shape}")
    # Joint-major columns: rows 3j..3j+2 are joint j (the coordinate-major reshape breaks bones).
    pos = a.T.reshape(a.shape[1], NUM_JOINTS, 3) / 1000.0
    return check_positions(pos, str(file), NUM_JOINTS)


def _read_h5_tree(path: Path) -> dict[str, np.ndarray]:
    if path.is_file():
        m = re.search(r"(S\d+)", str(path))
        subj = m.group(1) if m else "S?"
        return {f"{subj}/{path.stem}": _read_h5_positions(path, subj)}
    files = sorted(path.glob("S*/MyPoses/3D_positions/*.h5"))
    if not files:
        raise ValueError(f"{path}: no S*/MyPoses/3D_positions/*.h5 files (3d-pose-baseline "
                         "layout) in this folder")
    return {f"{fp.parts[-4]}/{fp.stem}": _read_h5_positions(fp, fp.parts[-4]) for fp in files}


def load_positions(path, *, allow_pickle: bool = False, fps: float = 10) -> dict[str, np.ndarray]:
    """Read Human3.6M 3D positions from any of the three layouts.

    Args:
      path: plain ``.npz``, VideoPose3D ``.npz`` (needs ``allow_pickle=True``), a folder in the
        3d-pose-baseline layout or one of its ``.h5`` files.
      allow_pickle: permit unpickling (only for files you trust).
      fps: 10 (the protocol rate) or 50 (only for the 50 Hz sources).
    Returns:
      ``{"S1/Directions 1": (N, 32, 3) float32/64 world metres z up, ...}`` (stored layout).
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"Human3.6M data not found: {path}")
    if path.is_dir() or path.suffix in (".h5", ".hdf5"):
        return _subsample(_read_h5_tree(path), 50, fps, path)
    with open_npz(path, what="Human3.6M positions npz") as f:
        is_vp3d = "positions_3d" in f.files
    if not is_vp3d:
        return _subsample(_read_plain_npz(path), 10, fps, path)
    if not allow_pickle:
        raise ValueError(f"{path}: is a VideoPose3D file whose 'positions_3d' is a pickled dict; "
                         "pickles can run arbitrary code, so pass allow_pickle=True "
                         "(--allow-pickle) only if you trust this file")
    return _subsample(_read_videopose3d(path), 50, fps, path)


def to_h36m17(positions) -> np.ndarray:
    """``(N, 32, C)`` -> ``(N, 17, C)``, the standard joint subset (stored layout)."""
    a = np.asarray(positions)
    if a.ndim != 3 or a.shape[1] != NUM_JOINTS:
        raise ValueError(f"expected (N, 32, C) Human3.6M positions, got {a.shape}")
    return a[:, list(H36M17_INDICES)]


def load_sequences(path, *, subjects=None, actions=None, allow_pickle: bool = False,
                   fps: float = 10) -> list[MocapSequence]:
    """Sequences in ``h36m17``, package layout ``(F, 3, 17)`` world metres.

    Args:
      subjects: keep these (``["S9"]``); None = all in the file.
      actions: keep takes whose merged action name is in this list; None = all.
    Returns:
      list of :class:`MocapSequence` sorted by key; ``action`` is the merged name, ``key`` keeps
      the take (``"S9/Directions 1"``).
    """
    pos = load_positions(path, allow_pickle=allow_pickle, fps=fps)
    subjects = None if subjects is None else set(subjects)
    if subjects is not None:
        have = {k.split("/")[0] for k in pos}
        if not subjects & have:
            raise ValueError(f"{path}: none of the subjects {sorted(subjects)} is in the file "
                             f"(it has {sorted(have)})")
    if actions is not None:
        actions = {h36m_action(a) for a in actions}
    out = []
    for key in sorted(pos):
        subj, _, take = key.partition("/")
        act = h36m_action(take)
        if (subjects is not None and subj not in subjects) or (
                actions is not None and act not in actions):
            continue
        out.append(MocapSequence(key=key, subject=subj, action=act,
                                 positions=to_fcp(to_h36m17(pos[key])), skeleton="h36m17",
                                 fps=float(fps)))
    return out


def camera_views(positions, cameras, *, distort: bool = False):
    """Camera-frame 3D and pixels of world poses for each camera.

    Args:
      positions: ``(F, 3, P)`` world metres.
      cameras: sequence of :class:`Camera` (for example ``load_cameras(p)["S9"]``).
      distort: apply the radial/tangential distortion (the usual protocols do not).
    Returns:
      ``(cam3d, pixels)``: ``(C, F, 3, P)`` metres and ``(C, F, 2, P)`` px.
    """
    cams = list(cameras)
    if not cams:
        raise ValueError("no cameras given")
    cam3d = np.stack([c.world_to_camera(positions) for c in cams])
    pix = np.stack([c.project(positions, distort=distort) for c in cams])
    return cam3d, pix


__all__ = [
    "H36M17_INDICES",
    "H36M_ACTIONS",
    "Camera",
    "camera_views",
    "h36m_action",
    "load_cameras",
    "load_positions",
    "load_sequences",
    "to_h36m17",
]
