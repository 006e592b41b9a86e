"""How nlsoft-min's control step grows with N, Nc and the hidden units (issue 6, part 2).

Run from the repository root: ``python3 benchmarks/scaling.py --json OUT --plot PNG``
(needs matplotlib and threadpoolctl, benchmarks/requirements.txt). In one run, for every
derivative mode of nlsoft_min.derivatives.MODES:

    N      1 .. 20           Nc = 1, the shipped FC and GRU
    Nc     1 .. 5            N = 12, the shipped FC and GRU
    units  5 .. 64 (UNITS)   N = 12, Nc = 1, random models shaped like ARCHITECTURES'
                             fc = [Dense(H, relu), Dense(3, tanh)] and
                             gru = [GRU(H), Dense(H, relu), Dense(3, linear)],
                             with the shipped model's n_d, d_d and normalisation

Each point is the median wall time [ms] of ``STEPS`` control steps (``Controller.step``,
after ``WARMUP`` untimed ones) and, separately, of ``horizon_derivatives`` alone at the
last step's inputs: the part that differs between the modes. The controller runs against
its own model (no twin): the sensors of the twin at rest at the start pose, held, and the
references of the Eight from that pose, so every step takes a real Newton step. Fits:
time against N by a line (ms per horizon step), against Nc by a parabola, against units by
a line (ms per unit).
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

from nlsoft_min.cli import OneLineParser
from nlsoft_min.controller import Controller, ControllerConfig
from nlsoft_min.derivatives import MODES, horizon_derivatives
from nlsoft_min.layers import make_layer
from nlsoft_min.model import N_OUTPUTS, RecursiveModel, load_model
from nlsoft_min.plant import PlantParams, SoftActuator
from nlsoft_min.predictor import predict_horizon
from nlsoft_min.trajectories import make

MODELS = ("fc", "gru")
N_SWEEP = tuple(range(1, 21))
NC_SWEEP = tuple(range(1, 6))
UNITS = (5, 8, 12, 16, 24, 32, 48, 64)
N_FIXED = 12  # ControllerConfig's default, for the Nc and units sweeps
STEPS = 300  # timed control steps per point
WARMUP = 20  # untimed steps before them
SEED = 0  # the twin's seed and the random models' weights


def wide_model(name: str, units: int, shipped, seed: int = SEED) -> RecursiveModel:
    """A random model shaped like ARCHITECTURES[name] with ``units`` in its hidden layers
    (the shipped model's n_d, d_d and normalisation, PyTorch's default initialisation)."""
    model = RecursiveModel(name, shipped.n_d, shipped.d_d, seed=seed)
    rng = np.random.default_rng(seed)
    if name == "fc":
        kinds = [("dense", units, "relu"), ("dense", N_OUTPUTS, "tanh")]
    else:
        kinds = [("gru", units, None), ("dense", units, "relu"), ("dense", N_OUTPUTS, "linear")]
    layers, n_in = [], model.p
    for kind, n_out, activation in kinds:
        if kind == "dense":
            layers.append(make_layer(kind, n_in=n_in, n_out=n_out, activation=activation,
                                     rng=rng))
        else:
            layers.append(make_layer(kind, n_in=n_in, n_hidden=n_out, rng=rng))
        n_in = n_out
    model.layers = layers
    model.set_normalisation(shipped.x_offset, shipped.x_scale, shipped.y_offset,
                            shipped.y_scale)
    return model


def time_point(model, config: ControllerConfig, start, steps: int) -> dict:
    """Median ms of ``steps`` control steps and of the derivatives alone, at one setting.

    start: (sensors (w,), neutral point (3,) [mm], start pose (m,) [rad], the Eight).
    """
    l, y0, u0, path = start
    ctl = Controller(model, config)
    ctl.reset(u0, y0)
    step_s = np.zeros(steps)
    for k in range(WARMUP + steps):
        t0 = time.perf_counter()
        ctl.step(l, path.window(k, config.N))
        if k >= WARMUP:
            step_s[k - WARMUP] = time.perf_counter() - t0
        if ctl.fault is not None:
            raise RuntimeError(f"fault {ctl.fault!r} at step {k}: the timing would be a hold")
    _, X = predict_horizon(model, ctl.U[None, :], ctl.u_past, ctl.y_past, l, config.N,
                           config.Nc)
    deriv_s = np.zeros(steps)
    for i in range(steps):
        t0 = time.perf_counter()
        horizon_derivatives(model, X, config.Nc, config.mode, config.eps, ctl.S_list)
        deriv_s[i] = time.perf_counter() - t0
    return {"step_ms": float(1e3 * np.median(step_s)),
            "derivatives_ms": float(1e3 * np.median(deriv_s))}


def fit(x, y, degree: int) -> list:
    """Least-squares polynomial coefficients, highest power first."""
    return [float(c) for c in np.polyfit(np.asarray(x, float), np.asarray(y, float), degree)]


def sweep(steps: int, log) -> dict:
    """All three sweeps, every model and mode; with the fits."""
    params = PlantParams()
    obs = SoftActuator(params, seed=SEED).reset()
    u0 = np.asarray(params.u_start_rad, dtype=float)
    start = (obs.sensors, obs.position_mm, u0, make("eight", obs.position_mm))
    out = {"N": {}, "Nc": {}, "units": {}, "n_params": {}}
    for name in MODELS:
        shipped = load_model(Path("weights") / f"{name}.json")
        wide = {H: wide_model(name, H, shipped) for H in UNITS}
        out["n_params"][name] = {str(H): m.n_params for H, m in wide.items()}
        for mode in MODES:
            points = {
                "N": {N: time_point(shipped, ControllerConfig(N=N, mode=mode), start, steps)
                      for N in N_SWEEP},
                "Nc": {Nc: time_point(shipped, ControllerConfig(Nc=Nc, mode=mode), start,
                                      steps) for Nc in NC_SWEEP},
                "units": {H: time_point(m, ControllerConfig(N=N_FIXED, mode=mode), start,
                                        steps) for H, m in wide.items()},
            }
            for axis, degree in (("N", 1), ("Nc", 2), ("units", 1)):
                xs = list(points[axis])
                out[axis].setdefault(name, {})[mode] = {
                    "x": xs,
                    "step_ms": [points[axis][x]["step_ms"] for x in xs],
                    "derivatives_ms": [points[axis][x]["derivatives_ms"] for x in xs],
                    "fit_step_ms": fit(xs, [points[axis][x]["step_ms"] for x in xs], degree),
                    "fit_derivatives_ms": fit(
                        xs, [points[axis][x]["derivatives_ms"] for x in xs], degree)}
            log(f"{name} {mode}: N=12 step {points['N'][12]['step_ms']:.3f} ms, "
                f"Nc=5 {points['Nc'][5]['step_ms']:.3f} ms, "
                f"64 units {points['units'][64]['step_ms']:.3f} ms")
    return out


def plot(results: dict, path: str) -> None:
    """Step time (top) and derivatives alone (bottom) against N, Nc and units."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 3, figsize=(13, 7.5), sharey="row")
    labels = {"N": "horizon N (Nc = 1)", "Nc": f"control horizon Nc (N = {N_FIXED})",
              "units": f"hidden units H (N = {N_FIXED}, Nc = 1, random weights)"}
    colours = dict(zip(MODES, ("C3", "C1", "C2", "C0")))
    styles = {"fc": "--", "gru": "-"}
    for col, axis in enumerate(("N", "Nc", "units")):
        for name in MODELS:
            for mode in MODES:
                series = results[axis][name][mode]
                for row, key in enumerate(("step_ms", "derivatives_ms")):
                    axes[row, col].plot(series["x"], series[key], styles[name], marker=".",
                                        color=colours[mode], label=f"{name} {mode}")
        axes[1, col].set_xlabel(labels[axis])
        for row in range(2):
            axes[row, col].grid(alpha=0.3)
    axes[0, 0].set_ylabel("control step, median [ms]")
    axes[1, 0].set_ylabel("horizon_derivatives alone, median [ms]")
    axes[0, 0].legend(fontsize=7, ncol=2)
    fig.suptitle("nlsoft-min: cost of one control step (solid: GRU-shaped, dashed: FC-shaped)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main():
    parser = OneLineParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", required=True, help="write the results here")
    parser.add_argument("--plot", required=True, help="write the figure here (PNG)")
    parser.add_argument("--steps", type=int, default=STEPS, help="timed steps per point")
    parser.add_argument("--threads", type=int, default=1, help="BLAS threads (default 1)")
    args = parser.parse_args()
    t0 = time.perf_counter()
    load_start = list(os.getloadavg())
    with threadpool_limits(args.threads):
        results = sweep(args.steps, lambda msg: print(msg, flush=True))
    results.update({"steps": args.steps, "warmup": WARMUP, "threads": args.threads,
                    "numpy": np.__version__, "load_average_start": load_start,
                    "load_average_end": list(os.getloadavg()),
                    "wall_s": time.perf_counter() - t0})
    Path(args.json).write_text(json.dumps(results, indent=1) + "\n")
    plot(results, args.plot)


if __name__ == "__main__":
    main()
