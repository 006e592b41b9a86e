"""Shared fixtures: a fresh twin run, collected once per test session."""

import pytest

from nlsoft_min import data

FRESH_TWIN = {"repeats": 2, "seed": 4242}  # unseen by training (seed 1) and the demo (2026)


@pytest.fixture(scope="session")
def fresh_twin():
    return data.collect(FRESH_TWIN["repeats"], FRESH_TWIN["seed"])
