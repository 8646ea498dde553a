"""benchmarks/cold_start.py: the report on known results, with and without a baseline."""

from __future__ import annotations

from benchmarks import cold_start as cs

RESULT = {"import_s": 1.91, "first_lift_s": 17.26, "repeat_lift_s": 4.34, "output_frames": 100,
          "one_frame_ms_median": 24.94, "one_frame_ms_p90": 30.3, "repeats": 50}


def test_markdown_alone_and_beside_a_baseline():
    doc = {"command": "cmd", "hardware": "2-core x86_64 CPU", "date": "2026-12-21",
           "results": RESULT}
    md = cs.markdown(doc)
    assert "| first `sdm lift` (100 frames, empty XLA cache) | 17.3 s |" in md
    assert "| 24.9 / 30.3 ms |" in md and "| what | time |" in md
    base = dict(RESULT, repeat_lift_s=7.5, one_frame_ms_median=61.2, one_frame_ms_p90=79.5)
    md = cs.markdown(dict(doc, baseline={"code": "commit 88ae5cb", "results": base}))
    assert "| what | baseline (commit 88ae5cb) | this code |" in md
    assert "| the same command again (programs from the cache) | 7.5 s | 4.3 s |" in md
    assert "| 61.2 / 79.5 ms | 24.9 / 30.3 ms |" in md
