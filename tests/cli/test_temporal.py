"""``sdm lift --temporal`` (a video lifted jointly) and ``sdm show`` animating its result (the
option refusals are in test_lift.py)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from sdm_jax import io
from sdm_jax.cli import main
from sdm_jax.lift import DEFAULT_SMOOTHNESS
from sdm_jax.metrics import pa_mpjpe
from sdm_jax.skeletons import get_skeleton

from .conftest import FRAMES

COCO, CMU = get_skeleton("coco17"), get_skeleton("cmu15")


@pytest.fixture(scope="module")
def video(tmp_path_factory, example):
    """The example's FRAMES frames (CMU walking at 40 Hz) with 3 px noise, as .npz."""
    x2d, _ = example
    d = tmp_path_factory.mktemp("video")
    x = x2d + 3.0 * np.random.default_rng(0).standard_normal(x2d.shape)
    np.savez(d / "x.npz", x2d=x)
    return d


@pytest.fixture(scope="module")
def lifted(sdm, video):
    out = video / "poses.npz"
    proc = sdm("lift", video / "x.npz", "--temporal", "--fps", "40", "--out", out)
    return out, proc


def test_lift_temporal(lifted, example):
    out, proc = lifted
    assert f"temporal={DEFAULT_SMOOTHNESS:g}" in proc.stdout and f"wrote {out}" in proc.stdout
    poses = io.load(out)
    assert poses.pose3d.shape == (FRAMES, 15, 3)
    assert poses.metadata["temporal"] == {"smoothness": DEFAULT_SMOOTHNESS, "fps": 40.0}
    assert float(np.mean(np.asarray(pa_mpjpe(poses.pose3d_fcp, example[1])))) < 45.0


def test_show_gif_of_a_video(lifted, tmp_path):
    pytest.importorskip("PIL")
    from PIL import Image

    gif = tmp_path / "v.gif"
    assert main(["show", str(lifted[0]), "--out", str(gif)]) == 0
    with Image.open(gif) as im:
        assert im.n_frames == FRAMES and im.size[0] > 100
        # the recorded 40 fps (GIF delays are whole 10 ms), not the 10 fps default (100 ms)
        assert 20 <= im.info["duration"] <= 30


def test_coco_frames_in_image_id_order(tmp_path, example):
    """A COCO file listing its images out of order is lifted in image_id order."""
    x2d, _ = example
    src = {"nose": "head", "leye": "head", "reye": "head", "lear": "head", "rear": "head"}
    kp = np.swapaxes(x2d[:6][:, :, [CMU.keys.index(src.get(k, k)) for k in COCO.keys]], 1, 2)
    ids = [5, 0, 3, 1, 4, 2]
    entries = [{"image_id": 10 + i, "category_id": 1, "score": 0.9,
                "keypoints": np.concatenate([kp[i], np.ones((17, 1))], 1).ravel().tolist()}
               for i in ids]
    path = tmp_path / "det.json"
    path.write_text(json.dumps(entries))
    out = tmp_path / "p.npz"
    assert main(["lift", str(path), "--temporal", "0.5", "--out", str(out), "--quiet"]) == 0
    poses = io.load(out)
    np.testing.assert_array_equal(poses.frame_ids, 10 + np.arange(6))
    j = CMU.index("LWrist")
    np.testing.assert_allclose(poses.x2d_fcp[:, :, j], x2d[:6, :, j], atol=1e-3)
