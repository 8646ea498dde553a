"""``sdm learn-start`` through the installed console script: it trains a start camera network on
a tiny CMU-layout file's virtual views, writes the dictionary with it and a readable camera
error, and ``sdm lift`` with that dictionary starts from its cameras; bad requests fail
cleanly."""

from __future__ import annotations

import numpy as np
import pytest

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
    assert info["fit"]["steps"] == 50 and info["training_camera_error_deg"] == \
        pytest.approx(learned, abs=0.05)
    shipped = Dictionary.default("sdm")
    np.testing.assert_array_equal(np.asarray(d.Bu), np.asarray(shipped.Bu))  # atoms unchanged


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
