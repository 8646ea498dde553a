"""benchmarks/init_compare.py: the report on a known result."""

from __future__ import annotations

from benchmarks import init_compare as ic


def test_markdown_has_one_row_per_dataset_and_start():
    rows = {name: {"pa_mpjpe_mm": 40.0 + i, "pa_mpjpe_action_mm": 41.0 + i,
                   "n_mpjpe_action_mm": 60.0 + i, "mean_iterations": 15.0 + i, "wall_s": 1.5}
            for i, (name, _, _) in enumerate(ic.INITS)}
    res = {"protocols": {"cmu": {"frames": 7, "rows": rows},
                         "h36m_finetuned": {"frames": 5, "rows": rows}}}
    md = ic.markdown(res, "cmd")
    assert "Command: `cmd`" in md
    assert "| CMU (7) | identity | 40.0 / 41.0 | 60.0 | 15.0 | 1.5 s |" in md
    assert "| Human3.6M S9, fine-tuned dictionary (5) | mean | 41.0 / 42.0 | 61.0 | 16.0 |" in md
    assert md.count("\n|") == 2 + 2 * len(ic.INITS)
