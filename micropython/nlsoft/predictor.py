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


def first_inputs(model, U, u_past, y_past, l):
    """x_0 (B, p), the inputs of call 0 for each of the B candidates U (B, Nc*m): tau_0 =
    (U_0, u_{k-1}, ...), alpha_0 = (y_hat_k, y_hat_{k-1}, ...), both from the queues."""
    m, n = M_INPUTS, N_OUTPUTS
    a0 = model.n_d * m
    x = np.zeros((U.shape[0], model.p), dtype=model.dtype)  # (B, p)
    x[:, :m] = U[:, :m]
    if model.n_d > 1:
        x[:, m:a0] = u_past.reshape((u_past.shape[0] * m,))[:a0 - m]
    x[:, a0:a0 + model.d_d * n] = y_past.reshape((model.d_d * n,))
    x[:, a0 + model.d_d * n:] = l  # held: the controller has no newer sensors
    return x


def next_inputs(model, x, U, Y_hat, j: int, Nc: int):
    """x_j (B, p) from x_{j-1} (B, p), j >= 1: tau shifts by one slot and u_{k+j} enters
    (U_j, or U_{Nc-1} for j >= Nc); alpha shifts by one slot and y_hat_{k+j}, the
    prediction of call j-1 (row block j-1 of Y_hat (B, N*n)), enters; l is held."""
    m, n = M_INPUTS, N_OUTPUTS
    a0 = model.n_d * m
    c = control_index(j, 0, Nc)
    x_next = x.copy()  # (B, p)
    if model.n_d > 1:
        x_next[:, m:a0] = x[:, :a0 - m]
    x_next[:, :m] = U[:, m * c:m * (c + 1)]
    if model.d_d > 1:
        x_next[:, a0 + n:a0 + model.d_d * n] = x[:, a0:a0 + (model.d_d - 1) * n]
    x_next[:, a0:a0 + n] = Y_hat[:, n * (j - 1):n * j]
    return x_next


def predict_horizon(model, U, u_past, y_past, l, N: int, Nc: int):
    """The N-step recursive prediction for B candidates.

    Args: U (B, Nc*m) [rad]; u_past (n_d-1, m) [rad]; y_past (d_d, n) [mm]; l (w,).
    Returns: Y_hat (B, N*n) [mm], row block j = y_hat_{k+1+j}; X, the list of the N
    input batches x_j (B, p) (the derivatives evaluate h around them).
    """
    B = U.shape[0]
    Y_hat = np.zeros((B, N * N_OUTPUTS), dtype=model.dtype)  # (B, N*n)
    X = [first_inputs(model, U, u_past, y_past, l)]
    for j in range(N):
        if j >= 1:
            X.append(next_inputs(model, X[j - 1], U, Y_hat, j, Nc))
        Y_hat[:, N_OUTPUTS * j:N_OUTPUTS * (j + 1)] = model.step(X[j])[0]  # h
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
