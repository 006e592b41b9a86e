"""Prediction over the horizon: the recursion of the paper's Fig. pipeline (C).

At control step k the controller holds
    u_past (n_d - 1, m): u_{k-1}, u_{k-2}, ...   the inputs it applied, newest first
    y_past (d_d, n):     y_hat_k, y_hat_{k-1}, ...  its own estimates, newest first
    l (w,):              the sensors l_k, read before u_k acts
and a candidate control sequence U = (u_k, ..., u_{k+Nc-1}), flattened to (Nc*m,).
h is called N times; call j (0-based) predicts y_hat_{k+1+j} from

    tau_j   = (u_{k+j}, u_{k+j-1}, ..., u_{k+j-n_d+1})   u_{k+i} = U_i, and U_{Nc-1} for i >= Nc
    alpha_j = (y_hat_{k+j}, ..., y_hat_{k+j-d_d+1})       predictions once they exist
    l_j     = l_k                                          held over the horizon

(tau shifts in the candidate inputs, alpha shifts in the model's own predictions; the
paper: "when N_c < N, we roll the tau queue until N_c and then repeat u_{N_c} until N").
All of it is batched over B candidate sequences, so a line search or a stencil over U
costs one pass.

Mirrors nlsoft_min/predictor.py line for line (the MicroPython/ulab port); every
difference carries a ``# MP:`` comment.
"""

from nlsoft.backend import np
from nlsoft.model import M_INPUTS, N_OUTPUTS


def control_index(j: int, k: int, Nc: int) -> int:
    """Which U_c sits in tau slot k of call j: c >= 0, or -1-i for the past input u_past[i]."""
    i = j - k  # u_{k+j-k} relative to the current step
    if i >= 0:
        return min(i, Nc - 1)
    return i  # -1 -> u_past[0] = u_{k-1}, -2 -> u_past[1], ...


def horizon_inputs(model, U, u_past, y_past, l, j: int, Y_hat, Nc: int):
    """x_j (B, p): the inputs of call j for each of the B candidates U (B, Nc*m)."""
    m, n = M_INPUTS, N_OUTPUTS
    B = U.shape[0]
    x = np.zeros((B, model.p), dtype=model.dtype)  # (B, p)
    for k in range(model.n_d):  # tau slot k holds u_{k+j-k}
        c = control_index(j, k, Nc)
        if c >= 0:
            x[:, m * k:m * (k + 1)] = U[:, m * c:m * (c + 1)]
        else:
            x[:, m * k:m * (k + 1)] = u_past[-1 - c]
    a0 = model.n_d * m
    for k in range(model.d_d):  # alpha slot k holds y_hat_{k+j-k}
        i = j - k
        if i >= 1:
            x[:, a0 + n * k:a0 + n * (k + 1)] = Y_hat[:, n * (i - 1):n * i]
        else:
            x[:, a0 + n * k:a0 + n * (k + 1)] = y_past[-i]
    x[:, a0 + model.d_d * n:] = l  # held: the controller has no newer sensors
    return x


def predict_horizon(model, U, u_past, y_past, l, N: int, Nc: int):
    """The N-step recursive prediction for B candidates.

    Args: U (B, Nc*m) [rad]; u_past (n_d-1, m) [rad]; y_past (d_d, n) [mm]; l (w,).
    Returns: Y_hat (B, N*n) [mm], row block j = y_hat_{k+1+j}; X, the list of the N
    input batches x_j (B, p) (the derivatives evaluate h around them).
    """
    B = U.shape[0]
    Y_hat = np.zeros((B, N * N_OUTPUTS), dtype=model.dtype)  # (B, N*n)
    X = []
    for j in range(N):
        x = horizon_inputs(model, U, u_past, y_past, l, j, Y_hat, Nc)
        Y_hat[:, N_OUTPUTS * j:N_OUTPUTS * (j + 1)] = model.step(x)[0]  # h
        X.append(x)
    return Y_hat, X


def control_selection(model, j: int, Nc: int) -> np.ndarray:
    """S_j (p, Nc*m): dx_j/dU through tau alone; S_j[m k + i, m c + i] = 1 if slot k holds U_c."""
    m = M_INPUTS
    S = np.zeros((model.p, Nc * m), dtype=model.dtype)
    for k in range(model.n_d):
        c = control_index(j, k, Nc)
        if c >= 0:
            for i in range(m):
                S[m * k + i, m * c + i] = 1.0
    return S


def control_selections(model, N: int, Nc: int):
    """[S_0, ..., S_{N-1}], each (p, Nc*m): constant for a model and horizons."""
    return [control_selection(model, j, Nc) for j in range(N)]
