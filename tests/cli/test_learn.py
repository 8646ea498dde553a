"""``sdm learn``: the handler runs, its defaults are the protocol's recipe, and the output
records the recipe's tuned solver weights."""

from __future__ import annotations

import json

import numpy as np
import pytest

from sdm_jax import Dictionary, io, lift, mirror, uses_flip_average
from sdm_jax.cli import build_parser, main
from sdm_jax.cli.learn import settings
from sdm_jax.data.cmu import CMU15_INDICES, NUM_JOINTS
from sdm_jax.dictionary import resolve_hyperparameters
from sdm_jax.lift import BONE_WEIGHTS
from sdm_jax.recipes import FLIP_AVERAGE, LEARN_RECIPES, MIRROR, TUNED


@pytest.fixture(scope="module")
def tiny_cmu(tmp_path_factory, example):
    """A CMU-layout ``positions_3d.npz`` (38 joints, metres, z up) of two short train
    sequences made from the shipped example, and one test sequence that must not be read."""
    _, gt = example
    world = np.swapaxes(gt / 1000.0, 1, 2)[:, :, [0, 2, 1]] * [1, 1, -1]     # (F, 15, 3)
    full = np.repeat(world[:, :1], NUM_JOINTS, axis=1)
    full[:, list(CMU15_INDICES)] = world
    rng = np.random.default_rng(0)
    seqs = {"train/walking/a": full, "train/walking/b": full[::-1] + rng.normal(0, 0.01,
                                                                                 full.shape),
            "test/walking/c": full * np.nan}
    path = tmp_path_factory.mktemp("cmu") / "positions_3d.npz"
    np.savez(path, **{k: v.astype(np.float32) for k, v in seqs.items()})
    return path


def test_learn(sdm, tiny_cmu, tmp_path, example):
    out = tmp_path / "d.npz"
    text = sdm("learn", "--protocol", "cmu", "--data", tiny_cmu, "--every", 1, "--K", 8,
               "--steps", 5, "--batch-size", 16, "--out", out, "--quiet").stdout
    F = example[0].shape[0]
    assert f"cmu positions_3d.npz: train; 2 sequences, every frame, {2 * F} poses" in text
    d = Dictionary.load(out)
    assert (d.K, d.Kv, d.skeleton) == (8, 8, "cmu15")
    meta = d.metadata
    rec = LEARN_RECIPES["cmu"]
    assert meta["gamma"] == rec["gamma"] and meta["eta"] == rec["eta"] and meta["steps"] == 5
    assert meta["recipe"]["learning_rate"] == rec["learning_rate"]
    assert meta["normalisation"]["frame_skeleton"] == "cmu15"
    assert np.shape(meta["normalisation"]["mean_shape"]) == (3, 15)
    assert 0 < meta["final_objective"] < 1.0 and np.isfinite(meta["final_rms"])
    assert d.hyperparameters == {"alpha": TUNED["cmu"][0], "beta": TUNED["cmu"][1],
                                 "source": "recipe: reproduction's tuned values for cmu"}
    assert resolve_hyperparameters(d) == TUNED["cmu"]
    # it records its poses' bone proportions, so lifting with it applies the bone prior by
    # default (--bone-prior auto); none lifts with the SDM alone
    props = meta["normalisation"]["bone_proportions"]
    assert len(props) == 14 and abs(sum(props) - 1.0) < 1e-4
    np.save(tmp_path / "x.npy", example[0][:6].astype(np.float32))
    poses = {}
    for prior in ("auto", "none"):
        assert main(["lift", str(tmp_path / "x.npy"), "--dictionary", str(out), "--bone-prior",
                     prior, "--out", str(tmp_path / f"{prior}.npz"), "--quiet"]) == 0
        poses[prior] = io.load(tmp_path / f"{prior}.npz")
    assert poses["auto"].metadata["bone_prior"] == {"prior": "dictionary",
                                                    "weight": BONE_WEIGHTS["population"]}
    assert "bone_prior" not in poses["none"].metadata
    assert np.abs(poses["auto"].pose3d - poses["none"].pose3d).max() > 1e-3
    # sdm eval with no flags, through the console script: the same default, said and recorded
    text = sdm("eval", "--protocol", "cmu", "--data", tiny_cmu, "--split", "train",
               "--dictionary", out, "--max-frames", 12, "--out", tmp_path / "r.json",
               "--no-progress").stdout
    assert f"bone prior dictionary (weight {BONE_WEIGHTS['population']:g})" in text
    r = json.loads((tmp_path / "r.json").read_text())
    assert r["settings"]["bone_prior_applied"] == "dictionary" and r["frames"] == 12
    assert 0.0 < r["pa_mpjpe_mm"] < 150.0


def test_learn_defaults_are_the_recipe(capsys):
    args = build_parser().parse_args(["learn", "--protocol", "h36m", "--data", "x.npz",
                                      "--out", "d.npz"])
    r = settings(args)
    assert (r["K"], r["gamma"], r["learning_rate"], r["steps"], r["batch_size"]) == \
        (258, 0.1, 3e-3, 300, 512)
    assert r["subjects"] == ["S1", "S5", "S6", "S7", "S8"]
    assert (r["mirror"], r["flip_average"]) == (False, True)
    for protocol, want in (("humaneva", (True, True)), ("cmu", (False, False))):
        a = build_parser().parse_args(["learn", "--protocol", protocol, "--data", "x.npz",
                                       "--out", "d.npz"])
        assert (settings(a)["mirror"], settings(a)["flip_average"]) == want
    a = build_parser().parse_args(["learn", "--protocol", "humaneva", "--data", "x.npz",
                                   "--out", "d.npz", "--no-mirror"])
    assert settings(a)["mirror"] is False
    args = build_parser().parse_args(["learn", "--protocol", "cmu", "--data", "x.npz",
                                      "--out", "d.npz", "--gamma", "0.2", "--K", "20"])
    r = settings(args)
    assert (r["K"], r["gamma"], r["every"]) == (20, 0.2, 4)
    with pytest.raises(SystemExit):
        build_parser().parse_args(["learn", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "--gamma GAMMA l1 weight on the sparse codes (default: h36m 0.1, humaneva 0.01, " \
           "cmu 0.01)" in text
    assert "h36m 258, humaneva 168, cmu 158" in text


def test_learn_bad_data(tmp_path, capsys):
    assert main(["learn", "--protocol", "cmu", "--data", str(tmp_path / "none.npz"), "--out",
                 str(tmp_path / "d.npz")]) == 2
    assert "sdm learn: error: cmu data file not found" in capsys.readouterr().err


def test_learn_with_jittered_joint_definitions(sdm, tiny_cmu, tmp_path, example):
    out = tmp_path / "j.npz"
    text = sdm("learn", "--protocol", "cmu", "--data", tiny_cmu, "--every", 1, "--K", 8,
               "--steps", 5, "--batch-size", 16, "--jitter-definitions", 2, "--out", out,
               "--quiet").stdout
    F = example[0].shape[0]
    assert (f"{2 * F} poses, skeleton cmu15; plus 2 copies under random joint definitions (sdm_jax.augment), "
            f"{6 * F} poses") in text
    meta = Dictionary.load(out).metadata
    assert meta["recipe"]["definition_copies"] == 2
    assert meta["normalisation"]["num_poses"] == 6 * F
    assert 0 < meta["final_objective"] < 1.0
    assert LEARN_RECIPES["cmu"]["definition_copies"] == 0


def test_learn_with_mirror_images_and_the_flip_average(sdm, tiny_cmu, tmp_path, example):
    """``sdm learn --mirror`` doubles the poses and records it with the recipe's flip average
    (off for cmu, so ``auto`` is off); ``sdm lift`` / ``sdm eval --flip-average on`` average
    every frame with its mirror image's lift (said, recorded, and equal to the two lifts done
    by hand)."""
    out = tmp_path / "m.npz"
    text = sdm("learn", "--protocol", "cmu", "--data", tiny_cmu, "--every", 1, "--K", 8,
               "--steps", 5, "--batch-size", 16, "--mirror", "--out", out, "--quiet").stdout
    F = example[0].shape[0]
    assert f"{2 * F} poses, skeleton cmu15; plus their mirror images, {4 * F} poses" in text
    d = Dictionary.load(out)
    rec = d.metadata["recipe"]
    assert rec["mirror"] is True and d.metadata["normalisation"]["num_poses"] == 4 * F
    assert rec["flip_average"] is FLIP_AVERAGE["cmu"] is False
    assert (MIRROR["cmu"], LEARN_RECIPES["cmu"]["mirror"]) == (False, False)
    assert not uses_flip_average(d) and uses_flip_average(d, "sdm", True)
    np.save(tmp_path / "x.npy", example[0][:6].astype(np.float32))
    text = sdm("lift", tmp_path / "x.npy", "--dictionary", out, "--flip-average", "on",
               "--out", tmp_path / "on.npz").stdout
    assert "averaged with the mirror image" in text
    on = io.load(tmp_path / "on.npz")
    assert on.metadata["flip_average_applied"] is True
    own = lift(example[0][:6], d)
    twin = lift(mirror(example[0][:6], "cmu15"), d)
    want = 0.5 * (own.pose3d_camera + mirror(twin.pose3d_camera, "cmu15"))
    assert np.abs(want - own.pose3d_camera).max() > 1e-3
    np.testing.assert_allclose(np.swapaxes(on.pose3d, 1, 2), want, rtol=1e-4, atol=1e-2)
    text = sdm("eval", "--protocol", "cmu", "--data", tiny_cmu, "--split", "train",
               "--dictionary", out, "--max-frames", 12, "--flip-average", "on", "--out",
               tmp_path / "r.json", "--no-progress").stdout
    assert "averaged with the mirror image" in text
    r = json.loads((tmp_path / "r.json").read_text())
    assert r["settings"]["flip_average_applied"] is True and 0.0 < r["pa_mpjpe_mm"] < 150.0
