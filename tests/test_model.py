"""The child model h: sizes, normalisation, weights file round trip and validation."""

import json

import numpy as np
import pytest
from helpers import random_model

from nlsoft_min.errors import InputError
from nlsoft_min.model import (
    ARCHITECTURES,
    FLASH_LIMIT_BYTES,
    FLOAT32_MAX,
    FLOAT32_TINY,
    W_SENSORS,
    RecursiveModel,
    fit_normalisation,
    input_size,
    load_model,
    model_from_dict,
    model_to_dict,
    save_model,
)

EXPECTED = {"fc": (26, 243), "gru": (21, 468), "lstm": (18, 548)}  # (p, n_params)


def _model(arch, seed=3):
    return random_model(arch, np.random.default_rng(seed), seed)


@pytest.mark.parametrize("arch", list(ARCHITECTURES))
def test_sizes_fit_the_flash_budget(arch):
    model = RecursiveModel(arch)
    p, count = EXPECTED[arch]
    assert model.p == p == input_size(model.n_d, model.d_d)
    assert model.n_params == count
    assert model.flash_bytes == 4 * count <= FLASH_LIMIT_BYTES


def test_fc_matches_the_authors_released_model():
    # docs/facts.md: Dense(8, relu) -> Dense(3, tanh) on 26 inputs = 243 parameters.
    model = RecursiveModel("fc")
    assert [(layer.kind, layer.n_out) for layer in model.layers] == [("dense", 8), ("dense", 3)]
    assert [layer.activation for layer in model.layers] == ["relu", "tanh"]


@pytest.mark.parametrize("arch", list(ARCHITECTURES))
def test_predict_applies_normalisation(arch):
    model = _model(arch)
    x = np.random.default_rng(1).normal(size=(5, model.p))
    a = (x - model.x_offset) / model.x_scale
    for layer in model.layers:
        a = layer.forward(a)[0]
    expected = model.y_offset + model.y_scale * a
    y = model.predict(x)
    assert y.shape == (5, 3)
    assert np.max(np.abs(y - expected)) < 1e-12


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
@pytest.mark.parametrize("arch", list(ARCHITECTURES))
def test_only_the_callers_input_is_copied(arch, dtype):
    """normalise returns a new array in the model's dtype, from a list, a float64 array
    or one of its own dtype; forward_normalised copies the first layer's input unless
    copy=False, and each later layer caches the output of the layer before (no copy)."""
    model = _model(arch).astype(dtype)
    x = np.random.default_rng(2).normal(size=(4, model.p))
    own = x.astype(dtype)
    expected = (own - model.x_offset) / model.x_scale
    for given in (x.tolist(), x, own):
        x_n = model.normalise(given)
        assert x_n is not given and x_n.dtype == dtype
        np.testing.assert_array_equal(x_n, expected)
    for copy in (True, False):
        out, _, caches = model.forward_normalised(expected, None, copy)
        assert (caches[0][0] is expected) == (not copy)
        after_dense = [i for i in range(1, len(model.layers))
                       if model.layers[i - 1].kind == "dense"]
        assert after_dense  # every architecture has a Dense before its last layer
        for i in after_dense:  # a Dense cache is (x, a, y): y is what the next layer got
            assert caches[i][0] is caches[i - 1][2]
    np.testing.assert_array_equal(model.step(own)[0], model.y_offset + model.y_scale * out)


@pytest.mark.parametrize("arch", list(ARCHITECTURES))
def test_round_trip_is_exact_and_float32_close(arch, tmp_path):
    model = _model(arch)
    model.provenance = {"note": "test"}
    path = tmp_path / f"{arch}.json"
    save_model(model, path)
    again = load_model(path)
    x = np.random.default_rng(2).normal(size=(7, model.p))
    assert np.array_equal(model.predict(x), again.predict(x))
    assert again.provenance == {"note": "test"}
    single = load_model(path, dtype=np.float32)
    assert single.predict(x).dtype == np.float32
    max_diff = np.max(np.abs(single.predict(x) - model.predict(x)))
    assert max_diff < 1e-3, f"float32 max_diff {max_diff} mm"


def test_weights_file_records_what_a_reader_needs(tmp_path):
    doc = model_to_dict(_model("gru"))
    for key in ("format", "format_version", "architecture", "n_d", "d_d", "p",
                "normalisation", "layers", "n_params", "flash_bytes", "provenance"):
        assert key in doc
    assert doc["layers"][0]["gate_order"] == "r,z,n"
    assert set(doc["layers"][0]["params"]) == {"weight_ih", "weight_hh", "bias_ih", "bias_hh"}


def test_carry_state_changes_the_second_call():
    model = _model("gru")
    x = np.random.default_rng(4).normal(size=(2, model.p))
    y1, states = model.step(x)
    model.carry_state = True
    y2, _ = model.step(x, states)
    assert np.max(np.abs(y2 - y1)) > 1e-6
    model.carry_state = False
    y3, _ = model.step(x, states)  # the state is ignored when not carried
    assert np.array_equal(y3, y1)


def _edited(tmp_path, edit):
    doc = model_to_dict(_model("lstm"))
    edit(doc)
    path = tmp_path / "edited.json"
    path.write_text(json.dumps(doc))
    return path


BAD_EDITS = {
    "missing key": (lambda d: d.pop("normalisation"), "missing key 'normalisation'"),
    "wrong shape": (lambda d: d["layers"][1]["params"]["weight"].pop(), "shape"),
    "unknown layer": (lambda d: d["layers"][0].update(kind="conv"), "unknown or misplaced"),
    "unknown architecture": (lambda d: d.update(architecture="tcn"), "unknown architecture"),
    "other format": (lambda d: d.update(format="keras"), "not an nlsoft-min weights file"),
    "future version": (lambda d: d.update(format_version=9), "format_version 9"),
    "wrong n_params": (lambda d: d.update(n_params=570), "n_params says 570"),
    "string in array": (lambda d: d["layers"][2]["params"]["bias"].__setitem__(0, "x"),
                        "not an array of numbers"),
    "bad p": (lambda d: d.update(p=30), "p = 30"),
    "zero scale": (lambda d: d["normalisation"]["x_scale"].__setitem__(0, 0.0),
                   "scales must be positive"),
    # float32's range: 1e-320 is zero on the board, 1e308 inf (both gave NaN predictions)
    "subnormal scale": (lambda d: d["normalisation"]["x_scale"].__setitem__(0, 1e-320),
                        "normalisation.x_scale: scales must be positive (at least 1.18e-38"),
    "deep array": (lambda d: d["layers"][2]["params"]["bias"].__setitem__(0, [[[1.0]]]),
                   "layers[2].params.bias: not an array of numbers"),
    "huge weight": (lambda d: d["layers"][2]["params"]["weight"][0].__setitem__(0, 1e308),
                    "layers[2].params.weight: a value that is not finite or beyond +/-3.4e+38"),
    "huge offset": (lambda d: d["normalisation"]["x_offset"].__setitem__(0, 4e38),
                    "normalisation.x_offset: a value that is not finite or beyond"),
    "integer beyond float": (lambda d: d["layers"][2]["params"]["bias"].__setitem__(0, 10**400),
                             "layers[2].params.bias: not an array of numbers"),
    "null in array": (lambda d: d["layers"][2]["params"]["bias"].__setitem__(0, None),
                      "layers[2].params.bias: not an array of numbers"),
    "numeric text": (lambda d: d["layers"][2]["params"]["bias"].__setitem__(0, "1.0"),
                     "not an array of numbers"),
    "boolean weight": (lambda d: d["layers"][2]["params"]["bias"].__setitem__(0, True),
                       "not an array of numbers"),
    "carry_state text": (lambda d: d.update(carry_state="no"),
                         "'carry_state' must be true or false, got 'no'"),
}


def test_weights_at_float32s_limits_load():
    """The bounds are float32's own: its largest number and smallest normal scale pass."""
    doc = model_to_dict(_model("lstm"))
    doc["layers"][2]["params"]["weight"][0][0] = FLOAT32_MAX
    doc["normalisation"]["x_scale"][0] = FLOAT32_TINY
    model = model_from_dict(doc, "limits.json")
    assert model.layers[2].params["weight"][0, 0] == np.float32(FLOAT32_MAX)
    assert model.x_scale[0] == np.float32(FLOAT32_TINY)
    assert FLOAT32_MAX == float(np.finfo(np.float32).max)
    assert FLOAT32_TINY == float(np.finfo(np.float32).tiny)


def test_json_nested_too_deeply_is_one_line(tmp_path):
    path = tmp_path / "deep.json"
    path.write_text("[" * 100_000 + "]" * 100_000)
    with pytest.raises(InputError, match="JSON nested too deeply") as err:
        load_model(path)
    assert str(path) in str(err.value)


@pytest.mark.parametrize("case", list(BAD_EDITS))
def test_edited_weights_fail_with_a_clear_message(case, tmp_path):
    edit, fragment = BAD_EDITS[case]
    path = _edited(tmp_path, edit)
    with pytest.raises(InputError) as err:
        load_model(path)
    message = str(err.value)
    assert str(path) in message and fragment in message and "\n" not in message, message


def test_nan_truncated_missing_and_binary_files_are_rejected(tmp_path):
    good = tmp_path / "good.json"
    save_model(_model("fc"), good)
    text = good.read_text()
    cases = {
        "truncated.json": (text[: len(text) // 2], "not valid JSON"),
        "nan.json": (text.replace("[", "[NaN, ", 1).replace("NaN, ", "", 0), None),
        "list.json": ("[1, 2, 3]", "not an nlsoft-min weights file"),
        "csv.json": ("t,u0,u1\n0,1,2\n", "not valid JSON"),
    }
    for name, (content, fragment) in cases.items():
        path = tmp_path / name
        path.write_text(content)
        with pytest.raises(InputError) as err:
            load_model(path)
        assert str(path) in str(err.value)
        if fragment:
            assert fragment in str(err.value), str(err.value)
    doc = json.loads(text)
    doc["layers"][0]["params"]["bias"][3] = float("nan")
    nan_path = tmp_path / "nan2.json"
    nan_path.write_text(json.dumps(doc))  # Python writes the bare token NaN
    with pytest.raises(InputError, match="NaN is not JSON"):
        load_model(nan_path)
    with pytest.raises(InputError, match="cannot read"):
        load_model(tmp_path / "absent.json")
    binary = tmp_path / "binary.json"
    binary.write_bytes(b"\xff\xfe\x00\x81")
    with pytest.raises(InputError, match="not"):
        load_model(binary)


def test_unknown_model_name():
    with pytest.raises(InputError, match="unknown model 'rnn'"):
        RecursiveModel("rnn")


def test_a_constant_input_keeps_scale_one():
    """fit_normalisation maps each signal's data range to [-1, 1], except a constant one
    (a dead sensor channel): scaled by its range (once 1e-6), a change of 0.01 at run time
    became 1e4 to the network."""
    model = RecursiveModel("fc")
    rng = np.random.default_rng(5)
    X = rng.uniform(-1.0, 2.0, (50, model.p))  # (M, p)
    dead, noisy = model.p - W_SENSORS + 4, model.p - W_SENSORS + 5  # sensors l4, l5
    X[:, dead] = 0.3
    X[:, noisy] = 0.2 + rng.integers(-2, 3, 50) / 4096  # a loose ADC pin: counts of noise
    Y = rng.uniform(0.0, 10.0, (50, 3))
    fit_normalisation(model, X, Y)
    assert model.x_offset[dead] == 0.3 and model.x_scale[dead] == 1.0
    assert model.x_scale[noisy] == 1.0
    live = model.p - 1  # sensor l10: its half-range
    assert model.x_scale[live] == 0.5 * (X[:, live].max() - X[:, live].min())
