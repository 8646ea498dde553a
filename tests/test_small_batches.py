"""benchmarks/small_batches.py: the report on known results, the best-round rule, a quick run."""

from __future__ import annotations

import json

import pytest

from benchmarks import small_batches as sb

ROUND_A = {"off 1": [6.3, 7.6], "on 1": [15.6, 23.8], "off 2": [12.1, 17.2], "on 2": [43.7, 59.9]}
ROUND_B = {"off 1": [7.0, 7.2], "on 1": [14.9, 30.1], "off 2": [12.5, 13.0], "on 2": [40.0, 41.0]}


def test_best_takes_each_cells_round_with_the_lower_median():
    assert sb.best([ROUND_A, ROUND_B]) == {"off 1": [6.3, 7.6], "on 1": [14.9, 30.1],
                                           "off 2": [12.1, 17.2], "on 2": [40.0, 41.0]}


def test_markdown_alone_and_beside_a_baseline():
    doc = {"command": "cmd", "hardware": "2-core x86_64 CPU", "date": "2026-12-24",
           "input": "the example", "dictionary": "the shipped one", "sizes": [1, 2],
           "repeats": 20, "rounds": 2, "results": ROUND_A}
    md = sb.markdown(doc)
    assert "| frames | flip average off | on |" in md
    assert "| 1 | 6.3 / 7.6 | 15.6 / 23.8 |" in md and "the better of 2 rounds" in md
    md = sb.markdown(dict(doc, baseline={"code": "commit c8eedcf", "results": ROUND_B}))
    assert "| frames | off, baseline (commit c8eedcf) | off, this code | on, baseline |" in md
    assert "| 2 | 12.5 / 13.0 | 12.1 / 17.2 | 40.0 / 41.0 | 43.7 / 59.9 |" in md


def test_data_needs_a_dictionary(tmp_path):
    with pytest.raises(SystemExit):
        sb.main(["--data", str(tmp_path / "x.npz"), "--out", str(tmp_path / "r.json")])


@pytest.mark.slow
def test_quick_run_on_the_shipped_dictionary(tmp_path):
    out = tmp_path / "r.json"
    assert sb.main(["--sizes", "1", "2", "--repeats", "2", "--rounds", "1",
                    "--out", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert set(doc["results"]) == {"off 1", "off 2", "on 1", "on 2"}
    assert all(0 < med <= p90 < 60_000 for med, p90 in doc["results"].values())
    assert "| 2 |" in out.with_suffix(".md").read_text()
