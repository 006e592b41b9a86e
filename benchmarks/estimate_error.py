"""Where the tracking error comes from: the running estimate, or the tracking of it (issue 3).

Run from the repository root: ``python3 benchmarks/estimate_error.py --json OUT``
(options: ``--weights W``, ``--path P``, ``--seeds S ...``).

The controller sees only the sensors and steers its estimate y_hat towards the
reference r, so by the triangle inequality (for the RMS over a run, too) the true
position y is at least |y_hat - y| - |y_hat - r| from r: where the controller follows
its estimate closely, the estimate's error is what is left. The two can cancel in part,
so |y - r| may come out below |y_hat - y|. Per closed-loop run of ``nlsoft-min track``
(the defaults, after the 1 s ramp, RMSE of the Euclidean error [mm]) this script reports:

- ``true_vs_reference_mm``: |y - r|, the figure of Table 1;
- ``estimate_vs_true_mm``: |y_hat - y|, how well the model knows where the tip is;
- ``estimate_vs_reference_mm``: |y_hat - r|, how well the controller follows its estimate;
- ``estimate_bias_mm``: the mean of y_hat - y per axis (the slow part), and its norm
  ``estimate_bias_norm_mm``;
- ``estimate_error_by_band_mm``: the RMS of y_hat - y (mean removed) in the frequency
  bands BANDS_HZ, from its spectrum (they add up in squares to the whole): an error at
  the path's own frequencies is a shape the model gets wrong, not noise a filter removes.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from nlsoft_min import load_model
from nlsoft_min.cli import OneLineParser
from nlsoft_min.experiments import RAMP_S, run_path
from nlsoft_min.plant import DT_S

ROOT = Path(__file__).resolve().parent.parent
# The paths run at 0.1-1 Hz: the Eight at 0.3 Hz in y1 and 0.6 Hz in y2 (a 3.33 s period),
# the Pringle at 0.12 Hz, the Line at 0.2 Hz (trajectories.py).
BANDS_HZ = ((0.0, 0.1), (0.1, 1.0), (1.0, 3.0), (3.0, 10.0), (10.0, 60.0))


def rms_mm(e) -> float:
    """RMS of the Euclidean norm of the rows of e (T, 3) [mm]."""
    return float(np.sqrt(np.mean(np.sum(e * e, axis=1))))


def band_rms_mm(e, dt_s: float) -> list:
    """RMS [mm] of e (T, 3) minus its mean, split into BANDS_HZ by its spectrum (Parseval)."""
    spectrum = np.fft.rfft(e - e.mean(axis=0), axis=0)  # (F, 3)
    power = np.sum(np.abs(spectrum) ** 2, axis=1)  # (F,)
    power[1:-1 if len(e) % 2 == 0 else None] *= 2.0  # one-sided: every bin but DC (and Nyquist)
    freq_hz = np.fft.rfftfreq(len(e), dt_s)
    return [float(np.sqrt(np.sum(power[(freq_hz >= lo) & (freq_hz < hi)]) / len(e) ** 2))
            for lo, hi in BANDS_HZ]


def decompose(model, path: str, seed: int, config=None, params=None) -> dict:
    """The figures above for one closed-loop run (ControllerConfig() unless ``config``,
    PlantParams() unless ``params``)."""
    run = run_path(model, path, seed, params, config)
    start = int(round(RAMP_S / run["dt_s"]))
    y, y_hat = run["position_mm"][start:], run["y_hat_mm"][start:]
    ref = run["reference_mm"][start:]
    return {"seed": seed,
            "true_vs_reference_mm": rms_mm(y - ref),
            "estimate_vs_true_mm": rms_mm(y_hat - y),
            "estimate_vs_reference_mm": rms_mm(y_hat - ref),
            "estimate_bias_mm": (y_hat - y).mean(axis=0).tolist(),
            "estimate_bias_norm_mm": float(np.linalg.norm((y_hat - y).mean(axis=0))),
            "estimate_error_by_band_mm": band_rms_mm(y_hat - y, run["dt_s"])}


def main() -> None:
    ap = OneLineParser(description=__doc__.splitlines()[0])
    ap.add_argument("--weights", default=str(ROOT / "weights" / "gru.json"))
    ap.add_argument("--path", default="eight")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--json", help="write the report here")
    args = ap.parse_args()
    model = load_model(args.weights)
    runs = [decompose(model, args.path, s) for s in args.seeds]
    print(f"{args.weights}, {args.path}: RMSE [mm] after the {RAMP_S:g} s ramp; the estimate's "
          f"error by band {', '.join(f'{lo:g}-{hi:g}' for lo, hi in BANDS_HZ)} Hz")
    for r in runs:
        print(f"seed {r['seed']}: |y - r| {r['true_vs_reference_mm']:.3f}  |y_hat - y| "
              f"{r['estimate_vs_true_mm']:.3f}  |y_hat - r| {r['estimate_vs_reference_mm']:.3f}"
              f"  bias {np.round(r['estimate_bias_mm'], 2).tolist()} (norm "
              f"{r['estimate_bias_norm_mm']:.2f})  bands "
              f"{[round(b, 3) for b in r['estimate_error_by_band_mm']]}")
    if args.json:
        doc = {"weights": args.weights, "path": args.path, "bands_hz": BANDS_HZ,
               "dt_s": DT_S, "runs": runs}
        Path(args.json).write_text(json.dumps(doc, indent=2) + "\n")


if __name__ == "__main__":
    main()
