"""Derivatives of the horizon prediction with respect to U (paper, "Newton-Raphson Solver").

Four modes, from the paper's to the exact one:

"stencil" (the paper): Eq. (first_derivative1), the central stencil over the p inputs,
    Theta_j = [g(x_j + eps I) - g(x_j - eps I)] / (2 eps)            (p, n)
  all 2p perturbed inputs of all N calls in one batched forward pass; then
  Eq. (first_derivative), the sum of Theta's rows over the tau slots that hold U_c,
    dy_hat_j/dU_c = sum_k Theta_j[m k + i, :]   (slots k of call j that hold U_c)
  and the second-order stencil for d2 y_hat_j / dU^2 along the same summed directions.
  Like the paper it ignores that alpha carries earlier predictions (no chain through
  the recursion). eps is taken in normalised input units (x_scale times eps in raw
  units), one value for every input whatever its unit, and 3e-2 by default, set by the
  second derivative in float32 (the board's precision): its round-off grows as
  ~1e-7 / eps^2, its truncation error as eps^2. Against 1e-2, 3e-2 cut the float32
  error of the shipped models' second derivatives about tenfold, and moved tracking in
  float64 by at most 0.052 mm (docs/controller.md, benchmarks/stencil_eps.py).
"stencil-shared": the same first and second derivatives from one shared set of
  evaluations, g(x), g(x +/- h s_c), g(x +/- h s_c +/- h s_c'), along the summed
  directions s_c only (the paper's "both derivatives with shared operations").
"backprop" (beyond the paper): Theta_j from the hand-written backward pass of the
  layers, one forward and one backward pass of N*n rows, no stencil; no second
  derivative (Gauss-Newton Hessian): far fewer multiply-adds.
"chain" (beyond the paper): the derivative of the whole recursive rollout, chaining the
  backward-pass Jacobians through tau and alpha (forward mode):
    D_j = J_j S_j + sum_k J_j[:, alpha_k] D_{j-k-1}
  exact for the N-step prediction; Gauss-Newton Hessian.

Shapes: D (N*n, C) with C = Nc*m, row block j = d y_hat_{k+1+j} / dU; d2 (N*n, C*C),
row r = the flattened C x C Hessian of output r, or None (Gauss-Newton).

Mirrors nlsoft_min/derivatives.py line for line (the MicroPython/ulab port); every
difference carries a ``# MP:`` comment.
"""

from nlsoft.backend import np
from nlsoft.model import M_INPUTS, N_OUTPUTS
from nlsoft.predictor import control_index, control_selections


MODES = ("stencil", "stencil-shared", "backprop", "chain")
EPS_DEFAULT = 3e-2  # stencil step, normalised input units (see the module docstring)


def stencil_jacobians(model, X, eps):
    """Theta_j^T (n, p) for each call, Eq. (first_derivative1), in one batch of N*2p rows."""
    N, p = len(X), model.p
    h = eps * model.x_scale  # (p,) raw step per input
    rows = np.zeros((N * 2 * p, p), dtype=model.dtype)  # (2pN, p)
    ones = np.ones((2 * p, 1), dtype=model.dtype)  # (2p, 1)
    h_diag = np.diag(h)  # (p, p)
    for j in range(N):
        base = np.dot(ones, X[j])  # (2p, p) x_j in every row (exact: 1.0 * x)
        base[:p] += h_diag  # x + eps I
        base[p:] -= h_diag  # x - eps I
        rows[2 * p * j:2 * p * (j + 1)] = base
    g = model.step(rows)[0]  # (2pN, n)
    out = []
    for j in range(N):
        gp = g[2 * p * j:2 * p * j + p]  # (p, n)
        gm = g[2 * p * j + p:2 * p * (j + 1)]
        out.append((gp - gm).T / (2.0 * h))  # (n, p)
    return out


def backprop_jacobians(model, X):
    """dh/dx (n, p) for each call from the backward pass: N*n rows, one pass each way."""
    N, n = len(X), N_OUTPUTS
    rows = np.concatenate(tuple(X[j] for j in range(N) for _ in range(n)))  # (N*n, p): x_j n times
    seed = np.concatenate((np.diag(model.y_scale),) * N)  # (N*n, n): unit output a times y_scale
    _, _, caches = model.forward_normalised(model.normalise(rows), None, False)
    dx_n, _, _ = model.backward_normalised(seed, caches, need_grads=False)
    dx = dx_n / model.x_scale  # (N*n, p) raw-input Jacobian rows
    return [dx[n * j:n * (j + 1)] for j in range(N)]


def _directional(model, X, S_list, eps, Nc):
    """First and second derivatives along the summed tau directions (shared evaluations).

    For call j and controls c, c' with raw steps h_c = eps * x_scale(u_i):
        d y / dU_c         = [g(x + h_c s_c) - g(x - h_c s_c)] / (2 h_c)
        d2 y / dU_c^2      = [g(x + h_c s_c) - 2 g(x) + g(x - h_c s_c)] / h_c^2
        d2 y / dU_c dU_c'  = [g(++) - g(+-) - g(-+) + g(--)] / (4 h_c h_c')
    Entries of a U_c that no tau slot of call j holds (control_index, from which S_j
    is built) stay 0. (Computed, they would be only nearly 0: numpy's float32
    products can differ between identical rows of a batch.)
    Returns (D (N*n, C), d2 (N*n, C*C)).
    """
    m, n, N, C = M_INPUTS, N_OUTPUTS, len(X), Nc * M_INPUTS
    h = np.zeros(C, dtype=model.dtype)  # (C,) raw step of U_c
    for c in range(C):
        h[c] = eps * model.x_scale[c % m]
    pairs = [(a, b) for a in range(C) for b in range(a + 1, C)]
    per_call = 1 + 2 * C + 4 * len(pairs)
    rows = np.zeros((N * per_call, model.p), dtype=model.dtype)
    for j in range(N):
        d = S_list[j] * h  # (p, C) columns: the raw directions h_c s_c
        base = per_call * j
        rows[base] = X[j][0]
        for c in range(C):
            rows[base + 1 + c] = X[j][0] + d[:, c]
            rows[base + 1 + C + c] = X[j][0] - d[:, c]
        for q, (a, b) in enumerate(pairs):
            r = base + 1 + 2 * C + 4 * q
            rows[r] = X[j][0] + d[:, a] + d[:, b]
            rows[r + 1] = X[j][0] + d[:, a] - d[:, b]
            rows[r + 2] = X[j][0] - d[:, a] + d[:, b]
            rows[r + 3] = X[j][0] - d[:, a] - d[:, b]
    g = model.step(rows)[0]  # (N*per_call, n)
    D = np.zeros((N * n, C), dtype=model.dtype)
    d2 = np.zeros((N * n, C * C), dtype=model.dtype)
    for j in range(N):
        base = per_call * j
        g0 = g[base]
        held = [control_index(j, k, Nc) for k in range(model.n_d)]  # the U blocks in tau_j
        for c in range(C):
            if c // m not in held:
                continue
            gp, gm = g[base + 1 + c], g[base + 1 + C + c]
            D[n * j:n * (j + 1), c] = (gp - gm) / (2.0 * h[c])
            d2[n * j:n * (j + 1), c * C + c] = (gp - 2.0 * g0 + gm) / (h[c] * h[c])
        for q, (a, b) in enumerate(pairs):
            if a // m not in held or b // m not in held:
                continue
            r = base + 1 + 2 * C + 4 * q
            mixed = (g[r] - g[r + 1] - g[r + 2] + g[r + 3]) / (4.0 * h[a] * h[b])
            d2[n * j:n * (j + 1), a * C + b] = mixed
            d2[n * j:n * (j + 1), b * C + a] = mixed
    return D, d2


def horizon_derivatives(model, X, Nc: int, mode: str = "stencil", eps: float = EPS_DEFAULT,
                        S_list=None):
    """D = d Y_hat / dU (N*n, C) and d2 (N*n, C*C) or None, around the inputs X of one
    candidate (X[j] is (1, p)); see the module docstring for the modes.

    ``S_list``, the selections S_j of ``control_selections``, depends only on the model
    and the horizons: a controller builds it once and passes it in every step.
    """
    n, N = N_OUTPUTS, len(X)
    if S_list is None:
        S_list = control_selections(model, N, Nc)
    if mode == "stencil-shared":
        return _directional(model, X, S_list, eps, Nc)
    if mode == "stencil":
        D = np.zeros((N * n, Nc * M_INPUTS), dtype=model.dtype)
        for j, theta_t in enumerate(stencil_jacobians(model, X, eps)):
            D[n * j:n * (j + 1)] = np.dot(theta_t, S_list[j])  # Eq. (first_derivative)
        return D, _directional(model, X, S_list, eps, Nc)[1]
    if mode == "backprop":
        return np.concatenate(tuple(np.dot(J, S_list[j])  # Eq. (first_derivative)
                                    for j, J in enumerate(backprop_jacobians(model, X)))), None
    if mode == "chain":
        return chain_rollout(model, backprop_jacobians(model, X), S_list), None
    raise ValueError(f"derivative mode {mode!r}: choose one of {', '.join(MODES)}")


def chain_rollout(model, jacobians, S_list):
    """D_j = J_j S_j + sum_k J_j[:, alpha_k] D_{j-k-1}: the recursion's exact derivative."""
    n, N = N_OUTPUTS, len(jacobians)
    a0 = model.n_d * M_INPUTS
    D = np.zeros((N * n, S_list[0].shape[1]), dtype=model.dtype)
    for j in range(N):
        J = jacobians[j]  # (n, p)
        Dj = np.dot(J, S_list[j])  # (n, C) through tau
        for k in range(model.d_d):
            i = j - k  # alpha slot k holds y_hat_{k+i}, predicted by call i-1
            if i >= 1:
                Dj += np.dot(J[:, a0 + n * k:a0 + n * (k + 1)], D[n * (i - 1):n * i])
        D[n * j:n * (j + 1)] = Dj
    return D
