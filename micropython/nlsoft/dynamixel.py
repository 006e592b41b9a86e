"""Dynamixel Protocol 1.0 packets and the RX-64 registers (ROBOTIS e-Manual, "Protocol 1.0"
and "RX-64"): instruction packets out, status packets in, and the tick conversions.

Mirrors nlsoft_min/dynamixel.py line for line (the MicroPython port); it needs no
difference, so it has no ``# MP:`` line. docs/protocol.md has the tables.
"""

import math

HEADER = b"\xff\xff"  # every packet starts with it (e-Manual, Instruction/Status Packet)
BROADCAST_ID = 0xFE  # every servo executes the packet, none answers (e-Manual, Packet ID)
MAX_SERVO_ID = 0xFD  # servo IDs 0 .. 253 (e-Manual, Packet ID)
MAX_PARAMS = 253  # LEN = N + 2 is one byte
INSTR_PING = 0x01  # instructions (e-Manual, Instruction table)
INSTR_READ = 0x02
INSTR_WRITE = 0x03
INSTR_SYNC_WRITE = 0x83
# Names of bits 0 .. 6 of a status packet's Error byte; bit 7 is always 0 (e-Manual,
# Status Packet, Error).
ERROR_BITS = ("input voltage", "angle limit", "overheating", "range", "checksum",
              "overload", "instruction")
ERROR_MASK = 0x7F

# RX-64 control table (e-Manual, "RX-64", Control Table): (address, size [bytes]).
MODEL_NUMBER = (0, 2)  # read only: RX64_MODEL_NUMBER
TORQUE_ENABLE = (24, 1)  # 0 off, 1 on
GOAL_POSITION = (30, 2)  # [ticks] 0 .. 1023
MOVING_SPEED = (32, 2)  # [0.111 rpm] 0 .. 1023; 0 = the motor's full speed, no speed control
TORQUE_LIMIT = (34, 2)  # 0 .. 1023; Max Torque at power-on, 0 after an alarm shutdown
PRESENT_POSITION = (36, 2)  # [ticks] 0 .. 1023, read only
RX64_MODEL_NUMBER = 64  # Model Number's value on an RX-64

TICKS_MAX = 1023  # [ticks] Goal/Present Position 0 .. 1023 (e-Manual, RX-64)
RANGE_DEG = 300.0  # [deg] the angle 0 .. 1023 ticks span (e-Manual, RX-64: 0 .. 300 deg)
CENTRE_TICKS = 512  # [ticks] the centre, 150 deg (e-Manual, RX-64, Goal Position figure)
# The resolution is 300 deg / 1024 ticks (0.293 deg, the e-Manual's "0.29 deg"), so the
# centre 512 is 150 deg exactly.
TICKS_PER_DEG = (TICKS_MAX + 1) / RANGE_DEG  # 3.413 [ticks/deg]
TICKS_PER_RAD = (TICKS_MAX + 1) / math.radians(RANGE_DEG)  # 195.6 [ticks/rad]


# ------------------------------------------------------------------------ packets out
def checksum(body):
    """~(ID + LEN + INSTR or ERROR + P1 + ... + PN) & 0xFF of ``body`` = the packet without
    its header and checksum byte (e-Manual, Instruction Checksum, Status Checksum)."""
    return ~sum(body) & 0xFF


def packet(servo_id, code, params):
    """0xFF 0xFF ID LEN code P1 .. PN CHKSUM (bytes), LEN = N + 2: an instruction packet
    when ``code`` is an instruction, a status packet when it is an Error byte. ``params``
    are N bytes (bytes or ints 0 .. 255); ValueError for an ID above 254 or N > 253."""
    if not 0 <= servo_id <= BROADCAST_ID:
        raise ValueError(f"servo ID {servo_id} outside 0 .. {BROADCAST_ID}")
    if len(params) > MAX_PARAMS:
        raise ValueError(f"{len(params)} parameters, at most {MAX_PARAMS} fit in LEN")
    body = bytes([servo_id, len(params) + 2, code]) + bytes(params)
    return HEADER + body + bytes([checksum(body)])


def check_servo_id(servo_id):
    """ValueError unless 0 <= servo_id <= 253: one servo, which will answer."""
    if not 0 <= servo_id <= MAX_SERVO_ID:
        raise ValueError(f"servo ID {servo_id} outside 0 .. {MAX_SERVO_ID}"
                         " (a broadcast is never answered)")


def ping_packet(servo_id):
    """PING (e-Manual, Ping): no parameters; the servo answers with an empty status packet
    whatever its Status Return Level."""
    check_servo_id(servo_id)
    return packet(servo_id, INSTR_PING, b"")


def read_packet(servo_id, address, n_bytes):
    """READ (e-Manual, Read): P1 = start address, P2 = n_bytes; the status packet carries
    the n_bytes bytes from ``address`` on."""
    check_servo_id(servo_id)
    return packet(servo_id, INSTR_READ, [address, n_bytes])


def write_packet(servo_id, address, data):
    """WRITE (e-Manual, Write): P1 = start address, then the bytes ``data`` (low byte
    first). servo_id = BROADCAST_ID writes to every servo, and none answers."""
    return packet(servo_id, INSTR_WRITE, bytes([address]) + bytes(data))


def sync_write_packet(address, n_bytes, items):
    """SYNC_WRITE (e-Manual, Sync Write), to BROADCAST_ID, never answered: P1 = start
    address, P2 = L = n_bytes, then per servo its ID and its L data bytes; LEN =
    (L + 1) * len(items) + 4. ``items`` = [(servo_id, data), ...], each data L bytes."""
    if not items:
        raise ValueError("SYNC_WRITE to no servo")
    params = bytes([address, n_bytes])
    for servo_id, data in items:
        check_servo_id(servo_id)
        if len(data) != n_bytes:
            raise ValueError(f"servo {servo_id}: {len(data)} data bytes, expected {n_bytes}")
        params += bytes([servo_id]) + bytes(data)
    return packet(BROADCAST_ID, INSTR_SYNC_WRITE, params)


def status_packet(servo_id, error, params=b""):
    """A servo's answer (e-Manual, Status Packet): its ID, the Error byte (bits
    ERROR_BITS) and the parameters (READ: the bytes read). For simulated servos."""
    check_servo_id(servo_id)
    if not 0 <= error <= ERROR_MASK:
        raise ValueError(f"error byte {error:#04x}: bit 7 is always 0")
    return packet(servo_id, error, params)


# ------------------------------------------------------------------------ control table
def encode_value(value, n_bytes):
    """A control-table value as n_bytes bytes, low byte first; ValueError outside
    0 .. 2^(8 n_bytes) - 1."""
    if not 0 <= value < 1 << (8 * n_bytes):
        raise ValueError(f"value {value} does not fit in {n_bytes} byte(s)")
    return value.to_bytes(n_bytes, "little")


def decode_value(data):
    """The control-table value of the bytes ``data``, low byte first."""
    return int.from_bytes(bytes(data), "little")


def write_register(servo_id, register, value):
    """WRITE ``value`` to ``register`` = (address, size), e.g. GOAL_POSITION."""
    address, size = register
    return write_packet(servo_id, address, encode_value(value, size))


def read_register(servo_id, register):
    """READ the ``register`` = (address, size) of one servo."""
    address, size = register
    return read_packet(servo_id, address, size)


def sync_write_register(register, servo_ids, values):
    """SYNC_WRITE values[i] to ``register`` = (address, size) of servo servo_ids[i]."""
    if len(servo_ids) != len(values):
        raise ValueError(f"{len(servo_ids)} servo IDs but {len(values)} values")
    address, size = register
    return sync_write_packet(address, size, [(servo_ids[i], encode_value(values[i], size))
                                             for i in range(len(values))])


# ------------------------------------------------------------------------ packets in
class ChecksumError(ValueError):
    """A packet whose checksum byte does not match its contents."""


class Status:
    """A status packet: servo_id, error (the Error byte), params (bytes)."""

    def __init__(self, servo_id, error, params):
        self.servo_id = servo_id
        self.error = error
        self.params = params

    def errors(self):
        """The names of the Error byte's set bits, bit 0 first ([] = no error)."""
        return error_names(self.error)

    def value(self):
        """The parameters as one control-table value (the answer to a READ)."""
        return decode_value(self.params)


class Instruction:
    """An instruction packet: servo_id, instr (the instruction), params (bytes)."""

    def __init__(self, servo_id, instr, params):
        self.servo_id = servo_id
        self.instr = instr
        self.params = params


def error_names(error):
    """The names (ERROR_BITS) of the set bits of a status packet's Error byte, bit 0
    first; ValueError if bit 7, always 0, is set (e-Manual, Status Packet, Error)."""
    if not 0 <= error <= ERROR_MASK:
        raise ValueError(f"error byte {error:#04x}: bit 7 is always 0")
    return [ERROR_BITS[bit] for bit in range(len(ERROR_BITS)) if error >> bit & 1]


def split_packet(data):
    """(ID, INSTR or ERROR, params) of one whole packet ``data``: ValueError if the header,
    the ID (255 is none) or LEN do not fit it, ChecksumError if the checksum does not."""
    data = bytes(data)
    if len(data) < 6 or data[:2] != HEADER:
        raise ValueError(f"{data.hex()}: no 0xFF 0xFF header or shorter than 6 bytes")
    if data[2] > BROADCAST_ID:
        raise ValueError(f"{data.hex()}: ID {data[2]} outside 0 .. {BROADCAST_ID}")
    if data[3] != len(data) - 4:
        raise ValueError(f"{data.hex()}: LEN {data[3]}, but {len(data) - 4} bytes follow it")
    if checksum(data[2:-1]) != data[-1]:
        raise ChecksumError(f"{data.hex()}: checksum {data[-1]:#04x},"
                            f" expected {checksum(data[2:-1]):#04x}")
    return data[2], data[4], data[5:-1]


def parse_status(data):
    """The Status of one whole status packet ``data``; ValueError (ChecksumError for the
    checksum) unless it is one: a servo ID 0 .. 253 and bit 7 of the Error byte 0."""
    servo_id, error, params = split_packet(data)
    if servo_id > MAX_SERVO_ID:
        raise ValueError(f"{bytes(data).hex()}: a status packet from the broadcast ID")
    if error > ERROR_MASK:
        raise ValueError(f"{bytes(data).hex()}: error byte {error:#04x} has bit 7 set")
    return Status(servo_id, error, params)


def parse_instruction(data):
    """The Instruction of one whole instruction packet ``data`` (what a servo receives);
    ValueError (ChecksumError for the checksum) unless it is one."""
    servo_id, instr, params = split_packet(data)
    return Instruction(servo_id, instr, params)


def sync_write_items(params):
    """(address, L, [(servo_id, data), ...]) of a SYNC_WRITE's parameters, the inverse of
    sync_write_packet; ValueError if they are not whole (ID, L bytes) groups."""
    if len(params) < 2 or (len(params) - 2) % (params[1] + 1):
        raise ValueError(f"{bytes(params).hex()}: not SYNC_WRITE parameters")
    address, n_bytes = params[0], params[1]
    items = []
    for start in range(2, len(params), n_bytes + 1):
        items.append((params[start], bytes(params[start + 1:start + 1 + n_bytes])))
    return address, n_bytes, items


class StreamDecoder:
    """Whole packets out of a byte stream that arrives in pieces, with garbage between.

    ``feed(chunk)`` adds the bytes and returns the packets they complete, each as
    ``parse`` makes it: parse_status (default) for a controller, parse_instruction for a
    servo. The decoder looks for 0xFF 0xFF followed by an ID other than 255 and a LEN of
    at least 2, waits for the LEN + 4 bytes of that frame, and parses them. A frame that
    fails is dropped by one byte only, so a packet that starts inside it is still found
    (the resync of ROBOTIS' SDK, protocol1_packet_handler.rxPacket). Counters:
    bad_checksums (frames whose checksum failed), invalid (frames with a good checksum
    that ``parse`` rejects), skipped_bytes (bytes in no returned packet). Every byte fed
    is in a returned packet, in skipped_bytes, or still in ``buf`` awaiting the rest. Like
    the SDK, it holds back what follows a false header until the LEN + 4 bytes that header
    claims (at most 259) have arrived: after a reply's timeout, start a new decoder.
    """

    def __init__(self, parse=parse_status):
        self.parse = parse
        self.buf = b""
        self.bad_checksums = 0
        self.invalid = 0
        self.skipped_bytes = 0

    def feed(self, chunk):
        self.buf += bytes(chunk)
        out = []
        while True:
            start = self.buf.find(HEADER)
            if start < 0:  # keep a last 0xFF: the first byte of a header, perhaps
                self.skip(len(self.buf) - (1 if self.buf[-1:] == HEADER[:1] else 0))
                return out
            self.skip(start)
            if len(self.buf) < 4:
                return out
            if self.buf[2] == 0xFF or self.buf[3] < 2:  # no ID; LEN counts INSTR and CHKSUM
                self.skip(1)
                continue
            end = self.buf[3] + 4
            if len(self.buf) < end:
                return out
            try:
                out.append(self.parse(self.buf[:end]))
            except ChecksumError:
                self.bad_checksums += 1
                self.skip(1)
                continue
            except ValueError:
                self.invalid += 1
                self.skip(1)
                continue
            self.buf = self.buf[end:]

    def skip(self, n_bytes):
        """Drop the first n_bytes of the buffer, counting them in skipped_bytes."""
        self.skipped_bytes += n_bytes
        self.buf = self.buf[n_bytes:]


# ------------------------------------------------------------------------ angles and ticks
def round_half_up(x):
    """floor(x + 0.5), the same in CPython and MicroPython (CPython's round() rounds half
    to even); ValueError if x is NaN or infinite."""
    if not math.isfinite(x):
        raise ValueError(f"{x} is not a finite number")
    return math.floor(x + 0.5)


def clip_ticks(ticks, lo=0, hi=TICKS_MAX):
    """ticks clipped to lo .. hi [ticks]; ValueError unless 0 <= lo <= hi <= TICKS_MAX."""
    if not 0 <= lo <= hi <= TICKS_MAX:
        raise ValueError(f"tick limits ({lo}, {hi}) outside 0 .. {TICKS_MAX}")
    return lo if ticks < lo else hi if ticks > hi else ticks


def deg_to_ticks(angle_deg, lo=0, hi=TICKS_MAX):
    """Position [ticks] of the angle angle_deg [deg] on the servo's 0 .. 300 deg scale:
    round(angle_deg * TICKS_PER_DEG), rounded half up, clipped to lo .. hi."""
    return clip_ticks(round_half_up(angle_deg * TICKS_PER_DEG), lo, hi)


def ticks_to_deg(ticks):
    """Angle [deg] on the servo's 0 .. 300 deg scale of a position [ticks]."""
    return ticks / TICKS_PER_DEG


def u_to_ticks(u_rad, zero_ticks=CENTRE_TICKS, sign=1, lo=0, hi=TICKS_MAX):
    """Goal position [ticks] of the command u_rad [rad] (micropython/config.py's mapping):

        ticks = clip(round(zero_ticks + sign * u_rad * TICKS_PER_RAD), lo, hi)

    zero_ticks [ticks] the goal at u = 0 (the centre by default), sign +1 or -1 (a servo
    mounted the other way round), lo .. hi [ticks] the rig's safe range; rounded half up.
    """
    return clip_ticks(round_half_up(zero_ticks + sign * u_rad * TICKS_PER_RAD), lo, hi)


def ticks_to_u(ticks, zero_ticks=CENTRE_TICKS, sign=1):
    """The command u [rad] of a position [ticks], the inverse of u_to_ticks (no clipping):
    u = sign * (ticks - zero_ticks) / TICKS_PER_RAD."""
    return sign * (ticks - zero_ticks) / TICKS_PER_RAD
