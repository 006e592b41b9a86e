"""The ESP32 application (micropython/main.py, rig.py, config.py) on simulated hardware.

Every test runs the same board-side code twice: under CPython (``python -c`` in a folder
holding the board's files) and under the real MicroPython interpreter (nlsoft_min.mpvm),
with the fakes of tests/esp32_fakes.py for pins, UARTs, ADC channels, watchdog and clock.
The board side prints one JSON line; the checks run here, against bytes computed by hand
from the ROBOTIS e-Manual (Protocol 1.0, RX-64 control table) and against nlsoft_min's
controller fed the same sensors and references.
"""

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from helpers import write_board_file

from nlsoft_min import deploy, mpvm
from nlsoft_min.controller import Controller, ControllerConfig
from nlsoft_min.model import load_model
from nlsoft_min.plant import PlantParams, SoftActuator

ROOT = Path(__file__).resolve().parent.parent
MICRO = ROOT / "micropython"
FAKES = Path(__file__).with_name("esp32_fakes.py")
RUNTIMES = ("cpython", "micropython")
TICKS_PER_RAD = 1024 / math.radians(300)  # RX-64: 300 deg / 1024 ticks a step
PERIOD_US = 8333  # 1/120 s in whole microseconds
CHAR_US = 174  # one 10-bit character at 57600 bit/s, rounded up: ceil(1e7 / 57600)
ADC_FULL = 60000  # [read_u16 counts] twin sensor value 1.0 as fake ADC counts
U0_RAD = PlantParams().u_start_rad  # (-70, -50) deg, the shipped models' start pose


@pytest.fixture(params=RUNTIMES)
def board(request, tmp_path):
    """run(code, files) -> the JSON of the code's last printed line, in one runtime."""
    def run(code, files):
        if request.param == "micropython":
            out = mpvm.run(code, files, cwd="/board", timeout_s=300)
        else:
            root = tmp_path / "board"
            for path, content in files.items():
                write_board_file(root / path.removeprefix("/board/"), content)
            done = subprocess.run([sys.executable, "-c", code], cwd=root, capture_output=True,
                                  text=True, timeout=300)
            assert done.returncode == 0, done.stderr
            out = done.stdout
        return json.loads(out.strip().splitlines()[-1])
    return run


def board_files(weights="fc", path=None, max_raw=None):
    """The board's flash: the application, the fakes, a weights file, path, calibration."""
    files = mpvm.board_files(MICRO)
    files["/board/fakes.py"] = FAKES.read_text()
    files[f"/board/weights/{weights}.json"] = (ROOT / "weights" / f"{weights}.json").read_text()
    if path is not None:
        files.update({f"/board/{name}": content
                      for name, content in deploy.board_path_files(path).items()})
    if max_raw is not None:
        files["/board/calibration.json"] = json.dumps({"max_raw": max_raw})
    return files


def eight_path(weights, n_points):
    """path.json for the Eight's first n_points samples around the twin's neutral point."""
    model = load_model(ROOT / "weights" / f"{weights}.json")
    return deploy.path_doc(model, "eight", deploy.twin_neutral_mm(U0_RAD), U0_RAD,
                           seconds=n_points / 120.0)


def twin_sensor_counts(n, seed=0):
    """n rows (11,) of the twin's sensors at rest at the start pose, as ADC counts."""
    plant = SoftActuator(PlantParams(), seed=seed)
    plant.reset()
    rows = [plant.step(U0_RAD).sensors for _ in range(n)]
    return np.clip(np.round(np.asarray(rows) * ADC_FULL), 0, 65535).astype(int).tolist()


def parse(packet):
    """(id, instruction, params) of a Protocol 1.0 instruction packet, checked:
    0xFF 0xFF ID LEN INSTR P.. CHKSUM, LEN = #params + 2, CHKSUM = ~(ID+...+PN) & 0xFF."""
    assert packet[:2] == [0xFF, 0xFF], packet
    assert packet[3] == len(packet) - 4, packet
    assert packet[-1] == ~sum(packet[2:-1]) & 0xFF, packet
    return packet[2], packet[4], packet[5:-1]


def sync_writes(packets):
    """[(start address, {servo id: value})] of the SYNC_WRITE packets (little-endian
    values); the PINGs and READs between them (``asked``) are left out, any other packet
    fails."""
    out = []
    for p in packets:
        servo_id, instr, params = parse(p)
        if instr in (0x01, 0x02):  # PING, READ
            continue
        assert (servo_id, instr) == (0xFE, 0x83), p
        addr, n = params[0], params[1]
        items = [params[i:i + n + 1] for i in range(2, len(params), n + 1)]
        assert all(len(it) == n + 1 for it in items), p
        out.append((addr, {it[0]: sum(b << (8 * j) for j, b in enumerate(it[1:]))
                           for it in items}))
    return out


def asked(packets):
    """[(index of the packet, servo id, "PING" or "READ")] of the requests a servo
    answers; a READ must be of Torque Limit (address 34, 2 bytes)."""
    out = []
    for i, p in enumerate(packets):
        servo_id, instr, params = parse(p)
        if instr == 0x01:
            assert params == [], p
            out.append((i, servo_id, "PING"))
        elif instr == 0x02:
            assert params == [34, 2], p
            out.append((i, servo_id, "READ"))
    return out


def telemetry(lines):
    """The T lines as dicts of numbers (main.py's docstring gives the fields)."""
    rows = []
    for line in lines:
        f = line.split(",")
        if f[0] == "T":
            rows.append({"k": int(f[1]), "u": [float(f[2]), float(f[3])],
                         "y_hat": [float(v) for v in f[4:7]], "loop_us": int(f[7]),
                         "loop_max_us": int(f[8]), "fault": f[9],
                         "faults": [int(v) for v in f[10:13]], "overruns": int(f[13])})
    return rows


# ------------------------------------------------------------------------ protocol
def test_sync_write_bytes_match_the_protocol(board):
    out = board("""
import json, rig, fakes, config
from nlsoft import dynamixel as dxl
rec = fakes.Recorder()
clock = fakes.FakeClock(0, rec)
hw, uart = fakes.hardware(rec, clock, None)
clock.log_sleeps = True
hw.bus.goal([512, 317])
hw.bus.torque(True)
hw.bus.torque(False)
hw.bus.moving_speed(100)
manual = dxl.sync_write_packet(30, 4, [(0, [0x10, 0x00, 0x50, 0x01]),
                                       (1, [0x20, 0x02, 0x60, 0x03])])
rec.dump(manual=list(manual), goal_state=[uart.goal[1], uart.goal[2]])
""", board_files())
    # The e-Manual's own Sync Write example (Protocol 1.0, "Sync Write"): IDs 0 and 1,
    # Goal Position 0x010 / 0x220 and Moving Speed 0x150 / 0x360 from address 30.
    assert out["manual"] == [0xFF, 0xFF, 0xFE, 0x0E, 0x83, 0x1E, 0x04, 0x00, 0x10, 0x00,
                             0x50, 0x01, 0x01, 0x20, 0x02, 0x60, 0x03, 0x67]
    # By hand: LEN = (L + 1) * 2 + 4; checksum = ~(sum from ID to the last param) & 0xFF.
    # Goals 512 = 0x200 and 317 = 0x13D: sum 0x1EE -> ~0xEE = 0x11.
    goal = [0xFF, 0xFF, 0xFE, 0x0A, 0x83, 0x1E, 0x02, 0x01, 0x00, 0x02, 0x02, 0x3D, 0x01, 0x11]
    # Torque Enable (24 = 0x18), 1 byte: sums 0x1A7 and 0x1A5.
    torque_on = [0xFF, 0xFF, 0xFE, 0x08, 0x83, 0x18, 0x01, 0x01, 0x01, 0x02, 0x01, 0x58]
    torque_off = [0xFF, 0xFF, 0xFE, 0x08, 0x83, 0x18, 0x01, 0x01, 0x00, 0x02, 0x00, 0x5A]
    # Moving Speed (32 = 0x20) 100 = 0x64: sum 0x278 -> ~0x78 = 0x87.
    speed = [0xFF, 0xFF, 0xFE, 0x0A, 0x83, 0x20, 0x02, 0x01, 0x64, 0x00, 0x02, 0x64, 0x00, 0x87]
    assert out["packets"] == [goal, torque_on, torque_off, speed]
    assert out["goal_state"] == [512, 317]
    # Direction pin high, write, wait for the UART to flush plus one character, low.
    assert out["events"] == ["pin1", "write", "flush", f"sleep:{CHAR_US}", "pin0"] * 4


def test_angle_to_tick_mapping_and_clipping(board):
    out = board("""
import json, math, rig, config
from nlsoft import dynamixel as dxl
m = rig.ServoMap((512, 512), (1, -1), ((150, 700), (100, 900)))
cases = [(0.0, 0.0), (0.5, 0.5), (-1.0, -1.0), (3.0, 3.0), (-3.0, -3.0)]
errors = []
for bad in (float("nan"), float("inf")):
    try:
        m.ticks([bad, 0.0])
    except (ValueError, OverflowError) as e:
        errors.append(type(e).__name__)
lo, hi = math.radians(-100.0), math.radians(50.0)
unclipped = [round(config.SERVO_ZERO_TICKS[i] + config.SERVO_SIGN[i] * u * dxl.TICKS_PER_RAD, 6)
             for i, u in ((0, lo), (0, hi), (1, lo), (1, hi))]
print(json.dumps({"ticks": [m.ticks(u) for u in cases], "errors": errors,
                  "per_rad": dxl.TICKS_PER_RAD, "config_range": unclipped,
                  "limits": config.SERVO_TICK_LIMITS}))
""", board_files())
    # 1024 / (300 deg in rad) = 195.5696 ticks/rad; round half up, then clip:
    # 512 + 0.5 * 195.570 = 609.78 -> 610, 512 - 97.78 = 414.22 -> 414;
    # 512 - 195.57 = 316.43 -> 316, 512 + 195.57 = 707.57 -> 708; +-3 rad clip.
    assert out["ticks"] == [[512, 512], [610, 414], [316, 708], [700, 100], [150, 900]]
    assert out["errors"] == ["ValueError", "ValueError"]
    assert abs(out["per_rad"] - 195.56959) < 1e-5
    # config.py's limits hold the controller's whole range (-100 .. 50 deg) unclipped.
    assert out["config_range"] == [170.666667, 682.666667, 170.666667, 682.666667]
    for (lo, hi), (a, b) in zip(out["limits"], [out["config_range"][:2],
                                                out["config_range"][2:]]):
        assert lo < a and b < hi


def test_serial_lines_and_normalisation(board):
    out = board(r"""
import json, math, rig, fakes
line = ",".join(str(10 * i) for i in range(1, 12))
chunks = [line.encode() + b"\r\n", b"", b"1,2,3", b",4,5,6,7,8,9,10,11\n" + line.encode() + b"\n",
          b"", b"", b"", b"1,2,x,4,5,6,7,8,9,10,11\n", b"1,2\n", b"9" * 300,
          b",9,9,9,9,9,9,9,9,9,9\n", b"nan,1,1,1,1,1,1,1,1,1,1\n"]
s = rig.SerialSensors(fakes.FakeSensorUart(chunks), 11, 2)
reads = []
for _ in range(len(chunks) + 3):
    v = s.read()
    reads.append(None if v is None else [x if x == x else "nan" for x in v])
l = rig.normalise([0, 500, 1000, 2000, float("nan"), float("inf"), -5, 250, 1, 999, 1001],
                  [1000] * 11, [0.0] * 11)
print(json.dumps({"reads": reads, "buffered": len(s.buf),
                  "l": [x if math.isfinite(x) else "nan" for x in l]}))
""", board_files())
    tens = [10.0 * i for i in range(1, 12)]
    # fresh line; one stale read kept; the newest of two lines wins; stale 1, 2 kept, the
    # third gone; malformed (x), short (2 fields); 300 bytes without newline dropped, and
    # the rest of that line although it ends in 11 fields; a NaN channel passed on (the
    # controller rejects it); then the stream is gone.
    assert out["reads"] == [tens, tens, tens, tens, tens, tens, None, None, None, None,
                            None, ["nan"] + [1.0] * 10, ["nan"] + [1.0] * 10,
                            ["nan"] + [1.0] * 10, None]
    assert out["buffered"] == 0
    assert out["l"] == [0.0, 0.5, 1.0, 1.0, "nan", "nan", 0.0, 0.25, 0.001, 0.999, 1.0]


def test_a_full_serial_buffer_is_dropped_with_the_line_after_it(board):
    """After a slow step the ESP32's UART buffer holds the oldest bytes and lost the rest:
    its lines are old, and the first line after may be a cut one that still has 11
    fields (here nines); neither may reach the controller."""
    out = board(r"""
import json, rig, fakes
def line(v):
    return ",".join([str(v)] * 11).encode() + b"\n"  # 22 bytes
chunks = [line(7), line(1) * 10, line(9) + b"3,3", b",3,3,3,3,3,3,3,3,3\n", line(1) * 9]
uart = fakes.FakeSensorUart(chunks)
s = rig.SerialSensors(uart, 11, 3, max_line_bytes=80, rxbuf_bytes=300)  # full: 220 bytes
reads = [s.read() for _ in chunks]
print(json.dumps({"reads": reads, "overflows": s.overflows, "left": len(uart.pending)}))
""", board_files())
    ones, threes, sevens = [1.0] * 11, [3.0] * 11, [7.0] * 11
    # 220 bytes, full: dropped, and the sevens before them are as old: None; the cut line
    # of nines dropped, the threes after it taken; 198 bytes of ones: in time, the newest
    assert out["reads"] == [sevens, None, None, threes, ones]
    assert out["overflows"] == 1 and out["left"] == 0


# ------------------------------------------------------------------------ calibration
# Servo 2 ends at -45 deg: -50 deg would be a rounding tie (512 - 170.5 ticks).
CAL_POSES_DEG = ((-70.0, -45.0), (-90.0, -90.0), (40.0, -80.0), (30.0, 45.0), (-70.0, -45.0))
CAL_SETTINGS = {"CALIBRATION_POSES_DEG": CAL_POSES_DEG, "CALIBRATION_MOVE_S": 0.1,
                "CALIBRATION_DWELL_S": 0.05, "WEIGHTS_FILE": "weights/fc.json"}


def test_calibration_keeps_the_maxima_over_the_poses(board):
    base = [1000 * (i + 1) for i in range(11)]
    gain = [i % 3 - 1 for i in range(11)]  # -1, 0, +1: falls, flat, rises with servo 1
    out = board(f"""
import json, fakes, main, rig
cfg = fakes.settings(**{CAL_SETTINGS!r})
rec = fakes.Recorder()
clock = fakes.FakeClock(123)
hw, feed = fakes.adc_hardware(rec, clock, base={base!r}, gain={gain!r}, work_us=500)
app = main.App(cfg, hw)
before = app.max_raw
app.calibrate()
rec.dump(before=before, stored=rig.Storage("").read_json("calibration.json"),
         max_raw=app.max_raw, reads=feed.reads)
""", board_files("fc", eight_path("fc", 10)))
    # Servo 1's goals over the poses: -70, -90, 40, 30 deg -> 273, 205, 649, 614 ticks
    # (512 + deg * 1024/300, rounded); the ramps lie in between, so the extremes are
    # 205 and 649 ticks.
    expected = [b + (649 if g > 0 else -205 if g < 0 else 0) for b, g in zip(base, gain)]
    assert out["before"] is None
    assert out["max_raw"] == expected and out["stored"]["max_raw"] == expected
    reads = len(CAL_POSES_DEG) * (12 + 6)  # 0.1 s ramp + 0.05 s dwell at 120 Hz per pose
    assert out["reads"] == reads and out["stored"]["reads"] == reads
    assert out["stored"]["failed_reads"] == 0 and out["stored"]["source"] == "adc"
    assert out["lines"] == ["CAL," + ",".join(str(v) for v in expected)]
    writes = sync_writes(out["packets"])
    # speed and the first pose's goal before the torque: a servo's RAM may hold a stale goal
    assert writes[:3] == [(32, {1: 100, 2: 100}), (30, {1: 273, 2: 358}), (24, {1: 1, 2: 1})]
    goals = [g for addr, g in writes[3:]]
    assert len(goals) == reads and all(addr == 30 for addr, _ in writes[3:])
    assert {g[1] for g in goals} >= {273, 205, 649, 614} and max(g[1] for g in goals) == 649
    assert goals[-1] == {1: 273, 2: 358}  # -45 deg: 512 - 153.6 = 358.4 -> 358
    assert out["feeds"] == reads


def test_calibration_skips_a_reading_that_is_not_finite(board):
    """A sensor board's "inf" is no maximum: kept, it read every sample of that channel as
    0 and was stored as Infinity, which the next boot's json refused."""
    reads = len(CAL_POSES_DEG) * (12 + 6)
    rows = [[1000 + r] * 11 for r in range(reads)]
    out = board(f"""
import fakes, main, rig
cfg = fakes.settings(**{CAL_SETTINGS!r})
rec = fakes.Recorder()
hw, feed = fakes.adc_hardware(rec, fakes.FakeClock(0), rows={rows!r})
feed.rows[10][2] = float("inf")
app = main.App(cfg, hw)
app.calibrate()
rec.dump(max_raw=app.max_raw, stored=rig.Storage("").read_json("calibration.json"))
""", board_files("fc", eight_path("fc", 10)))
    assert out["max_raw"] == [1000.0 + reads - 1] * 11 == out["stored"]["max_raw"]


def test_calibration_refuses_a_dead_channel(board):
    base = [1000] * 11
    base[4] = 0
    out = board(f"""
import fakes, main, rig
cfg = fakes.settings(**{CAL_SETTINGS!r})
rec = fakes.Recorder()
hw, feed = fakes.adc_hardware(rec, fakes.FakeClock(0), base={base!r}, gain=[0] * 11)
app = main.App(cfg, hw)
try:
    app.calibrate()
    error = None
except main.SetupError as e:
    error = str(e)
rec.dump(error=error, stored=rig.Storage("").exists("calibration.json"))
""", board_files("fc", eight_path("fc", 10)))
    assert out["error"] == ("calibration: channel(s) [5] never read above 0 (check the "
                            "wiring); nothing stored")
    assert out["stored"] is False


# ------------------------------------------------------------------------ the loop
LOOP_STEPS = 24
SETTLE_READS = 6  # START_SETTLE_S = 0.05 s at 120 Hz
SLOW_US = {SETTLE_READS + 8: 9000, SETTLE_READS + 9: 8200, SETTLE_READS + 10: 8100,
           SETTLE_READS + 15: 20000}  # [us] read cost of some loop steps
WORK_US = 1000  # [us] read cost of every other sample
START_US = (1 << 30) - 150000  # the tick counter wraps 150 ms after the start


def host_commands(weights, controller, path, counts, steps):
    """nlsoft_min's commands (steps, 2) on the same normalised sensors and references."""
    ctl = Controller(load_model(ROOT / "weights" / f"{weights}.json"),
                     ControllerConfig(**controller))
    ctl.reset(path["u0_rad"], path["y0_mm"])
    points = np.asarray(path["points_mm"], np.float32).astype(float)  # float32 on the board
    l = np.clip(np.asarray(counts, float) / ADC_FULL, 0.0, 1.0)
    N = ctl.config.N
    u = []
    for k in range(steps):
        idx = np.minimum(np.arange(k + 1, k + N + 1), len(points) - 1)
        u.append(ctl.step(l[SETTLE_READS + k], points[idx]))
    return np.asarray(u)


@pytest.mark.parametrize("weights, controller", [("gru", {"N": 12, "mode": "chain"}),
                                                 ("fc", {"N": 3, "mode": "stencil"})])
def test_closed_loop_on_fake_adc_pins(board, weights, controller):
    path = eight_path(weights, LOOP_STEPS + 1)
    counts = twin_sensor_counts(SETTLE_READS + LOOP_STEPS)
    settings = {"WEIGHTS_FILE": f"weights/{weights}.json", "CONTROLLER": controller,
                "START_SETTLE_S": 0.05, "TELEMETRY_EVERY": 1}
    out = board(f"""
import fakes, main
cfg = fakes.settings(**{settings!r})
rec = fakes.Recorder()
clock = fakes.FakeClock({START_US})
hw, feed = fakes.adc_hardware(rec, clock, rows={counts!r}, work_us={WORK_US},
                              slow_us={SLOW_US!r})
app = main.App(cfg, hw)
app.start()
reason = app.run()
rec.dump(reason=reason, overruns=app.overruns, k=app.k, now=clock.now)
""", board_files(weights, path, [ADC_FULL] * 11))
    assert out["reason"] == "end of path" and out["k"] == LOOP_STEPS
    # each servo answered before any move; the first loop READ would be at sample 30
    assert asked(out["packets"]) == [(0, 1, "READ"), (1, 2, "READ")]
    writes = sync_writes(out["packets"])  # every packet parses, checksums hold
    u0_ticks = {i + 1: math.floor(512 + u * TICKS_PER_RAD + 0.5)
                for i, u in enumerate(U0_RAD)}
    assert writes[:4] == [(32, {1: 100, 2: 100}), (30, u0_ticks), (24, {1: 1, 2: 1}),
                          (32, {1: 0, 2: 0})]
    goals = writes[4:]
    assert len(goals) == LOOP_STEPS and all(addr == 30 for addr, _ in goals)
    ticks = np.array([[g[1], g[2]] for _, g in goals])  # (steps, 2)
    assert np.all((ticks >= 150) & (ticks <= 700))
    u_host = host_commands(weights, controller, path, counts, LOOP_STEPS)
    expected = 512 + u_host * TICKS_PER_RAD  # (steps, 2) unrounded
    assert np.max(np.abs(ticks - expected)) <= 0.5 + 1e-6, (ticks, expected)
    rows = telemetry(out["lines"])
    assert [r["k"] for r in rows] == list(range(LOOP_STEPS))
    du = np.max(np.abs(np.array([r["u"] for r in rows]) - u_host))
    assert du < 1e-5, f"max_diff {du} rad"
    assert np.ptp(u_host[:, 0]) > 1e-3  # the commands do move along the path
    # loop time = sensor read + the bus's one-character wait; > 8333 us is an overrun
    loop = [SLOW_US.get(SETTLE_READS + k, WORK_US) + CHAR_US for k in range(LOOP_STEPS)]
    assert [r["loop_us"] for r in rows] == loop
    assert out["overruns"] == 3 == rows[-1]["overruns"]  # 9174, 8374 and 20174 us
    # a period is late when it ends, after its telemetry line: the next line counts it
    assert [r["overruns"] for r in rows][8:12] == [0, 1, 2, 2]
    assert all(r["fault"] == "-" and r["faults"] == [0, 0, 0] for r in rows)
    assert out["feeds"] == SETTLE_READS + LOOP_STEPS
    assert out["now"] < START_US  # the tick counter wrapped during the run
    assert out["lines"][0] == f"START,weights/{weights}.json,eight,{controller['N']},{LOOP_STEPS}"


FAULT_SETTINGS = {"WEIGHTS_FILE": "weights/fc.json", "CONTROLLER": {"N": 3, "mode": "chain"},
                  "START_SETTLE_S": 0.05, "TELEMETRY_EVERY": 1, "FAULT_STOP_STEPS": 4,
                  "SENSOR_SOURCE": "serial"}


def serial_chunks(counts):
    return [(",".join(str(v) for v in row) + "\n").encode() for row in counts]


@pytest.mark.parametrize("fault", ["stream gone", "nan sensor", "not utf-8", "adc error"])
def test_a_sensor_fault_makes_a_safe_stop(board, fault):
    good = 8  # loop steps with good sensors
    counts = twin_sensor_counts(SETTLE_READS + good)
    if fault == "stream gone":
        # After the last line three reads keep it (SENSOR_MAX_STALE_READS = 3), the fourth
        # has none: steps 11, 12, 13, 14 fault, the fourth in a row stops.
        sensors = f"rig.SerialSensors(fakes.FakeSensorUart({serial_chunks(counts)!r}), 11, 3)"
        first_fault = good + 3
    elif fault in ("nan sensor", "not utf-8"):  # a line the controller gets as NaN, or none
        line = b"1,2,nan,4,5,6,7,8,9,10,11\n" if fault == "nan sensor" else b"1,\xff\xfe,3\n"
        bad = serial_chunks(counts) + [line] * 10
        sensors = f"rig.SerialSensors(fakes.FakeSensorUart({bad!r}), 11, 3)"
        first_fault = good
    else:
        sensors = None
        first_fault = good
    settings = dict(FAULT_SETTINGS, SENSOR_SOURCE="adc" if sensors is None else "serial")
    make = (f"hw, feed = fakes.adc_hardware(rec, clock, rows={counts!r}, "
            f"fail_from={SETTLE_READS + good})" if sensors is None else
            f"hw, uart = fakes.hardware(rec, clock, {sensors})")
    out = board(f"""
import fakes, main, rig
cfg = fakes.settings(**{settings!r})
rec = fakes.Recorder()
clock = fakes.FakeClock(0)
{make}
app = main.App(cfg, hw)
app.start()
reason = app.run()
rec.dump(reason=reason, k=app.k, stopped=app.stopped)
""", board_files("fc", eight_path("fc", 40), [ADC_FULL] * 11))
    stop_k = first_fault + 4
    assert out["reason"] == out["stopped"] == "fault: sensors" and out["k"] == stop_k
    assert out["lines"][-1] == f"STOP,{stop_k},fault: sensors"
    writes = sync_writes(out["packets"])
    assert writes[-1] == (24, {1: 0, 2: 0})  # torque off, the last packet
    goals = [g for addr, g in writes[4:-1]]
    assert len(goals) == stop_k and all(addr == 30 for addr, _ in writes[4:-1])
    assert all(g == goals[first_fault - 1] for g in goals[first_fault:])  # held
    rows = telemetry(out["lines"])
    assert [r["fault"] for r in rows] == ["-"] * first_fault + ["sensors"] * 4
    assert rows[-1]["faults"] == [4, 0, 0]


@pytest.mark.parametrize("stop_after, work_us", [(5, 9000), (0, 9000), (5, 8500)])
def test_late_periods_in_a_row_make_a_safe_stop(board, stop_after, work_us):
    """Every read costs work_us of the 8333 us period: each period ends late. 9000 us (and
    the bus's 174) is more than OVERRUN_STOP_LATE = 5 % late: OVERRUN_STOP_STEPS = 5 stops
    the loop at the fifth, 0 lets it run to the end; 8500 us is 4 % late: counted, run on."""
    steps = 9
    counts = twin_sensor_counts(SETTLE_READS + steps)
    settings = dict(FAULT_SETTINGS, SENSOR_SOURCE="adc", OVERRUN_STOP_STEPS=stop_after)
    out = board(f"""
import fakes, main
cfg = fakes.settings(**{settings!r})
rec = fakes.Recorder()
hw, feed = fakes.adc_hardware(rec, fakes.FakeClock(0), rows={counts!r}, work_us={work_us})
app = main.App(cfg, hw)
app.start()
reason = app.run()
rec.dump(reason=reason, k=app.k, overruns=app.overruns)
""", board_files("fc", eight_path("fc", steps + 1), [ADC_FULL] * 11))
    if stop_after and work_us == 9000:
        reason = f"overrun: {stop_after} periods in a row over {PERIOD_US + PERIOD_US // 20} us"
        assert out["reason"] == reason and out["k"] == stop_after == out["overruns"]
        assert out["lines"][-1] == f"STOP,{stop_after},{reason}"
        assert sync_writes(out["packets"])[-1] == (24, {1: 0, 2: 0})  # torque off
    else:
        assert out["reason"] == "end of path" and out["k"] == steps == out["overruns"]
        assert sync_writes(out["packets"])[-1][0] == 30  # still tracking: a goal


STATUS_EVERY = 4  # [samples] SERVO_STATUS_EVERY in the servo-status tests: READs at
# samples 2 (servo 1), 6 (servo 2), 10 (1), 14 (2), ... (main.App.servo_status)
RETURN_DELAY_US = 500  # [us] the fake servos' Return Delay Time, the RX-64's factory value
# A loop READ: the request's one-character wait, then polls one character apart until the
# answer (the delay and 8 bytes at 57600 bit/s after the write) can be read: 1914 us.
READ_US = CHAR_US * math.ceil((RETURN_DELAY_US + 8 * CHAR_US) / CHAR_US)
SHORT_READ_US = CHAR_US * math.ceil((RETURN_DELAY_US + 6 * CHAR_US) / CHAR_US)  # no value
# Unanswered: the wait, then polls until SERVO_REPLY_TIMEOUT_US (3000) has passed: 3306 us.
UNANSWERED_READ_US = CHAR_US + CHAR_US * math.ceil(3000 / CHAR_US)
STATUS_STEPS = 34


def servo_status_run(board, every, servos):
    """STATUS_STEPS loop samples (after the start and its settling) with SERVO_STATUS_EVERY
    = every on fake servos FakeBusUart(**servos), every sensor read costing WORK_US."""
    counts = twin_sensor_counts(SETTLE_READS + STATUS_STEPS)
    settings = dict(FAULT_SETTINGS, SENSOR_SOURCE="adc", SERVO_STATUS_EVERY=every)
    return board(f"""
import fakes, main
cfg = fakes.settings(**{settings!r})
rec = fakes.Recorder()
hw, feed = fakes.adc_hardware(rec, fakes.FakeClock(0), servos={servos!r}, rows={counts!r},
                              work_us={WORK_US})
app = main.App(cfg, hw)
app.start()
reason = app.run()
rec.dump(reason=reason, k=app.k, stopped=app.stopped)
""", board_files("fc", eight_path("fc", STATUS_STEPS + 1), [ADC_FULL] * 11))


LIMIT_ZERO = ("Torque Limit 0, as an alarm shutdown leaves it: remove the cause, then power "
              "the servos off and on")


@pytest.mark.parametrize("errors, limits, echo, stop_k, reason", [
    # Answers 0 and 1 of each servo: the start's READ and the settling's (its samples 2
    # and 6 of 6); then servo 1's READs at loop samples 2, 10, ..., servo 2's at 6, 14, ...
    ({2: [0, 0, 0, 0x20]}, {}, False, 14, "servo 2 (ID 2): overload"),
    ({2: [0, 0, 0x01]}, {}, False, 6, "servo 2 (ID 2): input voltage"),
    ({1: [0, 0, 0, 0x02]}, {}, False, 10, "servo 1 (ID 1): angle limit"),
    ({1: [0, 0, 0x24]}, {}, False, 2, "servo 1 (ID 1): overheating and overload"),
    # an alarm shutdown whose error has cleared: no error bit, but the limit is 0
    ({}, {2: [1023, 1023, 1023, 0]}, False, 14, f"servo 2 (ID 2): {LIMIT_ZERO}"),
    # servo 1's READs at samples 2, 10, 18 go unanswered: SERVO_STATUS_MISSES = 3
    ({1: [0, 0, None]}, {}, False, 18, "servo 1 (ID 1): no answer to 3 READs in a row"),
    # answered without the limit's 2 bytes: no answer either
    ({}, {1: [1023, 1023, None]}, False, 18, "servo 1 (ID 1): no answer to 3 READs in a row"),
    # unanswered at 2, 10, answered at 18, unanswered at 26, 34: the answer reset the count
    ({1: [0, 0, None, None, 0, None]}, {}, False, None, None),
    ({1: [0, 0, 0x08 | 0x10 | 0x40]}, {}, False, None, None),  # range, checksum, instruction
    # A transceiver that echoes: the READ heard back reads as a status packet from ID 1
    # with Error byte 0x02, "angle limit", unless the bus drops it.
    ({}, {}, True, None, None),
])
def test_servo_status_makes_a_safe_stop(board, errors, limits, echo, stop_k, reason):
    steps = STATUS_STEPS
    out = servo_status_run(board, STATUS_EVERY,
                           {"errors": errors, "torque_limit": limits, "echo": echo})
    k = steps if stop_k is None else stop_k
    assert (out["reason"], out["k"], out["stopped"]) == (
        ("end of path", steps, None) if reason is None else (reason, stop_k, reason))
    packets = out["packets"]
    # READ of Torque Limit from ID 1 and 2: FF FF ID 04 02 22 02 CHKSUM (e-Manual, Read)
    assert packets[:2] == [[0xFF, 0xFF, 0x01, 0x04, 0x02, 0x22, 0x02, 0xD4],
                           [0xFF, 0xFF, 0x02, 0x04, 0x02, 0x22, 0x02, 0xD3]]
    # the settling READs servo 1 and 2 at its samples 2 and 6; then the loop's
    settle, loop = [1, 2], [(j + 1) // STATUS_EVERY % 2 + 1 for j in range(k)
                         if (j + 1) % STATUS_EVERY == STATUS_EVERY // 2]
    requests = asked(packets)
    assert [r[1:] for r in requests[2:]] == [(i, "READ") for i in settle + loop]
    assert packets[requests[2][0]] == packets[0]  # the same READ of Torque Limit
    writes = sync_writes(packets)
    assert writes[2] == (24, {1: 1, 2: 1})  # the torque goes on after both answered
    if reason is not None:
        assert out["lines"][-1] == f"STOP,{stop_k},{reason}"
        assert writes[-1] == (24, {1: 0, 2: 0})  # torque off
    loop_us, sent = [], {1: 2, 2: 2}  # answers each servo gave: the start's, the settling's
    for j in range(k):
        loop_us.append(WORK_US + CHAR_US)
        if (j + 1) % STATUS_EVERY == STATUS_EVERY // 2:
            servo = (j + 1) // STATUS_EVERY % 2 + 1
            answers = errors.get(servo, [0])
            answered = answers[min(sent[servo], len(answers) - 1)] is not None
            values = limits.get(servo, [1023])
            short = values[min(sent[servo], len(values) - 1)] is None
            sent[servo] += 1
            loop_us[-1] += (SHORT_READ_US if short else READ_US) if answered else UNANSWERED_READ_US
    assert [r["loop_us"] for r in telemetry(out["lines"])] == loop_us


@pytest.mark.parametrize("servos", [{"echo": True}, {"stray": 3}])
def test_an_echo_or_another_servos_answer_is_not_the_answer(board, servos):
    """With 40 samples between READs the echoes of 19 goal packets (266 bytes) overflow
    the bus UART's 256-byte buffer unless every packet's echo is dropped, and the READ's
    echo then arrives after its drop (an "angle limit" answer from ID 1); an overload
    answer from servo 3 is not servo 1's or 2's."""
    out = servo_status_run(board, 40, servos)
    assert (out["reason"], out["k"]) == ("end of path", STATUS_STEPS)
    assert [r[1:] for r in asked(out["packets"])] == [(1, "READ"), (2, "READ"), (1, "READ")]


@pytest.mark.parametrize("errors, limits, message", [
    ({2: [None]}, {}, "servo 2 (ID 2): no answer to a READ within 3000 us (check its ID, "
                      "DXL_UART's baud rate, the RX line, the servo's power and its Status "
                      "Return Level; SERVO_STATUS_EVERY = 0 runs without status)"),
    ({1: [0x04]}, {}, "servo 1 (ID 1): overheating"),
    ({}, {2: 0}, f"servo 2 (ID 2): {LIMIT_ZERO}"),
    ({}, {1: None}, "servo 1 (ID 1): no answer to a READ within 3000 us (check its ID, "
                    "DXL_UART's baud rate, the RX line, the servo's power and its Status "
                    "Return Level; SERVO_STATUS_EVERY = 0 runs without status)"),
    ({1: [None]}, {}, None),  # SERVO_STATUS_EVERY = 0: nothing asked, as for a bus without RX
])
def test_the_servos_must_answer_before_the_torque_goes_on(board, errors, limits, message):
    settings = dict(FAULT_SETTINGS, SENSOR_SOURCE="adc",
                    SERVO_STATUS_EVERY=60 if message else 0)
    servos = {"errors": errors, "torque_limit": limits}
    out = board(f"""
import fakes, main
cfg = fakes.settings(**{settings!r})
rec = fakes.Recorder()
hw, feed = fakes.adc_hardware(rec, fakes.FakeClock(0), servos={servos!r}, rows=[[30000] * 11])
app = main.App(cfg, hw)
try:
    app.start()
    error = None
except main.SetupError as e:
    error = str(e)
rec.dump(error=error)
""", board_files("fc", eight_path("fc", 10), [ADC_FULL] * 11))
    assert out["error"] == message
    requests = [r[1:] for r in asked(out["packets"])]
    if message is None:
        assert requests == [] and sync_writes(out["packets"])[2] == (24, {1: 1, 2: 1})
    else:  # asked in order up to the servo that failed; nothing moved, no torque
        assert requests == [(1, "READ"), (2, "READ")][:len(requests)]
        assert sync_writes(out["packets"]) == []


def test_calibration_asks_the_servos_first_and_again_while_it_runs(board):
    """An overload in the calibration's corners stops it: main's safe stop."""
    settings = dict(CAL_SETTINGS, SERVO_STATUS_EVERY=24)
    out = board(f"""
import fakes, main
cfg = fakes.settings(**{settings!r})
rec = fakes.Recorder()
hw, feed = fakes.adc_hardware(rec, fakes.FakeClock(0), servos={{"errors": {{2: [0, 0, 0x20]}}}},
                              base=[30000] * 11, gain=[20] * 11)
try:
    main.main(cfg, hw)
    raised = None
except main.SetupError as e:
    raised = str(e)
rec.dump(raised=raised, reads=feed.reads)
""", board_files("fc", eight_path("fc", 6)))
    assert out["raised"] == "servo 2 (ID 2): overload"
    requests = asked(out["packets"])
    # READs before anything else, then at calibration samples 12 (servo 1), 36 (2), 60
    # (1) and 84 (2: its second in the calibration, the overload), 18 samples a pose:
    # across the poses
    assert [r[1:] for r in requests] == [(1, "READ"), (2, "READ"), (1, "READ"), (2, "READ"),
                                         (1, "READ"), (2, "READ")]
    assert out["reads"] == 83  # the samples before the 84th
    # MicroPython's repr of an exception ends in ",)"
    assert out["lines"][-1].startswith("STOP,0,exception: SetupError('servo 2 (ID 2): overload'")
    assert sync_writes(out["packets"])[-1] == (24, {1: 0, 2: 0})  # torque off


def test_servo_status_settings_are_checked(board):
    out = board(f"""
import fakes, main
cfg = fakes.settings(**{dict(FAULT_SETTINGS, SENSOR_SOURCE="adc")!r})
errors = []
for name, value in (("SERVO_STOP_ERRORS", ("overlaod",)), ("SERVO_STATUS_MISSES", 0),
                    ("SERVO_STATUS_EVERY", -1), ("SERVO_STATUS_EVERY", 0.5)):
    keep = getattr(cfg, name)
    setattr(cfg, name, value)
    rec = fakes.Recorder()
    hw, feed = fakes.adc_hardware(rec, fakes.FakeClock(0), rows=[[30000] * 11])
    try:
        main.App(cfg, hw)
        errors.append(None)
    except main.SetupError as e:
        errors.append(str(e))
    setattr(cfg, name, keep)
rec.dump(errors=errors)
""", board_files("fc", eight_path("fc", 10), [ADC_FULL] * 11))
    bits = ("('input voltage', 'angle limit', 'overheating', 'range', 'checksum', 'overload', "
            "'instruction')")
    assert out["errors"] == [
        f"config: SERVO_STOP_ERRORS ['overlaod']: not among {bits}",
        "config: SERVO_STATUS_MISSES 0: need a whole number of at least 1",
        "config: SERVO_STATUS_EVERY -1: need a whole number of at least 0",
        "config: SERVO_STATUS_EVERY 0.5: need a whole number of at least 0"]
    assert out["packets"] == []


def test_a_calibration_from_another_sensor_source_is_refused(board):
    files = board_files("fc", eight_path("fc", 10))
    files["/board/calibration.json"] = json.dumps({"max_raw": [1000.0] * 11,
                                                   "source": "serial"})
    out = board(f"""
import fakes, main
cfg = fakes.settings(**{dict(FAULT_SETTINGS, SENSOR_SOURCE="adc")!r})
rec = fakes.Recorder()
hw, feed = fakes.adc_hardware(rec, fakes.FakeClock(0), rows=[[1000] * 11])
try:
    main.App(cfg, hw)
    error = None
except main.SetupError as e:
    error = str(e)
rec.dump(error=error)
""", files)
    assert out["error"] == ("calibration.json: calibrated with SENSOR_SOURCE 'serial', config "
                            "has 'adc': delete it to calibrate again")
    assert out["packets"] == []  # refused before any servo moved


@pytest.mark.parametrize("change, message", [
    ({"dt_s": 0.01}, "path.json: dt_s 0.01 does not match RATE_HZ 120"),
    ({"points_mm": [[1.0, 2.0, float("nan")]] * 5}, "path.f32: point 0 is not finite"),
    ({"n_points": 6}, "path.f32: 60 bytes, expected n_points = 6 points of 3 float32"),
    ({"n_points": 1, "points_mm": [[1.0, 2.0, 3.0]]}, "path.json: n_points 1: need at least 2"),
    ({"n_points": "many"}, "path.json: needs name, dt_s, u0_rad, y0_mm, n_points and "
                           "points_file"),
    ({"points_file": "gone.f32"}, "gone.f32: missing on the flash (run nlsoft-min deploy)"),
    ({"u0_rad": [0.0]}, "path.json: u0_rad must be 2 finite numbers"),
    ({"u0_rad": [-2.0, 0.5]},  # below servo 0's -100 deg: refused before any servo moves
     "path.json: reset: u0_rad [-2.0, 0.5]: servo 0 lies outside its commands -1.74533 .. "
     "0.872665 rad (the servo limits and the barrier's poles)"),
    (None, "path.json: missing on the flash (run nlsoft-min deploy)"),
])
def test_a_bad_path_file_is_refused(board, change, message):
    path = None if change is None else dict(eight_path("fc", 5), **change)
    files = board_files("fc", path)
    if change and "points_file" in change:  # path.json names a file that is not there
        del files[f"/board/{change['points_file']}"]
    out = board("""
import json, fakes, main
cfg = fakes.settings(WEIGHTS_FILE="weights/fc.json")
rec = fakes.Recorder()
hw, feed = fakes.adc_hardware(rec, fakes.FakeClock(0), base=[1] * 11, gain=[0] * 11)
try:
    main.App(cfg, hw)
    error = None
except main.SetupError as e:
    error = str(e)
print(json.dumps({"error": error, "packets": rec.packets}))
""", files)
    assert out == {"error": message, "packets": []}


# A stand-in for MicroPython's ``machine`` module: it records how rig.board uses it.
FAKE_MACHINE = """
CALLS = []
WDT_RESET = 3
CAUSE = [WDT_RESET]
class Pin:
    OUT = 1
    def __init__(self, n, mode=None, value=None):
        CALLS.append(["Pin", n, mode, value])
class ADC:
    ATTN_11DB = 3
    def __init__(self, pin):
        CALLS.append(["ADC"])
    def atten(self, a):
        CALLS.append(["atten", a])
    def read_u16(self):
        return 4321
class UART:
    def __init__(self, uart_id, baudrate, tx, rx, **kw):
        CALLS.append(["UART", uart_id, baudrate, tx, rx, sorted(kw.items())])
class WDT:
    def __init__(self, timeout):
        CALLS.append(["WDT", timeout])
    def feed(self):
        CALLS.append(["feed"])
def reset_cause():
    return CAUSE[0]
"""


@pytest.mark.parametrize("source", ["adc", "serial"])
def test_board_builds_the_hardware_from_config(board, source):
    out = board(f"""
import json, config, machine, rig
config.SENSOR_SOURCE = {source!r}
hw = rig.board(config)
first = hw.sensors.read() if {source!r} == "adc" else None
hw.watchdog.feed()
hw.watchdog.start(config.WATCHDOG_MS)
hw.watchdog.feed()
machine.CAUSE[0] = 0
again = rig.board(config).reset_by_watchdog
hw.storage.write_json("x.json", {{"a": [1, 2.5]}})
print(json.dumps({{"calls": machine.CALLS, "first": first, "reset": hw.reset_by_watchdog,
                  "again": again, "char_us": hw.bus.char_us, "ids": list(hw.bus.servo_ids),
                  "stored": hw.storage.read_json("x.json"), "emit": hw.emit is print,
                  "full": getattr(hw.sensors, "full_bytes", None)}}))
""", dict(board_files(), **{"/board/machine.py": FAKE_MACHINE}))
    calls = out["calls"]
    if source == "adc":
        pins = [36, 39, 34, 35, 32, 33, 25, 26, 27, 14, 13]
        assert calls[:33] == sum([[["Pin", p, None, None], ["ADC"], ["atten", 3]]
                                  for p in pins], [])
        assert out["first"] == [4321] * 11
        rest = calls[33:]
    else:
        assert calls[0] == ["UART", 1, 115200, 19, 18, [["rxbuf", 4096], ["timeout", 0]]]
        assert out["full"] == 4096 - 256  # the overflow rule knows the buffer's size
        rest = calls[1:]
    # the Dynamixel UART 2 at the RX-64's 57600 bit/s, reads not blocking (READ answers), the
    # direction pin low; the watchdog only once started (5000 ms), fed after that
    assert rest[:4] == [["UART", 2, 57600, 23, 22, [["timeout", 0]]], ["Pin", 4, 1, 0],
                        ["WDT", 5000], ["feed"]]
    assert out["reset"] is True and out["again"] is False
    assert out["char_us"] == CHAR_US and out["ids"] == [1, 2] and out["emit"] is True
    assert out["stored"] == {"a": [1, 2.5]}


@pytest.mark.parametrize("settings, message", [
    ({"SENSOR_SOURCE": "serial", "LINK_STREAM": True}, "SENSOR_UART and LINK_UART: both on UART 1"),
    ({"TELEMETRY_UART": {"id": 0, "baudrate": 115200, "tx": 23, "rx": 3}},
     "DXL_UART and TELEMETRY_UART: both on GPIO 23"),
    ({"MODE": "hil", "TELEMETRY_UART": {"id": 1, "baudrate": 115200, "tx": 1, "rx": 3}},
     "LINK_UART and TELEMETRY_UART: both on UART 1"),
    ({"SENSOR_SOURCE": "serial"}, None),  # the shipped pins: serial sensors, no stream
    ({"MODE": "hil", "SENSOR_SOURCE": "serial"}, None),  # HIL opens no sensor UART
])
def test_board_refuses_two_uarts_on_the_same_pins(board, settings, message):
    """Before any pin is touched: which two settings of config.py clash, and on what."""
    out = board(f"""
import json, config, machine, rig
for key, value in {settings!r}.items():
    setattr(config, key, value)
try:
    rig.board(config)
    error = None
except ValueError as e:
    error = str(e)
print(json.dumps({{"error": error, "uarts": [c for c in machine.CALLS if c[0] == "UART"]}}))
""", dict(board_files(), **{"/board/machine.py": FAKE_MACHINE}))
    assert out["error"] == message
    assert (out["uarts"] == []) == (message is not None)

# ------------------------------------------------------------------------ main()
def test_main_after_a_watchdog_reset_only_turns_the_torque_off(board):
    out = board("""
import fakes, main
cfg = fakes.settings(WEIGHTS_FILE="weights/fc.json")
rec = fakes.Recorder()
hw, feed = fakes.adc_hardware(rec, fakes.FakeClock(0), base=[1] * 11, gain=[0] * 11)
hw.reset_by_watchdog = True
rec.dump(reason=main.main(cfg, hw), reads=feed.reads)
""", board_files("fc"))
    assert out["reason"] == "watchdog reset"
    assert sync_writes(out["packets"]) == [(24, {1: 0, 2: 0})]
    assert out["lines"] == ["STOP,0,watchdog reset"]
    assert out["wdt_timeout_ms"] is None and out["reads"] == 0


def test_main_calibrates_runs_the_path_and_holds(board):
    settings = dict(CAL_SETTINGS, START_SETTLE_S=0.05, TELEMETRY_EVERY=2,
                    CONTROLLER={"N": 3, "mode": "chain"})
    out = board(f"""
import fakes, main, rig
cfg = fakes.settings(**{settings!r})
rec = fakes.Recorder()
hw, feed = fakes.adc_hardware(rec, fakes.FakeClock(0), base=[30000] * 11, gain=[20] * 11,
                              work_us=700)
reason = main.main(cfg, hw, hold_s=0.5)
rec.dump(reason=reason, calibrated=rig.Storage("").exists("calibration.json"))
""", board_files("fc", eight_path("fc", 6)))
    assert out["reason"] == "end of path" and out["calibrated"] is True
    assert out["wdt_timeout_ms"] == 5000
    kinds = [line.split(",")[0] for line in out["lines"]]
    assert kinds == ["CAL", "START", "T", "T"]
    rows = telemetry(out["lines"])
    assert [r["k"] for r in rows] == [1, 3]  # every 2nd sample: samples 2 and 4
    assert all(r["loop_max_us"] == r["loop_us"] == 700 + CHAR_US for r in rows)
    writes = sync_writes(out["packets"])
    assert writes[-1][0] == 30  # still holding the last goal, torque on
    cal_reads = len(CAL_POSES_DEG) * 18
    # a feed per calibration, settle and loop sample, then 5 while holding 0.5 s
    assert out["feeds"] == cal_reads + SETTLE_READS + 5 + 5


def test_main_stops_the_servos_on_an_exception(board):
    out = board("""
import fakes, main
cfg = fakes.settings(WEIGHTS_FILE="weights/fc.json", START_SETTLE_S=0.05,
                     CONTROLLER={"N": 3, "mode": "chain"})
rec = fakes.Recorder()
hw, feed = fakes.adc_hardware(rec, fakes.FakeClock(0), rows=[[30000] * 11])
calls = [0]
read = hw.sensors.read
def failing_read():
    calls[0] += 1
    if calls[0] > 9:
        raise RuntimeError("boom")
    return read()
hw.sensors.read = failing_read
try:
    main.main(cfg, hw)
    raised = None
except RuntimeError as e:
    raised = str(e)
rec.dump(raised=raised)
""", board_files("fc", eight_path("fc", 20), [40000] * 11))
    assert out["raised"] == "boom"
    assert sync_writes(out["packets"])[-1] == (24, {1: 0, 2: 0})
    assert out["lines"][-1].startswith("STOP,3,exception: RuntimeError(")


def test_importing_main_does_not_start_the_loop(board):
    out = board("""
import json, sys
import main
print(json.dumps({"platform": sys.platform, "app": hasattr(main, "App"),
                  "machine": "machine" in sys.modules}))
""", board_files("fc"))
    assert out["app"] is True and out["machine"] is False
    assert out["platform"] != "esp32"
