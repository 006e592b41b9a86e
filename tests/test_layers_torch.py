"""Optional parity of nlsoft_min.layers with PyTorch (skipped when torch is absent).

Our params are copied unchanged (same names, with torch's ``_l0`` suffix for
GRU/LSTM; no transposes) into ``torch.nn.Linear`` / ``torch.nn.GRU`` /
``torch.nn.LSTM``, which are fed a sequence of ONE time step. Forward values
and the gradients of L = sum(W_y * y) + sum(W_s * state) w.r.t. every
parameter, the input and the initial state must agree to 1e-10 (float64).

torch is not a project dependency: install a CPU build in a separate
environment to run this file.
"""

import numpy as np
import pytest

from nlsoft_min.layers import ACTIVATIONS, GRU, LSTM, Dense

torch = pytest.importorskip("torch")

TOL = 1e-10
B = 3
TORCH_ACTIVATIONS = {
    "relu": torch.relu,
    "tanh": torch.tanh,
    "sigmoid": torch.sigmoid,
    "linear": lambda a: a,
}


def assert_match(name, ours, theirs):
    theirs = theirs.detach().numpy()
    assert ours.shape == theirs.shape, f"{name}: shape {ours.shape} != {theirs.shape}"
    max_diff = float(np.max(np.abs(ours - theirs)))
    assert max_diff <= TOL, f"{name}: max_diff = {max_diff:.3e} > {TOL:.0e}"


def t(array, grad=False):
    return torch.tensor(array, dtype=torch.float64, requires_grad=grad)


@pytest.mark.parametrize("activation", ACTIVATIONS)
@pytest.mark.parametrize("seed", [0, 1])
def test_dense_matches_torch_linear(activation, seed):
    rng = np.random.default_rng(seed)
    layer = Dense(int(rng.integers(4, 8)), int(rng.integers(2, 6)), activation, rng=rng)
    x = rng.normal(size=(B, layer.n_in))
    W_y = rng.normal(size=(B, layer.n_out))

    y, _, cache = layer.forward(x)
    dx, _, grads = layer.backward(W_y, None, cache)

    lin = torch.nn.Linear(layer.n_in, layer.n_out, dtype=torch.float64)
    with torch.no_grad():
        for name, value in layer.params.items():
            getattr(lin, name).copy_(t(value))
    xt = t(x, grad=True)
    yt = TORCH_ACTIVATIONS[activation](lin(xt))
    (t(W_y) * yt).sum().backward()

    assert_match("y", y, yt)
    assert_match("dx", dx, xt.grad)
    for name in layer.params:
        assert_match(f"d{name}", grads[name], getattr(lin, name).grad)


@pytest.mark.parametrize("kind", ["gru", "lstm"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_recurrent_matches_torch(kind, seed):
    rng = np.random.default_rng(seed)
    n_in, H = int(rng.integers(4, 8)), int(rng.integers(2, 6))
    layer = (GRU if kind == "gru" else LSTM)(n_in, H, rng=rng)
    x = rng.normal(size=(B, n_in))
    h0 = rng.normal(size=(B, H))
    c0 = rng.normal(size=(B, H))
    W_y, W_h, W_c = (rng.normal(size=(B, H)) for _ in range(3))

    module = (torch.nn.GRU if kind == "gru" else torch.nn.LSTM)(n_in, H, dtype=torch.float64)
    with torch.no_grad():
        for name, value in layer.params.items():
            getattr(module, name + "_l0").copy_(t(value))
    xt, h0t, c0t = t(x, grad=True), t(h0, grad=True), t(c0, grad=True)

    if kind == "gru":
        y, h1, cache = layer.forward(x, h0)
        dx, dh0, grads = layer.backward(W_y, W_h, cache)
        out, h1t = module(xt[None], h0t[None])  # (1, B, H) each: one time step
        loss = (t(W_y) * out[0]).sum() + (t(W_h) * h1t[0]).sum()
    else:
        y, (h1, c1), cache = layer.forward(x, (h0, c0))
        dx, (dh0, dc0), grads = layer.backward(W_y, (W_h, W_c), cache)
        out, (h1t, c1t) = module(xt[None], (h0t[None], c0t[None]))
        loss = (t(W_y) * out[0]).sum() + (t(W_h) * h1t[0]).sum() + (t(W_c) * c1t[0]).sum()
        assert_match("c'", c1, c1t[0])
    loss.backward()

    assert_match("y", y, out[0])
    assert_match("h'", h1, h1t[0])
    assert_match("dx", dx, xt.grad)
    assert_match("dh", dh0, h0t.grad)
    if kind == "lstm":
        assert_match("dc", dc0, c0t.grad)
    for name in layer.params:
        assert_match(f"d{name}", grads[name], getattr(module, name + "_l0").grad)
