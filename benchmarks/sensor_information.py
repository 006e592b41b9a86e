"""How well could any regressor read the position from what the controller sees? (issue 3)

Run from the repository root: ``python3 benchmarks/sensor_information.py --json OUT``
(options: ``--train-repeats R``, ``--test-repeats R``, ``--features D ...``,
``--sensor-lags L ...``, ``--command-ema-s TAU ...``, ``--variants NAME ...``,
``--weights W ...``, ``--closed-loop W``, ``--seeds S ...``; on a log of your own rig
``--data FILE`` with ``--test-share F``, see below).

Table 1's goal of 1 mm needs a running estimate closer than 1 mm (estimate_error.py).
The controller has the sensors l_t and the commands it sent; the models also feed back
their own past predictions, which carry nothing the first two did not. This script
fits a regressor far larger than the paper's networks to exactly that information and
asks how close it gets to y_{t+1} on plants it has not seen:

    features x_t = [l_{t-L} for L in --sensor-lags (SENSOR_LAGS: l_t alone),
                    u_t, u_{t-1}, u_{t-2}, u_{t-4}, ..., u_{t-128},   (COMMAND_LAGS)
                    running means of u for --command-ema-s (COMMAND_EMA_S: none)]
    y_hat_{t+1} = W [tanh(A z_t + c), z_t, 1],   z_t = x_t standardised

with A (D, features) and c drawn once (seed 0; random features) and W by ridge
regression (RIDGE), fitted on every sample of ``data.collect(R, TRAIN_SEED)``. The test
repeats, ``data.collect(R, TEST_SEED)``, have other noise, drift and random stage 3 of
the excitation, but stages 1 and 2 are the same in every repeat (excitation.py), so
only stage 3 is scored, from COMMAND_LAGS[-1] samples after its start (the whole
command history then unseen in training) to its end, before the return ramp. No loads.
Each twin variant changes the sensors of both data sets: the defaults, no drift, no
white noise, neither (``--variants`` runs the named ones alone). Reported: the RMSE of
the Euclidean error on those test samples [mm], per variant and D. It is not a bound (a
better regressor could do better); it is scored open loop, on the excitation, not on
Table 1's paths in closed loop. Beside it, the shipped models (``--weights``) run
freely over each test repeat as the controller's estimator does (train.free_run: alpha
from their own predictions, sensors read afresh), scored on the same samples; they were
trained on the default sensors, with loads. With ``--closed-loop W`` the model W also
tracks Table 1's paths (the defaults of ``nlsoft-min track``, each variant's twin), and
the largest reader, fed the same sensors and commands, is scored on those runs beside
W's own estimate, after the ramp and the lags: whether the information for a 1 mm
estimate is there on the paths.

``--sensor-lags L ...`` gives the reader the sensors of past samples too, l_{t-L} for
each L (0 to max(COMMAND_LAGS), so that the scored samples keep their history): whether
the sensors' history, averaging their white noise, would let it read the tip better.
``--command-ema-s TAU ...`` also gives it running means of the commands with those time
constants (command_emas): memory longer than the lags' 1.07 s, as the twin's creep
(relaxation times 2 s and 15 s) has.

``--data FILE`` asks the same of a log of one's own rig (a CSV or npz that
``nlsoft-min train`` reads) instead of the twin: the last ``--test-share`` of its
episodes (of its rows, if it is one episode) is the test part, and ``--weights`` (none
by default) are run freely over it. Every sample with the lags' history is scored, or
those from ``--score-from-s`` to ``--score-to-s`` seconds into each episode: a log of
the three-stage excitation repeats stages 1 and 2 in every repeat, so score stage 3
alone (``--score-from-s 41.07 --score-to-s 59``), whose commands training has not seen.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import NamedTuple

import numpy as np
from estimate_error import rms_mm

from nlsoft_min import data, load_model
from nlsoft_min.cli import MAX_REPEATS, OneLineParser
from nlsoft_min.errors import InputError
from nlsoft_min.excitation import STAGE1_SWEEP_S, STAGE2_S, STAGE3_S
from nlsoft_min.experiments import PATHS, plant_params, run_path
from nlsoft_min.files import atomic_open, check_writable
from nlsoft_min.plant import DT_S
from nlsoft_min.train import free_run
from nlsoft_min.trajectories import RAMP_S

ROOT = Path(__file__).resolve().parent.parent

COMMAND_LAGS = (0, 1, 2, 4, 8, 16, 32, 64, 128)  # samples back; 128 = 1.07 s at 120 Hz
SENSOR_LAGS = (0,)  # samples back of the sensors fed to the reader (--sensor-lags)
COMMAND_EMA_S = ()  # time constants [s] of the commands' running means (--command-ema-s)
RIDGE = 1e-2  # ridge weight on the standardised features
MAX_FEATURES = 5000  # normal equations (D + 30, D + 30) by default, float64: 200 MB at 5000
MAX_LOG_S = 3600.0  # longest time into an episode, or time constant, taken [s]: an hour
TRAIN_SEED, TEST_SEED = 11, 12  # the collect() seeds, neither is a shipped data set's
STAGE3_START = int(round((2 * STAGE1_SWEEP_S + STAGE2_S) / DT_S))  # sample in a repeat
STAGE3_STOP = STAGE3_START + int(round(STAGE3_S / DT_S))
SCORED = (STAGE3_START + max(COMMAND_LAGS), STAGE3_STOP)  # samples of a test repeat scored
VARIANTS = {  # twin parameters (plant_params overrides) of both data sets
    "default sensors": [],
    "no drift": ["sensor_drift=0"],
    "no white noise": ["sensor_noise=0"],
    "neither": ["sensor_drift=0", "sensor_noise=0"],
}


class Inputs(NamedTuple):
    """What the reader is fed besides COMMAND_LAGS: the sensors' lags [samples] and the
    time constants [s] of the commands' running means."""

    sensor_lags: tuple = SENSOR_LAGS
    command_ema_s: tuple = COMMAND_EMA_S


DEFAULT_INPUTS = Inputs()  # l_t and the lagged commands alone

def command_emas(u_rad, taus_s):
    """The running means (T, m) of the commands u_rad (T, m) of one episode, one per time
    constant tau [s]: e_t = e_{t-1} + (1 - exp(-dt / tau)) (u_t - e_{t-1}), e_0 = u_0.
    (The twin's creep relaxes with 2 s and 15 s, longer than the lags.)"""
    out = []
    for tau_s in taus_s:
        a = 1.0 - np.exp(-DT_S / tau_s)
        e = np.empty_like(u_rad)  # (T, m)
        e[0] = u_rad[0]
        for t in range(1, len(u_rad)):
            e[t] = e[t - 1] + a * (u_rad[t] - e[t - 1])
        out.append(e)
    return out


def reader_inputs(sensors, u_rad, t, inputs: Inputs = DEFAULT_INPUTS):
    """x_t (M, features) of the rows t (M,) of one episode's sensors (T, w) and commands
    (T, m): the lagged sensors (l_t alone by default), the lagged commands and the
    commands' running means (none by default)."""
    return np.concatenate([sensors[t - lag] for lag in inputs.sensor_lags]
                          + [u_rad[t - lag] for lag in COMMAND_LAGS]
                          + [e[t] for e in command_emas(u_rad, inputs.command_ema_s)], axis=1)


def features(dataset: data.Dataset, first: int = max(COMMAND_LAGS), stop: int | None = None,
             inputs: Inputs = DEFAULT_INPUTS):
    """(x_t, y_{t+1}) of the samples t = first .. stop-1 of each episode (all of them
    with COMMAND_LAGS of history and a next sample by default)."""
    xs, ys = [], []
    for a, b in dataset.episodes():
        t = np.arange(first, min(b - a - 1, b - a if stop is None else stop))  # (M,) in it
        xs.append(reader_inputs(dataset.sensors[a:b], dataset.u_rad[a:b], t, inputs))
        ys.append(dataset.position_mm[a + t + 1])
    return np.concatenate(xs), np.concatenate(ys)


def fit(train, D: int):
    """The random-feature ridge regressor with D tanh features fitted on ``train``
    (X, Y); returns its prediction function x (M, features) -> y_hat (M, n) [mm]."""
    X, Y = train
    mean, std = X.mean(axis=0), X.std(axis=0) + 1e-12
    rng = np.random.default_rng(0)
    A = rng.normal(size=(X.shape[1], D)) / np.sqrt(X.shape[1])  # (features, D)
    c = rng.uniform(-1.0, 1.0, D)  # (D,)

    def phi(x):
        z = (x - mean) / std
        return np.concatenate([np.tanh(np.dot(z, A) + c), z, np.ones((len(z), 1))], axis=1)

    G, b = 0.0, 0.0  # normal equations, summed in blocks to bound the memory
    for rows in np.array_split(np.arange(len(X)), max(1, len(X) // 20000)):
        P = phi(X[rows])
        G, b = G + np.dot(P.T, P), b + np.dot(P.T, Y[rows])
    W = np.linalg.solve(G + RIDGE * np.eye(len(G)), b)
    return lambda x: np.dot(phi(x), W)


def free_run_rmse(model, dataset: data.Dataset, first: int, stop: int | None) -> float:
    """RMSE [mm] of ``model`` run freely over each episode, on its samples first .. stop-1
    (to the end if stop is None)."""
    stop = np.inf if stop is None else stop
    X, Y, t_index = data.windows(dataset, model.n_d, model.d_d)
    starts = np.array([a for a, _ in dataset.episodes()])
    k = t_index - starts[np.searchsorted(starts, t_index, side="right") - 1]  # (M,) in episode
    e = free_run(model, X, Y, t_index) - Y  # (M, n)
    return rms_mm(e[(k >= first) & (k < stop)])


def closed_loop(reader, model, params, seeds, inputs: Inputs = DEFAULT_INPUTS) -> list:
    """``model`` tracks Table 1's paths on a twin of ``params``; per run, the RMSE [mm]
    of the reader's (fed ``inputs``) and of the model's own estimate of y_{k+1}, on the
    same samples."""
    first = max(int(round(RAMP_S / DT_S)), max(COMMAND_LAGS))
    runs = []
    for path in PATHS:
        for seed in seeds:
            run = run_path(model, path, seed, params)
            t = np.arange(first, len(run["u_rad"]))  # (M,) row k: l_k, u_k -> y_{k+1}
            y = run["position_mm"][t]
            runs.append({"path": path, "seed": seed,
                         "reader_rmse_mm": rms_mm(reader(reader_inputs(
                             run["sensors"], run["u_rad"], t, inputs)) - y),
                         "model_estimate_rmse_mm": rms_mm(run["y_hat_mm"][t] - y),
                         "tracking_rmse_mm": rms_mm(y - run["reference_mm"][t])})
    return runs


def split_log(dataset: data.Dataset, share: float):
    """(train, test): the last ``share`` of the episodes, or of the rows of a log that
    is one episode; InputError if either part holds no sample with the lags' history."""
    episodes = dataset.episodes()
    if len(episodes) >= 2:
        cut = episodes[-min(len(episodes) - 1, max(1, round(share * len(episodes))))][0]
    else:
        cut = int(round((1.0 - share) * len(dataset)))
    parts = [data.Dataset(dataset.t_s[a:b], dataset.u_rad[a:b], dataset.sensors[a:b],
                          dataset.position_mm[a:b]) for a, b in ((0, cut), (cut, len(dataset)))]
    for what, part in zip(("training", "test"), parts):
        if not any(b - a > max(COMMAND_LAGS) + 1 for a, b in part.episodes()):
            raise InputError(f"the {what} part holds no episode longer than "
                             f"{max(COMMAND_LAGS) + 1} samples (the commands' lags): use a "
                             "longer log or another --test-share")
    return parts


def twin_cases(args):
    """(name, twin overrides, training set, test set, first, stop) per sensor variant
    (those of ``args.variants``, all by default)."""
    for name in VARIANTS if args.variants is None else args.variants:
        overrides = VARIANTS[name]
        params = plant_params(overrides)
        yield (name, overrides, data.collect(args.train_repeats, TRAIN_SEED, params),
               data.collect(args.test_repeats, TEST_SEED, params), *SCORED)


def main() -> None:
    ap = OneLineParser(description=__doc__.splitlines()[0])
    ap.add_argument("--train-repeats", type=int, default=40)
    ap.add_argument("--test-repeats", type=int, default=8)
    ap.add_argument("--features", type=int, nargs="+", default=[0, 50, 200, 1000],
                    help="numbers D of random tanh features (0: linear regression)")
    ap.add_argument("--sensor-lags", type=int, nargs="+", default=list(SENSOR_LAGS),
                    metavar="L",
                    help="feed the reader the sensors l_{t-L} of each of these lags "
                         f"(samples, 0 to {max(COMMAND_LAGS)}; default: l_t alone)")
    ap.add_argument("--command-ema-s", type=float, nargs="+", default=list(COMMAND_EMA_S),
                    metavar="TAU",
                    help="also feed the reader running means of the commands with these "
                         "time constants [s] (default: none)")
    ap.add_argument("--variants", nargs="+", metavar="NAME",
                    help="the twin's sensor variants to run (default: all, "
                         + ", ".join(f"'{v}'" for v in VARIANTS) + ")")
    ap.add_argument("--weights", nargs="*",
                    help="models to run freely over the test repeats (default: the shipped "
                         "three on the twin, none with --data)")
    ap.add_argument("--data", metavar="FILE", help="a log of your own rig instead of the twin")
    ap.add_argument("--test-share", type=float, default=0.2,
                    help="with --data: the share of the log that is the test part")
    ap.add_argument("--score-from-s", type=float, default=0.0,
                    help="with --data: score the samples this far into each episode on [s]")
    ap.add_argument("--score-to-s", type=float,
                    help="with --data: and up to this far into each episode [s]")
    ap.add_argument("--closed-loop", metavar="W",
                    help="also let W track Table 1's paths and score the largest reader on "
                         "its runs beside W's own estimate")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1],
                    help="twin seeds of the closed-loop runs")
    ap.add_argument("--json", help="write the report here")
    ap.run(run)


def run(args) -> None:
    """The measurement main() describes, on the twin or on ``args.data``."""
    if args.data is not None and args.closed_loop:
        raise InputError("--closed-loop runs on the twin: not with --data")
    if not 0.0 < args.test_share < 1.0:
        raise InputError(f"--test-share {args.test_share}: must lie between 0 and 1")
    bad = [D for D in args.features if not 0 <= D <= MAX_FEATURES]
    if bad:
        raise InputError(f"--features {bad[0]}: a number of features from 0 to {MAX_FEATURES} "
                         "(the normal equations grow as its square)")
    for option, repeats in (("--train-repeats", args.train_repeats),
                            ("--test-repeats", args.test_repeats)):
        if not 1 <= repeats <= MAX_REPEATS:
            raise InputError(f"{option} {repeats}: from 1 to {MAX_REPEATS} (each is 60 s of "
                             "the twin)")
    for option, seconds in (("--score-from-s", args.score_from_s),
                            ("--score-to-s", args.score_to_s)):
        if seconds is not None and not 0.0 <= seconds <= MAX_LOG_S:
            raise InputError(f"{option} {seconds}: a time into the episode, from 0 to "
                             f"{MAX_LOG_S:g} s")
    bad = [lag for lag in args.sensor_lags if not 0 <= lag <= max(COMMAND_LAGS)]
    if bad:
        raise InputError(f"--sensor-lags {bad[0]}: a sensor lag lies between 0 and "
                         f"{max(COMMAND_LAGS)} samples (the commands' longest lag)")
    if len(set(args.sensor_lags)) < len(args.sensor_lags):
        raise InputError(f"--sensor-lags {' '.join(map(str, args.sensor_lags))}: "
                         "name each lag once")
    bad = [tau for tau in args.command_ema_s if not 0.0 < tau <= MAX_LOG_S]
    if bad:
        raise InputError(f"--command-ema-s {bad[0]}: a time constant > 0 and at most "
                         f"{MAX_LOG_S:g} s")
    if args.json:
        check_writable(f"--json {args.json}", args.json)  # before the work, not after it
    if args.variants is not None:
        if args.data is not None:
            raise InputError("--variants chooses the twin's sensors: not with --data")
        unknown = [v for v in args.variants if v not in VARIANTS]
        if unknown:
            raise InputError(f"--variants {unknown[0]!r}: no such variant (choose from "
                             + ", ".join(repr(v) for v in VARIANTS) + ")")
    first = max(max(COMMAND_LAGS), int(round(args.score_from_s / DT_S)))
    stop = None if args.score_to_s is None else int(round(args.score_to_s / DT_S))
    if stop is not None and stop <= first:
        raise InputError(f"--score-to-s {args.score_to_s}: must lie after --score-from-s and "
                         f"the {max(COMMAND_LAGS) * DT_S:.2f} s of the commands' lags")
    if args.weights is None:
        args.weights = [] if args.data is not None else [
            str(ROOT / "weights" / f"{m}.json") for m in ("fc", "gru", "lstm")]
    models = {Path(w).stem: load_model(w) for w in args.weights}
    t0 = time.perf_counter()
    if args.data is not None:
        train_data, test_data = split_log(data.load(args.data), args.test_share)
        cases = [(Path(args.data).name, None, train_data, test_data, first, stop)]
    else:
        cases = twin_cases(args)
    rows = []
    for name, overrides, train_data, test_data, first, stop in cases:
        inputs = Inputs(tuple(args.sensor_lags), tuple(args.command_ema_s))
        train = features(train_data, inputs=inputs)
        test = features(test_data, first, stop, inputs)
        if len(test[0]) == 0:
            raise InputError(f"{name}: no test sample lies in the scored range")
        readers = {D: fit(train, D) for D in args.features}
        rmse = {D: rms_mm(reader(test[0]) - test[1]) for D, reader in readers.items()}
        free = {key: free_run_rmse(m, test_data, first, stop) for key, m in models.items()}
        row = {"variant": name, "plant": overrides, "test_rmse_mm": rmse,
               "free_run_rmse_mm": free}
        print(f"{name}: test RMSE [mm] " + ", ".join(f"D = {D} {v:.3f}" for D, v in rmse.items())
              + ("; free run " + ", ".join(f"{key} {v:.3f}" for key, v in free.items())
                 if free else ""), flush=True)
        if args.closed_loop:
            D = max(args.features)
            row["closed_loop"] = {"weights": args.closed_loop, "features": D,
                                  "runs": closed_loop(readers[D], load_model(args.closed_loop),
                                                      plant_params(overrides), args.seeds,
                                                      inputs)}
            for r in row["closed_loop"]["runs"]:
                print(f"  {r['path']}, seed {r['seed']}: reader (D = {D}) "
                      f"{r['reader_rmse_mm']:.3f}, the model's estimate "
                      f"{r['model_estimate_rmse_mm']:.3f}, tracking {r['tracking_rmse_mm']:.3f}",
                      flush=True)
        rows.append(row)
    wall_s = time.perf_counter() - t0
    print(f"{wall_s:.0f} s in all")
    if args.json:
        doc = {"command_lags": COMMAND_LAGS, "sensor_lags": args.sensor_lags,
               "command_ema_s": args.command_ema_s, "ridge": RIDGE, "wall_s": wall_s,
               "rows": rows}
        if args.data is not None:
            doc.update({"data": args.data, "test_share": args.test_share,
                        "scored_samples_of_each_episode": [first, stop]})
        else:
            doc.update({"train_seed": TRAIN_SEED, "test_seed": TEST_SEED,
                        "test_samples_of_each_repeat": list(SCORED),
                        "train_repeats": args.train_repeats,
                        "test_repeats": args.test_repeats})
        with atomic_open(args.json) as f:
            f.write(json.dumps(doc, indent=2) + "\n")


if __name__ == "__main__":
    main()
