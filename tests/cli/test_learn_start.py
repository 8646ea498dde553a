"""``sdm learn-start`` through the installed console script: it trains a start camera network and
a depth-order network on a tiny CMU-layout file's virtual views, writes the dictionary with them
and readable training errors; ``sdm lift`` with that dictionary starts from its cameras, and
``sdm lift`` / ``sdm eval --depth-order`` apply the depth judge; bad requests fail cleanly."""

from __future__ import annotations

import json

import numpy as np
import pytest

import sdm_jax
from sdm_jax import Dictionary, io
from sdm_jax.cli import main
from tests._problems import write_tiny_cmu

from .conftest import number_after


@pytest.fixture(scope="module")
def tiny_cmu(tmp_path_factory):
    return write_tiny_cmu(tmp_path_factory.mktemp("cmu") / "positions_3d.npz")


@pytest.fixture(scope="module")
def with_start(sdm, tiny_cmu, tmp_path_factory):
    """``(the console script's run, its output)``: ``sdm learn-start`` on the tiny file, from
    the shipped atoms without their network."""
    tmp = tmp_path_factory.mktemp("start")
    src = Dictionary.default("sdm").with_camera_start(None).save(tmp / "shipped.npz")
    out = tmp / "with_start.npz"
    proc = sdm("learn-start", "--protocol", "cmu", "--data", tiny_cmu, "--dictionary", src,
               "--out", out, "--steps", 50, "--batch-size", 64, "--views", 2, "--quiet")
    return proc, out


def test_learn_start_writes_the_network(with_start):
    proc, out = with_start
    assert "virtual views (orthographic) of train" in proc.stdout
    learned = number_after("camera error on the training views (median):", proc.stdout)
    assert 0.0 <= learned <= 180.0
    d = Dictionary.load(out)
    assert d.camera_start is not None and d.camera_start[0].shape == (45, 128)
    info = d.metadata["camera_start"]
    assert info["views"] == 2 * 48 and info["subjects"] == ["train"]
    assert info["mirror"] is False                          # the cmu recipe's
    assert info["fit"]["steps"] == 50 and info["training_camera_error_deg"] == \
        pytest.approx(learned, abs=0.05)
    shipped = Dictionary.default("sdm")
    np.testing.assert_array_equal(np.asarray(d.Bu), np.asarray(shipped.Bu))  # atoms unchanged
    signs = number_after("depth-order network: bone depth signs right on", proc.stdout)
    assert d.depth_order is not None and d.depth_order[0].shape == (45, 256)
    assert d.depth_order[-1].shape == (14,)                 # one logit per cmu15 bone
    dinfo = d.metadata["depth_order"]
    assert dinfo["views"] == 2 * 48 and dinfo["fit"]["steps"] == 50
    assert dinfo["training_sign_accuracy"] * 100 == pytest.approx(signs, abs=0.05)
    assert 50.0 < signs <= 100.0                            # better than a coin on its own views


def test_lift_depth_order_on_and_off(sdm, with_start, tmp_path, example):
    """``sdm lift --depth-order on`` flips bones of the ``off`` solution in depth only: the same
    cameras, the same image rows and bone lengths, and the output says it was applied."""
    _, out = with_start
    x2d, _ = example
    np.save(tmp_path / "x.npy", x2d.astype(np.float32))
    runs = {}
    for mode in ("on", "off"):
        runs[mode] = tmp_path / f"{mode}.npz"
        sdm("lift", tmp_path / "x.npy", "--dictionary", out, "--depth-order", mode,
            "--out", runs[mode], "--quiet")
    on, off = io.load(runs["on"]), io.load(runs["off"])
    assert on.metadata["depth_order_applied"] and not off.metadata["depth_order_applied"]
    np.testing.assert_array_equal(on.rotation, off.rotation)
    np.testing.assert_allclose(on.pose3d[:, :, :2], off.pose3d[:, :, :2], atol=1e-4)
    bones = lambda p: sdm_jax.bone_lengths(np.swapaxes(p.pose3d, 1, 2), "cmu15")
    np.testing.assert_allclose(bones(on), bones(off), rtol=1e-4, atol=1e-4)
    moved = np.abs(on.pose3d[:, :, 2] - off.pose3d[:, :, 2]).max(axis=1) > 1e-3
    assert moved.any()                       # the judge flipped something


def test_learn_start_without_the_depth_order_network(sdm, tiny_cmu, tmp_path):
    """``--no-depth-order`` trains the start network only, and says so; ``--mirror`` is
    recorded."""
    src = Dictionary.default("sdm").with_camera_start(None).save(tmp_path / "shipped.npz")
    out = tmp_path / "start_only.npz"
    proc = sdm("learn-start", "--protocol", "cmu", "--data", tiny_cmu, "--dictionary", src,
               "--out", out, "--steps", 5, "--batch-size", 64, "--views", 1, "--no-depth-order",
               "--mirror", "--quiet")
    assert "depth-order network" not in proc.stdout and "with a start camera network;" in proc.stdout
    d = Dictionary.load(out)
    assert d.camera_start is not None and d.depth_order is None
    assert "depth_order" not in d.metadata and d.metadata["camera_start"]["fit"]["steps"] == 5
    assert d.metadata["camera_start"]["mirror"] is True     # --mirror reached the views


# slow: three more lifts of the example (the default-suite lifts cover --init auto's wiring)
@pytest.mark.slow
def test_lift_with_the_written_network(with_start, tmp_path, example):
    """``sdm lift --dictionary OUT`` starts from its network (auto = learned), not from the
    mean-shape camera."""
    _, out = with_start
    x2d, _ = example
    np.save(tmp_path / "x.npy", x2d.astype(np.float32))
    runs = {}
    for init in ("auto", "learned", "mean"):
        runs[init] = tmp_path / f"{init}.npz"
        assert main(["lift", str(tmp_path / "x.npy"), "--dictionary", str(out), "--init", init,
                     "--out", str(runs[init]), "--quiet"]) == 0
    auto = io.load(runs["auto"])
    assert auto.pose3d.shape == (len(x2d), 15, 3)
    np.testing.assert_array_equal(io.load(runs["learned"]).rotation, auto.rotation)
    assert np.abs(io.load(runs["mean"]).rotation - auto.rotation).max() > 1e-3


def test_learn_start_refusals(tiny_cmu, tmp_path, capsys):
    # the shipped atoms without the shipped start network
    src = str(Dictionary.default("sdm").with_camera_start(None).save(tmp_path / "d.npz"))
    base = ["learn-start", "--protocol", "cmu", "--data", str(tiny_cmu), "--dictionary", src,
            "--out", str(tmp_path / "o.npz")]
    assert main(base + ["--subjects", "test"]) == 2
    assert "CMU test split" in capsys.readouterr().err
    assert main(base + ["--steps", "0"]) == 2
    assert "--steps must be >= 1" in capsys.readouterr().err
    assert main(base + ["--distance-m", "far"]) == 2
    assert "--distance-m takes LOW HIGH" in capsys.readouterr().err
    assert main(["lift", str(tmp_path / "x.npy"), "--temporal", "--depth-order", "on",
                 "--out", str(tmp_path / "p.npz")]) == 2
    assert "--depth-order on applies to per-frame lifting" in capsys.readouterr().err
    plain = Dictionary.from_arrays(np.ones((2, 3, 15)), np.ones((2, 3, 15)), skeleton="cmu15")
    no_mean = str(plain.save(tmp_path / "plain.npz"))
    assert main(base[:-4] + ["--dictionary", no_mean, "--out", str(tmp_path / "o.npz")]) == 2
    assert "no normalisation.mean_shape" in capsys.readouterr().err
    assert not (tmp_path / "o.npz").exists()
    # a dictionary without a network has no learned start
    np.save(tmp_path / "x.npy", np.random.default_rng(0).normal(size=(3, 2, 15)))
    assert main(["lift", str(tmp_path / "x.npy"), "--dictionary", src, "--init", "learned",
                 "--out", str(tmp_path / "p.npz"), "--quiet"]) == 2
    assert "start camera network" in capsys.readouterr().err


def test_eval_depth_order_auto_and_off(sdm, with_start, tiny_cmu, tmp_path, capsys):
    """``sdm eval --depth-order`` with the written network: ``auto`` (the default) applies it
    (said in the summary and the JSON), ``off`` does not; ``on`` and ``sdm lift --depth-order
    on`` refuse a dictionary without the network."""
    _, out = with_start
    for mode in ("auto", "off"):
        path = tmp_path / f"{mode}.json"
        text = sdm("eval", "--protocol", "cmu", "--data", tiny_cmu, "--split", "train",
                   "--dictionary", out, "--depth-order", mode, "--max-frames", 12,
                   "--out", path, "--no-progress").stdout
        res = json.loads(path.read_text())
        assert ("depth order judged" in text) == (mode == "auto")
        assert res["settings"]["depth_order_applied"] == (mode == "auto")
        assert res["frames"] == 12 and 0.0 < res["pa_mpjpe_mm"] < 150.0
    # in process: these fail before anything is solved
    assert main(["eval", "--protocol", "cmu", "--data", str(tiny_cmu), "--split", "train",
                 "--depth-order", "on", "--max-frames", "2", "--no-progress"]) == 2
    assert "holds no depth-order network" in capsys.readouterr().err
    np.save(tmp_path / "x.npy", np.random.default_rng(0).normal(size=(2, 2, 15)))
    assert main(["lift", str(tmp_path / "x.npy"), "--depth-order", "on", "--out",
                 str(tmp_path / "r.npz"), "--quiet"]) == 2
    assert "holds no depth-order network" in capsys.readouterr().err
