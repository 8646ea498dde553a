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
