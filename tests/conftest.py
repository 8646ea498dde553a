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

The default selection (``-m 'not slow'``) compiles at XLA's optimisation level 0 (below);
``SDM_TEST_XLA_OPT=default`` runs it at the default level.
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


# The default selection's inputs are tiny, so its time is compiling, and LLVM's optimisation is
# most of that (docs/development.md, "Test-suite wall time", has the timings). The slow step
# (real data, notebooks: long runs) and every user keep XLA's default level. The same HLO, the
# same semantics; a test that passes at one level only is a test at its tolerance's edge.
_DEFAULT_SELECTION_XLA_FLAGS = "--xla_backend_optimization_level=0"


def _fast_compiles(config) -> None:
    if os.environ.get("SDM_TEST_XLA_OPT", "").lower() == "default":
        return
    if (getattr(config.option, "markexpr", "") or "").strip() != "not slow":
        return
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_backend_optimization_level" not in flags:
        # before jax starts a backend; xdist workers and `sdm` subprocesses inherit it
        os.environ["XLA_FLAGS"] = f"{flags} {_DEFAULT_SELECTION_XLA_FLAGS}".strip()


def pytest_configure(config):
    _fast_compiles(config)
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


# Test files that run the same solver programs (tests/test_lift.py's problem size: K = 16,
# Kv = 8, P = 10, float64, batch bucket 16). pytest-xdist hands each test file to one worker
# (``--dist loadgroup`` with a group per file, set below); these files form one group, so they
# run one after another on one worker and the later ones load what the first compiled, where
# two workers would compile the same programs at the same time (8-15 s each).
_SHARED_PROGRAMS = {"tests/test_lift.py", "tests/test_engine.py",
                    "tests/test_solvers_alternating.py"}


# Seconds of the slow tests that take longest, as one fresh-clone `.ci/run` measured them
# (2 cores, 2026-12-23; only their order matters). `-m slow --dist worksteal` gives each worker
# a contiguous share of the list and lets an idle worker take the tail of another's, so a long
# test near the end leaves one worker running alone: each share starts with its longest tests
# (longest first, dealt out in turn) and ends with short ones.
_SLOW_SECONDS = {
    "tests/test_notebooks.py::test_notebook_runs[differentiable_layer]": 211,
    "tests/test_reproduce.py::test_quick_reproduction_on_cmu_writes_complete_results": 143,
    "tests/test_notebooks.py::test_notebook_runs[hyperparameters]": 128,
    "tests/test_implicit.py::test_fd_h36m_frames": 125,
    "tests/test_implicit.py::test_unrolled_converges_to_implicit": 119,
    "tests/test_h36m_finetune.py::test_quick_run_writes_finite_results": 108,
    "tests/cli/test_finetune.py::test_a_short_run_writes_a_dictionary_recording_alpha_beta": 98,
    "tests/test_implicit.py::test_fd_random_sdm": 97,
    "tests/cli/test_tune.py::test_a_short_run_records_the_tuned_alpha_beta": 82,
    "tests/test_implicit.py::test_vmap_matches_single_frames_and_lift": 80,
    "tests/test_sharding.py::test_two_devices_equal_one": 74,
    "tests/test_implicit.py::test_fd_random_sr_with_weights": 64,
    "tests/test_lift_sequence.py::test_quick_temporal_benchmark": 62,
    "tests/test_tune.py::test_gradient_tuning_improves_on_a_poor_start": 61,
    "tests/test_sharding.py::test_two_processes_joined_by_jax_distributed_equal_one": 55,
    "tests/test_nn.py::test_one_step_reaches_every_parameter": 45,
    "tests/test_tune.py::test_recorded_gradient_matches_finite_differences_of_recorded_losses": 39,
}


def _workers(config) -> int:
    n = getattr(config.option, "numprocesses", None)
    if n in (None, 0):
        return 1
    if n in ("auto", "logical"):
        n = os.cpu_count() or 1
    return max(1, min(int(n), getattr(config.option, "maxprocesses", None) or int(n)))


@pytest.hookimpl(trylast=True)   # after `-m` has deselected
def pytest_collection_modifyitems(config, items):
    for item in items:
        path = item.nodeid.split("::")[0]
        group = "lift-programs" if path in _SHARED_PROGRAMS else path
        item.add_marker(pytest.mark.xdist_group(group))
    if getattr(config.option, "dist", "no") == "worksteal":
        n = _workers(config)
        ranked = sorted(items, key=lambda it: -_SLOW_SECONDS.get(it.nodeid, 0))
        items[:] = [it for k in range(n) for it in ranked[k::n]]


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
