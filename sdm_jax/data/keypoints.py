"""Readers for 2D keypoint files, as detectors write them, and their mapping onto a skeleton.

Two kinds of input:

* **COCO keypoint results** (``.json``): the list that COCO-style detectors write (Detectron2,
  MMPose, OpenPifPaf, ...), one entry per detected person::

      [{"image_id": 0, "category_id": 1, "keypoints": [x1, y1, v1, ..., x17, y17, v17],
        "score": 0.98}, ...]

  A COCO *annotation* file (a dict with an ``"annotations"`` list of the same entries) is
  accepted too. ``v`` is the keypoint's confidence. When every ``v`` in the file is one of the
  annotation visibility flags 0, 1, 2 (and at least one is 2), the file is read as ground-truth
  annotations: ``v > 0`` becomes confidence 1 (labelled; COCO's "occluded" 1 still has a
  position), ``v = 0`` becomes 0 (not labelled). Entries whose ``category_id`` is not
  ``category_id`` (default 1, person) are dropped. Frames are the distinct ``image_id`` values
  in the order they first appear in the file. With several people per image the one with the
  highest ``score`` is kept (``people="best"``; without a ``score`` field, the mean keypoint
  confidence decides), or every person is kept (``people="all"``), each with its rank in that
  image as ``person`` (0 = highest score).

* **Plain arrays** (``.npz``, ``.npy``, ``.csv``) of ``F`` frames and ``P`` joints, pixels:
  ``(F, P, 2)`` (detector layout), ``(F, 2, P)`` (this package's layout) or ``(F, P, 3)`` with
  a confidence as third value. ``P`` is either the dictionary's skeleton (columns in its joint
  order, for example cmu15) or 17 (COCO order, mapped like COCO results). In an ``.npz`` the
  array is the key ``keypoints`` (or ``x2d``, ``positions_2d``, ``poses_2d``; or the only key),
  with optional confidences under ``scores`` (or ``weights``, ``confidence``) ``(F, P)`` and
  frame ids under ``frame_ids`` ``(F,)``. A NaN coordinate marks a missing joint.

  **CSV layout**: one row per frame; an optional header row (any row whose first field is not
  a number); an optional first column holding the frame id, present when the header's first
  name is ``frame``, ``frame_id`` or ``image_id``; then per joint, in joint order, either two
  columns ``x, y`` or three ``x, y, score`` (told apart by the count: ``2 P`` or ``3 P``
  numbers for ``P`` = the skeleton's joints or 17). Empty fields and ``nan`` are missing.

Confidences become weights with :func:`weights_from_scores`: a detection with confidence below
``min_score`` gets weight 0 (treated as missing); the others keep their confidence as weight
(only ratios matter in the weighted objective). Frames that still have fewer than 3 joints
with positive weight, or whose weighted joints coincide, cannot be lifted: :func:`to_skeleton`
drops them with a warning naming the frame and the reason.

Everything here is NumPy; shapes are in each docstring. Bad files raise ``ValueError`` with the
file name and the place of the problem; nothing is ever unpickled unless ``allow_pickle``.
"""

from __future__ import annotations

import csv
import json
import math
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sdm_jax.data._common import open_npz, read_member
from sdm_jax.skeletons import from_coco17, get_skeleton

NUM_COCO = 17
FORMATS = ("coco", "npz", "npy", "csv")
_ARRAY_KEYS = ("keypoints", "x2d", "positions_2d", "poses_2d")
_SCORE_KEYS = ("scores", "weights", "confidence")
_FRAME_KEYS = ("frame_ids", "image_ids", "frames")
_ID_COLUMNS = ("frame", "frame_id", "image_id")


class KeypointWarning(UserWarning):
    """A frame or detection of a keypoint file was skipped or repaired (the message says why)."""


@dataclass(frozen=True)
class Keypoints:
    """2D keypoints read from a file, before mapping onto a skeleton.

    Attributes:
      xy: ``(F, J, 2)`` float64 pixels (detector layout); NaN where unknown.
      scores: ``(F, J)`` float64 confidences ``>= 0`` (0 = missing).
      frame_ids: ``(F,)`` frame / image ids (int64 or str).
      person: ``(F,)`` int64 rank of the person within its image (0 = highest score).
      layout: ``"coco17"`` when ``J = 17`` COCO keypoints, else the skeleton name the joints are
        in (``None``: the caller's skeleton).
      source: file the keypoints came from.
    """

    xy: np.ndarray
    scores: np.ndarray
    frame_ids: np.ndarray
    person: np.ndarray
    layout: str | None
    source: str

    @property
    def num_frames(self) -> int:
        return int(self.xy.shape[0])


def _warn(msg: str) -> None:
    warnings.warn(msg, KeypointWarning, stacklevel=3)


def _ids_array(ids) -> np.ndarray:
    if all(isinstance(i, int | np.integer) and not isinstance(i, bool) for i in ids):
        return np.asarray(ids, dtype=np.int64).reshape(-1)
    return np.asarray([str(i) for i in ids], dtype=str).reshape(-1)


# -- COCO JSON ------------------------------------------------------------------------------
def _number(v) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise TypeError
    return float(v)


def read_coco(path, *, people: str = "best", category_id: int | None = 1) -> Keypoints:
    """Read COCO keypoint results (or a COCO annotation file) into :class:`Keypoints`.

    Args:
      path: ``.json`` file (see the module docstring for the layout).
      people: ``"best"`` (highest-score person per image) or ``"all"``.
      category_id: keep entries of this category (entries without the field are kept);
        ``None`` keeps every entry.
    Returns:
      :class:`Keypoints` with ``xy (F, 17, 2)``, ``scores (F, 17)``, layout ``"coco17"``.
    Raises:
      FileNotFoundError; ValueError for malformed JSON, entries without 51 keypoint numbers,
      non-numeric values, or a file with no person detection. Entries whose keypoints are all
      zero (no detection) and keypoints with NaN coordinates are dropped with a
      :class:`KeypointWarning`.
    """
    path = Path(path)
    if people not in ("best", "all"):
        raise ValueError(f"people must be 'best' or 'all', got {people!r}")
    if not path.is_file():
        raise FileNotFoundError(f"keypoint file not found: {path}")
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: malformed JSON at line {exc.lineno}, column {exc.colno}: "
                         f"{exc.msg}") from None
    except UnicodeDecodeError as exc:
        raise ValueError(f"{path}: not a text (UTF-8) JSON file ({exc.reason})") from None
    if isinstance(data, dict) and isinstance(data.get("annotations"), list):
        data = data["annotations"]
    if not isinstance(data, list):
        raise ValueError(  # noqa: TRY004  (bad file content, not a bad argument)
            f"{path}: expected a JSON list of COCO keypoint results (or a dict "
            f"with an 'annotations' list), got a JSON {type(data).__name__}")
    entries = []   # (image_id, det_score, kp (17, 3), position in file)
    other_cat = 0
    for n, e in enumerate(data):
        where = f"{path}: entry {n}"
        if not isinstance(e, dict):
            raise ValueError(  # noqa: TRY004
                f"{where}: expected an object with 'image_id' and 'keypoints', got "
                f"a JSON {type(e).__name__}")
        if "keypoints" not in e or "image_id" not in e:
            what = "keypoints" if "keypoints" not in e else "image_id"
            raise ValueError(f"{where}: missing {what!r}")
        if category_id is not None and "category_id" in e and e["category_id"] != category_id:
            other_cat += 1
            continue
        img = e["image_id"]
        if isinstance(img, bool) or not isinstance(img, int | str):
            raise ValueError(  # noqa: TRY004
                f"{where}: image_id must be an integer or a string, got {img!r}")
        kp = e["keypoints"]
        if not isinstance(kp, list):
            raise ValueError(  # noqa: TRY004
                f"{where} (image_id {img}): 'keypoints' must be a list of 51 numbers")
        if len(kp) != 3 * NUM_COCO:
            hint = (" (a COCO-WholeBody file? its first 17 keypoints are the body)"
                    if len(kp) == 3 * 133 else "")
            raise ValueError(f"{where} (image_id {img}): expected 17 keypoints as 51 numbers "
                             f"[x, y, v] * 17, got {len(kp)} numbers{hint}")
        try:
            arr = np.array([_number(v) for v in kp]).reshape(NUM_COCO, 3)
        except TypeError:
            raise ValueError(f"{where} (image_id {img}): keypoints must all be numbers") from None
        det = e.get("score")
        if det is not None:
            try:
                det = _number(det)
            except TypeError:
                raise ValueError(f"{where} (image_id {img}): 'score' must be a number, got "
                                 f"{det!r}") from None
        entries.append((img, det, arr, n))
    if not entries:
        extra = f" ({other_cat} entries of other categories)" if other_cat else ""
        raise ValueError(f"{path}: no person keypoint detections{extra}")
    if other_cat:
        _warn(f"{path}: dropped {other_cat} entries whose category_id is not {category_id}")

    v_all = np.concatenate([a[:, 2] for _, _, a, _ in entries])
    v_finite = v_all[np.isfinite(v_all)]
    flags = bool(v_finite.size) and np.all(np.isin(v_finite, (0.0, 1.0, 2.0))) and np.any(
        v_finite == 2.0)

    kept = []
    for img, det, arr, n in entries:
        xy, v = arr[:, :2].copy(), arr[:, 2].copy()
        if np.any(~np.isfinite(v)) or np.any(v < 0):
            raise ValueError(f"{path}: entry {n} (image_id {img}): keypoint confidences must be "
                             "finite and >= 0")
        if flags:
            v = (v > 0).astype(np.float64)
        if not np.any(arr):
            _warn(f"{path}: entry {n} (image_id {img}) skipped: all keypoints are zero "
                  "(no detection)")
            continue
        bad = ~np.all(np.isfinite(xy), axis=1) & (v > 0)
        if np.any(bad):
            _warn(f"{path}: entry {n} (image_id {img}): keypoint(s) {np.flatnonzero(bad).tolist()} "
                  "have non-finite coordinates; treated as missing")
        v = np.where(np.all(np.isfinite(xy), axis=1), v, 0.0)
        xy[v <= 0] = np.nan
        score = det if det is not None else float(v.mean())
        kept.append((img, score, xy, v, n))
    if not kept:
        raise ValueError(f"{path}: every detection has all keypoints zero; nothing to lift")

    order = {}
    for img, *_ in kept:
        order.setdefault(img, len(order))
    # stable: within an image, highest score first, then file order
    kept.sort(key=lambda t: (order[t[0]], -t[1], t[4]))
    rows, ranks, last, rank = [], [], object(), 0
    for t in kept:
        rank = rank + 1 if t[0] == last else 0
        last = t[0]
        if people == "best" and rank > 0:
            continue
        rows.append(t)
        ranks.append(rank)
    return Keypoints(xy=np.stack([t[2] for t in rows]), scores=np.stack([t[3] for t in rows]),
                     frame_ids=_ids_array([t[0] for t in rows]),
                     person=np.asarray(ranks, dtype=np.int64), layout="coco17", source=str(path))


# -- plain arrays ---------------------------------------------------------------------------
def arrays_to_keypoints(arr, scores=None, frame_ids=None, *, num_joints: int | None = None,
                        source: str = "<array>") -> Keypoints:
    """Interpret a plain keypoint array.

    Args:
      arr: ``(F, P, 2)``, ``(F, 2, P)`` or ``(F, P, 3)`` (x, y, confidence); NaN = missing.
        ``(F, 2, P)`` is recognised by its middle axis of 2 (a pose has at least 3 joints).
      scores: optional ``(F, P)`` confidences (not with ``(F, P, 3)``); default 1 where the
        coordinates are finite.
      frame_ids: optional ``(F,)``; default ``0 .. F-1``.
      num_joints: the target skeleton's joint count; ``P`` must be it or 17 (COCO order).
    Returns:
      :class:`Keypoints` (layout ``"coco17"`` when ``P = 17`` and ``num_joints != 17``).
    """
    a = np.asarray(arr)
    if a.dtype == object or not (np.issubdtype(a.dtype, np.number)):
        raise ValueError(f"{source}: keypoints must be a numeric array, got dtype {a.dtype}")
    a = a.astype(np.float64)
    if a.ndim != 3:
        raise ValueError(f"{source}: keypoints must have shape (F, P, 2), (F, 2, P) or (F, P, 3), "
                         f"got {a.shape}")
    if a.shape[0] == 0:
        raise ValueError(f"{source}: no frames (F = 0)")
    if a.shape[1] == 2 and a.shape[2] >= 3:
        xy, sc3 = np.swapaxes(a, 1, 2), None
    elif a.shape[2] == 2:
        xy, sc3 = a, None
    elif a.shape[2] == 3:
        xy, sc3 = a[..., :2], a[..., 2]
    else:
        raise ValueError(f"{source}: keypoints must have shape (F, P, 2), (F, 2, P) or (F, P, 3), "
                         f"got {a.shape}")
    F, P = xy.shape[:2]
    if num_joints is not None and P not in (num_joints, NUM_COCO):
        raise ValueError(f"{source}: {P} joints per frame, but the skeleton has {num_joints} "
                         f"(or give the {NUM_COCO} COCO keypoints)")
    if sc3 is not None and scores is not None:
        raise ValueError(f"{source}: confidences given twice (third column and scores)")
    sc = sc3 if sc3 is not None else scores
    if sc is None:
        sc = np.ones((F, P))
    else:
        sc = np.asarray(sc)
        if sc.dtype == object or not np.issubdtype(sc.dtype, np.number):
            raise ValueError(f"{source}: scores must be numeric, got dtype {sc.dtype}")
        sc = sc.astype(np.float64)
        if sc.shape != (F, P):
            raise ValueError(f"{source}: scores must have shape {(F, P)}, got {sc.shape}")
    if np.any(np.isinf(xy)):
        f, j = np.argwhere(np.isinf(xy).any(axis=2))[0]
        raise ValueError(f"{source}: infinite coordinate at frame {f}, joint {j}")
    bad_sc = ~np.isfinite(sc) | (sc < 0)
    if np.any(bad_sc & np.all(np.isfinite(xy), axis=2)):
        f, j = np.argwhere(bad_sc)[0]
        raise ValueError(f"{source}: confidence at frame {f}, joint {j} is {sc[f, j]}; "
                         "confidences must be finite and >= 0")
    nan = ~np.all(np.isfinite(xy), axis=2)
    sc = np.where(nan | bad_sc, 0.0, sc)
    xy = np.where((sc > 0)[..., None], xy, np.nan)
    if frame_ids is None:
        ids = np.arange(F, dtype=np.int64)
    else:
        ids = np.asarray(frame_ids).reshape(-1)
        if ids.shape != (F,):
            raise ValueError(f"{source}: frame_ids has {ids.size} entries for {F} frames")
        if ids.dtype == object:
            raise ValueError(f"{source}: frame_ids must be numbers or strings")
    layout = "coco17" if P == NUM_COCO and num_joints != NUM_COCO else None
    return Keypoints(xy=np.ascontiguousarray(xy), scores=sc, frame_ids=ids,
                     person=np.zeros(F, dtype=np.int64), layout=layout, source=source)


def read_npz(path, *, num_joints=None, allow_pickle: bool = False) -> Keypoints:
    """Read keypoints from an ``.npz`` (keys in the module docstring). Never unpickles unless
    ``allow_pickle``. Returns :class:`Keypoints`."""
    path = Path(path)
    with open_npz(path, allow_pickle=allow_pickle, what="keypoint npz") as f:
        files = list(f.files)
        key = next((k for k in _ARRAY_KEYS if k in files), None)
        if key is None and len(files) == 1:
            key = files[0]
        if key is None:
            raise ValueError(f"{path}: no keypoint array: expected one of {list(_ARRAY_KEYS)} "
                             f"(file has {sorted(files)})")
        arr = read_member(f, key, path, allow_pickle=allow_pickle)
        skey = next((k for k in _SCORE_KEYS if k in files), None)
        sc = None if skey is None else read_member(f, skey, path, allow_pickle=allow_pickle)
        fkey = next((k for k in _FRAME_KEYS if k in files), None)
        ids = None if fkey is None else read_member(f, fkey, path, allow_pickle=allow_pickle)
    return arrays_to_keypoints(arr, sc, ids, num_joints=num_joints, source=f"{path}[{key!r}]")


def read_npy(path, *, num_joints=None, allow_pickle: bool = False) -> Keypoints:
    """Read one ``.npy`` keypoint array ``(F, P, 2|3)`` or ``(F, 2, P)``."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"keypoint file not found: {path}")
    try:
        arr = np.load(path, allow_pickle=allow_pickle)
    except ValueError as exc:
        if "allow_pickle" in str(exc) or "Object arrays" in str(exc):
            raise ValueError(f"{path}: holds a pickled object; pickles are loaded only on "
                             "request (allow_pickle=True / --allow-pickle)") from None
        raise ValueError(f"{path}: unreadable .npy ({exc})") from None
    except (OSError, EOFError) as exc:
        raise ValueError(f"{path}: corrupt or truncated .npy ({exc})") from None
    if not isinstance(arr, np.ndarray):
        raise ValueError(  # noqa: TRY004
            f"{path}: expected a single array (.npy), found an npz archive")
    return arrays_to_keypoints(arr, num_joints=num_joints, source=str(path))


def _is_number(s: str) -> bool:
    try:
        float(s)
    except ValueError:
        return False
    return True


def read_csv(path, *, num_joints: int | None = None) -> Keypoints:
    """Read the CSV layout of the module docstring. Returns :class:`Keypoints`."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"keypoint file not found: {path}")
    try:
        text = path.read_text()
    except UnicodeDecodeError as exc:
        raise ValueError(f"{path}: not a text CSV file ({exc.reason})") from None
    rows = [r for r in csv.reader(text.splitlines()) if r and any(c.strip() for c in r)]
    if not rows:
        raise ValueError(f"{path}: empty CSV file")
    has_id = False
    if not _is_number(rows[0][0].strip() or "nan"):
        has_id = rows[0][0].strip().lower() in _ID_COLUMNS
        rows = rows[1:]
    if not rows:
        raise ValueError(f"{path}: CSV has a header but no data rows")
    ids, vals = [], []
    for n, r in enumerate(rows):
        cells = [c.strip() for c in r]
        if has_id:
            ids.append(cells[0])
            cells = cells[1:]
        try:
            vals.append([float(c) if c else math.nan for c in cells])
        except ValueError:
            raise ValueError(f"{path}: data row {n + 1} has a non-numeric field "
                             f"({r!r})") from None
    widths = {len(v) for v in vals}
    if len(widths) != 1:
        raise ValueError(f"{path}: rows have different numbers of columns ({sorted(widths)})")
    C = widths.pop()
    candidates = [p for p in {num_joints, NUM_COCO} if p]
    if num_joints is None:
        candidates = [C // 2] if C % 2 == 0 else [C // 3]
    shape = None
    for p in sorted(candidates):
        if C == 2 * p:
            shape = (p, 2)
        elif C == 3 * p:
            shape = (p, 3)
    if shape is None:
        raise ValueError(f"{path}: {C} value columns per row; expected 2 P (x, y) or 3 P "
                         f"(x, y, score) for P in {sorted(candidates)}")
    arr = np.asarray(vals).reshape(len(vals), *shape)
    if has_id:
        frame_ids = _ids_array([int(i) if i.lstrip("-").isdigit() else i for i in ids])
    else:
        frame_ids = None
    return arrays_to_keypoints(arr, frame_ids=frame_ids, num_joints=num_joints, source=str(path))


def guess_format(path) -> str:
    """``"coco"``, ``"npz"``, ``"npy"`` or ``"csv"`` from the file suffix."""
    suffix = Path(path).suffix.lower()
    fmt = {".json": "coco", ".npz": "npz", ".npy": "npy", ".csv": "csv"}.get(suffix)
    if fmt is None:
        raise ValueError(f"{path}: cannot tell the format from the suffix {suffix!r}; "
                         f"give one of {FORMATS}")
    return fmt


def read_keypoints(path, *, fmt: str | None = None, num_joints: int | None = None,
                   people: str = "best", allow_pickle: bool = False) -> Keypoints:
    """Read any supported keypoint file (format from ``fmt`` or the suffix)."""
    fmt = guess_format(path) if fmt is None else fmt
    if fmt == "coco":
        return read_coco(path, people=people)
    if fmt == "npz":
        return read_npz(path, num_joints=num_joints, allow_pickle=allow_pickle)
    if fmt == "npy":
        return read_npy(path, num_joints=num_joints, allow_pickle=allow_pickle)
    if fmt == "csv":
        return read_csv(path, num_joints=num_joints)
    raise ValueError(f"unknown format {fmt!r}; choose one of {FORMATS}")


# -- onto a skeleton ------------------------------------------------------------------------
def weights_from_scores(scores, min_score: float = 0.3):
    """Detector confidences -> joint weights: ``score`` if ``score >= min_score`` else 0.

    scores: ``(..., J)`` finite, ``>= 0``. Returns the same shape, float64.
    """
    s = np.asarray(scores, dtype=np.float64)
    min_score = float(min_score)
    if not np.isfinite(min_score) or min_score < 0:
        raise ValueError(f"min_score must be a finite number >= 0, got {min_score}")
    return np.where(s >= min_score, s, 0.0)


@dataclass(frozen=True)
class Frames:
    """Lift-ready input: keypoints on a skeleton with weights, unliftable frames removed.

    Attributes:
      x2d: ``(F, 2, P)`` float64 pixels (package layout; missing joints hold finite fillers).
      weights: ``(F, P)`` float64 (0 = missing), every frame with >= 3 positive entries.
      frame_ids: ``(F,)``; person: ``(F,)`` int64; skeleton: name; skipped: list of
        ``(frame_id, person, reason)`` for the frames that were dropped.
    """

    x2d: np.ndarray
    weights: np.ndarray
    frame_ids: np.ndarray
    person: np.ndarray
    skeleton: str
    skipped: tuple


def _fill_missing(x2d, w):
    """Missing joints (w = 0) get the weighted centroid: finite, ignored by the objective,
    and harmless in a picture. (F, 2, P), (F, P) -> (F, 2, P)."""
    tot = w.sum(axis=1)
    c = np.einsum("fdp,fp->fd", np.nan_to_num(x2d), w) / np.maximum(tot, 1e-300)[:, None]
    return np.where((w > 0)[:, None], np.nan_to_num(x2d), c[:, :, None])


def to_skeleton(kp: Keypoints, skeleton, *, min_score: float = 0.3) -> Frames:
    """Map keypoints onto ``skeleton`` with weights, and drop frames that cannot be lifted.

    COCO-17 keypoints go through :func:`sdm_jax.skeletons.from_coco17` (pelvis = mid-hips,
    neck = mid-shoulders, head = mean of the face points; a synthesised joint is missing when
    one of its sources is) after thresholding with :func:`weights_from_scores`. Arrays already
    in the skeleton's joint order are thresholded the same way. A frame with fewer than 3
    joints of positive weight, or whose weighted joints all coincide, is dropped with a
    :class:`KeypointWarning` naming it and the reason.

    Args:
      kp: :class:`Keypoints`; skeleton: name of the dictionary's skeleton (e.g. ``"cmu15"``).
      min_score: confidence threshold (see :func:`weights_from_scores`).
    Returns:
      :class:`Frames`. Raises ``ValueError`` when no frame is left.
    """
    skel = get_skeleton(skeleton)
    w_in = weights_from_scores(kp.scores, min_score)
    if kp.layout == "coco17" and skel.name != "coco17":
        x2d, w = from_coco17(np.where((w_in > 0)[..., None], kp.xy, np.nan), w_in, skel.name)
    else:
        if kp.xy.shape[1] != skel.num_joints:
            raise ValueError(f"{kp.source}: {kp.xy.shape[1]} joints per frame, skeleton "
                             f"{skel.name} has {skel.num_joints}")
        x2d, w = np.swapaxes(kp.xy, 1, 2).copy(), w_in
    x2d = _fill_missing(x2d, w)
    keep = np.ones(x2d.shape[0], bool)
    skipped = []
    nvalid = (w > 0).sum(axis=1)
    wn = w / np.maximum(w.sum(axis=1, keepdims=True), 1e-300)
    c = np.einsum("fdp,fp->fd", x2d, wn)
    spread = np.einsum("fdp,fp->f", (x2d - c[..., None]) ** 2, wn)
    for f in range(x2d.shape[0]):
        reason = None
        if nvalid[f] < 3:
            reason = (f"only {nvalid[f]} joint(s) of {skel.name} with score >= {min_score:g} "
                      "(at least 3 are needed)")
        elif spread[f] <= 1e-12 * max(np.abs(x2d[f]).max() ** 2, 1e-300):
            reason = "all valid joints are at the same point"
        if reason:
            keep[f] = False
            who = f" person {kp.person[f]}" if kp.person[f] else ""
            skipped.append((kp.frame_ids[f].item(), int(kp.person[f]), reason))
            _warn(f"{kp.source}: frame {f} (id {kp.frame_ids[f]}{who}) skipped: {reason}")
    if not keep.any():
        raise ValueError(f"{kp.source}: no frame can be lifted ({len(skipped)} skipped; first: "
                         f"{skipped[0][2]})")
    return Frames(x2d=x2d[keep], weights=w[keep], frame_ids=kp.frame_ids[keep],
                  person=kp.person[keep], skeleton=skel.name, skipped=tuple(skipped))


__all__ = [
    "FORMATS",
    "Frames",
    "KeypointWarning",
    "Keypoints",
    "arrays_to_keypoints",
    "guess_format",
    "read_coco",
    "read_csv",
    "read_keypoints",
    "read_npy",
    "read_npz",
    "to_skeleton",
    "weights_from_scores",
]
