"""Closed-loop experiments: parameter overrides and the track summary."""

import json
import subprocess
import sys

import numpy as np
import pytest

from nlsoft_min import experiments, load_model
from nlsoft_min.controller import ControllerConfig
from nlsoft_min.errors import InputError
from nlsoft_min.experiments import plant_params, rmse_mm, run_path, track


def test_plant_overrides_parse_and_reject():
    p = plant_params(["load_g=50", "stiffness_scale=1.15", "substeps=12"])
    assert p.load_g == 50.0 and p.stiffness_scale == 1.15 and p.substeps == 12
    for bad, fragment in (["loadg=5"], "loadg"), (["load_g"], "KEY=VALUE"), \
            (["load_g=heavy"], "heavy"), (["u_min_rad=0"], "cannot be set"), \
            (["load_g=nan"], "cannot be set"):
        with pytest.raises(InputError, match=fragment):
            plant_params(bad)


def test_run_path_is_safe_and_measured():
    model = load_model("weights/gru.json")
    cfg = ControllerConfig()
    run = run_path(model, "eight", seed=1, config=cfg, seconds=2.0)
    u = run["u_rad"]
    assert u.shape == (239, 2) and np.all(np.isfinite(u))  # 240 path samples: 239 steps
    assert np.all(u >= np.asarray(cfg.u_min_rad)) and np.all(u <= np.asarray(cfg.u_max_rad))
    err = run["position_mm"] - run["reference_mm"]
    expected = np.sqrt(np.mean(np.sum(err[120:] ** 2, axis=1)))  # after the 1 s ramp
    assert rmse_mm(run) == pytest.approx(expected)


def test_track_summary_has_the_promised_keys():
    result = track(load_model("weights/fc.json"), "line", runs=2, seed=3, seconds=1.5)
    assert result["path"] == "line" and result["runs"] == 2
    assert len(result["rmse_mm"]["runs"]) == 2 and result["faults"] == 0
    assert result["rmse_mm"]["mean"] == pytest.approx(np.mean(result["rmse_mm"]["runs"]))
    assert 0 < result["step_ms"]["median"] <= result["step_ms"]["p99"]


def test_track_command_line(tmp_path):
    out = tmp_path / "t.json"
    r = subprocess.run([sys.executable, "-m", "nlsoft_min", "track", "--path", "pringle",
                        "--seconds", "1.5", "--plant", "load_g=50", "--json", str(out)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "RMSE" in r.stdout and json.loads(out.read_text())["path"] == "pringle"
    bad = subprocess.run([sys.executable, "-m", "nlsoft_min", "track", "--plant", "mass=3"],
                         capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1, bad.stderr


def test_bench_reports_every_piece_and_mode(tmp_path):
    from nlsoft_min.derivatives import MODES
    from nlsoft_min.experiments import bench

    r = bench(load_model("weights/gru.json"), N=3, steps=20, sweep=(1, 4), sweep_steps=5)
    for key in ("prediction_ms", "first_derivative_ms", "first_derivative_backprop_ms",
                "both_shared_ms", "first_and_second_ms"):
        assert 0 < r[key] < 1e3, (key, r[key])
    assert set(r["step_ms"]) == set(MODES) and set(r["step_ms_vs_N"]["chain"]) == {"1", "4"}
    out = tmp_path / "b.json"
    cmd = [sys.executable, "-m", "nlsoft_min", "bench", "--weights", "weights/fc.json",
           "--steps", "10", "--json", str(out)]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    assert json.loads(out.read_text())["rows"][0]["model"] == "fc" and "predict" in res.stdout


# ---------------------------------------------------------------- table, robust, disturb, demo
def test_table_rows_and_markdown(tmp_path):
    from nlsoft_min.cli import (
        TABLE_BEGIN,
        TABLE_END,
        _read_block_file,
        _replace_block,
        table_markdown,
    )
    from nlsoft_min.experiments import PAPER_TABLE1, table
    models = {name: load_model(f"weights/{name}.json") for name in ("fc", "gru")}
    doc = table(models, runs=1, seed=2, seconds=1.5)
    assert [r["model"] for r in doc["rows"]] == ["fc", "gru"]
    for row in doc["rows"]:
        assert row["n_params"] == models[row["model"]].n_params
        for path in ("eight", "pringle", "line"):
            assert row[path]["runs"] and row[path]["mean"] == pytest.approx(row[path]["runs"][0])
            assert row[path]["std"] == 0.0 and row[path]["faults"] == 0
    # the same seed and config give the same RMSE as track()
    again = track(models["gru"], "pringle", runs=1, seed=2, seconds=1.5)["rmse_mm"]["mean"]
    assert doc["rows"][1]["pringle"]["mean"] == pytest.approx(again, rel=1e-12)
    block = table_markdown(doc)
    assert f"(paper {PAPER_TABLE1['gru']['eight'][0]:.2f}" in block and block.count("\n") == 4
    md = tmp_path / "r.md"
    md.write_text(f"# R\n{TABLE_BEGIN}\nold\n{TABLE_END}\ntail\n")
    _replace_block(str(md), block)
    assert md.read_text() == f"# R\n{TABLE_BEGIN}\n{block}{TABLE_END}\ntail\n"
    bad = tmp_path / "nomarkers.md"
    bad.write_text("# no markers\n")
    with pytest.raises(InputError, match="nomarkers.md"):
        _replace_block(str(bad), block)
    assert bad.read_text() == "# no markers\n"
    backwards = tmp_path / "backwards.md"  # both markers, the end one first: it failed
    backwards.write_text(f"{TABLE_END}\nx\n{TABLE_BEGIN}\n")  # at the write, after the run
    with pytest.raises(InputError, match="backwards.md: needs one .* line and, after it"):
        _read_block_file(str(backwards))
    assert backwards.read_text() == f"{TABLE_END}\nx\n{TABLE_BEGIN}\n"


def test_robustness_ratios():
    from nlsoft_min.experiments import robustness
    model = load_model("weights/gru.json")
    doc = robustness(model, "line", runs=1, seed=0, seconds=1.5,
                     variants=("load_g=50", "stiffness_scale=1.15"))
    assert [v["plant"] for v in doc["variants"]] == ["load_g=50", "stiffness_scale=1.15"]
    for v in doc["variants"]:
        assert v["ratio"] == pytest.approx(v["rmse_mm"]["mean"] / doc["nominal"]["mean"])
    # a changed twin changes the run: the load variant differs from the nominal
    assert doc["variants"][0]["rmse_mm"]["mean"] != doc["nominal"]["mean"]


@pytest.fixture(scope="module")
def gru_disturbed():
    """The GRU's disturbance experiment with its defaults, seed 0 (two tests read it)."""
    return experiments.disturb(load_model("weights/gru.json"), seed=0)


@pytest.mark.xdist_group("gru_disturbed")  # one worker: the fixture runs once
def test_disturb_compares_closed_and_open_loop(gru_disturbed):
    from nlsoft_min.experiments import EM_WINDOW_S, LOAD_WINDOW_S, disturb
    model = load_model("weights/gru.json")
    doc = gru_disturbed
    runs = doc["runs"]
    base, closed, open_ = runs["undisturbed"], runs["closed"], runs["open"]
    a, b = (int(round(t * 120)) for t in LOAD_WINDOW_S)
    # before the load every run is the same run (same seed, same commands)
    assert np.array_equal(open_["position_mm"][:a], base["position_mm"][:a])
    assert np.array_equal(closed["position_mm"][:a], base["position_mm"][:a])
    assert np.array_equal(open_["u_rad"], base["u_rad"])  # replayed open loop
    # the load pulls the open-loop end effector down by millimetres
    dy2 = open_["position_mm"][a:b, 2] - base["position_mm"][a:b, 2]
    assert dy2.mean() < -1.0 and doc["y2_deviation_mm"]["open"] == pytest.approx(np.abs(dy2).mean())
    d = doc["y2_deviation_mm"]
    assert doc["rejection_ratio"] == pytest.approx(d["closed"] / d["open"])
    assert doc["faults"] == 0
    none = disturb(model, seed=0, load_g=0.0)
    assert none["rejection_ratio"] is None and none["y2_deviation_mm"]["open"] == 0.0
    # without the load the open-loop run moves exactly as the undisturbed one, and only the
    # EM channels read differently, only inside the EM window
    c, e = (int(round(t * 120)) for t in EM_WINDOW_S)
    o, u = none["runs"]["open"], none["runs"]["undisturbed"]
    assert np.array_equal(o["position_mm"], u["position_mm"])
    diff = np.abs(o["sensors"] - u["sensors"])  # (T, 11)
    assert diff[:c].max() == 0.0 and diff[e + 1:].max() == 0.0
    assert diff[c + 1:e, :7].max() == 0.0 and diff[c + 1:e, 7:].mean(axis=0).min() > 0.01
    with pytest.raises(InputError, match="load_g"):
        disturb(model, load_g=-5.0)


@pytest.mark.xdist_group("gru_disturbed")
def test_the_disturbance_settings_reject_the_load_without_chatter(gru_disturbed):
    """Q = DISTURB_Q (y0 all but free, as the authors' FC script) and Lambda = DISTURB_LAM:
    every shipped model's closed loop keeps y2 within half its open-loop drop, and the
    GRU's y2 ripples while loaded less than twice as much as unloaded. With the tracking
    Lambda = 1000 it chatters: more than four times."""
    from nlsoft_min.experiments import DISTURB_LAM, DISTURB_Q, disturb
    docs = {"fc": disturb(load_model("weights/fc.json"), seed=0), "gru": gru_disturbed,
            "lstm": disturb(load_model("weights/lstm.json"), seed=0)}
    for name, doc in docs.items():
        assert doc["Q"] == list(DISTURB_Q) and doc["Lam"] == list(DISTURB_LAM)
        assert doc["rejection_ratio"] <= 0.5 and doc["faults"] == 0, (name, doc)
        c = doc["y2_change_mm"]
        assert c["open"] < -3.0 and c["closed"] > c["open"] / 2.0, (name, c)
    w = docs["gru"]["y2_ripple_mm"]
    assert w["closed"] < 2.0 * w["undisturbed"] and w["open"] < 2.0 * w["undisturbed"], w
    light = disturb(load_model("weights/gru.json"), seed=0,
                    config=ControllerConfig(Q=DISTURB_Q, Lam=(1000.0, 1000.0)))
    ring = light["y2_ripple_mm"]
    assert ring["closed"] > 4.0 * ring["undisturbed"] and 10.0 < ring["closed_peak_hz"] < 13.0


def test_demo_command_line(tmp_path):
    r = subprocess.run([sys.executable, "-m", "nlsoft_min", "demo", "--out", str(tmp_path),
                        "--json", str(tmp_path / "d.json")],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    doc = json.loads((tmp_path / "d.json").read_text())
    assert doc["path"] == "eight" and doc["seconds"] == 20.0 and doc["faults"] == 0
    assert f"RMSE {doc['rmse_mm']:.2f} mm" in r.stdout and " Hz" in r.stdout
    rows = (tmp_path / "demo_eight.csv").read_text().splitlines()
    assert rows[0].split(",")[:4] == ["t", "ref_y0", "ref_y1", "ref_y2"]
    assert len(rows) == 1 + 20 * 120 - 1
    u = np.array([[float(v) for v in row.split(",")[-2:]] for row in rows[1:]])
    cfg = ControllerConfig()
    assert np.all(u >= np.asarray(cfg.u_min_rad)) and np.all(u <= np.asarray(cfg.u_max_rad))
    bad = subprocess.run([sys.executable, "-m", "nlsoft_min", "demo", "--out",
                          str(tmp_path / "missing")], capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1, bad.stderr
    assert "missing" in bad.stderr


def test_table_disturb_robust_command_lines(tmp_path):
    md = tmp_path / "results.md"
    md.write_text("# no markers\n")
    r = subprocess.run([sys.executable, "-m", "nlsoft_min", "table", "--markdown", str(md)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert "results.md" in r.stderr and md.read_text() == "# no markers\n"
    out = tmp_path / "d.json"
    r = subprocess.run([sys.executable, "-m", "nlsoft_min", "disturb", "--json", str(out)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    doc = json.loads(out.read_text())
    assert "rejection_ratio" in doc and f"{doc['rejection_ratio']:.3f}" in r.stdout
    assert doc["Q"] == list(experiments.DISTURB_Q)  # the experiment's own default
    for q, said in (("1,x,1", "--Q '1,x,1'"), ("1,1", "Q = (1.0, 1.0)"),
                    ("1,nan,1", "Q = (1.0, nan, 1.0)"), ("-1,1,1", "Q = (-1.0, 1.0, 1.0)"),
                    ("1e308,1,1", "Q = (1e+308, 1.0, 1.0): need 3 weights in [0, 1e+12]")):
        r = subprocess.run([sys.executable, "-m", "nlsoft_min", "track", "--seconds", "2",
                            f"--Q={q}"], capture_output=True, text=True, timeout=300)
        assert r.returncode == 2 and r.stderr.strip().splitlines() == [
            r.stderr.strip()] and said in r.stderr, (q, r.stderr)
    r = subprocess.run([sys.executable, "-m", "nlsoft_min", "disturb", "--load-g", "-1"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    r = subprocess.run([sys.executable, "-m", "nlsoft_min", "robust", "--runs", "0"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and "--runs" in r.stderr


def test_disturb_while_tracking_a_path(monkeypatch, tmp_path):
    """disturb --path eight hangs the load on while the Eight is tracked (the issue: "while
    holding a point or tracking"); the experiment's windows shortened to keep it quick."""
    from nlsoft_min import cli
    monkeypatch.setattr(experiments, "DISTURB_S", 4.5)
    monkeypatch.setattr(experiments, "LOAD_WINDOW_S", (2.0, 3.0))
    monkeypatch.setattr(experiments, "EM_WINDOW_S", (3.5, 4.0))
    out = tmp_path / "d.json"
    assert cli.main(["disturb", "--weights", "fc", "--path", "eight", "--json", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert doc["path"] == "eight" and doc["faults"] == 0
    assert doc["undisturbed_rmse_mm"] < 2.5  # the Eight is tracked (Table 1's bound)
    c = doc["y2_change_mm"]  # the load pulls y2 down open loop; closed, it is rejected
    assert c["open"] < -3.0 and c["closed"] > c["open"] / 2.0, c
    held = experiments.disturb(load_model("weights/fc.json"), seed=0)  # the default: a point
    assert held["path"] == "point"
    assert abs(held["undisturbed_rmse_mm"] - doc["undisturbed_rmse_mm"]) > 0.3


def test_disturb_refuses_a_path_file_shorter_than_the_experiment(tmp_path, capsys):
    """A CSV path shorter than DISTURB_S would hold its end point through both windows
    while the output said it was tracked."""
    from nlsoft_min import cli
    short = tmp_path / "short.csv"
    short.write_text("t,y0,y1,y2\n0,0,0,0\n1,0,1,1\n2,0,0,0\n")
    assert cli.main(["disturb", "--weights", "fc", "--path", str(short)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "short.csv: 2 s long; the disturbance experiment runs 14 s" in err[0]
