"""Hardware in the loop and the board's stream (nlsoft_min/hil.py, micropython/main.py's
HilDevice and App.stream, micropython/rig.py's link classes).

First the board's code on a host simulated in memory, under CPython and under the real
MicroPython interpreter (the ``board`` fixture of test_esp32_app.py): every answer of the
HIL protocol, the commands against nlsoft_min's controller, holding, the safe stop and
the restart. Then through real pty pairs joined by a relay thread, the board's code as a
second CPython process (numpy backend): a run of more than 1,000 samples whose commands
equal in-process control exactly; random corruption, loss, duplication and reordering
of frames; a stalled host, a stalled board and a pulled cable; and ``nlsoft-min log``
recording a streaming board in the format ``train`` reads.
"""

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from helpers import write_board_file
from test_esp32_app import (
    ADC_FULL,
    FAKE_MACHINE,
    FAKES,
    MICRO,
    PERIOD_US,
    SETTLE_READS,
    START_US,
    board,  # noqa: F401  (the fixture: the board's code under CPython and MicroPython)
    board_files,
    eight_path,
    host_commands,
    twin_sensor_counts,
)

from nlsoft_min import cli, data, deploy, hil, link, mpvm
from nlsoft_min.controller import Controller, ControllerConfig
from nlsoft_min.experiments import rmse_mm, run_path
from nlsoft_min.model import load_model

pytestmark = pytest.mark.alone  # real-time runs: see conftest.py

ROOT = Path(__file__).resolve().parent.parent
GRU = ROOT / "weights" / "gru.json"
FC = ROOT / "weights" / "fc.json"
# The host's end of the link in memory, for the board-side tests (both interpreters).
HOST_PORT = '''
class HostPort:
    """The board reads ``inbox`` and writes into ``outbox``, as on a UART."""
    def __init__(self):
        self.inbox = b""
        self.outbox = b""
    def any(self):
        return len(self.inbox)
    def read(self, n):
        out, self.inbox = self.inbox[:n], self.inbox[n:]
        return out
    def write(self, data):
        self.outbox += bytes(data)
        return len(data)
'''
HIL_STEPS = 5  # samples the board-side HIL test runs before the gap


def names(frames):
    return [f[0] for f in frames]


# ------------------------------------------------------------------------ the board's code
def test_the_board_serves_the_hil_protocol(board):  # noqa: F811
    path = eight_path("fc", 12)
    counts = twin_sensor_counts(HIL_STEPS + 2)
    max_raw = [float(ADC_FULL)] * 11
    out = board(HOST_PORT + f"""
import json, struct, sys, fakes, main, rig
from nlsoft import link
cfg = fakes.settings()
rec = fakes.Recorder()
clock = fakes.FakeClock({START_US})
port = HostPort()
board_link = link.Link(port)
hw = rig.Hardware(None, rig.LinkServos(board_link), clock, fakes.FakeWatchdog(rec),
                  rig.Storage(""), rec.emit, link=board_link)
dev = main.HilDevice(cfg, hw)
dec = link.Decoder()
log = []
seq = [0]
def send(t, payload, again=False):
    if not again:
        seq[0] += 1
    port.inbox += link.encode(t, seq[0], payload)
def said(name):
    dev.poll()
    out = []
    for t, s, p in dec.feed(port.outbox):
        if t == link.COMMAND:
            out.append(["command", link.unpack_command(p)])
        elif t == link.TELEMETRY:
            out.append(["telemetry", link.unpack_telemetry(p)])
        elif t == link.ACK:
            out.append(["ack", link.unpack_ack(p)])
        elif t == link.ERROR:
            out.append(["error", link.unpack_error(p)])
        elif t == link.TORQUE:
            out.append(["torque", link.unpack_torque(p)])
        elif t == link.STOP:
            out.append(["stop", link.unpack_text(p)])
    port.outbox = b""
    log.append([name, seq[0], out])
P = {path["points_mm"]!r}
U0, Y0, MAX_RAW, COUNTS = {path["u0_rad"]!r}, {path["y0_mm"]!r}, {max_raw!r}, {counts!r}
start = link.pack_start(U0, Y0, MAX_RAW, 3, "chain")
send(link.START, start); said("early start")
weights = open("weights/fc.json", "rb").read()
points = b"".join(struct.pack("<3d", p[0], p[1], p[2]) for p in P)
for name, blob, t in (("weights", weights, link.WEIGHTS), ("reference", points, link.REFERENCE)):
    for off in range(0, len(blob), link.CHUNK_BYTES):
        send(t, link.pack_chunk(off, len(blob), blob[off:off + link.CHUNK_BYTES])); said(name)
    send(t, link.pack_chunk(off, len(blob), blob[off:off + link.CHUNK_BYTES]), True)
    said(name + " again")
send(link.WEIGHTS, link.pack_chunk(192, len(weights), weights[192:384])); said("out of order")
send(link.START, start); said("start")
send(link.START, start, True); said("start again")
for k in range({HIL_STEPS}):
    send(link.SENSORS, link.pack_sensors(k, COUNTS[k]))
    if k == 2:
        send(link.SENSORS, link.pack_sensors(k, COUNTS[k]), True)
    said("sensors")
    clock.advance({PERIOD_US})
for j in range(72):
    clock.advance({PERIOD_US}); said("gap")
send(link.SENSORS, link.pack_sensors({HIL_STEPS}, COUNTS[{HIL_STEPS}])); said("stopped")
u_last = log[-74][2][0][1][1]
send(link.START, link.pack_start(u_last, Y0, MAX_RAW, 3, "chain")); said("restart")
send(link.SENSORS, link.pack_sensors({HIL_STEPS + 1}, COUNTS[{HIL_STEPS + 1}])); said("after")
send(link.STOP, b""); said("stop")
print(json.dumps({{"log": log, "stale": dev.stale, "holds": dev.holds, "stops": dev.stops,
                  "steps": dev.steps, "lines": rec.lines, "impl": sys.implementation.name}}))
""", board_files("fc", path))
    log = out["log"]
    by = {}
    for name, seq, said in log:
        by.setdefault(name, []).append((seq, said))
    seq, said = by["early start"][0]
    assert said == [["error", [3, seq, "upload the weights and the reference first"]]]
    for name in ("weights", "reference", "weights again", "reference again"):
        assert all(said == [["ack", seq]] for seq, said in by[name]), name
    assert len(by["weights"]) == -(-FC.stat().st_size // 192) and len(by["reference"]) == 2
    seq, said = by["out of order"][0]
    assert said == [["error", [2, seq, "chunk out of order or too large"]]]
    assert by["start"][0][1] == [["torque", True], ["ack", by["start"][0][0]]]
    assert by["start again"][0][1] == [["ack", by["start again"][0][0]]]  # not twice
    # the commands: nlsoft_min's controller on the same counts and float64 references
    ctl = Controller(load_model(FC), ControllerConfig(N=3, mode="chain"))
    ctl.reset(path["u0_rad"], path["y0_mm"])
    points = np.asarray(path["points_mm"])
    l = np.asarray(counts, float) / ADC_FULL

    def expected(k):
        return ctl.step(l[k], points[np.minimum(np.arange(k + 1, k + 4), len(points) - 1)])

    tol = 0.0 if out["impl"] == "cpython" else 1e-9
    for k, (seq, said) in enumerate(by["sensors"]):
        assert names(said) == ["command", "telemetry"]
        answers, u = said[0][1]
        assert answers == seq and np.max(np.abs(np.array(u) - expected(k))) <= tol, k
        assert said[1][1][0] == k and said[1][1][4] == 0  # telemetry of sample k, no fault
    assert out["stale"] == 1 and out["steps"] == HIL_STEPS + 1  # the duplicate of k = 2
    # the gap: polled once a period; hold (flag 8) from 2 periods, the stop at 0.5 s
    gap = [said for _, said in by["gap"]]
    assert all(said[0][0] == "telemetry" and said[0][1][4] == link.FLAG_HOLD and len(said) == 1
               for said in gap[:59])
    assert gap[59] == [["torque", False], ["stop", "link: no sensors for 0.5 s"]]
    assert all(said == [] for said in gap[60:]) and out["holds"] == 1 and out["stops"] == 1
    seq, said = by["stopped"][0]
    assert said == [["error", [1, seq, "not running: send START"]]]
    assert by["restart"][0][1] == [["torque", True], ["ack", by["restart"][0][0]]]
    ctl.reset(by["sensors"][-1][1][0][1][1], path["y0_mm"])  # as the host restarted it
    seq, said = by["after"][0]
    u_after = said[0][1][1]
    assert said[0][1][0] == seq
    assert np.max(np.abs(np.array(u_after) - expected(HIL_STEPS + 1))) <= tol
    stop_seq, said = by["stop"][0]
    assert said == [["torque", False], ["stop", "host: STOP"], ["ack", stop_seq]]
    assert [ln for ln in out["lines"] if ln.startswith("STOP")] == [
        f"STOP,{HIL_STEPS - 1},link: no sensors for 0.5 s", f"STOP,{HIL_STEPS + 1},host: STOP"]


def stream_run(run_board, path, counts, change=""):
    """App.run with LINK_STREAM on the fake ADC rows ``counts`` (``change``: a line of
    board code run before it); (the run's reason, the frames the host got)."""
    settings = {"WEIGHTS_FILE": "weights/fc.json", "CONTROLLER": {"N": 3, "mode": "chain"},
                "START_SETTLE_S": 0.05, "TELEMETRY_EVERY": 1000}
    out = run_board(HOST_PORT + f"""
import json, fakes, main, rig
from nlsoft import link
cfg = fakes.settings(**{settings!r})
rec = fakes.Recorder()
clock = fakes.FakeClock(0)
hw, feed = fakes.adc_hardware(rec, clock, rows={counts!r}, work_us=1000)
{change}
port = HostPort()
hw.link = link.Link(port)
app = main.App(cfg, hw)
app.start()
reason = app.run()
print(json.dumps({{"reason": reason, "frames": [[t, s, list(p)] for t, s, p in
                                               link.Decoder().feed(port.outbox)]}}))
""", board_files("fc", path, [ADC_FULL] * 11))
    return out["reason"], [(t, s, bytes(p)) for t, s, p in out["frames"]]


def test_the_board_streams_its_samples_for_log(board):  # noqa: F811
    steps = 8
    path = eight_path("fc", steps + 1)
    counts = twin_sensor_counts(SETTLE_READS + steps)
    reason, frames = stream_run(board, path, counts)
    assert reason == "end of path"
    assert [f[1] for f in frames] == list(range(len(frames)))  # one seq per frame, in order
    assert [f[0] for f in frames] == ([link.START] + [link.SENSORS, link.TELEMETRY] * steps
                                      + [link.STOP])
    u0, y0, max_raw, N, mode = link.unpack_start(frames[0][2])
    assert (list(u0), list(y0)) == (path["u0_rad"], path["y0_mm"])
    assert (max_raw, N, mode) == ((float(ADC_FULL),) * 11, 3, "chain")
    u_host = host_commands("fc", {"N": 3, "mode": "chain"}, path, counts, steps)
    for k in range(steps):
        assert link.unpack_sensors(frames[1 + 2 * k][2]) == (k, tuple(counts[SETTLE_READS + k]))
        kt, u, y_hat, loop_us, flags, rejected = link.unpack_telemetry(frames[2 + 2 * k][2])
        assert (kt, loop_us, flags, rejected) == (k, 1000 + 174, 0, 0)  # read + bus wait
        assert np.max(np.abs(np.array(u) - u_host[k])) < 1e-6  # float32 telemetry
    assert link.unpack_text(frames[-1][2]) == "end of path"


def test_a_reading_that_is_not_finite_is_not_streamed_as_counts(board):  # noqa: F811
    """A NaN channel (a serial sensor board may send "nan") has no raw count to send: the
    sample's SENSORS frame is left out, its TELEMETRY says the controller faulted. (int()
    of it raised ValueError and ended the run.)"""
    steps, bad = 4, 2
    path = eight_path("fc", steps + 1)
    counts = twin_sensor_counts(SETTLE_READS + steps)
    reason, frames = stream_run(board, path, counts,
                                f'feed.rows[{SETTLE_READS + bad}][3] = float("nan")')
    assert reason == "end of path"
    kinds = [link.START] + [link.SENSORS, link.TELEMETRY] * steps + [link.STOP]
    del kinds[1 + 2 * bad]  # sample 2's SENSORS
    assert [f[0] for f in frames] == kinds
    flags = [link.unpack_telemetry(p)[4] for t, _, p in frames if t == link.TELEMETRY]
    assert flags[bad] == link.FAULT_FLAGS["sensors"] and flags[:bad] + flags[bad + 1:] == [0] * 3


FAKE_SERIAL = '''
OPENED = []
class Serial:
    def __init__(self, name, baudrate, timeout):
        OPENED.append([name, baudrate, timeout])
        self.in_waiting = 3
        self.written = b""
    def read(self, n):
        return b"abc"[:n]
    def write(self, data):
        self.written += data
        return len(data)
'''


def test_the_board_side_link_classes(board):  # noqa: F811
    out = board("""
import json, config, rig, serial
from nlsoft import link
class FakeTime:
    def __init__(self):
        self.slept = []
    def monotonic_ns(self):
        return 5000000123
    def sleep(self, s):
        self.slept.append(s)
hw = rig.host_hardware(config, "/dev/pts/7")
hw.bus.command(9, [0.5, -0.25])
hw.bus.torque(False)
hw.watchdog.start(1000)
hw.watchdog.feed()
uart = hw.link.port
clock = rig.HostClock(FakeTime())
clock.sleep_us(2500)
print(json.dumps({"opened": serial.OPENED, "any": uart.any(), "read": list(uart.read(2)),
                  "frames": [[t, s, list(p)] for t, s, p in link.Decoder().feed(uart.port.written)],
                  "ticks": clock.ticks_us(), "diff": clock.ticks_diff(10, 3),
                  "add": clock.ticks_add(10, 3), "slept": clock.time.slept,
                  "sensors": hw.sensors is None, "emit": hw.emit is print}))
""", dict(board_files(), **{"/board/serial.py": FAKE_SERIAL}))
    assert out["opened"] == [["/dev/pts/7", 921600, 0]]
    assert out["any"] == 3 and out["read"] == [97, 98]
    assert out["frames"] == [[link.COMMAND, 0, list(link.pack_command(9, [0.5, -0.25]))],
                             [link.TORQUE, 1, [0]]]
    assert (out["ticks"], out["diff"], out["add"], out["slept"]) == (5000000, 7, 13, [0.0025])
    assert out["sensors"] and out["emit"]


def test_the_board_builds_the_hil_hardware_from_config(board):  # noqa: F811
    out = board("""
import json, config, machine, rig
config.MODE = "hil"
hw = rig.board(config)
print(json.dumps({"calls": machine.CALLS, "sensors": hw.sensors is None,
                  "link": hw.bus.link is hw.link, "reset": hw.reset_by_watchdog}))
""", dict(board_files(), **{"/board/machine.py": FAKE_MACHINE}))
    # only the link's UART (UART1 at 921600 bit/s): no ADC, no Dynamixel bus
    assert out == {"calls": [["UART", 1, 921600, 19, 18, [["rxbuf", 1024], ["timeout", 0]]]],
                   "sensors": True, "link": True, "reset": True}


def test_ctrl_c_as_the_ready_line_returns_is_a_safe_stop(board):  # noqa: F811
    """The host interrupts as soon as it reads "HIL,ready", which can be before print()
    has returned on the board: that Ctrl-C too must end in torque off and STOP."""
    out = board(HOST_PORT + f"""
import json, fakes, main, rig
from nlsoft import link
rec = fakes.Recorder()
def emit(line):
    rec.emit(line)
    if line == "HIL,ready":
        raise KeyboardInterrupt
port = HostPort()
board_link = link.Link(port)
hw = rig.Hardware(None, rig.LinkServos(board_link), fakes.FakeClock({START_US}),
                  fakes.FakeWatchdog(rec), rig.Storage(""), emit, link=board_link)
try:
    main.hil(fakes.settings(), hw, max_s=1)
    raised = False
except KeyboardInterrupt:
    raised = True
print(json.dumps({{"raised": raised, "lines": rec.lines,
                  "frames": [[t, list(p)] for t, s, p in link.Decoder().feed(port.outbox)]}}))
""", board_files())
    assert out["raised"] and out["lines"] == ["HIL,ready", "STOP,0,exception: KeyboardInterrupt()"]
    assert out["frames"] == [[link.TORQUE, [0]],
                             [link.STOP, list(link.pack_text("exception: KeyboardInterrupt()"))]]


# ------------------------------------------------------------------------ through the pty
def test_hil_fails_when_the_board_stops_on_its_own(tmp_path, capsys):
    """Weights the host accepts but the board cannot run (the GRU's output bias 3e38 is
    a float32, but the estimate it gives overflows the float32 the board packs): the
    board stopped after its first command and hil reported the run with exit status 0
    (a sweep found it). Now one error line and status 1, after the report is written."""
    weights = json.loads(GRU.read_text())
    weights["layers"][-1]["params"]["bias"][0] = 3e38
    big, js = tmp_path / "big.json", tmp_path / "hil.json"
    big.write_text(json.dumps(weights))
    assert cli.main(["hil", "--simulate-device", "--seconds", "2", "--weights", str(big),
                     "--json", str(js)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("nlsoft-min: error: hil: the board sent a fresh command for ")
    assert "did not acknowledge the final STOP" in err[-1] and "OverflowError" in err[-1]
    doc = json.loads(js.read_text())
    assert doc["fresh_commands"] < cli.HIL_MIN_FRESH * doc["steps"] and not doc["stop_acked"]


def test_hil_standard_output_carries_one_thing(capsys):
    """--csv - gives the CSV alone on stdout and the report's line on stderr (the line
    used to follow the CSV on stdout); --json - the indented report alone."""
    run = ["hil", "--simulate-device", "--seconds", "1.5", "--rate", "0"]
    assert cli.main(run + ["--csv", "-"]) == 0
    out, err = capsys.readouterr()
    lines = out.splitlines()
    assert lines[0].startswith("t,ref_y0,")
    assert all(len(np.array(line.split(","), dtype=float)) == 12 for line in lines[1:])
    line = json.loads(err.strip().splitlines()[-1])
    assert line["steps"] == len(lines) - 1 > 100 and line["fresh_commands"] == line["steps"]
    assert cli.main(run + ["--json", "-"]) == 0
    out, err = capsys.readouterr()
    doc = json.loads(out)  # one document, nothing else; its line on stderr
    assert doc == json.loads(err.strip().splitlines()[-1]) and doc["steps"] == line["steps"]


def test_hil_on_the_simulated_device_equals_in_process_control(tmp_path, capsys):
    js, csv = tmp_path / "hil.json", tmp_path / "hil.csv"
    assert cli.main(["hil", "--simulate-device", "--seconds", "8.5", "--rate", "0",
                     "--json", str(js), "--csv", str(csv)]) == 0
    doc = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert doc == json.loads(js.read_text())
    T = doc["steps"]
    assert T == 1019 and doc["fresh_commands"] == T and doc["missed_ticks"] == 0
    assert doc["max_abs_du_rad"] == 0.0 and doc["faults"] == 0 and doc["stop_acked"]
    inproc = run_path(load_model(GRU), "eight", 0, None, ControllerConfig(), 8.5)
    table = np.genfromtxt(csv, delimiter=",", names=True)
    u = np.column_stack([table["u0"], table["u1"]])  # written with repr: exact
    assert np.array_equal(u, inproc["u_rad"]), np.max(np.abs(u - inproc["u_rad"]))
    assert doc["rmse_mm"]["mean"] == rmse_mm(inproc)
    assert np.all(np.isfinite(table["yhat_y0"]))  # a telemetry frame for every sample
    ln = doc["link"]
    chunks = -(-GRU.stat().st_size // 192) + -(-(T + 1) * 24 // 192)  # 88 + 128 chunks
    assert ln["sent"] == T + chunks + 2  # SENSORS, chunks, START, STOP
    # COMMAND + TELEMETRY a sample, an ACK per control frame, TORQUE on and off, STOP; and
    # a hold TELEMETRY whenever this host took over 2 periods for a sample (a loaded
    # machine: 4 in one CI run, 11 beside a golden verify; the commands stay the same)
    assert ln["received"] == 2 * T + chunks + 2 + 3 + ln["hold_telemetry"], ln
    assert ln["hold_telemetry"] <= 0.05 * T, ln
    assert ln["rejected"] == {"crc": 0, "length": 0, "type": 0} and ln["device_rejected"] == 0
    assert ln["stale_commands"] == 0 and ln["retransmits"] == 0
    assert (ln["torque_off"], ln["device_stops"], ln["restarts"]) == (1, 1, 0)


class FaultyRelay(hil.PtyBridge):
    """The bridge with faults: per frame, with ``rates`` while ``active``, one of drop,
    corrupt (one byte to another non-zero value), duplicate or reorder (held back until
    the next frame); ``garbage[direction]`` goes out before the next frame; ``cut``
    drops everything (the cable out). ``sent`` keeps every frame as its sender sent it
    (parsed), ``counts`` what was done."""

    def __init__(self, seed, rates=None, garbage_to_host=b""):
        self.rates = rates or {"drop": 0.0, "corrupt": 0.0, "duplicate": 0.0, "reorder": 0.0}
        self.rng = {d: np.random.default_rng([seed, i]) for i, d in enumerate(self.DIRECTIONS)}
        self.active = self.cut = False
        self.pending = {d: b"" for d in self.DIRECTIONS}
        self.held = {d: None for d in self.DIRECTIONS}
        self.garbage = {"to_host": garbage_to_host, "to_device": b""}
        self.sent = {d: [] for d in self.DIRECTIONS}
        self.counts = {d: dict.fromkeys(("frames", "drop", "corrupt", "duplicate", "reorder",
                                         "cut"), 0) for d in self.DIRECTIONS}
        super().__init__()  # starts the relay threads

    def relay(self, direction, data):
        *frames, self.pending[direction] = (self.pending[direction] + data).split(b"\x00")
        out = bytearray()
        for f in frames:
            if f:
                self.sent[direction].append(link.parse(f))
                out += self.fault(direction, f)
        return bytes(out)

    def fault(self, direction, f):
        c, rng = self.counts[direction], self.rng[direction]
        c["frames"] += 1
        out = bytearray(self.garbage[direction])
        self.garbage[direction] = b""
        if self.cut:
            c["cut"] += 1
            return out
        r = rng.random() if self.active else 1.0
        kind = None
        for name, p in self.rates.items():
            if r < p:
                kind = name
                break
            r -= p
        if kind == "reorder" and self.held[direction] is not None:
            kind = None
        if kind is not None:
            c[kind] += 1
        if kind == "drop":
            return out
        if kind == "reorder":
            self.held[direction] = f
            return out
        if kind == "corrupt":
            i = int(rng.integers(len(f)))
            f = f[:i] + bytes([1 + (f[i] - 1 + int(rng.integers(1, 255))) % 255]) + f[i + 1:]
        out += b"\x00" + f + b"\x00"
        if kind == "duplicate":
            out += b"\x00" + f + b"\x00"
        if self.held[direction] is not None:
            out += b"\x00" + self.held[direction] + b"\x00"
            self.held[direction] = None
        return out


def pieces(garbage):
    """Frames a decoder sees in garbage sent before a frame: its 0x00-separated pieces."""
    return len([p for p in garbage.split(b"\x00") if p])


# The paced runs' horizon: N = 3, the paper's ESP32 timings'. These tests are about the
# link. At the default N = 12 the simulated board's step and the link took 4.3 ms median,
# 6.4 ms p99 against the 6.25 ms reply window (measured on this 2-core host), so a slower
# minute of the host missed samples the link had nothing to do with; at N = 3 2.3 ms, 3.2 ms.
PACED_N = 3


def hil_run(relay, seconds, seed, on_tick):
    """A paced HIL run through ``relay`` on the simulated device: (result, device alive
    at the end, the device's stderr)."""
    device = hil.SimulatedDevice(relay.device_name)
    try:
        device.start()
        port = hil.SerialPort(relay.host_name)
        result = hil.run(hil.Session(port), GRU, "eight", seconds, seed,
                         ControllerConfig(N=PACED_N),
                         120.0, on_tick=lambda k, s: on_tick(k, s, device))
        port.close()
        alive = device.proc.poll() is None
    finally:
        _, err = device.stop()
        relay.close()
    # the margin PACED_N buys, checked: a host too slow for it fails here, not as a flake
    window_us = hil.REPLY_SHARE * 1e6 / 120.0
    assert np.nanmedian(result["loop_us"]) < 0.5 * window_us, np.nanmedian(result["loop_us"])
    return result, alive, err


def test_random_faults_are_rejected_counted_and_never_applied():
    rng = np.random.default_rng(11)
    to_host = rng.integers(1, 256, 40).astype(np.uint8).tobytes()  # one piece
    to_device = (rng.integers(1, 256, 25).astype(np.uint8).tobytes() + b"\x00"
                 + rng.integers(1, 256, 9).astype(np.uint8).tobytes())  # two pieces
    relay = FaultyRelay(12, {"drop": 0.02, "corrupt": 0.05, "duplicate": 0.02,
                             "reorder": 0.02}, garbage_to_host=to_host)
    T = 360

    def on_tick(k, session, device):
        if k == 0:  # garbage before the host's first SENSORS frame, then the faults
            relay.garbage["to_device"] = to_device
            relay.active = True
        if k == T - 12:
            relay.active = False  # the last samples clean: the board's last telemetry counts all

    result, alive, err = hil_run(relay, T / 120.0, 3, on_tick)
    assert alive, err
    c, ln = relay.counts, result["link"]
    assert c["to_host"]["corrupt"] >= 10 and c["to_device"]["corrupt"] >= 5, c
    assert sum(ln["rejected"].values()) == c["to_host"]["corrupt"] + pieces(to_host), (c, ln)
    assert ln["device_rejected"] == c["to_device"]["corrupt"] + pieces(to_device), (c, ln)
    # every command applied fresh is one the board sent, bit for bit, for this sample's
    # SENSORS frame; the other samples hold the previous command
    commands = {link.unpack_command(p)[0]: link.unpack_command(p)[1]
                for t, _, p in relay.sent["to_host"] if t == link.COMMAND}
    sensors = {s: link.unpack_sensors(p)[0] for t, s, p in relay.sent["to_device"]
               if t == link.SENSORS}
    u, fresh, seq = result["u_rad"], result["fresh"], result["seq"]
    for k in range(len(u)):
        assert sensors[seq[k]] == k
        if fresh[k]:
            assert tuple(u[k]) == commands[seq[k]], k
        elif k:
            assert np.array_equal(u[k], u[k - 1]), k
    assert 0.7 * len(u) < fresh.sum() < len(u)
    assert ln["stale_commands"] >= 1 and result["stopped"]


def test_stalls_and_a_pulled_cable_recover():
    relay = FaultyRelay(13)
    T, snap = 600, {}

    def on_tick(k, session, device):
        if k == 60:
            time.sleep(0.7)  # the host stalls: the board holds, then stops after 0.5 s
        if k == 200:  # the board stalls for 0.3 s: the host holds, the board goes on
            os.kill(device.proc.pid, signal.SIGSTOP)
            threading.Timer(0.3, os.kill, (device.proc.pid, signal.SIGCONT)).start()
        if k == 340:  # the cable is pulled for 1 s: the host's port closes and reopens
            relay.cut = True
            session.port.close()
        if k == 460:
            relay.cut = False
        if k in (200, 340, 460):
            snap[k] = dict(session.counts)

    result, alive, err = hil_run(relay, T / 120.0, 4, on_tick)
    assert alive, err
    fresh, ln = result["fresh"], result["link"]
    s = snap[200]  # the host's stall
    assert s["hold_telemetry"] >= 40 and (s["torque_off"], s["device_stops"]) == (1, 1), s
    assert s["not_running"] >= 1 and s["restarts"] == 1 and not fresh[60]
    assert fresh[65:200].mean() > 0.9
    s = snap[340]  # the board's stall
    assert (s["torque_off"], s["restarts"]) == (1, 1), s
    assert 25 <= (~fresh[200:260]).sum() <= 50 and fresh[260:340].mean() > 0.9
    # the cable: the board's torque-off and STOP were lost with it; the host reopened
    assert relay.counts["to_host"]["cut"] >= 2 and relay.counts["to_device"]["cut"] >= 60
    torque_off = [(i, seq) for i, (t, seq, p) in enumerate(relay.sent["to_host"])
                  if t == link.TORQUE and p == b"\x00"]
    # host stall, cable, the final STOP, the final Ctrl-C
    assert len(torque_off) == 4, (torque_off, len(relay.sent["to_host"]), snap, ln,
                                  result["stopped"], err[-300:])
    assert snap[460]["torque_off"] == 1 and ln["reopens"] >= 1
    assert ln["restarts"] == 2 and fresh[480:].mean() > 0.9 and result["stopped"]



def test_the_simulated_device_stops_on_ctrl_c_even_if_started_with_sigint_ignored():
    """A background job's shell starts it with SIGINT ignored (as CI's did): Ctrl-C must
    still be its safe stop (its STOP line), not the kill after 10 s."""
    bridge = hil.PtyBridge()
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)  # inherited by the child
    try:
        device = hil.SimulatedDevice(bridge.device_name)
    finally:
        signal.signal(signal.SIGINT, previous)
    try:
        device.start()
        t0 = time.monotonic()
        out, err = device.stop()
        stopped_s = time.monotonic() - t0
    finally:
        bridge.close()
    assert device.proc.returncode != -signal.SIGKILL and stopped_s < 5.0, (stopped_s, err)
    assert "STOP" in out, out


STREAM_CODE = """
import sys, fakes, main, rig, serial
from nlsoft import link
cfg = fakes.settings(**SETTINGS)
rec = fakes.Recorder()
clock = fakes.FakeClock(0)
hw, feed = fakes.adc_hardware(rec, clock, rows=COUNTS, work_us=1000)
hw.link = link.Link(rig.SerialPortUart(serial.Serial(sys.argv[1], timeout=0)))
app = main.App(cfg, hw)
app.start()
print(app.run())
"""


def test_log_records_a_streaming_board_in_the_format_train_reads(tmp_path):
    steps = 40
    path = eight_path("fc", steps + 1)
    counts = twin_sensor_counts(SETTLE_READS + steps)
    settings = {"WEIGHTS_FILE": "weights/fc.json", "CONTROLLER": {"N": 3, "mode": "chain"},
                "START_SETTLE_S": 0.05, "TELEMETRY_EVERY": 1000}
    files = mpvm.board_files(MICRO, prefix="")
    files.update({"fakes.py": FAKES.read_text(), "weights/fc.json": FC.read_text(),
                  **deploy.board_path_files(path),
                  "calibration.json": json.dumps({"max_raw": [ADC_FULL] * 11})})
    for name, content in files.items():
        write_board_file(tmp_path / "board" / name.lstrip("/"), content)
    out = tmp_path / "log.csv"
    relay = hil.PtyBridge()
    try:
        logger = subprocess.Popen([sys.executable, "-m", "nlsoft_min", "log", "--port",
                                   relay.host_name, "--out", str(out), "--seconds", "60"],
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        assert logger.stderr.readline().startswith("log: listening")
        code = STREAM_CODE.replace("SETTINGS", repr(settings)).replace("COUNTS", repr(counts))
        done = subprocess.run([sys.executable, "-c", code, relay.device_name],
                              cwd=tmp_path / "board", capture_output=True, text=True, timeout=120)
        assert done.returncode == 0 and done.stdout.strip() == "end of path", done.stderr
        stdout, stderr = logger.communicate(timeout=60)
    finally:
        relay.close()
    assert logger.returncode == 0, stderr
    doc = json.loads(stdout.strip().splitlines()[-1])
    assert doc["samples"] == steps and doc["stop"] == ["end of path"]
    assert doc["link"]["rejected"] == {"crc": 0, "length": 0, "type": 0}
    ds = data.load(out)  # what train reads
    assert np.allclose(ds.t_s, np.arange(steps) / 120.0, atol=1e-6)
    l = np.asarray(counts[SETTLE_READS:], float) / ADC_FULL
    assert np.max(np.abs(ds.sensors - l)) <= 5e-7  # %.6f in the CSV
    u_host = host_commands("fc", {"N": 3, "mode": "chain"}, path, counts, steps)
    assert np.max(np.abs(ds.u_rad - u_host)) < 1e-6  # float32 telemetry, %.7f
    # y holds the board's estimate y_hat (no motion capture on the board): near the path
    assert np.max(np.abs(ds.position_mm - np.asarray(path["points_mm"][1:]))) < 5.0


def test_hil_refuses_what_it_cannot_send_to_the_board(tmp_path):
    """One clear line, exit 2, before a board is started: no port, or one that does not
    open; settings the START frame cannot carry (it sends N and the mode only); a rate,
    path or weights beyond the board's limits."""
    cs = tmp_path / "carry_state.json"
    cs.write_text(json.dumps({**json.loads(FC.read_text()), "carry_state": True}))
    for args, said in ((["hil"], "--port PORT or --simulate-device"),
                       (["hil", "--port", "/dev/ttyNOPE"],
                        "--port /dev/ttyNOPE: cannot open it (No such file or directory)"),
                       (["hil", "--simulate-device", "--Q", "1,1,1"], "--Q and --Lam"),
                       (["hil", "--simulate-device", "--Lam", "500,500"], "--Q and --Lam"),
                       (["hil", "--simulate-device", "--horizon", "256"], "--horizon 256: at most"),
                       (["hil", "--simulate-device", "--rate", "1.9"], "--rate 1.9: must be 0"),
                       (["hil", "--simulate-device", "--rate", "inf"], "--rate inf: must be 0"),
                       (["hil", "--simulate-device", "--seconds", "46"],
                        "--seconds 46: the board's upload takes paths of up to 45.51 s (5461"),
                       (["hil", "--simulate-device", "--seconds", "1e9"], "--seconds 1e+09: "),
                       (["hil", "--simulate-device", "--weights", "rnn"], "--weights rnn: no such"),
                       (["hil", "--simulate-device", "--weights", str(cs)], "carry_state")):
        r = subprocess.run([sys.executable, "-m", "nlsoft_min", *args], capture_output=True,
                           text=True, timeout=120)
        assert r.returncode == 2 and r.stderr.strip().splitlines() == [r.stderr.strip()]
        assert said in r.stderr and r.stdout == "", (args, r.stderr)


def test_the_host_knows_the_boards_limits():
    config = {}
    exec((MICRO / "config.py").read_text(), config)  # plain assignments, no imports run
    assert hil.BOARD_MAX_UPLOAD_BYTES == config["HIL_MAX_UPLOAD_BYTES"]
    assert hil.MIN_RATE_HZ >= 2.0 / config["HIL_STOP_S"]  # two frames within the stop time
    assert hil.BOARD_MAX_N == 255 and link.START_FORMAT.endswith("B")  # N: one unsigned byte
