"""Simulated ESP32 hardware for the application's tests (tests/test_esp32_app.py).

This file runs on the "board" side: copied next to micropython/main.py and rig.py and
run under CPython and under the real MicroPython interpreter (nlsoft_min.mpvm), so it
uses only what both offer. The fakes share one Recorder, which logs the pin and UART
traffic in order; ``Recorder.dump`` prints it as one JSON line for the test to check.
"""

import json

import config
import rig
from nlsoft import dynamixel as dxl
from nlsoft.model import W_SENSORS

TICKS_PERIOD = 1 << 30  # MicroPython's time.ticks_us wraps at 2**30 on the ESP32 port
TICKS_HALF = TICKS_PERIOD // 2
RETURN_DELAY_US = 500  # [us] an RX-64's Return Delay Time from the factory (e-Manual)
CHAR_US = 174  # [us] one 10-bit character at config.DXL_UART's 57600 bit/s, rounded up
RXBUF_BYTES = 256  # the bus UART's receive buffer: MicroPython's default (rig.board)
FIFO_BYTES = 128  # the ESP32 UART's hardware receive FIFO


class Recorder:
    """events: "pin1", "write", "flush", "sleep:<us>" (bus sleeps only), "pin0" in order;
    packets: every UART write to the bus as a list of byte values; lines: telemetry."""

    def __init__(self):
        self.events = []
        self.packets = []
        self.lines = []
        self.feeds = 0
        self.wdt_timeout_ms = None

    def emit(self, line):
        self.lines.append(line)

    def dump(self, **extra):
        doc = {"events": self.events, "packets": self.packets, "lines": self.lines,
               "feeds": self.feeds, "wdt_timeout_ms": self.wdt_timeout_ms}
        doc.update(extra)
        print(json.dumps(doc))


class FakeClock:
    """Wrap-around microsecond ticks that move only when told: sleep_us and ``advance``."""

    def __init__(self, start_us, recorder=None):
        self.now = start_us % TICKS_PERIOD
        self.recorder = recorder  # logs sleeps while ``log_sleeps`` is set
        self.log_sleeps = False

    def ticks_us(self):
        return self.now

    def ticks_add(self, a, delta):
        return (a + delta) % TICKS_PERIOD

    def ticks_diff(self, a, b):
        return (a - b + TICKS_HALF) % TICKS_PERIOD - TICKS_HALF

    def sleep_us(self, us):
        if self.log_sleeps:
            self.recorder.events.append("sleep:" + str(us))
        self.advance(us)

    def advance(self, us):
        self.now = (self.now + us) % TICKS_PERIOD


class FakePin:
    def __init__(self, recorder):
        self.recorder = recorder

    def value(self, v):
        self.recorder.events.append("pin" + str(v))


class FakeBusUart:
    """The Dynamixel UART and the servos on it: records writes; keeps the last goal
    [ticks] per servo id; the servos answer PINGs and READs of Torque Limit.

    errors: {servo id: [Error byte of its answer 0, 1, ...]}, the last one repeated,
    None for no answer; servos not named answer without error. torque_limit: {servo id:
    Torque Limit, or [Torque Limit in answer 0, 1, ...], the last one repeated}, 1023 if
    not named; None answers without the value (a short status packet). An answer can be
    read RETURN_DELAY_US and its own transmission after the request was written (the
    fake's flush takes no time, as a real one takes the request's). echo: the
    transceiver hears what is sent, so every write can be read back at once. stray:
    servo id whose answer (overload) comes first, before the asked servo's. As the
    ESP32's UART driver, the receive buffer keeps the oldest RXBUF_BYTES and the UART's
    FIFO the next FIFO_BYTES, which move in as reads make room; later bytes are lost.
    """

    def __init__(self, recorder, clock, errors=None, torque_limit=None, echo=False,
                 stray=None):
        self.recorder = recorder
        self.clock = clock
        self.goal = {}
        self.errors = errors or {}
        self.torque_limit = torque_limit or {}
        self.echo = echo
        self.stray = stray
        self.asked = {}  # PINGs and READs received per servo id
        self.rx = b""  # the receive buffer
        self.fifo = b""
        self.answer = None  # (bytes, tick from which they can be read)

    def write(self, data):
        self.recorder.events.append("write")
        self.recorder.packets.append(list(data))
        if self.echo:
            self.arrive(bytes(data))
        if data[4] == dxl.INSTR_SYNC_WRITE and data[5] == rig.ADDR_GOAL_POSITION:
            for j in range(7, len(data) - 1, 3):
                self.goal[data[j]] = data[j + 1] + 256 * data[j + 2]
        if data[4] == dxl.INSTR_PING:
            self.reply(data[2], b"")
        if data[4] == dxl.INSTR_READ and (data[5], data[6]) == dxl.TORQUE_LIMIT:
            limit = self.torque_limit.get(data[2], 1023)
            if isinstance(limit, list):
                limit = limit[min(self.asked.get(data[2], 0), len(limit) - 1)]
            self.reply(data[2], b"" if limit is None else dxl.encode_value(limit, 2))

    def reply(self, servo_id, params):
        n = self.asked.get(servo_id, 0)
        self.asked[servo_id] = n + 1
        errors = self.errors.get(servo_id, [0])
        error = errors[min(n, len(errors) - 1)]
        if error is not None:
            answer = dxl.status_packet(servo_id, error, params)
            ready = self.clock.ticks_add(self.clock.now, RETURN_DELAY_US + CHAR_US * len(answer))
            if self.stray is not None:  # in the same time: the fake's timing is the asked's
                answer = dxl.status_packet(self.stray, 0x20, params) + answer  # overload
            self.answer = (answer, ready)

    def flush(self):
        self.recorder.events.append("flush")

    def any(self):
        if self.answer is not None and self.clock.ticks_diff(self.clock.now,
                                                             self.answer[1]) >= 0:
            self.arrive(self.answer[0])
            self.answer = None
        return len(self.rx)

    def arrive(self, data):
        room = RXBUF_BYTES - len(self.rx)
        self.rx += data[:room]
        self.fifo = (self.fifo + data[room:])[:FIFO_BYTES]

    def read(self, n):
        out, self.rx = self.rx[:n], self.rx[n:]
        fifo, self.fifo = self.fifo, b""
        self.arrive(fifo)
        return out or None


class FakeWatchdog:
    def __init__(self, recorder):
        self.recorder = recorder

    def start(self, timeout_ms):
        self.recorder.wdt_timeout_ms = timeout_ms

    def feed(self):
        self.recorder.feeds += 1


class Feed:
    """Raw values for the fake ADC channels, one row per read of all w channels.

    rows: played in order, the last one repeated; or, without rows, channel i reads
    base[i] + gain[i] * (goal of servo 1 [ticks]), so calibration maxima depend on the
    poses driven. Every read costs work_us of fake time (slow_us[read index] instead, if
    given); from read index ``fail_from`` on, reading raises OSError.
    """

    def __init__(self, clock, uart, rows=None, base=None, gain=None, work_us=0, slow_us=None,
                 fail_from=None):
        self.clock, self.uart = clock, uart
        self.rows, self.base, self.gain = rows, base, gain
        self.work_us = work_us
        self.slow_us = slow_us or {}
        self.fail_from = fail_from
        self.reads = 0

    def value(self, i):
        if i == 0:
            self.clock.advance(self.slow_us.get(self.reads, self.work_us))
            self.reads += 1
        r = self.reads - 1
        if self.fail_from is not None and r >= self.fail_from:
            raise OSError(116)  # ETIMEDOUT, as the ESP32's ADC2 while Wi-Fi is on
        if self.rows is not None:
            return self.rows[min(r, len(self.rows) - 1)][i]
        return self.base[i] + self.gain[i] * self.uart.goal.get(config.SERVO_IDS[0], 0)


class FakeAdc:
    def __init__(self, feed, i):
        self.feed, self.i = feed, i

    def read_u16(self):
        return self.feed.value(self.i)


class FakeSensorUart:
    """The sensor board's UART: chunk r of ``chunks`` (bytes) arrives before read r; after
    the last chunk nothing more comes."""

    def __init__(self, chunks):
        self.chunks = chunks
        self.reads = 0
        self.pending = b""

    def any(self):
        if self.reads < len(self.chunks):
            self.pending += self.chunks[self.reads]
        self.reads += 1
        return len(self.pending)

    def read(self, n):
        out, self.pending = self.pending[:n], self.pending[n:]
        return out or None


def settings(**overrides):
    """config with ``overrides`` applied (module attributes), returned."""
    for key, value in overrides.items():
        setattr(config, key, value)
    return config


def hardware(recorder, clock, sensors, reset_by_watchdog=False, **servos):
    """rig.Hardware on the fakes: the bus is a FakeBusUart(recorder, clock, **servos)
    (returned too)."""
    uart = FakeBusUart(recorder, clock, **servos)
    bus = rig.DynamixelBus(uart, FakePin(recorder), config.SERVO_IDS,
                           config.DXL_UART["baudrate"], clock)
    return rig.Hardware(sensors, bus, clock, FakeWatchdog(recorder), rig.Storage(""),
                        recorder.emit, reset_by_watchdog), uart


def adc_hardware(recorder, clock, servos=None, **feed):
    """Hardware whose sensors are 11 FakeAdc channels on one Feed(**feed); servos: the
    FakeBusUart's keyword arguments."""
    hw, uart = hardware(recorder, clock, None, **(servos or {}))
    source = Feed(clock, uart, **feed)
    hw.sensors = rig.AdcSensors([FakeAdc(source, i) for i in range(W_SENSORS)])
    return hw, source
