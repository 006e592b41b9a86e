"""The closed loop (controller.py) on the twin, and ``step`` under arbitrary inputs.

These tests check safety, not tracking quality: every command is finite and inside the
servo limits whatever the inputs, and ``fault`` says exactly when an input was refused.
"""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from nlsoft_min import load_model
from nlsoft_min.controller import MAX_WEIGHT, Controller, ControllerConfig
from nlsoft_min.derivatives import MODES
from nlsoft_min.errors import InputError
from nlsoft_min.experiments import run_path
from nlsoft_min.model import N_OUTPUTS, W_SENSORS, model_from_dict, model_to_dict
from nlsoft_min.plant import PlantParams, SoftActuator

OFFSET_MM = np.array([0.0, 1.0, 1.0])  # the held reference: neutral point + this [mm]
GRU = load_model("weights/gru.json")


def start(seed=0):
    """The twin reset at its start pose, and that pose's settled (neutral) position [mm]."""
    plant = SoftActuator(seed=seed)
    obs = plant.reset()
    u0 = np.asarray(plant.params.u_start_rad, float)
    y0 = plant.static_position_mm(u0[None])[0]
    return plant, obs, u0, y0


PLANT, OBS0, U0, Y0 = start()


def limits(config):
    return np.asarray(config.u_min_rad), np.asarray(config.u_max_rad)


def check_command(u, config, where):
    lo, hi = limits(config)
    assert u.shape == (2,) and np.all(np.isfinite(u)), f"{where}: u={u}"
    assert np.all(u >= lo) and np.all(u <= hi), f"{where}: u={u} outside [{lo}, {hi}]"


def run(model, config, steps, reference=None, seed=0):
    plant, obs, u0, y0 = start(seed)
    ctl = Controller(model, config)
    ctl.reset(u0, y0)
    ref = np.tile(y0 + OFFSET_MM, (config.N, 1)) if reference is None else reference
    us = []
    for k in range(steps):
        u = ctl.step(obs.sensors, ref)
        check_command(u, config, f"step {k}")
        assert ctl.fault is None, f"step {k}: fault {ctl.fault!r} on valid inputs"
        assert np.all(np.isfinite(ctl.y_hat)), f"step {k}: y_hat={ctl.y_hat}"
        obs = plant.step(u)
        us.append(u)
    return ctl, np.array(us)


def test_gru_closed_loop_200_steps_on_the_twin():
    config = ControllerConfig()
    ctl, us = run(GRU, config, 200)
    assert ctl.fault_counts == {"sensors": 0, "reference": 0, "solver": 0}
    # It acts (tracking quality is not judged here: see docs/controller.md, "Status").
    assert np.max(np.abs(us - U0)) > 1e-3, "the controller never left the start pose"


@pytest.mark.parametrize("arch", ["fc", "gru", "lstm"])
@pytest.mark.parametrize("mode", MODES)
def test_every_derivative_mode_runs(arch, mode):
    config = ControllerConfig(mode=mode, Nc=2, N=6)  # Nc = 2: mixed second derivatives too
    ctl, _ = run(load_model(f"weights/{arch}.json"), config, 5)
    assert ctl.fault_counts["solver"] == 0


# ---------------------------------------------------------------- degenerate problems
def zero_model():
    """GRU with every weight and bias zero: h is constant, D = 0 and d2 = 0."""
    model = load_model("weights/gru.json")
    for layer in model.layers:
        for arr in layer.params.values():
            arr[...] = 0.0
    return model


DEGENERATE = [
    ("zero-weights", zero_model, {}),
    ("Q=0,Lam tiny", lambda: GRU, {"Q": (0.0, 0.0, 0.0), "Lam": (1e-12, 1e-12)}),
    ("zero-weights,Q=0,Lam=0", zero_model, {"Q": (0.0, 0.0, 0.0), "Lam": (0.0, 0.0)}),
    ("huge Q", lambda: GRU, {"Q": (1e8, 1e8, 1e8), "Lam": (1e-8, 1e-8)}),
]


@pytest.mark.parametrize("name,make,overrides", DEGENERATE, ids=[d[0] for d in DEGENERATE])
@pytest.mark.parametrize("mode", MODES)
def test_degenerate_problems_stay_finite_and_in_limits(name, make, overrides, mode):
    config = ControllerConfig(mode=mode, Nc=2, **overrides)
    run(make(), config, 20)


BAD_WEIGHTS = [  # Q or Lambda of Eq. (cost) that ControllerConfig refuses, with one line
    {"Q": (1.0, np.nan, 1.0)}, {"Q": (1.0, 1.0)}, {"Q": (-1.0, 1.0, 1.0)}, {"Q": "abc"},
    {"Q": ((1.0, 2.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))}, {"Q": 5.0}, {"Q": None},
    {"Lam": (1.0, np.inf)}, {"Lam": ((1.0, 0.0), (0.0, -1.0))}, {"Lam": (1.0, 1.0, 1.0)},
    {"Q": "123"}, {"Q": ("1", "1", "1")}, {"Q": (True, 1.0, 1.0)}, {"Q": {0: 1, 1: 1, 2: 1}},
    {"Q": ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), "100")}, {"Q": (10**400, 1.0, 1.0)},
    {"Q": ((1.0, 2.0, 0.0), (2.0, 1.0, 0.0), (0.0, 0.0, 1.0))},  # symmetric, indefinite
    {"Lam": ((1.0, 2.0), (2.0, 1.0))},
    {"Q": (1e13, 1.0, 1.0)}, {"Lam": ((1.0, 0.0), (0.0, 2e12))},  # beyond MAX_WEIGHT
]


BAD_COUNTS = [  # horizons, iterations, barrier strength and stencil step that are refused
    {"N": "abc"}, {"N": 2.5}, {"N": True}, {"N": None}, {"Nc": "1"}, {"iterations": 1.5},
    {"N1": float("inf")}, {"iterations": 0}, {"iterations": 101}, {"iterations": 10**9},
    {"N": 1001}, {"N": 10**6}, {"Nc": 11},  # N = 1e6 once asked numpy for 65 TiB
    {"s": None}, {"s": -1.0}, {"s": float("nan")},
    {"eps": "1e-3"}, {"eps": 0.0}, {"eps": float("inf")}, {"s": 1e13},
    {"eps": 1e-5}, {"eps": 1e-12}, {"eps": 1e-200},  # once taken: 10-22 mm in float32, NaN H
]


BAD_LIMITS = [  # servo limits, barrier width and centre, sensor range (once unchecked:
    # NaN commands, commands outside the limits, or step raising)
    {"u_min_rad": (np.nan, 0.0)}, {"u_max_rad": (np.inf, 1.0)}, {"u_min_rad": ("a", "b")},
    {"u_min_rad": ("-1", "-1")}, {"u_max_rad": (1.0,)}, {"r_rad": (-1.0, -1.0)},
    {"r_rad": (0.0, 0.0)}, {"r_rad": (np.nan, 1.0)}, {"r_rad": "ab"}, {"r_rad": (1.0,)},
    {"b_rad": ("x", "y")}, {"b_rad": (np.inf, 0.0)}, {"sensor_range": None},
    {"sensor_range": (0.0, 1.0, 2.0)}, {"sensor_range": ("0", "1")},
    {"sensor_range": (1.0, 0.0)}, {"sensor_range": (np.nan, 1.0)},
]
SETTINGS = BAD_WEIGHTS + BAD_COUNTS + BAD_LIMITS


@pytest.mark.parametrize("bad", SETTINGS, ids=[repr(b) for b in SETTINGS])
def test_bad_settings_are_refused_with_one_line(bad):
    (name, value), = bad.items()
    with pytest.raises(InputError) as e:
        ControllerConfig(**bad)
    assert str(e.value).startswith(f"{name} = {value!r}: need ") and "\n" not in str(e.value)


def test_limits_that_cross_or_leave_the_barrier_no_room_are_refused():
    with pytest.raises(InputError, match=r"^servo limits: need u_min_rad < u_max_rad, got "
                                         r"\(1.0, 0.0\) and \(0.0, 1.0\)$"):
        ControllerConfig(u_min_rad=(1.0, 0.0), u_max_rad=(0.0, 1.0))
    beside = r"leaves servo 0 no commands inside its limits -1.0 .. 1.0 rad, POLE_MARGIN clear"
    with pytest.raises(InputError, match=r"^barrier b_rad \+/- r_rad / 2 = -10.0 \+/- 0.5: "
                       + beside):
        ControllerConfig(u_min_rad=(-1.0, -1.0), u_max_rad=(1.0, 1.0), b_rad=(-10.0, 0.0),
                         r_rad=(1.0, 1.0))
    with pytest.raises(InputError, match=beside):  # overlaps the limits by less than margins
        ControllerConfig(u_min_rad=(-1.0, -1.0), u_max_rad=(1.0, 1.0), b_rad=(-5.999, 0.0),
                         r_rad=(10.0, 10.0))
    for name in ("u_min_rad", "r_rad", "b_rad"):  # float32 (the board) would overflow
        with pytest.raises(InputError, match=rf"^{name} = \(-1e\+39, 0.0\): need 2 finite "
                                             r"numbers within \+/-3.4e\+38$"):
            ControllerConfig(**{name: (-1e39, 0.0)})
    with pytest.raises(InputError, match=r"^u_min_rad = array\(\[\[-1.\], \[-1.\]\]\): "):
        ControllerConfig(u_min_rad=-np.ones((2, 1)))  # one line, though numpy's repr is two
    assert ControllerConfig(u_min_rad=np.array([-1, -1]), u_max_rad=[1, 1]).u_min_rad == \
        (-1.0, -1.0)  # any sequence of numbers, kept as floats


@pytest.mark.parametrize("mode", MODES)
def test_a_barrier_wider_than_the_limits_keeps_float32_commands_inside(mode):
    """With the barrier's poles beyond the servo limits, the limits bind; float32 rounds
    -100 deg to 8.8e-9 rad below it, and the controller once sent exactly that."""
    model = load_model("weights/fc.json", dtype=np.float32)
    config = ControllerConfig(r_rad=(10.0, 10.0), mode=mode)
    ctl = Controller(model, config)
    ctl.reset(config.u_min_rad, Y0)  # at the limit, which float32 rounds below it
    check_command(ctl.u_last.astype(float), config, "reset")
    high = np.tile(Y0 + np.array([0.0, 0.0, 30.0]), (config.N, 1))  # drives it up to u_max
    for k in range(40):
        sensors = OBS0.sensors if k % 3 else np.full(W_SENSORS, np.nan)  # holds, too
        check_command(ctl.step(sensors, high if k > 20 else np.tile(Y0, (config.N, 1))),
                      config, f"step {k}")
    with pytest.raises(InputError, match="too close together for the model's float precision"):
        Controller(model, ControllerConfig(u_min_rad=(0.1, 0.1), u_max_rad=(0.1 + 1e-9,) * 2))


def test_a_start_pose_outside_the_servo_limits_is_refused():
    """reset(u0) is the pose the plant is in: moved into the limits or the barrier
    without a word, the first command would jump away from it (a rig's start pose with the
    twin's limits; a barrier narrower than the limits)."""
    config = ControllerConfig()
    ctl = Controller(load_model("weights/gru.json"), config)
    for u0, servo, span in (([-5.0, -0.87], 0, "-1.74533 .. 0.872665"),
                            ([-1.22, 1.2], 1, "-1.74533 .. 0.872665"),
                            ([-1.7453303, -0.87], 0, "-1.74533 .. 0.872665")):  # 1e-6 beyond
        with pytest.raises(InputError, match=rf"reset: u0_rad \[.*\]: servo {servo} lies "
                                             rf"outside its commands {span} rad"):
            ctl.reset(u0, Y0)
    ctl.reset((config.u_min_rad[0], config.u_max_rad[1]), Y0)  # on the limits: taken
    check_command(ctl.u_last, config, "reset")
    narrow = Controller(load_model("weights/gru.json"), ControllerConfig(r_rad=(0.5, 0.5),
                                                                         b_rad=(0.0, 0.0)))
    with pytest.raises(InputError, match=r"servo 0 lies outside its commands -0\.25 \.\. 0\.25"):
        narrow.reset(PlantParams().u_start_rad, Y0)  # (-70, -50) deg: outside the poles
    f32 = Controller(load_model("weights/gru.json", dtype=np.float32), config)
    f32.reset(config.u_min_rad, Y0)  # rounded below the limit in float32: taken
    check_command(f32.u_last.astype(float), config, "reset")


def test_a_sensor_object_that_raises_is_a_sensor_fault():
    """Any exception out of reading the inputs (here RuntimeError from __float__, which
    once escaped step) is a fault: the last command is held."""
    class Broken:
        def __float__(self):
            raise RuntimeError("the ADC driver failed")

    ctl = Controller(GRU)
    ctl.reset(U0, Y0)
    ref = np.tile(Y0, (ctl.config.N, 1))
    u = ctl.step(OBS0.sensors, ref)
    held = ctl.step([Broken()] * W_SENSORS, ref)
    assert ctl.fault == "sensors" and np.array_equal(held, u)
    assert ctl.step(OBS0.sensors, [[Broken()] * N_OUTPUTS] * ctl.config.N) is not None
    assert ctl.fault == "reference"


def test_step_before_reset_is_refused():
    with pytest.raises(InputError, match="before reset"):
        Controller(GRU).step(OBS0.sensors, np.tile(Y0, (ControllerConfig().N, 1)))


def test_the_bounds_themselves_are_taken():
    c = ControllerConfig(N=1000, Nc=10, eps=1e-4, iterations=100)
    assert (c.N, c.Nc, c.eps, c.iterations) == (1000, 10, 1e-4, 100)


def test_whole_numbers_of_any_type_become_ints():
    c = ControllerConfig(N=np.int64(6), Nc=2.0, iterations=np.float64(3))
    assert (c.N, c.N2, c.Nc, c.iterations) == (6, 6, 2, 3)
    assert all(type(v) is int for v in (c.N, c.N2, c.Nc, c.iterations))


def test_weights_as_arrays_or_semidefinite_matrices_are_taken():
    for Q in (np.ones(3), np.eye(3), ((1.0, -0.5, 0.0), (-0.5, 1.0, 0.0), (0.0, 0.0, 0.0))):
        assert ControllerConfig(Q=Q).Q is Q
    with pytest.raises(InputError) as e:  # an array's repr spans lines; the error does not
        ControllerConfig(Q=np.diag([1.0, 2.0, -3.0]))
    assert "\n" not in str(e.value) and "[ 0., 0., -3.]" in str(e.value)


RX64_STEP_RAD = 5e-3  # the servo's resolution (0.29 deg): a smaller change is not a move


@pytest.mark.parametrize("name,dtype", [("fc", np.float32), ("gru", np.float64)])
def test_the_heaviest_weights_allowed_control_as_the_defaults(name, dtype):
    """Q, Lambda and s scaled up until Lambda is MAX_WEIGHT: J is 1e9 times larger, the
    steps nearly the same (only TIE_TOL's absolute part changes), in float32 too."""
    model = load_model(f"weights/{name}.json", dtype=dtype)
    base = ControllerConfig()
    c = MAX_WEIGHT / max(base.Lam)
    heavy = ControllerConfig(Q=tuple(c * q for q in base.Q), Lam=tuple(c * w for w in base.Lam),
                             s=c * base.s)
    runs = [run_path(model, "eight", 0, config=k, seconds=3.0) for k in (base, heavy)]
    assert all(r["faults"] == 0 and np.all(np.isfinite(r["u_rad"])) for r in runs)
    assert np.max(np.abs(runs[0]["u_rad"] - runs[1]["u_rad"])) < RX64_STEP_RAD
    assert np.ptp(runs[1]["u_rad"], axis=0).min() > 1.0  # it tracks: commands sweep a radian


def test_full_and_diagonal_weights_give_the_same_cost_terms():
    diagonal = Controller(GRU, ControllerConfig(Q=(0.5, 1.0, 2.0), Lam=(10.0, 20.0)))
    full = Controller(GRU, ControllerConfig(Q=np.diag([0.5, 1.0, 2.0]),
                                            Lam=((10.0, 0.0), (0.0, 20.0))))
    assert np.array_equal(diagonal.terms.Qbig, full.terms.Qbig)
    assert np.array_equal(diagonal.terms.Lbig, full.terms.Lbig)
    assert diagonal.terms.Qbig[0, 0] == 0.5 and diagonal.terms.Lbig[1, 1] == 20.0


def test_reset_refuses_non_finite_start():
    ctl = Controller(GRU)
    with pytest.raises(InputError):
        ctl.reset([np.nan, 0.0], Y0)
    with pytest.raises(InputError):
        ctl.reset(U0, [0.0, np.inf, 0.0])
    with pytest.raises(InputError) as e:  # once six lines, showing the converted array
        ctl.reset(U0, np.zeros(100))
    assert "\n" not in str(e.value) and str(e.value).endswith("and array([" + "0., " * 99 + "0.])")


def test_an_output_range_beyond_the_floats_is_refused():
    """y_offset + y_scale of 3e38 each overflow float32: the reference check's bound was
    inf, and an infinite reference passed it without a fault. A weights file is refused
    as it is read (in float64 too: the board reads it in float32); a model set up in
    memory, by the controller."""
    doc = model_to_dict(GRU)
    doc["normalisation"]["y_offset_mm"] = [3e38] * 3
    doc["normalisation"]["y_scale_mm"] = [3e38] * 3
    for dtype in (np.float64, np.float32):
        with pytest.raises(InputError, match=r"^huge: normalisation: y_offset_mm -/\+ "
                                             r"y_scale_mm of output 0 reaches beyond"):
            model_from_dict(doc, "huge", dtype=dtype)
    model = GRU.astype(np.float32)
    model.set_normalisation(model.x_offset, model.x_scale, [3e38] * 3, [3e38] * 3)
    with np.errstate(over="ignore"), pytest.raises(InputError, match="output range"):
        Controller(model)


@pytest.mark.parametrize("mode", ["stencil", "stencil-shared"])
def test_a_stencil_step_too_small_for_the_floats_is_a_solver_fault(mode):
    """Servo inputs scaled by 1e-30 (a weights file may hold scales down to 1.2e-38): in
    float32 the stencil's raw step h = eps * 1e-30 squares to 0, d2 is 0/0 and H NaN;
    the step used to hold the command without a fault."""
    model = GRU.astype(np.float32)
    x_scale = model.x_scale.copy()
    x_scale[:2] = 1e-30
    model.set_normalisation(model.x_offset, x_scale, model.y_offset, model.y_scale)
    ctl = Controller(model, ControllerConfig(mode=mode))
    ctl.reset(U0, Y0)
    start = ctl.u_last.copy()  # the start pose, moved inside the limits' margins
    with np.errstate(invalid="ignore", divide="ignore"):
        u = ctl.step(np.full(W_SENSORS, 0.5), np.tile(Y0 + 1.0, (ctl.config.N, 1)))
    assert ctl.fault == "solver" and ctl.fault_counts["solver"] == 1
    assert np.array_equal(u, start)


# ---------------------------------------------------------------- arbitrary inputs
CONFIG = ControllerConfig()  # the defaults (N = 12)
N = CONFIG.N
BAD_SENSORS = ("nan", "+inf", "-inf", "huge", "negative", "above", "short", "long", "empty",
               "text", "none")
BAD_REFERENCES = ("nan", "+inf", "outside", "huge", "short", "wide", "transposed", "flat",
                  "scalar", "text")


def sensors_of(kind, rng_vals):
    """A sensor input of the given kind; 'valid' is the twin's reading, jittered in [0, 1]."""
    good = np.clip(OBS0.sensors + 0.05 * rng_vals[:W_SENSORS], 0.0, 1.0)
    i = int(abs(rng_vals[0]) * 1e3) % W_SENSORS
    bad = good.copy()
    if kind == "valid":
        return good
    if kind in ("nan", "+inf", "-inf", "huge", "negative", "above"):
        bad[i] = {"nan": np.nan, "+inf": np.inf, "-inf": -np.inf, "huge": 1e300,
                  "negative": -0.5, "above": 2.0}[kind]
        return bad
    return {"short": good[:-1], "long": np.r_[good, 0.5], "empty": np.zeros(0),
            "text": "light lace", "none": [None] * W_SENSORS}[kind]


def reference_of(kind, rng_vals):
    """A reference (N, n) of the given kind; 'valid' is within +/- 3 mm of the neutral point."""
    good = Y0 + 3.0 * np.tanh(rng_vals[:N * N_OUTPUTS].reshape(N, N_OUTPUTS))
    if kind == "valid":
        return good
    bad = good.copy()
    if kind in ("nan", "+inf", "outside", "huge"):
        span = GRU.y_scale[1]
        bad[2, 1] = {"nan": np.nan, "+inf": np.inf, "outside": GRU.y_offset[1] + 1.5 * span,
                     "huge": 1e30}[kind]
        return bad
    return {"short": good[:-1], "wide": np.c_[good, good[:, :1]], "transposed": good.T,
            "flat": good.reshape(-1), "scalar": 5.0, "text": "eight"}[kind]


STEP_INPUTS = st.tuples(
    st.sampled_from(("valid",) * 3 + BAD_SENSORS),
    st.sampled_from(("valid",) * 3 + BAD_REFERENCES),
    st.lists(st.floats(-1.0, 1.0, allow_nan=False), min_size=N * N_OUTPUTS,
             max_size=N * N_OUTPUTS),
)


@settings(max_examples=60, deadline=None, derandomize=True)
@given(st.lists(STEP_INPUTS, min_size=1, max_size=12), st.sampled_from(MODES))
def test_step_is_safe_and_faults_exactly_on_bad_inputs(sequence, mode):
    config = ControllerConfig(mode=mode)
    ctl = Controller(GRU, config)
    ctl.reset(U0, Y0)
    u_prev = ctl.u_last.copy()
    for k, (s_kind, r_kind, vals) in enumerate(sequence):
        vals = np.asarray(vals)
        u = ctl.step(sensors_of(s_kind, vals), reference_of(r_kind, vals))
        where = f"step {k} sensors={s_kind} reference={r_kind} mode={mode}"
        check_command(u, config, where)
        expected = "sensors" if s_kind != "valid" else ("reference" if r_kind != "valid"
                                                        else None)
        assert ctl.fault == expected, f"{where}: fault {ctl.fault!r}, expected {expected!r}"
        if expected is not None:
            assert np.array_equal(u, u_prev), f"{where}: did not hold {u_prev}, sent {u}"
        assert np.all(np.isfinite(ctl.y_hat)) and np.all(np.isfinite(ctl.U)), where
        u_prev = u.copy()
