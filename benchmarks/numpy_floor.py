"""How fast could a NumPy Newton step on the peers' problem be at best? (issue 6, part 1)

Run from the repository root: ``python3 benchmarks/numpy_floor.py --json OUT`` (needs
benchmarks/requirements.txt; options ``--models``, ``--seed``, ``--seconds``).

The issue's goal is nlsoft-min at least 20x faster per step than CasADi + IPOPT
(peers.py). nlsoft-min's step is a sequence of small NumPy calls, and on arrays of a few
dozen numbers a call costs its overhead, not its arithmetic. So this script writes the
least a Newton step on this problem has to compute, with as few NumPy calls as we could
make it, and times it on the states nlsoft-min/chain visits on the Eight, beside IPOPT's
solve of the same states from the same warm starts, in one run:

    rollout   the N calls of h at the warm start U0, with dY_hat/dU carried along in
              forward mode (the exact derivative of the recursion, nlsoft-min's "chain"):
              row 0 of each array holds values, rows 1..C their derivatives d/dU, and
              every layer maps all rows in one pass (``DualModel``). Folded into the
              weights once: the input normalisation, the first layer's biases and the
              output scaling (the model runs on its last layer's output o, the cost
              compares o with the reference mapped onto o); the held sensors' share of
              the first layer's sum is computed once per step; the recursion's queues
              are one buffer read through a sliding window (``Floor``), so nothing is
              shifted. The GRU and LSTM start from rest, as the shipped models do.
    newton    the Gauss-Newton gradient and Hessian of the output and rate terms of
              Eq. (cost) (no barrier; Q diagonal, as the defaults), and the 2x2 Newton
              step solved in Python floats (Nc = 1, m = 2)
    check     the rollout without derivatives at the new U, for J there: the least a
              step needs to know that J did not increase (the issue asks for it)

It is a floor, not a controller: it leaves out the barrier, the damping, the projection,
the line search's other candidates, the estimate update and every check of the inputs.
``check_floor`` first shows that its Y_hat, dY_hat/dU and J terms are nlsoft-min's, to
FLOOR_TOL, on every state. Each state is timed once per piece (medians over the states,
[ms]); the floor's pieces in one pass, IPOPT's solve in another (it evicts the floor's
caches). IPOPT is timed as ``peers.IpoptSolver.solve`` alone, without the controller
around it: a whole step adds the same controller around both, which brings the ratio
nearer 1. So ``ipopt_over_floor`` estimates from above what a NumPy step could gain over
IPOPT on this problem. It is an estimate, not a proof: a cleverer kernel may need fewer
calls than this one.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import peers
from threadpoolctl import threadpool_limits

from nlsoft_min.controller import Controller, ControllerConfig
from nlsoft_min.derivatives import horizon_derivatives
from nlsoft_min.model import M_INPUTS, N_OUTPUTS, load_model
from nlsoft_min.predictor import predict_horizon

FLOOR_TOL = 1e-10  # max relative difference of Y_hat and dY_hat/dU to nlsoft-min's
GOAL_SPEEDUP = peers.GOAL_SPEEDUP


def dual_activation(a, activation):
    """act on row 0 of a (1 + C, u) in place, and rows 1..C times act'(row 0)."""
    if activation == "relu":
        a *= a[0] > 0.0  # relu'(0) = 0, as the layers
    elif activation == "tanh":
        t = np.tanh(a[0])
        a[1:] *= 1.0 - t * t
        a[0] = t
    elif activation != "linear":
        raise ValueError(f"activation {activation!r}: not in the floor")


class DualModel:
    """The model h on dual rows, in "o-space": its last layer's output o, with
    y_hat = y_offset + y_scale * o [mm] (the scaling is folded into the weights).

    A call takes the window w (1 + C, K (m + n)) of K = max(n_d, d_d) pairs (u_t, o_t),
    newest first (row 0 values, rows 1..C their derivatives d/dU), and the constant row
    c (u,) of the sensors l and the biases, and returns o (1 + C, n).
    """

    def __init__(self, model):
        m, n = M_INPUTS, N_OUTPUTS
        self.model = model
        self.K = max(model.n_d, model.d_d)
        first = model.layers[0]
        weight = first.params["weight" if first.kind == "dense" else "weight_ih"]
        bias = first.params["bias" if first.kind == "dense" else "bias_ih"].copy()
        if first.kind == "gru":  # from rest W_hh h = 0: r and z see b_hr, b_hz in the sum
            H = first.n_hidden
            bias[:2 * H] += first.params["bias_hh"][:2 * H]
            self.b_hn = first.params["bias_hh"][2 * H:]  # (H,) inside r * (...)
        elif first.kind == "lstm":  # from rest: the gates' sums hold both biases
            bias += first.params["bias_hh"]
        W = weight.T / model.x_scale[:, None]  # (p, u) on raw inputs
        bias = bias - np.dot(model.x_offset, W)  # (u,)
        a0, a1 = model.n_d * m, model.n_d * m + model.d_d * n
        self.W = np.zeros((self.K * (m + n), W.shape[1]))  # (K (m + n), u) the window's rows
        for s in range(model.n_d):  # tau slot s: u_{t-s}
            self.W[(m + n) * s:(m + n) * s + m] = W[m * s:m * (s + 1)]
        for s in range(model.d_d):  # alpha slot s: y_hat_{t-s} = y_offset + y_scale * o
            W_alpha = W[a0 + n * s:a0 + n * (s + 1)]  # (n, u)
            self.W[(m + n) * s + m:(m + n) * (s + 1)] = model.y_scale[:, None] * W_alpha
            bias += np.dot(model.y_offset, W_alpha)
        self.W_l, self.bias = W[a1:], bias  # (w, u), (u,)
        self.rest = [(layer.params["weight"].T.copy(), layer.params["bias"], layer.activation)
                     for layer in model.layers[1:]]

    def constant(self, l):
        """c (u,): the first layer's sum of the held sensors l (w,) and the biases."""
        return np.dot(l, self.W_l) + self.bias

    def first_layer(self, w, c):
        """The first layer's output rows (1 + C, u)."""
        layer = self.model.layers[0]
        g = np.dot(w, self.W)  # (1 + C, u or 3H or 4H)
        g[0] += c
        if layer.kind == "dense":
            dual_activation(g, layer.activation)
            return g
        H = layer.n_hidden
        if layer.kind == "gru":  # (G1)-(G4) with h = 0
            s = 0.5 + 0.5 * np.tanh(0.5 * g[0, :2 * H])  # (2H,) r, z
            ds = g[1:, :2 * H] * (s * (1.0 - s))  # (C, 2H) dr, dz
            n = np.tanh(g[0, 2 * H:] + s[:H] * self.b_hn)  # (H,)
            dn = (g[1:, 2 * H:] + ds[:, :H] * self.b_hn) * (1.0 - n * n)  # (C, H)
            one_z = 1.0 - s[H:]
            return np.vstack((one_z * n, one_z * dn - ds[:, H:] * n))  # (1 + C, H)
        s = 0.5 + 0.5 * np.tanh(0.5 * g[0])  # (4H,) i, f, g and o as sigmoids; g below
        gt = np.tanh(g[0, 2 * H:3 * H])  # (H,) the cell candidate
        c_new = s[:H] * gt  # (H,) from rest: c' = i * g
        dc = (g[1:, :H] * (s[:H] * (1.0 - s[:H]))) * gt \
            + s[:H] * (g[1:, 2 * H:3 * H] * (1.0 - gt * gt))  # (C, H)
        tc = np.tanh(c_new)
        o = s[3 * H:]
        do = g[1:, 3 * H:] * (o * (1.0 - o))  # (C, H)
        return np.vstack((o * tc, do * tc + o * (1.0 - tc * tc) * dc))  # (1 + C, H)

    def step(self, w, c):
        """One call of h: o (1 + C, n)."""
        a = self.first_layer(w, c)
        for W, b, activation in self.rest:
            a = np.dot(a, W)  # (1 + C, u)
            a[0] += b
            dual_activation(a, activation)
        return a


class Floor:
    """The floor of one Newton step (module docstring) for a model and ControllerConfig.

    The horizon lives in one buffer B (1 + C, N + K, m + n) of pairs (u_t, o_t), time
    running backwards (pair 0 is t = k + N): the window of call j is the K pairs from
    t = k + j on, one slice, and its output o_{k+j+1} is written into the pair before
    it. Nothing shifts.
    """

    def __init__(self, model, config: ControllerConfig):
        if config.Nc != 1 or np.ndim(config.Q) != 1:
            raise ValueError("the floor is written for Nc = 1 and a diagonal Q")
        m, n = M_INPUTS, N_OUTPUTS
        ctl = Controller(model, config)  # for the weights of Eq. (cost) as it uses them
        self.model, self.N = model, config.N
        self.h = DualModel(model)
        K, N = self.h.K, self.N
        self.y_scale = np.tile(model.y_scale, N)  # (N*n,)
        self.y_offset = np.tile(model.y_offset, N)  # (N*n,)
        self.q = np.diag(ctl.terms.Qbig) * self.y_scale ** 2  # (N*n,) Q on o, N1..N2 only
        self.lam = np.diag(ctl.terms.Lbig).copy()  # (m,)
        self.B = np.zeros((1 + m, N + K, m + n))
        self.B[1:, :N + 1, :m] = np.eye(m)[:, None, :]  # du_t/dU = I for t >= k (Nc = 1)
        self.flat = self.B.reshape(1 + m, -1)  # (1 + C, (N + K)(m + n)) the same memory

    def fill(self, B, U, state):
        """The pairs at U: u_t = U for t >= k, the past inputs and estimates before."""
        m, N, model = M_INPUTS, self.N, self.model
        B[0, :N + 1, :m] = U
        B[0, N + 1:N + model.n_d, :m] = state.u_past[:model.n_d - 1]
        B[0, N:N + model.d_d, m:] = (state.y_past - model.y_offset) / model.y_scale

    def rollout(self, U, state, rows: int = 1 + M_INPUTS):
        """O (rows, N*n): row 0 o_{k+1..k+N}, rows 1..C their derivatives d/dU."""
        m, n, N, K = M_INPUTS, N_OUTPUTS, self.N, self.h.K
        B, flat = self.B[:rows], self.flat[:rows]
        self.fill(B, U, state)
        c = self.h.constant(state.l)
        for j in range(N):
            i = (m + n) * (N - j)  # the window: pairs N - j .. N - j + K - 1
            B[:, N - j - 1, m:] = self.h.step(flat[:, i:i + K * (m + n)], c)
        return B[:, N - 1::-1, m:].reshape(rows, N * n)

    def newton(self, U, state):
        """U + dU from the Gauss-Newton gradient and Hessian at U (output and rate terms)."""
        O = self.rollout(U, state)
        D = O[1:]  # (C, N*n)
        qD = D * self.q
        e = O[0] - (state.ref - self.y_offset) / self.y_scale  # (N*n,) on o
        du = U - state.u_prev  # (m,)
        g = (np.dot(qD, e) + self.lam * du).tolist()  # half the gradient
        H = np.dot(qD, D.T).tolist()  # half the Hessian (C, C)
        H[0][0] += self.lam[0]
        H[1][1] += self.lam[1]
        det = H[0][0] * H[1][1] - H[0][1] * H[1][0]
        return U - np.array([(H[1][1] * g[0] - H[0][1] * g[1]) / det,
                             (H[0][0] * g[1] - H[1][0] * g[0]) / det])

    def check(self, U, state) -> float:
        """J's output and rate terms at U, from a rollout without derivatives."""
        e = self.rollout(U, state, 1)[0] - (state.ref - self.y_offset) / self.y_scale
        du = U - state.u_prev
        return float(np.dot(e * self.q, e) + np.dot(du * self.lam, du))

    def step(self, U0, state):
        """The floor of one step: (U, J at U)."""
        U = self.newton(U0, state)
        return U, self.check(U, state)


def check_floor(floor: Floor, problem, states, starts) -> dict:
    """Max relative difference of the floor's Y_hat, dY_hat/dU and J terms (``check``)
    to nlsoft-min's (its predictor, "chain" and CostTerms' matrices) over the given
    states and warm starts; ValueError above FLOOR_TOL."""
    c, t = problem.config, problem.terms
    worst = {"y_hat": 0.0, "dy_hat_du": 0.0, "J_output_rate": 0.0}
    for state, U0 in zip(states, starts):
        Y_ref, X = predict_horizon(problem.model, U0[None, :], state.u_past, state.y_past,
                                   state.l, c.N, c.Nc)
        D_ref, _ = horizon_derivatives(problem.model, X, c.Nc, "chain", c.eps, problem.S_list)
        e, du = Y_ref[0] - state.ref, U0 - state.u_prev
        J_ref = np.dot(e, np.dot(t.Qbig, e)) + np.dot(du, np.dot(t.Lbig, du))
        O = floor.rollout(U0, state)
        Y, D = floor.y_offset + floor.y_scale * O[0], floor.y_scale * O[1:]
        for key, mine, ref in (("y_hat", Y, Y_ref[0]), ("dy_hat_du", D, D_ref.T),
                               ("J_output_rate", floor.check(U0, state), J_ref)):
            worst[key] = max(worst[key], float(np.max(np.abs(mine - ref)) / np.max(np.abs(ref))))
    if max(worst.values()) > FLOOR_TOL:
        raise ValueError(f"the floor does not compute nlsoft-min's rollout: {worst}")
    return worst


def timed(fn, *args) -> float:
    """Wall time [ms] of one call."""
    t0 = time.perf_counter()
    fn(*args)
    return 1e3 * (time.perf_counter() - t0)


def benchmark_model(name: str, seed: int, seconds: float | None, log) -> dict:
    """nlsoft-min/chain's closed loop on the Eight, then on each of its states the floor's
    pieces and IPOPT's solve, from the same warm starts."""
    model = load_model(Path("weights") / f"{name}.json")
    config = ControllerConfig()
    problem = peers.Problem(model, config)
    run = peers.closed_loop(Controller(model, config), problem, seed, seconds, record=True)
    states, starts = run["states"], run["starts"]
    floor = Floor(model, config)
    agreement = check_floor(floor, problem, states, starts)
    ipopt = peers.IpoptSolver(problem)
    for state, U0 in zip(states[:20], starts[:20]):  # warm-up of both
        floor.step(U0, state)
        ipopt.solve(U0, state)
    ms = {key: [] for key in ("rollout", "rollout_newton", "floor_step", "ipopt_solve")}
    for state, U0 in zip(states, starts):  # the floor's pieces, one after another, warm
        ms["rollout"].append(timed(floor.rollout, U0, state))
        ms["rollout_newton"].append(timed(floor.newton, U0, state))
        ms["floor_step"].append(timed(floor.step, U0, state))
    for state, U0 in zip(states, starts):  # then IPOPT, apart: it evicts the floor's caches
        ms["ipopt_solve"].append(timed(ipopt.solve, U0, state))
    median = {key: float(np.median(v)) for key, v in ms.items()}
    median["nlsoft_min_chain_step"] = float(np.median(run["step_ms"]))
    best = median["ipopt_solve"] / median["floor_step"]
    log(f"{name}: {len(states)} states; floor step {median['floor_step']:.4f} ms (rollout "
        f"{median['rollout']:.4f}, with Newton {median['rollout_newton']:.4f}), IPOPT's "
        f"solve {median['ipopt_solve']:.4f} ms, nlsoft-min/chain's step "
        f"{median['nlsoft_min_chain_step']:.4f} ms: at most {best:.1f}x (goal "
        f"{GOAL_SPEEDUP:g}x); agreement with nlsoft-min {agreement}")
    return {"n_params": model.n_params, "states": len(states), "median_ms": median,
            "p99_ms": {key: float(np.percentile(v, 99)) for key, v in ms.items()},
            "agreement_with_nlsoft_min": agreement,
            "ipopt_over_floor": best, "ipopt_over_rollout": median["ipopt_solve"]
            / median["rollout"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", required=True, help="write the results here")
    ap.add_argument("--models", nargs="+", default=list(peers.MODELS),
                    choices=("fc", "gru", "lstm"))
    ap.add_argument("--seed", type=int, default=0, help="twin seed")
    ap.add_argument("--seconds", type=float, default=None,
                    help="length of the Eight [s]; default the path's own (20 s)")
    args = ap.parse_args()
    t0 = time.perf_counter()
    results = {"environment": peers.environment(), "config": vars(ControllerConfig()).copy(),
               "seed": args.seed, "goal_speedup": GOAL_SPEEDUP, "models": {}}
    with threadpool_limits(1):  # one control loop, one core, as peers.py
        for name in args.models:
            results["models"][name] = benchmark_model(name, args.seed, args.seconds,
                                                      lambda msg: print(msg, flush=True))
    results["wall_s"] = time.perf_counter() - t0
    Path(args.json).write_text(json.dumps(results, indent=1, default=float) + "\n")
    print(f"{results['wall_s']:.0f} s in all")


if __name__ == "__main__":
    main()
