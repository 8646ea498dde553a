"""The :class:`Dictionary` pytree: the two geometric priors of the SDM, saved as plain npz.

A 3D pose is ``Y = sum_k cu[k] Bu[k] + sum_k cv[k] Bv[k]`` with ``Bu`` the global-structure
dictionary (sparse codes) and ``Bv`` the deformation dictionary (dense codes). For the standard
sparse-representation (SR) baseline ``Bv`` is ``None``.

Atoms are stored as ``(K, 3, P)``: atom ``k`` is a 3 x P matrix whose columns are joints in the
order of ``skeleton`` (see :mod:`sdm_jax.skeletons`). Atoms live in a canonical, scale-normalised
body frame; ``metadata["normalisation"]`` records how training poses were brought there.
"""

from __future__ import annotations

import json
import zipfile
from importlib import resources
from pathlib import Path

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from sdm_jax._checks import as_array
from sdm_jax.depth import check as check_depth_layers
from sdm_jax.start import check_layers, rotate_layers

FORMAT = "sdm_jax.dictionary/1"

# The one home of the solver defaults. A dictionary may record the alpha/beta it was tuned with
# (``metadata["solver"]``, written by ``sdm learn`` / ``sdm tune`` / ``sdm finetune``); every
# entry point (``lift``, ``evaluate``, ``SDMLayer``, the CLI) uses those, and these where a
# dictionary records none.
DEFAULT_ALPHA = 0.1
DEFAULT_BETA = 1.0
DEFAULT_INIT = "auto"


class Dictionary(eqx.Module):
    """Dual dictionary of the SDM (or a single one for SR).

    Attributes:
      Bu: ``(K, 3, P)`` float, global-structure atoms (sparse codes).
      Bv: ``(Kv, 3, P)`` float or ``None``, deformation atoms (dense codes).
      skeleton: name of the joint set (for example ``"cmu15"``, ``"h36m17"``).
      metadata_json: JSON text of the metadata (static, so the pytree stays hashable under jit).
      camera_start: ``None``, or the learned start camera network ``(W0, b0, ..., Wn, bn)``
        float32 arrays, from ``(3P,)`` features to six outputs (:mod:`sdm_jax.start`), which
        ``lift(init="learned")`` uses (and ``init="auto"`` when present).
      depth_order: ``None``, or the depth-order network ``(W0, b0, ..., Wn, bn)`` float32
        arrays, from ``(3P,)`` features to ``P - 1`` bone logits (:mod:`sdm_jax.depth`), which
        ``lift(depth_order="auto")`` applies after the solve.
    """

    Bu: jnp.ndarray
    Bv: jnp.ndarray | None
    skeleton: str = eqx.field(static=True)
    metadata_json: str = eqx.field(static=True, default="{}")
    camera_start: tuple | None = None
    depth_order: tuple | None = None

    # -- construction -----------------------------------------------------------------------
    @classmethod
    def from_arrays(cls, Bu, Bv=None, *, skeleton: str = "unknown", metadata: dict | None = None,
                    dtype=None, camera_start=None, depth_order=None) -> Dictionary:
        """Validate and build a dictionary from array-likes of shape ``(K, 3, P)`` (and optional
        start and depth-order networks, :func:`sdm_jax.start.check_layers`,
        :func:`sdm_jax.depth.check`)."""
        Bu = as_array(Bu, "Bu", ndim=3)
        if Bu.shape[1] != 3 or Bu.shape[0] < 1:
            raise ValueError(f"Bu must have shape (K, 3, P) with K >= 1, got {Bu.shape}")
        if Bu.shape[2] < 3:
            raise ValueError(f"Bu has P={Bu.shape[2]} joints; at least 3 are needed")
        if Bv is not None:
            Bv = as_array(Bv, "Bv", ndim=3)
            if Bv.shape[1] != 3 or Bv.shape[0] < 1:
                raise ValueError(f"Bv must have shape (K, 3, P) with K >= 1, got {Bv.shape}")
            if Bv.shape[2] != Bu.shape[2]:
                raise ValueError(
                    f"Bu and Bv disagree on the number of joints: {Bu.shape[2]} vs {Bv.shape[2]}")
        meta = dict(metadata or {})
        try:
            text = json.dumps(meta, sort_keys=True)
        except TypeError as exc:
            raise ValueError(f"metadata must be JSON-serialisable: {exc}") from None
        if dtype is None:
            dtype = jnp.result_type(float)  # float32, or float64 under jax_enable_x64
        if camera_start is not None:
            camera_start = tuple(jnp.asarray(a, jnp.float32)
                                 for a in check_layers(camera_start, Bu.shape[2]))
        if depth_order is not None:
            depth_order = tuple(jnp.asarray(a, jnp.float32)
                                for a in check_depth_layers(depth_order, Bu.shape[2]))
        return cls(Bu=jnp.asarray(Bu, dtype), Bv=None if Bv is None else jnp.asarray(Bv, dtype),
                   skeleton=str(skeleton), metadata_json=text, camera_start=camera_start,
                   depth_order=depth_order)

    # -- properties -------------------------------------------------------------------------
    @property
    def metadata(self) -> dict:
        return json.loads(self.metadata_json)

    @property
    def num_joints(self) -> int:
        return int(self.Bu.shape[2])

    @property
    def K(self) -> int:
        """Number of sparse atoms."""
        return int(self.Bu.shape[0])

    @property
    def Kv(self) -> int:
        """Number of dense atoms (0 for an SR dictionary)."""
        return 0 if self.Bv is None else int(self.Bv.shape[0])

    @property
    def method(self) -> str:
        return "sr" if self.Bv is None else "sdm"

    def astype(self, dtype) -> Dictionary:
        if self.Bu.dtype == dtype and (self.Bv is None or self.Bv.dtype == dtype):
            return self   # a conversion to the same dtype still dispatches an operation each
        return Dictionary(Bu=self.Bu.astype(dtype),
                          Bv=None if self.Bv is None else self.Bv.astype(dtype),
                          skeleton=self.skeleton, metadata_json=self.metadata_json,
                          camera_start=self.camera_start, depth_order=self.depth_order)

    def rotated(self, Q) -> Dictionary:
        """Every atom (and a stored ``normalisation.mean_shape``) premultiplied by ``Q`` (3, 3).

        The model is unchanged up to the camera: ``R (Q Y)`` with ``R Q`` as the new camera.
        A start network is rotated with it, so it predicts the new frame's cameras; a
        depth-order network judges camera-frame depth and is kept as it is.
        """
        Q = jnp.asarray(as_array(Q, "Q", ndim=2), self.Bu.dtype)
        if Q.shape != (3, 3):
            raise ValueError(f"Q must be (3, 3), got {Q.shape}")
        meta = self.metadata
        norm = meta.get("normalisation", {})
        if "mean_shape" in norm:
            norm["mean_shape"] = np.round(np.asarray(Q) @ np.asarray(norm["mean_shape"]),
                                          6).tolist()
        rot = lambda B: None if B is None else jnp.einsum("ij,kjp->kip", Q, B)
        start = (None if self.camera_start is None else
                 tuple(jnp.asarray(a) for a in rotate_layers(self.camera_start, np.asarray(Q))))
        return Dictionary(Bu=rot(self.Bu), Bv=rot(self.Bv), skeleton=self.skeleton,
                          metadata_json=json.dumps(meta, sort_keys=True), camera_start=start,
                          depth_order=self.depth_order)

    @property
    def hyperparameters(self) -> dict:
        """``{"alpha": float, "beta": float, "source": str}``: the solver weights this dictionary
        was tuned with (``metadata["solver"]``), else the package defaults
        (:data:`DEFAULT_ALPHA`, :data:`DEFAULT_BETA`; ``source`` then reads ``"package default"``).
        """
        rec = self.metadata.get("solver") or {}
        try:
            alpha = float(rec.get("alpha", DEFAULT_ALPHA))
            beta = float(rec.get("beta", DEFAULT_BETA))
        except (TypeError, ValueError):
            raise ValueError(f"the dictionary's metadata['solver'] is not numeric: {rec!r}") from None
        if not (np.isfinite(alpha) and np.isfinite(beta) and alpha >= 0 and beta >= 0):
            raise ValueError(f"the dictionary's metadata['solver'] must hold alpha, beta >= 0, got "
                             f"{rec!r}")
        source = str(rec.get("source", "recorded")) if rec else "package default"
        return {"alpha": alpha, "beta": beta, "source": source}

    def with_hyperparameters(self, alpha: float, beta: float, source: str) -> Dictionary:
        """A copy recording ``alpha``, ``beta`` (floats >= 0) in ``metadata["solver"]``;
        ``source`` says how they were chosen (for example ``"sdm tune on S8"``)."""
        alpha, beta = float(alpha), float(beta)
        if not (np.isfinite(alpha) and np.isfinite(beta) and alpha >= 0 and beta >= 0):
            raise ValueError(f"alpha and beta must be finite and >= 0, got {alpha}, {beta}")
        return self.with_metadata(solver={"alpha": alpha, "beta": beta, "source": str(source)})

    def with_metadata(self, **updates) -> Dictionary:
        meta = self.metadata
        meta.update(updates)
        return Dictionary(Bu=self.Bu, Bv=self.Bv, skeleton=self.skeleton,
                          metadata_json=json.dumps(meta, sort_keys=True),
                          camera_start=self.camera_start, depth_order=self.depth_order)

    def with_camera_start(self, layers, info: dict | None = None) -> Dictionary:
        """A copy holding the start network ``layers`` (:mod:`sdm_jax.start`; ``None`` removes
        it), with ``info`` (how it was trained) recorded in ``metadata["camera_start"]``."""
        meta = self.metadata
        meta.pop("camera_start", None)
        if layers is not None and info is not None:
            meta["camera_start"] = dict(info)
        return Dictionary.from_arrays(self.Bu, self.Bv, skeleton=self.skeleton, metadata=meta,
                                      dtype=self.Bu.dtype, camera_start=layers,
                                      depth_order=self.depth_order)

    def with_depth_order(self, layers, info: dict | None = None) -> Dictionary:
        """A copy holding the depth-order network ``layers`` (:mod:`sdm_jax.depth`; ``None``
        removes it), with ``info`` recorded in ``metadata["depth_order"]``."""
        meta = self.metadata
        meta.pop("depth_order", None)
        if layers is not None and info is not None:
            meta["depth_order"] = dict(info)
        return Dictionary.from_arrays(self.Bu, self.Bv, skeleton=self.skeleton, metadata=meta,
                                      dtype=self.Bu.dtype, camera_start=self.camera_start,
                                      depth_order=layers)

    def __repr__(self) -> str:  # equinox's repr prints whole arrays
        kv = "None" if self.Bv is None else f"{self.Kv}"
        return (f"Dictionary(skeleton={self.skeleton!r}, K={self.K}, Kv={kv}, "
                f"P={self.num_joints}, dtype={self.Bu.dtype})")

    # -- files ------------------------------------------------------------------------------
    def save(self, path) -> Path:
        """Write a pickle-free ``.npz`` (atoms as float64 for exact round trips)."""
        path = Path(path)
        arrays = {"format": np.array(FORMAT), "Bu": np.asarray(self.Bu, np.float64),
                  "skeleton": np.array(self.skeleton), "metadata": np.array(self.metadata_json)}
        if self.Bv is not None:
            arrays["Bv"] = np.asarray(self.Bv, np.float64)
        for name in ("camera_start", "depth_order"):
            for i, a in enumerate(getattr(self, name) or ()):
                arrays[f"{name}_{i}"] = np.asarray(a, np.float32)
        with open(path, "wb") as fh:  # np.savez would append ".npz" to other suffixes
            np.savez(fh, **arrays)
        return path

    @classmethod
    def load(cls, path, *, dtype=None) -> Dictionary:
        """Read a file written by :meth:`save`. Never unpickles; bad files raise ``ValueError``."""
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"dictionary file not found: {path}")
        try:
            # an open handle of our own, so a corrupt zip cannot leak the file numpy opened
            with open(path, "rb") as fh, np.load(fh, allow_pickle=False) as f:
                keys = set(f.files)
                if "Bu" not in keys:
                    raise ValueError(f"{path}: not an sdm_jax dictionary (no 'Bu' array; "
                                     f"keys: {sorted(keys)})")
                Bu = f["Bu"]
                Bv = f["Bv"] if "Bv" in keys else None
                skeleton = str(f["skeleton"]) if "skeleton" in keys else "unknown"
                meta_text = str(f["metadata"]) if "metadata" in keys else "{}"
                nets = {}
                for net in ("camera_start", "depth_order"):
                    n = sum(k.startswith(f"{net}_") for k in keys)
                    names = [f"{net}_{i}" for i in range(n)]
                    if not set(names) <= keys:
                        raise ValueError(f"{path}: the {net} arrays are not numbered 0.."
                                         f"{n - 1}: {sorted(k for k in keys if net in k)}")
                    nets[net] = tuple(f[k] for k in names) if n else None
        except ValueError as exc:
            if "allow_pickle" in str(exc) or "Object arrays" in str(exc):
                raise ValueError(f"{path}: holds pickled objects; sdm_jax dictionaries are "
                                 "plain arrays and pickles are never loaded") from None
            if str(path) in str(exc):
                raise
            raise ValueError(f"{path}: unreadable dictionary file ({exc})") from None
        except (zipfile.BadZipFile, OSError, EOFError) as exc:
            raise ValueError(f"{path}: corrupt or truncated npz file ({exc})") from None
        try:
            meta = json.loads(meta_text)
        except json.JSONDecodeError as exc:
            raise ValueError(f"{path}: metadata is not valid JSON ({exc})") from None
        try:
            return cls.from_arrays(Bu, Bv, skeleton=skeleton, metadata=meta, dtype=dtype,
                                   **nets)
        except ValueError as exc:
            raise ValueError(f"{path}: {exc}") from None

    @classmethod
    def default(cls, method: str = "sdm", *, dtype=None) -> Dictionary:
        """The dictionary shipped in the package, learned on the CMU training split (cmu15)."""
        if method not in ("sdm", "sr"):
            raise ValueError(f"no shipped default dictionary for method={method!r}; "
                             "choose 'sdm' or 'sr'")
        ref = resources.files("sdm_jax") / "assets" / f"cmu15_{method}.npz"
        with resources.as_file(ref) as p:
            return cls.load(p, dtype=dtype)


def resolve_hyperparameters(dictionary: Dictionary | None, alpha=None, beta=None):
    """``(alpha, beta)`` floats: the caller's values where given (not ``None``), else the
    dictionary's recorded ones (:attr:`Dictionary.hyperparameters`), else the package defaults."""
    rec = (dictionary.hyperparameters if dictionary is not None
           else {"alpha": DEFAULT_ALPHA, "beta": DEFAULT_BETA})
    return (rec["alpha"] if alpha is None else alpha, rec["beta"] if beta is None else beta)
