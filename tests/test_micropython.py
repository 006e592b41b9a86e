"""The port under the real MicroPython interpreter (and under CPython), against nlsoft_min.

MicroPython here is the official WebAssembly build run by Node.js (nlsoft_min.mpvm); it
has no ulab, so these tests also prove the pure-Python backend. Golden replays of whole
closed-loop episodes are in test_golden.py.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from test_controller import BAD_COUNTS, BAD_LIMITS

from nlsoft_min import mpvm
from nlsoft_min.controller import Controller, ControllerConfig
from nlsoft_min.errors import InputError
from nlsoft_min.model import load_model

ROOT = Path(__file__).resolve().parent.parent
PORT = ROOT / "micropython"
BOARD = mpvm.board_files(PORT / "nlsoft", "/board/nlsoft")
WEIGHTS = {f"/board/weights/{name}.json": (ROOT / "weights" / f"{name}.json").read_text()
           for name in ("fc", "gru", "lstm")}


def run_mp(code, extra=None):
    """Run ``code`` under MicroPython with the port and the weights on its flash; the
    JSON it prints last."""
    files = dict(BOARD)
    files.update(WEIGHTS)
    files.update(extra or {})
    return json.loads(mpvm.run(code, files).strip().splitlines()[-1])


def test_backend_is_purenp_under_micropython_and_numpy_under_cpython():
    assert run_mp("import json\nfrom nlsoft.backend import NAME\nprint(json.dumps(NAME))") \
        == "purenp"
    for env, expected in (({}, "numpy"), ({"NLSOFT_BACKEND": "purenp"}, "purenp")):
        done = subprocess.run([sys.executable, "-c", "from nlsoft.backend import NAME; "
                               "print(NAME)"], cwd=PORT, capture_output=True, text=True,
                              env={**os.environ, **env}, check=True)
        assert done.stdout.strip() == expected


PURENP_CASES = '''
import json
from nlsoft.backend import np
A = np.array([[1.0, -2.0, 3.0], [0.5, 0.0, -4.0]])
v = np.array([0.1, 0.2, -0.3])
B = np.zeros((3, 2))
B[:, 0] = v
B[1] = np.array([7.0, -1.0])
B[2, 1] = 2.5
C = A.copy()
C[:, 1:3] += np.ones((2, 2))
C[0] = v
Z = np.zeros((2, 3)) + v
D = np.zeros((3, 4))
D[1:3, 1:3] = np.ones((2, 2)) * 3.0
D[:, ::3] = -1.0
E = A - v  # the in-place operators of the layers and the model (under MicroPython, *= and /=
# fall back to * and / and rebind E: it dispatches only __iadd__ and __isub__)
E /= v + 1.0
E *= 0.5
E += v
E -= 0.25
E /= 2.0
out = {
    "scalars": (A * 2.5 - 0.5 + 1.5).tolist(), "sdiv": (A / 4.0).tolist(),
    "sdiv0": [repr(x) for x in (np.array([1.0, -1.0, 0.0]) / 0.0).tolist()],
    "block": A[:, 1:3].tolist(), "strided": A[:, ::2].tolist(), "rev": v[::-1].tolist(),
    "rev2": A[:, ::-1].tolist(), "col": A[:, 2].tolist(),
    "D": D.tolist(), "dot_sparse": np.dot(np.array([[0.0, 0.0, 2.0]]), A.T).tolist(),
    "dot22": np.dot(A, B).tolist(), "dot21": np.dot(A, v).tolist(), "dot11": np.dot(v, v),
    "dot12": np.dot(np.array([1.0, 2.0]), A).tolist(),
    "bcast": (A * v + 1.0 - v / 2.0).tolist(), "rsub": (1.0 - A).tolist(),
    "rdiv": (2.0 / (A + 10.0)).tolist(), "neg": (-A).tolist(), "T": A.T.tolist(),
    "div0": [repr(x) for x in (np.array([1.0, -1.0, 0.0]) / np.zeros(3)).tolist()],
    "tanh": np.tanh(A).tolist(), "sqrt": np.sqrt(np.abs(A)).tolist(),
    "max0": np.maximum(A, 0.0).tolist(), "min": np.minimum(A, v).tolist(),
    "sum": np.sum(A), "sum0": np.sum(A, axis=0).tolist(), "sum1": np.sum(A, axis=1).tolist(),
    "max": np.max(A), "max1": np.max(A, axis=1).tolist(),
    "all": np.all(A > -5.0), "any": np.any(A > 3.0), "cmp": (A >= v).tolist(),
    "finite": np.isfinite(np.array([1.0, 1e308 * 10, 0.0])).tolist(),
    "diag": np.diag(v).tolist(), "eye": np.eye(2).tolist(),
    "cat": np.concatenate((v, v)).tolist(), "cat2": np.concatenate((A, A)).tolist(),
    "reshape": A.reshape((3, 2)).tolist(), "B": B.tolist(), "C": C.tolist(), "Z": Z.tolist(),
    "rows": A[1:, :2].tolist(), "el": A[1, 2], "neg_idx": v[-1], "shape": list(A[:, 1].shape),
    "E": E.tolist(),
}
print(json.dumps(out))
'''


def test_purenp_equals_numpy_on_every_operation_the_port_uses():
    mp = run_mp(PURENP_CASES)
    namespace = {}
    with np.errstate(divide="ignore", invalid="ignore"):
        exec(PURENP_CASES.replace("from nlsoft.backend import np", "import numpy as np")
             .replace("print(json.dumps(out))", ""), namespace)
    expected = json.loads(json.dumps(namespace["out"], default=float))
    assert mp.keys() == expected.keys()
    for key in expected:
        np.testing.assert_allclose(np.array(mp[key], dtype=float),
                                   np.array(expected[key], dtype=float), rtol=1e-15,
                                   atol=1e-15, err_msg=key)


def test_purenp_rejects_ragged_lists_and_bad_shapes():
    out = run_mp('''
import json
from nlsoft.backend import np
errors = []
for make in (lambda: np.array([[1.0, 2.0], [3.0]]), lambda: np.zeros((2, 3)) + np.ones(2),
             lambda: np.dot(np.ones((2, 3)), np.ones((2, 3))), lambda: np.zeros(3)[5]):
    try:
        make()
        errors.append(None)
    except (ValueError, IndexError) as e:
        errors.append(type(e).__name__)
print(json.dumps(errors))
''')
    assert out == ["ValueError", "ValueError", "ValueError", "IndexError"]


@pytest.mark.parametrize("name", ["fc", "gru", "lstm"])
def test_models_predict_the_same_under_micropython(name):
    model = load_model(ROOT / "weights" / f"{name}.json")
    rng = np.random.default_rng(11)
    x = model.x_offset + model.x_scale * rng.uniform(-1.0, 1.0, (5, model.p))  # (5, p)
    out = run_mp(f'''
import json
from nlsoft.model import load_model
m = load_model("weights/{name}.json")
y, _ = m.step({x.tolist()!r})
print(json.dumps({{"y": y.tolist(), "n_params": m.n_params, "bytes": m.flash_bytes}}))
''')
    np.testing.assert_allclose(out["y"], model.predict(x), rtol=0, atol=1e-12)
    assert (out["n_params"], out["bytes"]) == (model.n_params, model.flash_bytes)


BAD_WEIGHTS = {  # file text -> the start of the error message under MicroPython
    "{": "weights/bad.json: not valid JSON",
    '{"format": "x"}': "weights/bad.json: not an nlsoft-min weights file",
    '[1.0, NaN]': "weights/bad.json: not valid JSON",
}


def test_bad_weights_files_give_one_clear_error_under_micropython():
    gru = json.loads(WEIGHTS["/board/weights/gru.json"])
    gru["layers"][0]["params"]["bias_hh"] = gru["layers"][0]["params"]["bias_hh"][:-1]
    cases = dict(BAD_WEIGHTS)
    cases[json.dumps(gru)] = "weights/bad.json: layers[0].params.bias_hh: shape (14,), " \
                             "expected (15,)"
    beyond = "a value that is not finite or beyond +/-3.4e+38"  # as nlsoft_min's
    for value, message in ((1e308, beyond), ([[[1.0]]], "not an array of numbers"),
                           (None, "not an array of numbers"), ("1.0", "not an array of numbers"),
                           (True, "not an array of numbers")):
        edited = json.loads(WEIGHTS["/board/weights/gru.json"])
        edited["layers"][2]["params"]["bias"][0] = value
        cases[json.dumps(edited)] = f"weights/bad.json: layers[2].params.bias: {message}"
    edited = json.loads(WEIGHTS["/board/weights/gru.json"])
    edited["normalisation"]["x_scale"][0] = 1e-320
    cases[json.dumps(edited)] = ("weights/bad.json: normalisation.x_scale: scales must be "
                                 "positive")
    for text, message in cases.items():
        out = run_mp('''
import json
from nlsoft.errors import InputError
from nlsoft.model import load_model
try:
    load_model("weights/bad.json")
    print(json.dumps("loaded"))
except InputError as e:
    print(json.dumps(str(e)))
''', {"/board/weights/bad.json": text})
        assert out.startswith(message), (text[:40], out)
    missing = run_mp('''
import json
from nlsoft.model import load_model
from nlsoft.errors import InputError
try:
    load_model("weights/none.json")
except InputError as e:
    print(json.dumps(str(e)))
''')
    assert missing.startswith("weights/none.json: cannot read weights file")


CONFIG_WEIGHTS = [  # Q and Lambda settings, good and bad, as MicroPython's json reads them
    {"Q": [1.0, 1.0, 1.0]}, {"Q": [[1.0, 0.0, 0.0], [0.0, 2.0, 0.0], [0.0, 0.0, 3.0]]},
    {"Q": [1.0, -1.0, 1.0]}, {"Q": [1.0, 1.0]}, {"Q": "abc"}, {"Q": None},
    {"Q": [[1.0, 2.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]}, {"Lam": [1.0, 1.0, 1.0]},
    {"Q": [[1.0, 2.0, 0.0], [2.0, 1.0, 0.0], [0.0, 0.0, 1.0]]}, {"Q": ["1", "1", "1"]},
    {"Q": [True, 1.0, 1.0]}, {"Q": [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], "100"]},
    {"Q": [1e13, 1.0, 1.0]}, {"Lam": [[1.0, 0.0], [0.0, 2e12]]},
    {"Lam": [[1.0, -0.5], [-0.5, 1.0]]},
]  # and, which JSON cannot carry: Lambda = (1, inf) and Q = (10**400, 1, 1)


def test_controller_settings_are_checked_the_same_way_under_micropython():
    out = run_mp(f"""
import json
from nlsoft.controller import ControllerConfig
from nlsoft.errors import InputError
said = []
for settings in json.loads({json.dumps(json.dumps(CONFIG_WEIGHTS))}) + [
        {{"Lam": [1.0, 1e400]}}, {{"Q": [10**400, 1.0, 1.0]}}]:
    try:
        ControllerConfig(**settings)
        said.append("ok")
    except InputError as e:
        said.append(str(e))
print(json.dumps(said))
""")
    expected = []
    for settings in json.loads(json.dumps(CONFIG_WEIGHTS)) + [
            {"Lam": [1.0, 1e400]}, {"Q": [10**400, 1.0, 1.0]}]:
        try:
            ControllerConfig(**settings)
            expected.append("ok")
        except InputError as e:
            expected.append(str(e))
    assert out == expected and expected[:2] == ["ok", "ok"] and expected[-3] == "ok"
    assert "ok" not in expected[2:-3] + expected[-2:]


def _json_safe(settings) -> bool:
    try:
        json.dumps(settings, allow_nan=False)
        return True
    except ValueError:  # NaN or inf: MicroPython's json cannot read them
        return False


CONFIG_LIMITS = [b for b in BAD_LIMITS if _json_safe(b)] + [
    {"u_min_rad": [1.0, 0.0], "u_max_rad": [0.0, 1.0]},  # crossed
    {"u_min_rad": [-1.0, -1.0], "u_max_rad": [1.0, 1.0], "b_rad": [-10.0, 0.0],
     "r_rad": [1.0, 1.0]},  # a barrier beside the limits
    {"u_min_rad": [-1.0, -1.0], "u_max_rad": [1.0, 1.0], "r_rad": [10.0, 10.0]},  # ok
]


def test_limits_and_ranges_are_checked_the_same_way_under_micropython():
    out = run_mp(f"""
import json
from nlsoft.controller import ControllerConfig
from nlsoft.errors import InputError
said = []
for settings in json.loads({json.dumps(json.dumps(CONFIG_LIMITS))}):
    try:
        c = ControllerConfig(**settings)
        said.append([c.u_min_rad, c.u_max_rad, c.r_rad, c.b_rad, c.sensor_range])
    except InputError as e:
        said.append(str(e))
print(json.dumps(said))
""")
    expected = []
    for settings in json.loads(json.dumps(CONFIG_LIMITS)):
        try:
            c = ControllerConfig(**settings)
            expected.append([list(v) for v in (c.u_min_rad, c.u_max_rad, c.r_rad, c.b_rad,
                                               c.sensor_range)])
        except InputError as e:
            expected.append(str(e))
    assert len(expected) == 15 and all(isinstance(e, str) for e in expected[:-1])
    assert out == expected, [(a, b) for a, b in zip(out, expected) if a != b]


def test_counts_and_steps_are_checked_the_same_way_under_micropython():
    bad = [b for b in BAD_COUNTS  # what JSON carries: no NaN or inf
           if not any(isinstance(v, float) and not np.isfinite(v) for v in b.values())]
    out = run_mp(f"""
import json
from nlsoft.controller import ControllerConfig
from nlsoft.errors import InputError
said = []
for settings in json.loads({json.dumps(json.dumps(bad + [{"N": 6.0, "Nc": 2}]))}):
    try:
        c = ControllerConfig(**settings)
        said.append([c.N, c.Nc])
    except InputError as e:
        said.append(str(e))
print(json.dumps(said))
""")
    expected = []
    for settings in bad:
        with pytest.raises(InputError) as e:
            ControllerConfig(**settings)
        expected.append(str(e.value))
    assert len(bad) >= 10 and out == expected + [[6, 2]]

START_POSES = ([-5.0, -0.87], [-1.22, 1.2], [-1.7453292519943295, 0.8726646259971648])


def test_start_poses_are_checked_the_same_way_under_micropython():
    """reset refuses a u0 outside the servo limits in both trees, in the same words, and
    takes one on them."""
    out = run_mp(f"""
import json
from nlsoft.controller import Controller
from nlsoft.errors import InputError
from nlsoft.model import load_model
ctl = Controller(load_model("weights/fc.json"))
said = []
for u0 in {START_POSES!r}:
    try:
        ctl.reset(u0, [0.0, 0.0, 0.0])
        said.append([float(v) for v in ctl.u_last])
    except InputError as e:
        said.append(str(e))
print(json.dumps(said))
""")
    ctl = Controller(load_model(ROOT / "weights" / "fc.json"))
    expected = []
    for u0 in START_POSES:
        try:
            ctl.reset(u0, [0.0, 0.0, 0.0])
            expected.append(ctl.u_last.tolist())
        except InputError as e:
            expected.append(str(e))
    assert out == expected and sum(isinstance(v, str) for v in out) == 2, out


FAULT_FEED = [  # (sensors, reference rows): what a broken rig or link can deliver
    ("good", "good"), ("nan", "good"), ("good", "good"), ("short", "good"),
    ("good", "transposed"), ("good", "far"), ("huge", "good"), ("good", "good"),
]


def fault_inputs(model, config, rng):
    good_l = rng.uniform(0.2, 0.8, 11)
    centre = model.y_offset  # (3,)
    feed = []
    for sensors, reference in FAULT_FEED:
        l_k = {"good": good_l, "nan": np.where(np.arange(11) == 3, np.nan, good_l),
               "short": good_l[:7], "huge": good_l * 1e6}[sensors]
        ref = np.tile(centre, (config.N, 1)) + rng.normal(0.0, 1.0, (config.N, 3))
        ref = {"good": ref, "transposed": ref.T, "far": ref + 1e4}[reference]
        feed.append((l_k.tolist(), ref.tolist()))
    return feed


@pytest.mark.parametrize("mode", ["chain", "stencil"])
def test_faults_are_held_the_same_way_under_micropython(mode):
    model = load_model(ROOT / "weights" / "fc.json")
    config = ControllerConfig(N=4, mode=mode)
    feed = fault_inputs(model, config, np.random.default_rng(5))
    u0, y0 = [-1.2, -0.9], model.y_offset.tolist()
    ctl = Controller(model, config)
    ctl.reset(u0, y0)
    expected = [(ctl.step(l_k, ref).tolist(), ctl.fault) for l_k, ref in feed]
    out = run_mp(f'''
import json
from nlsoft.model import load_model
from nlsoft.controller import Controller, ControllerConfig
feed = json.loads({json.dumps(json.dumps(feed).replace("NaN", "null"))})
ctl = Controller(load_model("weights/fc.json"), ControllerConfig(N=4, mode={mode!r}))
ctl.reset({u0!r}, {y0!r})
out = []
for l_k, ref in feed:
    l_k = [float("nan") if v is None else v for v in l_k]
    u = ctl.step(l_k, ref)
    out.append([[float(u[0]), float(u[1])], ctl.fault])
print(json.dumps(out))
''')
    assert [f for _, f in out] == [f for _, f in expected]
    assert [f for _, f in expected] == [None, "sensors", None, "sensors", "reference",
                                        "reference", "sensors", None]
    u_mp, u_np = np.array([u for u, _ in out]), np.array([u for u, _ in expected])
    np.testing.assert_allclose(u_mp, u_np, rtol=0, atol=1e-12)
    lo, hi = np.array(config.u_min_rad), np.array(config.u_max_rad)
    assert np.all(np.isfinite(u_mp)) and np.all(u_mp >= lo) and np.all(u_mp <= hi)


def test_a_barrier_wider_than_the_limits_makes_the_same_box_under_micropython():
    """The branch that keeps POLE_MARGIN clear of a binding servo limit runs under the
    interpreter as on the host: the same box, bit for bit. (Its refusal of limits too
    close together needs float32, which this interpreter does not have:
    test_controller.py checks it on the host.)"""
    model = load_model(ROOT / "weights" / "fc.json")
    host = Controller(model, ControllerConfig(r_rad=(10.0, 10.0), Nc=2))
    out = run_mp('''
import json
from nlsoft.model import load_model
from nlsoft.controller import Controller, ControllerConfig
ctl = Controller(load_model("weights/fc.json"), ControllerConfig(r_rad=(10.0, 10.0), Nc=2))
print(json.dumps([[float(v) for v in ctl.lo], [float(v) for v in ctl.hi]]))
''')
    assert out == [host.lo.tolist(), host.hi.tolist()]
    lo, hi = np.tile(host.config.u_min_rad, 2), np.tile(host.config.u_max_rad, 2)
    np.testing.assert_allclose(host.lo - lo, 1e-3 * (hi - lo), rtol=1e-12)  # the limits bind
    np.testing.assert_allclose(hi - host.hi, 1e-3 * (hi - lo), rtol=1e-12)
