"""``sdm finetune`` through the installed console script: its defaults are the recipe, the test
subjects are refused, and (slow: the implicit layer's training step compiles for 1-2 min on 2
cores) a 2-step run on a tiny CMU-layout file writes a dictionary that records alpha/beta."""

from __future__ import annotations

import json

import numpy as np
import pytest

from sdm_jax import Dictionary
from sdm_jax.cli import main
from sdm_jax.cli.finetune import parse_validation
from sdm_jax.recipes import FINETUNE_RECIPES
from tests._problems import write_tiny_cmu


@pytest.fixture(scope="module")
def tiny_cmu(tmp_path_factory):
    """A CMU-layout ``positions_3d.npz``: three short train sequences made from the shipped
    example, and a test sequence of NaN that must never be read."""
    return write_tiny_cmu(tmp_path_factory.mktemp("cmu") / "positions_3d.npz")


@pytest.fixture(scope="module")
def tiny_dictionary(tmp_path_factory):
    """The shipped CMU dictionary cut to 6 + 6 atoms (its metadata, mean shape included)."""
    d = Dictionary.default("sdm")
    d = Dictionary.from_arrays(d.Bu[:6], d.Bv[:6], skeleton=d.skeleton, metadata=d.metadata)
    return d.save(tmp_path_factory.mktemp("dic") / "d.npz")


def test_help_prints_the_recipe_defaults(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["finetune", "--help"])
    assert exc.value.code == 0
    text = " ".join(capsys.readouterr().out.split())
    r = FINETUNE_RECIPES["h36m"]
    assert f"Adam steps (default: {r['steps']} for every protocol)" in text
    assert f"frames per step (default: {r['batch_size']} for every protocol)" in text
    assert f"(default: {r['learning_rate']:g} for every protocol)" in text
    assert "(default: cosine for every protocol)" in text
    assert "h36m S1 S5 S6 S7 S8; humaneva Train/S1 Train/S2 Train/S3; cmu train" in text
    assert "(default: 0.1)" in text


def test_test_subjects_are_refused(sdm, tiny_cmu, tiny_dictionary, tmp_path, capsys):
    out = tmp_path / "ft.npz"
    # the console script (one start of Python and JAX), then the same entry point in-process
    err = sdm("finetune", "--protocol", "h36m", "--data", tiny_cmu, "--subjects", "S1", "S9",
              "--dictionary", tiny_dictionary, "--out", out, expect=2).stderr
    assert "S9 and S11 are the Human3.6M test subjects" in err and "--allow-test-subjects" in err
    assert main(["finetune", "--protocol", "cmu", "--data", str(tiny_cmu), "--subjects", "test",
                 "--dictionary", str(tiny_dictionary), "--out", str(out)]) == 2
    assert "CMU test split" in capsys.readouterr().err
    assert main(["finetune", "--protocol", "h36m", "--data", str(tiny_cmu), "--validation",
                 "S11", "--dictionary", str(tiny_dictionary), "--out", str(out)]) == 2
    assert "not for validation" in capsys.readouterr().err
    assert not out.exists()


@pytest.fixture
def recorded_fit(monkeypatch):
    """``nn.fit`` replaced by a recorder: the list of ``(x2d, gt3d)`` it was handed."""
    from sdm_jax import nn

    calls = []

    def record(layer, x2d, gt3d, **kw):
        calls.append((x2d, gt3d))
        return nn.FitResult(layer=layer, losses=[1.0] * kw["steps"], wall_s=0.0, validation=[],
                            best_step=kw["steps"])

    monkeypatch.setattr(nn, "fit", record)
    return calls


def _short_args(data, dictionary, out):
    return ["finetune", "--protocol", "cmu", "--data", str(data), "--dictionary",
            str(dictionary), "--out", str(out), "--steps", "2", "--validation", "none",
            "--quiet"]


def test_virtual_cameras_reach_the_training_loop(tiny_cmu, tiny_dictionary, tmp_path,
                                                recorded_fit, capsys):
    """``--cameras virtual`` (the default) end to end with the training loop replaced by a
    recorder: the 2D handed to it is the virtual cameras' orthographic projection, and the
    written dictionary records the mode; ``--cameras virtual --views 1`` and ``--cameras FILE`` off h36m refused."""
    calls = recorded_fit
    out = tmp_path / "ft.npz"
    args = _short_args(tiny_cmu, tiny_dictionary, out)
    assert main(args) == 0                                   # the recipe's: virtual
    x2d, gt3d = calls[0]
    assert x2d.shape == (4 * 3 * 16, 2, 15)                  # 3 sequences, 4 views per pose
    np.testing.assert_allclose(x2d, gt3d[:, :2], rtol=1e-6)
    assert "trained on 192 frames of train" in capsys.readouterr().out
    ft = Dictionary.load(out).metadata["fine_tuned"]
    assert ft["cameras"] == "virtual" and ft["virtual_cameras"]["views_per_pose"] == 4
    assert FINETUNE_RECIPES["cmu"]["cameras"] == "virtual"
    assert main(args + ["--cameras", "dataset"]) == 0 and calls[1][0].shape == (3 * 16, 2, 15)
    assert Dictionary.load(out).metadata["fine_tuned"]["cameras"] == "dataset"
    capsys.readouterr()
    assert main(args + ["--protocol", "h36m", "--cameras", "virtual", "--views", "1"]) == 2
    assert "--views select dataset cameras: not with --cameras virtual" in capsys.readouterr().err
    assert main(args + ["--cameras", str(tmp_path / "cameras.h5")]) == 2
    assert "--cameras FILE (a cameras.h5) applies to h36m only" in capsys.readouterr().err


def test_jittered_definitions_reach_the_training_loop(tiny_cmu, tiny_dictionary, tmp_path,
                                                     recorded_fit, capsys):
    """``--jitter-definitions``: every virtual view of a pose has its own joint definition (the
    hip width differs between the views of one pose, in 3D and 2D alike); refused with dataset
    cameras."""
    calls = recorded_fit
    out = tmp_path / "ft.npz"
    args = _short_args(tiny_cmu, tiny_dictionary, out)
    assert main(args) == 0 and main(args + ["--jitter-definitions"]) == 0
    # (sequences, views, frames): the frames come sequence by sequence, view by view
    hip_width = [np.linalg.norm(g[:, :, 1] - g[:, :, 4], axis=1).reshape(3, 4, 16)
                 for _, g in calls]                          # cmu15 RHip, LHip
    assert np.ptp(hip_width[0], axis=1).max() < 1e-3         # the same body in every view
    spread = np.ptp(hip_width[1], axis=1) / hip_width[0][:, 0]
    assert np.median(spread) > 0.1
    np.testing.assert_allclose(calls[1][0], calls[1][1][:, :2], rtol=1e-6)
    assert Dictionary.load(out).metadata["fine_tuned"]["virtual_cameras"][
        "jitter_definitions"] is True
    capsys.readouterr()
    assert main(args + ["--cameras", "dataset", "--jitter-definitions"]) == 2
    assert "--jitter-definitions needs --cameras virtual" in capsys.readouterr().err


def test_perspective_cameras_and_noise_reach_the_training_loop(tiny_cmu, tiny_dictionary,
                                                              tmp_path, recorded_fit, capsys):
    """``--distance-m LOW HIGH``: the training 2D is the pinhole image (not the orthographic
    one) of the same camera-frame 3D, recorded in the dictionary; ``--noise-std`` adds noise;
    ``--mirror`` mirrors about half the views; all refused with dataset cameras."""
    calls = recorded_fit
    out = tmp_path / "ft.npz"
    args = _short_args(tiny_cmu, tiny_dictionary, out)
    assert main(args + ["--distance-m", "3", "5"]) == 0
    x2d, gt3d = calls[0]
    ortho = gt3d[:, :2]
    rel = np.abs(x2d - ortho).mean() / np.abs(ortho).mean()
    assert 0.01 < rel < 0.3                                  # perspective, not orthographic
    vc = Dictionary.load(out).metadata["fine_tuned"]["virtual_cameras"]
    assert vc["camera"] == "virtual perspective" and vc["distance_m"] == [3.0, 5.0]
    assert vc["off_axis_deg"] == 20.0
    assert main(args + ["--noise-std", "5"]) == 0
    noise = calls[1][0] - calls[1][1][:, :2]
    assert 4.5 < noise.std() < 5.5
    assert Dictionary.load(out).metadata["fine_tuned"]["virtual_cameras"]["noise_std_mm"] == 5
    assert not Dictionary.load(out).metadata["fine_tuned"]["mirror"]
    assert main(args + ["--mirror"]) == 0
    ft = Dictionary.load(out).metadata["fine_tuned"]
    assert ft["mirror"] is True and ft["virtual_cameras"]["mirror"] is True
    # about half the views mirrored: the same poses' 3D as a plain run's in half the frames
    same = np.isclose(calls[2][1], calls[0][1], atol=1e-3).all(axis=(1, 2))
    assert 0.2 < same.mean() < 0.8
    capsys.readouterr()
    for flag in (["--distance-m", "3", "5"], ["--noise-std", "2"], ["--mirror"]):
        assert main(args + ["--cameras", "dataset"] + flag) == 2
        assert f"{flag[0]} needs --cameras virtual" in capsys.readouterr().err
    assert main(args + ["--distance-m", "0", "5"]) == 2
    assert "distance_m must be a range" in capsys.readouterr().err
    assert main(args + ["--distance-m", "3"]) == 2
    assert "--distance-m takes LOW HIGH in metres or 'none', got '3'" in capsys.readouterr().err


def test_the_recipes_camera_distance_is_the_default(tiny_cmu, tiny_dictionary, tmp_path,
                                                    recorded_fit, monkeypatch):
    """Without ``--distance-m`` the recipe's distance applies (Human3.6M's 4-7 m; CMU's
    orthographic, here replaced by 3-5 m); ``--distance-m none`` asks for orthographic views."""
    from sdm_jax.recipes import VIRTUAL_DISTANCE_M

    assert FINETUNE_RECIPES["h36m"]["distance_m"] == VIRTUAL_DISTANCE_M["h36m"] == (4.0, 7.0)
    assert FINETUNE_RECIPES["cmu"]["distance_m"] is None
    calls = recorded_fit
    out = tmp_path / "ft.npz"
    args = _short_args(tiny_cmu, tiny_dictionary, out)
    monkeypatch.setitem(FINETUNE_RECIPES["cmu"], "distance_m", (3.0, 5.0))
    assert main(args) == 0
    ft = Dictionary.load(out).metadata["fine_tuned"]
    assert ft["distance_m"] == [3.0, 5.0] and ft["virtual_cameras"]["distance_m"] == [3.0, 5.0]
    assert np.abs(calls[0][0] - calls[0][1][:, :2]).max() > 1.0       # pinhole views
    assert main(args + ["--distance-m", "none"]) == 0
    np.testing.assert_allclose(calls[1][0], calls[1][1][:, :2], rtol=1e-6)   # orthographic
    ft = Dictionary.load(out).metadata["fine_tuned"]
    assert ft["distance_m"] is None and ft["virtual_cameras"]["camera"] == "virtual orthographic"
    assert main(args + ["--cameras", "dataset"]) == 0
    assert Dictionary.load(out).metadata["fine_tuned"]["distance_m"] is None


def test_validation_words():
    assert parse_validation(None) == 0.1 and parse_validation(["0.2"]) == 0.2
    assert parse_validation(["none"]) is None and parse_validation(["S8"]) == ["S8"]
    assert parse_validation(["S7", "S8"]) == ["S7", "S8"]


@pytest.mark.slow
def test_a_short_run_writes_a_dictionary_recording_alpha_beta(sdm, tiny_cmu, tiny_dictionary,
                                                              tmp_path):
    out = tmp_path / "ft.npz"
    text = sdm("finetune", "--protocol", "cmu", "--data", tiny_cmu, "--dictionary",
               tiny_dictionary, "--out", out, "--steps", 2, "--batch-size", 4,
               "--train-frames", 24, "--val-frames", 8, "--eval-every", 1, "--alpha", 0.05,
               "--lr", 0.02, "--schedule", "constant", "--quiet").stdout
    assert "trained on 24 frames of train; 2 steps" in text
    d = Dictionary.load(out)
    start = Dictionary.load(tiny_dictionary)
    assert (d.K, d.Kv, d.skeleton) == (6, 6, "cmu15")
    solver = d.metadata["solver"]
    assert isinstance(solver["alpha"], float) and isinstance(solver["beta"], float)
    assert solver["alpha"] == 0.05 and solver["beta"] == start.hyperparameters["beta"]
    assert solver["source"].startswith("sdm finetune: cmu, 2 steps on 24 frames of train")
    ft = d.metadata["fine_tuned"]
    assert ft["steps"] == 2 and ft["learning_rate"] == 0.02 and ft["schedule"] == "constant"
    assert ft["cameras"] == "virtual"                # the recipe's default
    rep = json.loads(out.with_suffix(".json").read_text())
    # one of the three sequences held out (0.1 of 3 rounds up to 1), 8 of its frames (16 poses,
    # each seen by 4 cameras in virtual mode)
    assert len(rep["validation_sequences"]) == 1 and rep["val_frames"] == 8
    steps, losses = zip(*rep["checkpoints"])
    assert steps == (0, 1, 2) and rep["best_step"] == steps[int(np.argmin(losses))]
    assert all(np.isfinite(losses)) and len(rep["losses"]) == 2
    # the kept checkpoint: the start's atoms only when no step lowered the validation loss
    assert np.allclose(d.Bu, start.Bu) == (rep["best_step"] == 0)
