"""Closed-loop experiments on the twin (paper, "Results", "Microcontroller Considerations").

``track`` is the paper's path-following experiment: the controller sees only the
sensors; the RMSE is that of the motion-capture position against the reference.
``bench`` times the pieces of a control step as the paper did on its ESP32.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from nlsoft_min.controller import Controller, ControllerConfig
from nlsoft_min.derivatives import MODES, horizon_derivatives, stencil_jacobians
from nlsoft_min.errors import InputError
from nlsoft_min.plant import DT_S, PlantParams, SoftActuator
from nlsoft_min.predictor import control_selections, predict_horizon
from nlsoft_min.trajectories import RAMP_S, make

SETTLE_S = 1.0  # [s] at rest at the start pose before the neutral point is measured
NEUTRAL_SAMPLES = 30  # motion-capture samples averaged into the neutral point


def plant_params(overrides) -> PlantParams:
    """PlantParams with ``KEY=VALUE`` overrides (e.g. "load_g=50"); InputError if bad."""
    params = PlantParams()
    fields = {f.name for f in dataclasses.fields(PlantParams)}
    for item in overrides or ():
        key, sep, value = item.partition("=")
        if not sep or key not in fields:
            raise InputError(f"--plant {item!r}: expected KEY=VALUE with KEY one of "
                             f"{', '.join(sorted(fields))}")
        current = getattr(params, key)
        try:
            parsed = float(value) if not isinstance(current, int) else int(value)
        except ValueError:
            raise InputError(f"--plant {item!r}: {value!r} is not a number") from None
        if isinstance(current, np.ndarray) or not np.isfinite(parsed):
            raise InputError(f"--plant {item!r}: {key} cannot be set to {value!r} here")
        setattr(params, key, parsed)
    return params


def run_path(model, path_name: str, seed: int = 0, params: PlantParams | None = None,
             config: ControllerConfig | None = None, seconds: float | None = None) -> dict:
    """One closed-loop run; returns the trajectories and per-step timings."""
    params = params if params is not None else PlantParams()
    plant = SoftActuator(params, seed=seed)
    ctl = Controller(model, config)
    N = ctl.config.N
    obs = plant.reset()
    u_start = np.asarray(params.u_start_rad, float)
    recent = []
    for _ in range(int(round(SETTLE_S / DT_S))):
        obs = plant.step(u_start)
        recent.append(obs.position_mm)
    neutral = np.mean(recent[-NEUTRAL_SAMPLES:], axis=0)  # measured at the start
    ctl.reset(u_start, neutral)
    path = make(path_name, neutral, seconds)
    T = len(path.positions_mm) - 1
    y = np.zeros((T, 3))
    y_hat = np.zeros((T, 3))
    u = np.zeros((T, 2))
    step_s = np.zeros(T)
    faults = 0
    for k in range(T):
        t0 = time.perf_counter()
        u[k] = ctl.step(obs.sensors, path.window(k, N))
        step_s[k] = time.perf_counter() - t0
        faults += ctl.fault is not None
        obs = plant.step(u[k])
        y[k], y_hat[k] = obs.position_mm, ctl.y_hat
    return {"reference_mm": path.positions_mm[1:T + 1], "position_mm": y, "y_hat_mm": y_hat,
            "u_rad": u, "step_s": step_s, "faults": faults, "dt_s": path.dt_s}


def rmse_mm(run) -> float:
    """RMSE [mm] of the true position against the reference, after the ramp-in."""
    start = int(round(RAMP_S / run["dt_s"]))
    err = run["position_mm"][start:] - run["reference_mm"][start:]
    return float(np.sqrt(np.mean(np.sum(err * err, axis=1))))


def track(model, path_name: str, runs: int = 1, seed: int = 0, params=None, config=None,
          seconds=None, log=None) -> dict:
    """``runs`` closed-loop runs (seeds seed, seed+1, ...): the JSON of ``nlsoft-min track``."""
    config = config if config is not None else ControllerConfig()
    results, times, faults = [], [], 0
    u_lo, u_hi = np.asarray(config.u_min_rad), np.asarray(config.u_max_rad)
    for r in range(runs):
        run = run_path(model, path_name, seed + r, params, config, seconds)
        if not (np.all(np.isfinite(run["u_rad"])) and np.all(run["u_rad"] >= u_lo)
                and np.all(run["u_rad"] <= u_hi)):
            raise RuntimeError("controller emitted a NaN or out-of-limit command")
        results.append(rmse_mm(run))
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


def _median_ms(fn, repeats: int) -> float:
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
           "prediction_ms": _median_ms(
               lambda: predict_horizon(model, U, ctl.u_past, ctl.y_past, l, N, Nc), steps),
           "first_derivative_ms": _median_ms(first_stencil, steps),
           "first_derivative_backprop_ms": _median_ms(
               lambda: horizon_derivatives(model, X, Nc, "backprop", config.eps, S), steps),
           "both_shared_ms": _median_ms(
               lambda: horizon_derivatives(model, X, Nc, "stencil-shared", config.eps, S), steps),
           "first_and_second_ms": _median_ms(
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
    return _median_ms(lambda: ctl.step(l, ref), steps)
