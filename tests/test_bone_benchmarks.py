"""benchmarks/bone_prior.py, bone_diagnosis.py, depth_order.py, bone_prior_default.py and
mirror_default.py: quick
runs on the real Human3.6M files (skip without ../shared; slow: they learn a K = 16 dictionary)
write finite rows for every prior, a weight or threshold chosen from the grid, and the
oracles."""

from __future__ import annotations

import json

import numpy as np
import pytest

from benchmarks import bone_diagnosis, bone_prior, bone_prior_default, depth_order, mirror_default
from sdm_jax import Dictionary
from sdm_jax.cli import main as sdm


@pytest.fixture(scope="module")
def small(shared_dir, tmp_path_factory):
    data = shared_dir / "data" / "h36m" / "positions_3d_10hz.npz"
    if not data.is_file():
        pytest.skip("h36m/positions_3d_10hz.npz missing in the shared folder")
    out = tmp_path_factory.mktemp("bones") / "h36m_k16.npz"
    assert sdm(["learn", "--protocol", "h36m", "--data", str(data), "--subjects", "S1",
                "--K", "16", "--steps", "30", "--quiet", "--out", str(out)]) == 0
    return shared_dir / "data", out


@pytest.mark.slow
def test_bone_prior_quick_run(small, tmp_path):
    root, dic = small
    out = tmp_path / "bone_prior.json"
    assert bone_prior.main(["--dictionary", f"small={dic}", "--data-root", str(root),
                            "--frames", "16", "--out", str(out)]) == 0
    doc = json.loads(out.read_text())
    e = doc["dictionaries"]["small"]
    assert {r["prior"] for r in e["validation_S8"]} == set(bone_prior.PRIORS)
    assert set(e["chosen_weight"].values()) - {None} <= set(bone_prior.WEIGHTS)
    assert {(r["prior"], r["init"]) for r in e["test_S9"]} == {
        (p, i) for p in bone_prior.PRIORS for i in ("mean", "multistart")}
    rows = e["validation_S8"] + e["test_S9"] + doc["shipped_default"]["rows"]
    assert all(r["frames"] == 16 and 1.0 < r["action_average_mm"] < 300.0 for r in rows)
    np.testing.assert_allclose(sum(doc["training_proportions"]), 1.0, atol=1e-4)
    md = out.with_suffix(".md").read_text()
    assert "| sequence |" in md and "Human3.6M S9" in md and out.with_suffix(".png").is_file()


@pytest.mark.slow
def test_bone_diagnosis_quick_run(small, tmp_path):
    root, dic = small
    out = tmp_path / "diag.json"
    assert bone_diagnosis.main(["--dictionary", str(dic), "--data-root", str(root),
                                "--frames", "16", "--out", str(out)]) == 0
    doc = json.loads(out.read_text())
    # Human3.6M skeletons are symmetric (to float32 rounding of the mocap file)
    assert doc["frames"] == 16 and doc["asymmetry_percent"]["truth"] < 0.01
    assert all(0.0 < v < 300.0 for v in doc["oracles_pa_mpjpe_mm"].values())
    assert set(doc["proportions_from_training_mean_percent"]) == {"S1", "S5", "S6", "S7", "S8",
                                                                  "S9"}
    with pytest.raises(SystemExit, match="training subjects"):
        bone_diagnosis.main(["--dictionary", str(dic), "--subject", "S5"])


@pytest.mark.slow
def test_depth_order_quick_run(small, tmp_path):
    root, dic = small
    with_judge = tmp_path / "judged.npz"
    assert sdm(["learn-start", "--protocol", "h36m", "--data",
                str(root / "h36m" / "positions_3d_10hz.npz"), "--dictionary", str(dic),
                "--subjects", "S1", "--max-frames", "400", "--steps", "30", "--quiet",
                "--out", str(with_judge)]) == 0
    out = tmp_path / "depth_order.json"
    assert depth_order.main(["--dictionary", str(with_judge), "--data-root", str(root),
                             "--frames", "16", "--out", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert doc["chosen_threshold"] in depth_order.THRESHOLDS
    assert {(r["init"], r["prior"], r["threshold"]) for r in doc["test_S9"]} == {
        (i, p, t) for i in ("mean", "auto") for p in depth_order.PRIORS
        for t in (None, doc["chosen_threshold"])}
    rows = doc["validation_S8"] + doc["test_S9"]
    assert all(r["frames"] == 16 and 1.0 < r["action_average_mm"] < 300.0 for r in rows)
    assert "| learned start | sequence |" in out.with_suffix(".md").read_text()
    assert out.with_suffix(".png").is_file()
    with pytest.raises(SystemExit, match="no depth-order network"):
        depth_order.main(["--dictionary", str(dic), "--data-root", str(root)])
    assert doc["validation_dictionary"]["subjects"]["atoms"] == ["S1"]
    d = Dictionary.load(with_judge)
    on_s8 = d.with_depth_order(d.depth_order, {**d.metadata["depth_order"], "subjects": ["S8"]})
    with pytest.raises(SystemExit, match="depth-order network saw S8"):
        depth_order.main(["--dictionary", str(on_s8.save(tmp_path / "s8.npz")),
                          "--data-root", str(root)])
    # atoms learned on S8 disqualify the validating dictionary, given or by default
    atoms_s8 = d.with_metadata(recipe={**d.metadata["recipe"], "subjects": ["S1", "S8"]})
    atoms_s8.save(tmp_path / "atoms_s8.npz")
    with pytest.raises(SystemExit, match="atoms saw S8"):
        depth_order.main(["--dictionary", str(tmp_path / "atoms_s8.npz"),
                          "--data-root", str(root)])
    with pytest.raises(SystemExit, match="atoms saw S8"):
        depth_order.main(["--dictionary", str(with_judge), "--validation-dictionary",
                          str(tmp_path / "atoms_s8.npz"), "--data-root", str(root)])


@pytest.mark.slow
def test_bone_prior_default_quick_run(small, tmp_path):
    root, dic = small
    out = tmp_path / "default.json"
    argv = ["--validation-dictionary", str(dic), "--data-root", str(root), "--frames", "16",
            "--work", str(tmp_path / "work"), "--quick", "--out", str(out)]
    assert bone_prior_default.main(argv) == 0
    doc = json.loads(out.read_text())
    assert set(doc["sets"]) == {"Human3.6M S8", "HumanEva-I Train/S3", "CMU held-out train takes"}
    for rows in doc["sets"].values():
        assert {(r["init"], r["prior"]) for r in rows} == {
            (i, p) for i in bone_prior_default.INITS for p in bone_prior_default.PRIORS}
        # auto applies the learned dictionaries' recorded proportions; none applies nothing
        assert all(r["applied"] == ("dictionary" if r["prior"] == "auto" else None)
                   for r in rows)
        assert all(0 < r["frames"] <= 16 and 1.0 < r["action_average_mm"] < 300.0 for r in rows)
    # the CMU validation takes: every fourth train take of each action (72 in the data copy)
    held = doc["cmu_held_out"]
    assert 0 < len(held) <= 72 // 4 and all(k.count("/") == 1 for k in held)
    md = out.with_suffix(".md").read_text()
    assert "| Human3.6M S8 | 16 | learned |" in md and out.with_suffix(".png").is_file()
    seen = tmp_path / "seen.npz"
    Dictionary.load(dic).with_metadata(recipe={"subjects": ["S1", "S8"]}).save(seen)
    with pytest.raises(SystemExit, match="saw S8"):
        bone_prior_default.main(["--validation-dictionary", str(seen), "--data-root", str(root)])


@pytest.mark.slow
def test_mirror_default_quick_run(small, tmp_path):
    root, dic = small
    out = tmp_path / "mirror.json"
    argv = ["--validation-dictionary", str(dic), "--mirrored-validation-dictionary", str(dic),
            "--data-root", str(root), "--frames", "16", "--work", str(tmp_path / "work"),
            "--quick", "--out", str(out)]
    assert mirror_default.main(argv) == 0
    doc = json.loads(out.read_text())
    assert set(doc["sets"]) == {"Human3.6M S8", "HumanEva-I Train/S3", "CMU held-out train takes"}
    for rows in doc["sets"].values():
        assert {(r["training"], r["init"], r["flip_average"]) for r in rows} == {
            (t, i, f) for t in mirror_default.TRAINING for i in mirror_default.INITS
            for f in mirror_default.FLIPS}
        assert all(r["applied"] is r["flip_average"] for r in rows)
        assert all(0 < r["frames"] <= 16 and 1.0 < r["action_average_mm"] < 300.0 for r in rows)
    # the mirrored HumanEva and CMU dictionaries were learned with mirror images, the plain not
    recipe = lambda k: Dictionary.load(doc["dictionaries"][k]).metadata["recipe"]["mirror"]
    assert recipe("HumanEva-I Train/S3, mirrored") and not recipe("HumanEva-I Train/S3")
    assert recipe("CMU held-out train takes, mirrored") and not recipe("CMU held-out train takes")
    md = out.with_suffix(".md").read_text()
    assert "| Human3.6M S8 | 16 | learned |" in md and out.with_suffix(".png").is_file()
    seen = tmp_path / "seen.npz"
    Dictionary.load(dic).with_metadata(recipe={"subjects": ["S1", "S8"]}).save(seen)
    with pytest.raises(SystemExit, match="saw S8"):
        mirror_default.main(["--validation-dictionary", str(dic),
                             "--mirrored-validation-dictionary", str(seen),
                             "--data-root", str(root)])
