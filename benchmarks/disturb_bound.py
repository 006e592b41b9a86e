"""How much of the 137 g load can two servos reject at all? (issue 3, rejection_ratio)

Run from the repository root: ``python3 benchmarks/disturb_bound.py --json OUT``.

``nlsoft-min disturb`` holds a point, hangs the load on over LOAD_WINDOW_S and reports
rejection_ratio = closed-loop / open-loop mean |y2 - y2 undisturbed| over that window.
A controller steers three outputs with two servos, so part of a disturbance may lie
outside what the servos can move. This script finds, on the twin itself (no model, no
estimate, noise off), the best constant command over the window for an output weight
Q, and the rejection_ratio that command would give:

1. the undisturbed closed loop of ``disturb`` with the tracking defaults
   (``ControllerConfig()``: Q = I; model MODEL, seed 0) gives the commands and the
   positions the load window is measured against;
2. a copy of the twin, replayed with those commands up to the load, then holds
   u = u_base + du with the load on for the whole window; the deviation is the mean of
   y - y_undisturbed over the window;
3. du minimises |Q^(1/2) (mean deviation)|^2 by Gauss-Newton on the twin (Jacobian by
   central differences of DELTA_RAD), GN_ITERATIONS times.

du = 0 holds the window's mean undisturbed command, near ``disturb``'s open loop (which
replays the undisturbed commands). With Q = I the answer is where an ideal controller
with the tracking weights would settle; Q = (0, 0, 1) one that only cared about y2.
``jacobian_mm_per_rad`` is the one of the last iteration.
"""

from __future__ import annotations

import copy
import json
from pathlib import Path

import numpy as np

from nlsoft_min.cli import OneLineParser
from nlsoft_min.experiments import (
    DISTURB_PATH,
    DISTURB_S,
    LOAD_G,
    LOAD_WINDOW_S,
    run_path,
    settle,
)
from nlsoft_min.model import M_INPUTS, N_OUTPUTS, load_model
from nlsoft_min.plant import DT_S, PlantParams, SoftActuator

WEIGHTS = Path(__file__).resolve().parent.parent / "weights"
MODEL = "gru"  # the shipped default; its undisturbed run sets the hold point
DELTA_RAD = 0.02  # [rad] central-difference step of the twin's Jacobian
GN_ITERATIONS = 4
WEIGHTINGS = {"Q = I": (1.0, 1.0, 1.0), "Q = y2 only": (0.0, 0.0, 1.0)}  # Q [1/mm^2]


def window_deviation(twin, u_rad, y_base_mm, load_g):
    """(3,) mean y - y_base over the load window, holding u_rad with the load on."""
    twin = copy.deepcopy(twin)
    twin.params.load_g = load_g
    y = np.array([twin.step(u_rad).position_mm for _ in range(len(y_base_mm))])
    return np.mean(y - y_base_mm, axis=0)


def bound(seed: int = 0, load_g: float = LOAD_G) -> dict:
    base = run_path(load_model(WEIGHTS / f"{MODEL}.json"), DISTURB_PATH, seed,
                    seconds=DISTURB_S)
    k0, k1 = (int(round(t / DT_S)) for t in LOAD_WINDOW_S)
    # row k of run_path: the command of sample k acts on position row k (sample k + 1)
    u_base = np.mean(base["u_rad"][k0:k1], axis=0)
    y_base = base["position_mm"][k0:k1]
    params = PlantParams(mocap_noise_mm=0.0, sensor_noise=0.0)
    twin = SoftActuator(params, seed=seed)
    settle(twin, np.asarray(params.u_start_rad, float))  # as run_path starts
    for u in base["u_rad"][:k0]:
        twin.step(u)
    d_open = window_deviation(twin, u_base, y_base, load_g)
    out = {"model": MODEL, "seed": seed, "load_g": load_g, "u_base_rad": u_base.tolist(),
           "open_deviation_mm": d_open.tolist(), "weightings": {}}
    for label, q in WEIGHTINGS.items():
        W = np.diag(np.sqrt(q))
        du = np.zeros(M_INPUTS)
        for _ in range(GN_ITERATIONS):
            d = window_deviation(twin, u_base + du, y_base, load_g)
            J = np.zeros((N_OUTPUTS, M_INPUTS))
            for j in range(M_INPUTS):
                e = np.zeros(M_INPUTS)
                e[j] = DELTA_RAD
                J[:, j] = (window_deviation(twin, u_base + du + e, y_base, load_g)
                           - window_deviation(twin, u_base + du - e, y_base, load_g)) \
                    / (2 * DELTA_RAD)
            du = du - np.linalg.lstsq(np.dot(W, J), np.dot(W, d), rcond=None)[0]
        d = window_deviation(twin, u_base + du, y_base, load_g)
        out["weightings"][label] = {
            "du_rad": du.tolist(), "deviation_mm": d.tolist(),
            "jacobian_mm_per_rad": J.tolist(),
            "rejection_ratio_bound": abs(d[2]) / abs(d_open[2])}
    return out


def main() -> int:
    parser = OneLineParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", help="write the results here")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    out = bound(args.seed)
    print(f"{MODEL} hold point, {out['load_g']:g} g: open-loop mean deviation "
          f"{np.round(out['open_deviation_mm'], 2).tolist()} mm")
    for label, w in out["weightings"].items():
        print(f"  best constant command for {label}: du {np.round(w['du_rad'], 3).tolist()} rad,"
              f" deviation {np.round(w['deviation_mm'], 2).tolist()} mm,"
              f" rejection_ratio {w['rejection_ratio_bound']:.2f}")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
