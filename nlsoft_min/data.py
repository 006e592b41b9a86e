"""Step 1 (data collection): logs of (t, u, l, y), their file formats and the model inputs.

Paper, Sec. "Nonlinear Online Controller", "Step 1: Data collection": time series of the
servo inputs u, the sensor signals l and the motion-capture position y are recorded at
120 Hz while the three-stage sequence of ``excitation.py`` runs, then "reorganized
depending on n_d and d_d" into model inputs (``windows``). docs/data.md describes the
file format for users who log their own rig.

Notation:
    T            samples in a log            m = 2   control inputs u (servo angles) [rad]
    n = 3        outputs y (position) [mm]   w = 11  sensor channels l, normalised [0, 1]
    n_d, d_d     how many past inputs / positions the model sees
    p            model input length, p = n_d m + d_d n + w

Time alignment (docs/facts.md, "Time alignment decides everything"): row t of a log holds
the time t_s, the sensors l_t and position y_t read at sample t, and the command u_t
computed after reading them and applied during [t, t+1). A model row predicts y_{t+1}
from u_t, ..., u_{t-n_d+1}, y_t, ..., y_{t-d_d+1} and l_t.
"""

from __future__ import annotations

import csv
import itertools
import lzma
import math
import os
import warnings
import zipfile
import zlib
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from nlsoft_min import excitation
from nlsoft_min.controller import ControllerConfig
from nlsoft_min.errors import InputError
from nlsoft_min.files import atomic_open
from nlsoft_min.model import FLOAT32_MAX
from nlsoft_min.plant import (
    DT_S,
    M_SERVOS,
    N_AXES,
    W_SENSORS,
    PlantParams,
    SoftActuator,
    check_mass,
)

# CSV columns: t [s], u0 u1 [rad], l0..l10 [normalised], y0 y1 y2 [mm].
COLUMNS = (
    ("t",)
    + tuple(f"u{i}" for i in range(M_SERVOS))
    + tuple(f"l{i}" for i in range(W_SENSORS))
    + tuple(f"y{i}" for i in range(N_AXES))
)
# printf formats per column group: fixed point to 1e-6 s, 1e-7 rad, 1e-6, 1e-5 mm, far
# below the rig's noise (mocap ~0.1 mm, sensors ~1e-2) and its 8.33 ms sample period.
CSV_FORMATS = ("%.6f",) + ("%.7f",) * M_SERVOS + ("%.6f",) * W_SENSORS + ("%.5f",) * N_AXES
# npz array names and their widths (None: 1-D), in the order of COLUMNS.
NPZ_ARRAYS = {"t": None, "u": M_SERVOS, "l": W_SENSORS, "y": N_AXES}
EPISODE_GAP = 1.5  # a step of t above EPISODE_GAP * DT_S (or t not increasing) starts an episode
# A log's median time step may differ from DT_S by this share: more is another sample rate
# (or t in ms), on which the models, run at 1/DT_S, would learn the wrong dynamics.
RATE_TOLERANCE = 0.05
MAX_ANGLE_RAD = 2.0 * math.pi  # |u| beyond a full turn: degrees (or ticks) taken for rad
PROGRESS_EVERY = 0.1  # collect() logs a progress line every 10 % of its steps
EXCITATION_STREAM = 1  # second seed word of the excitation's generator: (seed, 1)
LOAD_STREAM = 2  # second seed word of the load schedule's generator: (seed, 2)


@dataclass
class Dataset:
    """A log of T samples, possibly several episodes one after another.

    Attributes:
        t_s: (T,) time of each sample [s]; restarts (or jumps) at each new episode.
        u_rad: (T, m) servo command computed after reading row t, applied in [t, t+1).
        sensors: (T, w) light-lace channels read at sample t, normalised to [0, 1].
        position_mm: (T, n) motion-capture position read at sample t [mm].
    """

    t_s: np.ndarray
    u_rad: np.ndarray
    sensors: np.ndarray
    position_mm: np.ndarray

    def __post_init__(self):
        self.t_s = np.asarray(self.t_s, dtype=float)
        self.u_rad = np.asarray(self.u_rad, dtype=float)
        self.sensors = np.asarray(self.sensors, dtype=float)
        self.position_mm = np.asarray(self.position_mm, dtype=float)
        T = self.t_s.shape[0] if self.t_s.ndim == 1 else -1
        for name, a, width in (
            ("t_s", self.t_s, None),
            ("u_rad", self.u_rad, M_SERVOS),
            ("sensors", self.sensors, W_SENSORS),
            ("position_mm", self.position_mm, N_AXES),
        ):
            expected = (T,) if width is None else (T, width)
            if a.shape != expected:
                raise ValueError(f"Dataset.{name} has shape {a.shape}, expected {expected}")

    def __len__(self) -> int:
        return self.t_s.shape[0]

    def episodes(self) -> list[tuple[int, int]]:
        """(start, stop) row ranges of the episodes, in order.

        A new episode starts wherever t does not advance by about one sample: t does not
        increase, or it jumps by more than EPISODE_GAP * DT_S. So concatenated collect()
        runs (t restarts at 0) and separately logged sessions split by themselves.
        """
        starts = np.flatnonzero(_new_episode(self.t_s))  # (E,) starts[0] == 0
        stops = np.append(starts[1:], len(self))
        return [(int(a), int(b)) for a, b in zip(starts, stops)]

    @classmethod
    def concat(cls, datasets: list[Dataset]) -> Dataset:
        """The datasets one after another (episodes split where t restarts or jumps)."""
        if not datasets:
            raise ValueError("Dataset.concat needs at least one dataset")
        return cls(
            np.concatenate([d.t_s for d in datasets]),
            np.concatenate([d.u_rad for d in datasets]),
            np.concatenate([d.sensors for d in datasets]),
            np.concatenate([d.position_mm for d in datasets]),
        )


def _new_episode(t_s: np.ndarray) -> np.ndarray:
    """(T,) bool: True where a row starts an episode (row 0 always does)."""
    dt = np.diff(t_s)  # (T-1,)
    return np.concatenate([[t_s.size > 0], (dt <= 0) | (dt > EPISODE_GAP * DT_S)])


# ----------------------------------------------------------------------- collection
def collect(
    repeats: int,
    seed: int,
    params: PlantParams | None = None,
    log: Callable[[str], None] | None = None,
    max_load_g: float = 0.0,
) -> Dataset:
    """Run ``repeats`` repeats of the excitation on the simulated plant; one episode each.

    The repeats run as one batch of independent plants in parallel
    (``SoftActuator(params, seed=seed, batch=repeats)``), so the cost is one Python step
    per sample of a repeat, whatever ``repeats`` is. The loop is the time-alignment
    convention: read (l_t, y_t), then apply u_t during [t, t+1).

    Args:
        repeats: number of repeats (episodes), each excitation.one_repeat long (~60 s).
        seed: seeds the plants' noise and the excitation's random stage 3.
        params: plant parameters (limits, start pose, load, noise); default PlantParams().
        log: called with progress lines ("collect: 40% (2880/7200 steps)"), if given.
        max_load_g: loads up to this mass [g] are hung on and off at random times
            (excitation.load_schedule), each repeat its own, on top of ``params.load_g``;
            0 hangs none. ``params`` itself is not changed. InputError, before any
            simulation, if max_load_g, or params.load_g plus it, is not a mass in
            [0, plant.MAX_LOAD_G].
    Returns:
        Dataset of repeats * T rows, episode after episode, t restarting at 0 in each.
    """
    p = replace(params) if params is not None else PlantParams()
    base_load_g = p.load_g
    U = _excitation(repeats, seed, p)
    R, T, _ = U.shape  # (R, T, m)
    loads_g = excitation.load_schedule(R, T, (seed, LOAD_STREAM), max_load_g, DT_S)  # (R, T)
    # The limit is on what hangs at once; load_schedule has checked max_load_g alone.
    check_mass("params.load_g + max_load_g", float(np.max(base_load_g)) + max_load_g)
    plant = SoftActuator(p, seed=seed, batch=R)
    sensors = np.empty((R, T, W_SENSORS))
    position_mm = np.empty((R, T, N_AXES))
    every = max(1, int(round(PROGRESS_EVERY * T)))
    obs = plant.reset()
    for k in range(T):
        sensors[:, k] = obs.sensors  # l_t, read before u_t acts
        position_mm[:, k] = obs.position_mm  # y_t
        if max_load_g > 0:
            p.load_g = base_load_g + loads_g[:, k]  # (R,) one load per plant
        obs = plant.step(U[:, k])  # u_t applied during [t, t+1)
        if log is not None and ((k + 1) % every == 0 or k + 1 == T):
            log(f"collect: {100 * (k + 1) // T}% ({k + 1}/{T} steps)")
    return _episodes(U, sensors, position_mm)


def _episodes(U, sensors, position_mm) -> Dataset:
    """The R runs of T samples, (R, T, ...) each, as one Dataset, episode after episode."""
    R, T, _ = U.shape
    return Dataset(
        t_s=np.tile(np.arange(T) * DT_S, R),  # (R*T,)
        u_rad=U.reshape(R * T, M_SERVOS),
        sensors=sensors.reshape(R * T, W_SENSORS),
        position_mm=position_mm.reshape(R * T, N_AXES),
    )


def _excitation(repeats: int, seed: int, p: PlantParams) -> np.ndarray:
    """The commands (R, T, m) [rad] that ``collect`` applies."""
    # The excitation and the loads draw from their own streams, independent of the noise.
    return excitation.sequence(repeats, (seed, EXCITATION_STREAM), p.u_min_rad, p.u_max_rad,
                               p.u_start_rad, DT_S)


def layout(repeats: int, seed: int, params: PlantParams | None = None) -> Dataset:
    """A Dataset laid out as ``collect(repeats, seed, params)`` will return it: the same
    episodes, rows and times, zeros for the readings and the excitation's commands, for
    checks of what the data must hold (training folds) before the simulation runs."""
    U = _excitation(repeats, seed, params if params is not None else PlantParams())
    R, T, _ = U.shape  # (R, T, m)
    return _episodes(U, np.zeros((R, T, W_SENSORS)), np.zeros((R, T, N_AXES)))


# ----------------------------------------------------------------------- files
def _suffix(path: Path) -> str:
    suffix = path.suffix.lower()
    if suffix not in (".csv", ".npz"):
        raise InputError(f"{path}: unknown suffix '{path.suffix}' (expected .csv or .npz)")
    return suffix


def save(dataset: Dataset, path: str | os.PathLike) -> None:
    """Write ``dataset`` to ``path`` (.csv or .npz), replacing it only once fully written.

    The data go to a temporary file in the same folder, which then replaces ``path``
    with ``os.replace`` (atomic), so a failure never damages an existing file.
    CSV: a header line ``t,u0,u1,l0,...,l10,y0,y1,y2`` and one line per sample, in
    CSV_FORMATS. NPZ: arrays t (T,), u (T, 2), l (T, 11), y (T, 3).
    """
    path = Path(path)
    suffix = _suffix(path)
    with atomic_open(path, binary=True) as f:
        if suffix == ".npz":
            np.savez(f, t=dataset.t_s, u=dataset.u_rad, l=dataset.sensors, y=dataset.position_mm)
        else:
            table = np.column_stack(
                [dataset.t_s, dataset.u_rad, dataset.sensors, dataset.position_mm]
            )  # (T, 17)
            np.savetxt(f, table, fmt=CSV_FORMATS, delimiter=",", header=",".join(COLUMNS),
                       comments="", encoding="utf-8")


def load(path: str | os.PathLike) -> Dataset:
    """Read a .csv or .npz log written by ``save`` or by a user's rig; validate everything.

    Raises InputError, one line naming the file and the problem, if the file is missing
    or unreadable, has an unknown suffix, lacks a column or has an unexpected one, holds
    a value that is not a number or not finite (with its line/row and column), has the
    wrong array shapes, has fewer than 2 rows, holds a command beyond +/-2 pi rad or a
    sensor value outside ControllerConfig.sensor_range (not normalised), or was logged at
    another rate than 1/DT_S (the median step of t). CSV columns may come in any order.
    """
    path = Path(path)
    suffix = _suffix(path)
    if not path.exists():
        raise InputError(f"{path}: file not found")
    if not path.is_file():
        raise InputError(f"{path}: is not a file")
    try:
        table = _load_csv(path) if suffix == ".csv" else _load_npz(path)  # (T, 17)
    except OSError as e:
        raise InputError(f"{path}: cannot read ({e.strerror or e})") from e
    except csv.Error as e:  # a field beyond csv's limit, a NUL byte
        raise InputError(f"{path}: not a readable CSV file ({e})") from None
    if table.shape[0] < 2:
        raise InputError(f"{path}: only {table.shape[0]} data row; at least 2 are needed")
    huge = np.argwhere(np.abs(table) > FLOAT32_MAX)  # the trained weights would be too
    if huge.size:
        row, col = huge[0]
        raise InputError(f"{path}: {_place(path, row)}, column '{COLUMNS[col]}': "
                         f"{table[row, col]:g} is beyond float32's range (+/-3.4e38), in which "
                         "the board computes: check the units")
    a, b, c = 1, 1 + M_SERVOS, 1 + M_SERVOS + W_SENSORS
    turns = np.argwhere(np.abs(table[:, a:b]) > MAX_ANGLE_RAD)
    if turns.size:
        row, i = turns[0]
        raise InputError(f"{path}: {_place(path, row)}, column 'u{i}': {table[row, a + i]:g} "
                         f"is beyond +/-2 pi: the commands are servo angles in rad")
    lo, hi = ControllerConfig.sensor_range  # a model trained on others would never run
    outside = np.argwhere((table[:, b:c] < lo) | (table[:, b:c] > hi))
    if outside.size:
        row, ch = outside[0]
        raise InputError(f"{path}: {_place(path, row)}, column 'l{ch}': {table[row, b + ch]:g} "
                         f"is outside [{lo:g}, {hi:g}], the range the controller accepts: "
                         "normalise the sensors by their calibration maxima (docs/data.md)")
    _check_rate(path, table[:, 0])
    return Dataset(table[:, 0], table[:, a:b], table[:, b:c], table[:, c:])


def _check_rate(path: Path, t_s: np.ndarray) -> None:
    """InputError unless the median forward step of t is DT_S within RATE_TOLERANCE (t
    restarting at a new episode does not count; the few jumps between episodes do not
    move the median)."""
    dt = np.diff(t_s)  # (T-1,) [s]
    dt = dt[dt > 0]
    if dt.size == 0:
        raise InputError(f"{path}: column 't' never increases: it must be the time in s")
    step_s = float(np.median(dt))
    if abs(step_s - DT_S) > RATE_TOLERANCE * DT_S:
        raise InputError(f"{path}: samples are {step_s:.6g} s apart (median of column 't'); "
                         f"the models run at {1.0 / DT_S:g} Hz, {DT_S * 1e3:.3f} ms: resample "
                         "the log to that rate (and give t in s, to 0.1 ms or finer)")


def _place(path: Path, row: int) -> str:
    """Where data row ``row`` (0-based) sits in the file, in the other messages' words:
    the line of a CSV file (blank lines count, as an editor shows them), an NPZ row."""
    if _suffix(path) == ".npz":
        return f"row {row} (0-based)"
    with open(path, encoding="utf-8-sig", newline="") as f:
        rows = (number for number, line in enumerate(f, start=1) if number > 1 and line.strip())
        return f"line {next(itertools.islice(rows, row, None))}"


def _column_order(path: Path, header: list[str]) -> list[int]:
    """Index in the file of each of COLUMNS; InputError for missing/unexpected/duplicate."""
    names = [h.strip() for h in header]
    for name in names:
        if names.count(name) > 1:
            raise InputError(f"{path}: column '{name}' appears more than once")
    missing = [c for c in COLUMNS if c not in names]
    if missing:
        listed = ", ".join(f"'{c}'" for c in missing)
        verb = "are" if len(missing) > 1 else "is"
        read = (f" (the header read: {','.join(names)[:80]!r}; columns are separated by "
                "commas)" if len(missing) == len(COLUMNS) else "")
        raise InputError(f"{path}: column{'s' * (len(missing) > 1)} {listed} {verb} "
                         f"missing{read}")
    unexpected = [n for n in names if n not in COLUMNS]
    if unexpected:
        listed = ", ".join(f"'{n}'" for n in unexpected)
        raise InputError(
            f"{path}: unexpected column{'s' * (len(unexpected) > 1)} {listed} "
            f"(expected {','.join(COLUMNS)})"
        )
    return [names.index(c) for c in COLUMNS]


def _load_csv(path: Path) -> np.ndarray:
    """(T, 17) table in COLUMNS order.

    Fast path: np.loadtxt (C parser). If it fails or finds a non-finite value, the file
    is read again line by line by _parse_csv, which names the first bad line and column
    (or parses what loadtxt cannot, e.g. quoted numbers).
    """
    try:
        with open(path, encoding="utf-8-sig", newline="") as f:  # utf-8-sig: Excel's BOM
            header = f.readline()
            if not header.strip():
                raise InputError(f"{path}: file is empty (expected the header line)")
            order = _column_order(path, next(csv.reader([header])))
            try:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", UserWarning)  # "input contained no data"
                    table = np.loadtxt(f, delimiter=",", ndmin=2, comments=None)
            except ValueError:
                table = None
        fast_ok = table is not None and (
            table.size == 0  # header only: reported below
            or (table.shape[1] == len(COLUMNS) and bool(np.all(np.isfinite(table))))
        )
        if not fast_ok:
            table = _parse_csv(path)
    except UnicodeDecodeError as e:
        raise InputError(f"{path}: not a UTF-8 text CSV file ({e.reason})") from e
    if table.size == 0:
        raise InputError(f"{path}: no data rows after the header")
    return table[:, order]


def _parse_csv(path: Path) -> np.ndarray:
    """(T, 17) table in file column order; InputError at the first line/column that is
    not a finite number or has the wrong number of values. Blank lines are skipped."""
    rows = []
    with open(path, encoding="utf-8-sig", newline="") as f:
        reader = csv.reader(f)
        names = [h.strip() for h in next(reader)]
        for row in reader:
            line = reader.line_num
            if not any(cell.strip() for cell in row):
                continue
            if len(row) != len(names):
                raise InputError(f"{path}: line {line}: {len(row)} values, expected {len(names)}")
            values = []
            for name, cell in zip(names, row):
                try:
                    value = float(cell)
                except ValueError:
                    raise InputError(
                        f"{path}: line {line}, column '{name}': '{cell.strip()}' is not a number"
                    ) from None
                if not math.isfinite(value):
                    raise InputError(
                        f"{path}: line {line}, column '{name}': {cell.strip()} is not finite"
                    )
                values.append(value)
            rows.append(values)
    return np.array(rows, dtype=float).reshape(len(rows), len(names))


# What reading a broken .npz raises: not a zip, pickled objects, corrupt compressed data,
# an unknown compression.
NPZ_ERRORS = (ValueError, EOFError, zipfile.BadZipFile, zlib.error, lzma.LZMAError,
              NotImplementedError)


def _check_npz_sizes(path: Path) -> None:
    """InputError if a member's .npy header claims more data than the member holds:
    numpy allocates the claimed shape before it reads (1e12 elements asked for 7 TiB).
    Members it cannot parse are left to np.load, which names the problem."""
    claims = []  # (name, shape, bytes claimed, bytes held)
    try:
        with zipfile.ZipFile(path) as z:
            for info in z.infolist():
                if not info.filename.endswith(".npy"):
                    continue
                with z.open(info) as f:
                    version = np.lib.format.read_magic(f)
                    read_header = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                                   else np.lib.format.read_array_header_2_0)
                    shape, _, dtype = read_header(f)
                claims.append((info.filename[:-4], shape, math.prod(shape) * dtype.itemsize,
                               info.file_size))
    except NPZ_ERRORS + (OSError,):
        return
    for name, shape, claimed, held in claims:
        if claimed > held:
            raise InputError(f"{path}: array '{name}' claims shape {shape}, more data than "
                             "the file holds")


def _load_npz(path: Path) -> np.ndarray:
    """(T, 17) table in COLUMNS order from arrays t, u, l, y; InputError on any problem."""
    _check_npz_sizes(path)
    try:
        z = np.load(path, allow_pickle=False)
        single = not isinstance(z, np.lib.npyio.NpzFile)  # one .npy array, no archive
        if not single:
            with z:
                arrays = {name: z[name] for name in z.files}
    except NPZ_ERRORS as e:
        raise InputError(
            f"{path}: not a valid .npz file (expected numeric arrays t, u, l, y "
            "as written by numpy.savez)"
        ) from e
    except MemoryError:  # a header that claims a vast shape
        raise InputError(f"{path}: an array larger than this machine's memory") from None
    if single:
        raise InputError(f"{path}: a single .npy array, not a .npz archive (expected "
                         "numeric arrays t, u, l, y as written by numpy.savez)")
    for name, a in arrays.items():
        if not isinstance(a, np.ndarray):  # a member that is no .npy file comes as bytes
            raise InputError(f"{path}: member '{name}' is not a numpy array (.npy)")
    expected_names = ", ".join(NPZ_ARRAYS)
    missing = [n for n in NPZ_ARRAYS if n not in arrays]
    if missing:
        raise InputError(f"{path}: array '{missing[0]}' is missing (expected {expected_names})")
    unexpected = [n for n in arrays if n not in NPZ_ARRAYS]
    if unexpected:
        raise InputError(f"{path}: unexpected array '{unexpected[0]}' (expected {expected_names})")
    if arrays["t"].ndim != 1:
        raise InputError(f"{path}: array 't' has shape {arrays['t'].shape}; expected (T,)")
    T = arrays["t"].shape[0]
    if T == 0:
        raise InputError(f"{path}: no data rows (array 't' is empty)")
    columns = []
    for name, width in NPZ_ARRAYS.items():
        a = arrays[name]
        expected = (T,) if width is None else (T, width)
        if a.shape != expected:
            raise InputError(f"{path}: array '{name}' has shape {a.shape}; expected {expected}")
        if not (np.issubdtype(a.dtype, np.integer) or np.issubdtype(a.dtype, np.floating)):
            raise InputError(f"{path}: array '{name}' has dtype {a.dtype}; expected numbers")
        columns.append(a.astype(float).reshape(T, -1))
    table = np.concatenate(columns, axis=1)  # (T, 17) in COLUMNS order
    bad = np.argwhere(~np.isfinite(table))
    if bad.size:
        row, col = bad[0]
        raise InputError(
            f"{path}: row {row} (0-based), column '{COLUMNS[col]}': {table[row, col]} is not finite"
        )
    return table


# ----------------------------------------------------------------------- model inputs
def input_names(n_d: int, d_d: int) -> list[str]:
    """Names of the p model inputs in order: u[t], u[t-1], ..., y[t], ..., l[t]."""
    _check_lags(n_d, d_d)
    lag = ["t"] + [f"t-{k}" for k in range(1, max(n_d, d_d))]
    tau = [f"u{i}[{lag[k]}]" for k in range(n_d) for i in range(M_SERVOS)]
    alpha = [f"y{i}[{lag[k]}]" for k in range(d_d) for i in range(N_AXES)]
    ell = [f"l{i}[t]" for i in range(W_SENSORS)]
    return tau + alpha + ell


def _check_lags(n_d, d_d) -> None:
    if int(n_d) != n_d or n_d < 1:
        raise InputError(f"n_d = {n_d}: must be an integer >= 1")
    if int(d_d) != d_d or d_d < 0:
        raise InputError(f"d_d = {d_d}: must be an integer >= 0")


def windows(dataset: Dataset, n_d: int, d_d: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The model's input/target pairs: x = [tau, alpha, l] -> y_{t+1}, within episodes.

    Equations (causal pairing, row for sample t):
        tau_t   = (u_t, u_{t-1}, ..., u_{t-n_d+1})   newest first, u_{t-k}[i] at column m k + i
        alpha_t = (y_t, y_{t-1}, ..., y_{t-d_d+1})   newest first, at columns n_d m + n k + j
        x_t     = [tau_t, alpha_t, l_t] in R^p,      p = n_d m + d_d n + w
        target  = y_{t+1}
    Control inputs come first: Eq. first_derivative sums Theta's rows m k + i over k.
    l_t is read before u_t acts, so the model cannot learn u_t's effect through l.
    Only t whose whole window t-max(n_d, d_d)+1 .. t+1 lies in one episode are used.

    Returns:
        X: (M, p) inputs; Y: (M, n) targets y_{t+1} [mm]; t_index: (M,) row t of each.
    """
    _check_lags(n_d, d_d)
    n_d, d_d = int(n_d), int(d_d)
    T = len(dataset)
    episode = np.cumsum(_new_episode(dataset.t_s))  # (T,) episode number of each row
    back = max(n_d, d_d) - 1  # oldest lag the window reaches
    t = np.arange(back, T - 1)  # (M0,) candidates with a row t+1 and the oldest lag
    t = t[(episode[t - back] == episode[t]) & (episode[t + 1] == episode[t])]  # (M,)
    M = t.shape[0]
    tau = dataset.u_rad[t[:, None] - np.arange(n_d)].reshape(M, n_d * M_SERVOS)
    alpha = dataset.position_mm[t[:, None] - np.arange(d_d)].reshape(M, d_d * N_AXES)
    X = np.concatenate([tau, alpha, dataset.sensors[t]], axis=1)  # (M, p)
    Y = dataset.position_mm[t + 1]  # (M, n)
    return X, Y, t
