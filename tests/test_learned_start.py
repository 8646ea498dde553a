"""benchmarks/learned_start.py: a quick run on the real Human3.6M files (skips without
../shared; slow: it learns a K = 16 dictionary) writes finite rows for every start, and the true
camera's row has no camera error."""

from __future__ import annotations

import json

import numpy as np
import pytest

from benchmarks import learned_start as ls


@pytest.mark.slow
def test_quick_run_writes_every_start(shared_dir, tmp_path):
    assert ls.main(["--quick", "--data-root", str(shared_dir / "data"), "--cache", str(tmp_path),
                    "--out", str(tmp_path), "--train-subjects", "S1", "--test-subjects", "S8"]) == 0
    doc = json.loads((tmp_path / "learned_start_quick.json").read_text())
    rows = doc["rows"]
    assert {(r["test"], r["start"]) for r in rows} == {
        (t, s) for t in ("studio cameras", "virtual cameras")
        for s in ("mean shape", "learned", "true camera")}
    for r in rows:
        assert r["frames"] == 12 and np.isfinite(r["pa_mpjpe_mm"]) and r["pa_mpjpe_mm"] > 0
        assert r["mean_iterations"] >= 1
    assert all(r["camera_error_deg"] < 1e-6 for r in rows if r["start"] == "true camera")
    assert doc["start_networks"]["3D-learned (reproduction)"]["subjects"] == ["S1"]
    md = (tmp_path / "learned_start_quick.md").read_text()
    assert "| 3D-learned (reproduction) | studio cameras | learned |" in md
