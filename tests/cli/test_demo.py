"""``sdm demo``: the README's first command."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from sdm_jax import Dictionary

from .conftest import FRAMES, number_after


def test_demo(sdm, tmp_path):
    out = tmp_path / "demo.png"
    text = sdm("demo", "--frames", FRAMES, "--out", out).stdout
    assert f"sdm demo: {FRAMES} frames of CMU" in text
    # the shipped dictionary's recorded weights are the defaults, and the summary says so
    hp = Dictionary.default("sdm").hyperparameters
    assert number_after("alpha", text) == hp["alpha"]
    assert number_after("beta", text) == hp["beta"]
    assert "init=auto (learned)" in text and "tune_shipped_dictionaries" in text
    pa = number_after("PA-MPJPE", text)
    assert 10.0 < pa < 45.0           # 16 walking frames; the full sequence gives ~30 mm
    img = plt.imread(out)
    assert img.shape[0] > 600 and img.shape[1] > 400   # six rows of three panels
    assert (img[..., :3] < 0.9).any(axis=-1).mean() > 0.01
    # the ground truth is drawn in grey (0.75) behind the estimate
    grey = np.all(np.abs(img[..., :3] - 0.75) < 0.02, axis=-1)
    assert grey.mean() > 0.002
