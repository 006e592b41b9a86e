"""The safeguarded Newton-Raphson step (solver.py, Eq. NR) on problems with known answers."""

import numpy as np
import pytest

from nlsoft_min.solver import (
    ALPHAS,
    STEP_BLEND,
    TIE_TOL,
    TRUST_DAMPING,
    cholesky_solve,
    gershgorin,
    newton_direction,
    newton_iteration,
    project,
)


def rel(a, b):
    return float(np.max(np.abs(a - b)) / np.max(np.abs(b)))


@pytest.mark.parametrize("C", [1, 2, 3, 4, 6, 8])
def test_cholesky_solve_matches_numpy(C):
    rng = np.random.default_rng(C)
    for _ in range(20):
        A = rng.standard_normal((C, C))
        A = np.dot(A, A.T) + 1e-2 * np.eye(C)  # SPD, condition up to ~1e4
        g = rng.standard_normal(C)
        x, x_np = cholesky_solve(A, g), np.linalg.solve(A, g)
        err = rel(x, x_np)
        assert err <= 1e-10, f"C={C}: cholesky_solve vs linalg.solve, rel={err:.2e}"


def test_cholesky_refuses_indefinite_singular_and_nan():
    rng = np.random.default_rng(0)
    Qr, _ = np.linalg.qr(rng.standard_normal((4, 4)))
    indefinite = Qr @ np.diag([3.0, 1.0, 0.5, -0.1]) @ Qr.T
    singular = Qr @ np.diag([3.0, 1.0, 0.5, 0.0]) @ Qr.T
    singular[3, 3] -= 1e-9  # make sure rounding cannot leave a positive last pivot
    nan = np.eye(4)
    nan[2, 1] = nan[1, 2] = np.nan
    g = np.ones(4)
    for name, A in [("indefinite", indefinite), ("singular", singular), ("nan", nan),
                    ("zero", np.zeros((4, 4))), ("inf", np.diag([1.0, np.inf, 1.0, -np.inf]))]:
        assert cholesky_solve(A, g) is None, name


def test_newton_direction_is_a_descent_direction_for_indefinite_H():
    rng = np.random.default_rng(1)
    worst = -np.inf  # the largest cos(g, d) seen; < 0 means every step descends
    for trial in range(300):
        C = int(rng.integers(1, 8))
        A = rng.standard_normal((C, C))
        H = A + A.T
        H[np.diag_indices(C)] *= rng.uniform(0.0, 1.0)  # small diagonals too
        if trial % 3 == 0:
            H[np.diag_indices(C)] = 0.0  # e.g. [[0, 1], [1, 0]]
        g = rng.standard_normal(C)
        d = newton_direction(H, g)
        assert d is not None, f"no direction for finite H:\n{H}"
        worst = max(worst, float(np.dot(g, d) / (np.linalg.norm(g) * np.linalg.norm(d))))
    assert worst < 0.0, f"g.d >= 0: cos(g, d) = {worst:.3e}"
    assert newton_direction(np.full((2, 2), np.nan), np.ones(2)) is None


@pytest.mark.parametrize("H", [np.array([[np.inf, 0.0], [0.0, 1.0]]),
                               np.array([[3e38, 1e38], [1e38, 3e38]], dtype=np.float32)])
def test_newton_direction_is_none_for_an_infinite_hessian(H):
    """An inf in H, or float32 row sums beyond its range (gershgorin = inf): no step. With
    the damping added inside the factorisation only the diagonal went inf, and the step
    came out as zeros."""
    with np.errstate(over="ignore"):
        assert newton_direction(H, np.ones(2, dtype=H.dtype)) is None


def test_the_damping_is_added_in_the_matrix_precision():
    """cholesky_solve(A, g, shift) is the solve of A + shift I formed in A's dtype, as the
    board forms it in float32, whatever the shift's type: a float64 shift (as numpy 1 also
    makes of a Python float added to a float32 scalar) added as it is changed 283 of 500
    float32 solves in a review's check."""
    rng = np.random.default_rng(4)
    for _ in range(200):
        B = rng.standard_normal((3, 3)).astype(np.float32)
        A, g = np.dot(B, B.T) + np.float32(0.1), rng.standard_normal(3).astype(np.float32)
        shift = np.float64(rng.uniform(1e-8, 1.0) / 3.0)  # not a float32 number
        x = cholesky_solve(A, g, shift)
        want = cholesky_solve(A + np.float32(shift) * np.eye(3, dtype=np.float32), g)
        assert x.dtype == np.float32 and np.array_equal(x, want), (x, want)


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_gershgorin_bounds_every_eigenvalue(dtype):
    """The damping's scale is no smaller than any |eigenvalue| of H (so the ladder's last
    rung makes H positive definite), for C up to 12 and entries over six decades, and at
    least 1e-12."""
    rng = np.random.default_rng(5)
    for C in range(1, 13):
        for _ in range(40):
            H = (rng.standard_normal((C, C)) * 10.0 ** rng.uniform(-3, 3, (C, C))).astype(dtype)
            radius = float(np.max(np.abs(np.linalg.eigvals(H.astype(np.float64)))))
            assert gershgorin(H) >= radius * (1.0 - 1e-5), (C, gershgorin(H), radius)
    assert gershgorin(np.zeros((2, 2), dtype=dtype)) == 1e-12


def test_gershgorin_keeps_a_nan_and_an_inf():
    """A NaN in any row makes the bound NaN even when a later row sums larger; an inf
    makes it inf: newton_direction then gives no step."""
    H = np.diag([1.0, 1e6, 1e9])
    H[0, 1] = np.nan
    assert np.isnan(gershgorin(H))
    H = np.diag([1.0, np.inf, 2.0])
    assert gershgorin(H) == np.inf


def test_newton_direction_is_the_newton_step_for_positive_definite_H():
    rng = np.random.default_rng(2)
    A = rng.standard_normal((5, 5))
    H, g = A @ A.T + np.eye(5), rng.standard_normal(5)
    err = rel(newton_direction(H, g), -np.linalg.solve(H, g))
    assert err <= 1e-12, f"undamped step vs -H^-1 g: rel={err:.2e}"


class NonConvex:
    """J(U) = sum_k a_k (w_k . U - c_k)^4 + sum_i b_i cos(f_i U_i + phi_i): coupled quartics
    (convex) plus cosines (not), with its exact gradient and Hessian."""

    def __init__(self, C, rng):
        K = C + 1
        self.a = rng.uniform(0.1, 2.0, K)
        self.W = rng.standard_normal((K, C))
        self.c = rng.standard_normal(K)
        self.b = rng.uniform(0.5, 3.0, C)
        self.f = rng.uniform(1.0, 4.0, C)
        self.phi = rng.uniform(0.0, 2.0 * np.pi, C)

    def batch(self, U):  # U (B, C) -> (B,)
        z = U @ self.W.T - self.c  # (B, K)
        return np.sum(self.a * z**4, axis=1) + np.sum(self.b * np.cos(self.f * U + self.phi),
                                                      axis=1)

    def derivatives(self, U):  # U (C,) -> g (C,), H (C, C)
        z = self.W @ U - self.c
        g = self.W.T @ (4 * self.a * z**3) - self.b * self.f * np.sin(self.f * U + self.phi)
        H = (self.W.T * (12 * self.a * z**2)) @ self.W
        H = H - np.diag(self.b * self.f**2 * np.cos(self.f * U + self.phi))
        return g, H


def run_newton(C, start_seed, iterations=20):
    """Newton from a random start on a random NonConvex problem in [-1, 1]^C: the list of
    (U, J, best) after each iteration, and how many Hessians were indefinite."""
    rng = np.random.default_rng(start_seed)
    problem = NonConvex(C, rng)
    lo, hi = -np.ones(C), np.ones(C)

    def evaluate(candidates):
        return problem.batch(candidates), candidates

    U = rng.uniform(-1.0, 1.0, C)
    trace, indefinite = [(U, float(problem.batch(U[None])[0]), None)], 0
    for _ in range(iterations):
        U, J, _ = trace[-1]
        g, H = problem.derivatives(U)
        indefinite += int(np.linalg.eigvalsh(H)[0] < 0)
        trace.append(newton_iteration(U, J, g, H, evaluate, lo, hi)[:3])
    return problem, trace, indefinite


STARTS = range(8)  # random starts per problem size


@pytest.mark.parametrize("C", [2, 3, 4, 5, 6])
def test_newton_iterations_never_increase_J_and_stay_in_bounds(C):
    indefinite = 0
    for start in STARTS:
        problem, trace, n_indef = run_newton(C, 100 * C + start)
        indefinite += n_indef
        for it, ((U, J, _), (U_new, J_new, best)) in enumerate(zip(trace, trace[1:])):
            assert J_new <= J, f"C={C} start {start} it {it}: J rose {J:.6g} -> {J_new:.6g}"
            assert np.all(U_new >= -1.0) and np.all(U_new <= 1.0), f"out of bounds: {U_new}"
            J_check = float(problem.batch(U_new[None])[0])
            assert abs(J_check - J_new) <= 1e-12 * max(1.0, abs(J_new)), "J_new is not J(U_new)"
            assert best in (-1,) + tuple(range(len(ALPHAS) + len(TRUST_DAMPING)))
            if best == -1:
                assert np.array_equal(U_new, U) and J_new == J
    assert indefinite > 0, "no indefinite Hessian met: the test would not exercise damping"


def test_newton_makes_progress_from_every_start():
    stuck = []
    for C in [2, 3, 4, 5, 6]:
        for start in STARTS:
            problem, trace, _ = run_newton(C, 100 * C + start)
            if not trace[-1][1] < trace[0][1]:
                g = problem.derivatives(trace[-1][0])[0]
                stuck.append((C, start, f"|g|={np.linalg.norm(g):.1f}"))
    assert not stuck, f"no decrease in 20 iterations (C, start, final |g|): {stuck}"


def test_convex_quadratic_converges_in_one_full_step():
    rng = np.random.default_rng(3)
    C = 4
    A = rng.standard_normal((C, C))
    A = A @ A.T + np.eye(C)
    U_star = rng.uniform(-0.5, 0.5, C)
    bvec = A @ U_star

    def J_of(U):  # (B, C) -> (B,): 0.5 U^T A U - b^T U
        return 0.5 * np.sum(U * (U @ A), axis=1) - U @ bvec

    U0 = rng.uniform(-1.0, 1.0, C)
    g, H = A @ U0 - bvec, A
    U1, J1, best, _ = newton_iteration(U0, float(J_of(U0[None])[0]), g, H,
                                       lambda cand: (J_of(cand), None), -np.ones(C), np.ones(C))
    assert best == 0 and ALPHAS[0] == 1.0, f"accepted alpha index {best}"
    err = np.max(np.abs(U1 - U_star))
    assert err <= 1e-12, f"U after one step vs the minimiser: max_diff={err:.2e}"
    assert abs(J1 - J_of(U_star[None])[0]) <= 1e-12


def test_project_clips_into_the_box():
    lo, hi = np.array([-1.0, 0.0]), np.array([1.0, 2.0])
    U = np.array([[-5.0, 1.0], [0.5, 9.0]])
    assert np.array_equal(project(U, lo, hi), [[-1.0, 1.0], [0.5, 2.0]])


def test_the_step_grows_continuously_with_the_gain_beyond_a_tie():
    """Gain G of the full step: kept U up to a tie, the whole step from (1 + STEP_BLEND)
    ties on, and in between the share (G - tie) / (STEP_BLEND tie) of it, never raising J.
    A threshold instead would jump by the whole step when round-off crosses it."""
    J, g, H = 100.0, np.array([-33.0, 18.0]), 2000.0 * np.eye(2)
    U0, lo, hi = np.zeros(2), -np.ones(2), np.ones(2)
    full = -g / 2000.0  # (C,) the Newton step
    tie = TIE_TOL * (abs(J) + 1.0)

    def run(G, blend_gain=True):
        def evaluate(cand):  # J falls linearly along the full step, by G at its end
            share = (cand @ full) / (full @ full)  # (B,)
            if len(cand) > 1:  # the line search: only the full step gains
                return np.where(np.arange(len(cand)) == 0, J - G, J), None
            return (J - G * share if blend_gain else J + 1.0 + 0.0 * share), None
        return newton_iteration(U0, J, g, H, evaluate, lo, hi)

    gains = np.linspace(0.0, (2.0 + STEP_BLEND) * tie, 301)
    moves = []
    for G in gains:
        U, J_new, best, _ = run(G)
        assert J_new <= J
        share = float(U @ full / (full @ full))
        if G <= tie:
            assert best == -1 and np.array_equal(U, U0)
        elif G >= (1.0 + STEP_BLEND) * tie:
            assert best == 0 and np.allclose(U, full, rtol=0, atol=1e-15)
        else:
            assert abs(share - (G - tie) / (STEP_BLEND * tie)) <= 1e-9
            assert abs(J_new - (J - G * share)) <= 1e-12
        moves.append(share)
    jumps = np.abs(np.diff(moves))
    assert jumps.max() <= 1.01 * (gains[1] - gains[0]) / (STEP_BLEND * tie)  # no jump
    U, J_new, best, _ = run(1.5 * tie, blend_gain=False)  # a partial step that would not gain
    assert best == -1 and np.array_equal(U, U0) and J_new == J
