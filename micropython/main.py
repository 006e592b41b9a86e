"""The ESP32 application: the paper's 120 Hz control loop on the rig (Fig. pipeline (B)).

One period of ``App.run``, for sample k of the reference path:

    raw = sensors.read()                     11 light-lace channels (ADC pins or serial)
    l = normalise(raw, max_raw)              calibration maxima, clipped to [0, 1]
    u = ctl.step(l, y_ref(k+1 .. k+N))       nlsoft.controller: u_k (2,) [rad]
    bus.goal(servo.ticks(u))                 Dynamixel SYNC_WRITE to Goal Position
    bus.read(id, TORQUE_LIMIT)               every SERVO_STATUS_EVERY, one servo in turn
    watchdog.feed(); telemetry every TELEMETRY_EVERY samples; sleep to the next period

``main`` is the board's whole sequence: after a watchdog reset it only turns the torque
off; otherwise it loads the model and path, starts the watchdog, calibrates when
calibration.json is missing, moves to the start pose, tracks the path to its end (the
path does not wrap around: the servos then hold its last command) and idles feeding the
watchdog. Before either turns the torque on, every servo must answer a READ of its
Torque Limit; while the torque is on, they are asked again in turn (calibration and
settling too).
FAULT_STOP_STEPS faulty steps in a row, OVERRUN_STOP_STEPS periods in a row late by more
than OVERRUN_STOP_LATE, a servo that reports an error of SERVO_STOP_ERRORS or a Torque
Limit of 0 or leaves SERVO_STATUS_MISSES READs in a row unanswered, or any exception
(Ctrl-C too), make a safe stop: torque off on both servos, the loop does not resume.

On the board MicroPython runs this file at boot as __main__; it starts ``main`` only when
``sys.platform == "esp32"`` and config.AUTORUN, so the tests import it freely. Telemetry
lines (docs/esp32.md, "Telemetry"), comma-separated:

    START,<weights file>,<path name>,<N>,<steps>
    T,<k>,<u1 rad>,<u2 rad>,<y_hat 0..2 mm>,<loop us>,<max loop us>,<fault or ->,
      <sensor faults>,<reference faults>,<solver faults>,<overruns>
    CAL,<max_raw 1..11>
    STOP,<samples run>,<reason>
    HIL,ready                                    (HIL mode: serving the host)

With config.LINK_STREAM the loop also sends every sample's raw sensor counts and telemetry
to the host as binary frames (docs/protocol.md) for ``nlsoft-min log``. config.MODE "hil"
runs ``hil`` instead of ``main``: hardware in the loop, the controller fed by the host's
twin over the link (HilDevice).
"""

import gc
import json
import math
import struct
import sys

import config
import rig
from nlsoft import dynamixel as dxl
from nlsoft import link
from nlsoft.backend import np
from nlsoft.controller import Controller, ControllerConfig
from nlsoft.errors import InputError
from nlsoft.model import W_SENSORS, load_model, model_from_dict

HOLD_FEED_US = 100000  # [us] watchdog feeding period while idling after a stop (our choice)
# What a servo whose Torque Limit reads 0 is told (e-Manual, Torque Limit: an alarm shutdown
# sets it to 0; Torque Enable does not restore it, a power cycle restores Max Torque).
TORQUE_LIMIT_ZERO = ("Torque Limit 0, as an alarm shutdown leaves it: remove the cause, "
                     "then power the servos off and on")


class SetupError(Exception):
    """A file on the flash is missing or wrong, or calibration failed; one-line message."""


class PackedPoints:
    """``points[i]``: value i of the little-endian floats in ``data`` (bytes or bytearray),
    read in place: code "f" (float32, path.f32) or "d" (float64, HIL's REFERENCE upload)."""

    def __init__(self, data, code):
        self.data, self.format, self.size = data, "<" + code, struct.calcsize(code)

    def __getitem__(self, i):
        return struct.unpack_from(self.format, self.data, self.size * i)[0]


class ReferencePath:
    """The reference path written by ``nlsoft-min deploy``: path.json

        {"name": str, "dt_s": 1/120 [s], "u0_rad": (m,) start pose [rad],
         "y0_mm": (n,) position at rest at the start pose [mm], "n_points": T,
         "points_file": "path.f32"}

    and its points (T, 3) [mm] in points_file as little-endian float32, read into one
    bytes object: 12 bytes a point (28.8 kB for the 20 s Eight). As JSON lists of lists,
    json.load allocated 208,864 bytes for them under MicroPython (the 1.27 WebAssembly
    build), nearly all of it held (2,400 lists and 7,200 boxed floats): twice the heap of
    an ESP32 without PSRAM.

    Sample k of the loop uses points k+1 .. k+N (``window``), so T - 1 steps run; past the
    end the last point repeats (as nlsoft_min.trajectories.Path.window).
    """

    def __init__(self, doc, file, rate_hz, N, storage):
        try:
            name, dt_s, T = doc["name"], float(doc["dt_s"]), int(doc["n_points"])
            u0, y0, points_file = doc["u0_rad"], doc["y0_mm"], str(doc["points_file"])
        except (KeyError, TypeError, ValueError):
            raise SetupError(f"{file}: needs name, dt_s, u0_rad, y0_mm, n_points and "
                             "points_file") from None
        if abs(dt_s * rate_hz - 1.0) > 1e-6:
            raise SetupError(f"{file}: dt_s {dt_s!r} does not match RATE_HZ {rate_hz!r}")
        self.u0_rad = _finite(u0, 2, file, "u0_rad")  # (m,)
        self.y0_mm = _finite(y0, 3, file, "y0_mm")  # (n,)
        try:
            data = storage.read_bytes(points_file)
        except OSError:
            raise SetupError(f"{points_file}: missing on the flash (run nlsoft-min "
                             "deploy)") from None
        if T < 2:
            raise SetupError(f"{file}: n_points {T}: need at least 2")
        if len(data) != 12 * T:
            raise SetupError(f"{points_file}: {len(data)} bytes, expected n_points = {T} "
                             "points of 3 float32")
        self.points = PackedPoints(data, "f")  # (T*3,) [mm]
        for i in range(3 * T):
            if not math.isfinite(self.points[i]):
                raise SetupError(f"{points_file}: point {i // 3} is not finite")
        self.name = name
        self.n_points = T
        self.steps = self.n_points - 1
        self.rows = [[0.0, 0.0, 0.0] for _ in range(N)]  # (N, 3) buffer of ``window``

    def window(self, k):
        """References for samples k+1 .. k+N, an array (N, 3) [mm]."""
        last = self.n_points - 1
        for j, row in enumerate(self.rows):
            i = 3 * min(k + 1 + j, last)
            row[0], row[1], row[2] = self.points[i], self.points[i + 1], self.points[i + 2]
        return np.array(self.rows)


def _finite(values, size, file, what):
    """``values`` as a list of ``size`` finite floats, or SetupError naming it."""
    try:
        out = [float(v) for v in values]
    except (TypeError, ValueError):
        out = []
    if len(out) != size or not all(math.isfinite(v) for v in out):
        raise SetupError(f"{file}: {what} must be {size} finite numbers")
    return out


class Pacer:
    """Periods of ``period_us`` on the wrap-around tick clock (ticks_add / ticks_diff).

    ``wait`` sleeps until the next period starts and says how late this one ended (an
    overrun: whatever ran in it, telemetry and the link included). A period that ends
    late does not start a burst of catch-up steps: the schedule restarts from now.
    """

    def __init__(self, clock, period_us):
        self.clock = clock
        self.period_us = period_us
        self.next = clock.ticks_us()

    def restart(self):
        self.next = self.clock.ticks_us()

    def wait(self):
        """Returns how late this period ended [us], 0 if in time."""
        c = self.clock
        self.next = c.ticks_add(self.next, self.period_us)
        late_us = c.ticks_diff(c.ticks_us(), self.next)
        if late_us < 0:
            c.sleep_us(-late_us)
            return 0
        self.next = c.ticks_us()
        return late_us


class App:
    """The application on hardware ``hw`` (rig.Hardware) with settings ``cfg`` (config)."""

    def __init__(self, cfg, hw):
        self.cfg, self.hw = cfg, hw
        storage = hw.storage
        self.period_us = int(1000000 // cfg.RATE_HZ)  # [us] 8333 at 120 Hz
        self.servo = rig.ServoMap(cfg.SERVO_ZERO_TICKS, cfg.SERVO_SIGN, cfg.SERVO_TICK_LIMITS)
        model = load_model(storage.path(cfg.WEIGHTS_FILE))
        self.ctl = Controller(model, ControllerConfig(**cfg.CONTROLLER))
        self.path = ReferencePath(_read(storage, cfg.PATH_FILE), cfg.PATH_FILE, cfg.RATE_HZ,
                                  self.ctl.config.N, storage)
        try:  # the start pose against the limits, before anything moves (start() resets again)
            self.ctl.reset(self.path.u0_rad, self.path.y0_mm)
        except InputError as e:
            raise SetupError(f"{cfg.PATH_FILE}: {e}") from None
        gc.collect()  # the parsed JSON of the path is garbage now
        self.max_raw = None  # (w,) calibration maxima [raw units], None until calibrated
        if storage.exists(cfg.CALIBRATION_FILE):
            doc = _read(storage, cfg.CALIBRATION_FILE)
            self.max_raw = _maxima(doc.get("max_raw") if isinstance(doc, dict) else None,
                                   W_SENSORS, cfg.CALIBRATION_FILE)
            source = doc.get("source", cfg.SENSOR_SOURCE)  # hand-written files may omit it
            if source != cfg.SENSOR_SOURCE:  # the maxima are in that source's raw units
                raise SetupError(f"{cfg.CALIBRATION_FILE}: calibrated with SENSOR_SOURCE "
                                 f"{source!r}, config has {cfg.SENSOR_SOURCE!r}: delete it "
                                 "to calibrate again")
        self.l = [0.0] * W_SENSORS  # (w,) normalised sensors of the current sample
        self.l_missing = [math.nan] * W_SENSORS  # no reading: the controller faults
        self.pacer = Pacer(hw.clock, self.period_us)
        self.k = 0  # samples run
        self.overruns = 0  # periods that ended late
        self.misses = [0] * len(cfg.SERVO_IDS)  # READs in a row each servo left unanswered
        self.asks = 0  # status READs sent: the next goes to servo asks % len(SERVO_IDS)
        unknown = [e for e in cfg.SERVO_STOP_ERRORS if e not in dxl.ERROR_BITS]
        if unknown:
            raise SetupError(f"config: SERVO_STOP_ERRORS {unknown!r}: not among "
                             f"{dxl.ERROR_BITS!r}")
        for name, least in (("SERVO_STATUS_EVERY", 0), ("SERVO_STATUS_MISSES", 1)):
            value = getattr(cfg, name)
            if not isinstance(value, int) or value < least:
                raise SetupError(f"config: {name} {value!r}: need a whole number of at "
                                 f"least {least}")
        self.stopped = None  # reason of the safe stop, None while running

    # ------------------------------------------------------------------ calibration
    def calibrate(self):
        """The original rig's calibration: drive the servos through CALIBRATION_POSES_DEG
        (a linear ramp of CALIBRATION_MOVE_S to each, then CALIBRATION_DWELL_S at it),
        sampling at the loop rate, keep every channel's maximum and store them to
        CALIBRATION_FILE. Returns max_raw (w,) [raw units]."""
        cfg, hw = self.cfg, self.hw
        w = W_SENSORS
        self.check_servos()
        hw.bus.moving_speed(cfg.START_MOVING_SPEED)
        poses = [[math.radians(a) for a in pose] for pose in cfg.CALIBRATION_POSES_DEG]
        n_move = max(1, round(cfg.CALIBRATION_MOVE_S * cfg.RATE_HZ))  # samples per ramp
        n_dwell = max(1, round(cfg.CALIBRATION_DWELL_S * cfg.RATE_HZ))  # samples per pose
        max_raw = [0.0] * w
        reads = failed = 0
        previous = poses[0]
        hw.bus.goal(self.servo.ticks(previous))
        hw.bus.torque(True)  # after speed and goal: the servo's RAM may hold a stale goal
        self.pacer.restart()
        for pose in poses:
            for j in range(n_move + n_dwell):
                a = min(1.0, (j + 1) / n_move)  # ramp fraction
                hw.bus.goal(self.servo.ticks([p + a * (q - p) for p, q in zip(previous, pose)]))
                self.watch_servos(reads)  # the corners of the square load the servos most
                raw = hw.sensors.read()
                reads += 1
                if raw is None:
                    failed += 1
                else:
                    for i in range(w):
                        if math.isfinite(raw[i]) and raw[i] > max_raw[i]:  # inf, NaN: skipped
                            max_raw[i] = float(raw[i])
                hw.watchdog.feed()
                self.pacer.wait()
            previous = pose
        if 2 * failed > reads:
            raise SetupError(f"calibration: {failed} of {reads} sensor reads failed; nothing "
                             "stored")
        dead = [i + 1 for i in range(w) if not max_raw[i] > 0.0]
        if dead:
            raise SetupError(f"calibration: channel(s) {dead} never read above 0 (check the "
                             "wiring); nothing stored")
        hw.storage.write_json(cfg.CALIBRATION_FILE, {
            "max_raw": max_raw, "source": cfg.SENSOR_SOURCE, "reads": reads,
            "failed_reads": failed, "poses_deg": [list(p) for p in cfg.CALIBRATION_POSES_DEG]})
        hw.emit("CAL," + ",".join(f"{v:g}" for v in max_raw))
        self.max_raw = max_raw
        return max_raw

    # ------------------------------------------------------------------ the loop
    def start(self):
        """Torque on, move to the path's start pose u0 at START_MOVING_SPEED, settle
        START_SETTLE_S while reading the sensors, then reset the controller at (u0, y0)."""
        cfg, hw = self.cfg, self.hw
        if self.max_raw is None:
            raise SetupError(f"{cfg.CALIBRATION_FILE} missing: calibrate first")
        self.check_servos()
        hw.bus.moving_speed(cfg.START_MOVING_SPEED)
        hw.bus.goal(self.servo.ticks(self.path.u0_rad))
        hw.bus.torque(True)  # after speed and goal: the servo's RAM may hold a stale goal
        self.pacer.restart()
        raw = None
        for j in range(max(1, round(cfg.START_SETTLE_S * cfg.RATE_HZ))):
            self.watch_servos(j)
            raw = hw.sensors.read()
            hw.watchdog.feed()
            self.pacer.wait()
        if raw is None:
            raise SetupError(f"no sensor reading at the start pose (SENSOR_SOURCE "
                             f"{cfg.SENSOR_SOURCE!r})")
        hw.bus.moving_speed(cfg.CONTROL_MOVING_SPEED)
        self.ctl.reset(self.path.u0_rad, self.path.y0_mm)
        if hw.link is not None:  # LINK_STREAM: what nlsoft-min log needs to normalise
            c = self.ctl.config
            hw.link.send(link.START, link.pack_start(self.path.u0_rad, self.path.y0_mm,
                                                     self.max_raw, c.N, c.mode))
        hw.emit(f"START,{cfg.WEIGHTS_FILE},{self.path.name},{self.ctl.config.N},"
                f"{self.path.steps}")

    def run(self):
        """One control step per period from sample 0 until the path ends ("end of path"),
        FAULT_STOP_STEPS faulty steps in a row made a safe stop ("fault: <kind>"),
        OVERRUN_STOP_STEPS periods in a row late by more than OVERRUN_STOP_LATE of the period
        did ("overrun: ...") or a servo's status did ("servo 1 (ID 1): overload", "servo 2
        (ID 2): no answer to 3 READs in a row"); returns that reason."""
        cfg, hw, ctl, clock = self.cfg, self.hw, self.ctl, self.hw.clock
        faulty = 0  # faulty steps in a row
        late = 0  # periods in a row late by more than OVERRUN_STOP_LATE
        late_us_max = int(cfg.OVERRUN_STOP_LATE * self.period_us)  # [us]
        loop_max_us = 0
        self.pacer.restart()
        for k in range(self.path.steps):
            t0 = clock.ticks_us()
            raw = hw.sensors.read()
            l = self.l_missing if raw is None else rig.normalise(raw, self.max_raw, self.l)
            u = ctl.step(l, self.path.window(k))  # (m,) [rad]
            hw.bus.goal(self.servo.ticks(u))
            servo_fault = self.servo_status(k)
            hw.watchdog.feed()
            loop_us = clock.ticks_diff(clock.ticks_us(), t0)
            self.k = k + 1
            loop_max_us = max(loop_max_us, loop_us)
            if hw.link is not None:
                self.stream(k, raw, u, loop_us)
            faulty = faulty + 1 if ctl.fault is not None else 0
            if self.k % cfg.TELEMETRY_EVERY == 0:
                self.telemetry(k, u, loop_us, loop_max_us)
                loop_max_us = 0
            if faulty >= cfg.FAULT_STOP_STEPS:
                self.stopped = safe_stop(hw, self.k, "fault: " + ctl.fault)
                return self.stopped
            if servo_fault is not None:
                self.stopped = safe_stop(hw, self.k, servo_fault)
                return self.stopped
            late_us = self.pacer.wait()
            self.overruns += 1 if late_us > 0 else 0
            late = late + 1 if late_us > late_us_max else 0
            if 0 < cfg.OVERRUN_STOP_STEPS <= late:  # a model trained at RATE_HZ, run slower
                self.stopped = safe_stop(hw, self.k, f"overrun: {late} periods in a row "
                                         f"over {self.period_us + late_us_max} us")
                return self.stopped
        stream_stop(hw, "end of path")
        return "end of path"

    # ------------------------------------------------------------------ servo status
    def check_servos(self):
        """Before the torque goes on: SetupError unless every servo answers a READ of its
        Torque Limit, with no error of SERVO_STOP_ERRORS and a limit above 0 (nothing is
        sent if SERVO_STATUS_EVERY is 0)."""
        cfg = self.cfg
        for i in range(len(cfg.SERVO_IDS) if cfg.SERVO_STATUS_EVERY else 0):
            name = _servo_name(cfg, i)
            status = self.hw.bus.read(cfg.SERVO_IDS[i], dxl.TORQUE_LIMIT,
                                      cfg.SERVO_REPLY_TIMEOUT_US)
            errors = None if status is None else _stop_errors(cfg, status)
            if errors:
                raise SetupError(f"{name}: {errors}")
            if not _limit_read(status):
                raise SetupError(f"{name}: no answer to a READ within "
                                 f"{cfg.SERVO_REPLY_TIMEOUT_US} us (check its ID, DXL_UART's "
                                 "baud rate, the RX line, the servo's power and its Status "
                                 "Return Level; SERVO_STATUS_EVERY = 0 runs without status)")
            if status.value() == 0:
                raise SetupError(f"{name}: {TORQUE_LIMIT_ZERO}")

    def watch_servos(self, j):
        """``servo_status`` in period j of calibration or settling, a SetupError (so a
        safe stop, in main) when it gives a reason."""
        reason = self.servo_status(j)
        if reason is not None:
            raise SetupError(reason)

    def servo_status(self, j):
        """In period j of a phase: READ the Torque Limit of the next servo in turn every
        SERVO_STATUS_EVERY periods, half that away from the telemetry lines
        (TELEMETRY_EVERY is a multiple of it as shipped). The answer carries the servo's
        Error byte, and a limit of 0 shows an alarm shutdown whose error has cleared since
        (an overload ends once the torque is off), which a PING would not show. Returns
        the reason for a safe stop (an error of SERVO_STOP_ERRORS, Torque Limit 0, or
        SERVO_STATUS_MISSES READs of one servo in a row unanswered: an answer without
        the limit's 2 bytes counts as none), or None."""
        cfg = self.cfg
        every = cfg.SERVO_STATUS_EVERY
        if not every or (j + 1) % every != every // 2:
            return None
        i = self.asks % len(cfg.SERVO_IDS)
        self.asks += 1
        status = self.hw.bus.read(cfg.SERVO_IDS[i], dxl.TORQUE_LIMIT, cfg.SERVO_REPLY_TIMEOUT_US)
        errors = None if status is None else _stop_errors(cfg, status)
        if errors:
            return f"{_servo_name(cfg, i)}: {errors}"
        if not _limit_read(status):
            self.misses[i] += 1
            if self.misses[i] >= cfg.SERVO_STATUS_MISSES:
                return f"{_servo_name(cfg, i)}: no answer to {self.misses[i]} READs in a row"
            return None
        self.misses[i] = 0
        if status.value() == 0:
            return f"{_servo_name(cfg, i)}: {TORQUE_LIMIT_ZERO}"
        return None

    def stream(self, k, raw, u, loop_us):
        """LINK_STREAM: sample k's raw counts (when read, and finite: a serial sensor
        board may send "nan") and telemetry to the host."""
        host = self.hw.link
        if raw is not None and all(math.isfinite(v) for v in raw):
            host.send(link.SENSORS, link.pack_sensors(k, [min(max(int(v), 0), 0xFFFF)
                                                          for v in raw]))
        host.send(link.TELEMETRY, link.pack_telemetry(
            k, u, self.ctl.y_hat, loop_us, link.FAULT_FLAGS.get(self.ctl.fault, 0),
            host.decoder.rejected_total()))

    def telemetry(self, k, u, loop_us, loop_max_us):
        ctl = self.ctl
        y, n = ctl.y_hat, ctl.fault_counts
        self.hw.emit(f"T,{k},{float(u[0]):.5f},{float(u[1]):.5f},{float(y[0]):.3f},"
                     f"{float(y[1]):.3f},{float(y[2]):.3f},{loop_us},{loop_max_us},"
                     f"{ctl.fault or '-'},{n['sensors']},{n['reference']},{n['solver']},"
                     f"{self.overruns}")


def safe_stop(hw, k, reason):
    """Torque off on every servo and say why; returns ``reason``."""
    hw.bus.torque(False)
    hw.emit(f"STOP,{k},{reason}")
    stream_stop(hw, reason)
    return reason


def stream_stop(hw, reason):
    """Tell the host on the link, if there is one, that the loop stopped and why."""
    if hw.link is not None:
        hw.link.send(link.STOP, link.pack_text(reason))


def hold(hw, max_s=None):
    """Idle after the loop: feed the watchdog every HOLD_FEED_US, for ever (max_s [s]:
    for the tests)."""
    clock = hw.clock
    t0 = clock.ticks_us()
    while max_s is None or clock.ticks_diff(clock.ticks_us(), t0) < max_s * 1e6:
        hw.watchdog.feed()
        clock.sleep_us(HOLD_FEED_US)


def main(cfg, hw, hold_s=None):
    """The board's sequence (module docstring); returns why the loop ended."""
    if hw.reset_by_watchdog:  # the loop hung: do not start again, leave the REPL free
        return safe_stop(hw, 0, "watchdog reset")
    app = None
    try:
        app = App(cfg, hw)
        hw.watchdog.start(cfg.WATCHDOG_MS)
        if app.max_raw is None:
            app.calibrate()
        app.start()
        reason = app.run()
        hold(hw, hold_s)
    except BaseException as e:  # Ctrl-C too: the servos must not keep pulling
        safe_stop(hw, app.k if app is not None else 0, f"exception: {e!r}")
        raise
    return reason


def _servo_name(cfg, i):
    return f"servo {i + 1} (ID {cfg.SERVO_IDS[i]})"


def _limit_read(status):
    """Whether ``status`` (or None) is an answer holding the Torque Limit's 2 bytes."""
    return status is not None and len(status.params) == dxl.TORQUE_LIMIT[1]


def _stop_errors(cfg, status):
    """The errors of SERVO_STOP_ERRORS that ``status`` reports, joined by "and" ("": none)."""
    return " and ".join(e for e in status.errors() if e in cfg.SERVO_STOP_ERRORS)


def _read(storage, name):
    try:
        return storage.read_json(name)
    except OSError:
        raise SetupError(f"{name}: missing on the flash (run nlsoft-min deploy)") from None
    except ValueError:
        raise SetupError(f"{name}: not valid JSON") from None


def _maxima(values, w, file):
    """Calibration maxima: w finite numbers > 0, or SetupError naming the file."""
    out = _finite(values if isinstance(values, list) else [], w, file, "max_raw")
    if not all(v > 0.0 for v in out):
        raise SetupError(f"{file}: max_raw must be > 0 for every channel")
    return out


# ------------------------------------------------------------------------ HIL mode
class UploadedPath(ReferencePath):
    """HIL mode's reference path: the host's points (T, 3) [mm] as float64 bytes, so the
    board's references are the host's bit for bit (on a float32 board, rounded once)."""

    def __init__(self, data, N):  # not ReferencePath's: no path.json to parse
        self.points = PackedPoints(data, "d")  # (T*3,) [mm]
        self.name = "uploaded"
        self.n_points = len(data) // 24  # T: 3 float64 a point
        self.steps = self.n_points - 1
        self.rows = [[0.0, 0.0, 0.0] for _ in range(N)]  # (N, 3) buffer of ``window``


class HilDevice:
    """Hardware in the loop (docs/protocol.md): App's controller, fed by the host's twin.

    The host uploads the weights and the reference path (chunks, each ACKed), then START
    (u0, y0, the twin's calibration maxima, N, mode) resets the controller and turns the
    torque on. Each SENSORS frame (sample k, raw counts) newer than the last one used is
    answered at once: l = normalise(raw, max_raw) as in App.run, u = ctl.step(l,
    path.window(k)), COMMAND (u, answering the frame's seq) and TELEMETRY. A SENSORS
    frame that is not newer (a duplicate, or overtaken) is only counted (``stale``).
    With no sensors for HIL_HOLD_TICKS periods the board holds its last command (the
    controller does not run on old sensors; TELEMETRY with FLAG_HOLD once a period);
    after HIL_STOP_S it makes a safe stop (torque off, STOP) and answers SENSORS with
    ERROR_NOT_RUNNING until the host sends START again.
    """

    def __init__(self, cfg, hw):
        self.cfg, self.hw, self.link = cfg, hw, hw.link
        self.period_us = int(1000000 // cfg.RATE_HZ)  # [us]
        self.weights = link.Upload(cfg.HIL_MAX_UPLOAD_BYTES)
        self.reference = link.Upload(cfg.HIL_MAX_UPLOAD_BYTES)
        self.model = None
        self.model_seq = None  # seq of the weights chunk that completed self.model's upload
        self.ctl = None
        self.path = None
        self.max_raw = None  # (w,) the twin's calibration maxima [counts]
        self.l = [0.0] * W_SENSORS  # (w,) normalised sensors of the current sample
        self.running = False
        self.control_seq = None  # seq of the last START or STOP acted on
        self.last_seq = None  # seq of the last SENSORS frame used
        self.last_us = 0  # [us] when it arrived (or START)
        self.hold_us = 0  # [us] when the last FLAG_HOLD telemetry went out
        self.holding = False
        self.k = 0  # sample index of the last step
        self.steps = self.stale = self.holds = self.stops = 0

    def serve(self, max_s=None):
        """Poll the link every HIL_POLL_US and feed the watchdog, for ever (max_s [s]: for
        the tests)."""
        clock = self.hw.clock
        t0 = clock.ticks_us()
        while max_s is None or clock.ticks_diff(clock.ticks_us(), t0) < max_s * 1e6:
            self.poll()
            self.hw.watchdog.feed()
            clock.sleep_us(self.cfg.HIL_POLL_US)

    def poll(self):
        """Act on the frames that arrived: control frames in order, then the newest
        SENSORS frame; with none, check how long the sensors have been missing."""
        newest = None  # (seq, payload)
        for msg_type, seq, payload in self.link.receive():
            if msg_type != link.SENSORS:
                self.control(msg_type, seq, payload)
            elif newest is None or link.seq_newer(seq, newest[0]):
                if newest is not None:  # overtaken by this one
                    self.stale += 1
                newest = (seq, payload)
            else:
                self.stale += 1
        if newest is not None:
            self.sensors(newest[0], newest[1])
        elif self.running:
            self.check_gap()

    def sensors(self, seq, payload):
        if not self.running:
            self.link.send(link.ERROR, link.pack_error(link.ERROR_NOT_RUNNING, seq,
                                                       "not running: send START"))
            return
        if not link.seq_newer(seq, self.last_seq):
            self.stale += 1
            return
        clock = self.hw.clock
        t0 = clock.ticks_us()
        k, raw = link.unpack_sensors(payload)
        l = rig.normalise(raw, self.max_raw, self.l)
        u = self.ctl.step(l, self.path.window(k))  # (m,) [rad]
        self.hw.bus.command(seq, u)
        loop_us = clock.ticks_diff(clock.ticks_us(), t0)
        self.last_seq, self.last_us, self.k = seq, t0, k
        self.holding = False
        self.steps += 1
        self.telemetry(u, loop_us, link.FAULT_FLAGS.get(self.ctl.fault, 0))

    def check_gap(self):
        """Hold after HIL_HOLD_TICKS periods without sensors, stop after HIL_STOP_S."""
        clock = self.hw.clock
        now = clock.ticks_us()
        gap_us = clock.ticks_diff(now, self.last_us)
        if gap_us >= self.cfg.HIL_STOP_S * 1e6:
            self.running = False
            self.stops += 1
            safe_stop(self.hw, self.k, f"link: no sensors for {self.cfg.HIL_STOP_S:g} s")
        elif (gap_us >= self.cfg.HIL_HOLD_TICKS * self.period_us
              and (not self.holding or clock.ticks_diff(now, self.hold_us) >= self.period_us)):
            if not self.holding:
                self.holds += 1
            self.holding = True
            self.hold_us = now
            self.telemetry(self.ctl.u_last, 0, link.FLAG_HOLD)

    def telemetry(self, u, loop_us, flags):
        self.link.send(link.TELEMETRY, link.pack_telemetry(
            self.k, u, self.ctl.y_hat, loop_us, flags, self.link.decoder.rejected_total()))

    def control(self, msg_type, seq, payload):
        """Uploads, START and STOP: ACK what was taken (a repeat too), ERROR the rest."""
        if msg_type == link.WEIGHTS or msg_type == link.REFERENCE:
            upload = self.weights if msg_type == link.WEIGHTS else self.reference
            if not upload.add(seq, payload):
                return self.refuse(link.ERROR_UPLOAD, seq, "chunk out of order or too large")
        elif msg_type == link.START and seq != self.control_seq:
            problem = self.start(payload)
            if problem is not None:
                return self.refuse(link.ERROR_START, seq, problem)
            self.control_seq = seq
        elif msg_type == link.STOP and seq != self.control_seq:
            self.control_seq = seq
            if self.running:
                self.running = False
                safe_stop(self.hw, self.k, "host: STOP")
        elif msg_type != link.START and msg_type != link.STOP:
            return None  # frames the board does not take (COMMAND, TELEMETRY, ...)
        self.link.send(link.ACK, link.pack_ack(seq))
        return None

    def refuse(self, code, seq, text):
        self.link.send(link.ERROR, link.pack_error(code, seq, text))

    def start(self, payload):
        """Reset the controller at (u0, y0) and run; returns None, or what is wrong."""
        if not (self.weights.complete() and self.reference.complete()):
            return "upload the weights and the reference first"
        u0, y0, max_raw, N, mode = link.unpack_start(payload)
        try:
            if self.model_seq != self.weights.last_seq:
                self.model = model_from_dict(json.loads(bytes(self.weights.data).decode()),
                                             "uploaded weights")
                self.model_seq = self.weights.last_seq
            ctl = Controller(self.model, ControllerConfig(N=N, mode=mode))
            ctl.reset(u0, y0)
            self.max_raw = _maxima(list(max_raw), W_SENSORS, "START")
        except (InputError, SetupError, ValueError) as e:
            return str(e)
        self.ctl, self.path = ctl, UploadedPath(self.reference.data, N)
        self.hw.bus.torque(True)
        self.running, self.holding, self.last_seq = True, False, None
        self.last_us = self.hw.clock.ticks_us()
        return None


def hil(cfg, hw, max_s=None):
    """The board's sequence in HIL mode: after a watchdog reset only the torque off (as
    ``main``); else start the watchdog and serve the host (max_s [s]: for the tests).
    Returns the HilDevice."""
    if hw.reset_by_watchdog:
        safe_stop(hw, 0, "watchdog reset")
        return None
    device = HilDevice(cfg, hw)
    hw.watchdog.start(cfg.WATCHDOG_MS)
    try:  # from "ready" on: the host may interrupt us while print() is still returning
        hw.emit("HIL,ready")
        device.serve(max_s)
    except BaseException as e:  # Ctrl-C too: the host's twin must learn that we stopped
        safe_stop(hw, device.k, f"exception: {e!r}")
        raise
    return device


if sys.platform == "esp32" and config.AUTORUN:
    (hil if config.MODE == "hil" else main)(config, rig.board(config))
