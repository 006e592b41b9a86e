"""dY_hat/dU and d2Y_hat/dU2 (derivatives.py) against central differences, in float64.

Error measure throughout: rel(a, b) = max|a - b| / max|b|, b the reference.

Two references, because the modes compute two different things:
- the full rollout Y_hat(U) of predict_horizon, differentiated by brute force
  (step FD_STEP): what "chain" computes exactly;
- the paper's no-chain approximation: h differentiated at each call's own inputs x_j
  along the tau directions S_j = control_selection(j) (alpha and the other inputs held):
  dy_hat_j/dU ~ [h(x_j + d S_j) - h(x_j - d S_j)] / 2d. "backprop" computes it exactly,
  "stencil" and "stencil-shared" to O(eps^2).

ReLU: a central difference across a ReLU kink has an O(1) error (the one-sided slopes
differ), so the O(eps^2) claims hold only where h is smooth over the stencil. The random
fc and gru models are therefore made tanh-only for the stencil tests (``smooth=True``);
for the shipped fc and gru the test takes the first seeded operating point where no ReLU
pre-activation changes sign over any stencil row (``smooth_setup``), and fails saying
"kink", not "wrong derivative", if none of them is smooth.
"""

import numpy as np
import pytest
from helpers import random_model

from nlsoft_min.derivatives import (
    EPS_DEFAULT,
    MODES,
    backprop_jacobians,
    horizon_derivatives,
)
from nlsoft_min.model import ARCHITECTURES, M_INPUTS, N_OUTPUTS, load_model
from nlsoft_min.predictor import control_selection, predict_horizon

N = 4  # prediction horizon of these tests
FD_STEP = 1e-6  # central-difference step of the references [raw units]
m, n = M_INPUTS, N_OUTPUTS
MODELS = [(arch, source) for source in ("random", "shipped") for arch in ARCHITECTURES]
IDS = [f"{arch}-{source}" for arch, source in MODELS]


def rel(a, b):
    """max|a - b| / max|b|: the error measure of this file."""
    return float(np.max(np.abs(a - b)) / np.max(np.abs(b)))


def make_model(arch, source, smooth=False):
    """Shipped weights, or a seeded random model with a random normalisation;
    ``smooth`` turns a random model's ReLU layers into tanh (see the module docstring)."""
    if source == "shipped":
        return load_model(f"weights/{arch}.json")
    model = random_model(arch, np.random.default_rng(21), 21)
    if smooth:
        for layer in model.layers:
            if getattr(layer, "activation", None) == "relu":
                layer.activation = "tanh"
    return model


def operating_point(model, Nc, seed):
    """U (Nc*m,), u_past, y_past, l drawn inside +/- 0.5 of the normalisation box."""
    rng = np.random.default_rng(seed)
    x = model.x_offset + model.x_scale * rng.uniform(-0.5, 0.5, model.p)  # (p,)
    a0 = model.n_d * m
    U = np.concatenate([x[:m] + model.x_scale[:m] * rng.uniform(-0.2, 0.2, m)
                        for _ in range(Nc)])
    u_past = x[m:a0].reshape(model.n_d - 1, m)
    y_past = x[a0:a0 + model.d_d * n].reshape(model.d_d, n)
    return U, u_past, y_past, x[a0 + model.d_d * n:]


def setup(arch, source, Nc, smooth=False, seed=0):
    model = make_model(arch, source, smooth)
    U, u_past, y_past, l = operating_point(model, Nc, seed)

    def rollout(U):
        return predict_horizon(model, U[None, :], u_past, y_past, l, N, Nc)[0][0]  # (N*n,)

    _, X = predict_horizon(model, U[None, :], u_past, y_past, l, N, Nc)
    S = [control_selection(model, j, Nc) for j in range(N)]
    return model, U, X, S, rollout


def fd_rollout(rollout, U):
    """Brute-force central difference of the whole rollout: (N*n, C)."""
    C = U.shape[0]
    D = np.zeros((N * n, C))
    for c in range(C):
        e = np.zeros(C)
        e[c] = FD_STEP
        D[:, c] = (rollout(U + e) - rollout(U - e)) / (2.0 * FD_STEP)
    return D


def fd_no_chain(model, X, S):
    """Central difference of h at x_j along each tau direction S_j[:, c]: (N*n, C)."""
    C = S[0].shape[1]
    D = np.zeros((N * n, C))
    for j in range(N):
        for c in range(C):
            d = FD_STEP * S[j][:, c]
            D[n * j:n * (j + 1), c] = (model.predict(X[j] + d) - model.predict(X[j] - d))[0] / (
                2.0 * FD_STEP)
    return D


def exact_directional(model, x, S_j):
    """dy/dU (n, C) at one input x (1, p) through tau only, from the backward pass."""
    return np.dot(backprop_jacobians(model, [x])[0], S_j)


def fd_second(model, X, S):
    """d2 (N*n, C*C): central differences (step 1e-5) of the exact directional first
    derivative; column c*C + c' = d/dU_c' (dy/dU_c), symmetrised."""
    C, delta = S[0].shape[1], 1e-5
    d2 = np.zeros((N * n, C, C))
    for j in range(N):
        for c2 in range(C):
            d = delta * S[j][:, c2]
            diff = exact_directional(model, X[j] + d, S[j]) - exact_directional(model, X[j] - d,
                                                                                S[j])
            d2[n * j:n * (j + 1), :, c2] = diff / (2.0 * delta)
    d2 = 0.5 * (d2 + d2.transpose(0, 2, 1))
    return d2.reshape(N * n, C * C)


def relu_signs(model, rows):
    """Signs of every ReLU pre-activation for raw inputs rows (B, p): (B, k) booleans."""
    _, _, caches = model.forward_normalised(model.normalise(rows))
    signs = [cache[1] > 0.0 for layer, cache in zip(model.layers, caches)
             if getattr(layer, "activation", None) == "relu"]
    return np.concatenate(signs, axis=1) if signs else np.zeros((rows.shape[0], 0), bool)


def kinks_crossed(model, X, S, eps):
    """[(call j, how many ReLU pre-activations change sign over the rows the stencils
    evaluate at x_j)] for the calls where any does."""
    h = eps * model.x_scale  # (p,) full stencil steps
    hc = eps * model.x_scale[:m][np.arange(S[0].shape[1]) % m]  # (C,) directional steps
    out = []
    for j in range(N):
        dirs = S[j] * hc  # (p, C)
        rows = [X[j] + np.diag(h), X[j] - np.diag(h), X[j] + dirs.T, X[j] - dirs.T]
        for a in range(dirs.shape[1]):
            for b in range(dirs.shape[1]):
                rows += [X[j] + dirs[:, a] + dirs[:, b], X[j] + dirs[:, a] - dirs[:, b]]
                rows += [X[j] - dirs[:, a] - dirs[:, b]]
        rows = np.vstack(rows)
        crossed = int(np.sum(relu_signs(model, rows) != relu_signs(model, X[j])))
        if crossed:
            out.append((j, crossed))
    return out


def smooth_setup(arch, source, Nc):
    """setup() at the first operating point (seeds 0, 1, ...) where no stencil row of any
    eps in STENCIL_BOUNDS crosses a ReLU kink: the O(eps^2) claim holds only there."""
    for seed in range(SMOOTH_SEEDS):
        model, U, X, S, rollout = setup(arch, source, Nc, smooth=True, seed=seed)
        if not any(kinks_crossed(model, X, S, eps) for eps, _ in STENCIL_BOUNDS):
            return model, U, X, S, rollout
    crossed = [kinks_crossed(model, X, S, eps) for eps, _ in STENCIL_BOUNDS]
    pytest.fail(f"{arch}-{source}: every one of {SMOOTH_SEEDS} operating points has a stencil "
                f"row across a ReLU kink; the last: (call, sign changes) {crossed}")


# ---------------------------------------------------------------- chain: the full rollout
@pytest.mark.parametrize("arch,source", MODELS, ids=IDS)
@pytest.mark.parametrize("Nc", [1, 2])
def test_chain_is_the_rollout_derivative(arch, source, Nc):
    model, U, X, S, rollout = setup(arch, source, Nc)
    D, d2 = horizon_derivatives(model, X, Nc, "chain")
    D_fd = fd_rollout(rollout, U)
    assert d2 is None and D.shape == (N * n, Nc * m)
    err = rel(D, D_fd)
    assert err <= 1e-6, f"{arch}-{source} Nc={Nc}: chain vs FD of Y_hat(U), rel={err:.2e}, " \
                        f"max_diff={np.max(np.abs(D - D_fd)):.2e}"
    # The check can tell the exact derivative from the paper's no-chain one.
    D_nc, _ = horizon_derivatives(model, X, Nc, "backprop")
    assert rel(D_nc, D_fd) > 1e-3, f"no-chain equals full rollout derivative? {rel(D_nc, D_fd)}"


# ---------------------------------------------------------------- backprop: no chain, exact
@pytest.mark.parametrize("arch,source", MODELS, ids=IDS)
@pytest.mark.parametrize("Nc", [1, 2])
def test_backprop_is_the_no_chain_derivative(arch, source, Nc):
    model, U, X, S, _ = setup(arch, source, Nc)
    D, d2 = horizon_derivatives(model, X, Nc, "backprop")
    D_fd = fd_no_chain(model, X, S)
    assert d2 is None
    err = rel(D, D_fd)
    assert err <= 1e-6, f"{arch}-{source} Nc={Nc}: backprop vs FD of h, rel={err:.2e}, " \
                        f"max_diff={np.max(np.abs(D - D_fd)):.2e}"


# ---------------------------------------------------------------- stencils: O(eps^2)
STENCIL_BOUNDS = ((1e-2, 1e-3), (1e-3, 1e-5))  # (eps, bound on rel) for D and for d2
SMOOTH_SEEDS = 10  # operating points smooth_setup may try


@pytest.mark.parametrize("arch,source", MODELS, ids=IDS)
@pytest.mark.parametrize("Nc", [1, 2])
@pytest.mark.parametrize("mode", ["stencil", "stencil-shared"])
def test_stencil_first_and_second_derivatives(arch, source, Nc, mode):
    model, U, X, S, _ = smooth_setup(arch, source, Nc)
    D_ref = fd_no_chain(model, X, S)
    d2_ref = fd_second(model, X, S)
    for eps, bound in STENCIL_BOUNDS:
        D, d2 = horizon_derivatives(model, X, Nc, mode, eps)
        assert D.shape == (N * n, Nc * m) and d2.shape == (N * n, (Nc * m) ** 2)
        err_D, err_d2 = rel(D, D_ref), rel(d2, d2_ref)
        where = f"{arch}-{source} Nc={Nc} {mode} eps={eps}"
        assert err_D <= bound, f"{where}: D rel={err_D:.2e} " \
                               f"max_diff={np.max(np.abs(D - D_ref)):.2e}"
        assert err_d2 <= bound, f"{where}: d2 rel={err_d2:.2e} " \
                                f"max_diff={np.max(np.abs(d2 - d2_ref)):.2e}"


@pytest.mark.parametrize("arch", list(ARCHITECTURES))
@pytest.mark.parametrize("mode", ["stencil", "stencil-shared"])
def test_float32_stencil_stays_close_to_float64(arch, mode):
    """What the ESP32 runs: first and second derivatives in float32 with the default eps.

    The second derivative's round-off grows as 1/eps^2: with eps = 1e-2 the shipped
    LSTM's was 0.11 off (relative), which is what set the default eps.
    """
    model, U, X, S, _ = setup(arch, "shipped", 2)
    m32 = model.astype(np.float32)
    X32 = [x.astype(np.float32) for x in X]
    D64, d2_64 = horizon_derivatives(model, X, 2, mode, EPS_DEFAULT)
    D32, d2_32 = horizon_derivatives(m32, X32, 2, mode, EPS_DEFAULT)
    assert D32.dtype == np.float32 and d2_32.dtype == np.float32
    err = rel(D32.astype(np.float64), D64)
    assert err <= 1e-3, f"{arch} {mode}: float32 vs float64 D, rel={err:.2e}"
    err2 = rel(d2_32.astype(np.float64), d2_64)
    assert err2 <= 2e-2, f"{arch} {mode}: float32 vs float64 d2, rel={err2:.2e}"


def test_unknown_mode_is_refused():
    model, U, X, S, _ = setup("lstm", "random", 1)
    assert set(MODES) == {"stencil", "stencil-shared", "backprop", "chain"}
    with pytest.raises(ValueError, match="derivative mode"):
        horizon_derivatives(model, X, 1, "secant")
