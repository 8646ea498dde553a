"""benchmarks/compile_census.py: the summary of recorded compile events."""

import json

from benchmarks.compile_census import main, summarise


def test_summary_adds_up_per_file_function_and_test(tmp_path, capsys):
    events = [
        {"event": "compile", "fun": "jit(_sdm_block)", "seconds": 9.0, "test": "tests/a.py::t1"},
        {"event": "compile", "fun": "jit(_sdm_block)", "seconds": 0.5, "test": "tests/a.py::t1"},
        {"event": "trace", "fun": "jit(_sdm_block)", "seconds": 2.0, "test": "tests/a.py::t1"},
        {"event": "test", "seconds": 12.0, "test": "tests/a.py::t1"},
        {"event": "compile", "fun": "jit(step)", "seconds": 4.0, "test": "tests/b.py::t2"},
        {"event": "test", "seconds": 5.0, "test": "tests/b.py::t2"},
    ]
    for w, part in (("gw0", events[:4]), ("gw1", events[4:])):
        (tmp_path / f"census_{w}_1.jsonl").write_text("".join(json.dumps(e) + "\n" for e in part))
    text = summarise(tmp_path)
    assert "| tests/a.py | 1 | 10 | 2 | 12 |" in text          # 0.5 s is not counted as a program
    assert "| tests/b.py | 1 | 4 | 0 | 5 |" in text
    assert "all: compile 14 s, trace+lower 2 s, tests 17 s" in text
    assert "| jit(_sdm_block) | 1 | 9 |" in text and "| tests/a.py::t1 | 9 |" in text
    assert main([str(tmp_path)]) == 0 and "jit(step)" in capsys.readouterr().out
