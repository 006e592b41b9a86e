"""``nlsoft-min footprint``: what the controller costs on a microcontroller.

Paper, "Microcontroller Considerations": the models must fit the ESP32's flash (0.97,
1.7 and 2.22 kB at float32) and a control step its 8.33 ms period (FC, N = 3: 0.25 ms
prediction, 9.07 ms with both derivatives). This module measures the same things for
nlsoft-min, per model (fc, gru, lstm) and, where stated, per derivative mode
(derivatives.MODES), on the golden episodes (tests/golden/MODEL_MODE.json, realistic
sensors and references; nlsoft_min.golden):

1. weights: float32 bytes (``model.flash_bytes`` = 4 * n_params, at most
   FLASH_LIMIT_BYTES) and the size of the JSON file (weights/NAME.json);
2. code: micropython/nlsoft compiled with ``mpy-cross -march=xtensawin`` (the ESP32's
   Xtensa LX6; PyPI mpy-cross, the ``deploy`` extra), per module and in total, beside
   the .py sizes;
3. heap under the real MicroPython interpreter (the 1.27 WebAssembly build of mpvm, on
   the port's pure-Python backend): bytes allocated per control step
   (``gc.collect(); gc.disable(); a = gc.mem_alloc(); ctl.step(...); b - a``; median
   over ``steps`` steps after ``warmup``), and the live heap that the imported package,
   the model and the controller hold;
4. array work per control step: the port (micropython/nlsoft, the code a board runs)
   runs under CPython on numpy with its modules' ``np`` replaced by ``_CountingNumpy``
   (``instrumented``), which counts np.dot calls and their multiply-adds, elementwise
   calls (operators, comparisons, tanh, maximum, ...) and the elements they produce,
   other array calls, indexing, and the arrays and views made; from those, an estimate
   of the heap per step on ulab firmware (``ulab_bytes``, a lower bound), split by the
   port's function that made the arrays (``ulab_bytes_by_function``, a median step);
5. step time, medians: MicroPython (purenp) against CPython (the port on numpy, and
   nlsoft_min), on this host.

Not measurable here, and said so in the report: the rate on an ESP32 and the heap on
ulab firmware (no board, no ulab build). The host is a PC, not an ESP32.

Two facts of the WebAssembly build shape the MicroPython measurement (ports/webassembly
/main.c of MicroPython 1.27): ``gc.collect()`` only marks a collection as pending, which
runs when control returns to JavaScript; the program therefore runs as an asyncio task
and sleeps COLLECT_S after each ``gc.collect()`` (a 1 ms sleep sometimes did not return
to JavaScript). And no collection runs inside a step, so the step times exclude garbage
collection. Its floats are boxed in 16-byte blocks and its pointers are 4 bytes, as in
MicroPython on an ESP32, so stock ESP32 firmware allocates about as much per step.
"""

from __future__ import annotations

import contextlib
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from nlsoft_min import (
    controller,
    cost,
    derivatives,
    golden,
    layers,
    model,
    mpvm,
    predictor,
    solver,
)
from nlsoft_min.deploy import MPY_CROSS_HELP, find_tool
from nlsoft_min.errors import InputError
from nlsoft_min.files import MICROPYTHON_DIR, shipped_weights
from nlsoft_min.model import FLASH_LIMIT_BYTES, load_model

PACKAGE_DIR = MICROPYTHON_DIR / "nlsoft"
MODELS = golden.MODELS
MODES = derivatives.MODES
MARCH = "xtensawin"  # mpy-cross target: the ESP32's Xtensa LX6 (windowed ABI)
STEPS, WARMUP, HOST_STEPS = 9, 2, 100  # defaults: measured steps, warm-up, CPython steps
HEAP_GOAL_BYTES = 16 * 1024  # issue 4's goal for the heap allocated per control step
TOP_FUNCTIONS = 3  # functions the summary names per model and mode
NUMPY_DIR = str(Path(np.__file__).parent) + os.sep  # frames below it are numpy's, not the port's
COLLECT_S = 0.02  # [s] sleep after gc.collect() so the WebAssembly build collects
# The modules whose ``np`` ``instrumented`` replaces: nlsoft_min's run-time path, and the
# port's modules of the same names (in ``port_main``).
HOST_MODULES = (layers, model, predictor, derivatives, cost, solver, controller)
PORT_MODULE_NAMES = ("layers", "model", "predictor", "derivatives", "cost", "solver",
                     "controller")

# The ulab heap estimate (``ulab_bytes``). ulab 6's ndarray_obj_t on a 32-bit port with
# ULAB_MAX_DIMS = 2 is 36 bytes (object base 4, dtype/itemsize/boolean/ndim 4 x 1, len 4,
# shape 2 x 4, strides 2 x 4, array and origin pointers 2 x 4); MicroPython's allocator
# hands out whole blocks of 4 machine words (16 bytes), so a header takes 48 bytes and its
# data buffer, allocated separately, itemsize * size bytes rounded up to 16. A view
# (slice, .T, reshape) is a header alone. A float read out of an array is a new float
# object: one 16-byte block (ESP32 MicroPython, object representation A, boxes floats).
GC_BLOCK_BYTES = 16
ULAB_HEADER_BYTES = 48
ULAB_FLOAT_BYTES = 4  # float32, the ESP32 firmware's float
BOXED_FLOAT_BYTES = 16
ULAB_FORMULA = (f"sum over new arrays of ({ULAB_HEADER_BYTES} + {GC_BLOCK_BYTES} * "
                f"ceil(itemsize * size / {GC_BLOCK_BYTES})) + {ULAB_HEADER_BYTES} per view + "
                f"{BOXED_FLOAT_BYTES} per float read out; itemsize {ULAB_FLOAT_BYTES} "
                "(float32), 1 for booleans")

COUNT_KEYS = ("dot_calls", "dot_macs", "elementwise_calls", "elementwise_elements",
              "other_calls", "other_elements", "index_calls", "index_elements", "new_arrays",
              "views", "scalars", "ulab_bytes", "ulab_dot_bytes")
COUNT_MEANINGS = {
    "dot_calls": "np.dot calls",
    "dot_macs": "multiply-adds in np.dot: m*k*n for (m, k) x (k, n)",
    "elementwise_calls": "operators, comparisons and elementwise functions (tanh, "
                         "maximum, minimum, sqrt, abs, isfinite), in place or not",
    "elementwise_elements": "elements they produce",
    "other_calls": "other np.* calls (array, zeros, concatenate, diag, sum, max, all, ...) "
                   "and the array methods copy, reshape, .T",
    "other_elements": "per such call the largest array among its inputs and result",
    "index_calls": "a[key] reads and a[key] = value writes",
    "index_elements": "elements written by a[key] = value",
    "new_arrays": "arrays with a new data buffer",
    "views": "arrays sharing another's buffer (slices, .T, reshape; and a[slice] = value, "
             "which ulab does through a view)",
    "scalars": "floats read out of arrays or returned by reductions",
    "ulab_bytes": f"estimated ulab heap: {ULAB_FORMULA}",
    "ulab_dot_bytes": "the part of ulab_bytes that np.dot's results take: ulab's dot(m1, m2) "
                      "has no out= argument, so no buffer made once can hold them",
}


# ------------------------------------------------------------------ 1. weights
def weights_report() -> dict:
    """Per shipped model: n_params, float32 bytes, whether they fit, JSON file bytes."""
    out = {}
    for name in MODELS:
        path = shipped_weights(name)
        m = load_model(path)
        out[name] = {"file": f"weights/{name}.json",
                     "n_params": m.n_params, "flash_bytes": m.flash_bytes,
                     "flash_limit_bytes": FLASH_LIMIT_BYTES,
                     "fits_flash": m.flash_bytes <= FLASH_LIMIT_BYTES,
                     "json_file_bytes": path.stat().st_size}
    return out


# ------------------------------------------------------------------ 2. code
def mpy_report() -> dict:
    """micropython/nlsoft compiled by mpy-cross -march=xtensawin into a temporary folder:
    .py and .mpy bytes per module and in total; InputError if mpy-cross is missing."""
    exe = find_tool("mpy-cross")
    if exe is None:
        raise InputError(MPY_CROSS_HELP)
    version = subprocess.run([exe, "--version"], capture_output=True, text=True).stdout
    modules = {}
    with tempfile.TemporaryDirectory() as tmp:
        for source in sorted(PACKAGE_DIR.glob("*.py")):
            target = Path(tmp) / f"{source.stem}.mpy"
            done = subprocess.run([exe, f"-march={MARCH}", "-o", str(target), str(source)],
                                  capture_output=True, text=True)
            if done.returncode != 0:
                raise RuntimeError(f"mpy-cross {source} failed: {done.stderr.strip()}")
            modules[source.stem] = {"py_bytes": source.stat().st_size,
                                    "mpy_bytes": target.stat().st_size}
    return {"mpy_cross_version": version.strip(), "march": MARCH, "modules": modules,
            "total_py_bytes": sum(m["py_bytes"] for m in modules.values()),
            "total_mpy_bytes": sum(m["mpy_bytes"] for m in modules.values())}


# ------------------------------------------------------------------ the episodes
def episode_job(doc, rows: int, warmup: int, steps: int) -> dict:
    """The first ``rows`` control steps of a golden episode, as plain JSON: weights,
    config, start, sensors (rows, w) and reference windows (rows, N, n) [mm]; steps
    warmup .. warmup+steps-1 are the measured ones."""
    N = doc["config"]["N"]
    return {"model": doc["model"], "mode": doc["mode"], "weights": doc["weights"],
            "config": doc["config"], "u0_rad": doc["u0_rad"], "y0_mm": doc["y0_mm"],
            "sensors": doc["sensors"][:rows],
            "windows": [golden.window(doc["reference_mm"], k, N) for k in range(rows)],
            "warmup": warmup, "steps": steps}


def make_controller(controller_module, model_module, job):
    """A controller of ``controller_module`` (nlsoft_min's or the port's) on the job's
    weights and settings, reset at its start."""
    m = model_module.model_from_dict(job["weights"], "golden weights")
    config = controller_module.ControllerConfig(**golden.settings(job["config"]))
    ctl = controller_module.Controller(m, config)
    ctl.reset(job["u0_rad"], job["y0_mm"])
    return ctl


def step_times_ms(ctl, job, first: int, count: int) -> list:
    """Wall time [ms] of control steps first .. first+count-1."""
    out = []
    for k in range(first, first + count):
        t0 = time.perf_counter()
        ctl.step(job["sensors"][k], job["windows"][k])
        out.append(1e3 * (time.perf_counter() - t0))
    return out


# ------------------------------------------------------------------ 4. counting
class Tally:
    """Running counts (COUNT_KEYS) of the array work of an ``instrumented`` block, and
    its ulab bytes by the function of the counted modules that made them."""

    def __init__(self):
        self.counts = dict.fromkeys(COUNT_KEYS, 0)
        self.by_function = {}  # "module.function": ulab bytes

    def charge(self, size: int) -> int:
        """Book ``size`` ulab bytes to the nearest calling function outside this module
        and numpy (whose Python-level wrappers, such as ``a.max()``, reach the counting
        array), comprehensions and lambdas counted in the function around them (Python
        3.12 inlines list comprehensions, so the names do not depend on the version)."""
        frame = sys._getframe(1)
        while frame.f_back is not None and _not_a_caller(frame.f_code):
            frame = frame.f_back
        code = frame.f_code
        qualname = getattr(code, "co_qualname", None)
        if qualname is None:  # Python < 3.11: the class from the method's self
            owner = frame.f_locals.get("self")
            qualname = code.co_name if owner is None else f"{type(owner).__name__}.{code.co_name}"
        name = f"{Path(code.co_filename).stem}.{qualname}"
        self.by_function[name] = self.by_function.get(name, 0) + size
        return size

    def since(self, before: dict) -> dict:
        """The counts accrued since ``before`` (an earlier ``dict(tally.counts)``)."""
        return {k: self.counts[k] - before[k] for k in COUNT_KEYS}

    def add(self, **amounts):
        for key, value in amounts.items():
            self.counts[key] += int(value)

    def made(self, result, inputs=()) -> int:
        """Account for what a call returned: a view of an input, a new array or a float.
        Returns the ulab bytes it added."""
        if isinstance(result, np.ndarray):
            if any(isinstance(x, np.ndarray) and np.shares_memory(result, x) for x in inputs):
                self.add(views=1, ulab_bytes=ULAB_HEADER_BYTES)
                return self.charge(ULAB_HEADER_BYTES)
            item = 1 if result.dtype == np.bool_ else ULAB_FLOAT_BYTES
            size = ULAB_HEADER_BYTES + GC_BLOCK_BYTES * -(-item * result.size // GC_BLOCK_BYTES)
            self.add(new_arrays=1, ulab_bytes=size)
            return self.charge(size)
        if isinstance(result, (float, np.floating)):
            self.add(scalars=1, ulab_bytes=BOXED_FLOAT_BYTES)
            return self.charge(BOXED_FLOAT_BYTES)
        return 0


def _not_a_caller(code) -> bool:
    """True for frames ``Tally.charge`` looks past: this module's, numpy's, and
    comprehensions and lambdas (but not a module's top level)."""
    return (code.co_filename == __file__ or code.co_filename.startswith(NUMPY_DIR)
            or (code.co_name.startswith("<") and code.co_name != "<module>"))


def _plain(value):
    """``value`` with every _CountingArray in it (also inside lists and tuples) as a
    plain ndarray, so numpy's own work inside a call is not counted again."""
    if isinstance(value, _CountingArray):
        return value.view(np.ndarray)
    if isinstance(value, (list, tuple)):
        return type(value)(_plain(v) for v in value)
    return value


def _counting(value):
    if type(value) is np.ndarray:
        return value.view(_CountingArray)
    if isinstance(value, tuple):
        return tuple(_counting(v) for v in value)
    return value


def _arrays(values) -> list:
    return [v for v in values if isinstance(v, np.ndarray)]


def _size(value) -> int:
    return int(np.size(value)) if isinstance(value, np.ndarray) else 1


def _elementwise(ufunc, method, inputs, kwargs):
    """A ufunc call (an operator or np.tanh, ...): counted, and in place when ``out``
    is given (``a += b``), which allocates nothing."""
    tally = _CountingArray.tally
    out = kwargs.get("out")
    if out is not None:
        kwargs["out"] = tuple(_plain(o) for o in out)
    result = getattr(ufunc, method)(*_plain(tuple(inputs)), **kwargs)
    tally.add(elementwise_calls=1, elementwise_elements=_size(result))
    if out is not None:
        return out[0] if len(out) == 1 else out
    tally.made(result)
    return _counting(result)


class _CountingArray(np.ndarray):
    """An ndarray whose operators, indexing and methods are counted in ``tally``."""

    # Set by ``instrumented``; arrays that outlive their block count into a Tally nobody
    # reads, so they stay usable.
    tally = Tally()

    def __array_ufunc__(self, ufunc, method, *inputs, **kwargs):
        return _elementwise(ufunc, method, inputs, kwargs)

    def __getitem__(self, key):
        plain = self.view(np.ndarray)
        result = plain[_plain(key)]
        self.tally.add(index_calls=1)
        self.tally.made(result, (plain,))
        return _counting(result)

    def __setitem__(self, key, value):
        plain = self.view(np.ndarray)
        region = plain[_plain(key)]
        self.tally.add(index_calls=1, index_elements=_size(region))
        if isinstance(region, np.ndarray):  # a[slice] = value: ulab writes through a view
            self.tally.add(views=1, ulab_bytes=self.tally.charge(ULAB_HEADER_BYTES))
        plain[_plain(key)] = _plain(value)

    def _method(self, name, *args):
        plain = self.view(np.ndarray)
        result = getattr(plain, name)(*_plain(args))
        self.tally.add(other_calls=1, other_elements=plain.size)
        self.tally.made(result, (plain,))
        return _counting(result)

    def copy(self, order="C"):
        return self._method("copy", order)

    def reshape(self, *shape):
        return self._method("reshape", *shape)

    @property
    def T(self):
        return self._method("transpose")


def _dot(a, b):
    """np.dot, counted: one call, a.size * (b.size / b.shape[0]) multiply-adds, which is
    m*k*n for (m, k) x (k, n), m*k for (m, k) x (k,) and k for (k,) x (k,)."""
    a, b = _plain(a), _plain(b)
    result = np.dot(a, b)
    tally = _CountingArray.tally
    tally.add(dot_calls=1, dot_macs=np.size(a) * (np.size(b) // np.shape(b)[0]))
    tally.add(ulab_dot_bytes=tally.made(result))
    return _counting(result)


class _CountingNumpy:
    """Stands in for ``np`` in the instrumented modules: every array it returns is a
    _CountingArray, and every call is counted (ufuncs as elementwise)."""

    def __getattr__(self, name):
        value = getattr(np, name)
        if name == "dot":
            return _dot
        if isinstance(value, np.ufunc):
            return lambda *args, **kwargs: _elementwise(value, "__call__", args, kwargs)
        if callable(value) and not isinstance(value, type):
            def call(*args, **kwargs):
                plain_args = _plain(args)
                result = value(*plain_args, **_plain(kwargs))
                arrays = _arrays(plain_args)
                _CountingArray.tally.add(other_calls=1, other_elements=max(
                    [_size(x) for x in arrays] + [_size(result)]))
                _CountingArray.tally.made(result, arrays)
                return _counting(result)
            return call
        return value  # dtypes, np.ndarray, constants


@contextlib.contextmanager
def instrumented(modules=HOST_MODULES):
    """Within the block, the ``np`` global of each of ``modules`` counts what it does;
    yields the Tally. Arrays made outside the block (e.g. a model loaded before it) are
    not counted when they meet each other, so build everything inside."""
    saved = [(mod, mod.np) for mod in modules]
    _CountingArray.tally = Tally()
    proxy = _CountingNumpy()
    try:
        for mod, _ in saved:
            mod.np = proxy
        yield _CountingArray.tally
    finally:
        for mod, original in saved:
            mod.np = original
        _CountingArray.tally = Tally()


def median_counts(tally, step, first: int, count: int) -> dict:
    """Median per COUNT_KEYS of what ``step(k)`` adds to ``tally``, for k = first ..
    first + count - 1 (one control step each)."""
    per_step = []
    for k in range(first, first + count):
        before = dict(tally.counts)
        step(k)
        per_step.append(tally.since(before))
    return {key: statistics.median_low([s[key] for s in per_step]) for key in COUNT_KEYS}


def count_steps(modules, controller_module, model_module, job):
    """Median per COUNT_KEYS over the job's measured steps, after its warm-up; and the
    ulab bytes by function ("module.function", largest first) of the first measured
    step whose ulab bytes are that median, so they add up to it."""
    with instrumented(modules) as tally:
        ctl = make_controller(controller_module, model_module, job)
        by_step = []  # per measured step: {function: ulab bytes}

        def step(k):
            before = dict(tally.by_function)
            ctl.step(job["sensors"][k], job["windows"][k])
            by_step.append({name: total - before.get(name, 0)
                            for name, total in tally.by_function.items()
                            if total != before.get(name, 0)})

        for k in range(job["warmup"]):
            step(k)
        del by_step[:]
        counts = median_counts(tally, step, job["warmup"], job["steps"])
        median = next(spent for spent in by_step
                      if sum(spent.values()) == counts["ulab_bytes"])
        return counts, dict(sorted(median.items(), key=lambda item: (-item[1], item[0])))


def port_main() -> None:
    """The subprocess that runs micropython/nlsoft under CPython (started with cwd
    micropython/, where ``nlsoft`` imports, as micropython/replay.py is run): reads
    {key: job} on stdin, writes {"backend", "numpy", "results": {key: {"step_ms",
    "counts"}}} on stdout. Timing first, uninstrumented; then the counted run."""
    import importlib

    from nlsoft.backend import NAME

    mods = {name: importlib.import_module(f"nlsoft.{name}") for name in PORT_MODULE_NAMES}
    jobs = json.load(sys.stdin)
    results = {}
    for key, job in jobs.items():
        ctl = make_controller(mods["controller"], mods["model"], job)
        times = step_times_ms(ctl, job, 0, job["warmup"] + job["host_steps"])
        counts, by_function = count_steps(tuple(mods.values()), mods["controller"],
                                          mods["model"], job)
        results[key] = {"step_ms": statistics.median(times[job["warmup"]:]),
                        "counts": counts, "ulab_bytes_by_function": by_function}
    json.dump({"backend": NAME, "numpy": np.__version__, "results": results}, sys.stdout)


def run_port(jobs: dict) -> dict:
    """``port_main`` in a CPython subprocess with cwd micropython/ (backend numpy)."""
    env = {k: v for k, v in os.environ.items() if k != "NLSOFT_BACKEND"}
    done = subprocess.run([sys.executable, "-c",
                           "from nlsoft_min.footprint import port_main; port_main()"],
                          cwd=MICROPYTHON_DIR, input=json.dumps(jobs), capture_output=True,
                          text=True, env=env)
    if done.returncode != 0:
        raise RuntimeError(f"the port under CPython failed:\n{done.stderr}")
    return json.loads(done.stdout)


# ------------------------------------------------------------------ 3. and 5. MicroPython
# Runs as an asyncio task so that gc.collect() can take effect (module docstring).
# /job/job.json: the episode without its weights; /job/weights.json: the weights file,
# loaded as a board loads it, so the model's floats count as the model's.
VM_PROGRAM = """
import asyncio
import gc
import json
import sys
import time

with open("/job/job.json") as f:
    JOB = json.load(f)
WARMUP, STEPS = JOB["warmup"], JOB["steps"]
HEAP = [0] * STEPS  # made before the first measurement, so it counts in none
STEP_US = [0] * STEPS


async def allocated():
    gc.collect()
    await asyncio.sleep(JOB["collect_s"])
    return gc.mem_alloc()


async def main():
    try:
        start = await allocated()
        from nlsoft.backend import NAME
        from nlsoft.controller import Controller, ControllerConfig
        from nlsoft.model import load_model
        imported = await allocated()
        model = load_model("/job/weights.json")
        loaded = await allocated()
        config = ControllerConfig(**{k: (tuple(v) if isinstance(v, list) else v)
                                     for k, v in JOB["config"].items()})
        ctl = Controller(model, config)
        ctl.reset(JOB["u0_rad"], JOB["y0_mm"])
        for k in range(WARMUP + STEPS):
            await allocated()
            gc.disable()
            a = gc.mem_alloc()
            t0 = time.ticks_us()
            ctl.step(JOB["sensors"][k], JOB["windows"][k])
            dt = time.ticks_diff(time.ticks_us(), t0)
            b = gc.mem_alloc()
            gc.enable()
            if k >= WARMUP:
                HEAP[k - WARMUP] = b - a
                STEP_US[k - WARMUP] = dt
        held = await allocated()
        print(json.dumps({"backend": NAME, "version": sys.version, "heap_bytes": HEAP,
                          "step_us": STEP_US, "import_bytes": imported - start,
                          "model_bytes": loaded - imported, "controller_bytes": held - loaded}))
    except Exception as e:
        sys.print_exception(e, sys.stdout)
        print(json.dumps({"error": repr(e)}))


asyncio.create_task(main())
"""


def run_micropython(job: dict) -> dict:
    """One episode under MicroPython, in a fresh interpreter (a fresh heap, as at boot):
    {"backend", "version", "heap_bytes" [per step], "step_us" [per step],
    "import_bytes", "model_bytes", "controller_bytes"}."""
    files = mpvm.board_files(PACKAGE_DIR, "/board/nlsoft")
    files["/job/weights.json"] = json.dumps(job["weights"])
    files["/job/job.json"] = json.dumps({**{k: v for k, v in job.items() if k != "weights"},
                                         "collect_s": COLLECT_S})
    out = mpvm.run(VM_PROGRAM, files)
    lines = [line for line in out.splitlines() if line.startswith("{")]
    result = json.loads(lines[-1]) if lines else {"error": "no result"}
    if "error" in result:
        raise mpvm.MicroPythonError(f"footprint {job['model']}/{job['mode']}:\n{out}")
    return result


# ------------------------------------------------------------------ the report
def _host() -> dict:
    cpu = platform.processor() or platform.machine()
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.is_file():
        names = [line.split(":", 1)[1].strip() for line in cpuinfo.read_text().splitlines()
                 if line.startswith("model name")]
        cpu = names[0] if names else cpu
    node = subprocess.run([mpvm.node(), "--version"], capture_output=True, text=True)
    return {"machine": platform.machine(), "cpu": cpu, "cores": os.cpu_count(),
            "python": platform.python_version(), "numpy": np.__version__,
            "node": node.stdout.strip(),
            "note": "a PC, not an ESP32: the times compare runtimes on one host"}


def command(steps=STEPS, warmup=WARMUP, host_steps=HOST_STEPS, jobs=1) -> str:
    """The command line that measures with these settings."""
    return (f"nlsoft-min footprint --steps {steps} --warmup {warmup} "
            f"--host-steps {host_steps} --jobs {jobs}")


def check_settings(steps: int, warmup: int, host_steps: int, jobs: int,
                   length: int | None = None) -> None:
    """InputError unless the settings are usable (on episodes of ``length`` steps)."""
    for name, value, least in (("--steps", steps, 1), ("--warmup", warmup, 0),
                               ("--host-steps", host_steps, 1), ("--jobs", jobs, 1)):
        if value < least:
            raise InputError(f"{name} {value}: must be at least {least}")
    if length is not None and warmup + max(steps, host_steps) > length:
        raise InputError(f"--warmup {warmup} plus --steps {steps} or --host-steps "
                         f"{host_steps}: more than the {length} steps of a golden episode")


def measure(steps=STEPS, warmup=WARMUP, host_steps=HOST_STEPS, jobs=1, log=None) -> dict:
    """Everything above, as the JSON of ``nlsoft-min footprint``; ``jobs`` MicroPython
    interpreters run at once (more than 1 shares the CPU among their timings)."""
    log = log or (lambda line: None)
    check_settings(steps, warmup, host_steps, jobs)  # the quick checks first
    paths = {(name, mode): golden.GOLDEN_DIR / f"{name}_{mode}.json"
             for name in MODELS for mode in MODES}
    for path in paths.values():
        if not path.is_file():
            raise InputError(f"{path}: golden episode missing (run nlsoft-min golden record)")
    mpy = mpy_report()
    docs = {key: golden.read(path) for key, path in paths.items()}
    check_settings(steps, warmup, host_steps, jobs, min(len(d["sensors"]) for d in docs.values()))
    rows = warmup + max(steps, host_steps)
    host_jobs = {f"{n}/{m}": dict(episode_job(d, rows, warmup, steps), host_steps=host_steps)
                 for (n, m), d in docs.items()}
    results = {}
    for key, job in host_jobs.items():  # nlsoft_min, in this process
        ctl = make_controller(controller, model, job)
        times = step_times_ms(ctl, job, 0, warmup + host_steps)[warmup:]
        results[key] = {"cpython_nlsoft_min_step_ms": statistics.median(times)}
    log("footprint: nlsoft_min timed under CPython")
    port = run_port(host_jobs)
    log("footprint: the port timed and counted under CPython (numpy)")

    def micropython(key):
        result = run_micropython(episode_job(docs[tuple(key.split("/"))], warmup + steps,
                                             warmup, steps))
        log(f"footprint: {key} under MicroPython")
        return key, result

    with ThreadPoolExecutor(max_workers=jobs) as pool:
        vm = dict(pool.map(micropython, host_jobs))
    models = {name: {} for name in MODELS}
    for key, result in results.items():
        name, mode = key.split("/")
        counts, mp = port["results"][key]["counts"], vm[key]
        models[name][mode] = {
            "micropython_heap_per_step_bytes": statistics.median_low(mp["heap_bytes"]),
            "micropython_import_bytes": mp["import_bytes"],
            "micropython_model_live_bytes": mp["model_bytes"],
            "micropython_controller_live_bytes": mp["controller_bytes"],
            "micropython_step_ms": statistics.median(mp["step_us"]) / 1e3,
            "cpython_port_numpy_step_ms": port["results"][key]["step_ms"],
            "cpython_nlsoft_min_step_ms": result["cpython_nlsoft_min_step_ms"],
            "ulab_heap_per_step_estimate_bytes": counts["ulab_bytes"],
            "ulab_bytes_by_function": port["results"][key]["ulab_bytes_by_function"],
            "counts": {k: v for k, v in counts.items() if k != "ulab_bytes"},
        }
    first = next(iter(vm.values()))
    return {
        "command": command(steps, warmup, host_steps, jobs),
        "paper_section": "Microcontroller Considerations",
        "settings": {"steps": steps, "warmup_steps": warmup, "host_steps": host_steps,
                     "jobs": jobs, "N": next(iter(docs.values()))["config"]["N"],
                     "episodes": "tests/golden/MODEL_MODE.json (nlsoft_min.golden)",
                     "heap_goal_per_step_bytes": HEAP_GOAL_BYTES},
        "host": {**_host(), "micropython": first["version"],
                 "micropython_backend": first["backend"], "port_cpython_backend":
                 port["backend"]},
        "weights": weights_report(),
        "mpy": mpy,
        "ulab_estimate": {"formula": ULAB_FORMULA, "header_bytes": ULAB_HEADER_BYTES,
                          "gc_block_bytes": GC_BLOCK_BYTES, "float_bytes": ULAB_FLOAT_BYTES,
                          "boxed_float_bytes": BOXED_FLOAT_BYTES,
                          "by_function": "ulab_bytes_by_function: the estimate's bytes by "
                                         "the port's function that made them, in a measured "
                                         "step whose estimate is the median",
                          "kind": "estimate, lower bound: arrays, views and floats read out "
                                  "only; no tuples, lists, slices, bound methods or floats "
                                  "from Python arithmetic"},
        "count_meanings": COUNT_MEANINGS,
        "models": models,
        "not_measured": [
            "the control rate on an ESP32: no board was available; the times are from this "
            "host",
            "the heap on ulab firmware: no ulab build was available; "
            "ulab_heap_per_step_estimate_bytes is an estimate from the counted arrays",
        ],
    }


def table(doc) -> str:
    """The short human summary of a ``measure`` result."""
    h, w, mpy = doc["host"], doc["weights"], doc["mpy"]
    first = next(iter(next(iter(doc["models"].values())).values()))
    lines = [f"{doc['command']}  (host: {h['machine']} {h['cpu']}, not an ESP32; "
             f"{h['micropython']}, backend {h['micropython_backend']})",
             "weights [bytes]: " + "; ".join(
                 f"{n} {r['n_params']} params, {r['flash_bytes']} float32, JSON "
                 f"{r['json_file_bytes']}" for n, r in w.items()),
             f"code [bytes]: micropython/nlsoft .py {mpy['total_py_bytes']}, .mpy "
             f"{mpy['total_mpy_bytes']} (mpy-cross -march={mpy['march']}; purenp.mpy "
             f"{mpy['modules']['purenp']['mpy_bytes']} of it)",
             "MicroPython live heap after gc.collect() [bytes]: nlsoft imported from .py "
             f"{first['micropython_import_bytes']}; model " + "; ".join(
                 f"{n} {next(iter(modes.values()))['micropython_model_live_bytes']}"
                 for n, modes in doc["models"].items()),
             f"per control step, N = {doc['settings']['N']}; heap goal "
             f"{doc['settings']['heap_goal_per_step_bytes'] / 1024:g} kB; MP = MicroPython "
             "(purenp), est. = ulab estimate, by dot = its np.dot results",
             f"{'model':6}{'mode':16}{'MP heap':>10}{'est.':>8}{'by dot':>8}{'MP ctl':>9}{'MP':>8}"
             f"{'port':>7}{'host':>7}{'dot':>6}{'MACs':>8}{'other':>7}{'elem.':>7}"
             f"{'elements':>9}",
             f"{'':22}{'[kB]':>10}{'[kB]':>8}{'[kB]':>8}{'[kB]':>9}{'[ms]':>8}{'[ms]':>7}"
             f"{'[ms]':>7}{'calls':>6}{'':>8}{'calls':>7}{'calls':>7}"]
    for name, modes in doc["models"].items():
        for mode, r in modes.items():
            c = r["counts"]
            live = r["micropython_controller_live_bytes"]
            lines.append(
                f"{name:6}{mode:16}{r['micropython_heap_per_step_bytes'] / 1024:10.0f}"
                f"{r['ulab_heap_per_step_estimate_bytes'] / 1024:8.1f}"
                f"{c['ulab_dot_bytes'] / 1024:8.1f}{live / 1024:9.1f}"
                f"{r['micropython_step_ms']:8.1f}{r['cpython_port_numpy_step_ms']:7.2f}"
                f"{r['cpython_nlsoft_min_step_ms']:7.2f}{c['dot_calls']:6d}{c['dot_macs']:8d}"
                f"{c['other_calls']:7d}{c['elementwise_calls']:7d}"
                f"{c['elementwise_elements']:9d}")
    lines.append(f"where the ulab estimate goes (a median step), the {TOP_FUNCTIONS} largest:")
    for name, modes in doc["models"].items():
        for mode, r in modes.items():
            top = list(r["ulab_bytes_by_function"].items())[:TOP_FUNCTIONS]
            lines.append(f"  {name:6}{mode:16}" + ", ".join(f"{f} {b / 1024:.1f} kB"
                                                            for f, b in top))
    lines.append("port, host: CPython, the port on numpy and nlsoft_min; MP ctl: the live "
                 "heap of the controller after the steps. Not measured: " + "; ".join(
                     doc["not_measured"]))
    return "\n".join(lines)
