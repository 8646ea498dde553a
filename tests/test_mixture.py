"""benchmarks/mixture.py: k-means on known clusters, and a quick run on the real Human3.6M
files (skip without ../shared; slow: it learns and fine-tunes K = 16 dictionaries)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from benchmarks import mixture
from sdm_jax import Dictionary

REPO = Path(__file__).resolve().parents[1]


def test_kmeans_finds_separated_clusters():
    rng = np.random.default_rng(1)
    centres = np.array([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0]])
    X = np.concatenate([c + rng.normal(size=(50, 2)) for c in centres])
    labels, found = mixture.kmeans(X, 3)
    truth = np.repeat(np.arange(3), 50)
    # each true cluster is one found cluster, whatever its number
    assert all(len(set(labels[truth == k])) == 1 for k in range(3))
    assert len(set(labels)) == 3
    assert np.abs(np.sort(found, axis=0) - np.sort(centres, axis=0)).max() < 1.0
    np.testing.assert_array_equal(mixture.nearest(X, found, chunk=7), labels)


@pytest.mark.slow
def test_mixture_quick_run(shared_dir, tmp_path):
    root = shared_dir / "data"
    if not (root / "h36m" / "positions_3d_10hz.npz").is_file():
        pytest.skip("h36m/positions_3d_10hz.npz missing in the shared folder")
    out = tmp_path / "mixture.json"
    # as its docstring says to run it: a file, not a module
    subprocess.run([sys.executable, "benchmarks/mixture.py", "--data-root", str(root),
                    "--clusters", "2", "--val-frames", "16", "--K", "16", "--learn-steps", "5",
                    "--finetune", "--finetune-steps", "2", "--start", "--start-steps", "2",
                    "--start-views", "200", "--work", str(tmp_path / "work"),
                    "--out", str(out)], cwd=REPO, check=True, timeout=1200)
    doc = json.loads(out.read_text())
    rows = {(r["dictionaries"], r["pipeline"]): r for r in doc["rows"]}
    started = ("one (fine-tuned, start and judge)", "2 clusters (fine-tuned, start and judge)")
    assert set(rows) == {(d, p) for d in ("one (3D-learned)", "2 clusters (3D-learned)",
                                          "one (fine-tuned)", "2 clusters (fine-tuned)")
                         for p in mixture.PIPELINES} | {
        (d, p) for d in started for p in mixture.START_PIPELINES}
    for (d, _), r in rows.items():
        assert np.isfinite(r["chosen"]["action_average"])
        if "clusters" in d:
            for kept in ("chosen", "true_cluster"):
                assert r["oracle"]["frame_mean"] <= r[kept]["frame_mean"] + 1e-9
            assert sum(r["picked"]) == 16
            assert 0.0 <= r["picks_true_cluster"] <= 1.0
    # the started dictionaries were written with their networks, the others not
    work = tmp_path / "work"
    assert {p.name for p in work.glob("*_start.npz")} == {
        "single_ft_start.npz", "c2_0_ft_start.npz", "c2_1_ft_start.npz"}
    assert Dictionary.load(work / "c2_1_ft_start.npz").camera_start is not None
    assert Dictionary.load(work / "c2_1_ft.npz").camera_start is None
    assert sum(doc["cluster_sizes"]["2"]) > 1000
    assert "| 2 clusters (fine-tuned) |" in out.with_suffix(".md").read_text()
