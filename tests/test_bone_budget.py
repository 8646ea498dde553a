"""benchmarks/bone_budget.py and ``LiftOptions.bone_iterations``."""

from __future__ import annotations

import json

import numpy as np
import pytest

from benchmarks import bone_budget
from benchmarks.cold_start import EXAMPLE
from sdm_jax import Dictionary, lift
from sdm_jax.solvers import bones


def _frames():
    with np.load(EXAMPLE) as f:
        return f["x2d"][:6].astype(np.float32)


def test_a_zero_bone_budget_is_refused_before_anything_runs():
    with pytest.raises(ValueError, match="bone_iterations"):
        lift(_frames(), Dictionary.default("sdm"), bone_prior="sequence", bone_iterations=0)


# slow: two refinement programs compile (about 20 s)
@pytest.mark.slow
def test_bone_iterations_is_the_refinements_budget():
    d, x = Dictionary.default("sdm"), _frames()
    kw = {"bone_prior": "sequence", "flip_average": False, "depth_order": False}
    default = lift(x, d, **kw)
    same = lift(x, d, bone_iterations=bones.ITERATIONS, **kw)
    np.testing.assert_array_equal(default.pose3d, same.pose3d)
    short = lift(x, d, bone_iterations=2, **kw)
    # the objective the refinement lowers: a budget of 2 stops higher on these frames
    assert np.mean(short.objective) > np.mean(default.objective)
    assert not np.allclose(short.pose3d, default.pose3d, atol=1e-4)


def test_markdown_reads_the_rows():
    doc = {"command": "c", "hardware": "h", "date": "d", "frames": 10, "setting": "s",
           "rows": [{"options": {"bone_prior": None}, "action_average_mm": 50.0,
                     "frame_mean_mm": 49.0, "lift_s": 1.0, "one_frame_ms": 8.0},
                    {"options": {"bone_prior": "auto", "bone_iterations": 50},
                     "action_average_mm": 42.1, "frame_mean_mm": 41.5, "lift_s": 2.0,
                     "one_frame_ms": 12.5}]}
    md = bone_budget.markdown(doc)
    assert "| None | - | 50.00 (49.00) | 1.0 | 8.0 |" in md
    assert "| auto | 50 | 42.10 (41.50) | 2.0 | 12.5 |" in md


def test_best_of_keeps_each_settings_lowest_times():
    a = [{"options": {"k": 1}, "action_average_mm": 40.0, "lift_s": 3.0, "one_frame_ms": 9.0},
         {"options": {"k": 2}, "action_average_mm": 41.0, "lift_s": 1.0, "one_frame_ms": 5.0}]
    b = [dict(a[0], lift_s=2.0, one_frame_ms=11.0), dict(a[1], lift_s=4.0, one_frame_ms=4.0)]
    rows = bone_budget.best_of([a, b])
    assert [(r["lift_s"], r["one_frame_ms"]) for r in rows] == [(2.0, 9.0), (1.0, 4.0)]
    assert rows[0]["action_average_mm"] == 40.0 and a[0]["lift_s"] == 3.0


def test_refuses_a_zero_budget():
    with pytest.raises(SystemExit):
        bone_budget.main(["--dictionary", "x.npz", "--data", "y.npz", "--iterations", "0"])


@pytest.mark.slow
def test_quick_run_on_cmu(shared_dir, tmp_path):
    data = shared_dir / "data" / "cmu" / "positions_3d.npz"
    if not data.is_file():
        pytest.skip("cmu/positions_3d.npz missing in the shared folder")
    path = Dictionary.default("sdm").save(tmp_path / "shipped.npz")
    out = tmp_path / "bb.json"
    assert bone_budget.main(["--dictionary", str(path), "--protocol", "cmu", "--data",
                             str(data), "--subjects", "train", "--frames", "12",
                             "--iterations", "2", "50", "--bone-prior", "sequence",
                             "--repeats", "2", "--rounds", "1", "--out", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert [r["options"].get("bone_iterations") for r in doc["rows"]] == [None, 2, 50]
    for r in doc["rows"]:
        assert np.isfinite(r["action_average_mm"]) and r["one_frame_ms"] > 0
    assert "| sequence | 50 |" in out.with_suffix(".md").read_text()
