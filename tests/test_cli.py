"""The command line, end to end in a subprocess: outputs, and bad input handled cleanly."""

import json
import os
import stat
import subprocess
import sys

import numpy as np
import pytest
from helpers import assert_clean_error

from nlsoft_min import cli, data
from nlsoft_min.errors import InputError
from nlsoft_min.files import atomic_open, check_writable


def run(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "nlsoft_min", *map(str, args)],
                          capture_output=True, text=True, cwd=cwd, timeout=300)


@pytest.fixture(scope="module")
def log_csv(tmp_path_factory):
    """A short twin log written the way `collect` writes it (two episodes of 20 s)."""
    full = data.collect(2, seed=5)
    keep = np.concatenate([np.arange(s, s + 2400) for s, _ in full.episodes()])
    ds = data.Dataset(full.t_s[keep], full.u_rad[keep], full.sensors[keep],
                      full.position_mm[keep])
    path = tmp_path_factory.mktemp("logs") / "twin.csv"
    data.save(ds, path)
    return path


def test_collect_writes_the_documented_csv(tmp_path):
    out = tmp_path / "run.csv"
    result = run("collect", "--repeats", 1, "--seed", 3, "--out", out)
    assert result.returncode == 0, result.stderr
    header = out.read_text().splitlines()[0]
    assert header == ",".join(data.COLUMNS)
    ds = data.load(out)
    assert len(ds) == 7200 and "collect: 100%" in result.stderr


@pytest.mark.xdist_group("cli_module_fixtures")  # computed once
def test_train_writes_weights_and_a_json_report(log_csv, tmp_path):
    out = tmp_path / "gru.json"
    result = run("train", "--model", "gru", "--data", log_csv, "--folds", 2, "--epochs", 2,
                 "--rollout-fresh-steps", 6, "--rollout-held-steps", 3, "--rollout-epochs", 1,
                 "--out", out, "--json", "-")
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    assert report["model"] == "gru" and report["n_params"] == 468
    assert report["flash_bytes"] == 1872 and len(report["l2_mm"]["folds"]) == 2
    assert "epoch 1/2" in result.stderr  # progress per epoch
    weights = json.loads(out.read_text())
    assert weights["provenance"]["l2_mm"] == report["l2_mm"]
    evaluated = run("evaluate", "--weights", out, "--data", log_csv, "--json", "-")
    assert evaluated.returncode == 0, evaluated.stderr
    # --json -: the JSON alone on stdout, the readable summary on stderr
    assert json.loads(evaluated.stdout)["gru"]["weights"] == str(out)
    assert "one step" in evaluated.stderr and "free run" in evaluated.stderr


@pytest.mark.xdist_group("cli_module_fixtures")  # computed once
def test_unknown_model_name(log_csv, tmp_path):
    assert_clean_error(run("train", "--model", "rnn", "--data", log_csv, "--out",
                           tmp_path / "x.json"), "rnn", "fc, gru, lstm")


@pytest.mark.parametrize("case", ["missing column", "wrong type", "nan", "empty", "absent"])
@pytest.mark.xdist_group("cli_module_fixtures")  # computed once
def test_bad_csv_is_reported_and_nothing_is_overwritten(case, log_csv, tmp_path):
    lines = log_csv.read_text().splitlines()
    bad = tmp_path / "bad.csv"
    if case == "missing column":
        rows = [",".join(line.split(",")[:-1]) for line in lines[:50]]
        fragment = "y2"
    elif case == "wrong type":
        rows = lines[:50]
        rows[7] = rows[7].replace(rows[7].split(",")[2], "abc", 1)
        fragment = "abc"
    elif case == "nan":
        rows = lines[:50]
        cells = rows[9].split(",")
        cells[5] = "nan"
        rows[9] = ",".join(cells)
        fragment = "l2"
    elif case == "empty":
        rows = []
        fragment = "bad.csv"
    if case != "absent":
        bad.write_text("\n".join(rows) + "\n")
    else:
        fragment = "bad.csv"
    out = tmp_path / "weights.json"
    out.write_text("precious")
    assert_clean_error(run("train", "--model", "fc", "--data", bad, "--out", out), "bad.csv",
                       fragment)
    assert out.read_text() == "precious"


@pytest.mark.parametrize("case", ["truncated", "edited", "other format", "vast n_d"])
def test_bad_weights_are_reported(case, tmp_path):
    from nlsoft_min.model import RecursiveModel, save_model

    path = tmp_path / "w.json"
    save_model(RecursiveModel("fc"), path)
    text = path.read_text()
    if case == "truncated":
        path.write_text(text[: len(text) // 3])
        fragment = "not valid JSON"
    elif case == "edited":
        doc = json.loads(text)
        doc["layers"][0]["params"]["weight"] = doc["layers"][0]["params"]["weight"][:-1]
        path.write_text(json.dumps(doc))
        fragment = "shape"
    elif case == "vast n_d":  # once built before its layers were read: killed for memory
        doc = json.loads(text)
        doc["n_d"], doc["p"] = 10**8, 2 * 10**8 + 3 * doc["d_d"] + 11
        path.write_text(json.dumps(doc))
        fragment = "n_d and d_d must be in 1 .. 1000, got 100000000"
    else:
        path.write_text(json.dumps({"class_name": "Sequential", "config": {}}))
        fragment = "not an nlsoft-min weights file"
    ds = tmp_path / "d.csv"
    ds.write_text(",".join(data.COLUMNS) + "\n" + "\n".join(
        ",".join(["%.6f" % (k / 120)] + ["0.1"] * 16) for k in range(20)) + "\n")
    assert_clean_error(run("evaluate", "--weights", path, "--data", ds), "w.json", fragment)


def test_bad_values_and_arguments(tmp_path):
    assert_clean_error(run("collect", "--repeats", 0, "--out", tmp_path / "a.csv"), "--repeats")
    for args in (("collect", "--out", tmp_path / "a.csv"), ("evaluate", "--weights", "fc"),
                 ("train-all", "--out-dir", tmp_path)):  # 1e9 once grew memory for good
        assert_clean_error(run(*args, "--repeats", 10**9), f"--repeats {10**9}: at most 1000")
    for command in ("track", "table", "robust"):  # 1e8 runs never ended
        assert_clean_error(run(command, "--runs", 1001), "--runs 1001: at most 1000")
    assert_clean_error(run("disturb", "--plot", tmp_path / "x.txt"), "x.txt", ".png")
    assert_clean_error(run("collect", "--out", tmp_path / "a.txt"), "a.txt")
    assert_clean_error(run("collect", "--repeats", "many", "--out", tmp_path / "a.csv"),
                       "many")
    assert_clean_error(run("frobnicate"), "frobnicate")
    assert not (tmp_path / "a.csv").exists()
    assert_clean_error(run("train-all", "--models", "rnn", "--out-dir", tmp_path), "rnn")
    # Checked before the work: evaluate once simulated its data first (progress lines, then
    # the error); disturb named the load as load_g.
    assert_clean_error(run("evaluate", "--weights", tmp_path / "nosuch.json", "--repeats", 1),
                       "nosuch.json")
    assert_clean_error(run("disturb", "--load-g", -1), "--load-g -1")
    for k in (-1, 1):  # a 1-step rollout is stage 1's loss: it once switched the term off
        for option in ("--rollout-fresh-steps", "--rollout-held-steps"):
            assert_clean_error(run("train", "--model", "fc", "--data", tmp_path / "none.csv",
                                   "--out", tmp_path / "w.json", option, k),
                               f"{option} {k}: must be")
    assert not any(tmp_path.iterdir())


def test_train_all_seeds_are_the_shipped_ones():
    from nlsoft_min.cli import SHIPPED_SEEDS, WEIGHTS_DIR
    from nlsoft_min.model import load_model
    for name, seed in SHIPPED_SEEDS.items():
        model = load_model(WEIGHTS_DIR / f"{name}.json")
        assert model.provenance["config"]["seed"] == seed, name


def test_shipped_weights_come_from_the_shipped_data_set():
    from nlsoft_min.cli import SHIPPED_DATA, SHIPPED_SEEDS, WEIGHTS_DIR
    from nlsoft_min.model import load_model
    for name in SHIPPED_SEEDS:
        data_doc = load_model(WEIGHTS_DIR / f"{name}.json").provenance["data"]
        assert {key: data_doc[key] for key in SHIPPED_DATA} == SHIPPED_DATA, name
        assert data_doc["command"] == ("nlsoft-min collect --repeats 40 --seed 1 "
                                       "--max-load-g 150"), name


def test_bad_load_masses(tmp_path):
    for bad in ("-5", "nan", "inf"):
        assert_clean_error(run("collect", "--max-load-g", bad, "--out", tmp_path / "a.csv"),
                           "--max-load-g")
        assert_clean_error(run("train-all", "--max-load-g", bad, "--out-dir", tmp_path),
                           "--max-load-g")
    assert not any(tmp_path.iterdir())


@pytest.mark.xdist_group("cli_module_fixtures")  # computed once
def test_a_report_path_in_a_missing_folder_is_refused_before_any_work(log_csv, tmp_path):
    weights = tmp_path / "mine.json"
    weights.write_text("my weights")  # must survive the refused command
    assert_clean_error(run("train", "--model", "gru", "--data", log_csv, "--folds", 2,
                           "--out", weights, "--json", tmp_path / "nodir" / "r.json"),
                       "--json", "nodir", "does not exist")
    assert weights.read_text() == "my weights"
    assert_clean_error(run("demo", "--out", tmp_path, "--json", tmp_path / "nodir" / "d.json"),
                       "--json", "nodir")
    assert_clean_error(run("hil", "--simulate-device", "--csv", tmp_path / "nodir" / "r.csv"),
                       "--csv", "nodir")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mine.json"]


@pytest.mark.skipif(not (os.path.isdir("/proc/self") and hasattr(os, "mkfifo")),
                    reason="needs Linux's /proc (a folder that refuses files, even to root) "
                           "and named pipes")
def test_outputs_where_no_file_can_be_made_are_refused_before_any_work(log_csv, tmp_path):
    """/proc exists but takes no new file: the report was refused only at its write, after
    train had replaced the weights (a review found it); a pipe or a device given as the
    report was replaced by a regular file."""
    weights = tmp_path / "mine.json"
    weights.write_text("my weights")
    assert_clean_error(run("train", "--model", "fc", "--data", log_csv, "--folds", 2,
                           "--out", weights, "--json", "/proc/r.json"),
                       "--json /proc/r.json: cannot write in /proc")
    assert weights.read_text() == "my weights"
    assert_clean_error(run("demo", "--out", "/proc"), "--out /proc: cannot write in /proc")
    pipe = tmp_path / "pipe"
    os.mkfifo(pipe)
    assert_clean_error(run("evaluate", "--weights", "fc", "--data", log_csv, "--json", pipe),
                       f"--json {pipe}: not a regular file")
    assert stat.S_ISFIFO(pipe.stat().st_mode)
    with pytest.raises(InputError, match="not a regular file"), atomic_open(pipe) as f:
        f.write("{}")
    assert stat.S_ISFIFO(pipe.stat().st_mode)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mine.json", "pipe"]


def test_a_read_only_output_is_not_replaced(tmp_path, monkeypatch):
    """A file this user may not write was replaced (a rename needs only the folder's
    permission) and lost its mode. Root may write any file, so os.access is made to
    answer as for a user without write access to it."""
    mine = tmp_path / "mine.json"
    mine.write_text("my report")
    real_access = os.access
    monkeypatch.setattr(os, "access", lambda p, mode: (
        mode != os.W_OK or os.fspath(p) != os.fspath(mine)) and real_access(p, mode))
    with pytest.raises(InputError, match="mine.json: the file is read-only, not replaced"):
        check_writable(str(mine), mine)
    with pytest.raises(InputError, match="the file is read-only"), atomic_open(mine) as f:
        f.write("{}")
    assert mine.read_text() == "my report" and sorted(tmp_path.iterdir()) == [mine]


def test_an_output_folder_that_is_a_file_is_refused(tmp_path):
    afile = tmp_path / "afile"
    afile.write_text("mine")  # must survive the refused commands
    for args in (("demo", "--out", afile), ("figures", "--out", afile),
                 ("train-all", "--out-dir", afile)):
        assert_clean_error(run(*args), f"{args[-2]} {afile}: not a folder")
    assert afile.read_text() == "mine" and sorted(tmp_path.iterdir()) == [afile]


def test_json_to_stdout_is_the_json_alone():
    result = run("track", "--seconds", 1.5, "--json", "-")
    assert result.returncode == 0, result.stderr
    doc = json.loads(result.stdout)
    assert doc["path"] == "eight" and np.isfinite(doc["rmse_mm"]["mean"])
    assert "eight: RMSE" in result.stderr


@pytest.mark.xdist_group("cli_module_fixtures")  # computed once
def test_evaluate_keeps_two_files_of_one_architecture_apart(log_csv, tmp_path):
    from nlsoft_min.cli import WEIGHTS_DIR
    from nlsoft_min.model import RecursiveModel, save_model

    mine = tmp_path / "my_gru.json"
    save_model(RecursiveModel("gru", seed=3), mine)  # untrained: far worse than the shipped
    shipped = WEIGHTS_DIR / "gru.json"
    result = run("evaluate", "--weights", shipped, mine, "--data", log_csv, "--json", "-")
    assert result.returncode == 0, result.stderr
    doc = json.loads(result.stdout)
    assert set(doc) == {str(shipped), str(mine)}
    assert doc[str(shipped)]["l2_mm"] < doc[str(mine)]["l2_mm"]
    assert str(mine) in result.stderr  # the summary row names the file


@pytest.mark.parametrize("command", [("collect", "--repeats", 1), ("track",),
                                     ("evaluate", "--weights", "weights/gru.json"),
                                     ("demo",)])
def test_a_negative_seed_is_refused(command, tmp_path):
    out = ("--out", tmp_path / "a.csv") if command[0] == "collect" else ()
    assert_clean_error(run(*command, *out, "--seed", -1), "--seed -1", "0 or more")
    assert not any(tmp_path.iterdir())


@pytest.mark.parametrize("seconds, fragment", [(0, "positive"), (-1, "positive"),
                                               ("nan", "positive"), ("inf", "positive"),
                                               (0.005, "ramp"), (1, "ramp")])
def test_bad_run_lengths_are_refused(seconds, fragment):
    assert_clean_error(run("track", "--seconds", seconds), "--seconds", fragment)


def test_a_run_too_short_to_score_is_refused(tmp_path):
    hil = run("hil", "--simulate-device", "--seconds", 0)
    assert_clean_error(hil, "--seconds", "positive")
    one = tmp_path / "one.csv"
    one.write_text("t,y0,y1,y2\n0,0,0,0\n")
    assert_clean_error(run("track", "--path", one), "0 samples", "ramp")
    short = tmp_path / "short.csv"  # 0.5 s: over before the 1 s ramp that the RMSE skips
    short.write_text("t,y0,y1,y2\n" + "".join(f"{k / 120:.6f},0,0,0\n" for k in range(60)))
    assert_clean_error(run("track", "--path", short), "ramp", "--seconds")


@pytest.mark.parametrize("setting, fragment", [("load_g=-50", "mass"),
                                               ("stiffness_scale=-1", "> 0"),
                                               ("substeps=0", "> 0"),
                                               ("substeps=1.5", "'1.5' is not a whole number"),
                                               ("sensor_noise=-0.01", ">= 0")])
def test_plant_settings_out_of_range_are_refused(setting, fragment):
    assert_clean_error(run("track", "--plant", setting), "--plant", setting.split("=")[0],
                       fragment)


@pytest.mark.xdist_group("cli_module_fixtures")  # computed once
def test_too_little_data_names_the_file_and_the_option(log_csv, tmp_path):
    lines = log_csv.read_text().splitlines()
    tiny = tmp_path / "tiny.csv"
    tiny.write_text("\n".join(lines[:4]) + "\n")  # 3 samples
    assert_clean_error(run("train", "--model", "fc", "--data", tiny, "--folds", 2,
                           "--out", tmp_path / "w.json"), "tiny.csv", "--folds 2")
    small = tmp_path / "small.csv"
    small.write_text("\n".join(lines[:100]) + "\n")  # 99 samples: fewer than a 240-step rollout
    assert_clean_error(run("train", "--model", "fc", "--data", small, "--folds", 2,
                           "--epochs", 1, "--rollout-fresh-steps", 240, "--out",
                           tmp_path / "w.json"), "small.csv", "--rollout-fresh-steps")
    two = tmp_path / "two.csv"
    two.write_text("\n".join(lines[:3]) + "\n")
    assert_clean_error(run("evaluate", "--weights", "weights/fc.json", "--data", two),
                       "two.csv", "no model input window")
    assert not (tmp_path / "w.json").exists()


def test_a_zero_horizon_names_the_option():
    assert_clean_error(run("track", "--horizon", 0), "--horizon 0")


@pytest.mark.xdist_group("cli_module_fixtures")  # computed once
def test_outputs_that_cannot_be_written_are_refused_first(log_csv, tmp_path):
    assert_clean_error(run("track", "--json", tmp_path), "--json", "is a folder")
    assert_clean_error(run("hil", "--simulate-device", "--csv", "-", "--json", "-"),
                       "--csv - and --json -")
    assert_clean_error(run("evaluate", "--weights", "weights/gru.json", "weights/gru.json",
                           "--data", log_csv), "weights/gru.json: given twice")
    assert_clean_error(run("hil", "--simulate-device", "--seconds", 0.5), "--seconds 0.5",
                       "ramp")
    assert not any(tmp_path.iterdir())


@pytest.mark.xdist_group("cli_module_fixtures")  # computed once
def test_too_many_folds_are_refused_before_training(log_csv, tmp_path):
    lines = log_csv.read_text().splitlines()
    small = tmp_path / "small.csv"
    small.write_text("\n".join(lines[:61]) + "\n")  # 60 samples: 8 folds leave 6 per block
    assert_clean_error(run("train", "--model", "fc", "--data", small, "--folds", 8,
                           "--rollout-fresh-steps", 0, "--rollout-held-steps", 0,
                           "--out", tmp_path / "w.json"), "small.csv", "--folds 8", "10")
    every = run("train-all", "--repeats", 1, "--folds", 5000, "--out-dir", tmp_path)
    assert_clean_error(every, "the data to collect (fc): --folds 5000")  # before collecting
    assert sorted(p.name for p in tmp_path.iterdir()) == ["small.csv"]


def test_a_twin_driven_out_of_its_working_range_is_reported():
    assert_clean_error(run("track", "--plant", "stiffness_scale=1e6", "--seconds", 2),
                       "diverged", "stiffness_scale=1000000.0")


@pytest.mark.parametrize("args, fragments", [
    (("--horizon", 1001), ("--horizon 1001", "at most 1000")),
    (("--seconds", 1e9), ("--seconds 1e+09", "up to 3600 s")),
    (("--seconds", 1e308), ("--seconds 1e+308", "up to 3600 s")),
])
def test_sizes_beyond_memory_are_refused_before_any_work(args, fragments):
    assert_clean_error(run("track", *args), *fragments)  # asked for 671 GB and 894 GB


def test_a_path_file_too_long_or_outside_the_workspace_is_refused(tmp_path):
    long = tmp_path / "long.csv"  # two rows 1e12 s apart: a grid of 1.2e14 samples
    long.write_text("t,y0,y1,y2\n0,0,0,0\n1e12,0,0,0\n")
    assert_clean_error(run("track", "--path", long), "long.csv: t spans 1e+12 s", "3600 s")
    assert_clean_error(run("deploy", "--dry-run", "--port", "/dev/null", "--stage",
                           tmp_path / "stage", "--path", long), "long.csv: t spans")
    far = tmp_path / "far.csv"  # finite, but its RMSE overflowed to inf
    far.write_text("t,y0,y1,y2\n" + "".join(f"{k / 120:.6f},{1e300 if k > 200 else 0},0,0\n"
                                            for k in range(300)))
    for command in ("track", "hil --simulate-device"):  # hil: before the board gets anything
        assert_clean_error(run(*command.split(), "--path", far), "path 'far.csv' leaves the "
                           "model's workspace at sample 201, (1e+300, ", "would refuse it")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["far.csv", "long.csv"]


@pytest.mark.xdist_group("cli_module_fixtures")  # computed once
def test_an_output_that_is_also_another_options_file_is_refused(log_csv, tmp_path):
    data_copy = tmp_path / "log.csv"
    data_copy.write_text(log_csv.read_text())
    same = tmp_path / "same.json"
    assert_clean_error(run("train", "--model", "fc", "--data", data_copy, "--out", same,
                           "--json", same), "--json", "also given as --out")
    assert_clean_error(run("evaluate", "--weights", "weights/fc.json", "--data", data_copy,
                           "--json", data_copy), f"--json {data_copy}: also given as --data")
    assert data_copy.read_text() == log_csv.read_text() and not same.exists()
    assert_clean_error(run("train-all", "--out-dir", tmp_path, "--json", tmp_path / "gru.json"),
                       "gru.json: also given as --out-dir")  # its report over the GRU
    golden_file = tmp_path / "g.json"
    golden_file.write_text("{}")
    assert_clean_error(run("golden", "verify", golden_file, "--json", golden_file),
                       "also one of the golden files given")  # there is no --files option
    assert golden_file.read_text() == "{}"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["g.json", "log.csv"]


def test_the_same_file_check_knows_path_and_model_names(tmp_path):
    """--path eight is a path's name and --weights fc the shipped weights file, checked in
    process (a regression here would write the report over weights/fc.json)."""
    parse = cli.build_parser().parse_args
    with pytest.raises(InputError, match="--json weights/fc.json: also given as --weights"):
        cli._check_distinct(parse(["evaluate", "--weights", "fc", "--json", "weights/fc.json"]))
    cli._check_distinct(parse(["track", "--weights", "fc", "--json", "fc"]))  # ./fc is not it
    for words, what in ((["bench", "--json", "weights/lstm.json"], "shipped weights"),
                        (["table", "--json", "weights/fc.json"], "shipped weights"),
                        (["demo", "--json", "weights/gru.json"], "shipped weights"),
                        (["footprint", "--json", "weights/gru.json"], "shipped weights"),
                        (["golden", "verify", "--json", "tests/golden/fc_chain.json"],
                         "golden files")):  # the files they read when none is given
        with pytest.raises(InputError, match=f"{words[-1]}: also one of the {what} it reads"):
            cli._check_distinct(parse(words))
    cli._check_distinct(parse(["bench", "--weights", "lstm", "--json", "weights/fc.json"]))
    cli._check_distinct(parse(["demo", "--json", "weights/fc.json"]))  # it reads the GRU only
    done = run("track", "--path", "eight", "--seconds", "2", "--json", "eight", cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    assert json.loads((tmp_path / "eight").read_text())["path"] == "eight"


def test_an_empty_file_name_and_the_servo_limits_as_plant_keys_are_refused(tmp_path):
    assert_clean_error(run("track", "--json", ""), "--json '': an empty name")
    assert_clean_error(run("evaluate", "--weights", "weights/fc.json", "--data", ""),
                       "--data '': an empty name")  # not: collect fresh data
    assert_clean_error(run("demo", "--out", ""), "--out '': an empty name")  # not: here
    assert_clean_error(run("demo", "--out", tmp_path, "--json", tmp_path / "demo_eight.csv"),
                       "--json", "the demo writes")
    assert_clean_error(run("bench", "--horizon", 200000), "--horizon 200000: at most 1000")
    assert not any(tmp_path.iterdir())
    listed = run("track", "--plant", "foo=1")  # the keys offered are the settable ones
    assert_clean_error(listed, "KEY one of creep_scale", "substeps")
    assert "u_min_rad" not in listed.stderr


def test_demo_refuses_a_plot_it_cannot_write_before_the_run(tmp_path):
    (tmp_path / "demo_eight.png").mkdir()
    assert_clean_error(run("demo", "--out", tmp_path), "demo_eight.png: is a folder")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["demo_eight.png"]


@pytest.mark.xdist_group("cli_module_fixtures")  # computed once
def test_data_beyond_float32_are_refused_before_training(log_csv, tmp_path):
    ds = data.load(log_csv)
    huge = tmp_path / "huge.npz"  # positions in units 1e300 times too small: finite, absurd
    data.save(data.Dataset(ds.t_s, ds.u_rad, ds.sensors, ds.position_mm * 1e300), huge)
    out = tmp_path / "w.json"
    assert_clean_error(run("train", "--model", "fc", "--data", huge, "--out", out),
                       f"{huge}: row 0 (0-based), column 'y0': ", "beyond float32's range")
    assert not out.exists()


def test_the_shipped_weights_go_by_name_as_for_hil_and_deploy(tmp_path):
    out = tmp_path / "t.json"
    by_name = run("track", "--weights", "fc", "--seconds", 1.5, "--json", out)
    assert by_name.returncode == 0, by_name.stderr
    by_file = run("track", "--weights", "weights/fc.json", "--seconds", 1.5, "--json", "-")
    assert json.loads(out.read_text())["rmse_mm"] == json.loads(by_file.stdout)["rmse_mm"]


def test_a_carry_state_model_is_refused_naming_its_file(tmp_path):
    from nlsoft_min.model import RecursiveModel, save_model

    path = tmp_path / "carry.json"
    save_model(RecursiveModel("gru", carry_state=True), path)
    for command in ("track", "robust", "disturb", "bench"):
        assert_clean_error(run(command, "--weights", path),
                           f"{path}: a carry_state model; the controller does not support")


def test_a_model_or_weights_file_given_twice_and_a_file_as_the_stage_are_refused(tmp_path):
    """Once: train-all blamed --out-dir for --models fc fc, bench ran fc twice, and a
    dry run of deploy took a file as its staging folder."""
    assert_clean_error(run("train-all", "--models", "fc", "fc", "--out-dir", tmp_path),
                       "--models fc: given twice")
    assert_clean_error(run("bench", "--weights", "fc", "fc"), "--weights fc: given twice")
    afile = tmp_path / "afile"
    afile.write_text("mine")
    assert_clean_error(run("deploy", "--port", "/dev/null", "--dry-run", "--stage", afile),
                       f"--stage {afile}: exists and was not made by nlsoft-min deploy")
    assert afile.read_text() == "mine" and sorted(tmp_path.iterdir()) == [afile]


def test_a_file_name_with_a_line_break_stays_one_error_line(tmp_path):
    assert_clean_error(run("collect", "--repeats", 1, "--out", tmp_path / "no\ndir" / "x.csv"),
                       "no\\ndir/x.csv: folder", "no\\ndir does not exist")


def test_running_out_of_memory_is_one_line(monkeypatch, capsys):
    """The last guard: an input that asks for more than the machine has, where no check
    caught it first, ends in one line, not a traceback."""
    def vast(args):
        raise MemoryError("Unable to allocate 65.5 TiB for an array")

    monkeypatch.setattr(cli, "cmd_track", vast)
    assert cli.main(["track"]) == 2
    assert capsys.readouterr().err == ("nlsoft-min: error: out of memory: the input asks for "
                                       "more than this machine has (Unable to allocate 65.5 "
                                       "TiB for an array)\n")
