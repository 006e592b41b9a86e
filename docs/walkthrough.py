"""One control step of the paper's controller, equation by equation (docs/walkthrough.md).

Run from the repository: ``python3 docs/walkthrough.py``. Every line it prints is
shown in docs/walkthrough.md, and tests/test_docs.py checks that they still agree.
"""

import numpy as np

from nlsoft_min.controller import ControllerConfig
from nlsoft_min.cost import CostTerms
from nlsoft_min.derivatives import horizon_derivatives
from nlsoft_min.model import load_model
from nlsoft_min.predictor import control_selections, predict_horizon
from nlsoft_min.solver import newton_direction

np.set_printoptions(precision=4, suppress=True)

# The shipped GRU child model h and the controller's default settings.
h = load_model("weights/gru.json")
cfg = ControllerConfig()  # N = 12, Nc = 1, Q = I, Lambda = 1000 I, s = 3
m, n, w, N, Nc = 2, 3, 11, cfg.N, cfg.Nc
print(f"h: {h.architecture}, n_d = {h.n_d}, d_d = {h.d_d}, p = n_d*m + d_d*n + w = {h.p}")

# A state of the loop: the inputs applied, the model's own estimates, the sensors.
u_prev = np.deg2rad([-70.0, -50.0])  # (m,) u_{k-1} [rad], the twin's start pose
u_past = np.tile(u_prev, (h.n_d - 1, 1))  # (n_d-1, m) tau's past part
y_past = np.tile([9.0, 0.0, 8.0], (h.d_d, 1))  # (d_d, n) alpha: y_hat_k, ... [mm]
l_k = np.full(w, 0.5)  # (w,) sensors read before u_k, held over the horizon
y_ref = np.tile([10.0, 1.0, 12.0], N)  # (N*n,) references for k+1 .. k+N [mm]

# Fig. pipeline (C): N recursive calls of h on a candidate U = (u_k) (Nc*m,).
U = u_prev.copy()  # (C,) C = Nc*m, the warm start
Y_hat, X = predict_horizon(h, U[None, :], u_past, y_past, l_k, N, Nc)  # (1, N*n), N x (1, p)
print("y_hat_{k+1} =", Y_hat[0, :n], "mm;  y_hat_{k+N} =", Y_hat[0, -n:], "mm")

# Eqs. (first_derivative1), (first_derivative): the paper's stencil, and the exact chain.
S = control_selections(h, N, Nc)  # N x (p, C): which tau slots hold U_c
D_st, d2 = horizon_derivatives(h, X, Nc, "stencil", cfg.eps, S)  # (N*n, C), (N*n, C*C)
D_ch, _ = horizon_derivatives(h, X, Nc, "chain", cfg.eps, S)  # (N*n, C)
print("dy_hat_{k+N}/du_k, stencil [mm/rad]:\n", D_st[-n:])
print("dy_hat_{k+N}/du_k, chain   [mm/rad]:\n", D_ch[-n:])

# Eqs. (cost), (cost1), (cost2) with the chain derivative (Gauss-Newton Hessian).
terms = CostTerms(np.diag(cfg.Q), np.diag(cfg.Lam), N, cfg.N1, cfg.N2, Nc, cfg.s,
                  cfg.r_rad, cfg.b_rad)
J, g, H = terms.cost_gradient_hessian(Y_hat[0], y_ref, D_ch, None, U, u_prev)  # J, (C,), (C, C)
print(f"J = {J:.4f};  dJ/dU = {g};  d2J/dU2 =\n", H)

# Eq. (NR): (d2J/dU2) dU = -dJ/dU, solved by a written-out Cholesky factorisation.
dU = newton_direction(H, g)  # (C,)
U_new = U + dU
Y_new, _ = predict_horizon(h, U_new[None, :], u_past, y_past, l_k, N, Nc)
print(f"Newton step dU = {np.rad2deg(dU)} deg;  J: {J:.4f} -> "
      f"{terms.cost(Y_new[0], y_ref, U_new, u_prev):.4f}")
