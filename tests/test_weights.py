"""The shipped weights: valid, within the flash budget, and still as accurate as reported.

Evaluated on a fresh twin run (tests/conftest.py), so a change to the twin, the data
pipeline or the model code that stales weights/*.json fails here. Regenerate them with
`nlsoft-min train-all` (docs/model.md) and update docs/results.md.
"""

from pathlib import Path

import pytest

from nlsoft_min.model import FLASH_LIMIT_BYTES, load_model
from nlsoft_min.train import evaluate

WEIGHTS = Path(__file__).resolve().parent.parent / "weights"
ACCEPTANCE_L2_MM = {"fc": 3.0, "gru": 0.5, "lstm": 0.5}  # issue 2's bar (paper: 2.52, 0.26, 0.26)


@pytest.fixture(scope="module")
def results(fresh_twin):
    out = {}
    for name in ACCEPTANCE_L2_MM:
        model = load_model(WEIGHTS / f"{name}.json")
        out[name] = (model, evaluate(model, fresh_twin))
    return out


@pytest.mark.parametrize("name", list(ACCEPTANCE_L2_MM))
@pytest.mark.xdist_group("weights_module_fixtures")  # computed once
def test_shipped_weights_are_valid_and_small(name, results):
    model, _ = results[name]
    assert model.architecture == name
    assert model.flash_bytes == 4 * model.n_params <= FLASH_LIMIT_BYTES
    provenance = model.provenance
    assert provenance["data"]["repeats"] == 40 and provenance["folds"] == 10
    assert len(provenance["l2_mm"]["folds"]) == 10


@pytest.mark.parametrize("name", list(ACCEPTANCE_L2_MM))
@pytest.mark.parametrize("key", ["l2_mm", "rollout_l2_mm", "free_run_l2_mm"])
@pytest.mark.xdist_group("weights_module_fixtures")  # computed once
def test_shipped_weights_keep_their_reported_accuracy(name, key, results):
    model, res = results[name]
    reported = model.provenance[key]
    bound = reported["mean"] + 2.0 * reported["std"]
    assert res[key] <= bound, (f"{name} {key}: {res[key]:.3f} mm on fresh twin data, "
                               f"reported {reported['mean']:.3f} +/- {reported['std']:.3f}")


@pytest.mark.parametrize("name", list(ACCEPTANCE_L2_MM))
@pytest.mark.xdist_group("weights_module_fixtures")  # computed once
def test_shipped_weights_meet_the_acceptance_bar(name, results):
    model, res = results[name]
    assert model.provenance["l2_mm"]["mean"] <= ACCEPTANCE_L2_MM[name]
    assert res["l2_mm"] <= ACCEPTANCE_L2_MM[name], f"{name}: {res['l2_mm']:.3f} mm"
