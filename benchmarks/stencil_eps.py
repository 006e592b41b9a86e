"""The stencil step eps: float32 round-off against truncation error, and tracking.

Run from the repository root:

    python3 benchmarks/stencil_eps.py --json benchmarks/results/stencil_eps.json [--track]

The stencil modes take first and second derivatives of h by central differences with
the step eps (normalised input units, derivatives.py). In float32, the ESP32's
precision, the second derivative's round-off grows as ~1e-7 / eps^2; its truncation
error grows as eps^2. For each shipped model and each eps of EPS this measures, at the
operating points of the golden chain episode (tests/golden/MODEL_chain.json: the
recorded state before every POINT_EVERY-th step, the recorded command as U, N = 12,
Nc = 1):
- "float32": the stencil derivatives in float32 against the same in float64;
- "truncation": the float64 stencil derivatives against the exact ones: dy/dU from the
  backward pass, d2y/dU2 by central differences (step FD_STEP) of that exact dy/dU.
Each is max |a - b| / max |b| over the entries of one point, per derivative, and the
largest of that over the points. Both stencil modes take d2y/dU2 from the same shared
evaluations (derivatives._directional), so their d2 columns agree; their dy/dU differ.
FC's and the GRU's ReLU layers have kinks: where a stencil straddles one, its
"truncation" error is no truncation error and does not shrink with eps; the LSTM has
none. ``--track`` also closes the loop on the twin with each model, stencil mode and
eps of TRACK_EPS on the Eight, the Pringle and the Line, plant seeds 0 and 1, default
settings otherwise, and reports the RMSE [mm] (13 min here, with another job beside).
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from nlsoft_min import golden
from nlsoft_min.cli import OneLineParser
from nlsoft_min.controller import ControllerConfig
from nlsoft_min.derivatives import backprop_jacobians, horizon_derivatives
from nlsoft_min.experiments import rmse_mm, run_path
from nlsoft_min.model import N_OUTPUTS, load_model
from nlsoft_min.predictor import predict_horizon

ROOT = Path(__file__).resolve().parent.parent
MODELS = ("fc", "gru", "lstm")
STENCIL_MODES = ("stencil", "stencil-shared")
EPS = (1e-2, 2e-2, 3e-2, 5e-2)
TRACK_EPS = (1e-2, 3e-2)  # the old default and the new one
POINT_EVERY = 20  # [steps] between the operating points taken from an episode
FD_STEP = 1e-5  # [rad] central differences of the exact dy/dU, for d2y/dU2
PATHS = ("eight", "pringle", "line")
SEEDS = (0, 1)


def rel(a, b) -> float:
    """max |a - b| / max |b|."""
    return float(np.max(np.abs(a - b)) / np.max(np.abs(b)))


def operating_points(name: str):
    """(controller, X) before every POINT_EVERY-th step of the golden episode: the
    controller in the recorded state, X the N inputs x_j (1, p) of h around the recorded
    command (U = u_k, Nc = 1) with the sensors l_k of that step."""
    doc = golden.read(ROOT / "tests" / "golden" / f"{name}_chain.json")
    points = []
    for k in range(0, doc["steps"], POINT_EVERY):
        ctl = golden.controller(doc)
        golden.set_recorded_state(ctl, doc, k)
        U = np.array([doc["u_rad"][k]])  # (1, C)
        sensors = np.array(doc["sensors"][k])  # (w,)
        _, X = predict_horizon(ctl.model, U, ctl.u_past, ctl.y_past, sensors, ctl.config.N,
                               ctl.config.Nc)
        points.append((ctl, X))
    return points


def exact_derivatives(model, X, S_list):
    """dy/dU (N*n, C) through tau from the backward pass, and d2y/dU2 (N*n, C*C) by
    central differences of it along each S_j column."""
    n, C = N_OUTPUTS, S_list[0].shape[1]
    D = np.concatenate([np.dot(J, S_list[j])
                        for j, J in enumerate(backprop_jacobians(model, X))])
    d2 = np.zeros((len(X) * n, C, C))
    for j, x in enumerate(X):
        for c in range(C):
            step = FD_STEP * S_list[j][:, c]
            plus = np.dot(backprop_jacobians(model, [x + step])[0], S_list[j])
            minus = np.dot(backprop_jacobians(model, [x - step])[0], S_list[j])
            d2[n * j:n * (j + 1), :, c] = (plus - minus) / (2.0 * FD_STEP)
    d2 = 0.5 * (d2 + d2.transpose(0, 2, 1))
    return D, d2.reshape(len(X) * n, C * C)


def errors(name: str) -> dict:
    """{mode: {eps: {"float32": {"D", "d2"}, "truncation": {"D", "d2"}}}} for one model."""
    model = load_model(ROOT / "weights" / f"{name}.json")
    m32 = model.astype(np.float32)
    out = {mode: {str(eps): {"float32": {"D": 0.0, "d2": 0.0},
                             "truncation": {"D": 0.0, "d2": 0.0}} for eps in EPS}
           for mode in STENCIL_MODES}
    for ctl, X in operating_points(name):
        S_list, Nc = ctl.S_list, ctl.config.Nc
        D_ex, d2_ex = exact_derivatives(model, X, S_list)
        X32 = [x.astype(np.float32) for x in X]
        S32 = [S.astype(np.float32) for S in S_list]
        for mode in STENCIL_MODES:
            for eps in EPS:
                D, d2 = horizon_derivatives(model, X, Nc, mode, eps, S_list)
                D32, d2_32 = horizon_derivatives(m32, X32, Nc, mode, eps, S32)
                cell = out[mode][str(eps)]
                for kind, pairs in (("float32", ((D32, D), (d2_32, d2))),
                                    ("truncation", ((D, D_ex), (d2, d2_ex)))):
                    for key, (a, b) in zip(("D", "d2"), pairs):
                        cell[kind][key] = max(cell[kind][key],
                                              rel(np.asarray(a, np.float64), b))
    return out


def tracking(name: str, log) -> dict:
    """{mode: {eps: {path: [RMSE [mm] of each plant seed of SEEDS]}}}."""
    model = load_model(ROOT / "weights" / f"{name}.json")
    out = {}
    for mode in STENCIL_MODES:
        for eps in TRACK_EPS:
            for path in PATHS:
                config = ControllerConfig(mode=mode, eps=eps)
                runs = [rmse_mm(run_path(model, path, seed, None, config)) for seed in SEEDS]
                out.setdefault(mode, {}).setdefault(str(eps), {})[path] = runs
                log(f"{name} {mode} eps={eps:g} {path}: "
                    + " / ".join(f"{r:.3f}" for r in runs) + " mm")
    return out


def main(argv=None) -> int:
    parser = OneLineParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", required=True, help="write the results here")
    parser.add_argument("--track", action="store_true", help="also the closed-loop RMSE")
    parser.add_argument("--models", nargs="+", default=list(MODELS), choices=MODELS)
    args = parser.parse_args(argv)
    t0 = time.time()
    result = {"eps": list(EPS), "point_every_steps": POINT_EVERY, "fd_step_rad": FD_STEP,
              "track_eps": list(TRACK_EPS), "paths": list(PATHS), "seeds": list(SEEDS),
              "errors": {}, "tracking_rmse_mm": {}}
    for name in args.models:
        result["errors"][name] = errors(name)  # relative, dimensionless
        for mode in STENCIL_MODES:
            for eps in EPS:
                cell = result["errors"][name][mode][str(eps)]
                print(f"{name} {mode} eps={eps:g}: float32 D {cell['float32']['D']:.1e} "
                      f"d2 {cell['float32']['d2']:.1e}; truncation D "
                      f"{cell['truncation']['D']:.1e} d2 {cell['truncation']['d2']:.1e}",
                      flush=True)
        if args.track:
            result["tracking_rmse_mm"][name] = tracking(name, lambda s: print(s, flush=True))
    result["seconds"] = time.time() - t0
    Path(args.json).write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {args.json} ({result['seconds']:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
