"""``nlsoft-min footprint``: sizes, heap, counted array work and times (paper,
"Microcontroller Considerations").

One short run of the command (REPORT_ARGS, every model and mode, under MicroPython and
CPython) is shared by the tests that read its JSON; the counting itself is checked
against multiply-adds worked out by hand from the layer sizes.
"""

import contextlib
import io
import json
import math
import shutil
import sys
import types
from pathlib import Path

import numpy as np
import pytest
from helpers import ONE_AT_A_TIME

from nlsoft_min import cli, controller, footprint, golden, model
from nlsoft_min.derivatives import MODES
from nlsoft_min.errors import InputError
from nlsoft_min.model import ARCHITECTURES, FLASH_LIMIT_BYTES, M_INPUTS, N_OUTPUTS, W_SENSORS
from nlsoft_min.predictor import predict_horizon

ROOT = Path(__file__).resolve().parent.parent
MODELS = ("fc", "gru", "lstm")
REPORT_ARGS = ["--steps", "1", "--warmup", "1", "--host-steps", "2", "--jobs", "2"]
SEED = 0


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    """(JSON report, printed table) of one short ``nlsoft-min footprint`` run."""
    out = tmp_path_factory.mktemp("footprint") / "footprint.json"
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        status = cli.main(["footprint", *REPORT_ARGS, "--json", str(out)])
    assert status == 0
    return json.loads(out.read_text()), printed.getvalue()


def layer_macs_per_row(name):
    """Multiply-adds of one call of h on one input row, from ARCHITECTURES: a Dense layer
    n_in * units; a GRU 3H n_in and an LSTM 4H n_in (the input products only: a call
    from rest has h = 0 and skips W_hh h)."""
    spec = ARCHITECTURES[name]
    n_in = spec["n_d"] * M_INPUTS + spec["d_d"] * N_OUTPUTS + W_SENSORS
    total = 0
    gates = {"dense": None, "gru": 3, "lstm": 4}
    for kind, units, _ in spec["layers"]:
        total += n_in * units if gates[kind] is None else gates[kind] * units * n_in
        n_in = units
    return total


def test_layer_macs_by_hand():
    assert layer_macs_per_row("fc") == 26 * 8 + 8 * 3
    assert layer_macs_per_row("gru") == 3 * 5 * 21 + 5 * 5 + 5 * 3
    assert layer_macs_per_row("lstm") == 4 * 5 * 18 + 5 * 5 + 5 * 3


@pytest.mark.parametrize("name", MODELS)
@pytest.mark.parametrize("B", [1, 5])
def test_counted_macs_of_predict_horizon_equal_the_hand_count(name, B):
    rng = np.random.default_rng(SEED)
    N, Nc = 12, 1
    U = rng.uniform(-1.0, 0.5, (B, Nc * M_INPUTS))
    with footprint.instrumented() as tally:
        m = model.load_model(ROOT / "weights" / f"{name}.json")
        u_past = np.zeros((max(m.n_d - 1, 1), M_INPUTS)) - 0.5
        y_past = np.zeros((m.d_d, N_OUTPUTS)) + m.y_offset
        l = np.full(W_SENSORS, 0.5)
        before = dict(tally.counts)
        Y, _ = predict_horizon(m, U, u_past, y_past, l, N, Nc)
        counts = tally.since(before)
    n_layers = len(ARCHITECTURES[name]["layers"])
    assert not m.carry_state  # every call from rest: one np.dot per layer, W_hh h skipped
    assert counts["dot_calls"] == N * n_layers
    assert counts["dot_macs"] == N * B * layer_macs_per_row(name)
    plain, _ = predict_horizon(model.load_model(ROOT / "weights" / f"{name}.json"), U,
                               u_past, y_past, l, N, Nc)
    max_diff = float(np.max(np.abs(np.asarray(Y) - plain)))
    assert max_diff == 0.0, f"counting changed the prediction: max_diff {max_diff}"


def test_counting_rules_on_small_arrays():
    module = types.SimpleNamespace(np=np)
    with footprint.instrumented([module]) as tally:
        a = module.np.zeros((4, 3))  # 1 new array
        b = module.np.ones((3, 2))  # 1 new array
        c = module.np.dot(a, b)  # 4*3*2 MACs, 1 new array
        a += 1.0  # in place: elementwise, no array
        d = a[:, :2]  # a view
        a[0] = module.np.ones(3)  # a write through a view, 3 elements; 1 new array
        s = float(c[1, 1])  # one float read out
    k = tally.counts
    assert (k["dot_calls"], k["dot_macs"]) == (1, 24)
    assert (k["elementwise_calls"], k["elementwise_elements"]) == (1, 12)
    assert (k["new_arrays"], k["views"], k["scalars"]) == (4, 2, 1)
    assert (k["index_calls"], k["index_elements"]) == (3, 3)
    data = {(4, 3): 12, (3, 2): 6, (4, 2): 8, (3,): 3}  # elements of the new arrays
    blocks = sum(math.ceil(4 * size / 16) for size in data.values())
    assert k["ulab_bytes"] == 48 * (4 + 2) + 16 * blocks + 16
    assert k["ulab_dot_bytes"] == 48 + 16 * math.ceil(4 * 8 / 16)  # c, (4, 2), counted at float32
    assert tally.by_function == {"test_footprint.test_counting_rules_on_small_arrays":
                                 k["ulab_bytes"]}  # every byte, views written through too
    assert d.shape == (4, 2) and s == 0.0 and isinstance(c, np.ndarray)
    assert module.np is np  # restored


def test_ulab_bytes_are_booked_to_the_function_that_made_them():
    module = types.SimpleNamespace(np=np)

    def make(size):
        return module.np.zeros(size)

    def where(code):  # "module.function", as footprint names it
        return f"test_footprint.{getattr(code, 'co_qualname', code.co_name)}"

    here = sys._getframe().f_code
    with footprint.instrumented([module]) as tally:
        make(4)  # 16 data bytes: one 16-byte block
        make(8)  # two blocks
        module.np.ones(3)  # 12 bytes: one block, made here
        module.np.ones(2).max()  # one block and a float, made here (max runs in numpy's code)
        [module.np.ones(1) for _ in range(2)]  # two arrays of one block, made here
    assert tally.by_function == {where(make.__code__): 2 * 48 + 16 * 3,
                                 where(here): 4 * (48 + 16) + 16}
    assert sum(tally.by_function.values()) == tally.counts["ulab_bytes"]


def test_weights_are_four_bytes_per_parameter_and_fit_flash():
    for name, r in footprint.weights_report().items():
        assert r["n_params"] == model.load_model(ROOT / "weights" / f"{name}.json").n_params
        assert r["flash_bytes"] == 4 * r["n_params"] <= FLASH_LIMIT_BYTES == 2300
        assert r["json_file_bytes"] == (ROOT / "weights" / f"{name}.json").stat().st_size
    assert [r["n_params"] for r in footprint.weights_report().values()] == [243, 468, 548]


@ONE_AT_A_TIME  # the report's run: one interpreter per core, once
def test_report_has_every_model_and_mode_with_numbers(report):
    doc, printed = report
    assert set(doc["models"]) == set(MODELS)
    for name in MODELS:
        assert set(doc["models"][name]) == set(MODES)
        for mode, r in doc["models"][name].items():
            for key, value in r.items():
                if key not in ("counts", "ulab_bytes_by_function"):
                    assert value > 0 and math.isfinite(value), (name, mode, key, value)
            assert all(v > 0 for v in r["counts"].values()), (name, mode, r["counts"])
            by_function = r["ulab_bytes_by_function"]  # a median step's estimate, split up
            assert min(by_function.values()) > 0, (name, mode, by_function)
            assert sum(by_function.values()) == r["ulab_heap_per_step_estimate_bytes"]
            assert f"{name:6}{mode:16}" in printed
    assert doc["command"] == "nlsoft-min footprint " + " ".join(REPORT_ARGS)
    assert "ESP32" in doc["not_measured"][0] and "ulab" in doc["not_measured"][1]


@ONE_AT_A_TIME  # the report's run: one interpreter per core, once
def test_mpy_is_smaller_than_the_source(report):
    mpy = report[0]["mpy"]
    sources = {p.stem for p in (ROOT / "micropython" / "nlsoft").glob("*.py")}
    assert set(mpy["modules"]) == sources
    assert mpy["total_mpy_bytes"] == sum(m["mpy_bytes"] for m in mpy["modules"].values())
    assert 0 < mpy["total_mpy_bytes"] < mpy["total_py_bytes"]
    assert all(0 < m["mpy_bytes"] < m["py_bytes"] for m in mpy["modules"].values())


@ONE_AT_A_TIME  # the report's run: one interpreter per core, once
def test_micropython_heap_per_step_measured(report):
    doc = report[0]
    assert doc["host"]["micropython_backend"] == "purenp"
    assert "MicroPython" in doc["host"]["micropython"]
    for name in MODELS:
        for mode, r in doc["models"][name].items():
            # purenp allocates Python lists and boxed floats: far above the 16 kB goal
            assert r["micropython_heap_per_step_bytes"] > footprint.HEAP_GOAL_BYTES
            assert 0 < r["micropython_controller_live_bytes"] < 100_000, (name, mode)
            c = r["counts"]
            least = 48 * (c["new_arrays"] + c["views"]) + 16 * c["scalars"]
            assert r["ulab_heap_per_step_estimate_bytes"] >= least


@ONE_AT_A_TIME  # the report's run: one interpreter per core, once
def test_port_counts_equal_nlsoft_min_counts(report):
    """The mirror contract, in numbers: the port makes the same array calls."""
    doc = report[0]
    s = doc["settings"]
    for name, mode in (("gru", "chain"), ("fc", "stencil")):
        episode = golden.read(golden.GOLDEN_DIR / f"{name}_{mode}.json")
        job = footprint.episode_job(episode, s["warmup_steps"] + s["steps"], s["warmup_steps"],
                                    s["steps"])
        host, host_by_function = footprint.count_steps(footprint.HOST_MODULES, controller,
                                                       model, job)
        port = doc["models"][name][mode]
        assert host["ulab_bytes"] == port["ulab_heap_per_step_estimate_bytes"]
        assert {k: v for k, v in host.items() if k != "ulab_bytes"} == port["counts"]
        assert host_by_function == port["ulab_bytes_by_function"]  # same functions, bytes


@ONE_AT_A_TIME  # the report's run: one interpreter per core, once
def test_stencil_costs_more_multiply_adds_than_backprop(report):
    for name, modes in report[0]["models"].items():
        assert (modes["stencil"]["counts"]["dot_macs"]
                > modes["backprop"]["counts"]["dot_macs"]), name


def test_missing_mpy_cross_is_one_line_naming_the_extra(monkeypatch):
    monkeypatch.setattr(shutil, "which", lambda name, path=None: None)  # not on PATH, nor
    # beside the interpreter (deploy.find_tool)
    with pytest.raises(InputError) as e:
        footprint.mpy_report()
    assert 'pip install -e ".[deploy]"' in str(e.value) and "\n" not in str(e.value)


def test_cli_defaults_are_the_module_defaults():
    args = cli.build_parser().parse_args(["footprint"])
    assert (args.steps, args.warmup, args.host_steps, args.jobs) == (
        footprint.STEPS, footprint.WARMUP, footprint.HOST_STEPS, 1)
    assert footprint.command() == "nlsoft-min footprint --steps 9 --warmup 2 --host-steps " \
                                  "100 --jobs 1"  # the command docs/esp32.md reports


@pytest.mark.parametrize("args", [["--steps", "0"], ["--warmup", "400"], ["--jobs", "0"]])
def test_bad_settings_are_one_line_and_exit_2(args, capsys):
    assert cli.main(["footprint", *args]) == 2
    err = capsys.readouterr().err
    assert err.startswith("nlsoft-min: error: --") and err.count("\n") == 1
