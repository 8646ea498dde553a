import numpy as np

from sdm_jax.cli import build_parser, main


def test_demo_runs_and_writes_picture(tmp_path, capsys):
    out = tmp_path / "demo.png"
    assert main(["demo", "--frames", "6", "--init", "identity", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "PA-MPJPE" in text and "mm" in text
    assert out.stat().st_size > 10_000


def test_subcommands_listed():
    helptext = build_parser().format_help()
    for cmd in ("demo", "lift", "show", "learn"):
        assert cmd in helptext


def test_errors_are_reported_not_raised(tmp_path, capsys):
    bad = tmp_path / "x.npy"
    np.save(bad, np.full((3, 15, 2), np.nan))
    assert main(["lift", str(bad), "--out", str(tmp_path / "o.npz")]) != 0
    assert "error" in capsys.readouterr().err.lower()


def test_cli_compilation_cache_goes_where_asked(tmp_path, monkeypatch):
    import jax

    from sdm_jax.cli import _compilation_cache
    assert not jax.config.jax_compilation_cache_dir
    monkeypatch.setenv("SDM_JAX_CACHE", "off")
    _compilation_cache()
    assert not jax.config.jax_compilation_cache_dir
    monkeypatch.setenv("SDM_JAX_CACHE", str(tmp_path / "xla"))
    try:
        _compilation_cache()
        assert jax.config.jax_compilation_cache_dir == str(tmp_path / "xla")
        assert (tmp_path / "xla").is_dir()
    finally:
        jax.config.update("jax_compilation_cache_dir", None)
