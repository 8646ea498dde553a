"""benchmarks/h36m_finetune.py: the report helpers on a known result, the reproduction's
fine-tuning as a call of :func:`sdm_jax.finetune.finetune` with its cache key unchanged, and a
smoke run on the real Human3.6M files (skips without ../shared; slow: it learns a K = 16
dictionary and compiles the implicit layer)."""

from __future__ import annotations

import importlib
import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from benchmarks import h36m_finetune as ft
from benchmarks import reproduce as rp
from sdm_jax import Dictionary

LABELS = ("Ours+refined", "Ours multistart", "from the true camera")


def _result():
    rows = {}
    for i, name in enumerate(("reproduction dictionary", "fine-tuned through the solver")):
        rows[name] = {lb: {"pa_mpjpe_mm": 50.0 - 4 * i + j, "n_mpjpe_mm": 90.0 - 8 * i + j}
                      for j, lb in enumerate(LABELS)}
        rows[name].update(alpha=0.1, beta=1.0, dictionary_3d_fit_mm=15.0 + i,
                          validation_multistart={"pa_mpjpe_mm": 44.0 - i})
    return {"setup": {"train": "S1 S5 S6 S7, all cameras", "train_frames": 100, "test": "x",
                      "test_frames": 10, "val_frames": 5, "steps": 3, "batch_size": 2,
                      "learning_rate": 1e-3, "alpha": 0.1, "beta": 1.0, "train_hyper": False,
                      "jax": "0", "backend": "cpu"},
            "losses": [50.0, 48.0, 47.0], "fit_s": 1.0, "results": rows, "wall_s": 2.0}


def test_markdown_puts_each_method_beside_the_paper(tmp_path):
    md = ft.markdown(_result(), "cmd")
    assert "| Ours+refined | 50.0 / 90.0 | 46.0 / 82.0 | 43.6 / 87.1 |" in md
    assert "| Ours multistart | 51.0 / 91.0 | 47.0 / 83.0 | 47.7 / 99.5 |" in md
    assert "| from the true camera | 52.0 / 92.0 | 48.0 / 84.0 | - |" in md
    assert "fine-tuned through the solver 43.0" in md and "fixed" in md
    assert "Machine:" not in md          # a result without the record: no made-up line
    machine = {"cpu_count": 2, "machine": "x86_64", "platform": "Linux-6", "date": "2026-12-23",
               "git_commit": "abc1234"}
    md = ft.markdown({**_result(), "machine": machine}, "cmd")
    assert "Machine: 2-core x86_64 CPU (Linux-6), 2026-12-23, commit abc1234." in md
    ft.plot(_result(), tmp_path / "p.png")
    assert (tmp_path / "p.png").stat().st_size > 10_000


@pytest.mark.slow
def test_quick_run_writes_finite_results(shared_dir, tmp_path):
    rc = ft.main(["--quick", "--data-root", str(shared_dir / "data"), "--cache", str(tmp_path),
                  "--out", str(tmp_path)])
    assert rc == 0
    out = json.loads((tmp_path / "h36m_finetune_quick.json").read_text())
    assert out["setup"]["quick"] and out["setup"]["K"] == 16 and len(out["losses"]) == 2
    for row in out["results"].values():
        for lb in LABELS:
            assert np.isfinite(row[lb]["pa_mpjpe_mm"]) and row[lb]["pa_mpjpe_mm"] > 0
    assert (tmp_path / "h36m_finetune_quick.md").exists()
    assert (tmp_path / "h36m_finetune_quick.png").exists()


def test_the_reproduction_recipe_and_its_cache_key_are_unchanged():
    # the settings hashed into the cached fine-tuned dictionary's name: the literal values the
    # reproduction has always used, now read from sdm_jax.recipes.FINETUNE_RECIPES
    assert rp.FINETUNE["h36m"] == {"train_subjects": ["S1", "S5", "S6", "S7", "S8"],
                                   "train_frames": 25000, "steps": 1500, "batch_size": 32,
                                   "learning_rate": 1e-3, "schedule": "cosine", "seed": 0}
    settings = {**rp.FINETUNE["h36m"], "alpha": 0.1, "beta": 1.0, "code_version": "0.1.0"}
    # the key the code before sdm_jax.finetune gave these atoms and settings
    assert rp._cache_key(np.arange(6, dtype=np.float32), settings) == "3098fc2066e4859b"


def test_the_reproduction_calls_the_package(monkeypatch):
    calls = []

    def fake(dictionary, data, **kw):
        calls.append((data, kw))
        return dictionary, SimpleNamespace(train_frames=7, losses=[1.0], wall_s=0.5)

    # the module (a package-level re-export of the function would shadow the attribute)
    monkeypatch.setattr(importlib.import_module("sdm_jax.finetune"), "finetune", fake)
    d = Dictionary.default("sdm")
    out, rep, n = rp.finetune("h36m", d, Path("/data"), alpha=0.2, beta=3.0,
                              **rp.FINETUNE["h36m"])
    assert out is d and n == 7 == rep.train_frames
    data, kw = calls[0]
    assert data == Path("/data/h36m/positions_3d_10hz.npz") and kw["protocol"] == "h36m"
    assert kw["validation"] is None and kw["subjects"] == ["S1", "S5", "S6", "S7", "S8"]
    assert (kw["alpha"], kw["beta"], kw["steps"], kw["schedule"]) == (0.2, 3.0, 1500, "cosine")
    with pytest.raises(ValueError, match="only h36m"):
        rp.finetune("cmu", d, Path("/data"), alpha=0.2, beta=3.0, **rp.FINETUNE["h36m"])
