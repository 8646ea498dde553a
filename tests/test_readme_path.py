"""benchmarks/readme_path.py runs the README's Human3.6M commands as printed there: the block and
the script cannot drift apart, and the script refuses what it cannot run."""

from __future__ import annotations

import os
import shlex
from pathlib import Path

import pytest

from benchmarks import readme_path

REPO = Path(__file__).resolve().parents[1]


def _readme_block() -> list[list[str]]:
    text = (REPO / "README.md").read_text()
    start = text.index("Learn, fine-tune and evaluate on Human3.6M")
    opening = text.index("```bash\n", start) + len("```bash\n")
    body = text[opening:text.index("\n```", opening)]
    body = body.replace("\\\n", " ")
    lines = [ln for ln in body.splitlines() if ln.strip()]
    assert lines[0] == "H=../shared/data/h36m", lines[0]
    return [shlex.split(ln) for ln in lines[1:]]


def test_the_script_runs_the_readme_block_verbatim():
    assert readme_path.readme_commands("$H") == _readme_block()


def test_dry_run_prints_every_command(capsys):
    assert readme_path.main(["--dry-run", "--data-root", "/data", "--frames", "50"]) == 0
    printed = capsys.readouterr().out.splitlines()
    n = len(readme_path.INITS) * len(readme_path.PRIORS) * len(readme_path.SWITCHES)
    assert len(printed) == 4 + n
    assert printed[0].startswith("sdm learn --protocol h36m --data /data/h36m/positions_3d_10hz")
    assert sum("--max-frames 50" in ln and "--subjects S9" in ln for ln in printed) == n
    assert {shlex.split(ln)[-1] for ln in printed[4:]} == {
        f"s9_{i}_{p}_{j}_{f}.json" for i in readme_path.INITS for p in readme_path.PRIORS
        for j, f in readme_path.SWITCHES}


def test_refuses_a_data_root_without_human36m(tmp_path):
    with pytest.raises(SystemExit, match="positions_3d_10hz.npz not found"):
        readme_path.main(["--data-root", str(tmp_path), "--work", str(tmp_path / "w")])


def test_reuses_outputs_until_a_step_runs_again(tmp_path, monkeypatch):
    """A stand-in ``sdm`` on PATH records its calls and writes its last argument."""
    bin_dir, work = tmp_path / "bin", tmp_path / "work"
    bin_dir.mkdir()
    work.mkdir()
    fake = bin_dir / "sdm"
    fake.write_text("#!/bin/sh\necho \"$@\" >> calls.txt\necho x > \"$(eval echo \\${$#})\"\n")
    fake.chmod(0o755)
    monkeypatch.setenv("PATH", f"{bin_dir}:{os.environ['PATH']}")
    commands = readme_path.readme_commands("/h") + [c for _, c in
                                                    readme_path.variant_commands("/h", 5)]
    calls = work / "calls.txt"

    def ran():
        lines = calls.read_text().splitlines() if calls.is_file() else []
        calls.unlink(missing_ok=True)
        return [shlex.split(ln)[-1] for ln in lines]

    walls = readme_path.run_all(commands, work)
    assert ran() == [c[-1] for c in commands] and all(w is not None for w in walls)
    assert readme_path.run_all(commands, work) == walls and ran() == []   # all reused, timed
    (work / "h36m_ft_s.npz").unlink()
    readme_path.run_all(commands, work)
    assert ran() == [c[-1] for c in commands[2:]]   # learn-start and everything after it
