"""Closed-loop experiments: parameter overrides and the track summary."""

import json
import subprocess
import sys

import numpy as np
import pytest

from nlsoft_min import load_model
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
