"""The horizon prediction (predictor.py) against a hand-rolled loop of ``model.predict``.

The reference below is written from the paper's Fig. pipeline (C) with explicit time
indices, not from the module's slot arithmetic: u_{k+i} = U_i for 0 <= i < Nc, U_{Nc-1}
for i >= Nc (the tau queue repeats the last free move), u_{k+i} = u_past[-1-i] for i < 0;
y_hat_{k+i} = the model's prediction for i >= 1, y_past[-i] for i <= 0; l_k held.
"""

import numpy as np
import pytest
from helpers import random_model

from nlsoft_min.model import (
    ARCHITECTURES,
    M_INPUTS,
    N_OUTPUTS,
    W_SENSORS,
    load_model,
)
from nlsoft_min.predictor import control_selection, predict_horizon

N = 5  # prediction horizon of these tests
m, n = M_INPUTS, N_OUTPUTS


def _operating_point(model, Nc, rng, B=1):
    """Random raw inputs inside the model's normalisation box (+/- 0.8 in normalised units)."""
    def raw(cols, shape):
        return model.x_offset[cols] + model.x_scale[cols] * rng.uniform(-0.8, 0.8, shape)
    u_cols = np.arange(m)  # slot 0 of tau: u_i
    y_cols = model.n_d * m + np.arange(n)  # slot 0 of alpha: y_a
    l_cols = model.n_d * m + model.d_d * n + np.arange(W_SENSORS)
    U = raw(np.tile(u_cols, Nc), (B, Nc * m))  # (B, Nc*m)
    u_past = raw(u_cols, (model.n_d - 1, m))  # (n_d-1, m) u_{k-1}, u_{k-2}, ...
    y_past = raw(y_cols, (model.d_d, n))  # (d_d, n) y_hat_k, y_hat_{k-1}, ...
    l = raw(l_cols, (W_SENSORS,))  # (w,)
    return U, u_past, y_past, l


def _reference(model, U, u_past, y_past, l, N, Nc):
    """(Y_hat (N*n,), [x_j (p,)]) for ONE candidate U (Nc*m,) by a plain loop of predict."""
    def u_at(i):  # u_{k+i}
        if i >= 0:
            c = min(i, Nc - 1)
            return U[m * c:m * (c + 1)]
        return u_past[-1 - i]

    y_hat = {-i: y_past[i] for i in range(model.d_d)}  # y_hat_{k+i}, i <= 0
    xs = []
    for j in range(N):  # call j predicts y_hat_{k+1+j}
        tau = [u_at(j - s) for s in range(model.n_d)]  # u_{k+j}, u_{k+j-1}, ...
        alpha = [y_hat[j - s] for s in range(model.d_d)]  # y_hat_{k+j}, y_hat_{k+j-1}, ...
        x = np.concatenate(tau + alpha + [l])
        y_hat[j + 1] = model.predict(x[None, :])[0]
        xs.append(x)
    return np.concatenate([y_hat[j + 1] for j in range(N)]), xs


def _load(arch, source="shipped"):
    """The shipped weights, or a seeded random model with a random normalisation."""
    if source == "shipped":
        return load_model(f"weights/{arch}.json")
    return random_model(arch, np.random.default_rng(11), 11)


@pytest.mark.parametrize("arch", list(ARCHITECTURES))
@pytest.mark.parametrize("source", ["shipped", "random"])
@pytest.mark.parametrize("Nc", [1, 3])
def test_predict_horizon_matches_a_loop_of_predict(arch, source, Nc):
    model = _load(arch, source)
    rng = np.random.default_rng(100 + 10 * Nc)
    U, u_past, y_past, l = _operating_point(model, Nc, rng)
    Y_hat, X = predict_horizon(model, U, u_past, y_past, l, N, Nc)
    Y_ref, X_ref = _reference(model, U[0], u_past, y_past, l, N, Nc)
    assert Y_hat.shape == (1, N * n) and len(X) == N
    x_diff = max(np.max(np.abs(X[j][0] - X_ref[j])) for j in range(N))
    assert x_diff == 0.0, f"{arch} Nc={Nc}: inputs x_j, max_diff={x_diff:.3e}"
    y_diff = np.max(np.abs(Y_hat[0] - Y_ref))
    assert y_diff <= 1e-12, f"{arch} Nc={Nc}: Y_hat [mm], max_diff={y_diff:.3e}"


@pytest.mark.parametrize("Nc", [1, 3])
def test_tau_alpha_and_l_slots_spelled_out(Nc):
    """fc: n_d = d_d = 3. Spot checks of the slots the recursion fills, call by call."""
    model = _load("fc")
    U, u_past, y_past, l = _operating_point(model, Nc, np.random.default_rng(7))
    Y, X = predict_horizon(model, U, u_past, y_past, l, N, Nc)
    a0, l0 = 3 * m, 3 * m + 3 * n

    def Uc(c):
        return U[0, m * c:m * (c + 1)]

    def tau(j, s):
        return X[j][0, m * s:m * (s + 1)]

    def alpha(j, s):
        return X[j][0, a0 + n * s:a0 + n * (s + 1)]

    def y(j):  # y_hat_{k+1+j}
        return Y[0, n * j:n * (j + 1)]

    last = Uc(Nc - 1)
    # call 0: tau = (U_0, u_{k-1}, u_{k-2}), alpha = (y_hat_k, y_hat_{k-1}, y_hat_{k-2})
    for got, want in [(tau(0, 0), Uc(0)), (tau(0, 1), u_past[0]), (tau(0, 2), u_past[1]),
                      (alpha(0, 0), y_past[0]), (alpha(0, 1), y_past[1]),
                      (alpha(0, 2), y_past[2])]:
        assert np.array_equal(got, want)
    # call 1: tau = (U_1 or U_0 repeated, U_0, u_{k-1}); alpha = (y_hat_{k+1}, y_hat_k, ...)
    assert np.array_equal(tau(1, 0), Uc(min(1, Nc - 1)))
    assert np.array_equal(tau(1, 1), Uc(0)) and np.array_equal(tau(1, 2), u_past[0])
    assert np.array_equal(alpha(1, 0), y(0)) and np.array_equal(alpha(1, 1), y_past[0])
    # call 4 (the last of N = 5): tau has only U's, U_{Nc-1} where the horizon is past Nc
    assert np.array_equal(tau(4, 0), last) and np.array_equal(tau(4, 1), last)
    assert np.array_equal(tau(4, 2), Uc(min(2, Nc - 1)))
    assert all(np.array_equal(alpha(4, s), y(3 - s)) for s in range(3))
    assert all(np.array_equal(X[j][0, l0:], l) for j in range(N))  # sensors held


@pytest.mark.parametrize("arch", list(ARCHITECTURES))
@pytest.mark.parametrize("Nc", [1, 3])
def test_batch_equals_single_calls(arch, Nc):
    model = _load(arch)
    B = 7
    U, u_past, y_past, l = _operating_point(model, Nc, np.random.default_rng(3), B=B)
    Y_batch, X_batch = predict_horizon(model, U, u_past, y_past, l, N, Nc)
    assert Y_batch.shape == (B, N * n)
    y_diff = x_diff = 0.0
    for b in range(B):
        Y_one, X_one = predict_horizon(model, U[b:b + 1], u_past, y_past, l, N, Nc)
        y_diff = max(y_diff, np.max(np.abs(Y_batch[b] - Y_one[0])))
        x_diff = max(x_diff, max(np.max(np.abs(X_batch[j][b] - X_one[j][0])) for j in range(N)))
    # Not bit-equal: a batched matrix product may sum in another order (~1e-15 mm).
    assert y_diff <= 1e-12, f"{arch} Nc={Nc}: batch vs single Y_hat, max_diff={y_diff:.3e}"
    assert x_diff <= 1e-12, f"{arch} Nc={Nc}: batch vs single x_j, max_diff={x_diff:.3e}"


@pytest.mark.parametrize("arch", list(ARCHITECTURES))
@pytest.mark.parametrize("Nc", [1, 2, 3])
def test_control_selection_entries(arch, Nc):
    """S_j[m s + i, m c + i] = 1 exactly when tau slot s of call j holds U_c; else 0."""
    model = _load(arch)
    for j in range(N):
        S = control_selection(model, j, Nc)
        assert S.shape == (model.p, Nc * m)
        expected = np.zeros((model.p, Nc * m))
        for s in range(model.n_d):
            i = j - s  # slot s of call j holds u_{k+i}
            if i >= 0:
                c = min(i, Nc - 1)
                expected[m * s:m * (s + 1), m * c:m * (c + 1)] = np.eye(m)
        assert np.array_equal(S, expected), f"{arch} Nc={Nc} j={j}:\n{S[:model.n_d * m]}"


def test_control_selection_is_the_tau_derivative():
    """S_j = dx_j/dU with the predictions held fixed: perturbing U_c moves exactly S_j[:, c]."""
    model = _load("gru")
    Nc = 2
    U, u_past, y_past, l = _operating_point(model, Nc, np.random.default_rng(5))
    _, X = predict_horizon(model, U, u_past, y_past, l, N, Nc)
    for c in range(Nc * m):
        dU = np.zeros_like(U)
        dU[0, c] = 0.25
        _, Xp = predict_horizon(model, U + dU, u_past, y_past, l, N, Nc)
        for j in range(N):
            S = control_selection(model, j, Nc)
            tau_part = slice(0, model.n_d * m)
            moved = (Xp[j][0] - X[j][0])[tau_part] / 0.25
            diff = np.max(np.abs(moved - S[tau_part, c]))
            assert diff <= 1e-12, f"j={j} c={c}: dx_j/dU_c vs S_j, max_diff={diff:.3e}"
