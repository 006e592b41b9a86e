"""Tests for nlsoft_min.layers: gradient checks, time chaining, float32, shapes.

Gradient checks compare ``backward`` with central differences of a scalar loss
    L = sum(W_y * y) + sum(W_s * state)
(W_y, W_s fixed random arrays), so both ``dy`` and ``dstate`` are exercised.
Error measure, per checked array (one parameter, the input, or one state):
    rel = max|g_analytic - g_numeric| / max(1e-8, max|g_analytic| + max|g_numeric|)
i.e. the infinity-norm relative error. It is used instead of an entry-wise relative
error because central differences have an absolute rounding error of about
eps * |L| / step ~ 1e-10 here, which would dominate entries whose true gradient
is tiny; the norm-wise form scales that error by the array's gradient size.
"""

import warnings

import numpy as np
import pytest

from nlsoft_min.layers import ACTIVATIONS, GRU, LSTM, Dense, as_dtype, make_layer, n_params

STEP = 1e-6  # central-difference step
TOL = 1e-6  # bound on rel (see module docstring)
B = 3  # batch size


def rel_error(analytic, numeric):
    """Infinity-norm relative error (module docstring) and max |difference|."""
    max_diff = float(np.max(np.abs(analytic - numeric)))
    scale = float(np.max(np.abs(analytic)) + np.max(np.abs(numeric)))
    return max_diff / max(1e-8, scale), max_diff


def assert_close_grad(name, analytic, numeric):
    rel, max_diff = rel_error(analytic, numeric)
    assert analytic.shape == numeric.shape, f"{name}: shape {analytic.shape} != {numeric.shape}"
    assert rel <= TOL, f"{name}: rel = {rel:.3e} > {TOL:.0e}, max_diff = {max_diff:.3e}"


def numeric_grad(loss, arr):
    """Central differences of ``loss()`` w.r.t. every entry of ``arr`` (perturbed in place)."""
    grad = np.zeros(arr.shape)
    flat = arr.reshape(-1)  # a view: writing to it perturbs arr
    grad_flat = grad.reshape(-1)
    for k in range(flat.size):
        old = flat[k]
        flat[k] = old + STEP
        l_plus = loss()
        flat[k] = old - STEP
        l_minus = loss()
        flat[k] = old
        grad_flat[k] = (l_plus - l_minus) / (2.0 * STEP)
    return grad


def state_arrays(kind, state):
    """The state as a list of arrays: [] (dense), [h] (gru), [h, c] (lstm)."""
    if kind == "dense":
        return []
    if kind == "gru":
        return [state]
    return list(state)


def state_from_arrays(kind, arrays):
    if kind == "gru":
        return arrays[0]
    return tuple(arrays)


def dstate_from_arrays(kind, arrays):
    if kind == "dense":
        return None
    return state_from_arrays(kind, arrays)


def random_layer(kind, rng, activation="tanh"):
    n_in = int(rng.integers(4, 8))  # 4..7
    if kind == "dense":
        return Dense(n_in, int(rng.integers(2, 6)), activation=activation, rng=rng)
    return make_layer(kind, n_in=n_in, n_hidden=int(rng.integers(2, 6)), rng=rng)


def random_state(kind, layer, rng):
    if kind == "dense":
        return None
    shape = (B, layer.n_hidden)
    return state_from_arrays(
        kind, [rng.normal(size=shape) for _ in range(1 if kind == "gru" else 2)]
    )


def draw_input(layer, rng):
    """x (B, n_in); for relu, redrawn until every pre-activation is >= 1e-3 from the kink."""
    for _ in range(100):
        x = rng.normal(size=(B, layer.n_in))
        if getattr(layer, "activation", None) != "relu":
            return x
        _, _, (_, a, _) = layer.forward(x)
        if np.min(np.abs(a)) > 1e-3:
            return x
    raise AssertionError("could not draw an input away from the relu kink")


# ----------------------------------------------------------------------------- one step

CASES = [("dense", act) for act in ACTIVATIONS] + [("gru", None), ("lstm", None)]


@pytest.mark.parametrize("kind,activation", CASES)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_gradient_one_step(kind, activation, seed):
    rng = np.random.default_rng(seed)
    layer = random_layer(kind, rng, activation=activation)
    x = draw_input(layer, rng)
    state = random_state(kind, layer, rng)
    s_arrays = state_arrays(kind, state)  # perturbed in place by numeric_grad

    def current_state():
        return state_from_arrays(kind, s_arrays) if s_arrays else None

    y, new_state, cache = layer.forward(x, current_state())
    W_y = rng.normal(size=y.shape)
    W_s = [rng.normal(size=s.shape) for s in state_arrays(kind, new_state)]

    def loss():
        y, new_state, _ = layer.forward(x, current_state())
        total = np.sum(W_y * y)
        for w, s in zip(W_s, state_arrays(kind, new_state)):
            total += np.sum(w * s)
        return total

    dx, dstate_prev, grads = layer.backward(W_y, dstate_from_arrays(kind, W_s), cache)

    assert sorted(grads) == sorted(layer.params)
    for name, value in layer.params.items():
        assert grads[name].shape == value.shape, name
        assert_close_grad(f"{kind} d{name}", grads[name], numeric_grad(loss, value))
    assert_close_grad(f"{kind} dx", dx, numeric_grad(loss, x))
    for k, (s, ds) in enumerate(zip(s_arrays, state_arrays(kind, dstate_prev))):
        assert_close_grad(f"{kind} dstate[{k}]", ds, numeric_grad(loss, s))


@pytest.mark.parametrize("kind", ["gru", "lstm"])
def test_backward_sums_dy_and_dstate(kind):
    """For GRU/LSTM, y is h': backward(dy, None) + backward(None, dh') == backward(dy, dh')."""
    rng = np.random.default_rng(5)
    layer = random_layer(kind, rng)
    x = rng.normal(size=(B, layer.n_in))
    y, new_state, cache = layer.forward(x, random_state(kind, layer, rng))
    dy = rng.normal(size=y.shape)
    ds = [rng.normal(size=s.shape) for s in state_arrays(kind, new_state)]
    only_y = layer.backward(dy, None, cache)
    only_s = layer.backward(None, dstate_from_arrays(kind, ds), cache)
    both = layer.backward(dy, dstate_from_arrays(kind, ds), cache)
    np.testing.assert_allclose(both[0], only_y[0] + only_s[0], rtol=1e-12, atol=1e-14)
    for a, b1, b2 in zip(
        state_arrays(kind, both[1]), state_arrays(kind, only_y[1]), state_arrays(kind, only_s[1])
    ):
        np.testing.assert_allclose(a, b1 + b2, rtol=1e-12, atol=1e-14)
    for name in layer.params:
        np.testing.assert_allclose(
            both[2][name], only_y[2][name] + only_s[2][name], rtol=1e-12, atol=1e-14
        )


# ----------------------------------------------------------------------------- two steps


@pytest.mark.parametrize("kind", ["gru", "lstm"])
@pytest.mark.parametrize("seed", [0, 1])
def test_gradient_two_steps_through_time(kind, seed):
    """L = sum(W1*y1) + sum(W2*y2) + sum(W_s*state2) with state1 fed into step 2."""
    rng = np.random.default_rng(10 + seed)
    layer = random_layer(kind, rng)
    x1 = rng.normal(size=(B, layer.n_in))
    x2 = rng.normal(size=(B, layer.n_in))
    s0 = state_arrays(kind, random_state(kind, layer, rng))
    H = layer.n_hidden
    W1 = rng.normal(size=(B, H))
    W2 = rng.normal(size=(B, H))
    W_s = [rng.normal(size=(B, H)) for _ in s0]

    def run():
        y1, s1, c1 = layer.forward(x1, state_from_arrays(kind, s0))
        y2, s2, c2 = layer.forward(x2, s1)
        return y1, y2, s2, c1, c2

    def loss():
        y1, y2, s2, _, _ = run()
        total = np.sum(W1 * y1) + np.sum(W2 * y2)
        for w, s in zip(W_s, state_arrays(kind, s2)):
            total += np.sum(w * s)
        return total

    _, _, _, c1, c2 = run()
    dx2, ds1, g2 = layer.backward(W2, dstate_from_arrays(kind, W_s), c2)
    dx1, ds0, g1 = layer.backward(W1, ds1, c1)

    for name, value in layer.params.items():
        assert_close_grad(f"{kind} d{name}", g1[name] + g2[name], numeric_grad(loss, value))
    assert_close_grad(f"{kind} dx1", dx1, numeric_grad(loss, x1))
    assert_close_grad(f"{kind} dx2", dx2, numeric_grad(loss, x2))
    for k, (s, ds) in enumerate(zip(s0, state_arrays(kind, ds0))):
        assert_close_grad(f"{kind} dstate0[{k}]", ds, numeric_grad(loss, s))


# ----------------------------------------------------------------------------- float32


def _layer_pair(kind):
    """The same layer in float32 and float64 with bit-identical (float32-representable) params."""
    kwargs = {"n_in": 6, "rng": np.random.default_rng(3), "dtype": np.float32}
    if kind == "dense":
        kwargs.update(n_out=4, activation="tanh")
    else:
        kwargs.update(n_hidden=5)
    l32 = make_layer(kind, **kwargs)
    kwargs["dtype"] = np.float64
    l64 = make_layer(kind, **kwargs)
    for name, value in l32.params.items():
        l64.params[name] = value.astype(np.float64)
    return l32, l64


@pytest.mark.parametrize("kind", ["dense", "gru", "lstm"])
def test_float32_request(kind):
    l32, l64 = _layer_pair(kind)
    rng = np.random.default_rng(4)
    x = rng.normal(size=(B, 6))  # float64 input: the layer must cast it
    state = random_state(kind, l32, rng)
    for value in l32.params.values():
        assert value.dtype == np.float32
    y32, s32, cache32 = l32.forward(x, state)
    y64, s64, _ = l64.forward(x, state)
    assert y32.dtype == np.float32
    max_diff = float(np.max(np.abs(y32 - y64)))
    assert max_diff <= 1e-5, f"{kind} float32 vs float64 output: max_diff = {max_diff:.3e}"
    for a32, a64 in zip(state_arrays(kind, s32), state_arrays(kind, s64)):
        assert a32.dtype == np.float32
        max_diff = float(np.max(np.abs(a32 - a64)))
        assert max_diff <= 1e-5, f"{kind} float32 vs float64 state: max_diff = {max_diff:.3e}"
    dy = rng.normal(size=y32.shape)  # float64 upstream gradient: must not upcast
    dstate = dstate_from_arrays(kind, [rng.normal(size=s.shape) for s in state_arrays(kind, s32)])
    dx, ds, grads = l32.backward(dy, dstate, cache32)
    assert dx.dtype == np.float32
    for a in state_arrays(kind, ds):
        assert a.dtype == np.float32
    for name, g in grads.items():
        assert g.dtype == np.float32, name


# ----------------------------------------------------------------------------- shapes, init


def test_param_shapes_and_counts():
    dense = Dense(26, 8, activation="relu")
    assert dense.params["weight"].shape == (8, 26)
    assert dense.params["bias"].shape == (8,)
    assert n_params(dense) == 216
    gru = GRU(21, 5)
    assert gru.params["weight_ih"].shape == (15, 21)
    assert gru.params["weight_hh"].shape == (15, 5)
    assert gru.params["bias_ih"].shape == (15,)
    assert gru.params["bias_hh"].shape == (15,)
    assert n_params(gru) == 3 * 5 * (21 + 5 + 2) == 420
    lstm = LSTM(21, 5)
    assert lstm.params["weight_ih"].shape == (20, 21)
    assert lstm.params["weight_hh"].shape == (20, 5)
    assert lstm.params["bias_ih"].shape == (20,)
    assert lstm.params["bias_hh"].shape == (20,)
    assert n_params(lstm) == 560
    # The authors' released FC model, Dense(8, relu) -> Dense(3, tanh) on 26 inputs: 243.
    assert n_params(Dense(26, 8)) + n_params(Dense(8, 3)) == 243
    # Their LSTM(5) -> Dense(3) -> Dense(3) on 21 inputs has 570 parameters with ONE bias
    # vector per gate (4*5*(21+5+1) = 540, Keras-style); PyTorch's equations carry two
    # (bias_ih, bias_hh), so the same architecture here has 20 more.
    assert n_params(LSTM(21, 5)) + n_params(Dense(5, 3)) + n_params(Dense(3, 3)) == 570 + 20


def test_output_shapes_and_kinds():
    x = np.ones((B, 7))
    y, s, _ = Dense(7, 4).forward(x)
    assert y.shape == (B, 4) and s is None
    y, h, _ = GRU(7, 3).forward(x)
    assert y.shape == h.shape == (B, 3)
    y, (h, c), _ = LSTM(7, 3).forward(x)
    assert y.shape == h.shape == c.shape == (B, 3)
    assert (Dense.kind, GRU.kind, LSTM.kind) == ("dense", "gru", "lstm")
    assert isinstance(make_layer("dense", n_in=3, n_out=2), Dense)
    assert isinstance(make_layer("gru", n_in=3, n_hidden=2), GRU)
    assert isinstance(make_layer("lstm", n_in=3, n_hidden=2), LSTM)


def test_bad_arguments_raise():
    with pytest.raises(ValueError, match="activation"):
        Dense(3, 2, activation="softplus")
    with pytest.raises(ValueError, match="kind"):
        make_layer("rnn", n_in=3, n_hidden=2)


def test_init_bounds_and_default_rng():
    for layer, fan in [(Dense(26, 8), 26), (GRU(21, 5), 5), (LSTM(21, 5), 5)]:
        bound = 1.0 / np.sqrt(fan)
        for name, value in layer.params.items():
            if layer.kind == "lstm" and name == "bias_ih":
                value = np.concatenate([value[:5], value[10:]])  # forget slice is 1.0
            assert np.max(np.abs(value)) <= bound, f"{layer.kind} {name} outside U(-b, b)"
        again = make_layer(layer.kind, **_ctor_args(layer))  # rng=None is seeded: same params
        for name in layer.params:
            np.testing.assert_array_equal(layer.params[name], again.params[name])
    lstm = LSTM(21, 5)
    np.testing.assert_array_equal(lstm.params["bias_ih"][5:10], np.ones(5))


def _ctor_args(layer):
    if layer.kind == "dense":
        return {"n_in": layer.n_in, "n_out": layer.n_out}
    return {"n_in": layer.n_in, "n_hidden": layer.n_hidden}


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_none_state_is_zero_state(dtype):
    """A call from rest skips W_hh h: outputs, new states and caches equal a zero state's."""
    rng = np.random.default_rng(6)
    x = rng.normal(size=(B, 4)).astype(dtype)
    gru, lstm = GRU(4, 3, rng=rng, dtype=dtype), LSTM(4, 3, rng=rng, dtype=dtype)
    zeros = np.zeros((B, 3), dtype=dtype)
    for rest, zero in ((gru.forward(x), gru.forward(x, zeros)),
                       (lstm.forward(x), lstm.forward(x, (zeros, zeros)))):
        for a, b in zip(_flat(rest), _flat(zero)):
            assert a.dtype == dtype
            np.testing.assert_array_equal(a, b)


def _flat(value):
    """The arrays in a nest of tuples, lists and dicts, in a fixed order."""
    if isinstance(value, dict):
        return [a for key in sorted(value) for a in _flat(value[key])]
    if isinstance(value, (tuple, list)):
        return [a for item in value for a in _flat(item)]
    return [value] if isinstance(value, np.ndarray) else []


def test_forward_keeps_no_state_on_the_layer():
    rng = np.random.default_rng(7)
    layer = LSTM(4, 3, rng=rng)
    before = set(vars(layer))
    x = rng.normal(size=(B, 4))
    y_first = layer.forward(x)[0]
    layer.forward(rng.normal(size=(B, 4)))
    assert set(vars(layer)) == before
    np.testing.assert_array_equal(layer.forward(x)[0], y_first)


def test_relu_derivative_at_zero_is_zero():
    layer = Dense(3, 2, activation="relu")
    layer.params["weight"][:] = 0.0
    layer.params["bias"][:] = 0.0  # pre-activation exactly 0
    _, _, cache = layer.forward(np.ones((B, 3)))
    dx, _, grads = layer.backward(np.ones((B, 2)), None, cache)
    assert np.all(dx == 0.0) and np.all(grads["weight"] == 0.0) and np.all(grads["bias"] == 0.0)


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_sigmoid_is_stable_for_large_inputs(dtype):
    """|a| up to 1e3 gives no overflow warning and saturates to exactly 0 and 1."""
    layer = Dense(1, 1, activation="sigmoid", dtype=dtype)
    layer.params["weight"][:] = 1.0
    layer.params["bias"][:] = 0.0
    x = np.array([[-1e3], [-50.0], [0.0], [50.0], [1e3]])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with np.errstate(all="raise"):
            y, _, cache = layer.forward(x)
            dx, _, _ = layer.backward(np.ones_like(y), None, cache)
            gru = GRU(1, 2, dtype=dtype)
            h, _, gcache = gru.forward(x)
            gru.backward(np.ones_like(h), None, gcache)
    np.testing.assert_array_equal(y[[0, 2, 4], 0], np.array([0.0, 0.5, 1.0], dtype=dtype))
    assert np.all(np.isfinite(dx)) and np.all(np.isfinite(h))


@pytest.mark.parametrize("kind", ["dense", "gru", "lstm"])
def test_cache_does_not_alias_caller_buffers(kind):
    """Overwriting the input/state buffers after forward (as a device loop does) is safe."""
    rng = np.random.default_rng(8)
    layer = random_layer(kind, rng)
    x = rng.normal(size=(B, layer.n_in))
    state = random_state(kind, layer, rng)
    y, _, cache = layer.forward(x, state)
    dy = rng.normal(size=y.shape)
    expected = layer.backward(dy, None, cache)
    _, _, cache = layer.forward(x, state)
    x[:] = 0.0
    for s in state_arrays(kind, state):
        s[:] = 0.0
    got = layer.backward(dy, None, cache)
    np.testing.assert_array_equal(got[0], expected[0])
    for name in layer.params:
        np.testing.assert_array_equal(got[2][name], expected[2][name])


@pytest.mark.parametrize("dtype", [np.float64, np.dtype("float64"), "float64", np.float32,
                                   np.dtype("float32")])
def test_as_dtype_converts_all_but_an_array_of_the_dtype(dtype):
    """An array of the dtype comes back itself; a list, nested lists or an array of
    another precision come back as a new array of the dtype (a dtype given as a type,
    a dtype object or a name alike: numpy takes None for float64)."""
    x = np.arange(6.0).reshape((2, 3)) / 3.0
    own = x.astype(dtype)
    assert as_dtype(own, dtype) is own
    for given in (x.tolist(), x.astype(np.float16), [0.5, 1.5]):
        got = as_dtype(given, dtype)
        assert isinstance(got, np.ndarray) and got.dtype == dtype and got is not given
        np.testing.assert_array_equal(got, np.array(given, dtype=dtype))


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
@pytest.mark.parametrize("kind", ["dense", "gru", "lstm"])
def test_forward_without_copy_computes_the_same(kind, dtype):
    """The copying call converts a float64 x into the layer's dtype; copy=False, for an
    x already in it (the model's own fresh arrays), gives the same output, state and
    cache bit for bit, and its cache holds that x itself. Dense.backward takes dy as a
    list or in another precision as it takes dy in its dtype."""
    rng = np.random.default_rng(9)
    if kind == "dense":
        layer = Dense(5, 4, activation="tanh", rng=rng, dtype=dtype)
    else:
        layer = make_layer(kind, n_in=5, n_hidden=4, rng=rng, dtype=dtype)
    x64 = rng.normal(size=(B, layer.n_in))
    x = x64.astype(dtype)
    state = random_state(kind, layer, rng)
    for s in (None, state):
        copied = layer.forward(x64, s)
        shared = layer.forward(x, s, copy=False)
        arrays = [[y, *state_arrays(kind, new), *cache] for y, new, cache in (copied, shared)]
        assert len(arrays[0]) == len(arrays[1])
        for a, b in zip(*arrays):
            assert a.dtype == b.dtype == dtype
            np.testing.assert_array_equal(a, b)
        assert shared[2][0] is x and copied[2][0] is not x64
    if kind == "dense":
        dy = rng.normal(size=(B, layer.n_out))
        expected = layer.backward(dy.astype(dtype), None, shared[2])
        for given in (dy.tolist(), dy):
            got = layer.backward(given, None, shared[2])
            for a, b in [(got[0], expected[0])] + [(got[2][k], expected[2][k]) for k in got[2]]:
                assert a.dtype == dtype
                np.testing.assert_array_equal(a, b)
