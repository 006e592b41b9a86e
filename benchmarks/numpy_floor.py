"""How fast could a NumPy Newton step on the peers' problem be at best? (issue 6, part 1)

Run from the repository root: ``python3 benchmarks/numpy_floor.py --json OUT`` (needs
benchmarks/requirements.txt; options ``--models``, ``--seed``, ``--seconds``).

The issue's goal is nlsoft-min at least 20x faster per step than CasADi + IPOPT
(peers.py). nlsoft-min's step is a sequence of small NumPy calls, and on arrays of a few
dozen numbers a call costs its overhead, not its arithmetic. So this script writes the
least a Newton step on this problem has to compute, with as few NumPy calls as we
managed, and times it on the states nlsoft-min/chain visits on the Eight, beside IPOPT's
solve of the same states from the same warm starts, in one run:

    rollout   the N calls of h at the warm start U0 with dY_hat/dU, the exact derivative
              of the recursion (nlsoft-min's "chain"), by the complex step: C complex
              rows, row c fed u = U0 + i H_CS e_c, run through the same calls as the
              values (``FoldedModel``), give the values as real parts and the
              derivatives times H_CS as imaginary parts, to rounding. Folded into the
              weights once: the input normalisation, the biases (through a column that
              stays 1), the sigmoids' halving and the output scaling (the model runs on
              its last layer's output o, the cost compares o with the reference mapped
              onto o). The held sensors' share of the first layer's sum is one dot per
              step. The recursion's queues are one buffer read through sliding windows
              made once (``Floor``), and every call writes into arrays made once, so
              nothing is shifted or allocated per call. The GRU and LSTM start from
              rest, as the shipped models do (the LSTM's idle forget gate dropped).
    newton    the Gauss-Newton gradient and Hessian of the output and rate terms of
              Eq. (cost) (no barrier; Q and Lambda diagonal, as the defaults), and the
              2x2 Newton step solved in Python floats (Nc = 1, m = 2)
    check     the rollout without derivatives (one real row) at the new U, for J there:
              the least a step needs to know that J did not increase (the issue asks
              for it)

The floor (those three) leaves out the barrier, the damping, the projection, the line
search's other candidates, the estimate update and every check of the inputs. The
complete step (``Floor.complete_step``) puts them back, as the issue asks of every step,
in as few calls as we managed: the sensors and references checked, the barrier in J, g
and H, the Newton step and its damped variants (solver.ALPHAS, TRUST_DAMPING) projected
onto the command box and costed in one batch, J never raised, the estimate and the
queues advanced; it is not nlsoft-min's step (no tie rule, no blend).

``check_floor`` first shows on every state that the floor's Y_hat, dY_hat/dU, Newton
step and J terms, and the complete step's J and next estimate, are nlsoft-min's, to
FLOOR_TOL, at the warm start and at a U away from it (where the rate terms count). Each
state is timed once per piece (medians over the states, [ms]); the floor's pieces in one
pass, IPOPT's solve in another (it evicts the floor's caches). IPOPT is timed as
``peers.IpoptSolver.solve`` alone, without the controller around it: a whole step adds
the same controller around both, which brings the ratio nearer 1. So
``ipopt_over_floor`` and ``ipopt_over_complete_step`` estimate what a NumPy step could
gain at most over IPOPT on this problem. They are estimates, not proofs: a cleverer
kernel may need fewer calls than this one (a first version, with derivative rows carried
by hand and a check that ran the derivative code on empty rows, was 2.4 times as slow
on FC).
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np
import peers
from threadpoolctl import threadpool_limits

from nlsoft_min.cli import OneLineParser
from nlsoft_min.controller import Controller, ControllerConfig
from nlsoft_min.derivatives import horizon_derivatives
from nlsoft_min.errors import InputError
from nlsoft_min.files import atomic_open, check_writable
from nlsoft_min.model import M_INPUTS, N_OUTPUTS, load_model
from nlsoft_min.predictor import predict_horizon
from nlsoft_min.solver import ALPHAS, TRUST_DAMPING
from nlsoft_min.trajectories import RAMP_S

FLOOR_TOL = 1e-10  # max relative difference of each checked figure to nlsoft-min's
GOAL_SPEEDUP = peers.GOAL_SPEEDUP
H_CS = 1e-30  # the complex step: f(x + i H_CS d) = f(x) + i H_CS f'(x) d, to rounding
WARMUP_STATES = 20  # states solved by the floor and by IPOPT before any timing
MAX_PATH_S = 600.0  # longest Eight timed [s]: 72,000 states, minutes per model


RELU, TANH = (np.maximum, 0.0), (np.tanh, None)  # (ufunc, its second input or None)
ACTIVATIONS = {"relu": RELU, "tanh": TANH, "linear": None}  # the layers' the floor runs
# What a column that must stay 1 through its layer's activation holds before it: relu
# and linear keep 1, and tanh(40) is 1.0 exactly in float64, so the activation can run
# on the whole contiguous array (on a view without that column it cost 0.7 us a call).
ONE_BEFORE = {None: 1.0, RELU: 1.0, TANH: 40.0}


def activation_of(layer):
    """The layer's activation as (ufunc, arguments), None for linear; ValueError else."""
    if layer.activation not in ACTIVATIONS:
        raise ValueError(f"activation {layer.activation!r}: not in the floor")
    return ACTIVATIONS[layer.activation]


class FoldedModel:
    """The model h with everything constant folded into its weights, run on rows of
    inputs in arrays made once.

    It runs in "o-space", on its last layer's output o: y_hat = y_offset + y_scale * o
    [mm]. A call takes the window w (R, K P) of K = max(n_d, d_d) pairs, newest first,
    each P = m + n + 1 wide: (u_t, o_t, 1). The first layer's row of pair 0's 1 holds
    ``c``, its biases and the share of the held sensors l, written once per step by
    ``set_constant``. Every later layer's bias rides on a column that stays 1 (the
    activations run on the other columns). The sigmoids are 0.5 + 0.5 tanh(a / 2) with
    the halving in the weights, and the 0.5 of the recurrent cell's output goes into
    the next layer's; the LSTM's forget gate, idle from rest, is dropped. The rows may
    be real (values) or complex (values and, times i H_CS, derivatives): the same calls
    compute both, for tanh and the products are analytic and relu, np.maximum on complex
    numbers, takes the branch of the real part (a tie at exactly 0 would give the
    derivative 1 where nlsoft-min takes 0).
    """

    def __init__(self, model):
        m, n = M_INPUTS, N_OUTPUTS
        if len(model.layers) < 2 or model.layers[-1].kind != "dense":
            raise ValueError("the floor is written for models whose later layers are dense")
        self.model, self.K, self.P = model, max(model.n_d, model.d_d), m + n + 1
        first = model.layers[0]
        self.kind, H = first.kind, getattr(first, "n_hidden", 0)
        weight = first.params["weight" if self.kind == "dense" else "weight_ih"]
        bias = first.params["bias" if self.kind == "dense" else "bias_ih"].copy()
        W = weight.T / model.x_scale[:, None]  # (p, u) on raw inputs
        bias -= np.dot(model.x_offset, W)
        a0 = model.n_d * m
        W0 = np.zeros((self.K * self.P, W.shape[1]))  # (K P, u) the window's rows
        for s in range(model.n_d):  # tau slot s: u_{t-s}
            W0[self.P * s:self.P * s + m] = W[m * s:m * (s + 1)]
        for s in range(model.d_d):  # alpha slot s: y_hat_{t-s} = y_offset + y_scale * o
            W_alpha = W[a0 + n * s:a0 + n * (s + 1)]  # (n, u)
            W0[self.P * s + m:self.P * s + m + n] = model.y_scale[:, None] * W_alpha
            bias += np.dot(model.y_offset, W_alpha)
        W_l = W[a0 + model.d_d * n:]  # (w, u) the sensors' rows
        cell_scale = 0.5  # a recurrent cell's output comes out doubled
        if self.kind == "dense":
            self.first_activation = activation_of(first)
            columns, halve, cell_scale = np.arange(W.shape[1]), np.ones(W.shape[1]), 1.0
        elif self.kind == "gru":  # from rest W_hh h = 0: r and z see b_hr, b_hz in the sum
            columns, halve = np.arange(3 * H), np.r_[np.full(2 * H, 0.5), np.ones(H)]
            bias[:2 * H] += first.params["bias_hh"][:2 * H]
            self.b_hn = 0.5 * first.params["bias_hh"][2 * H:]  # (H,) r b_hn = (1 + t_r) b_hn / 2
            bias[2 * H:] += self.b_hn
        elif self.kind == "lstm":  # from rest: c' = i g, h' = o tanh(c'); f is idle
            bias += first.params["bias_hh"]
            columns = np.r_[0:H, 2 * H:4 * H]  # i, g, o
            halve = np.r_[np.full(H, 0.5), np.ones(H), np.full(H, 0.5)]
        else:
            raise ValueError(f"layer {self.kind!r}: not in the floor")
        self.W0 = W0[:, columns] * halve  # (K P, u')
        self.W_l = W_l[:, columns] * halve  # (w, u')
        self.bias = bias[columns] * halve  # (u',)
        self.c_row = m + n  # the window's row of pair 0's 1
        if self.kind == "dense":  # a column that stays 1, for the next layer's bias
            self.W0 = np.hstack((self.W0, np.zeros((len(self.W0), 1))))
            self.W0[self.c_row, -1] = ONE_BEFORE[self.first_activation]
        self.later = []  # [(W (u_in + 1, u_out [+ 1]), activation)]: bias rows, 1 columns
        for k, layer in enumerate(model.layers[1:], start=1):
            W_k = np.vstack((layer.params["weight"].T * (cell_scale if k == 1 else 1.0),
                             layer.params["bias"]))  # (u_in + 1, u_out)
            if k < len(model.layers) - 1:  # not the last: keep a 1 for the next bias
                W_k = np.hstack((W_k, np.zeros((len(W_k), 1))))
                W_k[-1, -1] = ONE_BEFORE[activation_of(layer)]
            self.later.append((W_k, activation_of(layer)))
        self.programs = []  # the arrays of every program made, for set_constant

    def program(self, R: int, dtype):
        """The weights in ``dtype`` and the arrays (R, ...) a call works in, made once."""
        H = getattr(self.model.layers[0], "n_hidden", 0)
        W0 = self.W0.astype(dtype)
        g = np.zeros((R, W0.shape[1]), dtype)  # (R, u') the first layer's sums
        if self.kind == "dense":
            cell = ()
            a = g  # its output is its sums, activated in place
        else:
            a = np.zeros((R, H + 1), dtype)  # (R, H + 1) h' and a 1
            a[:, H] = 1.0
            gates = 2 * H if self.kind == "gru" else 3 * H  # the tanh of r, z / of i, g, o
            cell = (np.zeros((R, gates), dtype), np.zeros((R, H), dtype))  # t, and n / c
        later = []
        for W_k, activation in self.later:
            y = np.zeros((R, W_k.shape[1]), dtype)
            later.append((W_k.astype(dtype), y, activation))
        program = (W0, g, cell, a, later)
        self.programs.append(program)
        return program

    def set_constant(self, l):
        """The first layer's row of the 1, in every program: its biases and the held
        sensors l (w,)."""
        c = np.dot(l, self.W_l) + self.bias  # (u',)
        for program in self.programs:
            program[0][self.c_row, :len(c)] = c

    def rollout(self, windows, program):
        """The N calls of h, each on its window (R, K P), o (R, n) into its output slot.
        One loop per kind of first layer, so that no call tests the kind."""
        W0, g, cell, a, later = program
        dot, tanh, mul, add = np.dot, np.tanh, np.multiply, np.add
        (W_last, y_last, last), mid = later[-1], later[:-1]
        act_last, arg_last = last or (None, None)
        H = a.shape[1] - 1

        def rest(x, out):  # (no *args in the calls: unpacking cost 0.2 us a call)
            """The dense layers after the first, from its output x."""
            for W_k, y, (act, arg) in mid:
                dot(x, W_k, out=y)
                if arg is None:
                    act(y, out=y)
                else:
                    act(y, arg, out=y)
                x = y
            dot(x, W_last, out=y_last)
            if act_last is None:
                out[...] = y_last
            elif arg_last is None:
                act_last(y_last, out=out)
            else:
                act_last(y_last, arg_last, out=out)

        if self.kind == "gru":  # (G1)-(G4) with h = 0, times 2
            t, n = cell
            t_r, t_z, g_rz, g_n, h = t[:, :H], t[:, H:], g[:, :2 * H], g[:, 2 * H:], a[:, :H]
            for w, out in windows:
                dot(w, W0, out=g)
                tanh(g_rz, out=t)  # r = (1 + t_r) / 2, z = (1 + t_z) / 2
                mul(t_r, self.b_hn, out=n)
                add(n, g_n, out=n)
                tanh(n, out=n)
                np.subtract(1.0, t_z, out=h)  # 2 (1 - z)
                mul(h, n, out=h)
                rest(a, out)
        elif self.kind == "lstm":  # c' = i g, h' = o tanh(c'), times 2
            t, c = cell
            t_i, t_g, t_o, h = t[:, :H], t[:, H:2 * H], t[:, 2 * H:], a[:, :H]
            for w, out in windows:
                dot(w, W0, out=g)
                tanh(g, out=t)  # i, o = (1 + t) / 2; g = t
                add(t_i, 1.0, out=c)
                mul(c, t_g, out=c)
                mul(c, 0.5, out=c)
                tanh(c, out=c)
                add(t_o, 1.0, out=h)
                mul(h, c, out=h)
                rest(a, out)
        elif not mid and self.first_activation is RELU and last is TANH:  # FC, written out
            maximum = np.maximum
            for w, out in windows:
                dot(w, W0, out=g)
                maximum(g, 0.0, out=g)
                dot(g, W_last, out=y_last)
                tanh(y_last, out=out)
        else:  # any other dense first layer
            act0, arg0 = self.first_activation or (None, None)
            for w, out in windows:
                dot(w, W0, out=g)
                if act0 is None:
                    pass
                elif arg0 is None:
                    act0(g, out=g)
                else:
                    act0(g, arg0, out=g)
                rest(a, out)


class Floor:
    """The floor of one Newton step (module docstring) for a model and ControllerConfig.

    The horizon lives in a buffer (R, N + K, P) of pairs (u_t, o_t, 1), time running
    backwards (pair 0 is t = k + N): the window of call j is the K pairs from t = k + j
    on, one slice, and its output o_{k+j+1} goes into the pair before it. The windows
    and outputs are views made once. The rollout with derivatives runs on C complex rows,
    row c with u_t = U + i H_CS e_c for t >= k; the check on one real row.
    """

    def __init__(self, model, config: ControllerConfig):
        if config.Nc != 1 or np.ndim(config.Q) != 1 or np.ndim(config.Lam) != 1:
            raise ValueError("the floor is written for Nc = 1 and diagonal Q and Lambda")
        if M_INPUTS != 2:
            raise ValueError("the floor's Newton step solves 2 x 2 (m = 2)")
        m = M_INPUTS
        ctl = Controller(model, config)  # for the weights of Eq. (cost) as it uses them
        self.model, self.N = model, config.N
        self.h = FoldedModel(model)
        N, K, P = self.N, self.h.K, self.h.P
        self.y_scale = np.tile(model.y_scale, N)  # (N*n,)
        self.y_offset = np.tile(model.y_offset, N)  # (N*n,)
        self.q = np.diag(ctl.terms.Qbig) * self.y_scale ** 2  # (N*n,) Q on o, N1..N2 only
        self.lam = np.diag(ctl.terms.Lbig).copy()  # (m,)
        self.B_dual = np.zeros((m, N + K, P), dtype=complex)  # (C, N + K, P) derivatives'
        self.B_dual[:, :N + 1, :m] = 1j * H_CS * np.eye(m)[:, None, :]  # du_t/dU, t >= k
        self.B_value = np.zeros((1, N + K, P))  # (1, N + K, P) the check's
        for B in (self.B_dual, self.B_value):
            B[:, :, -1] = 1.0
        self.windows_dual, self.windows_value = self.views(self.B_dual), self.views(self.B_value)
        self.program_dual, self.program_value = self.h.program(m, complex), self.h.program(1, float)
        # complete_step: the controller's command box, barrier, sensor range and the line
        # search's batch of candidates (solver.newton_iteration: ALPHAS, TRUST_DAMPING)
        self.box = list(zip(ctl.lo.tolist(), ctl.hi.tolist()))  # [(lo_i, hi_i)] [rad]
        self.pole_lo, self.pole_hi = ctl.terms.lo.copy(), ctl.terms.hi.copy()  # (m,) each
        self.poles = list(zip(self.pole_lo.tolist(), self.pole_hi.tolist()))  # as floats
        self.s, self.barrier_zero = ctl.terms.s, float(np.sum(ctl.terms.barrier_zero))
        self.sensor_range = ctl.config.sensor_range
        B = len(ALPHAS) + len(TRUST_DAMPING)
        self.B_batch = np.zeros((B, N + K, P))  # (B, N + K, P) the candidates'
        self.B_batch[:, :, -1] = 1.0
        self.windows_batch, self.program_batch = self.views(self.B_batch), self.h.program(B, float)
        self.u_past, self.y_past = np.zeros((model.n_d - 1, m)), np.zeros((model.d_d, N_OUTPUTS))
        self.ones_m = np.ones(m)  # (m,) sums the candidates' barrier terms in one dot

    def views(self, B):
        """[(window of call j, its output's slot)] of the buffer B, j = 0 .. N-1."""
        m, n, N, K, P = M_INPUTS, N_OUTPUTS, self.N, self.h.K, self.h.P
        flat = B.reshape(len(B), -1)  # (R, (N + K) P) the same memory
        return [(flat[:, P * (N - j):P * (N - j + K)], B[:, N - j - 1, m:m + n])
                for j in range(N)]

    def fill(self, B, U, state):
        """The values of the pairs at U: u_t = U for t >= k, before k the past inputs and
        estimates (real parts only: a complex buffer keeps its steps)."""
        m, N, model = M_INPUTS, self.N, self.model
        values = B.real if np.iscomplexobj(B) else B
        values[:, :N + 1, :m] = U
        values[:, N + 1:N + model.n_d, :m] = state.u_past[:model.n_d - 1]
        values[:, N:N + model.d_d, m:m + N_OUTPUTS] = ((state.y_past - model.y_offset)
                                                       / model.y_scale)

    def rollout(self, U, state):
        """(o (N*n,), do/dU (C, N*n)): o_{k+1..k+N} and their derivatives."""
        m, n, N = M_INPUTS, N_OUTPUTS, self.N
        self.fill(self.B_dual, U, state)
        self.h.set_constant(state.l)
        self.h.rollout(self.windows_dual, self.program_dual)
        O = self.B_dual[:, N - 1::-1, m:m + n].reshape(m, N * n)  # (C, N*n)
        return O[0].real, O.imag * (1.0 / H_CS)

    def values(self, U, state):
        """o_{k+1..k+N} (N*n,) at U, without derivatives (after ``rollout`` of the same
        state, whose constant row it reuses)."""
        m, n, N = M_INPUTS, N_OUTPUTS, self.N
        self.fill(self.B_value, U, state)
        self.h.rollout(self.windows_value, self.program_value)
        return self.B_value[0, N - 1::-1, m:m + n].reshape(N * n)

    def gauss_newton(self, U, state, o, D):
        """(e (N*n,) on o, du [rad], half g, half H) of the output and rate terms at U
        (m,) from the rollout's o and do/dU (C, N*n); du, g and H in Python floats."""
        e = o - (state.ref - self.y_offset) / self.y_scale
        qD = D * self.q
        u, lam = U.tolist(), self.lam.tolist()
        du = [u[i] - float(state.u_prev[i]) for i in range(M_INPUTS)]
        g = np.dot(qD, e).tolist()  # half the gradient
        H = np.dot(qD, D.T).tolist()  # half the Hessian (C, C)
        for i in range(M_INPUTS):
            g[i] += lam[i] * du[i]
            H[i][i] += lam[i]
        return e, du, g, H

    def newton(self, U, state):
        """U + dU from the Gauss-Newton gradient and Hessian at U (output and rate terms)."""
        o, D = self.rollout(U, state)  # (N*n,), (C, N*n)
        _, _, g, H = self.gauss_newton(U, state, o, D)
        det = H[0][0] * H[1][1] - H[0][1] * H[1][0]
        return U - np.array([(H[1][1] * g[0] - H[0][1] * g[1]) / det,
                             (H[0][0] * g[1] - H[1][0] * g[0]) / det])

    def check(self, U, state) -> float:
        """J's output and rate terms at U, from a rollout without derivatives."""
        e = self.values(U, state) - (state.ref - self.y_offset) / self.y_scale
        du = U - state.u_prev
        return float(np.dot(e * self.q, e) + np.dot(du * self.lam, du))

    def step(self, U0, state):
        """The floor of one step: (U, J at U)."""
        U = self.newton(U0, state)
        return U, self.check(U, state)

    def barrier(self, U):
        """The barrier of Eq. (cost) at U (m,) (Python floats), with half its gradient
        and half its second derivative (diagonal)."""
        J, g, h = -self.barrier_zero, [], []
        for u, (lo, hi) in zip(U, self.poles):
            lower, upper = u - lo, hi - u
            J += self.s / lower + self.s / upper
            g.append(0.5 * self.s * (1.0 / (upper * upper) - 1.0 / (lower * lower)))
            h.append(self.s * (1.0 / lower ** 3 + 1.0 / upper ** 3))
        return J, g, h

    def cost_terms(self, U, state, o, D):
        """(J, half g, half H) at U (m,) from the rollout's o and do/dU (Python floats):
        Eqs. (cost), (cost1), (cost2) with the barrier, Gauss-Newton."""
        e, du, g, H = self.gauss_newton(U, state, o, D)
        Jb, gb, hb = self.barrier(U.tolist())
        lam = self.lam.tolist()
        J = float(np.dot(e * self.q, e)) + Jb + sum(lam[i] * du[i] * du[i]
                                                    for i in range(M_INPUTS))
        for i in range(M_INPUTS):
            g[i] += gb[i]
            H[i][i] += hb[i]
        return J, g, H

    def complete_step(self, U0, state):
        """The floor with what the issue asks of every step besides: the sensors checked
        against their range and the references to be finite (a fault holds the command),
        the barrier in J, g and H, damping and projection onto the command box, J of the
        line search's candidates in one batch (never higher than at U0), and the estimate
        and queues advanced. Returns (U, J, y_hat_{k+1}) or None for a fault. A floor, not
        nlsoft-min's step: no tie rule or blend, and its U need not be nlsoft-min's."""
        l, ref = state.l, state.ref
        lo_s, hi_s = self.sensor_range
        if not (lo_s <= l.min() and l.max() <= hi_s and math.isfinite(ref.sum())):
            return None  # NaN fails both comparisons
        o, D = self.rollout(U0, state)
        J0, (g0, g1), ((H00, H01), (H10, H11)) = self.cost_terms(U0, state, o, D)
        scale = max(abs(H00) + abs(H01), abs(H10) + abs(H11))  # gershgorin
        (l0, h0), (l1, h1) = self.box
        u00, u01 = U0.tolist()
        candidates = []  # the Newton step times ALPHAS, then the damped ones, projected
        for mu in (0.0,) + TRUST_DAMPING:
            a, d = H00 + mu * scale, H11 + mu * scale
            det = a * d - H01 * H10
            if not (a > 0.0 and det > 0.0):  # not positive definite: no step of this mu
                continue
            x0, x1 = -(d * g0 - H01 * g1) / det, -(a * g1 - H10 * g0) / det
            for alpha in (ALPHAS if mu == 0.0 else (1.0,)):
                candidates.append([min(max(u00 + alpha * x0, l0), h0),
                                   min(max(u01 + alpha * x1, l1), h1)])
        m, n, N, rows = M_INPUTS, N_OUTPUTS, self.N, len(candidates)
        best, J = -1, J0
        if rows:
            Uc = np.array(candidates)  # (B', m)
            self.fill(self.B_batch[:rows], Uc[:, None, :], state)
            self.h.rollout([(w[:rows], out[:rows]) for w, out in self.windows_batch]
                           if rows < len(self.B_batch) else self.windows_batch,
                           self.program_batch)
            O = self.B_batch[:rows, N - 1::-1, m:m + n].reshape(rows, N * n)  # (B', N*n)
            E = O - (ref - self.y_offset) / self.y_scale
            dU = Uc - state.u_prev
            costs = (np.dot(E * E, self.q) + np.dot(dU * dU, self.lam)
                     + np.dot(self.s / (Uc - self.pole_lo) + self.s / (self.pole_hi - Uc),
                              self.ones_m)).tolist()  # (B',) J less barrier_zero
            for i in range(rows):
                if costs[i] - self.barrier_zero < J:
                    best, J = i, costs[i] - self.barrier_zero
        U = Uc[best] if best >= 0 else U0
        o_next = O[best, :n] if best >= 0 else o[:n]  # y_hat_{k+1} on o, at the U taken
        y_next = self.model.y_offset + self.model.y_scale * o_next  # (n,) [mm]
        self.u_past[1:] = state.u_past[:-1]  # the queues, as the controller's advance
        self.u_past[0] = U
        self.y_past[1:] = state.y_past[:-1]
        self.y_past[0] = y_next
        return U, J, y_next


def check_floor(floor: Floor, problem, states, starts) -> dict:
    """Max relative difference of the floor's Y_hat, dY_hat/dU, Newton step dU and J
    terms (``check``) to nlsoft-min's (its predictor, "chain", and the Gauss-Newton step
    and J terms from CostTerms' matrices, solved by np.linalg.solve), and of the
    complete step's J, g and H (CostTerms.cost_gradient_hessian, halved), the J of the U
    it takes (CostTerms.cost) and its next estimate (the predictor); with how far J rose
    (relative) and how far U left the command box [rad], both 0 when right. Over the
    given states, at each warm start U0 and at U0 + CHECK_DU_RAD (the warm start equals
    the last command, so only there do the rate terms count); ValueError above FLOOR_TOL."""
    c, t = problem.config, problem.terms
    worst = {"y_hat": 0.0, "dy_hat_du": 0.0, "newton_dU": 0.0, "J_output_rate": 0.0,
             "complete_J0": 0.0, "complete_g": 0.0, "complete_H": 0.0, "complete_J_taken": 0.0,
             "complete_y_next": 0.0, "complete_J_rise": 0.0, "complete_outside_box": 0.0}
    for state, U0 in zip(states, starts):
        for U in (U0, U0 + np.array(peers.CHECK_DU_RAD)):
            Y_ref, X = predict_horizon(problem.model, U[None, :], state.u_past,
                                       state.y_past, state.l, c.N, c.Nc)
            D_ref, _ = horizon_derivatives(problem.model, X, c.Nc, "chain", c.eps,
                                           problem.S_list)
            e, du = Y_ref[0] - state.ref, U - state.u_prev
            g = np.dot(D_ref.T, np.dot(t.Qbig, e)) + np.dot(t.Lbig, du)
            H = np.dot(D_ref.T, np.dot(t.Qbig, D_ref)) + t.Lbig
            J_ref = np.dot(e, np.dot(t.Qbig, e)) + np.dot(du, np.dot(t.Lbig, du))
            o, D = floor.rollout(U, state)
            figures = (("y_hat", floor.y_offset + floor.y_scale * o, Y_ref[0]),
                       ("dy_hat_du", floor.y_scale * D, D_ref.T),
                       ("newton_dU", floor.newton(U, state) - U, -np.linalg.solve(H, g)),
                       ("J_output_rate", floor.check(U, state), J_ref))
            J_c, g_c, H_c = t.cost_gradient_hessian(Y_ref[0], state.ref, D_ref, None, U,
                                                    state.u_prev)
            J_f, g_f, H_f = floor.cost_terms(U, state, o, D)
            figures += (("complete_J0", J_f, J_c), ("complete_g", np.array(g_f), 0.5 * g_c),
                        ("complete_H", np.array(H_f), 0.5 * H_c))
            done = floor.complete_step(U, state)  # None: a fault, none in these loops
            U_new, J_new, y_next = done if done is not None else (U, np.nan, np.nan)
            Y_new, _ = predict_horizon(problem.model, U_new[None, :], state.u_past,
                                       state.y_past, state.l, c.N, c.Nc)
            J_start = problem.cost(U, state)
            figures += (("complete_J_taken", J_new, problem.cost(U_new, state)),
                        ("complete_y_next", y_next, Y_new[0, :N_OUTPUTS]))
            worst["complete_J_rise"] = max(worst["complete_J_rise"],
                                           (J_new - J_start) / abs(J_start))
            outside = np.maximum(problem.lo - U_new, U_new - problem.hi)  # > 0: out of the box
            worst["complete_outside_box"] = max(worst["complete_outside_box"],
                                                float(np.max(outside)) if np.any(outside > 0)
                                                else 0.0)
            for key, mine, ref in figures:
                worst[key] = max(worst[key],
                                 float(np.max(np.abs(mine - ref)) / np.max(np.abs(ref))))
    bad = {key: value for key, value in worst.items() if value > FLOOR_TOL}
    if bad:
        raise ValueError(f"the floor does not compute nlsoft-min's rollout: {bad} over "
                         f"{FLOOR_TOL:g}")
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
    for state, U0 in zip(states[:WARMUP_STATES], starts[:WARMUP_STATES]):  # warm-up
        floor.step(U0, state)
        ipopt.solve(U0, state)
    ms = {key: [] for key in ("rollout", "rollout_newton", "floor_step", "complete_step",
                              "ipopt_solve")}
    for state, U0 in zip(states, starts):  # the floor's pieces, one after another, warm
        ms["rollout"].append(timed(floor.rollout, U0, state))
        ms["rollout_newton"].append(timed(floor.newton, U0, state))
        ms["floor_step"].append(timed(floor.step, U0, state))
        ms["complete_step"].append(timed(floor.complete_step, U0, state))
    for state, U0 in zip(states, starts):  # then IPOPT, apart: it evicts the floor's caches
        ms["ipopt_solve"].append(timed(ipopt.solve, U0, state))
    median = {key: float(np.median(v)) for key, v in ms.items()}
    median["nlsoft_min_chain_step"] = float(np.median(run["step_ms"]))
    best = median["ipopt_solve"] / median["floor_step"]
    complete = median["ipopt_solve"] / median["complete_step"]
    log(f"{name}: {len(states)} states; floor step {median['floor_step']:.4f} ms (rollout "
        f"{median['rollout']:.4f}, with Newton {median['rollout_newton']:.4f}), complete "
        f"{median['complete_step']:.4f} ms, IPOPT's solve {median['ipopt_solve']:.4f} ms, "
        f"nlsoft-min/chain's step {median['nlsoft_min_chain_step']:.4f} ms: at most "
        f"{best:.1f}x, complete {complete:.1f}x (goal {GOAL_SPEEDUP:g}x); agreement with "
        f"nlsoft-min {agreement}")
    return {"n_params": model.n_params, "states": len(states), "median_ms": median,
            "p99_ms": {key: float(np.percentile(v, 99)) for key, v in ms.items()},
            "agreement_with_nlsoft_min": agreement,
            "ipopt_over_floor": best, "ipopt_over_complete_step": complete,
            "ipopt_over_rollout": median["ipopt_solve"] / median["rollout"]}


def main() -> None:
    ap = OneLineParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", required=True, help="write the results here")
    ap.add_argument("--models", nargs="+", default=list(peers.MODELS),
                    choices=("fc", "gru", "lstm"))
    ap.add_argument("--seed", type=int, default=0, help="twin seed")
    ap.add_argument("--seconds", type=float, default=None,
                    help="length of the Eight [s]; default the path's own (20 s)")
    ap.run(run)


def run(args) -> None:
    """The measurement of the module docstring, for ``args.models``."""
    if args.seed < 0:
        raise InputError(f"--seed {args.seed}: must be 0 or more")
    if args.seconds is not None and not RAMP_S < args.seconds <= MAX_PATH_S:
        raise InputError(f"--seconds {args.seconds}: from the {RAMP_S:g} s ramp to "
                         f"{MAX_PATH_S:g} s")
    check_writable(f"--json {args.json}", args.json)  # before the work, not after it
    t0 = time.perf_counter()
    results = {"started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
               "environment": peers.environment(), "config": vars(ControllerConfig()).copy(),
               "seed": args.seed, "goal_speedup": GOAL_SPEEDUP, "models": {}}
    with threadpool_limits(1):  # one control loop, one core, as peers.py
        for name in args.models:
            results["models"][name] = benchmark_model(name, args.seed, args.seconds,
                                                      lambda msg: print(msg, flush=True))
    results["wall_s"] = time.perf_counter() - t0
    with atomic_open(args.json) as f:
        f.write(json.dumps(results, indent=1, default=float) + "\n")
    print(f"{results['wall_s']:.0f} s in all")


if __name__ == "__main__":
    main()
