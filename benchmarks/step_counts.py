"""The array work of one control step as ``nlsoft-min bench`` times it, counted.

Run: ``python3 benchmarks/step_counts.py`` (options: ``--horizon``, ``--json OUT``). For
each shipped model and derivative mode a controller holds the twin's start pose at
horizon N (3, as ``bench``); after WARMUP steps, STEPS more are counted with
``nlsoft_min.footprint.instrumented`` and the median per count is printed: array calls
(``np.dot``, elementwise and other calls) and indexings, with every count of
``footprint.COUNT_KEYS`` in the JSON. The counts depend on the code, not on the host,
which is what makes them a measure of a change where the host's timings wander.
(``nlsoft-min footprint`` counts the port on the golden episodes, N = 12.)
"""

import json
import sys
from pathlib import Path

import numpy as np

from nlsoft_min import footprint
from nlsoft_min.cli import OneLineParser
from nlsoft_min.controller import Controller, ControllerConfig
from nlsoft_min.derivatives import MODES
from nlsoft_min.model import load_model
from nlsoft_min.plant import PlantParams, SoftActuator

WEIGHTS = Path(__file__).resolve().parent.parent / "weights"
MODELS = ("fc", "gru", "lstm")
WARMUP = 20  # steps before counting: the warm start settles
STEPS = 10  # counted steps; the median of each count is reported


def count_step(name: str, mode: str, N: int) -> dict:
    """Median counts (footprint.COUNT_KEYS) of one control step of model ``name``."""
    params = PlantParams()
    obs = SoftActuator(params, seed=0).reset()
    with footprint.instrumented() as tally:  # the controller is built inside, as it asks
        ctl = Controller(load_model(WEIGHTS / f"{name}.json"), ControllerConfig(N=N, mode=mode))
        ctl.reset(params.u_start_rad, obs.position_mm)
        ref = np.tile(obs.position_mm, (N, 1))  # (N, n) hold the start position
        for _ in range(WARMUP):
            ctl.step(obs.sensors, ref)
        return footprint.median_counts(tally, lambda k: ctl.step(obs.sensors, ref), WARMUP,
                                       STEPS)


def main():
    parser = OneLineParser(description=__doc__.splitlines()[0])
    parser.add_argument("--horizon", type=int, default=3, help="N (bench times N = 3)")
    parser.add_argument("--json", help="write every count here")
    args = parser.parse_args()
    if not 1 <= args.horizon <= 50:
        sys.exit(f"--horizon {args.horizon}: choose 1 .. 50")
    report = {"horizon": args.horizon, "warmup_steps": WARMUP, "steps": STEPS,
              "count_meanings": footprint.COUNT_MEANINGS, "counts": {}}
    for name in MODELS:
        for mode in MODES:
            c = count_step(name, mode, args.horizon)
            report["counts"][f"{name}/{mode}"] = c
            calls = c["dot_calls"] + c["elementwise_calls"] + c["other_calls"]
            print(f"{name + '/' + mode:20s} {calls:4d} array calls, "
                  f"{c['index_calls']:4d} indexings ({c['dot_calls']} np.dot, "
                  f"{c['elementwise_calls']} elementwise, {c['other_calls']} other)")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(report, f, indent=1)


if __name__ == "__main__":
    main()
