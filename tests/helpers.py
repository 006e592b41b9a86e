"""Helpers shared by the test modules (pytest puts tests/ on sys.path)."""

import pytest

from nlsoft_min.model import N_OUTPUTS, RecursiveModel

# The suite runs on every core (pytest-xdist, pyproject.toml's addopts). Tests that use
# every core themselves (the MicroPython golden replays, footprint: one interpreter per
# core) carry this mark: they run one after another on one worker, so no two of them
# overlap. (Tests that keep real time are marked ``alone``: conftest.py.)
ONE_AT_A_TIME = pytest.mark.xdist_group("one_at_a_time")


def random_model(arch, rng, seed, y_scale_mm=(5.0, 20.0), carry_state=False):
    """A seeded RecursiveModel with a random normalisation drawn from ``rng``: input
    offsets ~ N(0, 1), input scales ~ U(0.5, 2), output offsets ~ N(0, 1) mm and output
    scales ~ U(*y_scale_mm) mm."""
    model = RecursiveModel(arch, seed=seed, carry_state=carry_state)
    model.set_normalisation(rng.normal(size=model.p), rng.uniform(0.5, 2.0, model.p),
                            rng.normal(size=N_OUTPUTS), rng.uniform(*y_scale_mm, N_OUTPUTS))
    return model


def assert_clean_error(result, *fragments):
    """Exit 2, exactly one stderr line naming the problem, no traceback."""
    lines = result.stderr.strip().splitlines()
    assert result.returncode == 2, (result.returncode, result.stderr)
    assert len(lines) == 1 and "Traceback" not in result.stderr, result.stderr
    for fragment in fragments:
        assert fragment in lines[0], lines[0]


def write_board_file(target, content):
    """A board file (text, or bytes such as path.f32) at ``target``, folders made."""
    target.parent.mkdir(parents=True, exist_ok=True)
    if isinstance(content, bytes):
        target.write_bytes(content)
    else:
        target.write_text(content)
