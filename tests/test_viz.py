"""Pictures render (PNG / GIF files that decode, with content), and bad requests fail clearly."""

from __future__ import annotations

import shutil
from types import SimpleNamespace

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import pytest

from sdm_jax import io, viz
from sdm_jax.data.keypoints import Frames


@pytest.fixture(scope="module")
def example():
    from importlib import resources

    with resources.as_file(resources.files("sdm_jax") / "assets" /
                           "example_cmu_walking.npz") as p, np.load(p) as f:
        x2d, gt = f["x2d"][:4].astype(float), f["pose3d_camera_m"][:4].astype(float) * 1000
    return x2d, gt


def poses_file(x2d, cam):
    F = x2d.shape[0]
    w = np.ones((F, 15))
    w[1, 5] = 0
    frames = Frames(x2d=x2d, weights=w, frame_ids=np.arange(F), person=np.zeros(F, int),
                    skeleton="cmu15", skipped=())
    res = SimpleNamespace(pose3d=cam, pose3d_camera=cam,
                          rotation=np.broadcast_to(np.eye(3)[:2], (F, 2, 3)),
                          converged=np.ones(F, bool), iterations=np.ones(F, int))
    return io.from_lift(frames, res, method="sdm", alpha=0.1, beta=1.0)


def nonblank_png(path):
    img = plt.imread(path)
    assert img.ndim == 3 and img.shape[0] > 50 and img.shape[1] > 50
    # some pixels are neither white nor transparent: something was drawn
    assert (img[..., :3] < 0.9).any(axis=-1).mean() > 0.002
    return img


def test_figure_lifts_png(tmp_path, example):
    x2d, gt = example
    w = np.ones((4, 15))
    w[0, 3] = 0
    fig = viz.figure_lifts(x2d, gt, "cmu15", gt=gt, weights=w, max_frames=2)
    assert len(fig.axes) == 2 * 3
    out = tmp_path / "lifts.png"
    fig.savefig(out, dpi=60)
    plt.close(fig)
    nonblank_png(out)


def test_limb_colours_follow_sides():
    fig, ax = plt.subplots()
    x = np.random.default_rng(0).random((2, 15))
    viz.draw_2d(ax, x, "cmu15")
    colours = [matplotlib.colors.to_hex(line.get_color()) for line in ax.get_lines()]
    assert matplotlib.colors.to_hex("tab:blue") in colours
    assert matplotlib.colors.to_hex("tab:red") in colours
    plt.close(fig)


def test_missing_joints_drawn_dashed():
    fig, ax = plt.subplots()
    x = np.random.default_rng(0).random((2, 15))
    w = np.ones(15)
    w[3] = 0     # RAnkle: one limb (RKnee-RAnkle) touches it
    viz.draw_2d(ax, x, "cmu15", weights=w)
    styles = [line.get_linestyle() for line in ax.get_lines()]
    assert styles.count("--") == 1 and styles.count("-") == 13
    plt.close(fig)


def test_save_poses_figure_png(tmp_path, example):
    x2d, gt = example
    out = viz.save_poses_figure(tmp_path / "still.png", poses_file(x2d, gt), frames=[0, 2])
    img = nonblank_png(out)
    assert img.shape[0] < img.shape[1] * 1.2        # two rows of three panels


def test_save_poses_figure_gif(tmp_path, example):
    pytest.importorskip("PIL")
    from PIL import Image

    x2d, gt = example
    out = viz.save_poses_figure(tmp_path / "anim.gif", poses_file(x2d, gt), fps=5)
    with Image.open(out) as im:
        assert im.n_frames == 4
        assert im.size[0] > 100


def test_mp4_without_ffmpeg_is_clear(tmp_path, example):
    if shutil.which("ffmpeg"):
        pytest.skip("ffmpeg is installed")
    x2d, gt = example
    with pytest.raises(ValueError, match="needs the ffmpeg program"):
        viz.animate_lifts(tmp_path / "a.mp4", x2d, gt, "cmu15")


def test_bad_suffix(tmp_path, example):
    x2d, gt = example
    with pytest.raises(ValueError, match="picture must end in one of"):
        viz.save_poses_figure(tmp_path / "a.bmpx", poses_file(x2d, gt))
    with pytest.raises(ValueError, match="animations are written as"):
        viz.animation_writer(".avi", 10)


def test_ground_truth_drawn_under_the_estimate_in_its_scale(example):
    """fit_gt_scale: a truth in another unit (here 1/400) is drawn at the estimate's size; the
    grey limbs then lie exactly on the coloured ones when the estimate is the truth."""
    _, gt = example
    est = gt[0] * 400.0 + 7.0
    fig, ax = plt.subplots()
    viz.draw_3d_view(ax, est, "cmu15", 60.0, gt=gt[0], fit_gt_scale=True)
    lines = ax.get_lines()
    grey = [ln for ln in lines if matplotlib.colors.to_hex(ln.get_color()) == "#bfbfbf"]
    rest = [ln for ln in lines if ln not in grey]
    assert len(grey) == len(rest) == 14
    for g, e in zip(grey, rest, strict=True):
        np.testing.assert_allclose(g.get_xydata(), e.get_xydata(), atol=1e-6 * 400)
    plt.close(fig)
    fig, ax = plt.subplots()
    viz.draw_3d_view(ax, est, "cmu15", 60.0, gt=gt[0])      # same unit assumed: 400x smaller
    g = ax.get_lines()[0].get_xydata()
    assert np.ptp(g) < np.ptp(ax.get_lines()[-1].get_xydata()) / 10
    plt.close(fig)


def test_figure_lifts_titles_mention_the_ground_truth(example):
    x2d, gt = example
    fig = viz.figure_lifts(x2d, gt, "cmu15", gt=gt, max_frames=1)
    assert "grey: ground truth" in fig.axes[1].get_title()
    plt.close(fig)
    fig = viz.figure_lifts(x2d, gt, "cmu15", max_frames=1)
    assert "grey" not in fig.axes[1].get_title()
    plt.close(fig)
