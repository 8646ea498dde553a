"""benchmarks/side_by_side.py: the report on known runs."""

from __future__ import annotations

from benchmarks import side_by_side as sbs


def test_markdown_has_one_row_per_run_in_order():
    run = {"objective": 0.6042259, "pa_mpjpe_mm": 27.742, "mean_iterations": 34.55}
    doc = {"command": "cmd", "hardware": "2-core x86_64 CPU", "date": "2026-12-21",
           "frames": 10000, "runs": [dict(run, code="baseline 88ae5cb", frames_per_s=650.2),
                                     dict(run, code="this code 9519c21", frames_per_s=819.4)]}
    md = sbs.markdown(doc)
    assert "10,000 frames" in md and "Command: `cmd`" in md
    assert "| 1 | baseline 88ae5cb | 650 | 0.604226 | 27.74 | 34.55 |" in md
    assert "| 1 | this code 9519c21 | 819 |" in md
    assert md.index("baseline 88ae5cb") < md.index("this code 9519c21")
