"""Closed-loop experiments on the twin (paper, "Results", "Microcontroller Considerations").

``track`` is the paper's path-following experiment: the controller sees only the
sensors; the RMSE is that of the motion-capture position against the reference.
``table`` is the paper's Table 1 (every model on every path), ``robustness`` the same
path on a changed twin, ``disturb`` the paper's load and electromagnetic disturbance
experiment, and ``bench`` times the pieces of a control step as the paper did on its ESP32.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from nlsoft_min.controller import Controller, ControllerConfig
from nlsoft_min.derivatives import MODES, horizon_derivatives, stencil_jacobians
from nlsoft_min.errors import InputError
from nlsoft_min.plant import DT_S, PlantParams, SoftActuator, check_mass, check_param
from nlsoft_min.predictor import control_selections, predict_horizon
from nlsoft_min.trajectories import PATHS, RAMP_S, make

SETTLE_S = 1.0  # [s] at rest at the start pose before the neutral point is measured
NEUTRAL_SAMPLES = 30  # motion-capture samples averaged into the neutral point

# Paper, Table 1: RMSE [mm] mean and std over 10 runs on the rig, and the parameter counts.
PAPER_TABLE1 = {
    "fc": {"n_params": 243, "eight": (1.36, 0.21), "pringle": (1.93, 0.48), "line": (2.02, 1.24)},
    "gru": {"n_params": 435, "eight": (1.29, 0.28), "pringle": (1.56, 0.58), "line": (2.01, 1.19)},
    "lstm": {"n_params": 570, "eight": (1.42, 0.39), "pringle": (2.35, 0.23),
             "line": (2.56, 1.44)},
}

# The robustness variants of the twin (issue: RMSE at most twice the nominal).
ROBUSTNESS_VARIANTS = ("stiffness_scale=0.85", "stiffness_scale=1.15", "load_g=50",
                       "sensor_noise=0.02")  # 0.02 = twice PlantParams.sensor_noise

# The disturbance experiment (paper, Fig. disturbance): hold the Eight's centre, hang the
# load on, take it off, then switch the magnets' electromagnetic interference on and off.
DISTURB_PATH = "point"
DISTURB_S = 14.0  # [s] whole run
LOAD_G = 137.0  # the paper's 100 g of magnets on a 37 g crane
LOAD_WINDOW_S = (4.0, 8.0)  # [s] load on .. off
EM_WINDOW_S = (10.0, 12.0)  # [s] interference on .. off
EM_AMPLITUDE = 0.05  # PlantParams.em_disturbance during the EM window (fraction of full scale)
# Output weights Q of the disturbance experiment [1/mm^2]: the authors' FC script's
# Q = diag(1e-3, 1e3, 1e3) per m^2 against Lambda = I (docs/facts.md), y0 all but free. The
# load pushes y0 up and y2 down, where either servo moves them together: with Q = I the
# best constant command on the twin's true position leaves 0.79 of the y2 drop
# (benchmarks/disturb_bound.py), far from rejection_ratio 0.5.
DISTURB_Q = (1e-6, 1.0, 1.0)
# Input-rate weights Lambda of the disturbance experiment [1/rad^2], chosen for the GRU
# (the shipped default). The load lowers the mesh's resonance, and with 1000 the loaded
# loop rings (the GRU's y2 ripple 0.6-0.9 mm against 0.1 unloaded); 2000 is the lightest
# of 1000, 2000, 4000, 8000 that takes it to 0.16 mm. FC's still rings at 0.37
# (docs/results.md, "Disturbance").
DISTURB_LAM = (2000.0, 2000.0)
RIPPLE_SAMPLES = 15  # [samples] 125 ms, odd (centred): the moving mean of the load's ripple


def plant_params(overrides) -> PlantParams:
    """PlantParams with ``KEY=VALUE`` overrides (e.g. "load_g=50"); InputError if bad."""
    params = PlantParams()
    fields = {f.name for f in dataclasses.fields(PlantParams)}
    scalars = sorted(k for k in fields if not isinstance(getattr(params, k), np.ndarray))
    for item in overrides or ():
        key, sep, value = item.partition("=")
        if not sep or key not in fields:
            raise InputError(f"--plant {item!r}: expected KEY=VALUE with KEY one of "
                             f"{', '.join(scalars)}")  # the servo limits are not settable
        current = getattr(params, key)
        try:
            parsed = float(value) if not isinstance(current, int) else int(value)
        except ValueError:
            kind = "a whole number" if isinstance(current, int) else "a number"
            raise InputError(f"--plant {item!r}: {value!r} is not {kind}") from None
        if isinstance(current, np.ndarray) or not np.isfinite(parsed):
            raise InputError(f"--plant {item!r}: {key} cannot be set to {value!r} here")
        check_param(f"--plant {item!r}", key, parsed)
        setattr(params, key, parsed)
    return params


def settle(plant, u_start_rad):
    """Reset the twin and hold it at the start pose for SETTLE_S; returns the last
    observation and the neutral point (3,) [mm], the mean of the last NEUTRAL_SAMPLES
    motion-capture positions: where every closed-loop run starts."""
    plant.reset()
    recent = []
    for _ in range(int(round(SETTLE_S / DT_S))):
        obs = plant.step(u_start_rad)
        recent.append(obs.position_mm)
    return obs, np.mean(recent[-NEUTRAL_SAMPLES:], axis=0)


def run_path(model, path_name: str, seed: int = 0, params: PlantParams | None = None,
             config: ControllerConfig | None = None, seconds: float | None = None,
             events=(), replay_u=None) -> dict:
    """One closed-loop run; returns the trajectories and per-step timings.

    path_name: a name or CSV file for ``trajectories.make``, or a callable that builds the
    Path from the measured neutral point [mm]. events: (t_s, KEY, value) changes of the
    twin's parameters at time t_s (a load hung on, interference switched on); the
    caller's params are not changed. replay_u (T, 2):
    apply these commands open loop; no controller runs, so y_hat_mm and step_s are NaN.
    The controller was reset to (u0_rad, y0_mm), both returned. Row k of the result:
    u_rad and sensors are those
    of sample k (the command computed from those sensors); position_mm, y_hat_mm and
    reference_mm are those of sample k+1, the sample that command acts on.
    """
    params = dataclasses.replace(params if params is not None else PlantParams())
    plant = SoftActuator(params, seed=seed)
    ctl = Controller(model, config)
    N = ctl.config.N
    u_start = np.asarray(params.u_start_rad, float)
    obs, neutral = settle(plant, u_start)
    ctl.reset(u_start, neutral)
    path = path_name(neutral) if callable(path_name) else make(path_name, neutral, seconds)
    check_within_workspace(model, path.positions_mm, f"path {path.name!r}")
    T = len(path.positions_mm) - 1
    at_step = {}
    for t_s, key, value in events:
        at_step.setdefault(int(round(t_s / DT_S)), []).append((key, value))
    y = np.zeros((T, 3))
    y_hat = np.zeros((T, 3))
    u = np.zeros((T, 2))
    sensors = np.zeros((T, len(obs.sensors)))
    step_s = np.zeros(T)
    faults = 0
    if replay_u is not None:
        y_hat[:], step_s[:] = np.nan, np.nan
    for k in range(T):
        for key, value in at_step.get(k, ()):
            setattr(params, key, value)  # step() reads the parameters afresh
        if replay_u is None:
            t0 = time.perf_counter()
            u[k] = ctl.step(obs.sensors, path.window(k, N))
            step_s[k] = time.perf_counter() - t0
            faults += ctl.fault is not None
            y_hat[k] = ctl.y_hat  # the estimate of y_{k+1}
        else:
            u[k] = replay_u[k]
        sensors[k] = obs.sensors
        obs = plant.step(u[k])
        y[k] = obs.position_mm
    return {"reference_mm": path.positions_mm[1:T + 1], "position_mm": y, "y_hat_mm": y_hat,
            "u_rad": u, "sensors": sensors, "step_s": step_s, "faults": faults,
            "dt_s": path.dt_s, "u0_rad": u_start, "y0_mm": neutral, "path": path.name}


def check_within_workspace(model, y_mm, what, first=1, hint="") -> None:
    """InputError if a point of y_mm (T, 3) [mm], sample ``first`` on, leaves the model's
    output range y_offset +/- y_scale: the controller refuses such a reference (it holds
    the last command), so a run would measure nothing (a path far out overflowed its RMSE
    to inf). Sample 0 of a path is its start, never a reference (Path.window)."""
    lo, hi = model.y_offset - model.y_scale, model.y_offset + model.y_scale  # (3,) [mm]
    y = np.asarray(y_mm, float)[first:]
    out = np.flatnonzero(np.any((y < lo) | (y > hi), axis=1))
    if out.size:
        def mm(v):
            return "(" + ", ".join(f"{x:.4g}" for x in v) + ")"
        raise InputError(f"{what} leaves the model's workspace at sample {first + out[0]}, "
                         f"{mm(y[out[0]])} mm (range {mm(lo)} .. {mm(hi)} mm): the controller "
                         f"would refuse it{hint}")


def check_scored(T: int, dt_s: float, path_name=None) -> None:
    """InputError unless a run of T samples outlasts the ramp-in that ``rmse_mm`` skips."""
    if T <= int(round(RAMP_S / dt_s)):
        on = "" if path_name is None else f"path {path_name!r}: "
        raise InputError(f"{on}a run of {T} samples ({T * dt_s:.3g} s) ends before the "
                         f"{RAMP_S:g} s ramp, after which the RMSE is scored: make it longer "
                         "(--seconds, or a longer path file)")


def rmse_mm(run) -> float:
    """RMSE [mm] of the true position against the reference, after the ramp-in."""
    check_scored(len(run["position_mm"]), run["dt_s"], run.get("path"))
    start = int(round(RAMP_S / run["dt_s"]))
    err = run["position_mm"][start:] - run["reference_mm"][start:]
    return float(np.sqrt(np.mean(np.sum(err * err, axis=1))))


def track(model, path_name: str, runs: int = 1, seed: int = 0, params=None, config=None,
          seconds=None, log=None) -> dict:
    """``runs`` closed-loop runs (seeds seed, seed+1, ...): the JSON of ``nlsoft-min track``."""
    config = config if config is not None else ControllerConfig()
    results, times, faults = [], [], 0
    for r in range(runs):
        run = run_path(model, path_name, seed + r, params, config, seconds)
        results.append(rmse_mm(run))  # first: it refuses a run too short to score
        _check_commands(run, config)
        times.append(run["step_s"])
        faults += run["faults"]
        if log:
            log(f"track {path_name} run {r + 1}/{runs}: RMSE {results[-1]:.3f} mm")
    step_ms = 1e3 * np.concatenate(times)
    return {"path": path_name, "runs": runs,
            "rmse_mm": {"mean": float(np.mean(results)), "std": float(np.std(results)),
                        "runs": results},
            "step_ms": {"median": float(np.median(step_ms)),
                        "p99": float(np.percentile(step_ms, 99))},
            "faults": int(faults)}


def table(models: dict, runs: int = 10, seed: int = 0, config=None, seconds=None,
          log=None) -> dict:
    """The paper's Table 1 on the twin: RMSE mean and std over ``runs`` runs per model and path.

    models: {name: RecursiveModel}. Returns {"rows": [{"model", "n_params", "eight":
    {"mean", "std", "runs"}, "pringle": ..., "line": ...}], "paper": PAPER_TABLE1, ...}.
    """
    rows = []
    for name, model in models.items():
        row = {"model": name, "n_params": model.n_params}
        for path in PATHS:
            result = track(model, path, runs, seed, None, config, seconds, log)
            row[path] = result["rmse_mm"]
            row[path]["step_ms_median"] = result["step_ms"]["median"]
            row[path]["faults"] = result["faults"]
        rows.append(row)
    return {"rows": rows, "runs": runs, "seed": seed, "paper": PAPER_TABLE1}


def robustness(model, path_name: str = "eight", runs: int = 3, seed: int = 0, config=None,
               seconds=None, variants=ROBUSTNESS_VARIANTS, log=None) -> dict:
    """RMSE on the nominal twin and on each changed twin (``KEY=VALUE``), with the ratio."""
    nominal = track(model, path_name, runs, seed, None, config, seconds, log)
    out = {"path": path_name, "runs": runs, "nominal": nominal["rmse_mm"], "variants": []}
    for item in variants:
        result = track(model, path_name, runs, seed, plant_params([item]), config, seconds, log)
        out["variants"].append({"plant": item, "rmse_mm": result["rmse_mm"],
                                "ratio": result["rmse_mm"]["mean"] / nominal["rmse_mm"]["mean"],
                                "faults": result["faults"]})
    return out


def _window(run, window_s):
    """Sample indices of the time window (a, b) [s] of a run."""
    a, b = (int(round(t / run["dt_s"])) for t in window_s)
    return slice(a, min(b, len(run["u_rad"])))


def disturb(model, seed: int = 0, config=None, load_g: float = LOAD_G, params=None,
            path=DISTURB_PATH) -> dict:
    """The paper's disturbance experiment on the twin, with its open-loop comparison.

    While holding a point (the default ``path``) or tracking a path (a name of
    trajectories.PATHS, or a CSV file at least DISTURB_S long, of which the first DISTURB_S
    are run), DISTURB_S long, three runs from the same seed (so
    the same noise): the controller undisturbed; the
    controller with the load hung on over LOAD_WINDOW_S and the EM interference over
    EM_WINDOW_S; and the undisturbed run's commands replayed open loop on the disturbed
    twin. A deviation is the mean |y2 - y2 undisturbed| [mm] over a window;
    rejection_ratio = closed-loop / open-loop deviation over the load window. The
    default config is ControllerConfig(Q=DISTURB_Q, Lam=DISTURB_LAM).
    """
    check_mass("load_g", load_g)
    if str(path).lower().endswith(".csv"):  # a file shorter than the run would hold its end
        own_s = (len(make(path, np.zeros(3)).positions_mm) - 1) * DT_S
        if own_s < DISTURB_S:
            raise InputError(f"--path {path}: {own_s:.3g} s long; the disturbance experiment "
                             f"runs {DISTURB_S:g} s (load {LOAD_WINDOW_S[0]:g}-"
                             f"{LOAD_WINDOW_S[1]:g} s, EM {EM_WINDOW_S[0]:g}-{EM_WINDOW_S[1]:g} "
                             "s): give a path at least that long (its first "
                             f"{DISTURB_S:g} s are run)")
    config = config if config is not None else ControllerConfig(Q=DISTURB_Q, Lam=DISTURB_LAM)
    events = [(LOAD_WINDOW_S[0], "load_g", load_g), (LOAD_WINDOW_S[1], "load_g", 0.0),
              (EM_WINDOW_S[0], "em_disturbance", EM_AMPLITUDE),
              (EM_WINDOW_S[1], "em_disturbance", 0.0)]
    base = run_path(model, path, seed, params, config, DISTURB_S)
    closed = run_path(model, path, seed, params, config, DISTURB_S, events)
    open_ = run_path(model, path, seed, params, config, DISTURB_S, events,
                     replay_u=base["u_rad"])
    for run in (base, closed, open_):
        _check_commands(run, config)

    def deviation(run, window_s):
        w = _window(run, window_s)
        return float(np.mean(np.abs(run["position_mm"][w, 2] - base["position_mm"][w, 2])))

    def change(run, key):  # signed mean change of y2 (or its estimate) over the load
        return float(np.mean(run[key][load, 2] - base[key][load, 2]))

    def ripple_part(run):  # (L,) y2 about its RIPPLE_SAMPLES moving mean over the load [mm]
        y2 = run["position_mm"][load, 2]
        mean = np.convolve(y2, np.full(RIPPLE_SAMPLES, 1.0 / RIPPLE_SAMPLES), "valid")
        return y2[RIPPLE_SAMPLES // 2:][:len(mean)] - mean

    def peak_hz(ripple):  # the strongest frequency of a ripple
        return float(np.fft.rfftfreq(len(ripple), DT_S)[np.argmax(np.abs(np.fft.rfft(ripple)))])

    load, em = _window(base, LOAD_WINDOW_S), _window(base, EM_WINDOW_S)
    closed_mm, open_mm = deviation(closed, LOAD_WINDOW_S), deviation(open_, LOAD_WINDOW_S)
    ripples = {"closed": ripple_part(closed), "open": ripple_part(open_),
               "undisturbed": ripple_part(base)}
    return {
        "path": str(path), "load_g": load_g, "seed": seed,
        "Q": np.asarray(config.Q, dtype=float).tolist(),
        "Lam": np.asarray(config.Lam, dtype=float).tolist(),
        "load_window_s": list(LOAD_WINDOW_S), "em_window_s": list(EM_WINDOW_S),
        "em_amplitude": EM_AMPLITUDE,
        "y2_deviation_mm": {"closed": closed_mm, "open": open_mm},
        "rejection_ratio": closed_mm / open_mm if open_mm > 0 else None,  # None: no load
        # what the closed loop's estimate made of the load: y_hat2 against y2
        "y2_change_mm": {"closed": change(closed, "position_mm"),
                         "open": change(open_, "position_mm"),
                         "estimate": change(closed, "y_hat_mm")},
        "undisturbed_rmse_mm": rmse_mm(base),  # how well it holds or tracks without them
        "y2_ripple_mm": dict({k: float(np.std(r)) for k, r in ripples.items()},
                             closed_peak_hz=peak_hz(ripples["closed"])),
        "y2_deviation_em_mm": {"closed": deviation(closed, EM_WINDOW_S),
                               "open": deviation(open_, EM_WINDOW_S)},
        "u0_change_rad": float(np.mean(closed["u_rad"][load, 0] - base["u_rad"][load, 0])),
        "sensor_change": {"load": float(np.mean(np.abs(closed["sensors"][load]
                                                       - base["sensors"][load]))),
                          "em": float(np.mean(np.abs(closed["sensors"][em]
                                                     - base["sensors"][em])))},
        "faults": int(closed["faults"]),
        "runs": {"undisturbed": base, "closed": closed, "open": open_},
    }


def _check_commands(run, config) -> None:
    """Raise if a run holds a NaN or a command outside the controller's limits."""
    u = run["u_rad"]
    if not (np.all(np.isfinite(u)) and np.all(u >= np.asarray(config.u_min_rad))
            and np.all(u <= np.asarray(config.u_max_rad))):
        raise RuntimeError("controller emitted a NaN or out-of-limit command")


def median_ms(fn, repeats: int) -> float:
    """Median wall time of ``fn()`` over ``repeats`` calls [ms]."""
    times = np.zeros(repeats)
    for i in range(repeats):
        t0 = time.perf_counter()
        fn()
        times[i] = time.perf_counter() - t0
    return float(1e3 * np.median(times))


def bench(model, N: int = 3, steps: int = 5000, seed: int = 0, sweep=range(1, 11),
          sweep_steps: int = 500, log=None) -> dict:
    """The paper's "Microcontroller Considerations" timings, measured on this host [ms].

    Medians over ``steps`` calls, at the twin's start pose: the N-step prediction; the
    paper's first derivative (Eq. first_derivative1 stencil, then Eq. first_derivative);
    the same from the backward pass; first and second derivative from one shared set of
    evaluations along the summed directions; the paper's first plus second derivative
    (the "stencil" mode); and the full control step in every derivative mode, then
    against N in ``sweep`` (``sweep_steps`` calls each).
    """
    params = PlantParams()
    obs = SoftActuator(params, seed=seed).reset()
    l, y0, u0 = obs.sensors, obs.position_mm, params.u_start_rad
    config = ControllerConfig(N=N)
    ctl = Controller(model, config)
    ctl.reset(u0, y0)
    U, Nc = ctl.U[None, :], config.Nc
    _, X = predict_horizon(model, U, ctl.u_past, ctl.y_past, l, N, Nc)
    S = control_selections(model, N, Nc)

    def first_stencil():
        return [np.dot(t, S[j]) for j, t in enumerate(stencil_jacobians(model, X, config.eps))]

    out = {"model": model.architecture, "n_params": model.n_params, "N": N, "steps": steps,
           "prediction_ms": median_ms(
               lambda: predict_horizon(model, U, ctl.u_past, ctl.y_past, l, N, Nc), steps),
           "first_derivative_ms": median_ms(first_stencil, steps),
           "first_derivative_backprop_ms": median_ms(
               lambda: horizon_derivatives(model, X, Nc, "backprop", config.eps, S), steps),
           "both_shared_ms": median_ms(
               lambda: horizon_derivatives(model, X, Nc, "stencil-shared", config.eps, S), steps),
           "first_and_second_ms": median_ms(
               lambda: horizon_derivatives(model, X, Nc, "stencil", config.eps, S), steps),
           "step_ms": {}, "step_ms_vs_N": {}}
    for mode in MODES:
        out["step_ms"][mode] = _step_ms(model, N, mode, l, y0, u0, steps)
        out["step_ms_vs_N"][mode] = {str(n): _step_ms(model, n, mode, l, y0, u0, sweep_steps)
                                     for n in sweep}
        if log:
            log(f"bench {model.architecture} N={N} {mode}: step {out['step_ms'][mode]:.3f} ms")
    return out


def _step_ms(model, N, mode, l, y0, u0, steps) -> float:
    """Median time of the full control step holding y0, for horizon N and ``mode``."""
    ctl = Controller(model, ControllerConfig(N=N, mode=mode))
    ctl.reset(u0, y0)
    ref = np.tile(y0, (N, 1))
    return median_ms(lambda: ctl.step(l, ref), steps)
