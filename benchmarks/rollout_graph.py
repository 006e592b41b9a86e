"""nlsoft-min's control problem written once over an array backend, for the peer solvers.

CasADi (symbolic SX, exact automatic differentiation for IPOPT) and PyTorch (autograd)
need the network, the N-step rollout and the cost in their own array types. They are
written here once, over a backend of seven operations (``CasadiOps``, ``TorchOps``),
with the symbols and order of the NumPy code they copy:

    normalisation  x_n = (x - x_offset) / x_scale, y_hat = y_offset + y_scale h_n  model.py
    Dense          (D1) a = x W^T + b,  (D2) y = act(a)                            layers.py
    GRU, h = 0     (G1) r = sigma(W_ir x + b_ir + W_hr h + b_hr) ... (G4)          layers.py
    LSTM, h = c = 0  (L1) i = sigma(a_i) ... (L6) h' = o * tanh(c')                layers.py
    rollout        call j: tau_j shifts in U, alpha_j the own predictions, l held  predictor.py
    cost           J = e Qbig e^T + dU Lbig dU^T + sum(s/(U-lo) + s/(hi-U) - 4s/r)  cost.py

Every call of h starts from zero hidden states, as the controller's models do
(``carry_state`` off). Arrays are rows, as in nlsoft-min: a batch is (B, k), so one code
serves a (1, C) CasADi symbol and a (B, C) tensor. sigma is 0.5 + 0.5 tanh(a / 2), the
form layers.py uses, so the two agree to round-off.
"""

from __future__ import annotations

import numpy as np

from nlsoft_min.model import M_INPUTS
from nlsoft_min.predictor import control_index


class CasadiOps:
    """The backend for CasADi SX expressions; rows are (1, k) matrices."""

    def __init__(self):
        import casadi

        self.ca = casadi

    def const(self, arr):
        """A constant (k,) or (r, k) -> DM of (1, k) or (r, k)."""
        return self.ca.DM(np.atleast_2d(arr))

    def matmul(self, a, b):
        return self.ca.mtimes(a, b)

    def tanh(self, a):
        return self.ca.tanh(a)

    def relu(self, a):
        return self.ca.fmax(a, 0.0)

    def zeros(self, cols):
        return self.ca.DM.zeros(1, cols)

    def hcat(self, parts):
        return self.ca.horzcat(*parts)

    def row_sum(self, a):
        """(B, k) -> (B, 1)."""
        return self.ca.sum2(a)


class TorchOps:
    """The backend for float64 torch tensors; rows of shape (1, k) broadcast over B."""

    def __init__(self):
        import torch

        self.torch = torch

    def const(self, arr):
        return self.torch.as_tensor(np.atleast_2d(arr), dtype=self.torch.float64)

    def matmul(self, a, b):
        return self.torch.matmul(a, b)

    def tanh(self, a):
        return self.torch.tanh(a)

    def relu(self, a):
        return self.torch.relu(a)  # relu'(0) = 0, as layers.py

    def zeros(self, cols):
        return self.torch.zeros((1, cols), dtype=self.torch.float64)

    def hcat(self, parts):
        B = max(p.shape[0] for p in parts)
        return self.torch.cat([p.expand(B, -1) for p in parts], dim=1)

    def row_sum(self, a):
        return a.sum(dim=1, keepdim=True)


class RolloutGraph:
    """h, the N-step prediction and J of one model and cost, in the backend ``ops``.

    model: a RecursiveModel (Dense, GRU, LSTM layers); terms: the controller's CostTerms;
    N, Nc: the horizons. All constants are converted to the backend once, here.
    """

    def __init__(self, model, terms, N: int, Nc: int, ops):
        self.model, self.N, self.Nc, self.ops = model, N, Nc, ops
        self.layers = []
        for layer in model.layers:
            consts = {name: ops.const(arr.T) for name, arr in layer.params.items()}  # W^T rows
            self.layers.append((layer.kind, getattr(layer, "activation", None),
                                getattr(layer, "n_hidden", 0), consts))
        self.x_offset, self.x_scale = ops.const(model.x_offset), ops.const(model.x_scale)
        self.y_offset, self.y_scale = ops.const(model.y_offset), ops.const(model.y_scale)
        self.Qbig, self.Lbig = ops.const(terms.Qbig), ops.const(terms.Lbig)  # (N*n, N*n), (C, C)
        self.MT, self.ET = ops.const(terms.M.T), ops.const(terms.E.T)  # (C, C), (m, C)
        self.lo, self.hi = ops.const(terms.lo), ops.const(terms.hi)  # (1, C) barrier poles
        self.barrier_zero, self.s = ops.const(terms.barrier_zero), terms.s

    def _sigmoid(self, a):
        return 0.5 + 0.5 * self.ops.tanh(0.5 * a)

    def _activate(self, a, activation):
        if activation == "relu":
            return self.ops.relu(a)
        if activation == "tanh":
            return self.ops.tanh(a)
        if activation == "sigmoid":
            return self._sigmoid(a)
        return a  # "linear"

    def h(self, x):
        """One call of h on raw inputs x (B, p) -> y_hat (B, n) [mm], zero hidden states."""
        ops = self.ops
        a = (x - self.x_offset) / self.x_scale  # x_n
        for kind, activation, H, P in self.layers:
            if kind == "dense":
                a = self._activate(ops.matmul(a, P["weight"]) + P["bias"], activation)  # (D1, D2)
            elif kind == "gru":
                h = ops.zeros(H)  # (1, H)
                gi = ops.matmul(a, P["weight_ih"]) + P["bias_ih"]  # (B, 3H)
                gh = ops.matmul(h, P["weight_hh"]) + P["bias_hh"]  # (1, 3H)
                r = self._sigmoid(gi[:, 0:H] + gh[:, 0:H])  # (G1)
                z = self._sigmoid(gi[:, H:2 * H] + gh[:, H:2 * H])  # (G2)
                n = ops.tanh(gi[:, 2 * H:3 * H] + r * gh[:, 2 * H:3 * H])  # (G3)
                a = (1.0 - z) * n + z * h  # (G4)
            else:  # lstm
                h, c = ops.zeros(H), ops.zeros(H)
                g4 = (ops.matmul(a, P["weight_ih"]) + P["bias_ih"]
                      + ops.matmul(h, P["weight_hh"]) + P["bias_hh"])  # (B, 4H)
                i = self._sigmoid(g4[:, 0:H])  # (L1)
                f = self._sigmoid(g4[:, H:2 * H])  # (L2)
                g = ops.tanh(g4[:, 2 * H:3 * H])  # (L3)
                o = self._sigmoid(g4[:, 3 * H:4 * H])  # (L4)
                c_new = f * c + i * g  # (L5)
                a = o * ops.tanh(c_new)  # (L6)
        return self.y_offset + self.y_scale * a

    def predict(self, U, u_past, y_past, l):
        """Y_hat (B, N*n) [mm] for U (B, C) [rad]; u_past (n_d-1, m), y_past (d_d, n), l (1, w)
        as in predictor.predict_horizon."""
        m, model = M_INPUTS, self.model
        Y = []  # Y[i] = y_hat_{k+1+i} (B, n)
        for j in range(self.N):
            parts = []
            for k in range(model.n_d):  # tau slot k
                c = control_index(j, k, self.Nc)
                parts.append(U[:, m * c:m * (c + 1)] if c >= 0 else u_past[-1 - c:-c, :])
            for k in range(model.d_d):  # alpha slot k holds y_hat_{k+j-k}
                i = j - k
                parts.append(Y[i - 1] if i >= 1 else y_past[-i:1 - i, :])
            parts.append(l)  # held over the horizon
            Y.append(self.h(self.ops.hcat(parts)))
        return self.ops.hcat(Y)

    def cost(self, U, u_past, y_past, l, u_prev, ref):
        """J (B, 1), Eq. (cost), for U (B, C); u_prev (1, m) [rad]; ref (1, N*n) [mm]."""
        ops = self.ops
        e = ref - self.predict(U, u_past, y_past, l)  # (B, N*n)
        du = ops.matmul(U, self.MT) - ops.matmul(u_prev, self.ET)  # (B, C)
        barrier = self.s / (U - self.lo) + self.s / (self.hi - U) - self.barrier_zero
        return (ops.row_sum(e * ops.matmul(e, self.Qbig))
                + ops.row_sum(du * ops.matmul(du, self.Lbig)) + ops.row_sum(barrier))
