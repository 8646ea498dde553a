"""benchmarks/reproduce.py: its helpers against known answers, and a smoke run of the entry point.

The smoke run learns tiny dictionaries on the real CMU data (skips without ../shared) and is
marked slow (minutes on a 2-core CPU, mostly JIT compilation).
"""

from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from benchmarks import reproduce as rp
from sdm_jax.camera import body_frame
from sdm_jax.dictionary import Dictionary
from sdm_jax.skeletons import get_skeleton


def _tilted_dictionary(seed=0):
    """The shipped cmu15 SDM dictionary turned by a random rotation, metadata without
    ``vertical_axis`` (what learn_dictionary wrote before the body-frame convention)."""
    d = Dictionary.default("sdm")
    Q = Rotation.random(random_state=seed).as_matrix()
    d = d.rotated(Q)
    meta = {k: v for k, v in d.metadata.items() if k != "vertical_axis"}
    return Dictionary.from_arrays(np.asarray(d.Bu), np.asarray(d.Bv), skeleton=d.skeleton,
                                  metadata=meta)


def test_canonical_frame_puts_the_mean_shape_upright_and_rotates_every_atom():
    d = _tilted_dictionary(3)
    c = rp.canonical_frame(d)
    assert c.metadata["vertical_axis"] == 1
    mean = np.asarray(c.metadata["normalisation"]["mean_shape"])
    # In the canonical frame the body frame of the mean shape is the identity.
    np.testing.assert_allclose(body_frame(mean, get_skeleton("cmu15").keys), np.eye(3),
                               atol=1e-5)
    Q = np.asarray(c.metadata["body_frame_rotation"])
    np.testing.assert_allclose(np.linalg.det(Q), 1.0, atol=1e-6)
    np.testing.assert_allclose(np.asarray(c.Bu), np.einsum("ij,kjp->kip", Q, np.asarray(d.Bu)),
                               atol=1e-5)
    np.testing.assert_allclose(np.asarray(c.Bv), np.einsum("ij,kjp->kip", Q, np.asarray(d.Bv)),
                               atol=1e-5)
    # Idempotent: a dictionary that declares its vertical axis is returned as it is.
    assert rp.canonical_frame(c) is c


def test_oracle_cameras_recover_planted_rotations():
    d = rp.canonical_frame(_tilted_dictionary(1))
    mean = np.asarray(d.metadata["normalisation"]["mean_shape"])
    Qs = Rotation.random(5, random_state=7).as_matrix()
    scale = np.array([10.0, 250.0, 1.0, 3.0, 900.0])
    gt = np.einsum("fij,jp->fip", Qs, mean) * scale[:, None, None] + 5.0   # any offset, scale
    R = rp.oracle_cameras(SimpleNamespace(gt3d=gt), d)
    assert R.shape == (5, 2, 3)
    np.testing.assert_allclose(R, Qs[:, :2], atol=1e-6)


def test_cache_key_depends_on_data_and_every_setting():
    rng = np.random.default_rng(0)
    D = rng.standard_normal((20, 3, 15)).astype(np.float32)
    base = {"method": "sdm", "K": 8, "steps": 10}
    k = rp._cache_key(D, base)
    assert k == rp._cache_key(D.copy(), dict(base))
    assert k != rp._cache_key(D, {**base, "K": 9})
    assert k != rp._cache_key(D, {**base, "steps": 11})
    D2 = D.copy()
    D2[3, 1, 4] += 1e-3
    assert k != rp._cache_key(D2, base)


def test_quick_flag_sets_small_defaults_and_keeps_explicit_values():
    a = rp.parse_args(["--protocol", "cmu", "--quick"])
    assert (a.max_frames, a.val_frames, a.K, a.steps) == (12, 12, 16, 40)
    b = rp.parse_args(["--protocol", "cmu", "--quick", "--max-frames", "5", "--K", "4"])
    assert (b.max_frames, b.K) == (5, 4)
    c = rp.parse_args(["--protocol", "h36m"])
    assert c.max_frames is None and c.K is None and c.allow_pickle


def test_tuning_ignores_the_identity_start(monkeypatch):
    # (identity, mean-shape, multistart) PA-MPJPE per grid point: the identity start alone would
    # pick (0.1, 1); mean-shape + multistart picks (0.03, 3)
    sdm = {(0.1, 1.0): (90.0, 55.0, 54.0), (0.03, 3.0): (120.0, 52.0, 53.0),
           (0.1, 3.0): (200.0, 200.0, 200.0), (0.03, 1.0): (200.0, 200.0, 200.0)}
    column = {"identity": 0, "mean": 1, "multistart": 2}

    def fake_run(val, dic, method, a, b, init="identity", lift_options=None):
        pa = sdm[(a, b)][column[init]] if method == "sdm" else 60.0 - a
        return {"pa_mpjpe_mm": pa}, None

    monkeypatch.setattr(rp, "run", fake_run)
    grid = {"alpha": [0.1, 0.03], "beta": [1.0, 3.0], "sr_alpha": [0.1, 0.3],
            "convex_lam": [0.03]}
    chosen, points = rp.tune(None, {"sdm": None, "sr": None}, grid, lambda *_: None)
    assert (chosen["alpha"], chosen["beta"]) == (0.03, 3.0)
    assert chosen["sr_alpha"] == 0.3 and chosen["convex_lam"] == 0.03
    assert min(points["sdm"], key=rp.tuning_score)["mean_pa"] == 52.0
    assert {"identity_pa", "mean_pa", "multistart4_pa"} <= set(points["sdm"][0])


def test_method_rows_cover_every_table_method():
    dics = {"sdm": "D_sdm", "sr": "D_sr", "sr2": "D_sr2"}
    spec = rp.method_specs(dics, 0.4, 20.0, 0.03, 0.1)
    assert tuple(spec) == rp.ROWS
    assert spec["SR (2K)"][:2] == ("D_sr2", "sr") and spec["Ours+refined"][4] == "convex"
    assert spec["Ours"][1:] == ("sdm", 0.4, 20.0, "identity")
    assert spec["Zhou (convex)"][1:3] == ("convex", 0.1)


@pytest.mark.slow
def test_quick_reproduction_on_cmu_writes_complete_results(shared_dir, tmp_path):
    out = tmp_path / "results"
    rc = rp.main(["--protocol", "cmu", "--quick", "--data-root", str(shared_dir / "data"),
                  "--out", str(out), "--cache", str(tmp_path / "cache"), "--max-frames", "8"])
    assert rc == 0
    res = json.loads((out / "reproduce_cmu_quick.json").read_text())
    assert res["test_set"]["frames"] == 8
    for h in ("paper", "tuned"):
        assert set(res["results"][h]) == set(rp.ROWS)
        for row in rp.ROWS:
            r = res["results"][h][row]
            assert r["frames"] == 8
            assert 0.0 < r["pa_mpjpe_mm"] < 1e4 and 0.0 < r["n_mpjpe_mm"] < 1e4
    assert res["paper_hyperparameters"]["alpha"] == 1.5
    assert res["timings_s"]["total_s"] > 0 and res["machine"]["cpu_count"] >= 1
    assert len(list((tmp_path / "cache").glob("cmu_*.npz"))) == 3
    md = (out / "reproduce_cmu_quick.md").read_text()
    assert "47.3" in md and "Ours+refined" in md and "Table 4" in md
    assert (out / "reproduce_cmu_quick.png").stat().st_size > 0
    assert (out / "reproduce_cmu_quick_fig5.png").stat().st_size > 0


def test_h36m_test_set_follows_the_given_file_and_subjects(shared_dir):
    root = shared_dir / "data"
    ps = rp.build_set("h36m", root, stride=5, max_frames=6, subjects=["S8"],
                      h36m_file=root / "h36m" / "positions_3d_10hz.npz")
    assert ps.num_frames == 6 and ps.settings["subjects"] == ["S8"]
    assert ps.x2d.shape == (6, 2, 17) and ps.gt3d.shape == (6, 3, 17)
    assert all(str(k).startswith("S8/") for k in ps.keys)


def test_finetune_refuses_what_it_cannot_do(tmp_path):
    d = Dictionary.default("sdm")
    kw = {"alpha": 0.1, "beta": 1.0, "train_frames": 8, "steps": 1, "batch_size": 4,
          "learning_rate": 1e-3, "schedule": "cosine", "seed": 0}
    with pytest.raises(ValueError, match="only h36m"):
        rp.finetune("cmu", d, tmp_path, train_subjects=["train"], **kw)
    with pytest.raises(ValueError, match="test subjects"):
        rp.finetune("h36m", d, tmp_path, train_subjects=["S1", "S9"], **kw)
    with pytest.raises(ValueError, match="schedule"):
        rp.finetune("h36m", d, tmp_path, train_subjects=["S1"], **{**kw, "schedule": "step"})


def test_finetune_or_load_caches_by_atoms_and_settings(tmp_path, monkeypatch):
    start = Dictionary.default("sdm")
    calls = []

    def fake(protocol, dic, data_root, *, alpha, beta, **settings):
        calls.append((alpha, beta, settings))
        out = Dictionary.from_arrays(np.asarray(dic.Bu) * 0.5, np.asarray(dic.Bv),
                                     skeleton=dic.skeleton, metadata={"fine_tuned": settings})
        return out, SimpleNamespace(losses=[50.0, 40.0], wall_s=1.0), 8

    monkeypatch.setattr(rp, "finetune", fake)
    a, rec_a = rp.finetune_or_load("h36m", start, 0.1, 1.0, tmp_path, tmp_path / "c", quick=True)
    b, rec_b = rp.finetune_or_load("h36m", start, 0.1, 1.0, tmp_path, tmp_path / "c", quick=True)
    assert len(calls) == 1 and not rec_a["cached"] and rec_b["cached"]
    assert calls[0][2]["steps"] == rp.FINETUNE_QUICK["steps"]
    np.testing.assert_array_equal(a.Bu, b.Bu)
    np.testing.assert_allclose(b.Bu, np.asarray(start.Bu) * 0.5)
    assert rec_a["loss_first_mm"] == 45.0 and rec_a["train_frames"] == 8
    # another alpha, other starting atoms or the full settings: a new fine-tuning run
    rp.finetune_or_load("h36m", start, 0.2, 1.0, tmp_path, tmp_path / "c", quick=True)
    rp.finetune_or_load("h36m", a, 0.1, 1.0, tmp_path, tmp_path / "c", quick=True)
    rp.finetune_or_load("h36m", start, 0.1, 1.0, tmp_path, tmp_path / "c", quick=False)
    assert len(calls) == 4 and calls[3][2]["steps"] == rp.FINETUNE["h36m"]["steps"]
    assert len(list((tmp_path / "c").glob("h36m_sdm_finetuned_*.npz"))) == 4


def test_finetune_markdown_puts_both_dictionaries_beside_the_paper(tmp_path):
    rows = {label: {"reproduction": {"pa_mpjpe_mm": 50.0 + i, "n_mpjpe_mm": 90.0 + i},
                    "fine-tuned": {"pa_mpjpe_mm": 44.0 + i, "n_mpjpe_mm": 80.0 + i}}
            for i, (label, _) in enumerate(rp.FT_ROWS)}
    res = {"paper": rp.PAPER["h36m"], "finetuned": {
        "record": {"settings": rp.FINETUNE["h36m"], "cached": False, "fit_s": 900.0,
                   "loss_first_mm": 45.0, "loss_last_mm": 38.0},
        "alpha": 0.1, "beta": 1.0, "rows": rows, "dictionary_3d_fit_mm": 18.0}}
    md = "\n".join(rp.finetune_markdown(res))
    assert "| Ours, mean start | 50.0 / 90.0 | 44.0 / 80.0 | 47.7 / 99.5 |" in md
    assert "| Ours+refined | 52.0 / 92.0 | 46.0 / 82.0 | 43.6 / 87.1 |" in md
    assert "| from the true camera | 53.0 / 93.0 | 47.0 / 83.0 | - |" in md
    assert "S1 S5 S6 S7 S8" in md and "15.0 min of fitting" in md and "45.0 -> 38.0" in md
    assert rp.finetune_markdown({"finetuned": None}) == []
    res["protocol"] = "h36m"
    assert rp.finetune_plot(res, tmp_path / "f.png")
    assert (tmp_path / "f.png").stat().st_size > 10_000
    assert not rp.finetune_plot({"finetuned": None}, tmp_path / "g.png")
    assert not (tmp_path / "g.png").exists()
