"""The peers solve nlsoft-min's problem: J and dJ/dU agree at one state of the loop.

Run: ``python3 -m pytest benchmarks/test_peers.py`` (needs benchmarks/requirements.txt;
skips without it). Not part of tests/: it needs CasADi, SciPy and PyTorch.
"""

import numpy as np
import pytest

pytest.importorskip("casadi")
pytest.importorskip("scipy")
pytest.importorskip("torch")
pytest.importorskip("threadpoolctl")

import peers  # noqa: E402  (after the skips: peers imports casadi, scipy and torch)

from nlsoft_min.controller import ControllerConfig  # noqa: E402
from nlsoft_min.model import load_model  # noqa: E402

GRADIENT_TOL = 1e-7  # relative; CasADi's AD, torch's autograd and nlsoft-min's chain are exact


@pytest.mark.parametrize("name", ["fc", "gru", "lstm"])
@pytest.mark.parametrize("Nc", [1, 2])
def test_same_problem(name, Nc):
    model = load_model(f"weights/{name}.json")
    problem = peers.Problem(model, ControllerConfig(Nc=Nc))
    solvers = {"casadi-ipopt": peers.IpoptSolver(problem),
               "scipy-lbfgsb": peers.LbfgsbSolver(problem),
               "torch-newton": peers.TorchNewtonSolver(problem)}
    state, U = peers.check_state(problem, seed=0, seconds=3.0)
    out = peers.same_problem(problem, solvers, state, U)  # raises if any J differs > 1e-9
    for method in ("nlsoft-min/chain", *solvers):
        diff = out["methods"][method]["gradient_rel_diff"]
        assert diff < GRADIENT_TOL, f"{name} Nc={Nc} {method}: gradient max_diff {diff:.2e}"


def test_peer_solutions_lower_J():
    """From the same warm start every peer ends at a J no higher than where it began."""
    model = load_model("weights/gru.json")
    problem = peers.Problem(model, ControllerConfig())
    state, U0 = peers.check_state(problem, seed=0, seconds=3.0)
    J0 = problem.cost(U0, state)
    for solver in (peers.IpoptSolver(problem), peers.LbfgsbSolver(problem),
                   peers.TorchNewtonSolver(problem)):
        U = solver.solve(U0, state)
        assert np.all(U >= problem.lo) and np.all(U <= problem.hi), solver.name
        assert problem.cost(U, state) <= J0, f"{solver.name}: J {problem.cost(U, state)} > {J0}"
