"""benchmarks/gpu.py, the accelerator script, at a small size on this CPU."""

from __future__ import annotations

import json

import pytest

from benchmarks import gpu


def test_frames_tile_the_example_with_jitter():
    x, gt = gpu.frames(250)
    assert x.shape == (250, 2, 15) and gt.shape == (250, 3, 15)
    assert not (x[0] == x[120]).all()            # the same example frame, jittered apart
    assert abs(x[0] - x[120]).max() < 0.1 * x.std()
    assert (gt[0] == gt[120]).all()


# slow: lifts through the console-free API in this process (16 frames, the shipped dictionary)
@pytest.mark.slow
def test_small_run_writes_its_results(tmp_path):
    out = tmp_path / "gpu.json"
    assert gpu.main(["--sizes", "16", "--out", str(out)]) == 0
    doc = json.loads(out.read_text())
    (row,) = doc["results"]
    assert row["frames"] == 16 and row["frames_per_s"] > 0 and row["compile_s"] > 0
    assert 5.0 < row["pa_mpjpe_mm"] < 60.0      # the example's training-like walking frames
    assert "| 16 |" in out.with_suffix(".md").read_text()
    assert doc["hardware"].endswith("host") and "cpu" in doc["hardware"]
