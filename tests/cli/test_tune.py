"""``sdm tune`` through the installed console script: validation frames from training subjects
only, and (slow: compiling the tuning step and a lift takes about 1-2 min on 2 cores) a 2-step
run on a tiny CMU-layout file that writes the tuned alpha/beta into the dictionary."""

from __future__ import annotations

import json

import numpy as np
import pytest

from sdm_jax import Dictionary
from sdm_jax.cli import main
from sdm_jax.data.cmu import CMU15_INDICES, NUM_JOINTS


@pytest.fixture(scope="module")
def tiny_cmu(tmp_path_factory, example):
    """A CMU-layout ``positions_3d.npz``: two train sequences from the shipped example and a
    test sequence of NaN that must never be read."""
    _, gt = example
    world = np.swapaxes(gt / 1000.0, 1, 2)[:, :, [0, 2, 1]] * [1, 1, -1]     # (F, 15, 3)
    full = np.repeat(world[:, :1], NUM_JOINTS, axis=1)
    full[:, list(CMU15_INDICES)] = world
    seqs = {"train/walking/a": full, "train/walking/b": full[::-1],
            "test/walking/c": full * np.nan}
    path = tmp_path_factory.mktemp("cmu") / "positions_3d.npz"
    np.savez(path, **{k: v.astype(np.float32) for k, v in seqs.items()})
    return path


@pytest.fixture(scope="module")
def tiny_dictionary(tmp_path_factory):
    d = Dictionary.default("sdm")
    d = Dictionary.from_arrays(d.Bu[:6], d.Bv[:6], skeleton=d.skeleton, metadata=d.metadata)
    return d.save(tmp_path_factory.mktemp("dic") / "d.npz")


def test_help_names_the_validation_subjects_and_the_grid(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["tune", "--help"])
    assert exc.value.code == 0
    text = " ".join(capsys.readouterr().out.split())
    assert "(default: h36m S8; humaneva Train/S1 Train/S2 Train/S3; cmu train)" in text
    assert "--grid" in text and "--grid-alphas" in text and "(default: 48)" in text


def test_test_subjects_are_refused(sdm, tiny_cmu, tiny_dictionary, tmp_path, capsys):
    out = tmp_path / "t.npz"
    err = sdm("tune", "--protocol", "h36m", "--data", tiny_cmu, "--subjects", "S11",
              "--dictionary", tiny_dictionary, "--out", out, expect=2).stderr
    assert "S9 and S11 are the Human3.6M test subjects" in err
    assert main(["tune", "--protocol", "cmu", "--data", str(tiny_cmu), "--subjects", "test",
                 "--dictionary", str(tiny_dictionary), "--out", str(out)]) == 2
    assert "CMU test split" in capsys.readouterr().err and not out.exists()


@pytest.mark.slow
def test_a_short_run_records_the_tuned_alpha_beta(sdm, tiny_cmu, tiny_dictionary, tmp_path):
    out = tmp_path / "t.npz"
    text = sdm("tune", "--protocol", "cmu", "--data", tiny_cmu, "--dictionary", tiny_dictionary,
               "--out", out, "--val-frames", 8, "--steps", 2, "--lr", 0.3, "--quiet").stdout
    assert "cmu, 8 validation frames of train" in text
    d, start = Dictionary.load(out), Dictionary.load(tiny_dictionary)
    np.testing.assert_array_equal(d.Bu, start.Bu)          # only the metadata changes
    hp = d.hyperparameters
    rep = json.loads(out.with_suffix(".json").read_text())
    g, ch = rep["gradient"], rep["chosen"]
    # --keep best: whichever of the start and the gradient lifts the validation frames better
    lifted = {"start": rep["start"]["val_pa_mpjpe_mm_lift"], "gradient": g["val_pa_mpjpe_mm_lift"]}
    assert ch["val_pa_mpjpe_mm_lift"] == min(lifted.values()) == lifted[ch["which"]]
    assert hp["source"] == f"sdm tune: cmu, 8 validation frames of train ({ch['which']})"
    assert (hp["alpha"], hp["beta"]) == (ch["alpha"], ch["beta"])
    assert isinstance(hp["alpha"], float) and hp["alpha"] > 0 and hp["beta"] > 0
    assert len(g["history"]) == 2 == g["solver_calls"]
    # the best visited iterate is written; Adam's first step moves both by about --lr in log
    assert g["val_pa_mpjpe_mm"] == pytest.approx(min(h["loss"] for h in g["history"]))
    h0 = g["history"][0]
    assert (h0["alpha"], h0["beta"]) == pytest.approx(
        (start.hyperparameters["alpha"], start.hyperparameters["beta"]))
    assert np.log(g["history"][1]["alpha"] / h0["alpha"]) == pytest.approx(
        -0.3 * np.sign(h0["grad_log_alpha"]), rel=0.05)
    assert 0 < rep["start"]["val_pa_mpjpe_mm_lift"] < 1e3
    assert rep["validation"]["frames"] == 8 and rep["validation"]["subjects"] == ["train"]


def test_grid_values_parse_and_missing_data_is_named(tmp_path, capsys):
    from sdm_jax.cli import build_parser

    args = build_parser().parse_args(["tune", "--protocol", "cmu", "--data", "x.npz",
                                      "--dictionary", "d.npz", "--out", "t.npz", "--grid",
                                      "--grid-alphas", "0,0.5", "--steps", "3"])
    assert args.grid and args.grid_alphas == [0.0, 0.5] and args.steps == 3
    with pytest.raises(SystemExit):
        build_parser().parse_args(["tune", "--protocol", "cmu", "--data", "x.npz",
                                   "--dictionary", "d.npz", "--out", "t.npz",
                                   "--grid-betas", "a,b"])
    assert main(["tune", "--protocol", "cmu", "--data", str(tmp_path / "none.npz"),
                 "--dictionary", "d.npz", "--out", str(tmp_path / "t.npz")]) == 2
    assert "none.npz" in capsys.readouterr().err


@pytest.mark.slow
@pytest.mark.shared
def test_real_cmu_with_the_grid_and_a_test_report(sdm, shared_dir, tiny_dictionary, tmp_path):
    out = tmp_path / "t.npz"
    sdm("tune", "--protocol", "cmu", "--data", shared_dir / "data" / "cmu" / "positions_3d.npz",
        "--dictionary", tiny_dictionary, "--out", out, "--report", tmp_path / "r.json",
        "--val-frames", 8, "--test-frames", 6, "--steps", 2, "--grid", "--grid-alphas", "0.1",
        "--grid-betas", 1, "--keep", "gradient", "--quiet")
    rep = json.loads((tmp_path / "r.json").read_text())
    assert rep["gradient"]["solver_calls"] == 2 and rep["grid"]["solver_calls"] == 1
    assert rep["grid"]["errors"] == [[rep["grid"]["val_pa_mpjpe_mm_lift"]]]
    assert rep["test"]["frames"] == 6 and 0 < rep["test"]["gradient"] < 1e3
    assert Dictionary.load(out).hyperparameters["alpha"] == rep["gradient"]["alpha"]
