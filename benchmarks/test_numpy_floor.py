"""The NumPy floor (numpy_floor.py) computes nlsoft-min's rollout, derivative and Newton step.

Run: ``python3 -m pytest benchmarks/test_numpy_floor.py`` (needs benchmarks/requirements.txt;
skips without it). Not part of tests/: numpy_floor.py builds on peers.py, which needs
CasADi, SciPy and PyTorch.
"""

import numpy as np
import pytest

pytest.importorskip("casadi")
pytest.importorskip("scipy")
pytest.importorskip("torch")
pytest.importorskip("threadpoolctl")

import numpy_floor  # noqa: E402  (after the skips: it imports peers)
import peers  # noqa: E402

from nlsoft_min.controller import Controller, ControllerConfig  # noqa: E402
from nlsoft_min.model import M_INPUTS, load_model  # noqa: E402


def loop_states(name, seconds=1.5):
    """The states and warm starts of nlsoft-min/chain's loop on the Eight, seed 0."""
    model = load_model(f"weights/{name}.json")
    problem = peers.Problem(model, ControllerConfig())
    run = peers.closed_loop(Controller(model, ControllerConfig()), problem, 0, seconds,
                            record=True)
    return problem, run["states"], run["starts"]


@pytest.mark.parametrize("name", ["fc", "gru", "lstm"])
def test_floor_is_nlsoft_min_rollout(name):
    """On the states of a short loop the floor's Y_hat, dY_hat/dU, Newton step and J terms,
    and the complete step's J (barrier included) and next estimate, are nlsoft-min's to
    FLOOR_TOL; the complete step never raises J."""
    problem, states, starts = loop_states(name)
    floor = numpy_floor.Floor(problem.model, problem.config)
    worst = numpy_floor.check_floor(floor, problem, states, starts)  # raises above FLOOR_TOL
    assert set(worst) == {"y_hat", "dy_hat_du", "newton_dU", "J_output_rate", "complete_J0",
                          "complete_g", "complete_H", "complete_J_taken", "complete_y_next",
                          "complete_J_rise", "complete_outside_box"}
    assert max(worst.values()) <= numpy_floor.FLOOR_TOL


def check_failure(floor, problem, states, starts) -> str:
    """The message of check_floor's ValueError for a floor that must fail it."""
    with pytest.raises(ValueError, match="does not compute") as error:
        numpy_floor.check_floor(floor, problem, states, starts)
    return str(error.value)


def test_check_floor_catches_a_wrong_value():
    """A floor whose biases are off by one part in a million fails the check."""
    problem, states, starts = loop_states("fc")
    floor = numpy_floor.Floor(problem.model, problem.config)
    floor.h.bias = floor.h.bias * (1.0 + 1e-6)
    check_failure(floor, problem, states, starts)


@pytest.mark.parametrize("name", ["fc", "gru"])
def test_check_floor_catches_a_wrong_derivative(name):
    """A complex step one part in a million too long scales dY_hat/dU alone: it fails."""
    problem, states, starts = loop_states(name)
    floor = numpy_floor.Floor(problem.model, problem.config)
    floor.B_dual[:, :floor.N + 1, :M_INPUTS] *= 1.0 + 1e-6
    message = check_failure(floor, problem, states, starts)
    assert "'dy_hat_du'" in message and "'y_hat'" not in message


def test_check_floor_catches_a_wrong_rate_weight():
    """Lambda one part in a million off fails: check_floor also checks at a U away from
    the last command, where the rate terms of g and J are not zero."""
    problem, states, starts = loop_states("fc")
    floor = numpy_floor.Floor(problem.model, problem.config)
    floor.lam = floor.lam * (1.0 + 1e-6)
    assert "'J_output_rate'" in check_failure(floor, problem, states, starts)


def test_check_floor_catches_a_wrong_barrier():
    """A barrier one part in a million too strong fails; so do its gradient with the
    wrong sign and its second derivative ten times too large, which leave J right (a
    review found the check passed those)."""
    problem, states, starts = loop_states("fc")
    floor = numpy_floor.Floor(problem.model, problem.config)
    floor.s = floor.s * (1.0 + 1e-6)
    assert "'complete_J0'" in check_failure(floor, problem, states, starts)
    for wrong, key in ((lambda J, g, h: (J, [-x for x in g], h), "'complete_g'"),
                       (lambda J, g, h: (J, g, [10.0 * x for x in h]), "'complete_H'")):
        floor = numpy_floor.Floor(problem.model, problem.config)
        right = floor.barrier
        floor.barrier = lambda U, right=right, wrong=wrong: wrong(*right(U))
        message = check_failure(floor, problem, states, starts)
        assert key in message and "'complete_J0'" not in message


def test_the_complete_step_holds_on_bad_sensors():
    """NaN or out-of-range sensors, or a NaN reference: a fault (None), as the controller."""
    problem, states, starts = loop_states("fc")
    floor = numpy_floor.Floor(problem.model, problem.config)
    state, U0 = states[-1], starts[-1]
    assert floor.complete_step(U0, state) is not None
    for bad in (state._replace(l=np.full_like(state.l, np.nan)),
                state._replace(l=state.l + 2.0),
                state._replace(ref=np.full_like(state.ref, np.nan))):
        assert floor.complete_step(U0, bad) is None
