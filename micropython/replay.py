"""Replay golden recordings (tests/golden/*.json) through nlsoft, open loop.

The recording closed the loop on the twin with nlsoft_min; here the recorded sensors
and references go through this port's controller and its commands are compared with
the recorded ones. ``nlsoft-min golden verify`` runs it under CPython
(``python3 replay.py FILE ... [--steps K]``, backend numpy) and under the MicroPython
interpreter (``replay.main_async([...], steps, parts)`` as an asyncio task, backend
purenp; ``parts`` "free", "step" or both). Each file gives one JSON line: file, model,
mode, backend, steps, and of the parts run max_abs_du_rad and step_ms (free replay:
mean per control step), step_max_abs_du_rad (each step from the recorded state); or,
if the replay of a file raised, file and error.
Not copied to the board (``nlsoft-min deploy``).
"""

import json
import sys
import time

from nlsoft.backend import NAME, np
from nlsoft.controller import Controller, ControllerConfig
from nlsoft.model import model_from_dict

COLLECT_EVERY = 5  # [steps] between garbage collections in main_async
COLLECT_S = 0.02  # [s] the pause that lets it run (1 ms did not: nlsoft_min/footprint.py)


def _now_us():
    try:
        return time.ticks_us()  # MicroPython
    except AttributeError:
        return int(time.perf_counter() * 1e6)  # CPython


def _elapsed_us(t0):
    try:
        return time.ticks_diff(time.ticks_us(), t0)
    except AttributeError:
        return _now_us() - t0


def window(reference_mm, k, N):
    """Rows k .. k+N-1 of the recorded references (y_ref of samples k+1 .. k+N), the
    last one repeated past the end (as nlsoft_min.golden.window)."""
    last = len(reference_mm) - 1
    return [reference_mm[min(k + i, last)] for i in range(N)]


def set_recorded_state(ctl, doc, k):
    """The state the recording had before step k (as nlsoft_min.golden.set_recorded_state)."""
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


def steps_of(doc, steps=None, recorded_state=False):
    """Replay ``doc``: yields (u [u0, u1] [rad], step time [us]) per recorded step; with
    ``recorded_state`` each step starts from the recording's state, not the replay's."""
    model = model_from_dict(doc["weights"], "golden weights")
    config = ControllerConfig(**{k: (tuple(v) if isinstance(v, list) else v)
                                 for k, v in doc["config"].items()})
    ctl = Controller(model, config)
    ctl.reset(doc["u0_rad"], doc["y0_mm"])
    sensors = doc["sensors"] if steps is None else doc["sensors"][:steps]
    for k in range(len(sensors)):
        ref = window(doc["reference_mm"], k, config.N)
        if recorded_state:
            set_recorded_state(ctl, doc, k)
        t0 = _now_us()
        u = ctl.step(sensors[k], ref)
        yield [float(u[0]), float(u[1])], _elapsed_us(t0)


def _worst(u, doc):
    worst = 0.0
    for k in range(len(u)):
        for i in range(2):
            worst = max(worst, abs(u[k][i] - doc["u_rad"][k][i]))
    return worst


def _report(path, doc, u, u_step, total_us):
    """One JSON line: the free replay's max |du| [rad] and mean step time, the per-step
    replay's max |du| [rad], each if it was run (None: not)."""
    line = {"file": path.split("/")[-1], "model": doc["model"], "mode": doc["mode"],
            "backend": NAME}
    if u is not None:
        line["steps"] = len(u)
        line["max_abs_du_rad"] = _worst(u, doc)
        line["step_ms"] = total_us / 1000.0 / max(len(u), 1)
    if u_step is not None:
        line["steps"] = len(u_step)
        line["step_max_abs_du_rad"] = _worst(u_step, doc)
    print(json.dumps(line))


def _error(path, e):
    """One JSON line for a file whose replay raised (a MemoryError on a small heap, a
    file the port cannot run): the file and the exception, so that the others go on."""
    said = " ".join(str(e).split())  # one line, for the one line golden verify prints
    print(json.dumps({"file": path.split("/")[-1], "error": "%s: %s" % (type(e).__name__, said)}))


def _load(path):
    with open(path) as f:
        return json.load(f)


def main(paths, steps=None):
    """CPython: replay each file, one JSON line each."""
    for path in paths:
        try:
            doc = _load(path)
            u, total_us = [], 0
            for u_k, dt_us in steps_of(doc, steps):
                u.append(u_k)
                total_us += dt_us
            u_step = [u_k for u_k, _ in steps_of(doc, steps, recorded_state=True)]
        except Exception as e:  # reported per file, as under MicroPython
            _error(path, e)
            continue
        _report(path, doc, u, u_step, total_us)


async def main_async(paths, steps=None, parts=("free", "step")):
    """MicroPython's WebAssembly build: the same, as an asyncio task that hands control
    back to JavaScript every COLLECT_EVERY steps, the only moment its garbage collector
    runs (without it the heap fills within an episode). ``parts`` chooses the free
    replay, the per-step one or both (two interpreters can run one each)."""
    import asyncio
    import gc

    for path in paths:
        try:
            doc = _load(path)
            u, u_step, total_us = None, None, 0
            if "free" in parts:
                u = []
                for u_k, dt_us in steps_of(doc, steps):
                    u.append(u_k)
                    total_us += dt_us
                    if len(u) % COLLECT_EVERY == 0:
                        gc.collect()
                        await asyncio.sleep(COLLECT_S)
            if "step" in parts:
                u_step = []
                for u_k, _ in steps_of(doc, steps, recorded_state=True):
                    u_step.append(u_k)
                    if len(u_step) % COLLECT_EVERY == 0:
                        gc.collect()
                        await asyncio.sleep(COLLECT_S)
        except Exception as e:  # a task's exception would be lost unseen
            _error(path, e)
            continue
        _report(path, doc, u, u_step, total_us)


if __name__ == "__main__":
    args = sys.argv[1:]
    count = None
    if "--steps" in args:
        i = args.index("--steps")
        count = int(args[i + 1])
        args = args[:i] + args[i + 2:]
    main(args, count)
