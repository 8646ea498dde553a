"""Shared pieces of the readers: safe npz opening, layout conversion, the sequence record."""

from __future__ import annotations

import re
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np


@dataclass(frozen=True)
class MocapSequence:
    """One motion sequence in the package layout.

    Attributes:
      key: source key (``"S9/Directions 1"``, ``"test/walking/walking_1"``, file name...).
      subject: subject or split (``"S9"``, ``"Validate/S1"``, ``"test"``).
      action: action name, sub-takes merged (``"Directions"``).
      positions: ``(F, 3, P)`` float world coordinates in metres (z up).
      skeleton: joint set name of ``positions``.
      fps: frame rate of ``positions``.
    """

    key: str
    subject: str
    action: str
    positions: np.ndarray
    skeleton: str
    fps: float

    @property
    def num_frames(self) -> int:
        return int(self.positions.shape[0])


def to_fcp(arr) -> np.ndarray:
    """``(N, J, C)`` (as stored in files) -> ``(N, C, J)`` (the package layout)."""
    a = np.asarray(arr)
    if a.ndim != 3:
        raise ValueError(f"expected an (N, J, C) array, got shape {a.shape}")
    return np.ascontiguousarray(np.swapaxes(a, 1, 2))


def from_fcp(arr) -> np.ndarray:
    """``(N, C, J)`` -> ``(N, J, C)``; the inverse of :func:`to_fcp`."""
    return to_fcp(arr)


_TAKE = re.compile(r"^(.*?)(?:\s+\d+)?(?:\s+chunk\d+)?$")


def action_of(take: str) -> str:
    """Action name of a take: drop trailing take numbers and chunk ids.

    ``"Directions 1" -> "Directions"``, ``"Walking 1 chunk2" -> "Walking"``,
    ``"SittingDown" -> "SittingDown"``.
    """
    return _TAKE.match(take.strip()).group(1)


def open_npz(path, *, allow_pickle: bool = False, what: str = "npz file"):
    """Open an ``.npz`` with clear errors; returns the NpzFile (caller closes it)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{what} not found: {path}")
    try:
        # Check the zip directory first: np.load leaks its file handle when that fails.
        with zipfile.ZipFile(path):
            pass
        f = np.load(path, allow_pickle=allow_pickle)
    except (zipfile.BadZipFile, EOFError, OSError) as exc:
        raise ValueError(f"{path}: corrupt or truncated {what} ({exc})") from None
    except ValueError as exc:
        raise ValueError(f"{path}: unreadable {what} ({exc})") from None
    if not hasattr(f, "files"):
        raise ValueError(f"{path}: expected an .npz archive, found a single array")
    return f


def read_member(f, key: str, path, *, allow_pickle: bool):
    """Read one member of an open npz, translating pickle refusals and corruption."""
    if key not in f.files:
        raise ValueError(f"{path}: missing key {key!r}; the file has {sorted(f.files)[:10]}"
                         f"{' ...' if len(f.files) > 10 else ''}")
    try:
        return f[key]
    except ValueError as exc:
        if "allow_pickle" in str(exc) or "Object arrays" in str(exc):
            raise ValueError(
                f"{path}: {key!r} is a pickled object; pickles can run arbitrary code, so they "
                "are loaded only on request: pass allow_pickle=True if you trust this file "
                "(--allow-pickle on the command line)") from None
        raise ValueError(f"{path}: {key!r} is unreadable ({exc})") from None
    except (zipfile.BadZipFile, EOFError, OSError, KeyError) as exc:
        raise ValueError(f"{path}: {key!r} is corrupt or truncated ({exc})") from None
    except Exception as exc:  # noqa: BLE001 (a damaged pickle can raise anything)
        raise ValueError(f"{path}: {key!r} could not be decoded ({type(exc).__name__}: "
                         f"{exc})") from None


def unpickle_dict(f, key: str, path) -> dict:
    """A pickled dict stored as a 0-d object array (the VideoPose3D format)."""
    obj = read_member(f, key, path, allow_pickle=True)
    if obj.dtype != object or obj.shape != ():
        raise ValueError(f"{path}: {key!r} should be a pickled dict, got an array of shape "
                         f"{obj.shape} and dtype {obj.dtype}")
    d = obj.item()
    if not isinstance(d, dict):
        raise ValueError(f"{path}: {key!r} should be a dict, got {type(d).__name__}")  # noqa: TRY004 (bad file content)
    return d


def check_positions(arr, where: str, joints: int, coords: int = 3) -> np.ndarray:
    """Validate a stored ``(N, J, C)`` positions array: shape, numeric dtype, finiteness."""
    a = np.asarray(arr)
    if a.dtype == object or not np.issubdtype(a.dtype, np.number):
        raise ValueError(f"{where}: expected a numeric array, got dtype {a.dtype}")
    if a.ndim != 3 or a.shape[1:] != (joints, coords):
        raise ValueError(f"{where}: expected shape (N, {joints}, {coords}), got {a.shape}")
    if a.shape[0] == 0:
        raise ValueError(f"{where}: has no frames")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{where}: contains NaN or inf")
    return a
