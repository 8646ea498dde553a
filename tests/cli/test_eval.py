"""``sdm eval`` on the three paper protocols (few frames; needs ../shared, skips without it)."""

from __future__ import annotations

import json

import pytest

from sdm_jax import Dictionary
from sdm_jax.cli import main

from .conftest import FRAMES

SHIPPED = Dictionary.default("sdm").hyperparameters


@pytest.fixture(scope="module")
def data(shared_dir):
    d = shared_dir / "data"
    for f in ("h36m/positions_3d_10hz.npz", "h36m/cameras.h5", "cmu/positions_3d.npz",
              "humaneva/data_3d_humaneva15.npz", "humaneva/data_2d_humaneva15_gt.npz"):
        if not (d / f).is_file():
            pytest.skip(f"{f} missing in the shared folder")
    return d


PROTOCOL_ARGS = {
    "h36m": lambda d: ["--data", d / "h36m/positions_3d_10hz.npz", "--cameras",
                       d / "h36m/cameras.h5", "--subjects", "S9", "--views", "1"],
    "humaneva": lambda d: ["--data", d / "humaneva/data_3d_humaneva15.npz", "--allow-pickle"],
    "cmu": lambda d: ["--data", d / "cmu/positions_3d.npz"],
}


@pytest.mark.parametrize("protocol", sorted(PROTOCOL_ARGS))
def test_eval(sdm, data, tmp_path, protocol, capsys):
    out = tmp_path / "r.json"
    argv = ["eval", "--protocol", protocol, *PROTOCOL_ARGS[protocol](data), "--max-frames",
            FRAMES, "--max-iter", 100, "--out", out, "--no-progress"]
    if protocol == "cmu":       # through the console script
        text = sdm(*argv).stdout
    else:                       # its entry point in this process, which shares the programs
        assert main([str(a) for a in argv]) == 0
        text = capsys.readouterr().out
    assert "Average" in text and f"wrote {out}" in text
    r = json.loads(out.read_text())
    assert r["frames"] == FRAMES == sum(a["frames"] for a in r["per_action"].values())
    s = r["settings"]
    # the shipped cmu15 dictionary, converted to each protocol's joints, with its own weights
    assert s["eval_skeleton"] == "cmu15" and s["init"] == "auto"
    assert (s["alpha"], s["beta"]) == (SHIPPED["alpha"], SHIPPED["beta"])
    assert s["hyperparameters_source"] == SHIPPED["source"]
    assert s["lift_options"] == {"max_iter": 100}
    assert s["bone_prior_applied"] is None      # the shipped file records no proportions
    # PA-MPJPE <= N-MPJPE (a similarity fits at least as well as a scale); CMU-learned atoms
    # lift any of the three within 150 mm on a few frames
    assert 5.0 < r["pa_mpjpe_mm"] <= r["n_mpjpe_mm"] + 1e-6
    assert r["pa_mpjpe_mm"] < 150.0
    if protocol == "h36m":
        assert s["subjects"] == ["S9"] and s["views"] == ["1"]


def test_eval_needs_allow_pickle_for_humaneva(data, capsys):
    rc = main(["eval", "--protocol", "humaneva", "--data",
               str(data / "humaneva/data_3d_humaneva15.npz"), "--max-frames", "4"])
    assert rc == 2
    assert "allow_pickle" in capsys.readouterr().err


def test_eval_with_the_sequence_bone_prior(sdm, data, tmp_path):
    out = tmp_path / "r.json"
    text = sdm("eval", "--protocol", "h36m", *PROTOCOL_ARGS["h36m"](data), "--max-frames", FRAMES,
               "--max-iter", 100, "--bone-prior", "sequence", "--bone-weight", "2.5", "--out",
               out, "--no-progress").stdout
    assert "bone prior sequence (weight 2.5)" in text and "Average" in text
    r = json.loads(out.read_text())
    assert r["settings"]["lift_options"] == {"max_iter": 100, "bone_prior": "sequence",
                                             "bone_weight": 2.5}
    assert r["settings"]["bone_prior_applied"] == "sequence"
    assert r["frames"] == FRAMES and 5.0 < r["pa_mpjpe_mm"] < 150.0
