"""The NGPC cost (cost.py) against the paper's Eq. (cost) written out, and its gradient and
Hessian against central differences. Error measure: rel(a, b) = max|a - b| / max|b|.

Eq. (cost) as written below: the output error over horizon steps N1..N2 (1-based), the
input changes du_0 = u_k - u_{k-1}, du_j = u_{k+j} - u_{k+j-1} for the Nc free moves,
and the barrier s/(u + r/2 - b) + s/(r/2 + b - u) - 4s/r per move and servo (the paper
prints the constant as -4/r; -4s/r is what makes the barrier zero at u = b, and a
constant changes neither gradient nor Hessian).
"""

import numpy as np
import pytest

from nlsoft_min.cost import CostTerms

m, n = 2, 3
N, N1, N2, Nc = 6, 2, 5, 3
C = Nc * m
S_BARRIER = 1e-3


def spd(rng, k):
    """A general (non-diagonal) symmetric positive definite k x k matrix."""
    A = rng.standard_normal((k, k))
    return np.dot(A, A.T) + 0.5 * np.eye(k)


def problem(seed=0, Q=None, Lam=None, s=S_BARRIER):
    rng = np.random.default_rng(seed)
    Q = spd(rng, n) if Q is None else Q
    Lam = spd(rng, m) if Lam is None else Lam
    r = rng.uniform(2.0, 3.0, m)  # barrier widths [rad]
    b = rng.uniform(-0.5, 0.5, m)  # barrier centres [rad]
    terms = CostTerms(Q, Lam, N, N1, N2, Nc, s, r, b)
    U = np.tile(b, Nc) + np.tile(r, Nc) * rng.uniform(-0.3, 0.3, C)  # (C,) well inside
    u_prev = b + r * rng.uniform(-0.3, 0.3, m)
    Y_ref = rng.normal(0.0, 5.0, N * n)  # (N*n,) [mm]
    return terms, dict(Q=Q, Lam=Lam, r=r, b=b, s=s), U, u_prev, Y_ref, rng


def eq_cost(p, Y_hat, Y_ref, U, u_prev):
    """The paper's Eq. (cost), term by term with loops."""
    J = 0.0
    for j in range(N1, N2 + 1):  # horizon step j is row block j-1
        e = Y_ref[n * (j - 1):n * j] - Y_hat[n * (j - 1):n * j]
        J += e @ p["Q"] @ e
    u = [u_prev] + [U[m * j:m * (j + 1)] for j in range(Nc)]
    for j in range(Nc):
        du = u[j + 1] - u[j]
        J += du @ p["Lam"] @ du
    for i in range(m):
        r, b, s = p["r"][i], p["b"][i], p["s"]
        for j in range(1, Nc + 1):
            uji = u[j][i]
            J += s / (uji + r / 2 - b) + s / (r / 2 + b - uji) - 4 * s / r
    return J


class SmoothModel:
    """Y_hat(U) = A U + 0.1 sin(B U): a known model, so D and d2 are exact."""

    def __init__(self, rng):
        self.A = rng.normal(0.0, 3.0, (N * n, C))
        self.B = rng.normal(0.0, 2.0, (N * n, C))

    def __call__(self, U):
        return self.A @ U + 0.1 * np.sin(self.B @ U)

    def D(self, U):  # (N*n, C)
        return self.A + 0.1 * np.cos(self.B @ U)[:, None] * self.B

    def d2(self, U):  # (N*n, C*C): row r = -0.1 sin(B_r U) B_r B_r^T, flattened
        s = -0.1 * np.sin(self.B @ U)
        return (s[:, None, None] * self.B[:, :, None] * self.B[:, None, :]).reshape(N * n, C * C)


def numeric_gradient(f, U, step):
    g = np.zeros(C)
    for c in range(C):
        e = np.zeros(C)
        e[c] = step
        g[c] = (f(U + e) - f(U - e)) / (2.0 * step)
    return g


def numeric_hessian(f, U, step):
    """Second central differences of a scalar f."""
    H = np.zeros((C, C))
    for a in range(C):
        for b in range(C):
            ea, eb = np.zeros(C), np.zeros(C)
            ea[a], eb[b] = step, step
            H[a, b] = (f(U + ea + eb) - f(U + ea - eb) - f(U - ea + eb) + f(U - ea - eb)) / (
                4.0 * step * step)
    return H


def rel(a, b):
    return float(np.max(np.abs(a - b)) / np.max(np.abs(b)))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_cost_is_eq_cost(seed):
    terms, p, U, u_prev, Y_ref, rng = problem(seed)
    Y_hat = Y_ref + rng.normal(0.0, 2.0, N * n)
    J, J_eq = terms.cost(Y_hat, Y_ref, U, u_prev), eq_cost(p, Y_hat, Y_ref, U, u_prev)
    assert abs(J - J_eq) <= 1e-12 * abs(J_eq), f"J={J!r} Eq.(cost)={J_eq!r} diff={J - J_eq:.2e}"
    # Steps outside N1..N2 do not count: change step 1 and step N, J stays.
    Y_out = Y_hat.copy()
    Y_out[:n] += 100.0
    Y_out[-n:] -= 100.0
    assert terms.cost(Y_out, Y_ref, U, u_prev) == pytest.approx(J, rel=1e-14)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_gradient_and_hessian_against_central_differences(seed):
    terms, p, U, u_prev, Y_ref, rng = problem(seed)
    model = SmoothModel(rng)

    def J(U):
        return terms.cost(model(U), Y_ref, U, u_prev)

    _, g, H = terms.cost_gradient_hessian(model(U), Y_ref, model.D(U), model.d2(U), U, u_prev)
    g_fd = numeric_gradient(J, U, 1e-6)
    err_g = rel(g, g_fd)
    assert err_g <= 1e-6, f"seed {seed}: g rel={err_g:.2e} max_diff={np.max(np.abs(g - g_fd)):.2e}"
    H_fd = numeric_hessian(J, U, 1e-4)
    err_H = rel(H, H_fd)
    assert err_H <= 1e-6, f"seed {seed}: H rel={err_H:.2e} max_diff={np.max(np.abs(H - H_fd)):.2e}"
    asym = rel(H, H.T)  # symmetric up to the rounding of D^T Qbig D
    assert asym <= 1e-13, f"seed {seed}: H not symmetric, rel={asym:.2e}"


def test_gauss_newton_drops_only_the_second_derivative_term():
    terms, p, U, u_prev, Y_ref, rng = problem(4)
    model = SmoothModel(rng)
    Y, D, d2 = model(U), model.D(U), model.d2(U)
    _, _, H_full = terms.cost_gradient_hessian(Y, Y_ref, D, d2, U, u_prev)
    _, g_gn, H_gn = terms.cost_gradient_hessian(Y, Y_ref, D, None, U, u_prev)
    # The term Gauss-Newton leaves out, written with loops: -2 sum_r (Qbig e)_r d2_r.
    second = np.zeros((C, C))
    for j in range(N1, N2 + 1):
        rows = slice(n * (j - 1), n * j)
        Qe = p["Q"] @ (Y_ref[rows] - Y[rows])
        for a in range(n):
            second -= 2.0 * Qe[a] * d2[n * (j - 1) + a].reshape(C, C)
    err = rel(H_full - H_gn, second)
    assert err <= 1e-12, f"H - H_GN vs -2 sum (Qe)_r d2_r: rel={err:.2e}"
    # And H_GN is exactly the Hessian of J with Y_hat replaced by its linearisation at U.
    def J_lin(V):
        return terms.cost(Y + D @ (V - U), Y_ref, V, u_prev)
    H_lin = numeric_hessian(J_lin, U, 1e-4)
    err = rel(H_gn, H_lin)
    assert err <= 1e-6, f"H_GN vs FD Hessian of the linearised cost: rel={err:.2e}"
    _, g_full, _ = terms.cost_gradient_hessian(Y, Y_ref, D, d2, U, u_prev)
    assert np.array_equal(g_gn, g_full)  # the gradient does not depend on d2


def test_barrier_zero_in_the_middle_and_growing_to_the_limits():
    Q0, L0 = np.zeros((n, n)), np.zeros((m, m))  # isolate the barrier
    terms, p, _, _, Y_ref, _ = problem(5, Q=Q0, Lam=L0)
    middle = np.tile(p["b"], Nc)
    assert abs(terms.cost(Y_ref, Y_ref, middle, p["b"])) <= 1e-15
    # Towards the lower limit of servo 0 in the first move: J grows like s / distance
    # (J >= s/dist - 4s/r, the other pole's term being positive).
    lo = p["b"][0] - p["r"][0] / 2
    J = []
    for dist in [1e-1, 1e-2, 1e-4, 1e-6, 1e-8]:
        U = middle.copy()
        U[0] = lo + dist
        J.append(terms.cost(Y_ref, Y_ref, U, p["b"]))
        bound = p["s"] / dist - 4 * p["s"] / p["r"][0]
        assert J[-1] >= bound, f"barrier at distance {dist}: J={J[-1]:.3e} < {bound:.3e}"
    assert all(b > a for a, b in zip(J, J[1:])), f"not increasing towards the limit: {J}"
    U = middle.copy()
    U[-1] = p["b"][1] + p["r"][1] / 2 - 1e-8  # and the upper limit of servo 1, last move
    assert terms.cost(Y_ref, Y_ref, U, p["b"]) >= 0.9 * p["s"] / 1e-8


def test_barrier_hessian_is_diagonal():
    Q0, L0 = np.zeros((n, n)), np.zeros((m, m))
    terms, p, U, u_prev, Y_ref, _ = problem(6, Q=Q0, Lam=L0)
    D = np.random.default_rng(6).normal(size=(N * n, C))  # Q = 0: D does not enter
    _, g, H = terms.cost_gradient_hessian(Y_ref, Y_ref, D, None, U, u_prev)
    r, b, s = np.tile(p["r"], Nc), np.tile(p["b"], Nc), p["s"]
    lower, upper = U - (b - r / 2), (b + r / 2) - U
    assert np.array_equal(H, np.diag(np.diag(H))), f"off-diagonal barrier terms:\n{H}"
    want = 2 * s / lower**3 + 2 * s / upper**3
    assert rel(np.diag(H), want) <= 1e-14
    assert rel(g, -s / lower**2 + s / upper**2) <= 1e-14


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_J_beside_g_and_H_is_cost_exactly(seed):
    """cost_gradient_hessian forms J from the residuals g and H use: the same number as
    cost(), bit for bit, with and without d2 (the controller compares it with the line
    search's costs)."""
    terms, p, U, u_prev, Y_ref, rng = problem(seed)
    model = SmoothModel(rng)
    J = terms.cost(model(U), Y_ref, U, u_prev)
    for d2 in (model.d2(U), None):
        J_ghH, _, _ = terms.cost_gradient_hessian(model(U), Y_ref, model.D(U), d2, U, u_prev)
        assert J_ghH == J and isinstance(J_ghH, float), (J_ghH, J)


def test_cost_batch_equals_cost_per_row():
    terms, p, U, u_prev, Y_ref, rng = problem(7)
    B = 5
    Ub = U + 0.1 * rng.standard_normal((B, C))
    Yb = Y_ref + rng.normal(0.0, 3.0, (B, N * n))
    Jb = terms.cost_batch(Yb, Y_ref, Ub, u_prev)
    J1 = np.array([terms.cost(Yb[i], Y_ref, Ub[i], u_prev) for i in range(B)])
    assert Jb.shape == (B,)
    err = rel(Jb, J1)
    assert err <= 1e-13, f"cost_batch vs cost: rel={err:.2e}"
