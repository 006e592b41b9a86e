"""Shared fixtures: a fresh twin run, collected once per test session.

The MicroPython tests need Node.js and the pinned MicroPython WebAssembly package
(``nlsoft-min install-micropython``, part of the README's test command). Without them
the session stops at once with a message saying what to install: those tests are
never skipped.
"""

import pytest

from nlsoft_min import data, mpvm
from nlsoft_min.errors import InputError

FRESH_TWIN = {"repeats": 2, "seed": 4242}  # unseen by training (seed 1) and the demo (2026)


def pytest_configure(config):
    try:
        mpvm.node()
        mpvm.package_module()
    except InputError as e:
        pytest.exit(f"MicroPython tests cannot run: {e}", returncode=2)


@pytest.fixture(scope="session")
def fresh_twin():
    return data.collect(FRESH_TWIN["repeats"], FRESH_TWIN["seed"])
