"""Logs (data.py): file round trips, load validation, episodes, windowing, collection."""

import io
import zipfile

import numpy as np
import pytest

from nlsoft_min import data, excitation
from nlsoft_min.data import COLUMNS, Dataset
from nlsoft_min.errors import InputError
from nlsoft_min.plant import DT_S, MAX_LOAD_G, PlantParams, SoftActuator

# Written precision of the CSV per column group (half a unit of the last digit, + rounding).
CSV_ATOL = {"t_s": 5e-7, "u_rad": 5e-8, "sensors": 5e-7, "position_mm": 5e-6}
FIELDS = ("t_s", "u_rad", "sensors", "position_mm")


def random_dataset(T=50, episodes=2, seed=0) -> Dataset:
    """T rows split into ``episodes`` runs, t restarting at 0 in each."""
    rng = np.random.default_rng(seed)
    lengths = [len(rows) for rows in np.array_split(np.arange(T), episodes)]
    t_s = np.concatenate([np.arange(n) * DT_S for n in lengths])
    return Dataset(
        t_s=t_s,
        u_rad=rng.uniform(-1.7, 0.9, (T, 2)),
        sensors=rng.uniform(0, 1, (T, 11)),
        position_mm=rng.normal(0, 20, (T, 3)),
    )


def numbered_dataset(T: int) -> Dataset:
    """Entries that encode (row, column): u[t, i] = 10 t + i, y[t, j] = 100 t + j,
    l[t, c] = 1000 t + c, so any misplaced lag or column shows in the value."""
    t = np.arange(T, dtype=float)
    return Dataset(
        t_s=t * DT_S,
        u_rad=10 * t[:, None] + np.arange(2),
        sensors=1000 * t[:, None] + np.arange(11),
        position_mm=100 * t[:, None] + np.arange(3),
    )


def assert_datasets_close(a: Dataset, b: Dataset, atol: dict):
    assert len(a) == len(b)
    for name in FIELDS:
        diff = np.abs(getattr(a, name) - getattr(b, name)).max()
        assert diff <= atol[name], f"{name}: max_diff = {diff:.3g} > {atol[name]:.3g}"


# ----------------------------------------------------------------------- round trips
def test_csv_round_trip(tmp_path):
    d = random_dataset()
    path = tmp_path / "log.csv"
    data.save(d, path)
    assert path.read_text().splitlines()[0] == ",".join(COLUMNS)
    assert_datasets_close(data.load(path), d, CSV_ATOL)


def test_npz_round_trip_exact(tmp_path):
    d = random_dataset()
    data.save(d, tmp_path / "log.npz")
    assert_datasets_close(data.load(tmp_path / "log.npz"), d, dict.fromkeys(FIELDS, 0.0))
    with np.load(tmp_path / "log.npz") as z:
        assert sorted(z.files) == ["l", "t", "u", "y"]


def test_csv_columns_in_any_order_and_blank_lines(tmp_path):
    d = random_dataset(T=4, episodes=1)
    data.save(d, tmp_path / "a.csv")
    lines = (tmp_path / "a.csv").read_text().splitlines()
    rows = [line.split(",") for line in lines]
    order = list(reversed(range(len(COLUMNS))))
    text = "\n".join(",".join(r[k] for k in order) for r in rows) + "\n\n"
    (tmp_path / "b.csv").write_text(text)
    assert_datasets_close(data.load(tmp_path / "b.csv"), d, CSV_ATOL)


# ----------------------------------------------------------------------- load errors
HEADER = ",".join(COLUMNS)
ROW = ",".join(["0.5"] * len(COLUMNS))


def csv_text(rows=3, header=HEADER, row=ROW):
    return "\n".join([header] + [row] * rows) + "\n"


def blank_line_after(text, line):
    """text with an empty line inserted after 1-based file ``line``."""
    lines = text.splitlines()
    return "\n".join(lines[:line] + [""] + lines[line:]) + "\n"


def replace_cell(text, line, column, value):
    """text with the cell of 1-based file ``line`` and column name ``column`` replaced."""
    lines = text.splitlines()
    cells = lines[line - 1].split(",")
    cells[COLUMNS.index(column)] = value
    lines[line - 1] = ",".join(cells)
    return "\n".join(lines) + "\n"


def timed_csv(dt_s, rows=5):
    """rows of ROW's values, t advancing by dt_s."""
    return "\n".join([HEADER] + [f"{k * dt_s:.6f}" + ROW[3:] for k in range(rows)]) + "\n"


CSV_CASES = {
    "missing column": (
        csv_text(header=HEADER.replace(",l3,", ",")).replace(ROW, ",".join(["0.5"] * 16)),
        ["column 'l3' is missing"],
    ),
    "unexpected column": (
        csv_text(header=HEADER + ",foo", row=ROW + ",1"),
        ["unexpected column 'foo'"],
    ),
    "duplicate column": (
        csv_text(header=HEADER.replace("l4", "l3")),
        ["column 'l3' appears more than once"],
    ),
    "not a number": (replace_cell(csv_text(), 4, "u1", "abc"), ["line 4", "'u1'", "'abc'"]),
    "empty value": (replace_cell(csv_text(), 3, "y0", ""), ["line 3", "'y0'", "not a number"]),
    "nan": (replace_cell(csv_text(), 3, "y2", "nan"), ["line 3", "'y2'", "not finite"]),
    "inf": (replace_cell(csv_text(), 2, "l10", "-inf"), ["line 2", "'l10'", "not finite"]),
    "t not finite": (replace_cell(csv_text(), 4, "t", "NaN"), ["line 4", "'t'", "not finite"]),
    "short row": (csv_text() + ",".join(["1"] * 16) + "\n", ["line 5", "16 values"]),
    "empty file": ("", ["empty"]),
    "header only": (HEADER + "\n", ["no data rows"]),
    "one row": (csv_text(rows=1), ["only 1 data row"]),
    "raw ADC counts": (replace_cell(csv_text(), 3, "l3", "4095"),
                       ["line 3", "'l3'", "4095", "outside [-0.05, 1.05]", "normalise"]),
    "negative sensor": (replace_cell(csv_text(), 4, "l0", "-0.5"), ["line 4", "'l0'"]),
    "sensor after a blank line": (blank_line_after(replace_cell(csv_text(), 4, "l0", "7"), 2),
                                  ["line 5", "'l0'"]),
    "degrees for rad": (replace_cell(timed_csv(1 / 120), 3, "u0", "90"),
                        ["line 3", "'u0'", "90 is beyond +/-2 pi", "angles in rad"]),
    "100 Hz": (timed_csv(0.01), ["samples are 0.01 s apart", "120 Hz, 8.333 ms", "resample"]),
    "t in ms": (timed_csv(1000 / 120), ["samples are 8.33333 s apart", "t in s"]),
    "t constant": (csv_text(), ["column 't' never increases"]),
    "semicolons": (csv_text(header=HEADER.replace(",", ";")),
                   ["the header read: 't;u0;u1;l0", "separated by commas"]),
    "field beyond csv's limit": (replace_cell(csv_text(), 3, "u1", "1" * 200_000),  # traceback
                                 ["not a readable CSV file", "field larger than field limit"]),
}


def assert_load_fails_naming(path, expected):
    """data.load(path) raises one line naming the file and every part in ``expected``."""
    with pytest.raises(InputError) as err:
        data.load(path)
    message = str(err.value)
    assert "\n" not in message, message
    for part in [path.name] + expected:
        assert part in message, f"{part!r} not in {message!r}"


@pytest.mark.parametrize("case", list(CSV_CASES))
def test_csv_errors_name_file_and_place(tmp_path, case):
    text, expected = CSV_CASES[case]
    path = tmp_path / "bad_input.csv"
    path.write_text(text)
    assert_load_fails_naming(path, expected)


def test_csv_binary_garbage(tmp_path):
    path = tmp_path / "garbage.csv"
    path.write_bytes(b"\xff\xfe\x00\x81 not text")
    with pytest.raises(InputError, match="garbage.csv: not a UTF-8"):
        data.load(path)


def test_missing_file_and_unknown_suffix(tmp_path):
    with pytest.raises(InputError, match="nope.csv: file not found"):
        data.load(tmp_path / "nope.csv")
    (tmp_path / "log.txt").write_text(csv_text())
    with pytest.raises(InputError, match=r"log.txt: unknown suffix '\.txt'"):
        data.load(tmp_path / "log.txt")
    with pytest.raises(InputError, match=r"out.parquet: unknown suffix"):
        data.save(random_dataset(), tmp_path / "out.parquet")
    with pytest.raises(InputError, match="folder.csv: is not a file"):
        (tmp_path / "folder.csv").mkdir()
        data.load(tmp_path / "folder.csv")


def npz_arrays(T=5):
    d = random_dataset(T=T, episodes=1)
    return {"t": d.t_s, "u": d.u_rad, "l": d.sensors, "y": d.position_mm}


def with_nan(arrays, name, row, col):
    a = arrays[name].copy()
    a[row, col] = np.nan
    return {**arrays, name: a}


NPZ_CASES = {
    "missing array": (
        {k: v for k, v in npz_arrays().items() if k != "l"},
        ["array 'l'", "missing"],
    ),
    "unexpected array": ({**npz_arrays(), "z": np.zeros(5)}, ["unexpected array 'z'"]),
    "wrong width": ({**npz_arrays(), "u": np.zeros((5, 3))}, ["array 'u'", "(5, 3)", "(5, 2)"]),
    "wrong length": ({**npz_arrays(), "y": np.zeros((4, 3))}, ["array 'y'", "(4, 3)", "(5, 3)"]),
    "t not 1-d": ({**npz_arrays(), "t": np.zeros((5, 1))}, ["array 't'", "(5, 1)"]),
    "strings": ({**npz_arrays(), "l": np.full((5, 11), "x")}, ["array 'l'", "dtype"]),
    "nan": (with_nan(npz_arrays(), "l", 3, 4), ["row 3", "'l4'", "not finite"]),
    "t nan": ({**npz_arrays(), "t": np.array([0, 1, np.inf, 3, 4.0])}, ["row 2", "'t'"]),
    "one row": (npz_arrays(T=1), ["only 1 data row"]),
    "no rows": (npz_arrays(T=0), ["no data rows"]),
    "raw ADC counts": ({**npz_arrays(), "l": np.full((5, 11), 2048.0)},
                       ["row 0 (0-based)", "'l0'", "2048", "normalise"]),
}


@pytest.mark.parametrize("case", list(NPZ_CASES))
def test_npz_errors_name_file_and_place(tmp_path, case):
    arrays, expected = NPZ_CASES[case]
    path = tmp_path / "bad_input.npz"
    np.savez(path, **arrays)
    assert_load_fails_naming(path, expected)


def test_npz_files_broken_inside_are_one_line(tmp_path):
    """Each once raised a traceback: a member that is not .npy (numpy hands it over as
    bytes), corrupt compressed data, and a header that claims 8e12 elements."""
    raw = tmp_path / "raw.npz"
    with zipfile.ZipFile(raw, "w") as z:
        z.writestr("t", b"not an array")
    assert_load_fails_naming(raw, ["member 't' is not a numpy array"])
    corrupt = tmp_path / "corrupt.npz"
    np.savez_compressed(corrupt, **npz_arrays(T=2000))
    blob = bytearray(corrupt.read_bytes())
    blob[len(blob) // 3:len(blob) // 3 + 64] = bytes(64)  # inside the compressed 'l'
    corrupt.write_bytes(bytes(blob))
    assert_load_fails_naming(corrupt, ["not a valid .npz file"])
    vast = tmp_path / "vast.npz"
    header = np.lib.format.header_data_from_array_1_0(np.zeros(1))
    header["shape"] = (10**12,)
    member = io.BytesIO()
    np.lib.format.write_array_header_1_0(member, header)
    with zipfile.ZipFile(vast, "w") as z:
        z.writestr("t.npy", member.getvalue() + bytes(8))
    assert_load_fails_naming(vast, ["array 't' claims shape (1000000000000,), more data than "
                                    "the file holds"])  # before numpy allocates it
    single = tmp_path / "single.npz"  # np.save's .npy under an .npz name: np.load hands
    with open(single, "wb") as f:  # back an array, no archive (a sweep found a traceback)
        np.save(f, np.zeros((5, 17)))
    assert_load_fails_naming(single, ["a single .npy array, not a .npz archive"])


def test_npz_not_a_zip(tmp_path):
    path = tmp_path / "fake.npz"
    path.write_text(csv_text())
    with pytest.raises(InputError, match="fake.npz: not a valid .npz file") as err:
        data.load(path)
    assert "\n" not in str(err.value)


# ----------------------------------------------------------------------- safe save
@pytest.mark.parametrize("suffix, writer", [(".csv", "savetxt"), (".npz", "savez")])
def test_failed_save_leaves_existing_file_intact(tmp_path, monkeypatch, suffix, writer):
    path = tmp_path / f"keep{suffix}"
    data.save(random_dataset(seed=1), path)
    before = path.read_bytes()

    def fail_half_way(f, *args, **kwargs):
        f.write(b"partial")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(np, writer, fail_half_way)
    with pytest.raises(InputError, match=f"keep{suffix}: cannot write"):
        data.save(random_dataset(seed=2), path)
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == [path.name]  # no temporary left


def test_save_into_missing_folder(tmp_path):
    with pytest.raises(InputError, match="no_such_dir"):
        data.save(random_dataset(), tmp_path / "no_such_dir" / "log.csv")


# ----------------------------------------------------------------------- episodes
def test_episodes_of_concatenated_runs():
    a, b, c = numbered_dataset(5), numbered_dataset(3), numbered_dataset(4)
    d = Dataset.concat([a, b, c])
    assert len(d) == 12
    assert d.episodes() == [(0, 5), (5, 8), (8, 12)]


def test_episodes_split_on_gaps_not_on_jitter():
    t = np.array([0.0, 1.0, 2.2, 3.0, 10.0, 11.0, 11.0, 12.4]) * DT_S
    d = Dataset(t, np.zeros((8, 2)), np.zeros((8, 11)), np.zeros((8, 3)))
    # 2.2 -> 3.0 is jitter; 3 -> 10 a gap; 11 -> 11 does not advance; 1.4 dt is jitter.
    assert d.episodes() == [(0, 4), (4, 6), (6, 8)]


def test_dataset_checks_shapes():
    with pytest.raises(ValueError, match="sensors"):
        Dataset(np.zeros(4), np.zeros((4, 2)), np.zeros((4, 10)), np.zeros((4, 3)))


# ----------------------------------------------------------------------- windows
def test_windows_entry_by_entry():
    d = numbered_dataset(6)
    X, Y, t_index = data.windows(d, n_d=2, d_d=3)
    p = 2 * 2 + 3 * 3 + 11
    assert X.shape == (3, p) and Y.shape == (3, 3)
    np.testing.assert_array_equal(t_index, [2, 3, 4])  # needs y_{t-2} and y_{t+1}
    # Row for t = 2, written out: u_2, u_1 | y_2, y_1, y_0 | l_2  -> target y_3.
    expected = (
        [20, 21, 10, 11] + [200, 201, 202, 100, 101, 102, 0, 1, 2] + [2000 + c for c in range(11)]
    )
    np.testing.assert_array_equal(X[0], expected)
    np.testing.assert_array_equal(Y[0], [300, 301, 302])
    for row, t in enumerate(t_index):
        for k in range(2):
            for i in range(2):  # control i at lag k is column m k + i (Eq. first_derivative)
                assert X[row, 2 * k + i] == 10 * (t - k) + i
        for k in range(3):
            for j in range(3):
                assert X[row, 4 + 3 * k + j] == 100 * (t - k) + j
        np.testing.assert_array_equal(X[row, 13:], 1000 * t + np.arange(11))
        np.testing.assert_array_equal(Y[row], 100 * (t + 1) + np.arange(3))


def test_input_names_match_layout():
    names = data.input_names(3, 2)
    assert len(names) == 3 * 2 + 2 * 3 + 11
    assert names[:4] == ["u0[t]", "u1[t]", "u0[t-1]", "u1[t-1]"]
    assert names[2 * 2 + 1] == "u1[t-2]"
    assert names[6:9] == ["y0[t]", "y1[t]", "y2[t]"] and names[11] == "y2[t-1]"
    assert names[-1] == "l10[t]" and names[-11] == "l0[t]"


def test_windows_never_cross_episodes():
    d = Dataset.concat([numbered_dataset(6), numbered_dataset(2), numbered_dataset(5)])
    X, Y, t_index = data.windows(d, n_d=3, d_d=1)
    # Episode rows 0-5, 6-7 (too short for 3 lags + target), 8-12.
    np.testing.assert_array_equal(t_index, [2, 3, 4, 10, 11])
    starts = np.array([a for a, _ in d.episodes()])
    for row, t in enumerate(t_index):
        first = starts[starts <= t].max()
        assert t - 2 >= first and (t + 1) not in starts
        np.testing.assert_array_equal(Y[row], d.position_mm[t + 1])


def test_windows_empty_and_bad_lags():
    X, Y, t_index = data.windows(numbered_dataset(3), n_d=3, d_d=3)
    assert X.shape == (0, 26) and Y.shape == (0, 3) and t_index.shape == (0,)
    with pytest.raises(InputError, match="n_d = 0"):
        data.windows(numbered_dataset(5), n_d=0, d_d=1)


# ----------------------------------------------------------------------- collect
@pytest.fixture(scope="module")
def collected():
    lines = []
    return data.collect(2, seed=3, log=lines.append), lines


@pytest.mark.xdist_group("data_module_fixtures")  # computed once
def test_collect_shapes_episodes_and_progress(collected):
    d, lines = collected
    T = 7200
    assert (d.t_s.shape, d.u_rad.shape, d.sensors.shape, d.position_mm.shape) == (
        (2 * T,),
        (2 * T, 2),
        (2 * T, 11),
        (2 * T, 3),
    )
    assert d.episodes() == [(0, T), (T, 2 * T)]
    assert d.t_s[0] == 0 and d.t_s[T] == 0
    assert d.t_s[T - 1] == pytest.approx((T - 1) * DT_S)
    assert np.all(np.isfinite(d.sensors)) and d.sensors.min() >= 0 and d.sensors.max() <= 1
    assert len(lines) == 10 and lines[-1] == f"collect: 100% ({T}/{T} steps)"
    assert lines[3] == f"collect: 40% ({4 * T // 10}/{T} steps)"


@pytest.mark.xdist_group("data_module_fixtures")  # computed once
def test_collect_time_alignment(collected):
    d, _ = collected
    p = PlantParams()
    U = excitation.sequence(2, (3, data.EXCITATION_STREAM), p.u_min_rad, p.u_max_rad,
                            p.u_start_rad)
    np.testing.assert_array_equal(d.u_rad, U.reshape(-1, 2))
    # Row 0 of each episode holds what reset() reads, before any command acted.
    obs = SoftActuator(seed=3, batch=2).reset()
    np.testing.assert_array_equal(d.sensors[[0, 7200]], obs.sensors)
    np.testing.assert_array_equal(d.position_mm[[0, 7200]], obs.position_mm)
    # data.layout, what train-all checks its folds on before it collects: the same rows
    planned = data.layout(2, seed=3)
    np.testing.assert_array_equal(planned.t_s, d.t_s)
    np.testing.assert_array_equal(planned.u_rad, d.u_rad)
    assert planned.sensors.shape == d.sensors.shape and not np.any(planned.sensors)
    assert planned.position_mm.shape == d.position_mm.shape and not np.any(planned.position_mm)


@pytest.mark.xdist_group("data_module_fixtures")  # computed once
def test_collect_deterministic_per_seed(collected):
    d, _ = collected
    again = data.collect(2, seed=3)
    assert_datasets_close(again, d, dict.fromkeys(FIELDS, 0.0))


@pytest.mark.xdist_group("data_module_fixtures")  # computed once
def test_collect_with_loads_hangs_them_per_repeat(collected):
    d, _ = collected
    p = PlantParams()
    loaded = data.collect(2, seed=3, params=p, max_load_g=150.0)
    assert p.load_g == 0.0  # the caller's parameters are left alone
    np.testing.assert_array_equal(loaded.u_rad, d.u_rad)  # same commands, same streams
    L = excitation.load_schedule(2, 7200, (3, data.LOAD_STREAM), 150.0).reshape(-1)  # [g]
    # A load applied during [t, t+1) shows from row t+1; 2 s after it went on, the mesh
    # hangs lower than in the unloaded run, by more the heavier it is (+137 g: -4 mm).
    on = np.flatnonzero((L[:-240] > 50.0) & (L[240:] == L[:-240])) + 240  # held 2 s
    dy2 = loaded.position_mm[on, 2] - d.position_mm[on, 2]
    assert on.size > 500 and np.mean(dy2) < -2.0, (on.size, np.mean(dy2))
    off = np.flatnonzero(np.convolve(L, np.ones(480), "full")[:L.size] == 0)  # 4 s unloaded
    assert off.size > 1000
    # 4 s after a load came off the mesh is back, but for creep (15 s branch) near the rest
    gap = np.abs(loaded.position_mm[off, 2] - d.position_mm[off, 2])
    assert np.median(gap) < 0.1 and np.percentile(gap, 90) < 0.6, gap
    assert not np.array_equal(loaded.sensors, d.sensors)
    same = data.collect(2, seed=3, max_load_g=0.0)
    assert_datasets_close(same, d, dict.fromkeys(FIELDS, 0.0))


def test_collect_refuses_loads_beyond_the_limit_before_simulating(monkeypatch):
    """max_load_g, and params.load_g plus it (what hangs at once), must stay within
    MAX_LOAD_G; the limit itself is accepted. Checked before a plant is built."""
    class Simulated(Exception):
        pass

    def no_simulation(*args, **kwargs):
        raise Simulated

    monkeypatch.setattr(data, "SoftActuator", no_simulation)
    for base_g, max_g in ((0.0, MAX_LOAD_G), (MAX_LOAD_G / 2, MAX_LOAD_G / 2),
                          (MAX_LOAD_G, 0.0)):
        with pytest.raises(Simulated):
            data.collect(1, 0, params=PlantParams(load_g=base_g), max_load_g=max_g)
    above = float(np.nextafter(MAX_LOAD_G, np.inf))
    with pytest.raises(InputError, match=rf"^max_load_g {above!r}: must be a finite mass "
                                         r">= 0 and <= 50000 g"):
        data.collect(1, 0, max_load_g=above)
    with pytest.raises(InputError, match=r"^params.load_g \+ max_load_g 60000.0: must be a "
                                         r"finite mass >= 0 and <= 50000 g"):
        data.collect(1, 0, params=PlantParams(load_g=30000.0), max_load_g=30000.0)
