"""``lift_sequence``: the temporal SDM's front door.

Every lift here has 16 frames in all (one sequence, or a list adding up to 16), so the per-frame
start shares lift's 16-slot programs with the rest of the suite and the joint solve compiles
once (16 slots); smoothness, sweeps and tolerances are traced.
"""

from __future__ import annotations

from importlib import resources

import numpy as np
import pytest

from sdm_jax import Dictionary, LiftResult, lift, lift_sequence
from sdm_jax.lift import DEFAULT_SMOOTHNESS
from sdm_jax.metrics import pa_mpjpe

T = 16
FPS = 40.0          # the example is CMU at 120 Hz, every 3rd frame
DROP = 8            # the frame that loses its left arm and leg
DROPPED = (12, 13, 14, 4, 5, 6)   # LShoulder LElbow LWrist LHip LKnee LAnkle


@pytest.fixture(scope="module")
def dictionary():
    return Dictionary.default("sdm")


@pytest.fixture(scope="module")
def clip():
    """``(x2d (T, 2, 15) px + 3 px noise, weights (T, 15), truth (T, 3, 15) mm)``."""
    ref = resources.files("sdm_jax") / "assets" / "example_cmu_walking.npz"
    with resources.as_file(ref) as p, np.load(p) as f:
        x = f["x2d"][:T].astype(np.float64)
        gt = f["pose3d_camera_m"][:T].astype(np.float64) * 1000.0
    x = x + 3.0 * np.random.default_rng(0).standard_normal(x.shape)
    w = np.ones((T, 15))
    w[DROP, list(DROPPED)] = 0.0
    x[DROP][:, list(DROPPED)] = 0.0
    return x, w, gt


@pytest.fixture(scope="module")
def per_frame(dictionary, clip):
    x, w, _ = clip
    return lift(x, dictionary, weights=w)


@pytest.fixture(scope="module")
def smoothed(dictionary, clip):
    x, w, _ = clip
    return lift_sequence(x, dictionary, weights=w, fps=FPS)


def test_smoothness_zero_is_lift(dictionary, clip, per_frame):
    x, w, _ = clip
    res = lift_sequence(x, dictionary, weights=w, smoothness=0.0)
    assert isinstance(res, LiftResult)
    for a, b in zip(res, per_frame):
        np.testing.assert_array_equal(a, b)


def test_dropout_frame_borrows_from_neighbours(clip, per_frame, smoothed):
    _, _, gt = clip
    assert DEFAULT_SMOOTHNESS > 0
    assert smoothed.pose3d.shape == (T, 3, 15) and smoothed.rotation.shape == (T, 2, 3)
    assert smoothed.iterations.min() >= 1 and np.all(np.isfinite(smoothed.objective))
    err = lambda r: np.asarray(pa_mpjpe(r.pose3d_camera, gt), np.float64)
    e_lift, e_seq = err(per_frame), err(smoothed)
    assert e_seq[DROP] < 0.8 * e_lift[DROP]
    assert e_seq.mean() <= e_lift.mean() + 1.0
    # smoother: the second differences of the camera-frame pose shrink
    acc = lambda r: np.linalg.norm(np.diff(r.pose3d_camera, 2, axis=0), axis=1).mean()
    assert acc(smoothed) < 0.7 * acc(per_frame)


def test_list_of_sequences(dictionary, clip, per_frame):
    """A list in, a list out; a 2-frame sequence has no second difference (its frames keep
    lift's answer) and does not couple with the other sequence."""
    x, w, _ = clip
    out = lift_sequence([x[:14], x[14:]], dictionary, weights=[w[:14], w[14:]], fps=FPS,
                        smoothness=3.0, sweeps=3)
    assert isinstance(out, list) and [r.pose3d.shape[0] for r in out] == [14, 2]
    np.testing.assert_allclose(out[1].pose3d, per_frame.pose3d[14:], rtol=0,
                               atol=0.02 * np.abs(per_frame.pose3d).max())
    assert np.all(np.isfinite(out[0].pose3d))


def test_the_start_is_lift_at_start_tol_unless_told(dictionary, clip, monkeypatch):
    """smoothness > 0: the per-frame start runs at ``start_tol`` (the joint solve refines it);
    a ``tol`` or ``options`` of the caller's, or smoothness 0, leave lift's own."""
    import sys

    from sdm_jax.lift import SEQUENCE_START_TOL

    module = sys.modules["sdm_jax.lift"]    # the package re-exports the function lift
    seen = []
    real = module.lift

    def spy(*args, **kw):
        seen.append(kw.get("tol", "default"))
        return real(*args, **kw)

    monkeypatch.setattr(module, "lift", spy)
    x, w, _ = clip
    lift_sequence(x, dictionary, weights=w, sweeps=1)
    lift_sequence(x, dictionary, weights=w, sweeps=1, start_tol=1e-3)
    lift_sequence(x, dictionary, weights=w, sweeps=1, tol=1e-5)
    lift_sequence(x, dictionary, weights=w, smoothness=0.0)
    assert seen == [SEQUENCE_START_TOL, 1e-3, 1e-5, "default"] and SEQUENCE_START_TOL == 1e-4


@pytest.mark.parametrize("kwargs, match", [
    ({"x2d": np.ones((2, 15))}, r"shape \(T, 2, P\)"),
    ({"x2d": np.ones((4, 15, 2))}, r"looks like \(F, P, 2\)"),
    ({"x2d": np.full((4, 2, 15), np.nan)}, "NaN"),
    ({"smoothness": -1.0}, "smoothness must be a finite number >= 0"),
    ({"fps": 0.0}, "fps must be a positive number"),
    ({"x2d": [np.ones((4, 2, 15))], "weights": np.ones((4, 15))}, "weights must be a list"),
    ({"x2d": []}, "empty list"),
    ({"method": "convex"}, "method 'sdm' or 'sr'"),
    ({"sweeps": 0}, "sweeps must be a positive integer"),
    ({"start_tol": -1.0}, "start_tol must be a finite number >= 0"),
])
def test_bad_input(dictionary, kwargs, match):
    kwargs = dict(kwargs)
    x = kwargs.pop("x2d", np.random.default_rng(0).random((4, 2, 15)))
    with pytest.raises(ValueError, match=match):
        lift_sequence(x, dictionary, **kwargs)


@pytest.mark.slow
@pytest.mark.shared
def test_quick_temporal_benchmark(shared_dir, tmp_path, monkeypatch):
    import json
    import sys
    from pathlib import Path

    monkeypatch.setenv("SDM_SHARED", str(shared_dir))
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    import temporal as bench

    out = tmp_path / "temporal"
    assert bench.main(["--quick", "--out", str(out)]) == 0
    doc = json.loads(out.with_suffix(".json").read_text())
    rows = doc["results"][0]["methods"]
    assert set(rows) == {"lift", "lift + One Euro", "lift + Savitzky-Golay", "lift_sequence"}
    assert rows["lift_sequence"]["accel"] < rows["lift"]["accel"]
    assert doc["throughput"]["lift_sequence"] > 0
    assert out.with_name("temporal_trajectory.png").stat().st_size > 10_000
    assert "| lift_sequence |" in out.with_suffix(".md").read_text()
