"""Reference paths for the tracking tasks: Eight, Pringle and Line.

Paper, Sec. "Results": the controller follows three reference paths y_ref(t) given
relative to a neutral point y_{.,0} (the end effector's position at rest at the start
pose, measured before the run). With the paper's misplaced ``t`` put back inside the
trigonometric functions (docs/facts.md), they are

    Eight:    y_ref(t) = { A sin^2(w t),  B sin(w t) cos(w t),  C sin(w t) } + y_0
    Pringle:  y_ref(t) = { A (y2^2/B^2 - y1^2/C^2),  B cos(2 pi w t),  C sin(2 pi w t) } + y_0
    Line:     y_ref(t) = { A (y2^2/B^2 - y1^2/C^2),  B sin(phi),  C sin(phi) } + y_0,
              phi = 2 pi w t + 1e-6 k^2

where y1, y2 inside the Pringle's and Line's first component are the path's own
offsets (its second and third components without y_0), k = t / DT_S is the sample index
(the authors' code counts the chirp in samples), and w is angular [rad/s] in the Eight
(the paper writes sin(w t)) but ordinary [Hz] in the Pringle and Line (2 pi w t). Here w
comes from the period: w = 2 pi / period_s for the Eight, w = 1 / period_s otherwise.

Two changes make the paths usable on the twin (docs/trajectories.md gives the numbers):

* an offset o (``*_OFFSET_MM``) moves each path away from the neutral point, which sits
  near the tip of the reachable region, to where the workspace is wide enough;
* a ramp r(t) rises from 0 to 1 over RAMP_S and multiplies offset and shape, so the path
  starts exactly at the neutral point, where the controller starts at rest:

      y(t) = y_0 + r(t) (o + s(t)),     s(t) = the braces above

Notation: T samples, positions in mm in the plant frame (docs/plant.md), (y0, y1, y2).
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path as FilePath

import numpy as np

from nlsoft_min.errors import InputError
from nlsoft_min.plant import DT_S

PATHS = ("eight", "pringle", "line")

RAMP_S = 1.0  # [s] raised-cosine ramp of offset and amplitude; a jump would be a step
# Longest path built: one hour at 120 Hz. A closed-loop run keeps ~30 floats a sample
# (100 MB here) and takes about 25 min on this machine; --seconds 1e9 asked for 900 GB.
MAX_POINTS = 432_000

# The twin has two servos, so its settled positions form a surface, not a volume: over
# the whole servo range they lie within 0.11 mm of y0 - y0_0 = 1.10 (y2 - y2_0) (a
# least-squares fit of plant.static_position_mm on a 21 x 21 command grid; the test
# test_twin_couples_y0_to_y2 re-measures it). Only (y1, y2) can be chosen freely; each
# offset's y0 is Y0_PER_Y2 times its y2 so that the path's centre lies on that surface.
Y0_PER_Y2 = 1.10

# Offsets o [mm] from the neutral point (y0, y1, y2). The neutral point sits 2.7 mm inside
# the edges of the reachable (y1, y2) region, a wedge opening towards +y2 (the tendons
# pull towards +y0, +y2); at y2 = +15 mm it is about 22 mm wide. The Eight's y1 offset
# (1.5 mm) makes its ramp head inwards (tests/test_trajectories.py); the Line sits further
# right, because its diagonal runs parallel to the wedge's right edge.
EIGHT_OFFSET_MM = (Y0_PER_Y2 * 15.0, 1.5, 15.0)
PRINGLE_OFFSET_MM = (Y0_PER_Y2 * 15.0, 1.0, 15.0)
LINE_OFFSET_MM = (Y0_PER_Y2 * 15.0, 3.0, 15.0)

LINE_CHIRP_RAD = 1e-6  # [rad/sample^2] phase term 1e-6 k^2 of the Line (paper, authors' code)

_ON_GRID_TOL_S = 1e-3 * DT_S  # CSV times closer than this to the 1/120 s grid are on it


@dataclass(frozen=True, eq=False)  # eq=False: a generated __eq__ cannot compare arrays
class Path:
    """A sampled reference path.

    name          "eight", "pringle", "line" or the CSV file's name
    positions_mm  (T, 3) absolute reference positions in the plant frame [mm], read-only
    dt_s          sampling period [s]; sample k is at t = k dt_s
    """

    name: str
    positions_mm: np.ndarray
    dt_s: float

    def __post_init__(self):
        y = np.array(self.positions_mm, dtype=float)  # a copy, so the caller's array is free
        if y.ndim != 2 or y.shape[1] != 3 or len(y) == 0:
            raise ValueError(f"positions_mm has shape {y.shape}, expected (T, 3) with T >= 1")
        y.setflags(write=False)
        object.__setattr__(self, "positions_mm", y)

    def window(self, k: int, N: int) -> np.ndarray:
        """References for samples k+1 .. k+N, shape (N, 3); past the end the last point repeats."""
        if k < 0 or N < 1:
            raise ValueError(f"window(k={k}, N={N}): need k >= 0 and N >= 1")
        idx = np.minimum(np.arange(k + 1, k + N + 1), len(self.positions_mm) - 1)  # (N,)
        return self.positions_mm[idx]


def ramp(t_s: np.ndarray, ramp_s: float = RAMP_S) -> np.ndarray:
    """Raised cosine r(t): 0 at t = 0, 1 from t = ramp_s on, zero slope at both ends."""
    return 0.5 - 0.5 * np.cos(np.pi * np.clip(t_s / ramp_s, 0.0, 1.0))


def _times(seconds: float) -> np.ndarray:
    """Sample times t = k DT_S [s], k = 0 .. T-1, T = round(seconds / DT_S) (>= 1)."""
    if not seconds > 0:
        raise ValueError(f"seconds={seconds}: must be > 0")
    if seconds > MAX_POINTS * DT_S:
        raise InputError(f"--seconds {seconds:g}: paths of up to {MAX_POINTS * DT_S:g} s "
                         f"({MAX_POINTS} samples at {1 / DT_S:g} Hz)")
    return np.arange(max(1, round(seconds / DT_S))) * DT_S  # (T,)


def _neutral(neutral_mm) -> np.ndarray:
    """The neutral point y_0 (3,) [mm], checked."""
    y_0 = np.asarray(neutral_mm, dtype=float)
    if y_0.shape != (3,) or not np.all(np.isfinite(y_0)):
        raise ValueError(f"neutral_mm {neutral_mm!r}: expected 3 finite numbers [mm]")
    return y_0


def _assemble(name, neutral_mm, offset_mm, t, s, y0_per_y2) -> Path:
    """y = y_0 + r(t) (o + s(t)) for the shape s (T, 3) [mm], then y0 put on the surface.

    With y0_per_y2 = None the paper's y0 term stays. Otherwise y0 - y0_0 is replaced by
    y0_per_y2 (y2 - y2_0): a two-servo plant settles on a surface, and a y0 off it is a
    target no controller can reach (the paper's rig had the same two servos; the authors'
    controller weighted y0 by 1e-3, docs/facts.md).
    """
    y_0 = _neutral(neutral_mm)
    r = ramp(t)[:, None]  # (T, 1)
    y = y_0 + r * (np.asarray(offset_mm, dtype=float) + s)  # (T, 3)
    if y0_per_y2 is not None:
        y[:, 0] = y_0[0] + y0_per_y2 * (y[:, 2] - y_0[2])
    return Path(name, y, DT_S)


def eight(neutral_mm, seconds=20.0, A=4.0, B=8.0, C=7.0, period_s=400 * DT_S,
          offset_mm=EIGHT_OFFSET_MM, y0_per_y2=Y0_PER_Y2) -> Path:
    """The Eight (paper, Sec. "Results"), w = 2 pi / period_s [rad/s]:

        s(t) = { A sin^2(w t),  B sin(w t) cos(w t),  C sin(w t) }       # [mm]
        y(t) = y_0 + r(t) (o + s(t))

    neutral_mm (3,) y_0 [mm]; seconds run length [s]; A, B, C [mm]; period_s [s] (authors:
    400 samples); offset_mm (3,) o [mm]; y0_per_y2 see ``_assemble`` (None: the paper's
    y0 = A sin^2). The eight's lobes lie in (y1, y2): B is its width
    (y1 spans +-B/2), C its half-height.
    """
    t = _times(seconds)
    w = 2.0 * np.pi / period_s
    sn, cs = np.sin(w * t), np.cos(w * t)
    s = np.stack([A * sn**2, B * sn * cs, C * sn], axis=1)  # (T, 3)
    return _assemble("eight", neutral_mm, offset_mm, t, s, y0_per_y2)


def _saddle(A, B, C, y1, y2):
    """A (y2^2/B^2 - y1^2/C^2): the hyperbolic paraboloid of the Pringle and Line [mm]."""
    return A * (y2**2 / B**2 - y1**2 / C**2)


def pringle(neutral_mm, seconds=25.0, A=2.0, B=5.0, C=5.0, period_s=1000 * DT_S,
            offset_mm=PRINGLE_OFFSET_MM, y0_per_y2=Y0_PER_Y2) -> Path:
    """The Pringle (paper, Sec. "Results"), a closed loop on a hyperbolic paraboloid,
    w = 1 / period_s [Hz]:

        y1 = B cos(2 pi w t),   y2 = C sin(2 pi w t)
        s(t) = { A (y2^2/B^2 - y1^2/C^2),  y1,  y2 }                      # [mm]
        y(t) = y_0 + r(t) (o + s(t))

    neutral_mm (3,) y_0 [mm]; seconds run length [s]; A, B, C [mm] (authors: 5 mm);
    period_s [s] (authors: 1000 samples); offset_mm (3,) o [mm]; y0_per_y2 see
    ``_assemble`` (None keeps the saddle term in y0). With B = C the loop is a
    circle in (y1, y2) and y0 = -A cos(4 pi w t) rises and falls twice per turn.
    """
    t = _times(seconds)
    y1 = B * np.cos(2.0 * np.pi * t / period_s)
    y2 = C * np.sin(2.0 * np.pi * t / period_s)
    s = np.stack([_saddle(A, B, C, y1, y2), y1, y2], axis=1)  # (T, 3)
    return _assemble("pringle", neutral_mm, offset_mm, t, s, y0_per_y2)


def line(neutral_mm, seconds=20.0, A=2.0, B=6.0, C=6.0, period_s=5.0,
         offset_mm=LINE_OFFSET_MM, y0_per_y2=Y0_PER_Y2) -> Path:
    """The Line (paper, Sec. "Results"), a diagonal in (y1, y2) with a slow chirp,
    w = 1 / period_s [Hz], k = t / DT_S the sample index:

        phi = 2 pi w t + 1e-6 k^2                                           # [rad]
        y1 = B sin(phi),   y2 = C sin(phi)
        s(t) = { A (y2^2/B^2 - y1^2/C^2),  y1,  y2 }                      # [mm]
        y(t) = y_0 + r(t) (o + s(t))

    neutral_mm (3,) y_0 [mm]; seconds run length [s]; A, B, C [mm] (authors: 10 mm);
    period_s [s] at the start (the chirp adds 2e-6 k rad per sample, +0.09 Hz after 20 s);
    offset_mm (3,) o [mm]; y0_per_y2 see ``_assemble``. y1 / B = y2 / C at every sample;
    with B = C the y0 term is 0.
    """
    t = _times(seconds)
    k = np.arange(len(t))  # (T,) sample index
    phi = 2.0 * np.pi * t / period_s + LINE_CHIRP_RAD * k**2
    y1, y2 = B * np.sin(phi), C * np.sin(phi)
    s = np.stack([_saddle(A, B, C, y1, y2), y1, y2], axis=1)  # (T, 3)
    return _assemble("line", neutral_mm, offset_mm, t, s, y0_per_y2)


def point(neutral_mm, seconds=10.0, offset_mm=EIGHT_OFFSET_MM) -> Path:
    """Hold a point: y(t) = y_0 + r(t) o, the Eight's centre by default (the paper's
    disturbance experiment holds a point). Not one of Table 1's PATHS."""
    t = _times(seconds)
    return _assemble("point", neutral_mm, offset_mm, t, np.zeros((len(t), 3)), None)


_CSV_COLUMNS = ("t", "y0", "y1", "y2")


def from_csv(path, neutral_mm, seconds=None) -> Path:
    """A user path from a CSV file with a header and columns t, y0, y1, y2.

    t [s] strictly increasing; y0, y1, y2 [mm] relative to the neutral point neutral_mm
    (3,) [mm]. Rows on the 1/120 s grid (t = t_first + k DT_S) are used as they are;
    otherwise the path is resampled onto that grid by linear interpolation, from the
    first to the last time, or for ``seconds`` [s] at most (a file longer than MAX_POINTS
    samples is taken when that cut is not). No ramp is added: start the file at 0, 0, 0
    to avoid a step. Any problem raises InputError with one line naming the file.
    """
    name = FilePath(path).name
    y_0 = _neutral(neutral_mm)
    if FilePath(path).exists() and not FilePath(path).is_file():  # a pipe would never end
        raise InputError(f"{path}: not a regular file")
    try:
        with open(path, encoding="utf-8-sig", newline="") as f:  # utf-8-sig: Excel's BOM
            rows = list(csv.reader(f))
    except OSError as e:
        raise InputError(f"{path}: cannot read path file ({e.strerror})") from None
    except UnicodeDecodeError:
        raise InputError(f"{path}: not a CSV text file") from None
    except csv.Error as e:  # a field beyond csv's limit, a NUL byte
        raise InputError(f"{path}: not a readable CSV file ({e})") from None
    rows = [r for r in rows if any(c.strip() for c in r)]  # blank lines carry nothing
    if not rows:
        raise InputError(f"{path}: empty file, expected a header t,y0,y1,y2 and rows")
    header = [c.strip() for c in rows[0]]
    for col in _CSV_COLUMNS:
        if col not in header:
            raise InputError(f"{path}: column '{col}' is missing (header: {','.join(header)})")
        if header.count(col) > 1:
            raise InputError(f"{path}: column '{col}' appears more than once")
    cols = [header.index(c) for c in _CSV_COLUMNS]
    if len(rows) == 1:
        raise InputError(f"{path}: no data rows after the header")
    values = np.empty((len(rows) - 1, 4))  # (rows, [t, y0, y1, y2])
    for i, row in enumerate(rows[1:]):
        for j, c in enumerate(cols):
            cell = row[c].strip() if c < len(row) else ""
            try:
                values[i, j] = float(cell)
            except ValueError:
                raise InputError(f"{path}: row {i + 2}, column '{_CSV_COLUMNS[j]}': "
                                 f"{cell!r} is not a number") from None
            if not np.isfinite(values[i, j]):
                raise InputError(f"{path}: row {i + 2}, column '{_CSV_COLUMNS[j]}': "
                                 f"{cell!r} is not a finite number")
    t, y = values[:, 0], values[:, 1:]
    bad = np.flatnonzero(np.diff(t) <= 0)
    if bad.size:
        raise InputError(f"{path}: t is not increasing at row {bad[0] + 3} "
                         f"({t[bad[0]]:g} then {t[bad[0] + 1]:g})")
    if t[-1] - t[0] > MAX_POINTS * DT_S and seconds is None:
        raise InputError(f"{path}: t spans {t[-1] - t[0]:g} s; paths of up to "
                         f"{MAX_POINTS * DT_S:g} s ({MAX_POINTS} samples): cut it with --seconds")
    n = int(np.floor((t[-1] - t[0]) / DT_S + 1e-6)) + 1  # samples on the grid
    if seconds is not None:
        n = min(n, len(_times(seconds)))  # _times bounds it by MAX_POINTS
    grid = t[0] + np.arange(n) * DT_S  # (n,)
    if len(t) >= n and np.max(np.abs(t[:n] - grid)) <= _ON_GRID_TOL_S:
        y = y[:n]  # on the grid: the file's own values
    else:
        y = np.stack([np.interp(grid, t, y[:, a]) for a in range(3)], axis=1)  # (n, 3)
    return Path(name, y_0 + y, DT_S)


_BUILDERS = {"eight": eight, "pringle": pringle, "line": line, "point": point}


def make(name_or_file, neutral_mm, seconds=None) -> Path:
    """The path called name_or_file ("eight", "pringle", "line", "point" or a .csv file).

    seconds [s]: run length; None keeps the path's default (builders) or the file's own
    length (CSV); for a CSV path a longer run holds its last point, a shorter one cuts it.
    """
    key = str(name_or_file)
    if key in _BUILDERS:
        build = _BUILDERS[key]
        return build(neutral_mm) if seconds is None else build(neutral_mm, seconds=seconds)
    if key.lower().endswith(".csv"):
        p = from_csv(key, neutral_mm, seconds)
        if seconds is None:
            return p
        idx = np.minimum(np.arange(len(_times(seconds))), len(p.positions_mm) - 1)  # (T,)
        return Path(p.name, p.positions_mm[idx], p.dt_s)
    raise InputError(f"unknown path {key!r}: choose one of {', '.join(_BUILDERS)} or a .csv "
                     "file")


def make_within(name_or_file, neutral_mm, seconds, most_points, taker="the board") -> Path:
    """make(name_or_file, neutral_mm, seconds), or InputError unless it has 2 .. most_points
    points, the most ``taker`` holds; a long --seconds is refused before anything is built
    (a huge one would not fit in memory)."""
    most_s = most_points * DT_S
    if seconds is not None and seconds > most_s:
        raise InputError(f"--seconds {seconds:g}: {taker} takes paths of up to {most_s:.4g} s "
                         f"({most_points} points)")
    try:
        path = make(name_or_file, neutral_mm, seconds)
    except InputError:  # an unknown name or a bad CSV file, already one line
        raise
    except ValueError as e:  # a bad neutral point or length
        raise InputError(f"path {str(name_or_file)!r}: {e}") from None
    T = len(path.positions_mm)
    if not 2 <= T <= most_points:
        raise InputError(f"path {str(name_or_file)!r}: {T} points; {taker} takes 2 to "
                         f"{most_points} ({most_s:.4g} s): check --seconds or the file's t")
    return path
