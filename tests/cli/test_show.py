"""``sdm show``: a still picture and an animation of a poses file."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import pytest

from sdm_jax import io
from sdm_jax.cli import main
from sdm_jax.cli.show import _parse_frames
from sdm_jax.data.keypoints import Frames


@pytest.fixture(scope="module")
def poses_file(tmp_path_factory, example):
    """A poses file of the example's ground truth (what ``sdm lift`` writes), no lift needed."""
    from types import SimpleNamespace

    x2d, gt = example
    F = x2d.shape[0]
    w = np.ones((F, 15))
    w[1, 5] = 0
    frames = Frames(x2d=x2d, weights=w, frame_ids=np.arange(F) + 10, person=np.zeros(F, int),
                    skeleton="cmu15", skipped=())
    res = SimpleNamespace(pose3d=gt, pose3d_camera=gt,
                          rotation=np.broadcast_to(np.eye(3)[:2], (F, 2, 3)),
                          converged=np.ones(F, bool), iterations=np.ones(F, int))
    path = tmp_path_factory.mktemp("show") / "poses.npz"
    io.save(path, io.from_lift(frames, res, method="sdm", alpha=0.1, beta=1.0))
    return path


def test_show_png(sdm, poses_file, tmp_path):
    out = tmp_path / "s.png"
    assert f"wrote {out}" in sdm("show", poses_file, "--out", out, "--frames", "0,2").stdout
    img = plt.imread(out)
    assert img.shape[0] < img.shape[1] * 1.2          # two rows of three panels
    assert (img[..., :3] < 0.9).any(axis=-1).mean() > 0.002


def test_show_gif(sdm, poses_file, tmp_path):
    pytest.importorskip("PIL")
    from PIL import Image

    out = tmp_path / "s.gif"
    sdm("show", poses_file, "--out", out, "--frames", "2:6", "--fps", "5")
    with Image.open(out) as im:
        assert im.n_frames == 4 and im.size[0] > 100


def test_show_bad_frames(poses_file, tmp_path, capsys):
    assert main(["show", str(poses_file), "--out", str(tmp_path / "x.png"), "--frames",
                 "99"]) == 2
    assert ("sdm show: error: --frames '99': the file has 16 frames (0..15)"
            in capsys.readouterr().err)
    assert not (tmp_path / "x.png").exists()


def test_parse_frames():
    np.testing.assert_array_equal(_parse_frames("0,2,-1", 5), [0, 2, 4])
    np.testing.assert_array_equal(_parse_frames("1:5:2", 5), [1, 3])
    assert _parse_frames(None, 5) is None
    for bad in ("7", "a,b", "3:3"):
        with pytest.raises(ValueError, match="--frames"):
            _parse_frames(bad, 5)
