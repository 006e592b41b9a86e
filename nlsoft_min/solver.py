"""Newton-Raphson on the NGPC cost (paper, "Newton-Raphson Solver", Eq. NR).

    (d2J/dU2)(k) (U(k+1) - U(k)) = -(dJ/dU)(k)                                   Eq. (NR)

made safe for a Hessian that is indefinite or singular (the second-derivative term of
Eq. (cost2) can make it so, and a flat model makes it singular):
- Levenberg damping: H + mu I with the smallest mu in MU_LADDER (times the largest
  absolute row sum of H, a Gershgorin bound on |eigenvalue|, so the last rung makes
  any finite H positive definite) for which the written-out Cholesky factorisation
  succeeds;
- a line search over the step sizes ALPHAS plus two strongly damped steps
  (TRUST_DAMPING, for a step that lands many box-widths away), all candidates evaluated
  in one batched prediction, keeping the current U when no candidate lowers J beyond
  round-off, so J never increases, and taking part of the step when the gain is barely
  beyond it (STEP_BLEND);
- projection of every candidate onto the servo limits, strictly inside the barrier.
The small dense solve is written out (no linalg.solve) so that MicroPython can mirror it.
"""

from __future__ import annotations

import math

import numpy as np

# np.sum and np.max are Python wrappers of these reductions: the same results
# without the wrapper's cost, about half the call on CPython.
_sum = np.add.reduce
_max = np.maximum.reduce

MU_LADDER = (0.0, 1e-8, 1e-6, 1e-4, 1e-2, 1.0, 1e2)  # Levenberg damping tried in turn
ALPHAS = (1.0, 0.5, 0.25)  # line-search step sizes, evaluated together
# Costs closer than this (relative to J) are ties. float32 round-off moves J by ~1e-6 of
# itself: comparisons finer than that would make a float32 board pick another step than
# the float64 PC (golden.float32_step_deviation).
TIE_TOL = 1e-4
TRUST_DAMPING = (2.0, 1e2)  # extra damped candidates, in units of gershgorin(H)
# A gain of tie .. (1 + STEP_BLEND) tie takes that share of the step: with an
# all-or-nothing choice, float32 flipped whole steps of up to 1.7e-2 rad (golden episodes).
STEP_BLEND = 1.0


def cholesky_solve(A, g, shift=0.0):
    """Solve (A + shift I) x = g for symmetric A (C, C) by Cholesky, A + shift I = L L^T;
    None if that is not positive definite (a pivot <= 0 or not finite). The shift (the
    Levenberg damping) goes onto the diagonal as it is read: no (C, C) copy of A."""
    C = A.shape[0]
    shift = np.array([shift], dtype=A.dtype)[0]  # in A's precision, whatever its type
    L = np.zeros((C, C), dtype=A.dtype)
    for i in range(C):
        for j in range(i + 1):
            acc = A[i, j]
            if i == j:
                acc = acc + shift
            for k in range(j):
                acc -= L[i, k] * L[j, k]
            if i == j:
                if not acc > 0.0:  # also catches NaN
                    return None
                L[i, i] = math.sqrt(acc)  # float32: sqrt in double, then rounded, is exact
            else:
                L[i, j] = acc / L[j, j]
    y = np.zeros(C, dtype=A.dtype)  # L y = g
    for i in range(C):
        acc = g[i]
        for k in range(i):
            acc -= L[i, k] * y[k]
        y[i] = acc / L[i, i]
    x = np.zeros(C, dtype=A.dtype)  # L^T x = y
    for i in range(C - 1, -1, -1):
        acc = y[i]
        for k in range(i + 1, C):
            acc -= L[k, i] * x[k]
        x[i] = acc / L[i, i]
    return x


def gershgorin(H) -> float:
    """A bound on |eigenvalues of H|: the largest absolute row sum (at least 1e-12).

    (The mean of |diag H| is no bound: an indefinite H with a small diagonal, e.g.
    [[0, 1], [1, 0]], defeated every rung of the damping ladder.)
    """
    return max(float(_max(_sum(np.abs(H), axis=1))), 1e-12)


def newton_direction(H, g, scale=None):
    """Delta U = -(H + mu I)^-1 g with the least damping mu that makes H + mu I positive
    definite; None if none does (H not finite). ``scale`` is gershgorin(H), computed
    here unless given."""
    if scale is None:
        scale = gershgorin(H)  # H + 1e2 scale I is positive definite
    if not math.isfinite(scale):  # an inf or NaN in H, or a row sum beyond the float range
        return None
    minus_g = -g
    for mu in MU_LADDER:
        step = cholesky_solve(H, minus_g, mu * scale)
        if step is not None:
            return step
    return None


def project(U, lo, hi):
    """Clip U (B, C) or (C,) into [lo, hi] (C,) each."""
    return np.minimum(np.maximum(U, lo), hi)


def newton_iteration(U, J, g, H, evaluate, lo, hi):
    """One safeguarded Newton step from U (C,) with cost J, gradient g and Hessian H.

    The candidates are the Newton step scaled by ALPHAS and, for when that step is far
    too long (an ill-conditioned H puts it many box-widths away, where projection makes
    every scaled copy worse), the strongly damped steps -(H + mu I)^-1 g for mu in
    TRUST_DAMPING (times gershgorin(H)), which turn towards the steepest descent and
    shrink. ``evaluate(candidates (B, C)) -> (J (B,), aux)`` costs them in one batch.
    A gain J - J_min within 2 ties of round-off moves only part of the way, in proportion
    (STEP_BLEND): the step then grows continuously from zero with the gain, where a
    threshold would jump by a whole step when round-off crosses it (float32 on a board).
    Returns (U_new, J_new, index in aux of the accepted candidate or -1 if U was kept, aux).
    """
    scale = gershgorin(H)
    step = newton_direction(H, g, scale)
    if step is None:
        return U, J, -1, None
    C, minus_g = H.shape[0], -g
    steps = [a * step for a in ALPHAS]
    for mu in TRUST_DAMPING:
        damped = cholesky_solve(H, minus_g, mu * scale)
        if damped is not None:
            steps.append(damped)
    candidates = np.concatenate(tuple(steps)).reshape((len(steps), C)) + U  # (B, C)
    candidates = project(candidates, lo, hi)
    costs, aux = evaluate(candidates)  # (B,)
    J_min = J
    for i in range(len(steps)):
        if costs[i] < J_min:  # a NaN candidate never wins
            J_min = float(costs[i])
    tie = TIE_TOL * (abs(J) + 1.0)
    if not J_min < J - tie:  # no gain beyond round-off: keep U (so J never increases)
        return U, J, -1, aux
    best = 0
    for i in range(len(steps)):  # the first that ties with the best: 1, 1/2, 1/4, damped
        if costs[i] <= J_min + tie:
            best = i
            break
    theta = (J - J_min - tie) / (STEP_BLEND * tie)  # > 0: the gain beyond the tie
    if theta >= 1.0:
        return candidates[best], float(costs[best]), best, aux
    blend = np.zeros((1, C), dtype=U.dtype)  # (1, C) inside the box: between U and a candidate
    blend[0] = U + theta * (candidates[best] - U)
    cost, aux = evaluate(blend)
    if cost[0] < J:
        return blend[0], float(cost[0]), 0, aux
    return U, J, -1, aux
