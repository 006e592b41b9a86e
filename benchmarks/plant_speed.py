"""Speed of the twin: 1 M samples (B = 100 plants x 10,000 steps) against the 2 min target.

Run: ``python benchmarks/plant_speed.py`` (options: ``--batch``, ``--steps``). Prints the
wall-clock seconds and samples per second; tests/test_plant.py checks a 10x smaller run.
The command is a slow sine per plant around the start pose so the servos and mesh move.
"""

import time

import numpy as np

from nlsoft_min.cli import OneLineParser
from nlsoft_min.plant import DT_S, SoftActuator

TARGET_S = 120.0  # 1 M samples must take less than 2 min


def main():
    parser = OneLineParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=100, help="plants stepped in parallel")
    parser.add_argument("--steps", type=int, default=10_000, help="samples per plant")
    args = parser.parse_args()

    plant = SoftActuator(batch=args.batch, seed=0)
    u_start = np.asarray(plant.params.u_start_rad)  # (2,)
    phase = np.linspace(0.0, 2.0 * np.pi, args.batch, endpoint=False)[:, None]  # (B, 1)
    t0 = time.perf_counter()
    for k in range(args.steps):
        u = u_start + 0.3 * np.sin(2.0 * np.pi * 0.5 * k * DT_S + phase)  # (B, 2)
        plant.step(u)
    elapsed = time.perf_counter() - t0
    n = args.batch * args.steps
    verdict = "within" if elapsed < TARGET_S * n / 1e6 else "OVER"
    print(f"{n:,} samples (batch {args.batch} x {args.steps} steps): {elapsed:.2f} s, "
          f"{n / elapsed:,.0f} samples/s; {verdict} the 1 M in {TARGET_S:.0f} s target")


if __name__ == "__main__":
    main()
