"""Does a wider model know better where the tip is? The running estimate against width (issue 3).

Run from the repository root: ``python3 benchmarks/estimate_width.py --json OUT``
(options: ``--units H ...``, ``--Lam L ...``, ``--seeds S ...``, ``--plant KEY=VALUE``
as for ``nlsoft-min track``, e.g. ``--plant sensor_noise=0``, and ``--data-plant
KEY=VALUE``; needs threadpoolctl, benchmarks/requirements.txt, through scaling.py).
The defaults took 169 s on the AMD EPYC host of 2026-12-24.

Table 1's goal of 1 mm needs a running estimate closer than 1 mm to the true position
(estimate_error.py: the controller sees only the sensors). This script asks whether the
parameter budget of the paper (243-570 parameters, under 2.3 kB) is what holds the
estimate back. It collects the shipped data set (``cli.SHIPPED_DATA``, as ``nlsoft-min
train-all`` does), and for every H in ``--units`` trains a GRU-shaped model
[GRU(H), Dense(H, relu), Dense(3, linear)] (``scaling.wide_model``: the shipped GRU's
n_d, d_d and seed, ``cli.SHIPPED_SEEDS``) on all of it with ``TrainConfig()``: the final
model ``nlsoft-min train`` writes, without the cross-validation. H = 5 is the shipped
GRU's shape. Each model then tracks the Eight, the Pringle and the Line for every seed
and every Λ in ``--Lam`` (``ControllerConfig()`` otherwise), and ``estimate_error.decompose``
splits each run's error into the estimate's and the following's (RMSE after the ramp).
``--plant`` changes the twin of the closed-loop runs only, ``--data-plant`` that of the
data set only (e.g. both ``sensor_noise=0`` and ``sensor_drift=0``: is it the sensors'
noise that holds the estimate back?).
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from estimate_error import decompose
from scaling import wide_model

from nlsoft_min import data, load_model
from nlsoft_min.cli import SHIPPED_DATA, SHIPPED_SEEDS, OneLineParser
from nlsoft_min.controller import ControllerConfig
from nlsoft_min.experiments import PATHS, plant_params
from nlsoft_min.train import TrainConfig, fit

ROOT = Path(__file__).resolve().parent.parent


def main() -> None:
    ap = OneLineParser(description=__doc__.splitlines()[0])
    ap.add_argument("--units", type=int, nargs="+", default=[5, 16, 32])
    ap.add_argument("--Lam", type=float, nargs="+", default=[300.0, 1000.0],
                    help="input-rate weight, the same for both servos [1/rad^2]")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--plant", action="append", default=[], metavar="KEY=VALUE",
                    help="a twin parameter of the closed-loop runs (repeatable)")
    ap.add_argument("--data-plant", action="append", default=[], metavar="KEY=VALUE",
                    help="a twin parameter of the data set's plants (repeatable)")
    ap.add_argument("--json", help="write the report here")
    args = ap.parse_args()
    params = plant_params(args.plant)
    data_params = plant_params(args.data_plant)
    t0 = time.perf_counter()
    dataset = data.collect(SHIPPED_DATA["repeats"], SHIPPED_DATA["seed"], data_params,
                           max_load_g=SHIPPED_DATA["max_load_g"])
    shipped = load_model(ROOT / "weights" / "gru.json")
    X, Y, t_index = data.windows(dataset, shipped.n_d, shipped.d_d)
    seed = SHIPPED_SEEDS["gru"]
    rows = []
    for units in args.units:
        model = wide_model("gru", units, shipped, seed)
        t_train = time.perf_counter()
        fit(model, X, Y, t_index, TrainConfig(seed=seed))
        train_s = time.perf_counter() - t_train
        print(f"H = {units}: {model.n_params} parameters, {model.flash_bytes} bytes in float32, "
              f"trained in {train_s:.0f} s", flush=True)
        for lam in args.Lam:
            config = ControllerConfig(Lam=(lam, lam))
            for path in PATHS:
                runs = [decompose(model, path, s, config, params) for s in args.seeds]
                rows.append({"units": units, "n_params": model.n_params,
                             "flash_bytes": model.flash_bytes, "train_s": train_s,
                             "Lam": lam, "path": path, "runs": runs})
                print(f"  Lam {lam:g}, {path}: |y - r| / |y_hat - y| / |y_hat - r| [mm], "
                      + ", ".join(f"seed {r['seed']} {r['true_vs_reference_mm']:.2f} / "
                                  f"{r['estimate_vs_true_mm']:.2f} / "
                                  f"{r['estimate_vs_reference_mm']:.2f}" for r in runs),
                      flush=True)
    wall_s = time.perf_counter() - t0
    print(f"{wall_s:.0f} s in all")
    if args.json:
        doc = {"data": SHIPPED_DATA, "seed": seed, "seeds": args.seeds, "plant": args.plant,
               "data_plant": args.data_plant,
               "wall_s": wall_s, "rows": rows}
        Path(args.json).write_text(json.dumps(doc, indent=2) + "\n")


if __name__ == "__main__":
    main()
