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
from nlsoft_min.derivatives import horizon_derivatives  # noqa: E402
from nlsoft_min.model import load_model  # noqa: E402
from nlsoft_min.predictor import predict_horizon  # noqa: E402


def loop_states(name, seconds=1.5):
    """The states and warm starts of nlsoft-min/chain's loop on the Eight, seed 0."""
    model = load_model(f"weights/{name}.json")
    problem = peers.Problem(model, ControllerConfig())
    run = peers.closed_loop(Controller(model, ControllerConfig()), problem, 0, seconds,
                            record=True)
    return problem, run["states"], run["starts"]


@pytest.mark.parametrize("name", ["fc", "gru", "lstm"])
def test_floor_is_nlsoft_min_rollout(name):
    problem, states, starts = loop_states(name)
    floor = numpy_floor.Floor(problem.model, problem.config)
    worst = numpy_floor.check_floor(floor, problem, states, starts)  # raises above FLOOR_TOL
    assert set(worst) == {"y_hat", "dy_hat_du", "J_output_rate"}
    assert max(worst.values()) <= numpy_floor.FLOOR_TOL


def test_check_floor_catches_a_wrong_rollout():
    """A floor whose model is off by one part in a million fails the check."""
    problem, states, starts = loop_states("fc")
    floor = numpy_floor.Floor(problem.model, problem.config)
    floor.h.bias = floor.h.bias * (1.0 + 1e-6)
    with pytest.raises(ValueError, match="does not compute"):
        numpy_floor.check_floor(floor, problem, states, starts)


@pytest.mark.parametrize("name", ["fc", "gru"])
def test_floor_newton_step(name):
    """Floor.newton is the Gauss-Newton step of the output and rate terms, solved by
    np.linalg.solve from nlsoft-min's Y_hat and dY_hat/dU."""
    problem, states, starts = loop_states(name)
    floor = numpy_floor.Floor(problem.model, problem.config)
    c, t = problem.config, problem.terms
    for state, U0 in list(zip(states, starts))[::10]:
        Y, X = predict_horizon(problem.model, U0[None, :], state.u_past, state.y_past,
                               state.l, c.N, c.Nc)
        D, _ = horizon_derivatives(problem.model, X, c.Nc, "chain", c.eps, problem.S_list)
        g = np.dot(D.T, np.dot(t.Qbig, Y[0] - state.ref)) + np.dot(t.Lbig, U0 - state.u_prev)
        H = np.dot(D.T, np.dot(t.Qbig, D)) + t.Lbig
        expected = U0 - np.linalg.solve(H, g)
        np.testing.assert_allclose(floor.newton(U0, state), expected, rtol=1e-10, atol=1e-12)
