"""Shared fixtures: a fresh twin run, collected once per test session.

The MicroPython tests need Node.js and the pinned MicroPython WebAssembly package
(``nlsoft-min install-micropython``, part of the README's test command). Without them
the session stops at once with a message saying what to install: those tests are
never skipped.

The suite runs on every core (pytest-xdist). A test marked ``alone`` (a paced HIL run,
which keeps real time) has the machine to itself: it waits until the tests running on
the other workers end, and none starts until it has ended (two file locks, below).
"""

import fcntl
import os
import shutil
import tempfile
from contextlib import ExitStack
from pathlib import Path

import pytest

from nlsoft_min import data, mpvm
from nlsoft_min.errors import InputError

FRESH_TWIN = {"repeats": 2, "seed": 4242}  # unseen by training (seed 1) and the demo (2026)


LOCK_DIR_ENV = "NLSOFT_TEST_LOCK_DIR"  # the folder of the locks, shared by the workers


def pytest_configure(config):
    config.addinivalue_line("markers", "alone: runs with no other test beside it")
    if not hasattr(config, "workerinput"):  # the controller (or the only process)
        os.environ[LOCK_DIR_ENV] = tempfile.mkdtemp(prefix="nlsoft-min-tests-")
    try:
        mpvm.node()
        mpvm.package_module()
    except InputError as e:
        pytest.exit(f"MicroPython tests cannot run: {e}", returncode=2)


@pytest.fixture(scope="session")
def fresh_twin():
    return data.collect(FRESH_TWIN["repeats"], FRESH_TWIN["seed"])


def pytest_unconfigure(config):
    if not hasattr(config, "workerinput") and LOCK_DIR_ENV in os.environ:
        shutil.rmtree(os.environ.pop(LOCK_DIR_ENV), ignore_errors=True)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    """Around each test's setup, call and teardown: an ``alone`` test takes the gate
    (so no test starts) and then the room exclusively (so it waits for the running ones);
    any other test passes the gate and shares the room. Writer first: a waiting
    ``alone`` test is not starved by the tests that follow."""
    folder = Path(os.environ[LOCK_DIR_ENV])
    with ExitStack() as stack:
        gate = stack.enter_context(open(folder / "gate.lock", "a"))
        room = stack.enter_context(open(folder / "room.lock", "a"))
        fcntl.flock(gate, fcntl.LOCK_EX)
        if item.get_closest_marker("alone"):
            fcntl.flock(room, fcntl.LOCK_EX)
        else:
            fcntl.flock(room, fcntl.LOCK_SH)
            fcntl.flock(gate, fcntl.LOCK_UN)
        yield  # closing the files releases the locks
