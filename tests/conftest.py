"""Shared fixtures.

``shared_dir``: the read-only data folder next to the repository (``../shared``), or the path in the
environment variable ``SDM_SHARED``. Tests that need it skip cleanly when it is absent, so the suite
passes on a machine without the (licence-restricted) mocap data.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

# the CLI's persistent XLA cache would otherwise write to ~/.cache during the tests
# (tests/test_cli.py checks it in a temporary folder)
os.environ.setdefault("SDM_JAX_CACHE", "off")


def find_shared() -> Path | None:
    """Return the shared folder if it exists (``$SDM_SHARED`` first, then ``../shared``)."""
    env = os.environ.get("SDM_SHARED")
    candidates = [Path(env)] if env else []
    candidates.append(Path(__file__).resolve().parents[1].parent / "shared")
    for cand in candidates:
        if cand.is_dir():
            return cand
    return None


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    """Path of the shared folder (holding ``data/``); skips the test when it is absent."""
    path = find_shared()
    if path is None:
        pytest.skip("../shared (or $SDM_SHARED) is absent: real-data test skipped")
    return path
