"""Hardware in the loop: the twin on this host, the controller on the board, the link
between them (docs/protocol.md; docs/esp32.md, "Hardware in the loop").

One sample k of ``run``: experiments.run_path's loop with the link in its middle,

    raw = adc_counts(l_k, max_raw)            the twin's ADC counts: l_k = raw / max_raw
    SENSORS(k, raw) -> board                  seq s
    board: u_k = ctl.step(normalise(raw), y_ref(k+1 .. k+N))      (main.HilDevice)
    COMMAND(answers s, u_k) -> host           applied only if it answers s, else the last
                                              command applied is held (a missed tick)
    l_{k+1}, y_{k+1} = twin.step(u)

so a board that computes in double precision, and misses no tick, applies exactly the
commands of in-process control (``max_abs_du_rad`` 0 against run_path on the same seed).
Before the loop the host uploads the weights file and the reference path and sends START;
each such control frame is sent stop and wait, retransmitted with its seq until the
board ACKs it. When the board says it is not running (it stopped after HIL_STOP_S without
sensors, docs/protocol.md) the host sends START again, at the last command applied and
the board's last estimate y_hat, and goes on.

``nlsoft-min hil --simulate-device`` runs the board's code (micropython/main.py's HIL
mode) under CPython in a second process, on a pty pair joined to the host's by a relay
thread (PtyBridge): both ends open a real tty with pyserial, as they would a USB serial
adapter. ``record`` is ``nlsoft-min log``: the board's own stream (config.LINK_STREAM)
into the CSV format of data.py.
"""

from __future__ import annotations

import os
import select
import signal
import subprocess
import sys
import threading
import time
import tty
from pathlib import Path

import numpy as np

from nlsoft_min import data, link
from nlsoft_min.controller import ControllerConfig
from nlsoft_min.deploy import board_model
from nlsoft_min.errors import InputError
from nlsoft_min.experiments import check_scored, check_within_workspace, rmse_mm, run_path, settle
from nlsoft_min.plant import DT_S, PlantParams, SoftActuator
from nlsoft_min.trajectories import RAMP_S, make_within

MICROPYTHON_DIR = Path(__file__).resolve().parent.parent / "micropython"
RATE_HZ = 1.0 / DT_S  # the rig's 120 Hz
LINK_BAUDRATE = 921600  # [bit/s] config.LINK_UART's; a pty ignores it
POLL_S = 1e-3  # [s] a recording waits at most this long for a frame (our choice)
REPLY_SHARE = 0.75  # a command must arrive within this share of the period (paced runs)
LOCKSTEP_REPLY_S = 2.0  # [s] the wait for a command when the loop is not paced (rate 0)
REQUEST_TIMEOUT_S = 0.1  # [s] before a control frame is sent again
REQUEST_TRIES = 30  # sends of a control frame before the board counts as gone
REOPEN_S = 0.1  # [s] between attempts to reopen a port that failed
READY_S = 30.0  # [s] for the simulated device to start (imports numpy, loads nothing yet)
LOG_IDLE_S = 2.0  # [s] of silence after START that end a recording
# The board's limits (micropython/config.py; tests/test_hil.py keeps them equal): it stops
# after HIL_STOP_S = 0.5 s without sensors, so a paced run sends at least two frames in it;
# it takes uploads of up to HIL_MAX_UPLOAD_BYTES; START carries N in one byte.
MIN_RATE_HZ = 4.0
BOARD_MAX_UPLOAD_BYTES = 131072
BOARD_MAX_N = 255
BOARD_MAX_POINTS = BOARD_MAX_UPLOAD_BYTES // 24  # reference points of 3 float64
# The simulated device: micropython/main.py's HIL mode on the pty named by argv[1]. Ctrl-C
# (SIGINT) is its safe stop, so it is made to raise KeyboardInterrupt even when started
# from a background job, whose shell hands SIGINT down ignored.
DEVICE_CODE = ("import signal, sys, config, main, rig; "
               "signal.signal(signal.SIGINT, signal.default_int_handler); "
               "main.hil(config, rig.host_hardware(config, sys.argv[1]))")


class LinkError(InputError):
    """The board does not answer, or refused a frame; the message says which."""


# ------------------------------------------------------------------------ ports
class SerialPort:
    """machine.UART's any / read / write on a pyserial port, for link.Link, surviving a
    pulled cable: a failing call closes the port and returns nothing (0, b""), and the
    next call at least REOPEN_S later opens it again. ``errors`` and ``reopens`` count."""

    def __init__(self, name, baudrate=LINK_BAUDRATE):
        self.name, self.baudrate = name, baudrate
        self.port = None
        self.errors = self.reopens = 0
        self.next_open_s = 0.0
        self.open_error = ""  # why the last open failed, for the user
        if not self._open():
            raise LinkError(f"--port {name}: cannot open it ({self.open_error})")

    def _open(self) -> bool:
        import serial  # pyserial, only where a port is opened

        self.next_open_s = time.monotonic() + REOPEN_S
        try:
            self.port = serial.Serial(self.name, self.baudrate, timeout=0)
        except (serial.SerialException, OSError) as exc:
            self.port = None
            self.open_error = os.strerror(exc.errno) if exc.errno else str(exc)
        return self.port is not None

    def close(self) -> None:
        if self.port is not None:
            self.port.close()
            self.port = None

    def _io(self, op, nothing):
        import serial

        if self.port is None:
            if time.monotonic() < self.next_open_s or not self._open():
                return nothing
            self.reopens += 1
        try:
            return op(self.port)
        except (serial.SerialException, OSError):
            self.errors += 1
            self.close()
            return nothing

    def any(self) -> int:
        return self._io(lambda p: p.in_waiting, 0)

    def read(self, n) -> bytes:
        return self._io(lambda p: p.read(n), b"")

    def write(self, data) -> int:
        return self._io(lambda p: p.write(data), 0)

    def wait_readable(self, timeout_s) -> None:
        """Return when a byte may be read, or after ``timeout_s`` [s] (at most REOPEN_S
        while the port is closed)."""
        if self.port is None:
            time.sleep(min(timeout_s, REOPEN_S))
            return
        try:
            select.select([self.port.fileno()], [], [], timeout_s)
        except (OSError, ValueError):  # closed under us: the next call reopens it
            time.sleep(min(timeout_s, REOPEN_S))


class PtyBridge:
    """Two pty pairs joined by two relay threads, one per direction: the host opens
    ``host_name`` and the device ``device_name``, each a real tty (raw mode) like a USB
    serial adapter. ``relay(direction, data)`` ("to_device" or "to_host") returns the
    bytes to pass on: here all of them; tests/test_hil.py's subclass injects faults.
    The bridge keeps both tty ends open itself, so either side may close and reopen."""

    DIRECTIONS = ("to_device", "to_host")

    def __init__(self):
        (self.host_master, self.host_slave), (self.dev_master, self.dev_slave) = \
            os.openpty(), os.openpty()
        for fd in (self.host_slave, self.dev_slave):
            tty.setraw(fd)
        for fd in (self.host_master, self.dev_master):
            os.set_blocking(fd, False)
        self.host_name, self.device_name = (os.ttyname(self.host_slave),
                                            os.ttyname(self.dev_slave))
        self.closed = False
        routes = {"to_device": (self.host_master, self.dev_master),
                  "to_host": (self.dev_master, self.host_master)}
        self.threads = [threading.Thread(target=self._run, args=(d, *routes[d]), daemon=True)
                        for d in self.DIRECTIONS]
        for t in self.threads:
            t.start()

    def relay(self, direction, data: bytes) -> bytes:
        return data

    def _run(self, direction, src, dst):
        while not self.closed:
            if not select.select([src], [], [], 0.05)[0]:
                continue
            try:
                chunk = os.read(src, 4096)
            except (BlockingIOError, OSError):
                continue
            self._write_all(dst, self.relay(direction, chunk))

    def _write_all(self, fd, out: bytes):
        while out and not self.closed:
            if not select.select([], [fd], [], 0.05)[1]:
                continue
            try:
                out = out[os.write(fd, out):]
            except BlockingIOError:
                continue

    def close(self):
        self.closed = True
        for t in self.threads:
            t.join()
        for fd in (self.host_master, self.host_slave, self.dev_master, self.dev_slave):
            os.close(fd)


class SimulatedDevice:
    """The board's HIL code (micropython/main.py, ``hil``) under CPython in a second
    process, on the tty ``port_name`` with pyserial and numpy as its array backend (the
    port's results equal nlsoft_min's there). ``start`` waits for its "HIL,ready" line;
    ``stop`` interrupts it as Ctrl-C would and returns what it printed."""

    def __init__(self, port_name):
        env = dict(os.environ)
        env.pop("NLSOFT_BACKEND", None)  # numpy: the fast backend
        env["PYTHONUNBUFFERED"] = "1"  # its lines ("HIL,ready", STOP, ...) at once
        self.proc = subprocess.Popen([sys.executable, "-c", DEVICE_CODE, port_name],
                                     cwd=MICROPYTHON_DIR, env=env, stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, text=True)

    def start(self, timeout_s=READY_S):
        line = ""
        if select.select([self.proc.stdout], [], [], timeout_s)[0]:
            line = self.proc.stdout.readline().strip()
        if line != "HIL,ready":
            _, err = self.stop()
            raise LinkError(f"the simulated device did not start: {line!r} {err.strip()!r}")

    def stop(self):
        """(stdout, stderr) of the device, after SIGINT (its safe stop) or a kill."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
        try:
            return self.proc.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            return self.proc.communicate()


# ------------------------------------------------------------------------ the host's end
class Session:
    """The host's end of the link on ``port`` (a SerialPort): control frames sent stop
    and wait, one SENSORS -> COMMAND exchange a sample, and counts of everything the
    board said (``counts``; ``telemetry`` by sample k)."""

    def __init__(self, port):
        self.port = port
        self.link = link.Link(port)
        self.counts = {"stale_commands": 0, "retransmits": 0, "hold_telemetry": 0,
                       "torque_off": 0, "device_stops": 0, "not_running": 0, "restarts": 0}
        self.telemetry = {}  # k -> (u (2,), y_hat (3,), loop_us, flags) of the step at k
        self.device_rejected = None  # frames the board rejected, from its last telemetry
        self.stop_reasons = []
        self.started = None  # board -> host START of a stream: (u0, y0, max_raw, N, mode)
        self.need_start = False  # the board said it is not running
        self.pending = []  # frames received, not yet handled

    def wait(self, timeout_s, want):
        """Handle arriving frames until ``want(frame)`` returns something (returned) or
        ``timeout_s`` passed (None)."""
        end_s = time.monotonic() + timeout_s
        while True:
            self.pending.extend(self.link.receive())
            while self.pending:
                found = self.handle(self.pending.pop(0), want)
                if found is not None:
                    return found
            left_s = end_s - time.monotonic()
            if left_s <= 0:
                return None
            self.port.wait_readable(left_s)

    def handle(self, frame, want=None):
        msg_type, seq, payload = frame
        if msg_type == link.TELEMETRY:
            k, u, y_hat, loop_us, flags, rejected = link.unpack_telemetry(payload)
            self.device_rejected = rejected
            if flags & link.FLAG_HOLD:
                self.counts["hold_telemetry"] += 1
            else:
                self.telemetry[k] = (u, y_hat, loop_us, flags)
        elif msg_type == link.TORQUE and not link.unpack_torque(payload):
            self.counts["torque_off"] += 1
        elif msg_type == link.STOP:
            self.counts["device_stops"] += 1
            self.stop_reasons.append(link.unpack_text(payload))
        elif msg_type == link.START:
            self.started = link.unpack_start(payload)
        elif msg_type == link.ERROR and link.unpack_error(payload)[0] == link.ERROR_NOT_RUNNING:
            self.counts["not_running"] += 1
            self.need_start = True
        return want(frame) if want is not None else None

    def request(self, msg_type, payload, tries=REQUEST_TRIES):
        """Send a control frame until the board ACKs it; LinkError if it refuses it or
        stays silent for ``tries`` sends."""
        seq = None

        def reply(frame):
            t, _, p = frame
            if t == link.ACK and link.unpack_ack(p) == seq:
                return frame
            if t == link.ERROR and link.unpack_error(p)[1] == seq:
                return frame
            return None

        for attempt in range(tries):
            seq = self.link.send(msg_type, payload, seq)
            self.counts["retransmits"] += attempt > 0
            frame = self.wait(REQUEST_TIMEOUT_S, reply)
            if frame is not None and frame[0] == link.ACK:
                return
            if frame is not None:
                raise LinkError(f"the board refused {link.TYPE_NAMES[msg_type]}: "
                                f"{link.unpack_error(frame[2])[2]}")
        raise LinkError(f"the board did not answer {link.TYPE_NAMES[msg_type]} "
                        f"({tries} tries, {REQUEST_TIMEOUT_S:g} s each)")

    def upload(self, msg_type, blob: bytes):
        """WEIGHTS or REFERENCE: ``blob`` in chunks of CHUNK_BYTES, each ACKed."""
        for offset in range(0, len(blob), link.CHUNK_BYTES):
            self.request(msg_type, link.pack_chunk(offset, len(blob),
                                                   blob[offset:offset + link.CHUNK_BYTES]))

    def start(self, u0_rad, y0_mm, max_raw, config: ControllerConfig):
        self.request(link.START, link.pack_start(u0_rad, y0_mm, max_raw, config.N,
                                                 config.mode))
        self.need_start = False

    def exchange(self, k, raw, timeout_s):
        """SENSORS(k, raw), then wait for the COMMAND answering it: (seq, u (2,)), or
        (seq, None) if none came in time or the board said it is not running. Commands
        answering another seq are stale: counted, never returned."""
        seq = self.link.send(link.SENSORS, link.pack_sensors(k, raw))

        def command(frame):
            t, _, p = frame
            if t == link.COMMAND:
                answers, u = link.unpack_command(p)
                if answers == seq:
                    return u
                self.counts["stale_commands"] += 1
            if t == link.ERROR and link.unpack_error(p)[1] == seq:
                return ()
            return None

        u = self.wait(timeout_s, command)
        return seq, (np.array(u) if u else None)

    def stats(self) -> dict:
        d = self.link.decoder
        return {"sent": self.link.sent, "received": d.frames, "rejected": dict(d.rejected),
                "device_rejected": self.device_rejected,
                "port_errors": getattr(self.port, "errors", 0),
                "reopens": getattr(self.port, "reopens", 0), **self.counts,
                "stop_reasons": list(self.stop_reasons)}


def adc_counts(sensors, max_raw) -> list:
    """The twin's 12-bit ADC counts (w,) behind its normalised sensors l = min(raw / max,
    1) (plant.SoftActuator._observe): raw and max are whole counts, so raw = round(l max)
    and the board's raw / max gives back l bit for bit (checked)."""
    raw = np.rint(sensors * max_raw)
    if not np.array_equal(np.minimum(raw / max_raw, 1.0), sensors):
        raise RuntimeError("the twin's sensors are not whole counts over the calibration maxima")
    return [int(v) for v in raw]


def _settled_twin(params: PlantParams, seed: int):
    """The twin as run_path starts it (``experiments.settle``); returns (plant, the last
    observation, the neutral point (3,) [mm])."""
    plant = SoftActuator(params, seed=seed)
    obs, neutral = settle(plant, np.asarray(params.u_start_rad, float))
    return plant, obs, neutral


def run(session: Session, weights_file, path_name="eight", seconds=None, seed=0,
        config: ControllerConfig | None = None, rate_hz=RATE_HZ, log=None,
        on_tick=None) -> dict:
    """One HIL run on the board behind ``session``; the trajectories as run_path's, plus
    per sample: fresh (T,) the command answered this sample's SENSORS, seq (T,) of that
    frame, loop_us (T,) the board's step time (NaN: no telemetry), and the link's stats.

    rate_hz: samples per second of the host's loop (0: as fast as the board answers,
    waiting up to LOCKSTEP_REPLY_S a command); paced, a command must arrive within
    REPLY_SHARE of the period. on_tick(k, session): called before sample k (tests).
    """
    config = config if config is not None else ControllerConfig()
    params = PlantParams()
    plant, obs, neutral = _settled_twin(params, seed)
    path = make_within(path_name, neutral, seconds, BOARD_MAX_POINTS, "the board's upload")
    T = len(path.positions_mm) - 1
    check_scored(T, path.dt_s, path.name)  # before the board is sent anything
    check_within_workspace(board_model(weights_file), path.positions_mm, f"path {path.name!r}")
    max_raw = plant.calibration_max[0]  # (w,) [counts]
    u_applied = np.asarray(params.u_start_rad, float)
    session.upload(link.WEIGHTS, Path(weights_file).read_bytes())
    session.upload(link.REFERENCE, np.ascontiguousarray(path.positions_mm, "<f8").tobytes())
    session.start(u_applied, neutral, max_raw, config)
    period_s = 1.0 / rate_hz if rate_hz > 0 else 0.0
    reply_s = REPLY_SHARE * period_s if period_s else LOCKSTEP_REPLY_S
    u = np.zeros((T, 2))
    y = np.zeros((T, 3))
    sensors = np.zeros((T, len(obs.sensors)))
    fresh = np.zeros(T, bool)
    seqs = np.zeros(T, int)
    tick_s = np.zeros(T)
    ramp = int(round(RAMP_S / DT_S))
    sq_err, every = 0.0, int(round(RATE_HZ))
    t_start = next_s = time.monotonic()
    for k in range(T):
        if on_tick is not None:
            on_tick(k, session)
        t0 = time.monotonic()
        seqs[k], command = session.exchange(k, adc_counts(obs.sensors, max_raw), reply_s)
        if command is not None:
            u_applied, fresh[k] = command, True
        if session.need_start:
            _restart(session, u_applied, neutral, max_raw, config)
        u[k], sensors[k] = u_applied, obs.sensors
        obs = plant.step(u_applied)
        y[k] = obs.position_mm
        tick_s[k] = time.monotonic() - t0
        if k >= ramp:
            sq_err += float(np.sum((y[k] - path.positions_mm[k + 1]) ** 2))
        if log is not None and ((k + 1) % every == 0 or k + 1 == T):
            rmse = f"{np.sqrt(sq_err / (k + 1 - ramp)):.3f} mm" if k >= ramp else "- (ramp)"
            s = session.stats()
            log(f"hil {path.name}: {k + 1}/{T} samples, RMSE {rmse}, "
                f"{(k + 1) / (time.monotonic() - t_start):.1f} Hz, missed {k + 1 - fresh.sum()}, "
                f"rejected {sum(s['rejected'].values())} here / {s['device_rejected']} board")
        if period_s:
            next_s += period_s
            late_s = time.monotonic() - next_s
            if late_s < 0:
                time.sleep(-late_s)
            else:
                next_s = time.monotonic()
    try:
        session.request(link.STOP, b"")
        stopped = True
    except LinkError:
        stopped = False
    session.wait(0.05, lambda frame: None)  # the board's last telemetry
    y_hat = np.full((T, 3), np.nan)
    loop_us = np.full(T, np.nan)
    faults = 0
    for k, (_, yh, us, flags) in session.telemetry.items():
        if 0 <= k < T:
            y_hat[k], loop_us[k] = yh, us
            faults += (flags & (link.FLAG_SENSORS | link.FLAG_REFERENCE | link.FLAG_SOLVER)) > 0
    return {"reference_mm": path.positions_mm[1:T + 1], "position_mm": y, "y_hat_mm": y_hat,
            "u_rad": u, "sensors": sensors, "fresh": fresh, "seq": seqs, "loop_us": loop_us,
            "tick_s": tick_s, "faults": faults, "dt_s": path.dt_s, "path": path.name,
            "seconds_wall": time.monotonic() - t_start, "stopped": stopped,
            "link": session.stats()}


def _restart(session, u_applied, neutral, max_raw, config):
    """START again after the board stopped: at the command held and the board's last
    estimate (never the motion capture), or the neutral point before any estimate."""
    last = session.telemetry[max(session.telemetry)][1] if session.telemetry else neutral
    try:
        session.start(u_applied, last, max_raw, config)
        session.counts["restarts"] += 1
    except LinkError:
        pass  # the link is still down: need_start stays, try again next sample


def summary(result, compare=None) -> dict:
    """The JSON of ``nlsoft-min hil``: ``track``'s keys for one run, the link's counts
    and, with ``compare`` (run_path's result on the same seed), max_abs_du_rad."""
    rmse = rmse_mm(result)
    step_ms = result["loop_us"][np.isfinite(result["loop_us"])] / 1e3
    T = len(result["u_rad"])
    out = {"path": result["path"], "runs": 1,
           "rmse_mm": {"mean": rmse, "std": 0.0, "runs": [rmse]},
           "step_ms": {"median": float(np.median(step_ms)) if step_ms.size else None,
                       "p99": float(np.percentile(step_ms, 99)) if step_ms.size else None},
           "faults": int(result["faults"]),
           "steps": T, "fresh_commands": int(result["fresh"].sum()),
           "missed_ticks": int(T - result["fresh"].sum()),
           "rate_hz": T / result["seconds_wall"],
           "host_tick_ms": {"median": float(1e3 * np.median(result["tick_s"])),
                            "p99": float(1e3 * np.percentile(result["tick_s"], 99))},
           "stop_acked": result["stopped"], "link": result["link"]}
    if compare is not None:
        out["max_abs_du_rad"] = float(np.max(np.abs(result["u_rad"] - compare["u_rad"])))
    return out


def hil(port_name, simulate_device, weights_file, path_name="eight", seconds=None, seed=0,
        config=None, rate_hz=RATE_HZ, log=None):
    """``nlsoft-min hil``: a run on the board at ``port_name``, or on the simulated
    device (simulate_device), then in-process control on the same seed for
    max_abs_du_rad. Returns (summary, result)."""
    model = board_model(weights_file)  # checked before anything is sent
    if Path(weights_file).stat().st_size > BOARD_MAX_UPLOAD_BYTES:
        raise InputError(f"{weights_file}: larger than the {BOARD_MAX_UPLOAD_BYTES} bytes the "
                         "board takes in one upload")
    config = config if config is not None else ControllerConfig()
    if config.N > BOARD_MAX_N:
        raise InputError(f"--horizon {config.N}: at most {BOARD_MAX_N} (START carries N in "
                         "one byte)")
    if not (rate_hz == 0 or MIN_RATE_HZ <= rate_hz < np.inf):
        raise InputError(f"--rate {rate_hz:g}: must be 0 (as fast as the board answers) or "
                         f"{MIN_RATE_HZ:g} Hz or more (the board stops after 0.5 s without "
                         "sensors)")
    # before the device starts: the path's length does not depend on its neutral point
    make_within(path_name, np.zeros(3), seconds, BOARD_MAX_POINTS, "the board's upload")
    bridge = device = None
    try:
        if simulate_device:
            bridge = PtyBridge()
            device = SimulatedDevice(bridge.device_name)
            device.start()
            port_name = bridge.host_name
        port = SerialPort(port_name)
        result = run(Session(port), weights_file, path_name, seconds, seed, config, rate_hz,
                     log)
        port.close()
    finally:
        if device is not None:
            device.stop()
        if bridge is not None:
            bridge.close()
    compare = run_path(model, path_name, seed, None, config, seconds)
    return summary(result, compare), result


# ------------------------------------------------------------------------ nlsoft-min log
def record(port_name, out, seconds=None, log=None) -> dict:
    """``nlsoft-min log``: the board's stream (config.LINK_STREAM) into ``out`` (.csv or
    .npz, data.py's format, so ``train`` reads it).

    Start it before the board (it needs the board's START frame, which holds the
    calibration maxima). It ends at the board's STOP, LOG_IDLE_S of silence after START,
    ``seconds`` [s] or Ctrl-C. Row k: t = k / 120 s, u_k from the telemetry (float32),
    l_k = clip(raw / max_raw, 0, 1) as the board's rig.normalise, and, since the board
    has no motion capture, y = its estimate y_hat: replace those columns with the
    motion capture's positions before training on a rig's log.
    """
    session = Session(SerialPort(port_name))
    raw = {}  # k -> (w,) counts
    end_s = None if seconds is None else time.monotonic() + seconds
    last_s = time.monotonic()
    if log is not None:
        log(f"log: listening on {port_name}; start the board now")
    try:
        while not session.counts["device_stops"]:
            now = time.monotonic()
            if end_s is not None and now >= end_s:
                break
            if session.started is not None and now - last_s >= LOG_IDLE_S:
                break
            frame = session.wait(POLL_S, lambda f: f)
            if frame is not None:
                last_s = now
                if frame[0] == link.SENSORS:
                    k, counts = link.unpack_sensors(frame[2])
                    raw[k] = counts
    except KeyboardInterrupt:  # Ctrl-C ends the recording; what came so far is saved
        pass
    if session.started is None:
        raise LinkError(f"--port {port_name}: no START from the board (start the log first, "
                        "then the board, with LINK_STREAM = True)")
    max_raw = np.asarray(session.started[2])  # (w,) [counts]
    ks = sorted(k for k in raw if k in session.telemetry)
    if len(ks) < 2:
        raise LinkError(f"--port {port_name}: {len(ks)} complete samples, at least 2 needed")
    tel = [session.telemetry[k] for k in ks]
    dataset = data.Dataset(np.asarray(ks) * DT_S, [t[0] for t in tel],
                           np.clip(np.asarray([raw[k] for k in ks]) / max_raw, 0.0, 1.0),
                           [t[1] for t in tel])
    data.save(dataset, out)
    return {"samples": len(ks), "sensors_only": len(raw) - len(ks),
            "telemetry_only": len(set(session.telemetry) - set(raw)),
            "stop": session.stop_reasons, "out": str(out), "link": session.stats()}
