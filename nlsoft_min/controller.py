"""The recursive-network predictive controller (paper, "Nonlinear Online Controller").

The block diagram of Fig. pipeline (B), one call of ``step`` per sample:

    sensors l_k, reference y_ref(k+1..k+N)
      -> predict_horizon (N calls of h, Fig. pipeline (C))          y_hat, inputs x_j
      -> horizon_derivatives (stencil / backprop / chain)           dy_hat/dU, d2y_hat/dU2
      -> CostTerms.cost_gradient_hessian (Eqs. cost, cost1, cost2)  J, g, H
      -> newton_iteration (Eq. NR, damped, line search, limits)     U
      -> u_k = U_0 to the servos; y_hat_{k+1} = h(u_k, ...) into the alpha queue

It needs nothing but sensors in and commands out, so it drives any plant whose log
trained the model. Motion capture is never used: alpha holds the model's own
predictions, started from a known pose and position (``reset``).

Whatever it is fed after ``reset``, ``step`` returns a finite command inside the servo
limits (called before ``reset`` it raises InputError): bad
sensors (NaN, Inf, out of range, not w numbers), a reference that is not (N, n), not
finite or outside the workspace the model was trained on, or a solver that produces
non-finite numbers make it hold the last safe command and set ``fault`` for that step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from nlsoft_min.cost import CostTerms
from nlsoft_min.derivatives import EPS_DEFAULT, MODES, horizon_derivatives
from nlsoft_min.errors import InputError
from nlsoft_min.model import FLOAT32_MAX, M_INPUTS, N_OUTPUTS, W_SENSORS
from nlsoft_min.predictor import control_selections, predict_horizon
from nlsoft_min.solver import newton_iteration, project

FAULTS = ("sensors", "reference", "solver")
# Largest Q, Lambda entry and barrier strength s: a billion times the defaults' largest
# (Lambda 1000). The solver is nearly scale-free (J times c gives the same steps but for
# solver.TIE_TOL's absolute term), and below this J, g and H stay far inside float32's
# range on the board for any error in the workspace: 1e12 * 3 outputs * 1000 steps *
# (1000 mm)^2 = 3e21. Larger weights overflowed J to inf (1e308), and the line search
# then held the command for good.
MAX_WEIGHT = 1e12
# Share of the barrier width that commands keep clear of its poles: 0.15 deg of the
# RX-64's 150 deg, below its 0.29 deg step. Nearer, the barrier's curvature (2 s / d^3:
# 1.1e7 per rad^2 at 1e-4 with the golden episodes' s = 1e-4) makes the Newton step
# amplify round-off: a free golden replay of FC stencil-shared with other arithmetic
# (another CPU's BLAS) moved by 8.7e-8 rad at 1e-4, 3.5e-10 at 1e-3; at 1e-6 float32 no
# longer resolved the barrier (its round-off moved J by ~1).
POLE_MARGIN = 1e-3
# A start pose may lie this far beyond a limit [rad]: float32 rounds one by up to ~1e-7.
START_TOLERANCE_RAD = 1e-6
# Most Newton iterations per control step: 100 steps of the shipped GRU (0.73 ms each on
# a PC, N = 12, results.md) take 73 ms, nine control periods at 120 Hz, already no
# real-time loop; a golden file asking 1e9 hung `golden verify` (a sweep found it).
MAX_ITERATIONS = 100
# Longest prediction horizon N: 8.3 s at 120 Hz, far past the twin's response (N = 12
# sees 90 % of it); the cost's (N n, N n) weight matrix is 72 MB there, and a GRU step
# took 0.06 s on a PC. Most free moves Nc: the paper's stencil with shared evaluations runs
# N (1 + 2 C^2) rows for C = Nc m controls, 0.8 M rows (167 MB in float64) at N = 1000 and
# Nc = 10; at N = 100, Nc = 50 took 5.3 s a step. Unbounded, N = 1e6 asked numpy for
# 65 TiB (a sweep found it). The rig used Nc = 1.
MAX_HORIZON = 1000
MAX_MOVES = 10
# Smallest stencil step eps. The stencil's d2y/dU2 carries round-off of ~1e-7 / eps^2 in
# float32, the board's precision (docs/controller.md, "Derivative modes"): with the
# paper's stencil in float32 the Eight (10 s, seed 0) scored 2.24 / 1.87 mm (FC / GRU)
# at 1e-4 and 17.7 / 10.5 mm at 1e-5; float64 held 2.68 / 1.94 mm down to 1e-6.
# (eps = 1e-200 gave a NaN Hessian, 1e-12 float64 commands blind to the reference.)
EPS_MIN = 1e-4


@dataclass
class ControllerConfig:
    """Settings of the controller; symbols as in the paper (docs/glossary in docs/)."""

    # Defaults tuned on the twin with the shipped GRU (docs/controller.md, "Tuning").
    N: int = 12  # prediction horizon: calls of h per prediction (100 ms at 120 Hz, the
    # twin's step response is 90 % done by then)
    N1: int = 1  # first horizon step in the cost (1-based)
    N2: int | None = None  # last horizon step in the cost; None -> N
    Nc: int = 1  # control horizon: free moves u_k .. u_{k+Nc-1}
    Q: tuple = (1.0, 1.0, 1.0)  # output weights [1/mm^2], diagonal (n,) or full (n, n)
    # Input-rate weights [1/rad^2], diagonal (m,) or full (m, m). Large, as the authors'
    # (Lambda = I against Q = 1e-3 per mm^2): the models' dy/du is too small
    # (docs/controller.md), and a light Lambda turns that into steps into the limits.
    Lam: tuple = (1000.0, 1000.0)
    # Barrier strength [rad]. Strong enough to pull the commands towards the middle of
    # the range, away from the slack ranges at its low ends: with 1e-4 the GRU's first
    # Newton steps ran into them in half the runs (docs/controller.md).
    s: float = 3.0
    r_rad: tuple | None = None  # barrier width per servo; None -> u_max - u_min
    b_rad: tuple | None = None  # barrier centre per servo; None -> (u_max + u_min) / 2
    eps: float = EPS_DEFAULT  # stencil step, normalised input units
    mode: str = "chain"  # derivative mode, one of derivatives.MODES; the paper's
    # "stencil" is there too, but tracks worse on the twin (docs/results.md)
    iterations: int = 1  # Newton iterations per control step (1 on the rig)
    u_min_rad: tuple = (math.radians(-100.0), math.radians(-100.0))
    u_max_rad: tuple = (math.radians(50.0), math.radians(50.0))
    sensor_range: tuple = (-0.05, 1.05)  # accepted normalised sensor values

    def __post_init__(self):
        if self.N2 is None:
            self.N2 = self.N
        for name in ("N", "N1", "N2", "Nc", "iterations"):  # counts: 3.0 becomes 3
            v = _number(getattr(self, name))
            if v is None or not math.isfinite(v) or v != int(v):
                raise InputError(f"{name} = {getattr(self, name)!r}: need a whole number")
            setattr(self, name, int(v))
        for name in ("s", "eps"):
            v = _number(getattr(self, name))
            if v is None or not math.isfinite(v) or v <= 0.0:
                raise InputError(f"{name} = {getattr(self, name)!r}: need a finite number > 0")
            setattr(self, name, v)
        if self.s > MAX_WEIGHT:
            raise InputError(f"s = {self.s!r}: need at most {MAX_WEIGHT:g}")
        if self.eps < EPS_MIN:
            raise InputError(f"eps = {self.eps!r}: need at least {EPS_MIN:g} (the stencil's "
                             "second derivative would be round-off)")
        if not 1 <= self.N1 <= self.N2 <= self.N:
            raise InputError(f"need 1 <= N1 <= N2 <= N, got N1={self.N1} N2={self.N2} "
                             f"N={self.N}")
        if not 1 <= self.Nc <= self.N:
            raise InputError(f"need 1 <= Nc <= N, got Nc={self.Nc} N={self.N}")
        for name, most in (("N", MAX_HORIZON), ("Nc", MAX_MOVES)):
            if getattr(self, name) > most:
                raise InputError(f"{name} = {getattr(self, name)}: need at most {most}")
        if self.mode not in MODES:
            raise InputError(f"derivative mode {self.mode!r}: choose one of {', '.join(MODES)}")
        if not 1 <= self.iterations <= MAX_ITERATIONS:
            raise InputError(f"iterations = {self.iterations}: need 1 to {MAX_ITERATIONS}")
        self.u_min_rad = _checked_numbers("u_min_rad", self.u_min_rad, M_INPUTS)
        self.u_max_rad = _checked_numbers("u_max_rad", self.u_max_rad, M_INPUTS)
        lo, hi = self.u_min_rad, self.u_max_rad
        if any(lo[i] >= hi[i] for i in range(M_INPUTS)):
            raise InputError(f"servo limits: need u_min_rad < u_max_rad, got {lo!r} and {hi!r}")
        for name, value, size in (("Q", self.Q, N_OUTPUTS), ("Lam", self.Lam, M_INPUTS)):
            if not _is_weight_matrix(value, size):
                raise InputError(f"{name} = {_shown(value)}: need {size} weights in "
                                 f"[0, {MAX_WEIGHT:g}], or a symmetric positive "
                                 f"semidefinite ({size}, {size}) matrix of such entries")
        if self.r_rad is None:
            self.r_rad = tuple(hi[i] - lo[i] for i in range(M_INPUTS))
        if self.b_rad is None:
            self.b_rad = tuple(0.5 * (hi[i] + lo[i]) for i in range(M_INPUTS))
        self.r_rad = _checked_numbers("r_rad", self.r_rad, M_INPUTS)
        self.b_rad = _checked_numbers("b_rad", self.b_rad, M_INPUTS)
        r, b = self.r_rad, self.b_rad
        if any(w <= 0.0 for w in r):
            raise InputError(f"r_rad = {r!r}: need {M_INPUTS} numbers > 0")
        for i in range(M_INPUTS):
            a, z = _command_box(lo[i], hi[i], r[i], b[i])
            if not a < z:
                raise InputError(f"barrier b_rad +/- r_rad / 2 = {b[i]!r} +/- {0.5 * r[i]!r}: "
                                 f"leaves servo {i} no commands inside its limits {lo[i]!r} .. "
                                 f"{hi[i]!r} rad, POLE_MARGIN clear of poles and limits")
        self.sensor_range = _checked_numbers("sensor_range", self.sensor_range, 2)
        if not self.sensor_range[0] < self.sensor_range[1]:
            raise InputError(f"sensor_range = {self.sensor_range!r}: need low < high")

    def matrix(self, value, size):
        arr = np.array(value, dtype=float)
        return np.diag(arr) if arr.ndim == 1 else arr.reshape((size, size))


class Controller:
    """``reset(u0_rad, y0_mm)``, then ``u_rad = step(sensors, reference)`` every sample."""

    def __init__(self, model, config: ControllerConfig | None = None):
        if model.carry_state:
            raise InputError("the controller does not support carry_state models yet")
        self.model = model
        self.config = config if config is not None else ControllerConfig()
        c, dt = self.config, model.dtype
        self.terms = CostTerms(c.matrix(c.Q, N_OUTPUTS), c.matrix(c.Lam, M_INPUTS), c.N, c.N1,
                               c.N2, c.Nc, c.s, c.r_rad, c.b_rad, dt)
        # Every candidate stays a hair inside the barrier's poles and the servo limits.
        inner = POLE_MARGIN * (self.terms.hi - self.terms.lo)
        lim_lo = np.concatenate((np.array(c.u_min_rad, dtype=dt),) * c.Nc)
        lim_hi = np.concatenate((np.array(c.u_max_rad, dtype=dt),) * c.Nc)
        self.lo = np.maximum(self.terms.lo + inner, lim_lo)  # (C,)
        self.hi = np.minimum(self.terms.hi - inner, lim_hi)  # (C,)
        # Where a servo limit binds (a barrier wider than the limits), the same share stays
        # clear of it: in float32 the limit itself rounds outwards by up to 6e-8 of it.
        clear = POLE_MARGIN * (lim_hi - lim_lo)  # (C,)
        for i in range(self.lo.shape[0]):
            if self.lo[i] <= lim_lo[i]:
                self.lo[i] = lim_lo[i] + clear[i]
            if self.hi[i] >= lim_hi[i]:
                self.hi[i] = lim_hi[i] - clear[i]
            u_min, u_max = c.u_min_rad[i % M_INPUTS], c.u_max_rad[i % M_INPUTS]
            if not u_min <= float(self.lo[i]) < float(self.hi[i]) <= u_max:
                raise InputError(f"servo limits {u_min!r} .. {u_max!r} rad: too close together "
                                 "for the model's float precision")
        # The reference must lie where the model was trained: its output range.
        self.ref_lo = np.concatenate((model.y_offset - model.y_scale,) * c.N)  # (N*n,)
        self.ref_hi = np.concatenate((model.y_offset + model.y_scale,) * c.N)
        if not (all(np.isfinite(self.ref_lo)) and all(np.isfinite(self.ref_hi))):
            raise InputError("the model's output range y_offset -/+ y_scale overflows its "
                             "floats: no reference could be checked against it")
        self.S_list = control_selections(model, c.N, c.Nc)  # dx_j/dU through tau, constant
        self.U = None  # the state starts at reset
        self.fault = None
        self.fault_counts = {name: 0 for name in FAULTS}

    def reset(self, u0_rad, y0_mm):
        """Start at rest: tau filled with u0, alpha with the known position y0."""
        c, m = self.config, self.model
        u0, y0 = _as_array(u0_rad, m.dtype), _as_array(y0_mm, m.dtype)
        if (u0 is None or y0 is None or u0.shape != (M_INPUTS,) or y0.shape != (N_OUTPUTS,)
                or not (np.all(np.isfinite(u0)) and np.all(np.isfinite(y0)))):
            raise InputError(f"reset needs finite u0_rad ({M_INPUTS},) and y0_mm "
                             f"({N_OUTPUTS},), got {_shown(u0_rad)} and {_shown(y0_mm)}")
        for i in range(M_INPUTS):  # the pose the plant is in: moved, it would jump at step 1
            lo = max(c.u_min_rad[i], c.b_rad[i] - 0.5 * c.r_rad[i])  # a limit or a pole
            hi = min(c.u_max_rad[i], c.b_rad[i] + 0.5 * c.r_rad[i])
            if not lo - START_TOLERANCE_RAD <= float(u0[i]) <= hi + START_TOLERANCE_RAD:
                raise InputError(f"reset: u0_rad {_shown(u0_rad)}: servo {i} lies outside "
                                 f"its commands {lo:.6g} .. {hi:.6g} rad (the servo limits "
                                 "and the barrier's poles)")
        u0 = project(u0, self.lo[:M_INPUTS], self.hi[:M_INPUTS])  # POLE_MARGIN inside them
        self.u_last = u0.copy()  # (m,) the last command sent
        self.u_past = np.zeros((max(m.n_d - 1, 1), M_INPUTS), dtype=m.dtype) + u0  # (n_d-1, m)
        self.y_past = np.zeros((m.d_d, N_OUTPUTS), dtype=m.dtype) + y0  # (d_d, n)
        self.y_hat = self.y_past[0].copy()  # (n,) the current estimate y_hat_k
        self.U = np.concatenate((u0,) * c.Nc)  # (C,) the solution, warm start of the next step
        self.l_last = None
        self.fault = None
        self.fault_counts = {name: 0 for name in FAULTS}

    # ------------------------------------------------------------------ one sample
    def step(self, sensors, reference) -> np.ndarray:
        """u_k (m,) [rad] from the sensors l_k (w,) and the references y_ref (N, n) [mm]
        for samples k+1 .. k+N."""
        c = self.config
        if self.U is None:
            raise InputError("Controller.step before reset: call reset(u0_rad, y0_mm) first")
        self.fault = None
        l, ref = _as_array(sensors, self.model.dtype), _as_array(reference, self.model.dtype)
        lo_s, hi_s = c.sensor_range
        if l is None or l.size != W_SENSORS:
            return self._hold("sensors")
        l = l.reshape((W_SENSORS,))
        # Python's all() on the 1-D comparisons: on CPython np.all's dispatch cost more
        # than the test (on ulab, one C call against a loop: not measured, no board).
        if not (all(l >= lo_s) and all(l <= hi_s)):
            return self._hold("sensors")  # NaN fails the range test too
        # (N, n) exactly: a transposed (n, N) array has the right size but scrambled rows.
        if ref is None or ref.shape != (c.N, N_OUTPUTS):
            return self._hold("reference")
        ref = ref.reshape((c.N * N_OUTPUTS,))
        if not (all(ref >= self.ref_lo) and all(ref <= self.ref_hi)):
            return self._hold("reference")
        U = self.U.copy()  # warm start: the last solution shifted by one move
        for i in range(U.shape[0] - M_INPUTS):
            U[i] = self.U[i + M_INPUTS]
        U = project(U, self.lo, self.hi)
        y_next = None
        for _ in range(c.iterations):
            Y, X = self._predict(U.reshape((1, U.shape[0])), l)
            D, d2 = horizon_derivatives(self.model, X, c.Nc, c.mode, c.eps, self.S_list)
            J, g, H = self.terms.cost_gradient_hessian(Y[0], ref, D, d2, U, self.u_last)
            if not (math.isfinite(J) and all(np.isfinite(g)) and np.all(np.isfinite(H))):
                return self._hold("solver")  # e.g. a stencil step h whose square underflows
            U, J, best, Yc = newton_iteration(U, J, g, H, self._evaluator(l, ref), self.lo,
                                              self.hi)
            y_next = (Yc[best] if best >= 0 else Y[0])[:N_OUTPUTS]
        u = U[:M_INPUTS]
        if not (all(np.isfinite(U)) and all(np.isfinite(y_next))):
            return self._hold("solver")
        self.U = U
        self.l_last = l
        return self._advance(u.copy(), y_next)

    def _predict(self, U, l):
        return predict_horizon(self.model, U, self.u_past, self.y_past, l, self.config.N,
                               self.config.Nc)

    def _evaluator(self, l, ref):
        def evaluate(candidates):
            Y, _ = self._predict(candidates, l)
            return self.terms.cost_batch(Y, ref, candidates, self.u_last), Y
        return evaluate

    def _advance(self, u, y_next):
        """Shift tau and alpha: u_k in, y_hat_{k+1} in; return u_k."""
        for i in range(self.u_past.shape[0] - 1, 0, -1):
            self.u_past[i] = self.u_past[i - 1]
        self.u_past[0] = u
        for i in range(self.y_past.shape[0] - 1, 0, -1):
            self.y_past[i] = self.y_past[i - 1]
        self.y_past[0] = y_next
        self.y_hat = y_next
        self.u_last = u
        return u.copy()

    def _hold(self, fault):
        """Hold the last safe command; keep the estimate running on the last good sensors."""
        self.fault = fault
        self.fault_counts[fault] += 1
        u = self.u_last.copy()
        y_next = self.y_hat
        if self.l_last is not None:
            U = np.concatenate((u,) * self.config.Nc).reshape((1, self.U.shape[0]))
            Y, _ = predict_horizon(self.model, U, self.u_past, self.y_past, self.l_last, 1,
                                   self.config.Nc)
            if np.all(np.isfinite(Y)):
                y_next = Y[0, :N_OUTPUTS]
        self.U = np.concatenate((u,) * self.config.Nc)
        return self._advance(u, y_next)


def _as_array(value, dtype):
    """``value`` as an array of ``dtype``, or None if it is not numbers (ragged lists,
    objects, text that is no number): the controller then faults instead of raising.
    What numpy converts is taken as converted: a bool as 0 or 1, a string "0.5" as 0.5."""
    try:
        return np.array(value, dtype=dtype)
    except Exception:  # whatever an object's __float__ or __len__ raises: a fault
        return None


def _is_weight_matrix(value, size) -> bool:
    """Q or Lambda of Eq. (cost): ``size`` diagonal weights in [0, MAX_WEIGHT], or a
    (size, size) symmetric positive semidefinite matrix of entries no larger (anything
    else would reward some error, or overflow J)."""
    rows = _sequence(value)
    if rows is None or len(rows) != size:
        return False
    diagonal = [_number(v) for v in rows]
    if all(w is not None for w in diagonal):
        return all(0.0 <= w <= MAX_WEIGHT for w in diagonal)
    W = []  # (size, size)
    for row in rows:
        r = _sequence(row)
        if r is None or len(r) != size:
            return False
        W.append([_number(v) for v in r])
    if any(w is None or not -MAX_WEIGHT <= w <= MAX_WEIGHT for r in W for w in r):
        return False
    if any(W[i][j] != W[j][i] for i in range(size) for j in range(i)):
        return False
    return _positive_semidefinite(W)


def _sequence(value):
    """``value`` as a list if it is a list, tuple or array of at least one dimension."""
    if isinstance(value, (list, tuple)) or len(getattr(value, "shape", ())) >= 1:
        return list(value)
    return None


def _number(value):
    """``value`` as a float if it is a real number, else None (bools and text are not)."""
    if isinstance(value, (bool, str, bytes)):
        return None
    try:
        return float(value)
    except (TypeError, ValueError, OverflowError):
        return None


def _checked_numbers(name, value, size):
    """``value`` as a tuple of ``size`` floats within float32's range (the board's), or
    InputError naming setting ``name`` (text, NaN, another length, None)."""
    items = _sequence(value)
    out = None if items is None or len(items) != size else tuple(_number(v) for v in items)
    if out is None or any(v is None or not abs(v) <= FLOAT32_MAX for v in out):
        raise InputError(f"{name} = {_shown(value)}: need {size} finite numbers within "
                         f"+/-{FLOAT32_MAX:.3g}")
    return out


def _shown(value) -> str:
    """repr(value) on one line (an array's repr spans lines)."""
    return " ".join(repr(value).split())


def _command_box(lo, hi, r, b):
    """One servo's command interval [rad] as Controller makes it (here in float64):
    POLE_MARGIN of the barrier width r inside its poles b +/- r/2, within the limits
    lo .. hi and, where a limit binds, POLE_MARGIN of their span inside it."""
    inner = POLE_MARGIN * ((b + 0.5 * r) - (b - 0.5 * r))
    a, z = max(b - 0.5 * r + inner, lo), min(b + 0.5 * r - inner, hi)
    if a <= lo:
        a = lo + POLE_MARGIN * (hi - lo)
    if z >= hi:
        z = hi - POLE_MARGIN * (hi - lo)
    return a, z


def _positive_semidefinite(W) -> bool:
    """Symmetric ``W`` (lists) has no negative eigenvalue: Gaussian elimination without
    pivoting keeps every pivot >= 0, and a zero pivot leaves a zero column below it."""
    n = len(W)
    A = [list(r) for r in W]
    tol = 1e-12 * max(1.0, max(abs(w) for r in W for w in r))
    for k in range(n):
        if A[k][k] < -tol:
            return False
        if A[k][k] <= tol:
            if any(abs(A[i][k]) > tol for i in range(k + 1, n)):
                return False
            continue
        for i in range(k + 1, n):
            f = A[i][k] / A[k][k]
            for j in range(k + 1, n):
                A[i][j] -= f * A[k][j]
    return True
