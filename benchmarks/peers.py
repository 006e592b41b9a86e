"""nlsoft-min's Newton-Raphson against peer solvers on the same NN-MPC problem (issue 6, part 1).

Run from the repository root: ``python3 benchmarks/peers.py --json OUT`` (needs
benchmarks/requirements.txt). For each shipped model (weights/fc.json, weights/gru.json)
the same problem is solved at every control step of the Eight on the twin:

    min_U  J(U) = sum_j ||y_ref,j - y_hat_j(U)||_Q^2 + sum_j ||du_j||_Lam^2 + barrier(U)
    s.t.   lo <= U <= hi

with nlsoft-min's ControllerConfig defaults (N = 12, Nc = 1, Q, Lam, s = 3 rad) and its
box: the servo limits, POLE_MARGIN of the barrier width inside its poles (the barrier's
poles are the servo limits). The methods:

    nlsoft-min/<mode>  nlsoft_min.controller.Controller, one damped Newton step per control
                       step, each mode of nlsoft_min.derivatives.MODES
    casadi-ipopt       the network, rollout and cost built in CasADi SX from the weights
                       (rollout_graph.py); IPOPT with the exact Hessian by automatic
                       differentiation, solved to IPOPT's default tolerance, warm-started
                       from the previous solution
    scipy-lbfgsb       scipy.optimize.minimize, L-BFGS-B with the box as bounds, on
                       nlsoft-min's J; gradient exact, from nlsoft-min's "chain" derivative
                       (not finite differences); scipy's default tolerances
    torch-newton       the rollout and cost in PyTorch (rollout_graph.py), gradient and full
                       Hessian by autograd, then one nlsoft_min.solver.newton_iteration
                       (the same damping, line search and projection as nlsoft-min)

Every method runs inside the same controller (``PeerController``: nlsoft-min's Controller
with its solve replaced): the same warm start (the last solution shifted), the same
estimate update (y_hat_{k+1} at the chosen U into alpha), the same twin, path and seed.
Before any timing, ``same_problem`` checks at one state of the loop that every method's
J(U) equals nlsoft-min's to SAME_J_TOL (relative), and compares their gradients.

Reported per model and method: step latency median and p99 [ms] (the whole control step,
wall clock), the mean J reached (nlsoft-min's CostTerms at the returned U on the step's
own prediction), the RMSE [mm] (experiments.rmse_mm), solver iterations, and each as a
ratio to nlsoft-min/chain in the same run. "Same states": every peer solves the states
that nlsoft-min/chain visited, from the same warm starts, so their J compare directly.
"""

from __future__ import annotations

import json
import os
import platform
import time
from pathlib import Path
from typing import NamedTuple

import casadi as ca
import numpy as np
import scipy
import torch
from rollout_graph import CasadiOps, RolloutGraph, TorchOps
from scipy.optimize import Bounds, minimize
from threadpoolctl import threadpool_limits

from nlsoft_min.cli import OneLineParser
from nlsoft_min.controller import Controller, ControllerConfig
from nlsoft_min.derivatives import MODES, horizon_derivatives
from nlsoft_min.experiments import rmse_mm, settle
from nlsoft_min.model import ARCHITECTURES, M_INPUTS, N_OUTPUTS, load_model
from nlsoft_min.plant import PlantParams, SoftActuator
from nlsoft_min.predictor import predict_horizon
from nlsoft_min.solver import newton_iteration, project
from nlsoft_min.trajectories import make

MODELS = ("fc", "gru")  # the default; --models lstm works too
PATH = "eight"
REFERENCE = "nlsoft-min/chain"  # the ratios' denominator: ControllerConfig's default mode
PEERS = ("casadi-ipopt", "scipy-lbfgsb", "torch-newton")
CHECK_STEP = 180  # [samples] the state of the same-problem check: 1.5 s into the Eight
CHECK_DU_RAD = (0.05, -0.03)  # the check's U: that state's warm start moved by this
SAME_J_TOL = 1e-9  # |J_method - J_nlsoft| / |J_nlsoft| allowed in the check
IPOPT_OPTIONS = {"ipopt.print_level": 0, "ipopt.sb": "yes", "print_time": False}
GOAL_SPEEDUP = 20.0  # the issue: nlsoft-min >= 20x faster per step than CasADi + IPOPT ...
GOAL_RMSE_RATIO = 1.1  # ... at most 1.1x its RMSE


class State(NamedTuple):
    """What one control step's problem depends on besides U."""

    u_past: np.ndarray  # (n_d-1, m) [rad] applied inputs, newest first
    y_past: np.ndarray  # (d_d, n) [mm] the controller's estimates, newest first
    l: np.ndarray  # (w,) sensors l_k
    u_prev: np.ndarray  # (m,) [rad] the last applied input
    ref: np.ndarray  # (N*n,) [mm] references for k+1 .. k+N


class Problem:
    """nlsoft-min's J and box for one model and config, and its exact gradient."""

    def __init__(self, model, config: ControllerConfig):
        ctl = Controller(model, config)  # built only for its constant pieces
        self.model, self.config = model, ctl.config
        self.terms, self.lo, self.hi, self.S_list = ctl.terms, ctl.lo, ctl.hi, ctl.S_list

    def predict(self, U, state: State):
        """Y_hat (N*n,) and the inputs X of nlsoft-min's predictor at U (C,)."""
        c = self.config
        Y, X = predict_horizon(self.model, U[None, :], state.u_past, state.y_past, state.l,
                               c.N, c.Nc)
        return Y[0], X

    def cost(self, U, state: State) -> float:
        """nlsoft-min's J (cost.CostTerms.cost) at U (C,)."""
        return self.terms.cost(self.predict(U, state)[0], state.ref, U, state.u_prev)

    def cost_gradient(self, U, state: State, mode: str = "chain"):
        """(J, dJ/dU (C,)) with dY/dU from nlsoft-min's derivative ``mode``."""
        c = self.config
        Y, X = self.predict(U, state)
        D, _ = horizon_derivatives(self.model, X, c.Nc, mode, c.eps, self.S_list)
        J, g, _ = self.terms.cost_gradient_hessian(Y, state.ref, D, None, U, state.u_prev)
        return J, g


class IpoptSolver:
    """CasADi + IPOPT on the symbolic network: exact gradient and Hessian by AD."""

    name = "casadi-ipopt"

    def __init__(self, problem: Problem, options=None):
        model, c = problem.model, problem.config
        self.problem = problem
        C, n_past = c.Nc * M_INPUTS, max(model.n_d - 1, 1)
        graph = RolloutGraph(model, problem.terms, c.N, c.Nc, CasadiOps())
        x = ca.SX.sym("U", C)  # (C, 1) the decision variables
        parts = (ca.SX.sym("u_past", n_past, M_INPUTS), ca.SX.sym("y_past", model.d_d, N_OUTPUTS),
                 ca.SX.sym("l", 1, model.p - model.n_d * M_INPUTS - model.d_d * N_OUTPUTS),
                 ca.SX.sym("u_prev", 1, M_INPUTS), ca.SX.sym("ref", 1, c.N * N_OUTPUTS))
        p = ca.vertcat(*[ca.vec(part) for part in parts])  # column-major, as _parameters
        J = graph.cost(x.T, *parts)
        self.J = ca.Function("J", [x, p], [J])
        self.grad = ca.Function("g", [x, p], [ca.gradient(J, x)])
        self.options = {**IPOPT_OPTIONS, **(options or {})}
        self.nlp = ca.nlpsol("nlp", "ipopt", {"x": x, "p": p, "f": J}, self.options)

    @staticmethod
    def _parameters(state: State):
        """The state as CasADi's parameter vector (matrices flattened column-major)."""
        return np.concatenate([np.ravel(a, order="F") for a in state])

    def cost(self, U, state: State) -> float:
        return float(self.J(U, self._parameters(state)))

    def gradient(self, U, state: State):
        return np.array(self.grad(U, self._parameters(state))).ravel()

    def solve(self, U0, state: State):
        sol = self.nlp(x0=U0, p=self._parameters(state), lbx=self.problem.lo,
                       ubx=self.problem.hi)
        return np.array(sol["x"]).ravel()

    def info(self) -> dict:
        """The last solve: IPOPT's iterations, and the wall time [ms] CasADi spent
        evaluating J, its gradient and its Hessian (the rest is IPOPT and the call)."""
        st = self.nlp.stats()
        return {"iterations": st["iter_count"],
                "evaluations_ms": 1e3 * sum(st[f"t_wall_nlp_{key}"]
                                            for key in ("f", "grad_f", "hess_l"))}


class LbfgsbSolver:
    """scipy.optimize.minimize(method="L-BFGS-B") on nlsoft-min's J and chain gradient."""

    name = "scipy-lbfgsb"

    def __init__(self, problem: Problem):
        self.problem = problem
        self.bounds = Bounds(problem.lo, problem.hi)
        self.last_info = {}  # the last solve's iterations and evaluations of J and g

    def cost(self, U, state: State) -> float:
        return self.problem.cost_gradient(U, state)[0]

    def gradient(self, U, state: State):
        return self.problem.cost_gradient(U, state)[1]

    def solve(self, U0, state: State):
        res = minimize(self.problem.cost_gradient, U0, args=(state,), jac=True,
                       method="L-BFGS-B", bounds=self.bounds)
        self.last_info = {"iterations": res.nit, "evaluations": res.nfev}
        return res.x

    def info(self) -> dict:
        return self.last_info


class TorchNewtonSolver:
    """The rollout in PyTorch; g and the full H by autograd; one nlsoft-min Newton step."""

    name = "torch-newton"

    def __init__(self, problem: Problem):
        self.problem = problem
        c = problem.config
        self.graph = RolloutGraph(problem.model, problem.terms, c.N, c.Nc, TorchOps())

    def _tensors(self, state: State):
        """u_past, y_past, l (1, w), u_prev (1, m), ref (1, N*n) as float64 tensors."""
        return (torch.from_numpy(state.u_past), torch.from_numpy(state.y_past),
                torch.from_numpy(state.l[None, :]), torch.from_numpy(state.u_prev[None, :]),
                torch.from_numpy(state.ref[None, :]))

    def _value_gradient_hessian(self, U, state: State):
        Ut = torch.tensor(U[None, :], dtype=torch.float64, requires_grad=True)  # (1, C)
        J = self.graph.cost(Ut, *self._tensors(state))[0, 0]
        (g,) = torch.autograd.grad(J, Ut, create_graph=True)  # (1, C)
        C = U.shape[0]
        H = torch.stack([torch.autograd.grad(g[0, i], Ut, retain_graph=i < C - 1)[0][0]
                     for i in range(C)])  # (C, C)
        return float(J.detach()), g[0].detach().numpy(), H.detach().numpy()

    def cost(self, U, state: State) -> float:
        with torch.no_grad():
            return float(self.graph.cost(torch.from_numpy(U[None, :]),
                                         *self._tensors(state))[0, 0])

    def gradient(self, U, state: State):
        return self._value_gradient_hessian(U, state)[1]

    def solve(self, U0, state: State):
        J, g, H = self._value_gradient_hessian(U0, state)
        tensors = self._tensors(state)

        def evaluate(candidates):  # (B, C) -> (J (B,), unused)
            with torch.no_grad():
                costs = self.graph.cost(torch.from_numpy(candidates), *tensors)
            return costs[:, 0].numpy(), None

        return newton_iteration(U0, J, g, H, evaluate, self.problem.lo, self.problem.hi)[0]

    def info(self) -> dict:
        return {"iterations": 1}


def warm_start(ctl):
    """The controller's warm start: its last solution shifted by one move, projected."""
    U = np.concatenate((ctl.U[M_INPUTS:], ctl.U[ctl.U.shape[0] - M_INPUTS:]))
    return project(U, ctl.lo, ctl.hi)


class PeerController(Controller):
    """nlsoft-min's Controller with the solve replaced by ``solver.solve(U0, state)``.

    The estimate (alpha, tau) and warm start are the Controller's own; the checks of
    sensors and references are not repeated (nlsoft-min's runs of the same loop count
    no fault, and ``closed_loop`` reports them).
    """

    def __init__(self, model, config, solver):
        super().__init__(model, config)
        self.solver = solver

    def step(self, sensors, reference) -> np.ndarray:
        """u_k (m,) [rad] from the sensors l_k (w,) and the references (N, n) [mm]."""
        l = np.asarray(sensors, dtype=float)
        state = State(self.u_past, self.y_past, l, self.u_last,
                      np.asarray(reference, dtype=float).reshape(-1))
        U = self.solver.solve(warm_start(self), state)
        Y, _ = predict_horizon(self.model, U[None, :], self.u_past, self.y_past, l, 1,
                               self.config.Nc)  # y_hat_{k+1} at the chosen U
        if not (np.all(np.isfinite(U)) and np.all(np.isfinite(Y))):
            raise RuntimeError(f"{self.solver.name}: non-finite solution {U}")
        self.U = U
        self.l_last = l
        return self._advance(U[:M_INPUTS].copy(), Y[0, :N_OUTPUTS])


def closed_loop(ctl, problem: Problem, seed: int, seconds: float | None, record=False):
    """The Eight on the twin with ``ctl`` (a Controller or PeerController).

    The loop of experiments.run_path (settle, reset at the neutral point, one step per
    sample); ``ctl.step`` alone is timed. Returns a dict: rmse_mm, step_ms (T,), J (T,)
    (nlsoft-min's J at the returned U), info (the peer solver's ``info()`` of every step,
    empty for nlsoft-min), faults, and with ``record`` the states and warm starts.
    """
    params = PlantParams()
    plant = SoftActuator(params, seed=seed)
    u_start = np.asarray(params.u_start_rad, dtype=float)
    obs, neutral = settle(plant, u_start)
    ctl.reset(u_start, neutral)
    path = make(PATH, neutral, seconds)
    T, N = len(path.positions_mm) - 1, problem.config.N
    y, step_ms, J = np.zeros((T, 3)), np.zeros(T), np.zeros(T)
    faults, info, states, starts = 0, [], [], []
    for k in range(T):
        ref = path.window(k, N)
        state = State(ctl.u_past.copy(), ctl.y_past.copy(), obs.sensors.copy(),
                      ctl.u_last.copy(), ref.reshape(-1))
        if record:
            states.append(state)
            starts.append(warm_start(ctl))
        t0 = time.perf_counter()
        u = ctl.step(obs.sensors, ref)
        step_ms[k] = 1e3 * (time.perf_counter() - t0)
        faults += ctl.fault is not None
        J[k] = problem.cost(ctl.U, state)
        if isinstance(ctl, PeerController):
            info.append(ctl.solver.info())
        obs = plant.step(u)
        y[k] = obs.position_mm
    run = {"reference_mm": path.positions_mm[1:T + 1], "position_mm": y, "dt_s": path.dt_s}
    return {"rmse_mm": rmse_mm(run), "step_ms": step_ms, "J": J, "info": info,
            "faults": faults, "states": states, "starts": starts}


def same_problem(problem: Problem, solvers, state: State, U) -> dict:
    """J and dJ/dU of every method at one (state, U) against nlsoft-min's.

    J must agree to SAME_J_TOL (relative) for every peer, else RuntimeError. Gradients are
    reported, not asserted: CasADi's and torch's are exact, "chain" is exact, "backprop"
    and the stencils leave out the recursion through alpha (derivatives.py).
    """
    J_ref = problem.cost(U, state)
    g_exact = solvers["casadi-ipopt"].gradient(U, state)
    out = {"U_rad": U.tolist(), "J": J_ref, "gradient_exact": g_exact.tolist(), "methods": {}}
    for mode in MODES:
        g = problem.cost_gradient(U, state, mode)[1]
        out["methods"][f"nlsoft-min/{mode}"] = {
            "J_rel_diff": 0.0,
            "gradient_rel_diff": float(np.max(np.abs(g - g_exact)) / np.max(np.abs(g_exact)))}
    for name, solver in solvers.items():
        J = solver.cost(U, state)
        g = solver.gradient(U, state)
        out["methods"][name] = {
            "J": J, "J_rel_diff": abs(J - J_ref) / abs(J_ref),
            "gradient_rel_diff": float(np.max(np.abs(g - g_exact)) / np.max(np.abs(g_exact)))}
    bad = {k: v["J_rel_diff"] for k, v in out["methods"].items() if v["J_rel_diff"] > SAME_J_TOL}
    if bad:
        raise RuntimeError(f"not the same problem: J differs from nlsoft-min's by {bad}")
    return out


def check_state(problem: Problem, seed: int, seconds: float | None):
    """The state and U of the same-problem check: CHECK_STEP samples into nlsoft-min's
    loop, U = that step's warm start moved by CHECK_DU_RAD, projected on the box."""
    run = closed_loop(Controller(problem.model, problem.config), problem, seed, seconds,
                      record=True)
    state, start = run["states"][CHECK_STEP], run["starts"][CHECK_STEP]
    du = np.concatenate((np.array(CHECK_DU_RAD),) * problem.config.Nc)
    return state, project(start + du, problem.lo, problem.hi)


def summary(runs) -> dict:
    """The reported figures of one method, the steps of all seeds pooled: latency median
    and p99, mean J, RMSE (mean over seeds), faults, and the median and maximum of each
    solver figure of ``info``."""
    step_ms = np.concatenate([r["step_ms"] for r in runs])
    info = [i for r in runs for i in r["info"]]
    out = {"median_ms": float(np.median(step_ms)), "p99_ms": float(np.percentile(step_ms, 99)),
           "max_ms": float(np.max(step_ms)),
           "J_mean": float(np.mean(np.concatenate([r["J"] for r in runs]))),
           "rmse_mm": float(np.mean([r["rmse_mm"] for r in runs])),
           "rmse_mm_per_seed": [float(r["rmse_mm"]) for r in runs],
           "faults": int(sum(r["faults"] for r in runs)), "solver": {}}
    for key in info[0] if info else ():
        values = np.array([i[key] for i in info], dtype=float)
        out["solver"][key] = {"median": float(np.median(values)), "max": float(np.max(values))}
    return out


def add_ratios(methods: dict) -> None:
    """Each figure also as a ratio to REFERENCE's."""
    ref = methods[REFERENCE]
    for figures in methods.values():
        figures["ratio"] = {key: figures[key] / ref[key]
                            for key in ("median_ms", "p99_ms", "J_mean", "rmse_mm")}


def benchmark_model(name: str, seeds, seconds, ipopt_options, log) -> dict:
    """Check, closed loops of every method, and the same-states replay, for one model."""
    model = load_model(Path("weights") / f"{name}.json")
    config = ControllerConfig()
    problem = Problem(model, config)
    solvers = {"casadi-ipopt": IpoptSolver(problem, ipopt_options),
               "scipy-lbfgsb": LbfgsbSolver(problem), "torch-newton": TorchNewtonSolver(problem)}
    state, U = check_state(problem, seeds[0], seconds)
    check = same_problem(problem, solvers, state, U)
    log(f"{name}: same problem, max J rel diff "
        f"{max(v['J_rel_diff'] for v in check['methods'].values()):.1e}")
    runs = {}
    for mode in MODES:
        runs[f"nlsoft-min/{mode}"] = [
            closed_loop(Controller(model, ControllerConfig(mode=mode)), problem, seed, seconds,
                        record=(mode == "chain")) for seed in seeds]
    for peer in PEERS:
        runs[peer] = [closed_loop(PeerController(model, config, solvers[peer]), problem, seed,
                                  seconds) for seed in seeds]
    methods = {}
    for method, rs in runs.items():
        methods[method] = summary(rs)
        log(f"{name} {method}: {methods[method]['median_ms']:.3f} ms median, "
            f"RMSE {methods[method]['rmse_mm']:.3f} mm")
    add_ratios(methods)
    replay = replay_states(problem, solvers, runs[REFERENCE])
    ipopt, ref = methods["casadi-ipopt"], methods[REFERENCE]
    goal = {"speedup_vs_ipopt": ipopt["median_ms"] / ref["median_ms"],
            "rmse_ratio_vs_ipopt": ref["rmse_mm"] / ipopt["rmse_mm"]}
    goal["met"] = bool(goal["speedup_vs_ipopt"] >= GOAL_SPEEDUP
                       and goal["rmse_ratio_vs_ipopt"] <= GOAL_RMSE_RATIO)
    return {"n_params": model.n_params, "check": check, "methods": methods,
            "same_states": replay, "goal": goal}


def replay_states(problem: Problem, solvers, reference_runs) -> dict:
    """Each peer solves the states nlsoft-min/chain visited, from the same warm starts:
    mean J (nlsoft-min's) per method, and the ratio to nlsoft-min/chain's."""
    J_ref = np.concatenate([r["J"] for r in reference_runs])
    out = {REFERENCE: {"J_mean": float(np.mean(J_ref)), "ratio": 1.0}}
    for name, solver in solvers.items():
        J = np.array([problem.cost(solver.solve(U0, state), state)
                      for r in reference_runs for state, U0 in zip(r["states"], r["starts"])])
        out[name] = {"J_mean": float(np.mean(J)), "ratio": float(np.mean(J) / np.mean(J_ref)),
                     "share_below_reference": float(np.mean(J < J_ref))}
    return out


def environment() -> dict:
    """CPU, load and versions of what was measured."""
    cpu = platform.processor()
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.exists():
        for line in cpuinfo.read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    return {"cpu": cpu, "cores": os.cpu_count(), "python": platform.python_version(),
            "numpy": np.__version__, "scipy": scipy.__version__, "casadi": ca.__version__,
            "torch": torch.__version__, "torch_threads": torch.get_num_threads(),
            "load_average_start": list(os.getloadavg())}


def option_value(text: str):
    """An IPOPT option's value from the command line: int, float or string."""
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


def markdown(results: dict) -> str:
    """The tables of docs/benchmarks.md."""
    lines = []
    for name, res in results["models"].items():
        lines += [f"**{name}** ({res['n_params']} parameters)", "",
                  "| method | median [ms] | p99 [ms] | J mean | RMSE [mm] | iterations, median "
                  "(max) | median / chain | p99 / chain | J / chain | RMSE / chain |",
                  "|---|---|---|---|---|---|---|---|---|---|"]
        for method, f in res["methods"].items():
            it = f["solver"].get("iterations", {"median": 1, "max": 1})
            it = f"{it['median']:.0f} ({it['max']:.0f})"
            r = f["ratio"]
            lines.append(f"| {method} | {f['median_ms']:.3f} | {f['p99_ms']:.3f} | "
                         f"{f['J_mean']:.3f} | {f['rmse_mm']:.3f} | {it} | {r['median_ms']:.2f} | "
                         f"{r['p99_ms']:.2f} | {r['J_mean']:.4f} | {r['rmse_mm']:.3f} |")
        solver = {m: f["solver"] for m, f in res["methods"].items()}
        lines += ["", f"{name}: CasADi's evaluations of J, gradient and Hessian took "
                  f"{solver['casadi-ipopt']['evaluations_ms']['median']:.3f} ms of the median "
                  f"IPOPT step; L-BFGS-B evaluated J and g "
                  f"{solver['scipy-lbfgsb']['evaluations']['median']:.0f} times (median, max "
                  f"{solver['scipy-lbfgsb']['evaluations']['max']:.0f})."]
        lines += ["", f"{name}, same states (those nlsoft-min/chain visited, same warm starts):",
                  "", "| method | J mean | J / chain | share of steps with J below chain's |",
                  "|---|---|---|---|"]
        for method, f in res["same_states"].items():
            share = f.get("share_below_reference")
            lines.append(f"| {method} | {f['J_mean']:.3f} | {f['ratio']:.4f} | "
                         f"{'' if share is None else f'{share:.3f}'} |")
        check = res["check"]
        lines += ["", f"{name}, same-problem check (J = {check['J']:.6f} at U = "
                  f"{np.round(check['U_rad'], 4).tolist()} rad):", "",
                  "| method | J relative difference | dJ/dU relative difference to CasADi's AD |",
                  "|---|---|---|"]
        for method, f in check["methods"].items():
            lines.append(f"| {method} | {f['J_rel_diff']:.1e} | {f['gradient_rel_diff']:.1e} |")
        lines.append("")
    return "\n".join(lines)


def main():
    parser = OneLineParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", required=True, help="write the results here")
    parser.add_argument("--models", nargs="+", default=list(MODELS), choices=ARCHITECTURES)
    parser.add_argument("--seeds", nargs="+", type=int, default=[0], help="twin seeds")
    parser.add_argument("--seconds", type=float, default=None,
                        help="length of the Eight [s]; default the path's own (20 s)")
    parser.add_argument("--ipopt", nargs="*", default=[], metavar="KEY=VALUE",
                        help="extra IPOPT options, e.g. mu_init=1e-4")
    parser.add_argument("--threads", type=int, default=1,
                        help="BLAS and torch threads (default 1: one control loop, one core)")
    args = parser.parse_args()
    ipopt_options = {}
    for item in args.ipopt:
        key, sep, value = item.partition("=")
        if not sep:
            parser.error(f"--ipopt {item!r}: expected KEY=VALUE")
        ipopt_options[f"ipopt.{key}"] = option_value(value)
    torch.set_num_threads(args.threads)

    def log(msg):
        print(msg, flush=True)

    t0 = time.perf_counter()
    results = {"environment": environment(), "config": vars(ControllerConfig()).copy(),
               "ipopt_options": {**IPOPT_OPTIONS, **ipopt_options}, "threads": args.threads,
               "path": PATH, "seeds": args.seeds, "models": {}}
    with threadpool_limits(args.threads):
        for name in args.models:
            results["models"][name] = benchmark_model(name, args.seeds, args.seconds,
                                                      ipopt_options, log)
    results["environment"]["load_average_end"] = list(os.getloadavg())
    results["wall_s"] = time.perf_counter() - t0
    Path(args.json).write_text(json.dumps(results, indent=1, default=float) + "\n")
    print(markdown(results))
    for name, res in results["models"].items():
        g = res["goal"]
        print(f"{name}: nlsoft-min/chain {g['speedup_vs_ipopt']:.1f}x faster than CasADi + "
              f"IPOPT, RMSE ratio {g['rmse_ratio_vs_ipopt']:.3f}: goal "
              f"{'met' if g['met'] else 'NOT met'}")


if __name__ == "__main__":
    main()
