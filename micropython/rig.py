"""The rig's hardware for the ESP32 application (main.py): light-lace sensors, the
Dynamixel bus, the clock, the watchdog and the flash.

Each class takes the hardware objects it drives (ADC channels, a UART, a pin) or imports
``machine`` only when it is built on the board (``board``), so the whole application runs
in the tests on simulated pins, UARTs and clocks, under CPython and under MicroPython
(tests/test_esp32_app.py).

The Dynamixel packets come from ``nlsoft.dynamixel`` (Protocol 1.0, ROBOTIS e-Manual;
docs/protocol.md): SYNC_WRITE to the broadcast ID for every command. A broadcast gets no
status packet back (same page), so the application READs one servo's Torque Limit at a
time (``DynamixelBus.read``): the answer's Error byte says whether the servo is
overloaded or overheating, and a limit of 0 that an alarm shutdown cut its torque. RX-64
control table (e-Manual, "RX-64"): Torque Enable at 24 (1 byte, 1 on, 0 off), Goal
Position at 30 (2 bytes, little endian, 0 .. 1023 over 300 deg, 300/1024 deg a tick, 512
= the centre, 150 deg), Moving Speed at 32 (2 bytes, about 0.111 rpm a tick, 0 = the
motor's full speed without speed control).
"""

import math

from nlsoft import dynamixel as dxl

ADDR_TORQUE_ENABLE = dxl.TORQUE_ENABLE[0]  # RX-64 control table, 1 byte
ADDR_GOAL_POSITION = dxl.GOAL_POSITION[0]  # RX-64 control table, 2 bytes
ADDR_MOVING_SPEED = dxl.MOVING_SPEED[0]  # RX-64 control table, 2 bytes
UART_BITS_PER_BYTE = 10  # 8 data bits, 1 start, 1 stop, no parity (RX-64 "Protocol Type")
# [bytes] the sensor board's receive buffer (our choice): 0.48 s of lines of 11 x 6
# characters at 120 Hz before SerialSensors counts it as full, so a stock-firmware step
# (0.18 s with chain) still finds the newest line
SENSOR_RXBUF_BYTES = 4096
# Reads that empty the bus UART after a packet: its receive buffer (256 bytes, the
# MicroPython default), then what the driver moves in from the UART's 128-byte FIFO, with
# margin
DRAIN_READS = 4


class ServoMap:
    """Command u [rad] -> RX-64 goal position [ticks], per servo i:

        ticks_i = clip(round(zero_ticks_i + sign_i u_i TICKS_PER_RAD), lo_i, hi_i)

    zero_ticks (m,) goal at u = 0 [ticks]; sign (m,) +1 or -1; tick_limits (m,) (lo, hi)
    [ticks] (``dynamixel.u_to_ticks``). Rounding is half up, the same in CPython and
    MicroPython; a non-finite u raises ValueError.
    """

    def __init__(self, zero_ticks, sign, tick_limits):
        for lo, hi in tick_limits:
            if not 0 <= lo < hi <= dxl.TICKS_MAX:
                raise ValueError(f"tick limits ({lo}, {hi}) outside 0 .. {dxl.TICKS_MAX}")
        self.zero_ticks = tuple(zero_ticks)
        self.sign = tuple(sign)
        self.tick_limits = tuple(tuple(lim) for lim in tick_limits)

    def ticks(self, u_rad):
        """Goal positions [ticks] (list of m ints) for the command u_rad (m,) [rad]."""
        out = []
        for i in range(len(self.zero_ticks)):
            lo, hi = self.tick_limits[i]
            out.append(dxl.u_to_ticks(float(u_rad[i]), self.zero_ticks[i], self.sign[i], lo, hi))
        return out


class DynamixelBus:
    """Servos on a half-duplex Dynamixel bus: SYNC_WRITE packets through ``uart``, and
    READ packets answered on it.

    dir_pin high while transmitting (e-Manual "Communication Circuit": DIRECTION485 high
    sends TxD to D+/D-), then, once ``uart.flush()`` returns (all bytes handed to the
    line) and one more character time for the last stop bit, low again.
    """

    def __init__(self, uart, dir_pin, servo_ids, baudrate, clock):
        self.uart = uart
        self.dir_pin = dir_pin
        self.servo_ids = tuple(servo_ids)
        self.char_us = (UART_BITS_PER_BYTE * 1000000 + baudrate - 1) // baudrate  # [us]
        self.clock = clock
        self.packets = 0  # packets sent

    def send(self, packet):
        """Write ``packet``, then drop what the UART heard meanwhile: a transceiver that
        echoes would otherwise fill the receive buffer with every period's packet, and
        the ESP32's UART driver keeps the oldest bytes and holds back the rest, so a
        READ's echo could arrive after its drop and read as an answer."""
        self.dir_pin.value(1)
        self.uart.write(packet)
        self.uart.flush()
        self.clock.sleep_us(self.char_us)
        self.dir_pin.value(0)
        self.packets += 1
        for _ in range(DRAIN_READS):
            n = self.uart.any()
            if not n:
                break
            self.uart.read(n)

    def read(self, servo_id, register, timeout_us):
        """READ ``register`` (address, size) of servo ``servo_id``: its status packet
        (dxl.Status: the Error byte holds the servo's alarms, the parameters the value,
        Status.value()), or None (``ask``)."""
        return self.ask(servo_id, dxl.read_register(servo_id, register), timeout_us)

    def ask(self, servo_id, packet, timeout_us):
        """Send ``packet`` and wait for the status packet of servo ``servo_id``: None
        when no valid one came within timeout_us of the request's end. What the UART
        holds when the request has left (a late answer to an earlier one, or the request
        itself from a transceiver that echoes) is dropped by ``send``: the servo answers
        only after its Return Delay Time (e-Manual, address 5; 0.5 ms from the factory)."""
        self.send(packet)
        decoder = dxl.StreamDecoder()
        clock = self.clock
        t0 = clock.ticks_us()
        while clock.ticks_diff(clock.ticks_us(), t0) < timeout_us:  # noise cannot hold it
            n = self.uart.any()
            if n:
                for status in decoder.feed(self.uart.read(n) or b""):
                    if status.servo_id == servo_id:
                        return status
            else:
                clock.sleep_us(self.char_us)
        return None

    def goal(self, ticks):
        """Goal Position (address 30) of every servo, ticks (m,) [ticks], in one packet."""
        self.send(dxl.sync_write_register(dxl.GOAL_POSITION, self.servo_ids, ticks))

    def torque(self, on):
        """Torque Enable (address 24) of every servo: 1 on, 0 off."""
        self.send(dxl.sync_write_register(dxl.TORQUE_ENABLE, self.servo_ids,
                                          [1 if on else 0] * len(self.servo_ids)))

    def moving_speed(self, speed):
        """Moving Speed (address 32) of every servo [0.111 rpm]; 0 = no speed control."""
        self.send(dxl.sync_write_register(dxl.MOVING_SPEED, self.servo_ids,
                                          [speed] * len(self.servo_ids)))


# ------------------------------------------------------------------------ sensors
def normalise(raw, max_raw, out):
    """l_i = raw_i / max_raw_i clipped to [0, 1], written into ``out`` (w,) and returned.

    The authors' normalisation (docs/facts.md): each channel over its calibration maximum. A
    non-finite raw value becomes NaN, which the controller rejects as a sensor fault.
    """
    for i in range(len(out)):
        v = raw[i] / max_raw[i]
        if not math.isfinite(v):
            v = math.nan
        elif v < 0.0:
            v = 0.0
        elif v > 1.0:
            v = 1.0
        out[i] = v
    return out


class AdcSensors:
    """The w light-lace channels on ESP32 ADC pins: ``read()`` -> w raw values
    [read_u16 counts, 0 .. 65535: the 12-bit sample scaled to 16 bits], or None when a
    channel cannot be read (the ESP32's ADC2 raises OSError while Wi-Fi is on)."""

    def __init__(self, adcs):
        self.adcs = list(adcs)
        self.raw = [0] * len(self.adcs)

    def read(self):
        try:
            for i, adc in enumerate(self.adcs):
                self.raw[i] = adc.read_u16()
        except OSError:
            return None
        return self.raw


class SerialSensors:
    """The w channels from a separate sensor board, as on the original rig: one ASCII line
    per sample, w decimal numbers separated by commas, ending in "\\n" (a "\\r" before it
    is ignored), e.g. ``812,1033,977,...`` (any raw unit; calibration divides it out).

    ``read()`` drains the UART and returns the newest complete line's w values. With no
    new line it returns the previous ones for up to ``max_stale_reads`` reads in a row
    (the sensor board's clock is not locked to ours), then None: the stream is gone. A
    malformed newest line (not w numbers) also gives None. Bytes without a newline
    beyond ``max_line_bytes`` are dropped, and the rest of that line with them.

    After a slow step the UART's receive buffer (``rxbuf_bytes``) may have filled: the
    ESP32's UART driver then keeps the oldest bytes and loses what follows, so those lines
    are old, and the next bytes may join a cut line to another. A read that finds it
    within ``max_line_bytes`` of full drops it all, and the first line after (counted in
    ``overflows``), and returns None: the values before it are as old.
    """

    def __init__(self, uart, w, max_stale_reads, max_line_bytes=256, rxbuf_bytes=None):
        self.uart = uart
        self.w = w
        self.max_stale_reads = max_stale_reads
        self.max_line_bytes = max_line_bytes
        self.full_bytes = None if rxbuf_bytes is None else rxbuf_bytes - max_line_bytes
        self.buf = b""
        self.values = None  # the newest line's values, or None
        self.stale = 0  # reads since the newest line arrived
        self.resync = False  # the next line may be cut: drop it
        self.overflows = 0  # reads that found the receive buffer (nearly) full

    def read(self):
        n = self.uart.any()
        if n and self.full_bytes is not None and n >= self.full_bytes:
            self.uart.read(n)
            self.buf = b""
            self.resync = True
            self.values = None  # the last values are a buffer old
            self.overflows += 1
        elif n:
            chunk = self.uart.read(n)
            if chunk:
                self.buf += chunk
        newest = None
        while True:
            end = self.buf.find(b"\n")
            if end < 0:
                break
            if not self.resync:
                newest = self.buf[:end]
            self.resync = False
            self.buf = self.buf[end + 1:]
        if len(self.buf) > self.max_line_bytes:  # no line: its tail ends the next one
            self.buf = b""
            self.resync = True
        if newest is not None:
            self.values = self._parse(newest)
            self.stale = 0
        else:
            self.stale += 1
            if self.stale > self.max_stale_reads:
                self.values = None
        return self.values

    def _parse(self, line):
        try:  # a corrupted byte may not be UTF-8 (UnicodeError is a ValueError)
            fields = line.decode().strip().split(",")
            if len(fields) != self.w:
                return None
            return [float(f) for f in fields]
        except ValueError:
            return None


# ------------------------------------------------------------------------ board services
class Clock:
    """time.ticks_us / ticks_diff / ticks_add / sleep_us: wrap-around microsecond ticks."""

    def __init__(self):
        import time

        self.time = time

    def ticks_us(self):
        return self.time.ticks_us()

    def ticks_diff(self, a, b):
        return self.time.ticks_diff(a, b)

    def ticks_add(self, a, delta):
        return self.time.ticks_add(a, delta)

    def sleep_us(self, us):
        self.time.sleep_us(us)


class Watchdog:
    """machine.WDT once ``start``ed, when the firmware has one; ``feed`` before it expires.

    On the ESP32 it cannot be stopped again (docs/esp32.md, "Stopping")."""

    def __init__(self):
        self.wdt = None

    def start(self, timeout_ms):
        try:
            import machine
        except ImportError:  # CPython (the simulated HIL device): no watchdog
            return
        if hasattr(machine, "WDT"):
            self.wdt = machine.WDT(timeout=timeout_ms)

    def feed(self):
        if self.wdt is not None:
            self.wdt.feed()


class Storage:
    """Files on the flash, relative to ``root`` (the board's current folder: "")."""

    def __init__(self, root=""):
        self.root = root

    def path(self, name):
        return self.root + "/" + name if self.root else name

    def exists(self, name):
        import os

        try:
            os.stat(self.path(name))
            return True
        except OSError:
            return False

    def read_json(self, name):
        import json

        with open(self.path(name)) as f:
            return json.load(f)

    def read_bytes(self, name):
        """The file into one buffer of its size: f.read() grows its buffer as it goes,
        holding up to two copies at once (a path.f32 of 57.6 kB on a ~100 kB heap)."""
        import os

        path = self.path(name)
        with open(path, "rb") as f:
            data = bytearray(os.stat(path)[6])
            n = f.readinto(data)
            return data if n == len(data) else data[:n]

    def write_json(self, name, doc):
        """Write through a temporary file, so a reset mid-write keeps the old file."""
        import json
        import os

        tmp = self.path(name + ".tmp")
        with open(tmp, "w") as f:
            json.dump(doc, f)
        try:
            os.rename(tmp, self.path(name))
        except OSError:  # file systems whose rename does not replace (FAT)
            os.remove(self.path(name))
            os.rename(tmp, self.path(name))


class UartTelemetry:
    """Telemetry lines to a UART instead of print(): ``emit(line)`` writes line + "\\n"."""

    def __init__(self, uart):
        self.uart = uart

    def __call__(self, line):
        self.uart.write(line + "\n")


class Hardware:
    """What main.App drives: sensors (``read()``), bus (DynamixelBus), clock (Clock),
    watchdog (Watchdog), storage (Storage), emit (callable taking a telemetry line),
    reset_by_watchdog (bool: this boot follows a watchdog reset) and link (nlsoft.link.Link
    to the host, or None). In HIL mode (main.HilDevice) sensors is None and bus a
    LinkServos: the host's twin stands in for the rig."""

    def __init__(self, sensors, bus, clock, watchdog, storage, emit, reset_by_watchdog=False,
                 link=None):
        self.sensors = sensors
        self.bus = bus
        self.clock = clock
        self.watchdog = watchdog
        self.storage = storage
        self.emit = emit
        self.reset_by_watchdog = reset_by_watchdog
        self.link = link


# ------------------------------------------------------------------------ the host link
class LinkServos:
    """The command sink of HIL mode: the host's twin stands in for the servos, so each
    command goes to it as a COMMAND frame and the torque as a TORQUE frame
    (docs/protocol.md, "Link protocol")."""

    def __init__(self, host_link):
        from nlsoft import link  # here, as in board(): rig.py loads without the package

        self.link = host_link
        self.protocol = link

    def command(self, answers, u_rad):
        """u (m,) [rad], answering the SENSORS frame of seq ``answers``."""
        self.link.send(self.protocol.COMMAND, self.protocol.pack_command(answers, u_rad))

    def torque(self, on):
        self.link.send(self.protocol.TORQUE, self.protocol.pack_torque(on))


class SerialPortUart:
    """machine.UART's any / read / write on a pyserial port opened with timeout=0: the
    board's end of the link when this code runs under CPython (the simulated device of
    ``nlsoft-min hil --simulate-device``)."""

    def __init__(self, port):
        self.port = port

    def any(self):
        return self.port.in_waiting

    def read(self, n):
        return self.port.read(n)

    def write(self, data):
        return self.port.write(data)


class HostClock:
    """Clock's methods on CPython, which has no time.ticks_us: the monotonic clock of
    ``time_module`` in microseconds, which does not wrap."""

    def __init__(self, time_module):
        self.time = time_module

    def ticks_us(self):
        return self.time.monotonic_ns() // 1000

    def ticks_diff(self, a, b):
        return a - b

    def ticks_add(self, a, delta):
        return a + delta

    def sleep_us(self, us):
        self.time.sleep(us / 1e6)


def host_hardware(cfg, port_name):
    """HIL hardware for this code under CPython: the link on the serial port
    ``port_name`` (pyserial), a monotonic clock, no watchdog, telemetry lines on stdout."""
    import time

    import serial
    from nlsoft import link

    port = serial.Serial(port_name, cfg.LINK_UART["baudrate"], timeout=0)
    host_link = link.Link(SerialPortUart(port))
    return Hardware(None, LinkServos(host_link), HostClock(time), Watchdog(), Storage(""),
                    print, link=host_link)


def _uart(machine, settings, **extra):
    return machine.UART(settings["id"], baudrate=settings["baudrate"], tx=settings["tx"],
                        rx=settings["rx"], **extra)


def check_uarts(cfg):
    """ValueError naming two UART settings of config.py that the chosen MODE, SENSOR_SOURCE
    and LINK_STREAM would open on the same UART id or GPIO pin (one would silently take
    the other's pins)."""
    used = []
    if cfg.TELEMETRY_UART is not None:
        used.append(("TELEMETRY_UART", cfg.TELEMETRY_UART))
    if cfg.MODE == "hil" or cfg.LINK_STREAM:
        used.append(("LINK_UART", cfg.LINK_UART))
    if cfg.MODE != "hil":
        if cfg.SENSOR_SOURCE == "serial":
            used.append(("SENSOR_UART", cfg.SENSOR_UART))
        used.append(("DXL_UART", cfg.DXL_UART))
    for i, (b, ub) in enumerate(used):
        for a, ua in used[:i]:
            if ua["id"] == ub["id"]:
                raise ValueError(f"{b} and {a}: both on UART {ub['id']}")
            for pin in (ub["tx"], ub["rx"]):
                if pin in (ua["tx"], ua["rx"]):
                    raise ValueError(f"{b} and {a}: both on GPIO {pin}")


def board(cfg):
    """The real hardware on an ESP32, from the settings module ``cfg`` (config.py). MODE
    "hil": the link on LINK_UART, no sensors, LinkServos as the bus; MODE "run": the
    sensors and the Dynamixel bus, and the link too when LINK_STREAM is set."""
    import machine
    from nlsoft import link
    from nlsoft.model import W_SENSORS

    check_uarts(cfg)
    clock = Clock()
    emit = print if cfg.TELEMETRY_UART is None else UartTelemetry(
        _uart(machine, cfg.TELEMETRY_UART))
    reset = machine.reset_cause() == machine.WDT_RESET
    host_link = None
    if cfg.MODE == "hil" or cfg.LINK_STREAM:
        host_link = link.Link(_uart(machine, cfg.LINK_UART, timeout=0, rxbuf=1024))
    if cfg.MODE == "hil":
        return Hardware(None, LinkServos(host_link), clock, Watchdog(), Storage(""), emit, reset,
                        host_link)
    if cfg.SENSOR_SOURCE == "adc":
        if len(cfg.ADC_PINS) != W_SENSORS:
            raise ValueError(f"ADC_PINS: {len(cfg.ADC_PINS)} pins, the model reads {W_SENSORS}")
        adcs = []
        for pin in cfg.ADC_PINS:
            adc = machine.ADC(machine.Pin(pin))
            adc.atten(getattr(machine.ADC, cfg.ADC_ATTEN))
            adcs.append(adc)
        sensors = AdcSensors(adcs)
    elif cfg.SENSOR_SOURCE == "serial":
        sensors = SerialSensors(_uart(machine, cfg.SENSOR_UART, timeout=0,
                                      rxbuf=SENSOR_RXBUF_BYTES),
                                W_SENSORS, cfg.SENSOR_MAX_STALE_READS,
                                rxbuf_bytes=SENSOR_RXBUF_BYTES)
    else:
        raise ValueError(f"SENSOR_SOURCE {cfg.SENSOR_SOURCE!r}: choose 'adc' or 'serial'")
    bus = DynamixelBus(_uart(machine, cfg.DXL_UART, timeout=0),
                       machine.Pin(cfg.DXL_DIR_PIN, machine.Pin.OUT, value=0),
                       cfg.SERVO_IDS, cfg.DXL_UART["baudrate"], clock)
    return Hardware(sensors, bus, clock, Watchdog(), Storage(""), emit, reset, host_link)
