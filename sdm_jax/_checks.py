"""Front-door validation helpers: fail early, in NumPy, with messages a user can act on.

Every public entry point validates its inputs with these before any JAX tracing happens, so a
bad shape or a NaN surfaces as a ``ValueError`` that names the argument, not as an XLA error.
"""

from __future__ import annotations

import numbers

import numpy as np


def as_array(x, name: str, *, ndim: tuple[int, ...] | int | None = None, finite: bool = True,
             dtype=None) -> np.ndarray:
    """Convert ``x`` to a NumPy floating array and check its rank and finiteness.

    Args:
      x: array-like.
      name: argument name used in error messages.
      ndim: allowed rank(s).
      finite: reject NaN/inf when True.
      dtype: target dtype (default: keep float64/float32, cast other types to float64).
    """
    try:
        arr = np.asarray(x)
    except Exception as exc:  # noqa: BLE001 - ragged lists and the like
        raise ValueError(f"{name}: could not be converted to an array ({exc})") from None
    if arr.dtype == object:
        raise ValueError(f"{name}: expected a numeric array, got dtype=object (ragged input?)")
    if not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)
            or arr.dtype == bool):
        raise ValueError(f"{name}: expected a numeric array, got dtype={arr.dtype}")
    if dtype is not None:
        arr = arr.astype(dtype)
    elif not np.issubdtype(arr.dtype, np.floating):
        arr = arr.astype(np.float64)
    if ndim is not None:
        allowed = (ndim,) if isinstance(ndim, int) else tuple(ndim)
        if arr.ndim not in allowed:
            raise ValueError(
                f"{name}: expected an array of rank {' or '.join(map(str, allowed))}, "
                f"got shape {arr.shape}")
    if finite and arr.size and not np.all(np.isfinite(arr)):
        bad = np.argwhere(~np.isfinite(arr))
        raise ValueError(
            f"{name}: contains {len(bad)} non-finite value(s) (NaN or inf), first at index "
            f"{tuple(int(i) for i in bad[0])}; give missing joints zero weight instead")
    return arr


def nonneg_scalar(value, name: str) -> float:
    """Check a hyperparameter is a finite real number >= 0."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real | np.ndarray | np.generic):
        try:
            value = float(value)
        except Exception:  # noqa: BLE001 - any failure means not a number
            raise ValueError(f"{name} must be a real number >= 0, got {value!r}") from None
    v = float(np.asarray(value))
    if not np.isfinite(v) or v < 0:
        raise ValueError(f"{name} must be a finite number >= 0, got {v}")
    return v


def positive_int(value, name: str) -> int:
    if isinstance(value, bool) or int(value) != value or int(value) < 1:
        raise ValueError(f"{name} must be a positive integer, got {value!r}")
    return int(value)


def check_cameras(R0, F: int | None, name: str = "R0", tol: float = 1e-4) -> np.ndarray:
    """Weak-perspective start cameras: ``(F, 2, 3)`` float64 with orthonormal rows.

    ``R0`` may be one ``(2, 3)`` camera (broadcast to ``F`` frames) or ``(F, 2, 3)``; with
    ``F = None`` only a single ``(2, 3)`` camera is accepted (and returned as ``(2, 3)``).
    """
    R0 = as_array(R0, name, ndim=(2, 3) if F is not None else 2)
    if F is None:
        if R0.shape != (2, 3):
            raise ValueError(f"{name} must have shape (2, 3), got {R0.shape}")
    else:
        if R0.ndim == 2:
            R0 = np.broadcast_to(R0, (F, 2, 3))
        if R0.shape != (F, 2, 3):
            raise ValueError(f"{name} cameras must have shape (F, 2, 3) = {(F, 2, 3)}, got "
                             f"{R0.shape}")
    err = np.abs(np.einsum("...ij,...kj->...ik", R0, R0) - np.eye(2)).max()
    if err > tol:
        raise ValueError(f"{name} cameras must have orthonormal rows (a weak-perspective camera; "
                         f"max deviation {err:.2g})")
    return np.ascontiguousarray(R0, np.float64)
