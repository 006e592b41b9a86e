"""Golden tests: every runtime gives the recorded control inputs for the recorded inputs.

tests/golden/MODEL_MODE.json are closed-loop episodes of the NumPy controller on the
twin (regenerate: ``nlsoft-min golden record``). Here they are replayed through
nlsoft_min and micropython/nlsoft under CPython in full, through the real MicroPython
interpreter for the first MP_STEPS steps of every episode and the whole of one, and
nlsoft_min in float32. The complete MicroPython replay of every episode takes about 20
minutes on two cores: ``nlsoft-min golden verify`` (docs/esp32.md has its result).

Against the stored recordings the bound is golden.TOLERANCE_RAD: they were recorded on
one CPU, and another CPU's numpy and BLAS kernels round differently (by ~1e-13 rad a
step, measured between an Intel Xeon and an AMD EPYC). Bit-for-bit equality of
nlsoft_min and the port under CPython is checked on episodes recorded here and now.
"""

import json
import subprocess
import sys

import numpy as np
import pytest
from helpers import ONE_AT_A_TIME

from nlsoft_min import golden
from nlsoft_min.derivatives import MODES
from nlsoft_min.model import N_OUTPUTS, RecursiveModel, model_to_dict

FILES = [golden.GOLDEN_DIR / f"{m}_{mode}.json" for m in golden.MODELS for mode in MODES]
MP_STEPS = 40  # MicroPython replays every episode this far in the suite (213 s here)
MP_FULL = "gru_chain.json"  # and this one to its end (the shipped default, 101 s here)


@pytest.fixture(scope="module")
def docs():
    return {f.name: golden.read(f) for f in FILES}


def test_every_model_and_mode_has_an_episode_with_the_hard_parts(docs):
    assert sorted(docs) == sorted(f.name for f in FILES)
    for name, doc in docs.items():
        u = np.array(doc["u_rad"])
        assert len(u) >= 300 and len(doc["sensors"]) == len(u) == len(doc["reference_mm"])
        assert {(e[1], e[2]) for e in doc["events"]} >= {("load_g", 137.0),
                                                         ("em_disturbance", 0.05)}
        hi, lo = np.array(doc["config"]["u_max_rad"]), np.array(doc["config"]["u_min_rad"])
        assert np.all(u <= hi) and np.all(u >= lo), name
        ctl = golden.controller(doc)  # its box: the limits less POLE_MARGIN of the range
        assert np.all(u <= ctl.hi) and np.all(u >= ctl.lo), name
        assert np.min(np.minimum(ctl.hi - u, u - ctl.lo)) < 1e-9, f"{name}: never reached a limit"


def test_the_recordings_are_what_the_current_code_records(docs):
    """A stale recording (the controller or twin changed since) differs by far more."""
    fresh = golden.record_episode("fc", "chain", golden.ROOT / "weights")
    for key in ("u_rad", "sensors", "reference_mm", "y_hat_mm"):
        assert np.array(fresh[key]).shape == np.array(docs["fc_chain.json"][key]).shape, key
        diff = np.max(np.abs(np.array(fresh[key]) - np.array(docs["fc_chain.json"][key])))
        assert diff <= golden.TOLERANCE_RAD, (key, diff)  # rad, or mm and sensor units
    assert fresh["events"] == docs["fc_chain.json"]["events"]


def test_nlsoft_min_and_the_port_under_cpython_replay_every_episode():
    report = golden.verify(FILES, runtimes=("nlsoft_min", "micropython-cpython"))
    for name, episode in report["episodes"].items():
        for runtime, du in episode["max_abs_du_rad"].items():
            assert du <= golden.TOLERANCE_RAD, (name, runtime, du)
        for runtime, du in episode["step_max_abs_du_rad"].items():
            assert du <= golden.TOLERANCE_RAD, (name, runtime, du)
        assert episode["backend"]["micropython-cpython"] == "numpy"
    assert report["float32_step_max_abs_du_rad"] <= golden.FLOAT32_TOLERANCE_RAD, report
    assert report["float32_free_max_abs_du_rad"] >= report["float32_step_max_abs_du_rad"]
    assert report["passed"] and not report["missing"]


EXACT = [("fc", "stencil-shared"), ("fc", "stencil"), ("gru", "chain"), ("lstm", "backprop")]
EXACT_STEPS = 150  # replayed of each fresh episode (the stencil ones drift most)


def test_nlsoft_min_and_the_port_under_cpython_agree_bit_for_bit(tmp_path):
    """On episodes recorded in this process, with this CPU's arithmetic: the port, line
    for line the same on numpy, gives exactly the commands nlsoft_min gave."""
    files = []
    for model, mode in EXACT:
        files.append(tmp_path / f"{model}_{mode}.json")
        files[-1].write_text(json.dumps(golden.record_episode(model, mode,
                                                              golden.ROOT / "weights")))
    report = golden.verify(files, steps=EXACT_STEPS,
                           runtimes=("nlsoft_min", "micropython-cpython"), float32=False)
    assert len(report["episodes"]) == len(EXACT)
    for name, episode in report["episodes"].items():
        assert episode["steps"] == EXACT_STEPS
        assert episode["max_abs_du_rad"] == {"nlsoft_min": 0.0, "micropython-cpython": 0.0}
        assert episode["step_max_abs_du_rad"] == {"nlsoft_min": 0.0,
                                                  "micropython-cpython": 0.0}, name

@ONE_AT_A_TIME  # one interpreter per core
def test_the_port_under_micropython_replays_every_episode():
    report = golden.verify(FILES, steps=MP_STEPS, runtimes=("micropython-mp",), float32=False)
    for name, episode in report["episodes"].items():
        assert episode["steps"] == MP_STEPS
        assert episode["backend"]["micropython-mp"] == "purenp"
        du = episode["max_abs_du_rad"]["micropython-mp"]
        assert du <= golden.TOLERANCE_RAD, (name, du)
        du = episode["step_max_abs_du_rad"]["micropython-mp"]
        assert du <= golden.TOLERANCE_RAD, (name, du)


@ONE_AT_A_TIME  # one interpreter per core
def test_the_port_under_micropython_replays_a_whole_episode():
    report = golden.verify([golden.GOLDEN_DIR / MP_FULL], runtimes=("micropython-mp",),
                           float32=False)
    episode = report["episodes"][MP_FULL]
    assert episode["steps"] == len(golden.read(golden.GOLDEN_DIR / MP_FULL)["u_rad"])
    assert episode["max_abs_du_rad"]["micropython-mp"] <= golden.TOLERANCE_RAD, episode
    assert episode["step_max_abs_du_rad"]["micropython-mp"] <= golden.TOLERANCE_RAD, episode


def test_verify_fails_on_a_tampered_recording(tmp_path, docs):
    doc = json.loads(json.dumps(docs["lstm_backprop.json"]))
    doc["u_rad"][5][1] += 1e-6
    (tmp_path / "t.json").write_text(json.dumps(doc))
    report = golden.verify([tmp_path / "t.json"], steps=10, runtimes=("nlsoft_min",),
                           float32=False)
    assert not report["passed"]
    assert report["max_abs_du_rad"]["nlsoft_min"] == pytest.approx(1e-6, rel=1e-6)


def cli(*args):
    return subprocess.run([sys.executable, "-m", "nlsoft_min", *args], capture_output=True,
                          text=True, cwd=golden.ROOT)


def test_golden_verify_command(tmp_path):
    """A path relative to the working directory, which replay.py (run in micropython/)
    does not share: it once failed there with a traceback."""
    out = tmp_path / "report.json"
    done = cli("golden", "verify", str(FILES[0].relative_to(golden.ROOT)), "--steps", "20",
               "--runtimes", "nlsoft_min", "micropython-cpython", "--json", str(out))
    assert done.returncode == 0, done.stderr
    summary = json.loads(done.stdout)
    assert summary["passed"] and summary["files"] == 1
    assert json.loads(out.read_text())["episodes"][FILES[0].name]["steps"] == 20


def test_golden_files_may_follow_the_options(tmp_path):
    out = tmp_path / "report.json"
    done = cli("golden", "verify", "--steps", "2", str(FILES[0]), str(FILES[1]), "--json",
               str(out), "--runtimes", "nlsoft_min")
    assert done.returncode == 0, done.stderr
    episodes = json.loads(out.read_text())["episodes"]
    assert sorted(episodes) == sorted(f.name for f in FILES[:2])
    assert all(e["steps"] == 2 for e in episodes.values())
    done = cli("golden", "verify", "--steps", "2", "--runtimes", "nlsoft_min", "--json",
               str(out), "--", str(FILES[2]))  # after --, files only
    assert done.returncode == 0, done.stderr
    assert list(json.loads(out.read_text())["episodes"]) == [FILES[2].name]
    done = cli("golden", "verify", "--steps", "2", str(FILES[0]), "--bogus")
    assert done.returncode == 2 and "error: unrecognized arguments: --bogus\n" in done.stderr
    for args, said in (((str(FILES[0]), "--out-dir", str(tmp_path)),
                         f"golden record {FILES[0]}: record takes no files"),
                        (("--out-dir", str(tmp_path), str(FILES[0])),
                         f"unrecognized arguments: {FILES[0]}")):
        done = cli("golden", "record", *args)
        assert done.returncode == 2 and said in done.stderr, done.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["report.json"]  # nothing recorded


@pytest.mark.parametrize("args, message", [
    (("golden", "verify", "nope.json"), "nope.json: cannot read golden file"),
    (("golden", "verify", "weights/fc.json"), "weights/fc.json: not an nlsoft-min golden"),
    (("golden", "verify", "--runtimes", "java"), "unknown runtime 'java'"),
    (("golden", "verify", "--steps", "0"), "--steps 0: must be at least 1"),
    (("golden", "record", "--out-dir", "no/such/dir"), "no/such/dir: folder does not exist"),
    (("golden", "record", "--out-dir", "README.md"), "README.md: not a folder"),
])
def test_golden_command_errors(args, message):
    done = cli(*args)
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"nlsoft-min: error: {message}"), lines


def _broken(doc, case):
    """A copy of the recording ``doc`` broken the way ``case`` names."""
    doc = json.loads(json.dumps(doc))
    if case == "no model":
        del doc["model"]
    elif case == "unknown setting":
        doc["config"]["foo"] = 1
    elif case == "short commands":
        doc["u_rad"] = doc["u_rad"][:-1]
    elif case == "short sensor rows":
        doc["sensors"] = [row[:5] for row in doc["sensors"]]
    elif case == "text":
        doc["sensors"] = "abc"
    elif case == "cut down":
        for key in ("sensors", "reference_mm", "u_rad", "y_hat_mm"):
            doc[key] = doc[key][:5]
    elif case == "bad weights":
        doc["weights"]["n_params"] += 1
    elif case == "null sensor":
        doc["sensors"][3][2] = None
    elif case == "nan sensor":
        doc["sensors"][3][2] = float("nan")  # json.dumps writes the token NaN
    elif case == "nan in provenance":  # read once took it; the board's json cannot
        doc["weights"]["provenance"]["l2_mm"] = float("nan")
    elif case == "inf sensor":
        doc["sensors"][3][2] = "1e999"  # written bare below: JSON that both read as inf
    elif case == "text sensor":
        doc["sensors"][3][2] = "0.5"
    elif case == "true command":
        doc["u_rad"][3][0] = True
    elif case == "integer beyond float":
        doc["u0_rad"][0] = 10**400
    elif case == "two moves":
        doc["config"]["Nc"] = 2
    elif case == "beyond float32":
        doc["u0_rad"][1] = 1e300
    elif case == "carry_state weights":
        doc["weights"]["carry_state"] = True
    elif case == "horizon beyond memory":
        doc["config"]["N"] = doc["config"]["N2"] = 10**6  # its (N n, N n) Q: 65 TiB
    elif case == "start beyond the limits":
        doc["u0_rad"] = [100.0, 100.0]
    elif case == "steps as text":
        doc["steps"] = str(doc["steps"])
    elif case == "endless iterations":
        doc["config"]["iterations"] = 10**9
    return doc


@pytest.mark.parametrize("case, message", [
    ("no model", "missing key 'model'"),
    ("unknown setting", "config must hold exactly N, N1"),
    ("short commands", "'u_rad' has shape (370, 2), expected (371, 2)"),
    ("short sensor rows", "'sensors' has shape (371, 5), expected (371, 11)"),
    ("text", "'sensors' must be a list"),
    ("cut down", "5 recorded steps, but 'steps' says 371"),
    ("bad weights", "b.json: weights"),
    ("null sensor", "'sensors' is not an array of numbers"),
    ("nan sensor", "b.json: not valid JSON (NaN is not JSON, and MicroPython's json cannot "
                   "read it)"),
    ("nan in provenance", "b.json: not valid JSON (NaN is not JSON, and MicroPython's json "
                          "cannot read it)"),
    ("inf sensor", "'sensors' holds a number beyond float64's range in row 3"),
    ("text sensor", "'sensors' is not an array of numbers"),
    ("true command", "'u_rad' is not an array of numbers"),
    ("integer beyond float", "'u0_rad' is not an array of numbers"),
    ("two moves", "b.json: config: Nc = 2: a golden recording needs Nc = 1"),  # a traceback once
    ("beyond float32", "b.json: 'u0_rad' holds a value beyond float32's range (+/-3.4e38) in "
                       "row 1"),  # once 8 lines of numpy warnings, not naming the file
    ("carry_state weights", "b.json: weights: a carry_state model"),  # once without the file
    ("horizon beyond memory", "b.json: config: N = 1000000: need at most 1000"),  # a traceback once
    ("start beyond the limits", "b.json: reset: u0_rad [100.0, 100.0]"),  # once without the file
    ("steps as text", "371 recorded steps, but 'steps' says '371'"),  # once '371' looked as 371
    ("endless iterations", "b.json: config: iterations = 1000000000: need 1 to 100"),  # hung once
])
def test_a_broken_golden_file_is_one_error_line(tmp_path, docs, case, message):
    path = tmp_path / "b.json"
    path.write_text(json.dumps(_broken(docs["gru_chain.json"], case)).replace('"1e999"', "1e999"))
    done = cli("golden", "verify", str(path), "--runtimes", "nlsoft_min", "--steps", "3")
    assert done.returncode == 2 and len(done.stderr.strip().splitlines()) == 1, done.stderr
    assert message in done.stderr, done.stderr


def test_two_golden_files_of_one_name_are_refused(tmp_path):
    copy = tmp_path / FILES[0].name
    copy.write_text(FILES[0].read_text())
    done = cli("golden", "verify", str(copy), str(FILES[0]), "--runtimes", "nlsoft_min")
    assert done.returncode == 2 and "another golden file given has the name" in done.stderr


def test_a_golden_file_nested_too_deeply_is_one_error_line(tmp_path):
    path = tmp_path / "deep.json"
    path.write_text("[" * 100_000 + "]" * 100_000)
    done = cli("golden", "verify", str(path), "--runtimes", "nlsoft_min", "--steps", "1")
    assert done.returncode == 2 and len(done.stderr.strip().splitlines()) == 1, done.stderr
    assert f"{path}: not a golden file (JSON nested too deeply)" in done.stderr, done.stderr


@ONE_AT_A_TIME  # one interpreter per core
def test_a_replay_that_raises_under_micropython_says_why(tmp_path, docs):
    """An exception in MicroPython's asyncio task used to vanish: the episode was only
    "missing". Now it is named, with the error, and the other files are replayed. The
    exception: the paper's stencil over all p = 5,011 inputs of an FC with n_d = d_d =
    1000, whose (2 p N, p) rows are 6.0e8 numbers, more than the interpreter's memory (a
    horizon N = 3000 did it before ControllerConfig refused N over 1000)."""
    doc = json.loads(json.dumps(docs["fc_stencil.json"]))
    wide = RecursiveModel("fc", n_d=1000, d_d=1000, seed=0)
    wide.set_normalisation(np.zeros(wide.p), np.ones(wide.p), np.array(doc["y0_mm"]),
                           np.full(N_OUTPUTS, 100.0))  # every reference inside its range
    doc["weights"] = model_to_dict(wide)
    big = tmp_path / "big.json"
    big.write_text(json.dumps(doc))
    report = golden.verify([big, FILES[0]], steps=1, runtimes=("micropython-mp",),
                           float32=False)
    assert not report["passed"] and report["missing"] == ["big.json/micropython-mp"]
    assert len(report["errors"]) == 1, report["errors"]
    assert report["errors"][0].startswith("big.json/micropython-mp: MemoryError: memory "
                                          "allocation failed"), report["errors"]
    assert report["episodes"][FILES[0].name]["max_abs_du_rad"]["micropython-mp"] <= \
        golden.TOLERANCE_RAD
