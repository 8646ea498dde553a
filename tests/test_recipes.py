"""The recipes module: the tuned values it hands to ``sdm learn`` are the reproduction's."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from sdm_jax import recipes

RESULTS = Path(__file__).resolve().parents[1] / "benchmarks" / "results"


@pytest.mark.parametrize("protocol", recipes.PROTOCOLS)
def test_tuned_values_are_the_reproductions_choice(protocol):
    chosen = json.loads((RESULTS / f"reproduce_{protocol}.json").read_text())[
        "tuned_hyperparameters"]
    assert recipes.TUNED[protocol] == (chosen["alpha"], chosen["beta"])
    assert recipes.TUNED_SR[protocol] == chosen["sr_alpha"]
    assert recipes.tuned_hyperparameters(protocol, "sr") == (chosen["sr_alpha"], 0.0)
