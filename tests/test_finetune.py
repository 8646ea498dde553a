"""sdm_jax.finetune: test subjects refused, the validation split, the recorded metadata (with
the training loop replaced by a recorder), and one real fine-tuning run on a tiny problem (slow:
compiling the implicit layer's training step takes 1-2 min on 2 cores)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from sdm_jax import Dictionary, nn
from sdm_jax.finetune import (
    FINETUNE_RECIPES,
    TEST_SUBJECTS,
    evenly,
    finetune,
    finetune_recipe,
    subject_of,
    true_cameras,
)
from sdm_jax.protocols import ProtocolSet, build_virtual
from tests._problems import write_tiny_cmu


def _tiny_dictionary(K=6):
    d = Dictionary.default("sdm")
    return Dictionary.from_arrays(d.Bu[:K], d.Bv[:K], skeleton=d.skeleton, metadata=d.metadata)


def _frames(keys_frames, name="h36m", seed=0):
    """A ProtocolSet of cmu15 poses: the dictionary's mean shape, deformed and rotated per
    frame; ``keys_frames`` = ``[(sequence key, frames), ...]``. Each frame's gt3d is unique."""
    rng = np.random.default_rng(seed)
    mean = np.asarray(Dictionary.default("sdm").metadata["normalisation"]["mean_shape"])
    keys, gts = [], []
    for key, n in keys_frames:
        for _ in range(n):
            Y = mean + 0.05 * rng.standard_normal(mean.shape)
            gts.append(Rotation.random(random_state=rng).as_matrix() @ Y * 500.0)
            keys.append(key)
    gt = np.stack(gts)
    F = gt.shape[0]
    lab = lambda v: np.array(v, dtype=object)
    return ProtocolSet(name, "cmu15", gt[:, :2].copy(), gt, np.ones(F), lab(["a"] * F),
                       lab(keys), lab(["c"] * F), {})


class _Recorder:
    """Stands in for :func:`sdm_jax.nn.fit`: records its arguments, returns the start layer."""

    def __init__(self, checkpoints=((0, 5.0), (100, 3.0), (200, 4.0))):
        self.calls, self.checkpoints = [], list(checkpoints)

    def __call__(self, layer, x2d, gt3d, **kw):
        self.calls.append({"x2d": x2d, "gt3d": gt3d, **kw})
        val = self.checkpoints if kw.get("validation") is not None else []
        best = int(min(val, key=lambda kv: kv[1])[0]) if val else kw["steps"]
        return nn.FitResult(layer=layer, losses=[9.0] * kw["steps"], wall_s=0.1,
                            validation=val, best_step=best)


@pytest.fixture
def recorder(monkeypatch):
    rec = _Recorder()
    monkeypatch.setattr(nn, "fit", rec)
    return rec


H36M = [(f"{s}/act{i}", 5) for s in ("S1", "S5", "S6", "S7", "S8") for i in range(4)]


def test_test_subjects_are_refused_before_any_data_is_read(tmp_path):
    d = _tiny_dictionary()
    missing = tmp_path / "none.npz"          # never opened: the refusal comes first
    with pytest.raises(ValueError, match="S9 and S11 are the Human3.6M test subjects"):
        finetune(d, missing, protocol="h36m", subjects=["S1", "S9"])
    with pytest.raises(ValueError, match="test subjects.*validation"):
        finetune(d, missing, protocol="h36m", validation=["S11"])
    with pytest.raises(ValueError, match="CMU test split"):
        finetune(d, missing, protocol="cmu", subjects=["train", "test"])
    with pytest.raises(ValueError, match="HumanEva-I test"):
        finetune(d, missing, protocol="humaneva", subjects=["Validate/S1"])
    with pytest.raises(ValueError, match="both training and validation"):
        finetune(d, missing, protocol="h36m", subjects=["S1", "S8"], validation=["S8"])
    with pytest.raises(ValueError, match="schedule"):
        finetune(d, missing, protocol="h36m", schedule="step")
    with pytest.raises(ValueError, match="protocol is required"):
        finetune(d, missing)
    assert TEST_SUBJECTS["h36m"] == ("S9", "S11")


def test_test_subjects_pass_with_the_override(recorder):
    ps = _frames([("S9/a", 4), ("S9/b", 4), ("S1/c", 4)])
    _, rep = finetune(_tiny_dictionary(), ps, subjects=["S9"], validation=None, steps=2,
                      allow_test_subjects=True, progress=False)
    assert rep.train_subjects == ["S9"] and rep.train_frames == 8
    np.testing.assert_allclose(recorder.calls[0]["gt3d"], ps.gt3d[:8], rtol=1e-6)
    assert subject_of("h36m", "S9/a") == "S9" and subject_of("humaneva", "Train/S1/Jog") == \
        "Train/S1"


def test_the_fraction_split_holds_out_whole_sequences(recorder):
    ps = _frames(H36M)                                         # 20 sequences of 5 frames
    _, rep = finetune(_tiny_dictionary(), ps, validation=0.25, val_frames=7, steps=3,
                      batch_size=2, progress=False)
    call = recorder.calls[0]
    G, (vx, vg, vr) = call["gt3d"], call["validation"]
    held = rep.validation_sequences
    assert len(held) == 5 and set(held) <= {k for k, _ in H36M}      # round(0.25 * 20)
    # every training frame comes from another sequence than every validation frame
    train_rows = {g.tobytes() for g in G}
    is_held = np.isin(ps.keys, held)
    assert G.shape[0] == 75 == rep.train_frames and not (
        {g.astype(G.dtype).tobytes() for g in ps.gt3d[is_held]} & train_rows)
    # 7 of the 25 held-out frames, evenly spaced, started from their true cameras
    expect = evenly(ps.take(np.flatnonzero(is_held)), 7)
    assert vx.shape == (7, 2, 15) == (rep.val_frames, 2, 15)
    np.testing.assert_allclose(vg, expect.gt3d, rtol=1e-6)
    np.testing.assert_allclose(np.einsum("fij,fkj->fik", vr, vr), np.tile(np.eye(2), (7, 1, 1)),
                               atol=1e-5)
    assert "5 of the 20 training sequences" in rep.validation
    # the same seed draws the same sequences; the recipe's steps unless given
    _, again = finetune(_tiny_dictionary(), ps, validation=0.25, steps=3, progress=False)
    assert again.validation_sequences == held


def test_validation_subjects_are_held_out_of_the_training_subjects(recorder):
    ps = _frames(H36M)
    _, rep = finetune(_tiny_dictionary(), ps, validation=["S8"], subjects=None, steps=2,
                      progress=False)
    # the frames' S1 S5 S6 S7 S8, less S8
    assert rep.train_subjects == ["S1", "S5", "S6", "S7"] and rep.train_frames == 80
    assert "held-out subjects S8, 20 evenly spaced frames" in rep.validation
    vg = recorder.calls[0]["validation"][1]
    np.testing.assert_allclose(vg, ps.gt3d[80:], rtol=1e-6)


def test_given_validation_frames_must_come_from_other_sequences(recorder):
    ps = _frames(H36M)
    val = ps.take(np.flatnonzero(ps.keys == "S8/act0"))
    _, rep = finetune(_tiny_dictionary(), ps, subjects=["S1", "S5"], validation=val, steps=2,
                      progress=False)
    assert rep.val_frames == 5 and rep.validation == "5 given frames of S8"
    np.testing.assert_allclose(recorder.calls[0]["validation"][1], val.gt3d, rtol=1e-6)
    with pytest.raises(ValueError, match="share 1 sequence"):
        finetune(_tiny_dictionary(), ps, subjects=["S1", "S8"], validation=val, steps=2,
                 progress=False)


def test_missing_subjects_are_named(recorder):
    ps = _frames([("S1/a", 2), ("S5/b", 2), ("S9/c", 2)])
    with pytest.raises(ValueError, match=r"no \['S6', 'S7'\]"):
        finetune(_tiny_dictionary(), ps, subjects=["S1", "S6", "S7"], validation=None, steps=1,
                 progress=False)
    with pytest.raises(ValueError, match="test subjects"):     # S9 is among the frames' own
        finetune(_tiny_dictionary(), ps, validation=None, steps=1, progress=False)
    with pytest.raises(ValueError, match="a fraction"):
        finetune(_tiny_dictionary(), ps, validation=True, steps=1, progress=False)


def test_output_records_settings_and_the_solver_weights(recorder):
    ps = _frames([("S1/a", 6), ("S5/b", 6)])
    d = _tiny_dictionary().with_hyperparameters(0.05, 2.0, source="test")
    out, rep = finetune(d, ps, subjects=["S1", "S5"], validation=0.5, steps=4, batch_size=3,
                        learning_rate=2e-3, schedule="constant", progress=False)
    hp = out.hyperparameters
    assert (hp["alpha"], hp["beta"]) == (0.05, 2.0) == (rep.alpha, rep.beta)
    assert hp["source"].startswith("sdm finetune: h36m, 4 steps on 6 frames of S1 S5")
    ft = out.metadata["fine_tuned"]
    assert ft["steps"] == 4 and ft["batch_size"] == 3 and ft["learning_rate"] == 2e-3
    assert ft["schedule"] == "constant" and ft["train_frames"] == 6 and ft["val_frames"] == 6
    assert ft["best_step"] == 100 == rep.best_step       # the recorder's argmin checkpoint
    assert out.metadata["normalisation"] == d.metadata["normalisation"]
    call = recorder.calls[0]
    assert call["learning_rate"] == 2e-3 and call["batch_size"] == 3 and not call["train_hyper"]
    assert rep.validation_start == 5.0 and rep.validation_best == 3.0
    assert rep.to_dict()["checkpoints"] == [[0, 5.0], [100, 3.0], [200, 4.0]]
    # the recipe supplies whatever is not given, and a cosine schedule becomes an optax schedule
    finetune(d, ps, subjects=["S1", "S5"], validation=None, progress=False)
    call = recorder.calls[1]
    r = FINETUNE_RECIPES["h36m"]
    assert call["steps"] == r["steps"] == finetune_recipe("h36m")["steps"]
    assert callable(call["learning_rate"])
    assert call["learning_rate"](0) == pytest.approx(r["learning_rate"])
    assert call["validation"] is None


def test_virtual_cameras_train_on_3d_alone(recorder, tmp_path):
    """cameras='virtual': the training and validation 2D are the poses seen by random cameras
    (the 2D is the orthographic projection of the camera-frame truth), recorded in the output;
    a ProtocolSet (2D made already) or a cameras.h5 outside h36m is refused."""
    path = write_tiny_cmu(tmp_path / "positions_3d.npz")
    d = _tiny_dictionary()
    out, rep = finetune(d, path, protocol="cmu", cameras="virtual", validation=0.34, steps=2,
                        progress=False)
    call = recorder.calls[0]
    X, G, R0 = call["x2d"], call["gt3d"], call["R0"]
    pool = build_virtual("cmu", path, subjects=["train"], seed=0)
    # one of the three 16-frame sequences held out; every pose of the rest, four views each
    assert rep.train_frames == X.shape[0] == 4 * 2 * 16 and rep.val_frames == 4 * 16
    np.testing.assert_allclose(X, G[:, :2], rtol=1e-6)
    kept = ~np.isin(pool.keys, rep.validation_sequences)
    np.testing.assert_allclose(G, pool.gt3d[kept], rtol=1e-6)
    vx, vg, _ = call["validation"]
    np.testing.assert_allclose(vx, vg[:, :2], rtol=1e-6)
    np.testing.assert_allclose(np.einsum("fij,fkj->fik", R0, R0),
                               np.tile(np.eye(2), (X.shape[0], 1, 1)), atol=1e-5)
    ft = out.metadata["fine_tuned"]
    assert ft["cameras"] == "virtual" == rep.settings["cameras"]
    assert ft["virtual_cameras"] == {"views_per_pose": 4, "elevation_deg": [-15.0, 30.0],
                                     "roll_deg": [-10.0, 10.0], "noise_std_mm": 0.0, "seed": 0,
                                     "jitter_definitions": False,
                                     "camera": "virtual orthographic", "distance_m": None,
                                     "off_axis_deg": None, "mirror": False}
    assert ft["distance_m"] is None == rep.settings["distance_m"]      # CMU's recipe
    # the dataset's own 2D (CMU: the orbit) is another set of frames
    _, rep2 = finetune(d, path, protocol="cmu", cameras="dataset", validation=0.34, steps=2,
                       progress=False)
    assert rep2.train_frames == 2 * 16 and rep2.settings["cameras"] == "dataset"
    with pytest.raises(ValueError, match="needs the 3D file"):
        finetune(d, _frames(H36M), cameras="virtual", steps=1, progress=False)
    with pytest.raises(ValueError, match="applies to h36m only"):
        finetune(d, path, protocol="cmu", cameras=tmp_path / "cameras.h5", steps=1,
                 progress=False)
    with pytest.raises(ValueError, match=r"\['views'\] do not apply to virtual cameras"):
        finetune(d, path, protocol="cmu", cameras="virtual", build_options={"views": [1]},
                 steps=1, progress=False)


def test_true_cameras_recover_planted_rotations():
    d = _tiny_dictionary()
    mean = np.asarray(d.metadata["normalisation"]["mean_shape"])
    Q = Rotation.random(5, random_state=1).as_matrix()
    R = true_cameras(np.einsum("fij,jp->fip", Q, mean) * 300.0, d)
    np.testing.assert_allclose(R, Q[:, :2], atol=1e-9)
    bare = Dictionary.from_arrays(d.Bu, d.Bv, skeleton="cmu15")
    with pytest.raises(ValueError, match="start='identity'"):
        true_cameras(np.zeros((1, 3, 15)), bare)


@pytest.mark.slow
def test_a_few_steps_lower_the_validation_loss_and_keep_the_best_checkpoint():
    # a start dictionary made worse by noise in its atoms; validation on other sequences
    rng = np.random.default_rng(0)
    d0 = _tiny_dictionary(K=6)
    noisy = Dictionary.from_arrays(np.asarray(d0.Bu) + 0.2 * rng.standard_normal(d0.Bu.shape),
                                   d0.Bv, skeleton="cmu15", metadata=d0.metadata)
    # 24 training and 8 validation frames, batches of 4, Adam at 0.02: the shapes and settings
    # of the console-script run in tests/cli/test_finetune.py, so whichever of the two runs
    # second loads the compiled training step from the XLA cache instead of compiling it
    ps = _frames([(f"S1/a{i}", 8) for i in range(4)], seed=1)
    out, rep = finetune(noisy, ps, subjects=["S1"], validation=0.25, steps=3, batch_size=4,
                        learning_rate=0.02, schedule="constant", eval_every=1, alpha=0.1,
                        beta=1.0, progress=False)
    steps, losses = zip(*rep.checkpoints)
    assert steps == (0, 1, 2, 3)
    assert rep.best_step == steps[int(np.argmin(losses))]
    assert min(losses) < 0.97 * losses[0], losses
    assert rep.validation_best == min(losses) and len(rep.losses) == 3
    assert not np.allclose(out.Bu, noisy.Bu) and out.K == 6
