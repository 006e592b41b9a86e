"""Golden recordings: the NumPy controller's commands, replayed by every runtime.

``record`` runs one closed-loop episode on the twin per model (fc, gru, lstm) and
derivative mode, with the NumPy controller, and stores per step the sensors it read,
the reference and the command it sent, in ``tests/golden/MODEL_MODE.json`` (plain
JSON with the weights and settings inside, so MicroPython's json reads it alone).
Each episode (EPISODE_S) follows the Eight, has the paper's 137 g load hung on and an
electromagnetic-interference window, and ends on two targets far up in the workspace
that drive a servo into its limit. It uses a weak barrier (GOLDEN_BARRIER_S)
so that the commands reach the limits and the projection onto them is exercised.

``verify`` replays the recorded sensors and references, open loop (the recording
closes the loop), through
  (a) nlsoft_min,
  (b) micropython/nlsoft under CPython with numpy (``python3 micropython/replay.py``),
  (c) micropython/nlsoft under the real MicroPython interpreter (mpvm), whose
      backend there is the pure-Python one,
and reports max |u - u_recorded| per runtime, which must be <= TOLERANCE_RAD (and, for
each step started from the recorded state, ``step_deviation``, the same figure without
the growth the replay's own feedback can add); and the
float32 deviation, nlsoft_min computing in float32, the arithmetic of an ESP32's
single-precision floats, two ways: per step from the same history (held to
FLOAT32_TOLERANCE_RAD) and over the free-running replay (reported: there the solver's
discontinuities can grow any perturbation, see ``float32_step_deviation``).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from nlsoft_min import mpvm
from nlsoft_min.controller import Controller, ControllerConfig
from nlsoft_min.derivatives import MODES
from nlsoft_min.errors import InputError
from nlsoft_min.experiments import LOAD_G, run_path
from nlsoft_min.files import MICROPYTHON_DIR, ROOT, atomic_open, check_folder
from nlsoft_min.model import (
    FLOAT32_MAX,
    M_INPUTS,
    N_OUTPUTS,
    W_SENSORS,
    is_numbers,
    load_model,
    model_from_dict,
    model_to_dict,
    reject_constant,
)
from nlsoft_min.plant import DT_S
from nlsoft_min.trajectories import Y0_PER_Y2, eight
from nlsoft_min.trajectories import Path as RefPath

GOLDEN_DIR = ROOT / "tests" / "golden"
MODELS = ("fc", "gru", "lstm")
FORMAT = "nlsoft-min-golden"
SEED = 3  # the twin's noise seed of every episode
EIGHT_S = 2.0  # [s] of the Eight (ramp-in included), then the two far targets
# Far targets [mm] from the neutral point (y1, y2), y0 on the surface; each held
# FAR_HOLD_S. Both lie inside the models' trained output range but beyond what the
# servos reach, so the commands run into their limits.
FAR_TARGETS_MM = ((12.0, 22.0), (-14.0, 24.0))
FAR_HOLD_S = 0.55
EPISODE_S = EIGHT_S + len(FAR_TARGETS_MM) * FAR_HOLD_S  # 3.1 s, 371 control steps
EVENTS = ((0.75, "load_g", LOAD_G), (2.0, "load_g", 0.0),  # (t_s, twin parameter, value)
          (1.25, "em_disturbance", 0.05), (1.75, "em_disturbance", 0.0))
GOLDEN_BARRIER_S = 1e-4  # weak (the default, 3, keeps off the limits; the authors' script: 1e-20)
TOLERANCE_RAD = 1e-9  # every runtime against the recording, double precision
FLOAT32_TOLERANCE_RAD = 1e-3  # float32 against float64 (an RX-64 step is ~5e-3 rad)
CONFIG_KEYS = ("N", "N1", "N2", "Nc", "Q", "Lam", "s", "eps", "mode", "iterations",
               "u_min_rad", "u_max_rad", "sensor_range")
RUNTIMES = ("nlsoft_min", "micropython-cpython", "micropython-mp")
# MicroPython heap of a replay (micropython/replay.py collects every few steps).
REPLAY_HEAP_BYTES = 8 * 1024 * 1024


def golden_path(neutral_mm) -> RefPath:
    """The episode's reference: the Eight, then the far targets, each held."""
    y_0 = np.asarray(neutral_mm, dtype=float)
    pieces = [eight(y_0, seconds=EIGHT_S).positions_mm]
    for dy1, dy2 in FAR_TARGETS_MM:
        target = y_0 + np.array([Y0_PER_Y2 * dy2, dy1, dy2])  # (3,) y0 on the surface
        pieces.append(np.tile(target, (int(round(FAR_HOLD_S / DT_S)), 1)))
    return RefPath("golden", np.concatenate(pieces), DT_S)


def golden_config(mode: str) -> ControllerConfig:
    return ControllerConfig(mode=mode, s=GOLDEN_BARRIER_S)


def _plain(value):
    """Config values as JSON: tuples and numpy scalars to lists and floats."""
    if isinstance(value, (tuple, list, np.ndarray)):
        return [_plain(v) for v in value]
    if isinstance(value, (np.floating, float)):
        return float(value)
    return value


def record_episode(name: str, mode: str, weights_dir) -> dict:
    """One closed-loop episode of model ``name`` with derivative mode ``mode``."""
    path = Path(weights_dir) / f"{name}.json"
    model = load_model(path)
    config = golden_config(mode)
    run = run_path(model, golden_path, SEED, config=config, events=EVENTS)
    if run["faults"] or not np.all(np.isfinite(run["u_rad"])):
        raise RuntimeError(f"golden episode {name}/{mode} faulted")
    return {
        "format": FORMAT, "model": name, "mode": mode, "seed": SEED,
        "steps": len(run["u_rad"]), "dt_s": DT_S,
        "events": [list(e) for e in EVENTS],
        "config": {key: _plain(getattr(config, key)) for key in CONFIG_KEYS},
        "weights": model_to_dict(model),
        "u0_rad": _plain(run["u0_rad"]), "y0_mm": _plain(run["y0_mm"]),
        "reference_mm": run["reference_mm"].tolist(),  # row k: y_ref of sample k+1
        "sensors": run["sensors"].tolist(),  # row k: l_k, read before u_k
        "u_rad": run["u_rad"].tolist(),  # row k: u_k
        "y_hat_mm": run["y_hat_mm"].tolist(),  # row k: y_hat_{k+1}, the estimate after step k
    }


def record(out_dir=GOLDEN_DIR, weights_dir=ROOT / "weights", log=None) -> list:
    """Record every model and mode into out_dir; returns the files written."""
    out_dir = check_folder(out_dir, out_dir)
    docs = {}
    for name in MODELS:
        if not (Path(weights_dir) / f"{name}.json").is_file():
            raise InputError(f"{Path(weights_dir) / f'{name}.json'}: no such weights file")
    for name in MODELS:
        for mode in MODES:
            docs[f"{name}_{mode}.json"] = record_episode(name, mode, weights_dir)
            if log:
                log(f"recorded {name}/{mode}: {docs[f'{name}_{mode}.json']['steps']} steps")
    written = []
    for filename, doc in docs.items():  # written only when every episode ran
        with atomic_open(out_dir / filename) as f:
            f.write(json.dumps(doc, allow_nan=False) + "\n")
        written.append(out_dir / filename)
    return written


def read(path) -> dict:
    """A golden file, checked enough to replay; InputError naming it otherwise (its
    settings as ControllerConfig checks them: N at most controller.MAX_HORIZON, say)."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text(), parse_constant=reject_constant)
    except OSError as e:
        raise InputError(f"{path}: cannot read golden file ({e.strerror})") from None
    except ValueError as e:
        raise InputError(f"{path}: not valid JSON ({e})") from None
    except RecursionError:
        raise InputError(f"{path}: not a golden file (JSON nested too deeply)") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise InputError(f"{path}: not an nlsoft-min golden file (no \"format\": \"{FORMAT}\")")
    for key in ("model", "mode", "config", "weights", "u0_rad", "y0_mm", "reference_mm",
                "sensors", "u_rad", "y_hat_mm"):
        if key not in doc:
            raise InputError(f"{path}: missing key '{key}'")
    config = doc["config"]
    if not isinstance(config, dict) or set(config) != set(CONFIG_KEYS):
        raise InputError(f"{path}: config must hold exactly {', '.join(CONFIG_KEYS)}")
    try:
        recorded = ControllerConfig(**settings(config))
    except (InputError, TypeError, ValueError) as e:
        raise InputError(f"{path}: config: {e}") from None
    if recorded.Nc != 1:  # set_recorded_state needs it
        raise InputError(f"{path}: config: Nc = {recorded.Nc}: a golden recording needs "
                         "Nc = 1 (its warm start is not recorded)")
    if model_from_dict(doc["weights"], f"{path}: weights").carry_state:
        raise InputError(f"{path}: weights: a carry_state model; the controller does not "
                         "support those yet")
    T = len(doc["sensors"]) if isinstance(doc["sensors"], list) else 0
    if T == 0:
        raise InputError(f"{path}: 'sensors' must be a list of the recorded steps")
    shapes = {"u0_rad": (M_INPUTS,), "y0_mm": (N_OUTPUTS,), "sensors": (T, W_SENSORS),
              "reference_mm": (T, N_OUTPUTS), "u_rad": (T, M_INPUTS), "y_hat_mm": (T, N_OUTPUTS)}
    for key, shape in shapes.items():
        if not is_numbers(doc[key]):  # np.array would take text, null and true too
            raise InputError(f"{path}: '{key}' is not an array of numbers")
        try:
            a = np.array(doc[key], dtype=float)
        except (TypeError, ValueError, OverflowError):  # ragged, a huge integer
            raise InputError(f"{path}: '{key}' is not an array of numbers") from None
        if a.shape != shape:
            raise InputError(f"{path}: '{key}' has shape {a.shape}, expected {shape}")
        rows = a.reshape(len(a), -1)  # (T, width); a 1-D array: one value per row
        if not np.all(np.isfinite(a)):  # NaN and Infinity are refused as JSON is read
            raise InputError(f"{path}: '{key}' holds a number beyond float64's range in row "
                             f"{_first_row(~np.isfinite(rows))}")
        if np.any(np.abs(a) > FLOAT32_MAX):  # verify replays it in float32 too
            raise InputError(f"{path}: '{key}' holds a value beyond float32's range "
                             f"(+/-3.4e38) in row {_first_row(np.abs(rows) > FLOAT32_MAX)}")
    if doc.get("steps", T) != T:
        raise InputError(f"{path}: {T} recorded steps, but 'steps' says {doc['steps']!r}")
    try:  # the start pose and position, checked as a replay will use them
        controller(doc)
    except InputError as e:
        raise InputError(f"{path}: {e}") from None
    return doc


def _first_row(mask) -> int:
    """The first row of ``mask`` (T, width) with a True in it."""
    return int(np.flatnonzero(np.any(mask, axis=1))[0])


def window(reference_mm, k: int, N: int):
    """Rows k .. k+N-1 of the recorded references (y_ref of samples k+1 .. k+N), the
    last one repeated past the end, as ``trajectories.Path.window``."""
    last = len(reference_mm) - 1
    return [reference_mm[min(k + i, last)] for i in range(N)]


def replay(doc, steps: int | None = None, dtype=np.float64):
    """The commands (T, 2) nlsoft_min computes from the recorded sensors and references."""
    ctl = controller(doc, dtype)
    sensors = doc["sensors"][:steps]
    u = np.zeros((len(sensors), 2))
    for k, l_k in enumerate(sensors):
        u[k] = ctl.step(l_k, window(doc["reference_mm"], k, ctl.config.N))
    return u


CONTROLLER_STATE = ("u_last", "u_past", "y_past", "y_hat", "U", "l_last")  # what step() reads


def set_recorded_state(ctl, doc, k: int) -> None:
    """Put the controller in the state the recording had before step k: past commands
    from u_rad, past estimates from y_hat_mm, the reset pose before the first (Nc = 1:
    the warm start U is then the last command). micropython/replay.py mirrors it."""
    if ctl.config.Nc != 1:
        raise ValueError("a recorded state needs Nc = 1 (the warm start is not recorded)")
    u_hist = [doc["u_rad"][k - 1 - i] if k - 1 - i >= 0 else doc["u0_rad"]
              for i in range(ctl.u_past.shape[0])]
    y_hist = [doc["y_hat_mm"][k - 1 - i] if k - 1 - i >= 0 else doc["y0_mm"]
              for i in range(ctl.y_past.shape[0])]
    dtype = ctl.model.dtype
    ctl.u_past = np.array(u_hist, dtype=dtype)  # (n_d - 1, m)
    ctl.y_past = np.array(y_hist, dtype=dtype)  # (d_d, n)
    ctl.u_last = np.array(u_hist[0], dtype=dtype)
    ctl.y_hat = np.array(y_hist[0], dtype=dtype)
    ctl.U = np.array(u_hist[0], dtype=dtype)
    ctl.l_last = np.array(doc["sensors"][k - 1], dtype=dtype) if k > 0 else None


def step_deviation(doc, steps: int | None = None) -> float:
    """max |u - u_recorded| [rad] of single steps, each from the recorded state
    (``set_recorded_state``): the arithmetic's own difference, without the growth a
    free replay's feedback through the controller's state can add."""
    ctl = controller(doc)
    worst = 0.0
    for k, l_k in enumerate(doc["sensors"][:steps]):
        set_recorded_state(ctl, doc, k)
        u = ctl.step(l_k, window(doc["reference_mm"], k, ctl.config.N))
        worst = max(worst, float(np.max(np.abs(u - np.array(doc["u_rad"][k])))))
    return worst


def float32_side_by_side(doc, synced=CONTROLLER_STATE, steps: int | None = None):
    """Per step, max |u_float32 - u_float64| [rad] and max |y_hat_float32 - y_hat_float64|
    [mm]: a float64 and a float32 controller on the recorded inputs, the float32 one
    handed the float64 one's ``synced`` state attributes (rounded to float32) before each
    step. Returns two lists."""
    c64, c32 = controller(doc, np.float64), controller(doc, np.float32)
    du, dy = [], []
    for k, l_k in enumerate(doc["sensors"][:steps]):
        for name in synced:
            value = getattr(c64, name)
            setattr(c32, name, None if value is None else np.array(value, dtype=np.float32))
        ref = window(doc["reference_mm"], k, c64.config.N)
        du.append(float(np.max(np.abs(c32.step(l_k, ref) - c64.step(l_k, ref)))))
        dy.append(float(np.max(np.abs(c32.y_hat - c64.y_hat))))
    return du, dy


def float32_step_deviation(doc, steps: int | None = None) -> float:
    """max |u_float32 - u_float64| [rad] of single control steps from the same history.

    ``float32_side_by_side`` with the whole state handed over before each step, so the
    difference is what float32 arithmetic does to one step, not the divergence of
    two runs that a discontinuous solver (line search, Levenberg ladder, relu kinks in a
    stencil) can grow from any perturbation; ``replay(doc, dtype=np.float32)`` measures
    that one.
    """
    return max(float32_side_by_side(doc, CONTROLLER_STATE, steps)[0], default=0.0)


def settings(config_doc) -> dict:
    """A recording's "config" as ControllerConfig keyword arguments (JSON lists to tuples)."""
    return {k: (tuple(v) if isinstance(v, list) else v) for k, v in config_doc.items()}


def controller(doc, dtype=np.float64) -> Controller:
    """The recording's controller (its weights and settings, in ``dtype``), reset at its
    start."""
    ctl = Controller(model_from_dict(doc["weights"], "golden weights", dtype=dtype),
                     ControllerConfig(**settings(doc["config"])))
    ctl.reset(doc["u0_rad"], doc["y0_mm"])
    return ctl


def _deviation(u, doc) -> float:
    return float(np.max(np.abs(np.asarray(u) - np.asarray(doc["u_rad"][:len(u)]))))


def _micropython_cpython(files, steps):
    """Replay through micropython/nlsoft under CPython: {file name: result line}."""
    # absolute: replay.py runs in micropython/, where a path relative to here is not
    cmd = [sys.executable, "replay.py"] + [str(Path(f).resolve()) for f in files]
    if steps is not None:
        cmd += ["--steps", str(steps)]
    done = subprocess.run(cmd, cwd=MICROPYTHON_DIR, capture_output=True, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"micropython/replay.py under CPython failed:\n{done.stderr}")
    return _results(done.stdout)


def _micropython_mp(files, steps):
    """Replay through micropython/nlsoft under the real MicroPython: {file name: result}.

    One interpreter per file and part, the free replay or the per-step one (a fresh
    heap, as on a board), as many at once as there are cores.
    """
    board = mpvm.board_files(MICROPYTHON_DIR / "nlsoft", "/board/nlsoft")
    board["/board/replay.py"] = (MICROPYTHON_DIR / "replay.py").read_text()

    def one(job):
        f, part = job
        vm_files = dict(board)
        vm_files[f"/golden/{Path(f).name}"] = Path(f).read_text()
        code = ("import asyncio, replay\nasyncio.create_task(replay.main_async("
                f"[{f'/golden/{Path(f).name}'!r}], {steps!r}, ({part!r},)))\n")
        return _results(mpvm.run(code, vm_files, heap_bytes=REPLAY_HEAP_BYTES,
                                 timeout_s=3600.0))

    results = {}
    jobs = [(f, part) for f in files for part in ("free", "step")]
    with ThreadPoolExecutor(max_workers=os.cpu_count() or 1) as pool:
        for lines in pool.map(one, jobs):
            for name, line in lines.items():
                results.setdefault(name, {}).update(line)
    both = ("max_abs_du_rad", "step_max_abs_du_rad")  # a file missing a part is missing
    return {name: r for name, r in results.items()
            if "error" in r or all(k in r for k in both)}


def _results(stdout: str) -> dict:
    out = {}
    for line in stdout.splitlines():
        if line.startswith("{"):
            doc = json.loads(line)
            out[doc["file"]] = doc
    return out


def recorded_files() -> list:
    """The golden files in GOLDEN_DIR, what ``verify`` replays when given none."""
    return sorted(GOLDEN_DIR.glob("*.json"))


def verify(files=None, steps: int | None = None, runtimes=RUNTIMES, float32: bool = True,
           log=None) -> dict:
    """Replay golden files through the runtimes; the JSON of ``nlsoft-min golden verify``."""
    files = recorded_files() if files is None else [Path(f) for f in files]
    if not files:
        raise InputError(f"{GOLDEN_DIR}: no golden files: run nlsoft-min golden record")
    unknown = sorted(set(runtimes) - set(RUNTIMES))
    if unknown:
        raise InputError(f"unknown runtime {unknown[0]!r}: choose from {', '.join(RUNTIMES)}")
    names = [f.name for f in files]
    for f in files:  # the report keys its episodes by file name
        if names.count(f.name) > 1:
            raise InputError(f"{f}: another golden file given has the name {f.name}")
    docs = {f.name: read(f) for f in files}
    episodes = {name: {"model": d["model"], "mode": d["mode"],
                       "steps": len(d["sensors"][:steps]), "max_abs_du_rad": {}}
                for name, d in docs.items()}
    if "nlsoft_min" in runtimes:
        for name, doc in docs.items():
            t0 = time.perf_counter()
            episodes[name]["max_abs_du_rad"]["nlsoft_min"] = _deviation(replay(doc, steps), doc)
            episodes[name].setdefault("step_max_abs_du_rad", {})["nlsoft_min"] = \
                step_deviation(doc, steps)
            if log:
                log(f"nlsoft_min {name}: {time.perf_counter() - t0:.1f} s")
    if float32:
        for name, doc in docs.items():
            episodes[name]["float32_step_max_abs_du_rad"] = float32_step_deviation(doc, steps)
            u32 = replay(doc, steps, dtype=np.float32)
            episodes[name]["float32_free_max_abs_du_rad"] = _deviation(u32, doc)
    for runtime, run in (("micropython-cpython", _micropython_cpython),
                         ("micropython-mp", _micropython_mp)):
        if runtime not in runtimes:
            continue
        t0 = time.perf_counter()
        for name, res in run(files, steps).items():
            if "error" in res:  # the replay raised: the episode is missing, and says why
                episodes[name].setdefault("errors", {})[runtime] = res["error"]
                continue
            episodes[name]["max_abs_du_rad"][runtime] = res["max_abs_du_rad"]
            episodes[name].setdefault("step_max_abs_du_rad", {})[runtime] = \
                res["step_max_abs_du_rad"]
            episodes[name].setdefault("step_ms", {})[runtime] = res["step_ms"]
            episodes[name].setdefault("backend", {})[runtime] = res["backend"]
        if log:
            log(f"{runtime}: {time.perf_counter() - t0:.1f} s")
    worst = {r: max(e["max_abs_du_rad"].get(r, 0.0) for e in episodes.values())
             for r in runtimes}
    step_worst = {r: max(e.get("step_max_abs_du_rad", {}).get(r, 0.0)
                         for e in episodes.values()) for r in runtimes}
    report = {"files": len(files), "steps_per_file": steps, "tolerance_rad": TOLERANCE_RAD,
              "max_abs_du_rad": worst, "step_max_abs_du_rad": step_worst,
              "episodes": episodes}
    missing = [(n, r) for n, e in episodes.items() for r in runtimes
               if r not in e["max_abs_du_rad"]]
    passed = not missing and all(v <= TOLERANCE_RAD for v in worst.values())
    if float32:  # the one-step deviation is held to the tolerance; the free one is reported
        report["float32_tolerance_rad"] = FLOAT32_TOLERANCE_RAD
        for key in ("float32_step_max_abs_du_rad", "float32_free_max_abs_du_rad"):
            report[key] = max(e[key] for e in episodes.values())
        report["float32_free_over_tolerance"] = sorted(
            n for n, e in episodes.items()
            if e["float32_free_max_abs_du_rad"] > FLOAT32_TOLERANCE_RAD)
        passed = passed and report["float32_step_max_abs_du_rad"] <= FLOAT32_TOLERANCE_RAD
    report["missing"] = [f"{n}/{r}" for n, r in missing]
    report["errors"] = [f"{n}/{r}: {msg}" for n, e in episodes.items()
                        for r, msg in e.get("errors", {}).items()]
    report["passed"] = passed
    return report
