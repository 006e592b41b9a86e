"""Does the model's predicted response to a command match the twin's? (issue 3, disturbance)

Run from the repository root: ``python3 benchmarks/model_gain.py --json OUT``.

The controller moves the servos by what its model predicts a move does: D = dY_hat/dU,
the derivative of the N-step rollout with the sensors held (``horizon_derivatives``,
mode ``chain``, Nc = 1: one move held over the horizon). This script puts D beside the
twin's own response to the same move, for each shipped model:

1. the twin (noise as shipped) is settled at the start pose (``experiments.settle``)
   and held there for HOLD_S by the controller, reference = the neutral point;
2. the model's gain: D at that state, rows of horizon steps 1 and N [mm/rad];
3. the twin's gain: copies of the plant, with the motion-capture noise off, are driven
   with u_last +/- DELTA_RAD on one servo for 1 and N samples; the central difference of
   the positions [mm/rad].

A model whose gain is far below the twin's sees a move as doing almost nothing, so its
controller moves slowly and the estimate it steers is mostly what the sensors say.
"""

from __future__ import annotations

import copy
import json
from pathlib import Path

import numpy as np

from nlsoft_min.cli import OneLineParser
from nlsoft_min.controller import Controller, ControllerConfig
from nlsoft_min.derivatives import horizon_derivatives
from nlsoft_min.experiments import settle
from nlsoft_min.model import M_INPUTS, N_OUTPUTS, load_model
from nlsoft_min.plant import DT_S, SoftActuator
from nlsoft_min.predictor import predict_horizon

WEIGHTS = Path(__file__).resolve().parent.parent / "weights"
HOLD_S = 1.0  # [s] the controller holds the neutral point this long before measuring
DELTA_RAD = 0.05  # [rad] servo move of the twin's central difference (~10 RX-64 ticks)


def twin_gain(plant, u_rad, samples: int) -> np.ndarray:
    """(n, m) [mm/rad]: central difference of the twin's position after ``samples``."""
    gain = np.zeros((N_OUTPUTS, M_INPUTS))
    for j in range(M_INPUTS):
        ends = []
        for sign in (1.0, -1.0):
            twin = copy.deepcopy(plant)
            twin.params.mocap_noise_mm = 0.0
            u = u_rad.copy()
            u[j] += sign * DELTA_RAD
            for _ in range(samples):
                obs = twin.step(u)
            ends.append(obs.position_mm)
        gain[:, j] = (ends[0] - ends[1]) / (2.0 * DELTA_RAD)
    return gain


def measure(name: str, seed: int = 0) -> dict:
    model = load_model(WEIGHTS / f"{name}.json")
    config = ControllerConfig()
    plant = SoftActuator(seed=seed)
    u0 = np.asarray(plant.params.u_start_rad, dtype=float)
    obs, y0 = settle(plant, u0)
    ctl = Controller(model, config)
    ctl.reset(u0, y0)
    ref = np.tile(y0, (config.N, 1))  # (N, n) hold the neutral point
    for _ in range(int(round(HOLD_S / DT_S))):
        obs = plant.step(ctl.step(obs.sensors, ref))
    U = ctl.U.reshape((1, ctl.U.shape[0]))  # (1, C) the solution just applied
    _, X = predict_horizon(model, U, ctl.u_past, ctl.y_past, obs.sensors, config.N, config.Nc)
    D, _ = horizon_derivatives(model, X, config.Nc, "chain", config.eps, ctl.S_list)
    D = D.reshape((config.N, N_OUTPUTS, M_INPUTS))  # (N, n, m) [mm/rad]
    out = {"model": name, "u_rad": ctl.u_last.tolist(), "N": config.N}
    for label, j in (("1", 1), ("N", config.N)):
        out[f"model_gain_step_{label}"] = D[j - 1].tolist()
        out[f"twin_gain_step_{label}"] = twin_gain(plant, ctl.u_last.copy(), j).tolist()
    return out


def main() -> int:
    parser = OneLineParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", help="write the results here")
    args = parser.parse_args()
    rows = [measure(name) for name in ("fc", "gru", "lstm")]
    print("gain dy/du [mm/rad] after N samples, rows y0 y1 y2, columns u0 u1")
    for r in rows:
        print(f"{r['model']} at u = {np.round(r['u_rad'], 3)} rad")
        print("  model", np.round(r["model_gain_step_N"], 2).tolist())
        print("  twin ", np.round(r["twin_gain_step_N"], 2).tolist())
    if args.json:
        Path(args.json).write_text(json.dumps({"hold_s": HOLD_S, "delta_rad": DELTA_RAD,
                                               "rows": rows}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
