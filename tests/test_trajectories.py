"""Reference paths (trajectories.py): equations, ramp, window, reachability, CSV, make()."""

import os

import numpy as np
import pytest

from nlsoft_min import trajectories as tr
from nlsoft_min.errors import InputError
from nlsoft_min.plant import DT_S, SoftActuator

NEUTRAL = np.array([5.0, -1.0, 4.0])  # [mm] an arbitrary neutral point for the pure-math tests
RAMP_N = round(tr.RAMP_S / DT_S)  # samples in the ramp
MARGIN_MM = 2.0  # required (y1, y2) distance from the edge of the reachable region, after the ramp
NEAR_MM = 1.5  # required (y1, y2) distance to the nearest settled point of the command grid


def _shape(path, offset):
    """s(t) = y - y_0 - o after the ramp (T - RAMP_N, 3) and its times t [s]."""
    t = np.arange(len(path.positions_mm)) * DT_S
    return path.positions_mm[RAMP_N:] - NEUTRAL - np.asarray(offset), t[RAMP_N:]


@pytest.mark.parametrize("name", tr.PATHS)
def test_shapes_dt_and_default_lengths(name):
    p = tr.make(name, NEUTRAL)
    assert p.name == name and p.dt_s == DT_S
    assert p.positions_mm.shape == (round({"eight": 20, "pringle": 25, "line": 20}[name] / DT_S), 3)
    assert tr.make(name, NEUTRAL, seconds=3.0).positions_mm.shape == (360, 3)
    assert not p.positions_mm.flags.writeable


def test_eight_matches_its_equation():
    A, B, C, P = 3.0, 7.0, 9.0, 2.5
    y, t = _shape(tr.eight(NEUTRAL, A=A, B=B, C=C, period_s=P, y0_per_y2=None), tr.EIGHT_OFFSET_MM)
    w = 2 * np.pi / P
    want = np.stack([A * np.sin(w * t) ** 2, B * np.sin(w * t) * np.cos(w * t),
                     C * np.sin(w * t)], axis=1)
    assert np.abs(y - want).max() < 1e-9, f"max_diff {np.abs(y - want).max():.3g} mm"


def test_pringle_matches_its_equation_and_lies_on_its_saddle():
    A, B, C, P = 2.0, 4.0, 6.0, 5.0
    path = tr.pringle(NEUTRAL, A=A, B=B, C=C, period_s=P, y0_per_y2=None)
    y, t = _shape(path, tr.PRINGLE_OFFSET_MM)
    assert np.abs(y[:, 1] - B * np.cos(2 * np.pi * t / P)).max() < 1e-9
    assert np.abs(y[:, 2] - C * np.sin(2 * np.pi * t / P)).max() < 1e-9
    saddle = A * (y[:, 2] ** 2 / B**2 - y[:, 1] ** 2 / C**2)  # of its own y1, y2
    assert np.abs(y[:, 0] - saddle).max() < 1e-9
    assert np.ptp(y[:, 0]) > 1.0  # the saddle term is really there


def test_line_is_a_line_with_a_chirp():
    A, B, C, P = 2.0, 4.0, 6.0, 5.0
    path = tr.line(NEUTRAL, seconds=60.0, A=A, B=B, C=C, period_s=P, y0_per_y2=None)
    y, t = _shape(path, tr.LINE_OFFSET_MM)
    k = t / DT_S
    phi = 2 * np.pi * t / P + 1e-6 * k**2
    assert np.abs(y[:, 1] - B * np.sin(phi)).max() < 1e-9
    assert np.abs(y[:, 1] / B - y[:, 2] / C).max() < 1e-12  # a line in (y1, y2)
    assert np.abs(y[:, 0] - A * (y[:, 2] ** 2 / B**2 - y[:, 1] ** 2 / C**2)).max() < 1e-9
    # the phase chirps: the time between upward zero crossings is 1 / f at its middle, with
    # f = 1/P + 2e-6 k / (2 pi DT_S) [Hz] rising from 0.2 Hz to 0.47 Hz over the 60 s
    up = t[1:][(y[:-1, 1] < 0) & (y[1:, 1] >= 0)]
    mid_k = (up[1:] + up[:-1]) / 2 / DT_S
    f_want = 1 / P + 2e-6 * mid_k / (2 * np.pi * DT_S)
    f_seen = 1 / np.diff(up)
    assert np.abs(f_seen / f_want - 1).max() < 0.02, np.abs(f_seen / f_want - 1).max()
    assert f_want[-1] > 2 * f_want[0]


@pytest.mark.parametrize("name, period_s", [("eight", 400 * DT_S), ("pringle", 1000 * DT_S)])
def test_periodic(name, period_s):
    y = tr.make(name, NEUTRAL).positions_mm
    n = round(period_s / DT_S)
    assert np.abs(y[RAMP_N + n:] - y[RAMP_N:-n]).max() < 1e-9


@pytest.mark.parametrize("name", tr.PATHS)
def test_starts_at_neutral_ramps_in_and_is_continuous(name):
    y = tr.make(name, NEUTRAL).positions_mm
    assert np.abs(y[0] - NEUTRAL).max() < 1e-12  # exactly where the controller rests
    assert np.abs(y[1] - NEUTRAL).max() < 0.01  # raised cosine: zero slope at the start
    jump = np.linalg.norm(np.diff(y, axis=0), axis=1).max()
    assert jump < 0.5, f"largest step between samples {jump:.3f} mm"


def test_ramp_shape():
    t = np.array([0.0, 0.5, 1.0, 2.0]) * tr.RAMP_S
    assert np.allclose(tr.ramp(t), [0.0, 0.5, 1.0, 1.0])


def test_window_shapes_and_end_padding():
    p = tr.make("eight", NEUTRAL, seconds=1.0)  # 120 samples
    y = p.positions_mm
    assert p.window(0, 5).shape == (5, 3)
    assert np.array_equal(p.window(10, 3), y[11:14])
    w = p.window(117, 5)  # samples 118, 119, then the last point repeated
    assert np.array_equal(w[:2], y[118:120]) and np.array_equal(w[2:], np.repeat(y[-1:], 3, 0))
    assert np.array_equal(p.window(500, 2), np.repeat(y[-1:], 2, 0))
    with pytest.raises(ValueError):
        p.window(-1, 3)


# ---------------------------------------------------------------- reachability on the twin
def _inside(P, poly):
    """Even-odd rule: which points P (K, 2) lie inside the closed polygon poly (M, 2)."""
    x, y = P[:, :1], P[:, 1:]
    (x0, y0), (x1, y1) = poly.T[:, None], np.roll(poly, -1, 0).T[:, None]
    crosses = (y0 > y) != (y1 > y)
    x_cross = x0 + (x1 - x0) * (y - y0) / np.where(y1 != y0, y1 - y0, 1.0)
    return (crosses & (x < x_cross)).sum(1) % 2 == 1


def _edge_distance(P, poly):
    """Distance (K,) of points P (K, 2) to the polygon's edges."""
    a, b, p = poly[None], np.roll(poly, -1, 0)[None], P[:, None]
    ab = b - a
    s = np.clip(((p - a) * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-12), 0.0, 1.0)
    return np.linalg.norm(p - (a + s[..., None] * ab), axis=-1).min(1)


@pytest.fixture(scope="module")
def twin():
    """Settled positions relative to the neutral point: the neutral point (3,), the image of
    the command range's boundary in (y1, y2) (a closed polygon) and a 31 x 31 command grid."""
    plant = SoftActuator()
    lo, hi = plant.params.u_min_rad, plant.params.u_max_rad
    neutral = plant.static_position_mm(plant.params.u_start_rad[None])[0]
    s0, s1 = np.linspace(lo[0], hi[0], 121), np.linspace(lo[1], hi[1], 121)
    loop = np.concatenate([  # counter-clockwise round the command square
        np.c_[s0, np.full(121, lo[1])], np.c_[np.full(121, hi[0]), s1],
        np.c_[s0[::-1], np.full(121, hi[1])], np.c_[np.full(121, lo[0]), s1[::-1]]])
    boundary = plant.static_position_mm(loop)[:, 1:] - neutral[1:]  # (484, 2)
    g0, g1 = np.meshgrid(np.linspace(lo[0], hi[0], 31), np.linspace(lo[1], hi[1], 31))
    grid = plant.static_position_mm(np.c_[g0.ravel(), g1.ravel()]) - neutral  # (961, 3)
    return neutral, boundary, grid


def _margin(P, boundary):
    """Signed distance [mm] of (y1, y2) points inside (+) / outside (-) the reachable region."""
    return np.where(_inside(P, boundary), 1.0, -1.0) * _edge_distance(P, boundary)


def test_twin_couples_y0_to_y2(twin):
    # Two servos: settled positions form a surface, almost the plane y0 = 1.10 y2 + c.
    _, _, grid = twin
    X = np.c_[grid[:, 2], np.ones(len(grid))]
    (slope, c), *_ = np.linalg.lstsq(X, grid[:, 0], rcond=None)
    resid = np.abs(X @ [slope, c] - grid[:, 0]).max()
    assert abs(slope - tr.Y0_PER_Y2) < 0.02 and resid < 0.3, (slope, resid)


def test_boundary_polygon_encloses_every_settled_point(twin):
    # validates the criterion: the boundary's image bounds the image of the whole range
    _, boundary, grid = twin
    m = _margin(grid[:, 1:], boundary)
    assert m.min() > -0.05, f"settled point outside the boundary polygon by {-m.min():.3f} mm"


@pytest.mark.parametrize("name", tr.PATHS)
def test_default_paths_are_reachable_on_the_twin(twin, name):
    neutral, boundary, grid = twin
    y = tr.make(name, neutral).positions_mm - neutral  # (T, 3) relative to the neutral point
    m = _margin(y[:, 1:], boundary)
    neutral_margin = _margin(np.zeros((1, 2)), boundary)[0]
    assert m[RAMP_N:].min() >= MARGIN_MM, f"{name}: margin {m[RAMP_N:].min():.2f} mm"
    # during the ramp the path leaves the neutral point inwards, never towards the edge
    assert m[:RAMP_N].min() >= neutral_margin - 1e-6, f"{name}: ramp margin {m[:RAMP_N].min():.2f}"
    d = np.linalg.norm(y[:, None, 1:] - grid[None, :, 1:], axis=-1).min(1)  # (T,)
    assert d.max() < NEAR_MM, f"{name}: {d.max():.2f} mm from the nearest settled point"


@pytest.mark.parametrize("name", tr.PATHS)
def test_default_paths_lie_on_the_twins_surface_in_y0(twin, name):
    # y0 as well as (y1, y2): the settled point nearest in (y1, y2) has the path's y0
    neutral, _, grid = twin
    y = tr.make(name, neutral).positions_mm[::10] - neutral  # (T/10, 3)
    nearest = grid[np.argmin(np.linalg.norm(y[:, None, 1:] - grid[None, :, 1:], axis=-1), axis=1)]
    worst = np.abs(nearest[:, 0] - y[:, 0]).max()
    assert worst < 1.0, f"{name}: y0 {worst:.2f} mm off the nearest settled point (limit 1)"


@pytest.mark.parametrize("offset", [tr.EIGHT_OFFSET_MM, tr.PRINGLE_OFFSET_MM, tr.LINE_OFFSET_MM])
def test_offsets_lie_on_the_twins_surface(twin, offset):
    # the settled point nearest to the offset in (y1, y2) has the offset's y0 too
    _, _, grid = twin
    nearest = grid[np.argmin(np.linalg.norm(grid[:, 1:] - offset[1:], axis=1))]
    assert np.linalg.norm(nearest[1:] - offset[1:]) < NEAR_MM
    assert abs(nearest[0] - offset[0]) < 1.0, (nearest, offset)


# ---------------------------------------------------------------- CSV and make()
def _write(tmp_path, text, name="p.csv"):
    f = tmp_path / name
    f.write_text(text)
    return f


def test_from_csv_round_trip_on_grid(tmp_path):
    k = np.arange(50)
    rel = np.c_[np.sin(k / 7), np.cos(k / 5), k / 10]  # (50, 3) [mm]
    rows = [",".join(repr(float(v)) for v in (ki / 120, *r)) for ki, r in zip(k, rel)]
    lines = ["t,y0,y1,y2"] + rows
    p = tr.from_csv(_write(tmp_path, "\n".join(lines) + "\n"), NEUTRAL)
    assert p.name == "p.csv" and p.dt_s == DT_S
    assert np.array_equal(p.positions_mm, NEUTRAL + rel)


def test_from_csv_resamples_off_grid_times(tmp_path):
    # 10 Hz samples of a linear ramp plus an extra column and reordered columns
    t = np.arange(11) * 0.1
    lines = ["y2,t,extra,y1,y0"] + [f"{3 * ti},{ti},x,{-ti},{2 * ti}" for ti in t]
    p = tr.from_csv(_write(tmp_path, "\n".join(lines)), NEUTRAL)
    assert p.positions_mm.shape == (121, 3)  # 0 .. 1 s at 120 Hz
    tg = np.arange(121) * DT_S
    want = NEUTRAL + np.c_[2 * tg, -tg, 3 * tg]
    assert np.abs(p.positions_mm - want).max() < 1e-9


@pytest.mark.parametrize("text, problem", [
    ("", "empty"),
    ("t,y0,y1,y2\n", "no data rows"),
    ("t,y0,y2\n0,1,2\n", "column 'y1' is missing"),
    ("t,y0,y1,y2\n0,1,2,3\n0.1,1,abc,3\n", "row 3, column 'y1': 'abc' is not a number"),
    ("t,y0,y1,y2\n0,1,2,3\n0.1,1,2\n", "row 3, column 'y2': '' is not a number"),
    ("t,y0,y1,y2\n0,nan,2,3\n", "not a finite number"),
    ("t,y0,y1,y2\n0,0,0,0\n0.1,0,0,0\n0.1,0,0,0\n", "t is not increasing at row 4"),
    ("t,y0,y1,y2,y0\n0,0,0,0,5\n", "column 'y0' appears more than once"),  # was taken
    ("t,y0,y1,y2\n0,0,0," + "1" * 200_000 + "\n", "not a readable CSV file"),  # a traceback
])
def test_from_csv_input_errors(tmp_path, text, problem):
    f = _write(tmp_path, text, "bad_path.csv")
    with pytest.raises(InputError) as e:
        tr.from_csv(f, NEUTRAL)
    msg = str(e.value)
    assert "bad_path.csv" in msg and problem in msg and "\n" not in msg, msg


def test_from_csv_takes_excels_byte_order_mark(tmp_path):
    f = tmp_path / "excel.csv"
    f.write_bytes("\ufefft,y0,y1,y2\n0,0,0,0\n1,1,2,3\n".encode())
    assert tr.from_csv(f, NEUTRAL).positions_mm.shape == (121, 3)


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="no named pipes on this system")
def test_from_csv_refuses_a_pipe(tmp_path):
    pipe = tmp_path / "pipe.csv"
    os.mkfifo(pipe)  # reading it would wait for a writer for ever
    with pytest.raises(InputError, match="pipe.csv: not a regular file"):
        tr.from_csv(pipe, NEUTRAL)


def test_from_csv_missing_file(tmp_path):
    with pytest.raises(InputError, match="nowhere.csv"):
        tr.from_csv(tmp_path / "nowhere.csv", NEUTRAL)


def test_make_csv_and_seconds(tmp_path):
    f = _write(tmp_path, "t,y0,y1,y2\n0,0,0,0\n" + f"{1 / 120!r},1,1,1\n")
    assert tr.make(str(f), NEUTRAL).positions_mm.shape == (2, 3)
    held = tr.make(str(f), NEUTRAL, seconds=0.05).positions_mm  # 6 samples, last one held
    assert held.shape == (6, 3) and np.array_equal(held[-1], NEUTRAL + 1)


def test_make_unknown_name():
    with pytest.raises(InputError) as e:
        tr.make("circle", NEUTRAL)
    assert all(n in str(e.value) for n in ("'circle'", "eight", "pringle", "line", ".csv"))


def test_a_csv_over_an_hour_is_refused_unless_seconds_cut_it(tmp_path):
    f = _write(tmp_path, "t,y0,y1,y2\n0,0,0,0\n1e12,0,0,1e12\n", "long.csv")  # y2: 1 mm/s
    with pytest.raises(InputError, match=r"long.csv: t spans 1e\+12 s; paths of up to 3600 s"):
        tr.make(str(f), NEUTRAL)
    cut = tr.make(str(f), NEUTRAL, seconds=2.0).positions_mm  # the first 2 s of the file
    assert cut.shape == (240, 3)
    assert np.allclose(cut[:, 2] - NEUTRAL[2], np.arange(240) * DT_S, rtol=0, atol=1e-12)
    rows = "".join(f"{k / 120!r},{k},0,0\n" for k in range(50))  # on the grid: kept exactly
    on_grid = tr.make(str(_write(tmp_path, "t,y0,y1,y2\n" + rows, "grid.csv")), NEUTRAL,
                      seconds=0.25).positions_mm
    assert np.array_equal(on_grid[:, 0], NEUTRAL[0] + np.arange(30))
