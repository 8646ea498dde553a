"""Lifted poses on disk: a pickle-free ``.npz`` or a plain ``.json`` with the same fields.

File layout (format ``sdm_jax.poses3d/1``). Arrays here put **joints before coordinates**,
as VideoPose3D and detector files do (the package's in-memory layout is ``(F, C, P)``):

=====================  ===============  ==================================================
key                    shape            meaning
=====================  ===============  ==================================================
``pose3d``             ``(F, P, 3)``    3D joints in the camera frame (x right, y down as
                                        in the image, z depth away from the camera),
                                        centred, in input pixels
``pose3d_canonical``   ``(F, P, 3)``    the same pose in the dictionary's body frame
``rotation``           ``(F, 3, 3)``    camera rotation: ``pose3d[f] = pose3d_canonical[f]
                                        @ rotation[f].T``
``translation``        ``(F, 2)``       image offset: ``x2d ~ pose3d[..., :2] + translation``
``residual``           ``(F,)``         weighted RMS reprojection error, input pixels
``x2d``                ``(F, P, 2)``    the 2D input on the skeleton (pixels; missing joints
                                        hold the weighted centroid)
``weights``            ``(F, P)``       joint weights used (0 = missing)
``frame_ids``          ``(F,)``         frame / image ids of the input (int or str)
``person``             ``(F,)``         person rank within the image (0 = best score)
``joint_names``        ``(P,)``         joint names of ``skeleton``
``converged``          ``(F,)``         solver converged; ``iterations`` ``(F,)`` int
``skeleton``, ``method``, ``format``    strings; ``alpha``, ``beta``: floats;
``metadata``                            JSON text (input file, dictionary, min_score, ...)
=====================  ===============  ==================================================

A weak-perspective lift has the usual depth-flip ambiguity: the mirrored-in-depth pose
(``z -> -z``) projects identically; the dictionary prior picks one.
"""

from __future__ import annotations

import json
import zipfile
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np

FORMAT = "sdm_jax.poses3d/1"
_ARRAYS = ("pose3d", "pose3d_canonical", "rotation", "translation", "residual", "x2d",
           "weights", "frame_ids", "person", "joint_names", "converged", "iterations")


@dataclass(frozen=True)
class PosesFile:
    """Contents of a lifted-poses file (shapes in the module docstring; joints before coords)."""

    pose3d: np.ndarray
    pose3d_canonical: np.ndarray
    rotation: np.ndarray
    translation: np.ndarray
    residual: np.ndarray
    x2d: np.ndarray
    weights: np.ndarray
    frame_ids: np.ndarray
    person: np.ndarray
    joint_names: np.ndarray
    converged: np.ndarray
    iterations: np.ndarray
    skeleton: str
    method: str
    alpha: float
    beta: float
    metadata: dict = field(default_factory=dict)

    @property
    def num_frames(self) -> int:
        return int(self.pose3d.shape[0])

    # package layout (coordinates before joints), for lift/metrics/viz
    @property
    def pose3d_fcp(self) -> np.ndarray:
        """``(F, 3, P)`` camera-frame poses in the package layout."""
        return np.ascontiguousarray(np.swapaxes(self.pose3d, 1, 2))

    @property
    def x2d_fcp(self) -> np.ndarray:
        """``(F, 2, P)`` 2D input in the package layout."""
        return np.ascontiguousarray(np.swapaxes(self.x2d, 1, 2))


def reprojection(x2d, pose3d_camera, weights):
    """Weighted translation fit and RMS reprojection error of camera-frame poses.

    The weak-perspective model is ``x ~ pose[:2] + t``: ``t`` is the weighted mean of
    ``x - pose[:2]`` (the least-squares translation), and the residual is
    ``sqrt(sum_j w_j ||x_j - pose_j[:2] - t||^2 / sum_j w_j)``.

    Args:
      x2d: ``(F, 2, P)``; pose3d_camera: ``(F, 3, P)`` same unit; weights: ``(F, P)`` >= 0
        with a positive sum per frame.
    Returns:
      ``(residual (F,), t (F, 2))`` float64.
    """
    x = np.asarray(x2d, np.float64)
    p = np.asarray(pose3d_camera, np.float64)[:, :2]
    w = np.asarray(weights, np.float64)
    wn = w / w.sum(axis=1, keepdims=True)
    t = np.einsum("fdp,fp->fd", x - p, wn)
    r = x - p - t[:, :, None]
    return np.sqrt(np.einsum("fdp,fp->f", r * r, wn)), t


def from_lift(frames, result, *, method: str, alpha: float, beta: float,
              metadata: dict | None = None) -> PosesFile:
    """Build a :class:`PosesFile` from lift input and output.

    Args:
      frames: :class:`sdm_jax.data.keypoints.Frames` (``x2d (F, 2, P)``, ``weights (F, P)``).
      result: :class:`sdm_jax.LiftResult` of ``lift(frames.x2d, ..., weights=frames.weights)``.
    """
    from sdm_jax.skeletons import get_skeleton

    skel = get_skeleton(frames.skeleton)
    cam = np.asarray(result.pose3d_camera, np.float64)
    can = np.asarray(result.pose3d, np.float64)
    R2 = np.asarray(result.rotation, np.float64)
    # the third row completes the weak-perspective camera as lift does (Q = [r1; r2; r1 x r2])
    Q = np.concatenate([R2, np.cross(R2[:, 0], R2[:, 1])[:, None]], axis=1)
    res, t = reprojection(frames.x2d, cam, frames.weights)
    return PosesFile(
        pose3d=np.swapaxes(cam, 1, 2), pose3d_canonical=np.swapaxes(can, 1, 2), rotation=Q,
        translation=t, residual=res, x2d=np.swapaxes(np.asarray(frames.x2d, np.float64), 1, 2),
        weights=np.asarray(frames.weights, np.float64), frame_ids=np.asarray(frames.frame_ids),
        person=np.asarray(frames.person, np.int64),
        joint_names=np.asarray(skel.joint_names, dtype=str),
        converged=np.asarray(result.converged, bool),
        iterations=np.asarray(result.iterations, np.int64), skeleton=skel.name,
        method=str(method), alpha=float(alpha), beta=float(beta), metadata=dict(metadata or {}))


def _check(p: PosesFile, where: str) -> PosesFile:
    F = p.pose3d.shape[0] if p.pose3d.ndim == 3 else -1
    P = p.pose3d.shape[1] if p.pose3d.ndim == 3 else -1
    expect = {"pose3d": (F, P, 3), "pose3d_canonical": (F, P, 3), "rotation": (F, 3, 3),
              "translation": (F, 2), "residual": (F,), "x2d": (F, P, 2), "weights": (F, P),
              "frame_ids": (F,), "person": (F,), "joint_names": (P,), "converged": (F,),
              "iterations": (F,)}
    if F < 1 or P < 1:
        raise ValueError(f"{where}: pose3d must have shape (F, P, 3), got {p.pose3d.shape}")
    for k, shape in expect.items():
        a = getattr(p, k)
        if a.shape != shape:
            raise ValueError(f"{where}: {k!r} has shape {a.shape}, expected {shape}")
        if a.dtype.kind == "f" and not np.all(np.isfinite(a)):
            raise ValueError(f"{where}: {k!r} contains NaN or inf")
    return p


def save(path, poses: PosesFile) -> Path:
    """Write ``.npz`` (no pickles) or ``.json`` (chosen by the suffix). Returns the path."""
    path = Path(path)
    _check(poses, "poses")
    suffix = path.suffix.lower()
    scalars = {"format": FORMAT, "skeleton": poses.skeleton, "method": poses.method,
               "alpha": poses.alpha, "beta": poses.beta}
    if suffix == ".npz":
        arrays = {k: np.asarray(getattr(poses, k)) for k in _ARRAYS}
        arrays.update({k: np.asarray(v) for k, v in scalars.items()})
        arrays["metadata"] = np.asarray(json.dumps(poses.metadata, sort_keys=True))
        with open(path, "wb") as fh:  # np.savez would append ".npz" to other suffixes
            np.savez(fh, **arrays)
    elif suffix == ".json":
        doc = dict(scalars)
        doc.update({k: np.asarray(getattr(poses, k)).tolist() for k in _ARRAYS})
        doc["metadata"] = poses.metadata
        path.write_text(json.dumps(doc) + "\n")
    else:
        raise ValueError(f"{path}: output must end in .npz or .json, got {suffix!r}")
    return path


def _build(get, where: str) -> PosesFile:
    fmt = str(get("format"))
    if fmt != FORMAT:
        raise ValueError(f"{where}: not an sdm_jax poses file (format {fmt!r}, expected "
                         f"{FORMAT!r})")
    kw = {}
    for f_ in fields(PosesFile):
        k = f_.name
        v = get(k)
        if k in ("skeleton", "method"):
            kw[k] = str(v)
        elif k in ("alpha", "beta"):
            kw[k] = float(v)
        elif k == "metadata":
            kw[k] = v if isinstance(v, dict) else json.loads(str(v))
        else:
            a = np.asarray(v)
            if a.dtype == object:
                raise ValueError(f"{where}: {k!r} is not a plain array")
            if k in ("frame_ids", "joint_names") or a.dtype.kind in "US":
                kw[k] = a
            elif k in ("person", "iterations"):
                kw[k] = a.astype(np.int64)
            elif k == "converged":
                kw[k] = a.astype(bool)
            else:
                kw[k] = a.astype(np.float64)
    return _check(PosesFile(**kw), where)


def load(path) -> PosesFile:
    """Read a file written by :func:`save`. Never unpickles; bad files raise ``ValueError``."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"poses file not found: {path}")
    suffix = path.suffix.lower()
    if suffix == ".json":
        try:
            doc = json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise ValueError(f"{path}: not valid JSON ({exc})") from None
        if not isinstance(doc, dict):
            raise ValueError(f"{path}: not an sdm_jax poses file (expected a JSON object)")

        def get(k):
            if k not in doc:
                raise ValueError(f"{path}: missing field {k!r}")
            return doc[k]
        return _build(get, str(path))
    if suffix != ".npz":
        raise ValueError(f"{path}: expected a .npz or .json poses file")
    try:
        with zipfile.ZipFile(path):
            pass
        with np.load(path, allow_pickle=False) as f:
            files = set(f.files)

            def get(k):
                if k not in files:
                    raise ValueError(f"{path}: missing key {k!r} (keys: {sorted(files)})")
                return f[k]
            return _build(get, str(path))
    except (zipfile.BadZipFile, OSError, EOFError) as exc:
        raise ValueError(f"{path}: corrupt or truncated npz ({exc})") from None
    except ValueError as exc:
        if "allow_pickle" in str(exc) or "Object arrays" in str(exc):
            raise ValueError(f"{path}: holds pickled objects; poses files are plain arrays and "
                             "pickles are never loaded") from None
        raise


__all__ = ["FORMAT", "PosesFile", "from_lift", "load", "reprojection", "save"]
