"""Stored programs: traced once, loaded by later processes (here: fresh wrappers) untraced."""

from __future__ import annotations

import importlib.resources
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sdm_jax import programs


class Pair(NamedTuple):   # an output type without a registered serialisation
    a: jax.Array
    b: jax.Array


@pytest.fixture
def cache_dir(tmp_path):
    saved = jax.config.jax_compilation_cache_dir
    jax.config.update("jax_compilation_cache_dir", str(tmp_path))
    yield tmp_path / "sdm_jax_exports"
    jax.config.update("jax_compilation_cache_dir", saved)


def _counted():
    traces = []

    def f(x, y, n, flip):
        traces.append(1)         # runs only while JAX traces f
        out = x * n + y.sum()
        return -out if flip else out

    return f, traces


def test_a_new_wrapper_loads_the_stored_program_without_tracing(cache_dir):
    f, traces = _counted()
    x, y = np.arange(4.0, dtype=np.float32), np.ones((2, 3), np.float32)
    first = programs.Persistent(f, static_argnames=("n", "flip"))
    a = first(x, y, 3, flip=True)                      # statics by position or keyword
    assert len(traces) == 1 and len(list(cache_dir.glob("*.jaxexport"))) == 1
    again = programs.Persistent(f, static_argnames=("n", "flip"))   # as a new process would
    b = again(x, y, n=3, flip=True)
    assert len(traces) == 1                            # loaded, not traced
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(b, -(x * 3 + 6.0))
    again(x, y, 2, False)                              # another static value: another program
    again(x[:2], y, 2, False)                          # another shape: another program
    assert len(traces) == 3 and len(list(cache_dir.glob("*.jaxexport"))) == 3


def test_a_loaded_program_is_found_by_shape_and_dtype(cache_dir):
    """Within a process a loaded program is looked up by its arguments' shapes and dtypes: new
    values reuse it, another dtype of the same shape is another program, and a device array
    of a stored signature loads that program from disk instead of tracing it."""
    f, traces = _counted()
    p = programs.Persistent(f, ("n", "flip"))
    x, y = np.arange(4.0, dtype=np.float32), np.ones((2, 3), np.float32)
    p(x, y, 2, False)
    np.testing.assert_array_equal(p(x + 1, y, 2, False), 2 * (x + 1) + 6)
    assert len(traces) == 1
    out = p(np.arange(4, dtype=np.int32), y, 2, False)
    assert len(traces) == 2 and out.dtype == np.float32
    np.testing.assert_array_equal(p(jnp.asarray(x), y, 2, False), 2 * x + 6)
    assert len(traces) == 2 and len(list(cache_dir.glob("*.jaxexport"))) == 2


def test_compiler_options_an_xla_does_not_know_are_dropped(monkeypatch):
    """The CPU's options are accepted by this XLA; an option it does not know gives ``None``
    (XLA's defaults) instead of failing every program; a backend without options gives
    ``None``. (``__wrapped__``: the function behind its per-backend cache.)"""
    assert programs.compiler_options.__wrapped__("cpu") == {"xla_cpu_use_fusion_emitters": False}
    monkeypatch.setitem(programs._BACKEND_OPTIONS, "cpu", {"xla_cpu_no_such_option": True})
    assert programs.compiler_options.__wrapped__("cpu") is None
    assert programs.compiler_options.__wrapped__("tpu") is None


def test_jitted_takes_the_options_at_top_level_and_none_under_a_trace():
    """``programs.jit`` compiles with the backend's options when called directly and is a plain
    nested ``jit`` under ``grad`` or ``vmap`` (JAX refuses options on a nested jit); without
    options (``options=False``) it never asks for them."""
    f = programs.jit(lambda x, n: jnp.sin(x) * n, static_argnames=("n",))
    x = jnp.linspace(0.0, 1.0, 5)
    np.testing.assert_allclose(f(x, 2), 2 * np.sin(np.linspace(0.0, 1.0, 5)), rtol=1e-6)
    np.testing.assert_allclose(jax.grad(lambda x: f(x, 2).sum())(x), 2 * np.cos(x), rtol=1e-6)
    np.testing.assert_allclose(jax.vmap(lambda x: f(x, 3))(x), 3 * np.sin(x), rtol=1e-6)
    assert set(f.by_backend) == {jax.default_backend(), None}
    plain = programs.Jitted(lambda x: x + 1, options=False)
    plain(x)
    assert set(plain.by_backend) == {None}


def test_a_changed_package_source_is_a_different_program(cache_dir, monkeypatch):
    f, traces = _counted()
    x, y = np.arange(4.0, dtype=np.float32), np.ones((2, 3), np.float32)
    programs.Persistent(f, ("n", "flip"))(x, y, 3, False)
    monkeypatch.setattr(programs, "_source_hash", lambda: "edited")
    programs.Persistent(f, ("n", "flip"))(x, y, 3, False)
    assert len(traces) == 2 and len(list(cache_dir.glob("*.jaxexport"))) == 2


def test_without_a_cache_or_under_a_trace_it_is_plain_jit(cache_dir):
    f, _ = _counted()
    p = programs.Persistent(f, ("n", "flip"))
    x, y = jnp.arange(3.0), jnp.ones(2)
    g = jax.grad(lambda x: p(x, y, 2, False).sum())(x)
    np.testing.assert_array_equal(g, 2.0 * np.ones(3))
    assert not cache_dir.exists()
    jax.config.update("jax_compilation_cache_dir", None)
    np.testing.assert_array_equal(p(x, y, 2, False), 2 * np.arange(3.0) + 2)
    assert not cache_dir.exists()


def test_an_unstorable_program_still_runs(cache_dir):
    p = programs.Persistent(lambda x: Pair(x + 1, x * 2))
    out = p(np.ones(3, np.float32))
    assert isinstance(out, Pair) and list(p.stored.values()) == [False]
    np.testing.assert_array_equal(out.b, 2 * np.ones(3))
    assert not list(cache_dir.glob("*.jaxexport"))


def test_static_arguments_must_come_last():
    with pytest.raises(ValueError, match="last"):
        programs.Persistent(lambda n, x: x * n, static_argnames=("n",))


def test_lifts_programs_are_stored():
    """lift's block, start camera and result programs all export (their output types are
    registered), so a repeated ``sdm lift`` traces none of them. Under the suite's persistent
    cache (tests/conftest.py), on the 16-frame shipped-dictionary programs other tests run; the
    shipped dictionary's default start is its network's (``_learned_cameras``)."""
    from sdm_jax import Dictionary, lift

    if not jax.config.jax_compilation_cache_dir:
        pytest.skip("no persistent compilation cache configured (SDM_TEST_XLA_CACHE=off)")
    lift_module = importlib.import_module("sdm_jax.lift")
    with np.load(importlib.resources.files("sdm_jax") / "assets" / "example_cmu_walking.npz") as z:
        x2d = z["x2d"][:16]
    lift(x2d, Dictionary.default("sdm"))
    for fn in (lift_module._sdm_block, lift_module._learned_cameras, lift_module._finish):
        assert isinstance(fn, programs.Persistent)
        assert fn.stored and all(fn.stored.values()), fn.name
