"""Batched programs that a new process loads instead of tracing again.

JAX's persistent compilation cache keeps compiled XLA programs between processes, but its key
is the lowered program, so every process still traces the Python function first: for the
solver's block and the mean-shape camera fit that is most of a repeated ``sdm lift``'s
start-up (seconds, against a fraction of a second to load the compiled program). A function
wrapped here is, per argument signature, traced once and stored as a serialised
``jax.export.Exported`` beside the compilation cache (``<jax_compilation_cache_dir>/
sdm_jax_exports``); a later process deserialises it and only lowers a small wrapper around it,
whose compiled program the compilation cache holds.

The stored programs are keyed on the function, the argument shapes, dtypes and tree structure,
the static arguments, the JAX version, the backend and a hash of this package's source, so a
changed solver never runs an old program. Without a compilation cache, under a trace, with
arguments on several devices, or when exporting fails, the function runs as plain ``jax.jit``.

Programs made here (:func:`jit`, :func:`persistent`), stored or not, are compiled with
:func:`compiler_options` unless they say otherwise (on CPU: XLA's loop emitters instead of its
newer MLIR fusion emitters; docs/performance.md, "Compilation").
"""

from __future__ import annotations

import functools
import hashlib
import inspect
import logging
import os
import tempfile
import threading
from collections.abc import Callable
from pathlib import Path

import jax
import numpy as np
from jax import export

_log = logging.getLogger(__name__)
_FOLDER = "sdm_jax_exports"
_lock = threading.Lock()
# XLA CPU's MLIR fusion emitters took about 1.4x as long as its older loop emitters to compile
# the solver's block (about 300 small fused kernels), for programs that ran as fast
# (docs/performance.md, "Compilation")
_BACKEND_OPTIONS = {"cpu": {"xla_cpu_use_fusion_emitters": False}}


@functools.cache
def compiler_options(backend: str) -> dict | None:
    """XLA options the package compiles its programs with on ``backend`` (``"cpu"``, ``"gpu"``,
    ...; the default backend), or ``None``. Options this XLA does not know are dropped (one tiny
    probe compile), so an XLA that renames one compiles with its defaults instead of failing."""
    options = _BACKEND_OPTIONS.get(backend)
    if options is None:
        return None
    try:
        jax.jit(lambda x: x + 1, compiler_options=options).lower(np.float32(0)).compile()
    except Exception as e:  # noqa: BLE001 - any refusal means: use XLA's defaults
        _log.debug("XLA refused %s (%r); compiling with its defaults", options, e)
        return None
    return dict(options)


class Jitted:
    """``jax.jit(fn, **kwargs)`` with :func:`compiler_options` for the backend it runs on (the
    default backend; one ``jax.jit`` per backend), or without them (``options=False``). Called
    with traced arguments (inside another ``jit``, ``grad`` or ``vmap``) it is a plain
    ``jax.jit``."""

    def __init__(self, fn: Callable, options: bool = True, **kwargs):
        self.fn, self.options, self.kwargs = fn, options, kwargs
        self.by_backend: dict[str | None, Callable] = {}
        functools.update_wrapper(self, fn)

    def __call__(self, *args, **kwargs):
        # under a trace this is a nested jit, which takes no compiler options
        traced = any(isinstance(a, jax.core.Tracer) for a in jax.tree.leaves((args, kwargs)))
        backend = None if traced or not self.options else jax.default_backend()
        f = self.by_backend.get(backend)
        if f is None:
            options = None if backend is None else compiler_options(backend)
            f = jax.jit(self.fn, compiler_options=options, **self.kwargs)
            with _lock:
                self.by_backend[backend] = f
        return f(*args, **kwargs)


def jit(fn: Callable | None = None, **kwargs):
    """:class:`Jitted` as a decorator, used like ``jax.jit`` (``@jit`` or
    ``@jit(static_argnames=("n",))``)."""
    if fn is None:
        return functools.partial(jit, **kwargs)
    return Jitted(fn, **kwargs)


@functools.cache
def _source_hash() -> str:
    """A hash of every Python file of the package, with JAX's version."""
    h = hashlib.sha256(f"{jax.__version__} {jax.default_backend()}".encode())
    root = Path(__file__).resolve().parent
    for p in sorted(root.rglob("*.py")):
        h.update(p.relative_to(root).as_posix().encode())
        h.update(p.read_bytes())
    return h.hexdigest()


def _folder() -> Path | None:
    where = jax.config.jax_compilation_cache_dir
    return None if not where else Path(where) / _FOLDER


def _signature(tree, leaves, statics) -> str:
    avals = [repr(jax.typeof(leaf)) for leaf in leaves]
    return repr((str(tree), avals, sorted(statics.items()), jax.config.jax_enable_x64))


def _leaf_key(a):
    # shape and dtype straight from the array: the repr of every leaf's type on every call was
    # a sizeable share of a one-frame lift (docs/performance.md)
    if isinstance(a, np.ndarray):
        return a.shape, a.dtype.str
    if isinstance(a, jax.Array):
        return a.shape, a.dtype.str, a.weak_type
    return repr(jax.typeof(a))


def _on_one_device(leaves) -> bool:
    return all(not isinstance(a, jax.Array) or len(a.sharding.device_set) == 1 for a in leaves)


def _write(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".part")
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.replace(tmp, path)          # atomic: a concurrent reader sees all of it or nothing


class Persistent:
    """``jax.jit(fn, static_argnames=...)`` whose traced programs persist across processes.

    The static arguments are ``fn``'s last parameters (passed by position or keyword). Calls
    with the same signature in one process reuse one loaded program (a ``jax.jit`` of its
    ``call``). ``options(statics)`` says whether a call with those static arguments (a dict)
    compiles with :func:`compiler_options` (default: always).
    """

    def __init__(self, fn: Callable, static_argnames: tuple[str, ...] = (),
                 options: Callable[[dict], bool] | None = None):
        self.fn, self.static = fn, tuple(static_argnames)
        self.options = (lambda statics: True) if options is None else options
        self.signature = inspect.signature(fn)
        names = list(self.signature.parameters)
        if self.static and names[-len(self.static):] != list(self.static):
            raise ValueError(f"the static arguments {self.static} must be {fn.__name__}'s last "
                             "parameters")
        self.jitted = {use: Jitted(fn, use, static_argnames=self.static) for use in (True, False)}
        self.name = f"{fn.__module__}.{fn.__qualname__}"
        self.loaded: dict[tuple, Callable] = {}   # per argument key (_leaf_key)
        self.stored: dict[str, bool] = {}   # per signature: loaded or stored (False: plain jit)
        functools.update_wrapper(self, fn)

    def __call__(self, *args, **kwargs):
        bound = self.signature.bind(*args, **kwargs)
        bound.apply_defaults()
        statics = {k: bound.arguments.pop(k) for k in self.static}
        args = tuple(bound.arguments.values())
        folder = _folder()
        leaves, tree = jax.tree.flatten(args)
        if (folder is None or any(isinstance(a, jax.core.Tracer) for a in leaves)
                or not _on_one_device(leaves)):
            return self.jitted[bool(self.options(statics))](*args, **statics)
        key = (tree, tuple(map(_leaf_key, leaves)), repr(sorted(statics.items())),
               jax.config.jax_enable_x64)
        call = self.loaded.get(key)
        if call is None:
            call = self._load(folder, key, _signature(tree, leaves, statics), tree, leaves,
                              statics)
        return call(*leaves)

    def _load(self, folder, key, sig, tree, leaves, statics):
        digest = hashlib.sha256(f"{self.name} {sig} {_source_hash()}".encode()).hexdigest()
        path = folder / f"{digest[:40]}.jaxexport"
        try:
            exp = export.deserialize(bytearray(path.read_bytes()))
        except (OSError, ValueError, ImportError):  # not stored yet, unreadable: trace, store
            try:
                # the arguments go in as flat leaves (their tree is in the key), so only the
                # outputs' types need a serialisation (jax.export.register_*_serialization)
                def flat(*xs):
                    return self.fn(*jax.tree.unflatten(tree, xs), **statics)

                exp = export.export(jax.jit(flat))(*leaves)
                _write(path, exp.serialize())
            except Exception as e:  # noqa: BLE001 - an unexportable program runs as plain jit
                _log.debug("%s not stored (%r): traced in every process", self.name, e)

                jitted = self.jitted[bool(self.options(statics))]

                def call(*xs):
                    return jitted(*jax.tree.unflatten(tree, xs), **statics)

                with _lock:
                    self.loaded[key], self.stored[sig] = call, False
                return call
        options = compiler_options(jax.default_backend()) if self.options(statics) else None
        call = jax.jit(exp.call, compiler_options=options)
        with _lock:
            self.loaded[key], self.stored[sig] = call, True
        return call


def persistent(fn: Callable | None = None, *, static_argnames: tuple[str, ...] = (),
               options: Callable[[dict], bool] | None = None):
    """Decorator form of :class:`Persistent` (``@persistent`` or
    ``@persistent(static_argnames=("n",))``)."""
    if fn is None:
        return functools.partial(persistent, static_argnames=static_argnames, options=options)
    return Persistent(fn, static_argnames, options)
