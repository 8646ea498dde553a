"""The ``sdm`` parser: every subcommand registered with a handler and a working --help."""

from __future__ import annotations

import re
import sys
import types

import numpy as np
import pytest

from sdm_jax import cli
from sdm_jax.cli import COMMANDS, build_parser, main, subcommands

README_COMMANDS = ("demo", "lift", "show", "eval", "learn", "learn-start", "finetune", "tune")


def test_every_command_is_installed():
    assert set(README_COMMANDS) <= set(COMMANDS)
    assert sorted(subcommands()) == sorted(COMMANDS)


@pytest.mark.parametrize("name", COMMANDS)
def test_every_subcommand_has_a_handler_and_help(name, capsys):
    parsers = subcommands()      # raises when any subcommand lacks a handler
    assert name in parsers, f"sdm {name} is not installed"
    assert callable(parsers[name].get_default("func")), f"sdm {name} has no handler"
    with pytest.raises(SystemExit) as exc:
        build_parser().parse_args([name, "--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith(f"usage: sdm {name}") and "--help" in out


def test_a_subparser_without_handler_is_refused(monkeypatch):
    def register(sub):
        return sub.add_parser("broken")   # forgets set_defaults(func=run)

    monkeypatch.setitem(sys.modules, "sdm_jax.cli.broken",
                        types.SimpleNamespace(register=register))
    monkeypatch.setattr(cli, "COMMANDS", (*COMMANDS, "broken"))
    with pytest.raises(RuntimeError, match=r"\['broken'\] registered without a handler"):
        build_parser()


def test_a_missing_command_module_is_skipped_but_a_broken_one_raises(monkeypatch):
    monkeypatch.setattr(cli, "COMMANDS", ("demo", "no_such_command"))
    assert sorted(subcommands(build_parser())) == ["demo"]

    def broken(name, *a, **k):
        raise ModuleNotFoundError("No module named 'somedependency'", name="somedependency")

    monkeypatch.setattr(cli.importlib, "import_module", broken)
    with pytest.raises(ModuleNotFoundError, match="somedependency"):
        build_parser()


def test_help_shows_the_effective_defaults(capsys):
    from sdm_jax.cli._common import shipped_hyperparameters
    from sdm_jax.dictionary import DEFAULT_ALPHA, DEFAULT_INIT

    sa, sb = shipped_hyperparameters("sdm")
    for name in ("demo", "lift", "eval"):
        with pytest.raises(SystemExit):
            build_parser().parse_args([name, "--help"])
        text = " ".join(capsys.readouterr().out.split())
        assert f"recorded alpha: {sa:g} (sdm)" in text or f"record {sa:g} (sdm)" in text
        assert f"default: {DEFAULT_INIT}" in text
        if name != "demo":
            assert f"the dictionary's recorded alpha, else {DEFAULT_ALPHA:g}" in text
    args = build_parser().parse_args(["lift", "x.json"])
    assert args.alpha is None and args.beta is None and args.init == DEFAULT_INIT
    assert sb > 0


def test_top_level_help_through_the_console_script(sdm):
    out = sdm("--help").stdout
    for name in README_COMMANDS:   # a long name has its help on the next line
        assert re.search(rf"^    {re.escape(name)}\s", out, re.MULTILINE), name


def _readme_synopsis() -> dict[str, set[str]]:
    """``{subcommand: flags}`` of the README's "Command line" block."""
    from pathlib import Path

    text = (Path(__file__).resolve().parents[2] / "README.md").read_text()
    block = text.split("## Command line", 1)[1].split("```", 2)[1]
    out, name = {}, None
    for line in block.splitlines():
        m = re.match(r"sdm ([a-z-]+)", line)
        if m:
            name = m.group(1)
        if name is not None:
            out.setdefault(name, set()).update(re.findall(r"(?<![\w-])--[a-z][a-z0-9-]*", line))
    return out


def test_every_flag_of_the_readme_synopsis_exists():
    """Each ``--flag`` the README's synopsis lists is an option of that subcommand."""
    synopsis, parsers = _readme_synopsis(), subcommands()
    assert set(synopsis) == set(README_COMMANDS)
    for name, flags in synopsis.items():
        known = set(parsers[name]._option_string_actions)
        assert flags and flags <= known, (name, sorted(flags - known))
    assert {"--mirror", "--no-mirror"} <= synopsis["learn"] and \
        "--flip-average" in synopsis["eval"]


def test_errors_are_reported_not_raised(tmp_path, capsys):
    bad = tmp_path / "x.npy"
    np.save(bad, np.full((3, 15, 2), np.nan))
    assert main(["lift", str(bad), "--out", str(tmp_path / "o.npz")]) == 2
    err = capsys.readouterr().err
    assert "sdm lift: error:" in err and "no frame can be lifted" in err
    assert not (tmp_path / "o.npz").exists()


def test_compilation_cache_goes_where_asked(tmp_path, monkeypatch, no_xla_cache):
    import jax

    from sdm_jax.cli import _compilation_cache

    assert not jax.config.jax_compilation_cache_dir
    monkeypatch.setenv("SDM_JAX_CACHE", "off")
    _compilation_cache()
    assert not jax.config.jax_compilation_cache_dir
    monkeypatch.setenv("SDM_JAX_CACHE", str(tmp_path / "xla"))
    before = jax.config.jax_persistent_cache_min_compile_time_secs
    try:
        _compilation_cache()
        assert jax.config.jax_compilation_cache_dir == str(tmp_path / "xla")
        assert (tmp_path / "xla").is_dir()
        assert jax.config.jax_persistent_cache_min_compile_time_secs == 0.0
    finally:
        jax.config.update("jax_compilation_cache_dir", None)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", before)
