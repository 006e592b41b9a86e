"""Does float32 arithmetic track worse than float64 in closed loop? (issue 4, golden tests)

Run from the repository root: ``python3 benchmarks/float32_closed_loop.py --json OUT``.

``nlsoft-min golden verify`` replays recorded sensors through a float32 controller. In a
free replay the recorded sensors do not answer the float32 commands, so a difference
that grows has nothing to pull it back; several episodes end up over 1e-3 rad away
(docs/esp32.md). On a board the plant does answer. This script closes the loop on the
twin for every model and derivative mode, once with the model in float64 and once in
float32 (``model.astype("float32")``, what the ESP32 computes in), and puts the two
tracking errors side by side: path PATH, plant seed SEED, the shipped weights.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from nlsoft_min.cli import OneLineParser
from nlsoft_min.controller import ControllerConfig
from nlsoft_min.derivatives import MODES
from nlsoft_min.experiments import rmse_mm, run_path
from nlsoft_min.model import load_model

WEIGHTS = Path(__file__).resolve().parent.parent / "weights"
PATH = "eight"
SEED = 0


def compare(name: str, mode: str) -> dict:
    model = load_model(WEIGHTS / f"{name}.json")
    config = ControllerConfig(mode=mode)
    runs = {dtype: run_path(m, PATH, SEED, None, config)
            for dtype, m in (("float64", model), ("float32", model.astype("float32")))}
    du = np.abs(runs["float32"]["u_rad"] - runs["float64"]["u_rad"])  # (T, 2)
    return {"model": name, "mode": mode,
            "rmse_mm": {dtype: rmse_mm(r) for dtype, r in runs.items()},
            "faults": {dtype: int(r["faults"]) for dtype, r in runs.items()},
            "max_abs_du_rad": float(du.max())}


def main() -> int:
    parser = OneLineParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", help="write the results here")
    args = parser.parse_args()
    rows = []
    print(f"{PATH}, seed {SEED}: RMSE [mm] float64 / float32, max |u32 - u64| [rad]")
    for name in ("fc", "gru", "lstm"):
        for mode in MODES:
            r = compare(name, mode)
            rows.append(r)
            print(f"{name:5}{mode:15}{r['rmse_mm']['float64']:7.3f} / "
                  f"{r['rmse_mm']['float32']:.3f}   {r['max_abs_du_rad']:.1e}   faults "
                  f"{r['faults']['float64']} / {r['faults']['float32']}", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps({"path": PATH, "seed": SEED, "rows": rows},
                                              indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
