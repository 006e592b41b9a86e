"""The NGPC cost, its gradient and Hessian (paper, "Cost Function", Eqs. cost, cost1, cost2).

    J = sum_{j=N1}^{N2} ||y_ref,j - y_hat_j||_Q^2  +  sum_{j=0}^{Nc-1} ||du_j||_Lam^2
        + sum_i sum_{j=1}^{Nc} [ s / (u(j,i) + r_i/2 - b_i) + s / (r_i/2 + b_i - u(j,i))
                                 - 4 s / r_i ]

with du_0 = u_k - u_{k-1} (u_{k-1} the last applied input) and du_j = u_{k+j} - u_{k+j-1}.
The barrier keeps each u(j, i) inside (b_i - r_i/2, b_i + r_i/2): b_i is the middle of
servo i's range and r_i its width; the constant -4s/r_i (the paper prints -4/r) makes it
zero in the middle. Everything is written on flattened vectors so that it is 2-D at most:

    e = Y_ref - Y_hat (N*n,)    Qbig = blockdiag(Q for j in N1..N2, 0 elsewhere) (N*n, N*n)
    dU = M U - E u_prev (C,)    M (C, C) the difference operator, Lbig = blockdiag(Lam) (C, C)

Eq. (cost1):  g = -2 D^T Qbig e + 2 M^T Lbig dU + barrier'                     (C,)
Eq. (cost2):  H = 2 D^T Qbig D - 2 sum_r (Qbig e)_r d2_r + 2 M^T Lbig M + diag(barrier'')
with the honest shape (C, C), C = Nc*m (the paper writes Nc x Nc), D = dY_hat/dU (N*n, C),
d2_r the Hessian of output r ((N*n, C*C), or None for Gauss-Newton). The paper's
Q (D o D) is taken as D^T Q D, the Hessian of ||e||_Q^2 with e linear in U (for one
output and a diagonal Q, Q (D o D) is its diagonal); the barrier's second derivative
belongs on the diagonal only (the authors' code added it to every entry, docs/facts.md).
The paper's rate sum runs to j = Nc; that term is zero, as u repeats after u_{k+Nc-1}.
"""

from __future__ import annotations

import numpy as np

# np.sum and np.max are Python wrappers of these reductions: the same results
# without the wrapper's cost, about half the call on CPython.
_sum = np.add.reduce


class CostTerms:
    """The constant matrices of J for one configuration (built once, reused every step)."""

    def __init__(self, Q, Lam, N: int, N1: int, N2: int, Nc: int, s: float, r_rad, b_rad,
                 dtype=np.float64):
        n, m = Q.shape[0], Lam.shape[0]
        C = Nc * m
        self.Qbig = np.zeros((N * n, N * n), dtype=dtype)  # (N*n, N*n)
        for j in range(N1 - 1, N2):  # horizon steps N1..N2 (1-based)
            self.Qbig[n * j:n * (j + 1), n * j:n * (j + 1)] = Q
        self.Lbig = np.zeros((C, C), dtype=dtype)  # (C, C)
        for j in range(Nc):
            self.Lbig[m * j:m * (j + 1), m * j:m * (j + 1)] = Lam
        self.M = np.eye(C, dtype=dtype)  # (C, C) dU = M U - E u_prev
        for j in range(1, Nc):
            for i in range(m):
                self.M[m * j + i, m * (j - 1) + i] = -1.0
        self.E = np.zeros((C, m), dtype=dtype)  # (C, m)
        self.E[:m] = np.eye(m)
        self.MtLM2 = 2.0 * np.dot(self.M.T, np.dot(self.Lbig, self.M))  # (C, C) constant
        self.s = s
        r = np.concatenate((np.array(r_rad, dtype=dtype),) * Nc)  # (C,)
        b = np.concatenate((np.array(b_rad, dtype=dtype),) * Nc)  # (C,)
        self.lo, self.hi = b - 0.5 * r, b + 0.5 * r  # (C,) the barrier's poles
        self.barrier_zero = 4.0 * s / r  # (C,)

    def rate(self, U, u_prev):
        """dU (C,) for U (C,) and the last applied input u_prev (m,)."""
        return np.dot(self.M, U) - np.dot(self.E, u_prev)

    def _residuals(self, Y_hat, Y_ref, U, u_prev):
        """What J, g and H share: e and Qbig e (N*n,), dU and Lbig dU (C,), and U's
        distances to the barrier's poles, lower and upper (C,)."""
        e = Y_ref - Y_hat
        du = self.rate(U, u_prev)
        return e, np.dot(self.Qbig, e), du, np.dot(self.Lbig, du), U - self.lo, self.hi - U

    def _J(self, e, Qe, du, Ldu, lower, upper) -> float:
        """Eq. (cost) from the residuals."""
        barrier = self.s / lower + self.s / upper - self.barrier_zero
        return float(np.dot(e, Qe) + np.dot(du, Ldu) + _sum(barrier))

    def cost(self, Y_hat, Y_ref, U, u_prev) -> float:
        """J, Eq. (cost), for one candidate: Y_hat, Y_ref (N*n,) [mm]; U (C,) [rad]."""
        return self._J(*self._residuals(Y_hat, Y_ref, U, u_prev))

    def cost_batch(self, Y_hat, Y_ref, U, u_prev):
        """J for B candidates: Y_hat (B, N*n), U (B, C) -> (B,)."""
        e = Y_ref - Y_hat  # (B, N*n)
        du = np.dot(U, self.M.T) - np.dot(self.E, u_prev)  # (B, C)
        barrier = self.s / (U - self.lo) + self.s / (self.hi - U) - self.barrier_zero
        return (_sum(e * np.dot(e, self.Qbig), axis=1) + _sum(du * np.dot(du, self.Lbig), axis=1)
                + _sum(barrier, axis=1))

    def cost_gradient_hessian(self, Y_hat, Y_ref, D, d2, U, u_prev):
        """J, Eq. (cost), g (C,), Eq. (cost1), and H (C, C), Eq. (cost2), of one candidate
        from one set of residuals; d2 None gives Gauss-Newton."""
        e, Qe, du, Ldu, lower, upper = self._residuals(Y_hat, Y_ref, U, u_prev)
        lower2, upper2 = lower * lower, upper * upper  # (C,) each
        g = (-2.0 * np.dot(D.T, Qe) + 2.0 * np.dot(self.M.T, Ldu)
             - self.s / lower2 + self.s / upper2)
        H = 2.0 * np.dot(D.T, np.dot(self.Qbig, D)) + self.MtLM2
        if d2 is not None:
            C = U.shape[0]
            H = H - 2.0 * np.dot(d2.T, Qe).reshape((C, C))
        H = H + np.diag(2.0 * self.s / (lower2 * lower)
                        + 2.0 * self.s / (upper2 * upper))  # diagonal only
        return self._J(e, Qe, du, Ldu, lower, upper), g, H
