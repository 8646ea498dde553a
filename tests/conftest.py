"""Shared fixtures and the test session's XLA set-up.

``shared_dir``: the read-only data folder next to the repository (``../shared``), or the path in the
environment variable ``SDM_SHARED``. Tests that need it skip cleanly when it is absent, so the suite
passes on a machine without the (licence-restricted) mocap data.

Compiled programs: most of the suite's time is XLA compiling (seconds per program; every new
shape, dtype or static argument is a new program). The session therefore uses JAX's persistent
compilation cache, in pytest's cache folder (``.pytest_cache/d/xla``; ``$SDM_TEST_XLA_CACHE``
to put it elsewhere, ``SDM_TEST_XLA_CACHE=off`` to run without it). Within one run it lets the
pytest-xdist workers, and separate ``jax.jit`` objects that build the same program, load a
program compiled once; across runs (``python -m pytest`` then ``python -m pytest -m slow``, or
the next local run) it skips compiling altogether. Entries are keyed by the program, the compile
options and the JAX version, so a stale entry is never used.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import pytest

# the CLI's persistent XLA cache would otherwise write to ~/.cache during the tests
# (tests/test_cli.py checks it in a temporary folder)
os.environ.setdefault("SDM_JAX_CACHE", "off")

# programs that compile faster than this are not worth a file (writing one costs milliseconds)
_CACHE_MIN_COMPILE_S = 0.2


def _xla_cache_dir(config) -> Path | None:
    where = os.environ.get("SDM_TEST_XLA_CACHE", "")
    if where.lower() in ("off", "0", "none"):
        return None
    if where:
        return Path(where)
    # the same folder for every xdist worker of a run; it survives between runs
    if getattr(config, "cache", None) is not None:
        return Path(config.cache.mkdir("xla"))
    return Path(tempfile.gettempdir()) / f"sdm_jax-pytest-xla-{os.getuid()}"


def pytest_configure(config):
    import jax

    if jax.config.jax_compilation_cache_dir:  # configured by the caller: left as it is
        return
    path = _xla_cache_dir(config)
    if path is None:
        return
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError:
        return  # read-only checkout: compile everything
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", _CACHE_MIN_COMPILE_S)
    # the console-script tests (tests/cli/conftest.py) hand it to their `sdm` subprocesses
    os.environ.setdefault("SDM_JAX_TEST_CACHE", str(path))


def find_shared() -> Path | None:
    """Return the shared folder if it exists (``$SDM_SHARED`` first, then ``../shared``)."""
    env = os.environ.get("SDM_SHARED")
    candidates = [Path(env)] if env else []
    candidates.append(Path(__file__).resolve().parents[1].parent / "shared")
    for cand in candidates:
        if cand.is_dir():
            return cand
    return None


@pytest.fixture
def no_xla_cache():
    """The test runs with JAX's persistent compilation cache unset (restored afterwards), for
    tests of code that configures it."""
    import jax

    saved = jax.config.jax_compilation_cache_dir
    jax.config.update("jax_compilation_cache_dir", None)
    yield
    jax.config.update("jax_compilation_cache_dir", saved)


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    """Path of the shared folder (holding ``data/``); skips the test when it is absent."""
    path = find_shared()
    if path is None:
        pytest.skip("../shared (or $SDM_SHARED) is absent: real-data test skipped")
    return path
