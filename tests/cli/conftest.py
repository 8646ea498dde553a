"""Fixtures of the console-script tests: the installed ``sdm``, run as a user would run it.

Every subprocess shares one persistent XLA cache (a temporary folder of the session, or
``$SDM_JAX_TEST_CACHE`` to keep it between sessions), so a program compiled by one command is
loaded, not recompiled, by the next. Inputs are small and use at most 32 frames, the size class
(``sdm_jax.engine.bucket``) the demo's 16 frames fall in, so all lifts share their programs.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
from importlib import resources

import numpy as np
import pytest

TIMEOUT_S = 1200    # one command, cold compilation on a loaded machine included (a real
#                    finetune or tune run took 320-380 s at load 13 on 2 cores)
FRAMES = 16         # frames lifted by every test (the demo's --frames too)


@pytest.fixture(scope="session")
def sdm_exe() -> str:
    exe = shutil.which("sdm")
    if exe is None:
        pytest.fail("the 'sdm' console script is not on PATH: pip install -e '.[test]'")
    return exe


@pytest.fixture(scope="session")
def cli_env(tmp_path_factory) -> dict:
    cache = os.environ.get("SDM_JAX_TEST_CACHE") or str(tmp_path_factory.mktemp("xla"))
    env = dict(os.environ, SDM_JAX_CACHE=cache, MPLBACKEND="Agg")
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    return env


@pytest.fixture(scope="session")
def sdm(sdm_exe, cli_env):
    """``sdm(*args, expect=0)`` runs the installed script; returns the CompletedProcess and
    fails with its output unless the exit status is ``expect``."""

    def run(*args, expect: int = 0, cwd=None):
        argv = [sdm_exe, *map(str, args)]
        proc = subprocess.run(argv, env=cli_env, capture_output=True, text=True,
                              timeout=TIMEOUT_S, cwd=cwd, check=False)
        if proc.returncode != expect:
            pytest.fail(f"{' '.join(argv)} exited {proc.returncode} (expected {expect})\n"
                        f"stdout:\n{proc.stdout[-3000:]}\nstderr:\n{proc.stderr[-3000:]}")
        return proc

    return run


def number_after(label: str, text: str) -> float:
    """The number printed right after ``label`` (for example ``"PA-MPJPE"``)."""
    m = re.search(re.escape(label) + r"\s*[=:]?\s*(-?[0-9.]+(?:e-?[0-9]+)?)", text)
    assert m is not None, f"no number after {label!r} in:\n{text}"
    return float(m.group(1))


@pytest.fixture(scope="session")
def example():
    """``(x2d (F, 2, 15) pixels, ground truth (F, 3, 15) mm)``: the first FRAMES frames of the
    shipped example sequence."""
    ref = resources.files("sdm_jax") / "assets" / "example_cmu_walking.npz"
    with resources.as_file(ref) as p, np.load(p) as f:
        return (f["x2d"][:FRAMES].astype(np.float64),
                f["pose3d_camera_m"][:FRAMES].astype(np.float64) * 1000.0)
