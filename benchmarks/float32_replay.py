"""Which part of the controller's state carries the float32 free replay's drift (issue 4).

Run from the repository root: ``python3 benchmarks/float32_replay.py --json OUT``
(``--episodes NAME ...``, golden files in tests/golden/ without .json; default: the two
whose float32 free replay exceeds 1e-3 rad, esp32.md).

``nlsoft-min golden verify`` replays each recording's sensors and references through a
float64 and a float32 controller, each feeding its own state to its next step, and
reports max |u_float32 - u_float64|. The recorded sensors do not answer either
controller's commands, so the replay closes a loop inside the controller alone: its
commands enter its next prediction through the past inputs (tau) and the warm start, and
its estimates through alpha. This script runs the same pair of controllers and, before
every step, hands the float32 one the float64 one's value (rounded to float32) of one
group of state (``golden.CONTROLLER_STATE``), in turn:

    none                  the free replay itself
    estimates             y_past, y_hat (alpha)
    commands              u_past, u_last, U (tau and the warm start)
    warm start            U alone

and reports, per episode and group, max |du| [rad] and max |d y_hat| [mm] over the
episode and the first step at which |du| passed 1e-3 rad.
"""

from __future__ import annotations

import json
from pathlib import Path

from nlsoft_min import golden
from nlsoft_min.cli import OneLineParser

GROUPS = {"none": (), "estimates": ("y_past", "y_hat"),
          "commands": ("u_past", "u_last", "U"), "warm start": ("U",)}
TOLERANCE_RAD = 1e-3  # the float32 bound


def split(doc, synced) -> dict:
    """Replay ``doc`` in float64 and float32, syncing the state attributes ``synced``."""
    du, dy = golden.float32_side_by_side(doc, synced)
    over = [k for k, d in enumerate(du) if d > TOLERANCE_RAD]
    return {"max_abs_du_rad": max(du), "max_abs_dy_hat_mm": max(dy),
            "first_step_over_tolerance": over[0] if over else None}


def main() -> None:
    ap = OneLineParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", nargs="+", default=["fc_backprop", "fc_stencil-shared"])
    ap.add_argument("--json", help="write the report here")
    args = ap.parse_args()
    report = {}
    for name in args.episodes:
        doc = golden.read(golden.GOLDEN_DIR / f"{name}.json")
        report[name] = {group: split(doc, synced) for group, synced in GROUPS.items()}
        for group, r in report[name].items():
            print(f"{name:20} synced {group:11}: max |du| {r['max_abs_du_rad']:.2e} rad, "
                  f"max |d y_hat| {r['max_abs_dy_hat_mm']:.2e} mm, first step over "
                  f"{TOLERANCE_RAD:g} rad: {r['first_step_over_tolerance']}")
    if args.json:
        doc = {"tolerance_rad": TOLERANCE_RAD, "groups": {g: list(s) for g, s in GROUPS.items()},
               "episodes": report}
        Path(args.json).write_text(json.dumps(doc, indent=2) + "\n")


if __name__ == "__main__":
    main()
