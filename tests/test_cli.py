"""The command line, end to end in a subprocess: outputs, and bad input handled cleanly."""

import json
import subprocess
import sys

import numpy as np
import pytest
from helpers import assert_clean_error

from nlsoft_min import data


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
    assert "one step" in evaluated.stdout and "free run" in evaluated.stdout


def test_unknown_model_name(log_csv, tmp_path):
    assert_clean_error(run("train", "--model", "rnn", "--data", log_csv, "--out",
                           tmp_path / "x.json"), "rnn", "fc, gru, lstm")


@pytest.mark.parametrize("case", ["missing column", "wrong type", "nan", "empty", "absent"])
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


@pytest.mark.parametrize("case", ["truncated", "edited", "other format"])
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
    else:
        path.write_text(json.dumps({"class_name": "Sequential", "config": {}}))
        fragment = "not an nlsoft-min weights file"
    ds = tmp_path / "d.csv"
    ds.write_text(",".join(data.COLUMNS) + "\n" + "\n".join(
        ",".join(["%.6f" % (k / 120)] + ["0.1"] * 16) for k in range(20)) + "\n")
    assert_clean_error(run("evaluate", "--weights", path, "--data", ds), "w.json", fragment)


def test_bad_values_and_arguments(tmp_path):
    assert_clean_error(run("collect", "--repeats", 0, "--out", tmp_path / "a.csv"), "--repeats")
    assert_clean_error(run("collect", "--out", tmp_path / "a.txt"), "a.txt")
    assert_clean_error(run("collect", "--repeats", "many", "--out", tmp_path / "a.csv"),
                       "many")
    assert_clean_error(run("frobnicate"), "frobnicate")
    assert not (tmp_path / "a.csv").exists()
    assert_clean_error(run("train-all", "--models", "rnn", "--out-dir", tmp_path), "rnn")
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
