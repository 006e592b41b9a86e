"""The host <-> board link: framed binary messages on a serial line (docs/protocol.md,
"Link protocol"), for hardware in the loop (``nlsoft-min hil``) and for recording the
board's stream (``nlsoft-min log``).

One frame on the wire:

    0x00 | COBS(type u8 | seq u16 | payload | crc u16) | 0x00
    seq   the sender's frame counter, mod 2**16; a retransmission repeats its seq
    crc   CRC-16/CCITT-FALSE of type | seq | payload, big endian: polynomial 0x1021,
          initial value 0xFFFF, not reflected, no final XOR; check("123456789") = 0x29B1

COBS (consistent overhead byte stuffing, Cheshire and Baker 1999) removes every 0x00 from
the frame for one byte per 254, so 0x00 only ever marks a frame boundary: a receiver that
lost or garbled bytes resyncs at the next 0x00, and the leading 0x00 ends any garbage
before a frame, so garbage costs only itself. Payloads are little endian (struct formats
below). The sensors travel as integer ADC counts and the commands as float64, so both
arrive bit for bit: a board running the controller in double precision computes exactly
the commands of in-process control, and on a float32 board the difference is the board's
arithmetic, never the link's.

Pure Python (bytes, bytearray, struct) so that it runs under CPython and MicroPython;
micropython/nlsoft/link.py is this file.
"""

import struct

# Message types; the arrow is the direction of the frame.
SENSORS = 1  # host -> board (hil), board -> host (log): sample k, raw ADC counts
COMMAND = 2  # board -> host: u_k [rad], answering the SENSORS frame of seq ``answers``
TELEMETRY = 3  # board -> host: k, u, y_hat, loop time, fault flags, rejected frames
REFERENCE = 4  # host -> board: chunk of the reference path, float64 points (T, 3) [mm]
WEIGHTS = 5  # host -> board: chunk of the weights file (JSON text, UTF-8)
START = 6  # host -> board: reset the controller and run; board -> host (log): started
STOP = 7  # host -> board: stop; board -> host: the loop stopped (ASCII reason)
ACK = 8  # board -> host: the control frame of seq ``answers`` was taken
ERROR = 9  # board -> host: the frame of seq ``answers`` was refused (code, ASCII text)
TORQUE = 10  # board -> host (hil): the servos' torque went on (1) or off (0)
TYPE_NAMES = ("", "sensors", "command", "telemetry", "reference", "weights", "start", "stop",
              "ack", "error", "torque")

RAW_CHANNELS = 11  # w, the light-lace channels (model.W_SENSORS)
HEADER_FORMAT = "<BH"  # type, seq
SENSORS_FORMAT = "<I11H"  # k, raw counts (w,) [0 .. 65535]
COMMAND_FORMAT = "<H2d"  # answers, u (m,) [rad]
TELEMETRY_FORMAT = "<I5fIBH"  # k, u (m,) [rad], y_hat (n,) [mm], loop [us], flags, rejected
CHUNK_FORMAT = "<II"  # offset [bytes], total [bytes]; then the chunk's bytes
START_FORMAT = "<16dB"  # u0 (m,) [rad], y0 (n,) [mm], max_raw (w,) [counts], N; then mode
ACK_FORMAT = "<H"  # answers
ERROR_FORMAT = "<BH"  # code, answers; then an ASCII message
TORQUE_FORMAT = "<B"  # 1 on, 0 off
CHUNK_BYTES = 192  # data bytes per upload chunk: 8 reference points of 3 float64
TEXT_BYTES = 60  # longest ASCII text of START (mode), STOP and ERROR
# Telemetry flags: the controller's fault of the step, and the board's link state.
FLAG_SENSORS, FLAG_REFERENCE, FLAG_SOLVER, FLAG_HOLD, FLAG_STOPPED = 1, 2, 4, 8, 16
FAULT_FLAGS = {"sensors": FLAG_SENSORS, "reference": FLAG_REFERENCE, "solver": FLAG_SOLVER}
# Error codes.
ERROR_NOT_RUNNING = 1  # SENSORS while stopped: send START
ERROR_UPLOAD = 2  # a chunk out of order or too large
ERROR_START = 3  # START refused: the text says why
CRC16_INIT = 0xFFFF
# (fewest, most) payload bytes of each type; a frame outside them is rejected ("length").
PAYLOAD_BYTES = {
    SENSORS: (struct.calcsize(SENSORS_FORMAT), struct.calcsize(SENSORS_FORMAT)),
    COMMAND: (struct.calcsize(COMMAND_FORMAT), struct.calcsize(COMMAND_FORMAT)),
    TELEMETRY: (struct.calcsize(TELEMETRY_FORMAT), struct.calcsize(TELEMETRY_FORMAT)),
    REFERENCE: (struct.calcsize(CHUNK_FORMAT), struct.calcsize(CHUNK_FORMAT) + CHUNK_BYTES),
    WEIGHTS: (struct.calcsize(CHUNK_FORMAT), struct.calcsize(CHUNK_FORMAT) + CHUNK_BYTES),
    START: (struct.calcsize(START_FORMAT) + 1, struct.calcsize(START_FORMAT) + TEXT_BYTES),
    STOP: (0, TEXT_BYTES),
    ACK: (struct.calcsize(ACK_FORMAT), struct.calcsize(ACK_FORMAT)),
    ERROR: (struct.calcsize(ERROR_FORMAT), struct.calcsize(ERROR_FORMAT) + TEXT_BYTES),
    TORQUE: (struct.calcsize(TORQUE_FORMAT), struct.calcsize(TORQUE_FORMAT)),
}
# Longest frame between delimiters: header, the longest payload, CRC, one COBS code byte
# (frames stay below 254 bytes, so COBS adds exactly one).
MAX_ENCODED_BYTES = 3 + struct.calcsize(CHUNK_FORMAT) + CHUNK_BYTES + 2 + 1


# ------------------------------------------------------------------------ framing
def crc16(data, crc=CRC16_INIT):
    """CRC-16/CCITT-FALSE of ``data`` (bytes), continuing from ``crc``: polynomial 0x1021
    worked a byte at a time without a table (x = the byte's top-nibble-folded index)."""
    for b in data:
        x = ((crc >> 8) ^ b) & 0xFF
        x ^= x >> 4
        crc = ((crc << 8) ^ (x << 12) ^ (x << 5) ^ x) & 0xFFFF
    return crc


def cobs_encode(data):
    """COBS: ``data`` with every 0x00 replaced by the distance to the next one; no 0x00 out.

    Each block is a code byte c, then c - 1 data bytes; c < 0xFF means a 0x00 followed
    (except after the last block), c = 0xFF a run of 254 non-zero bytes without one.
    """
    out = bytearray(b"\x01")
    code_at = 0  # index of the open block's code byte
    for b in data:
        if out[code_at] == 0xFF:  # the block is full: the next byte opens another
            code_at = len(out)
            out.append(1)
        if b == 0:
            code_at = len(out)
            out.append(1)
        else:
            out.append(b)
            out[code_at] += 1
    return bytes(out)


def cobs_decode(data):
    """The bytes ``cobs_encode`` turned into ``data``; FrameError("length") if a code byte
    is 0x00 or points past the end (as a corrupted one may: taking what is left instead
    would accept a frame whose last code byte grew)."""
    out = bytearray()
    i, n = 0, len(data)
    while i < n:
        code = data[i]
        end = i + code
        if code == 0 or end > n:
            raise FrameError("length")
        out.extend(data[i + 1:end])
        i = end
        if code < 0xFF and i < n:
            out.append(0)
    return bytes(out)


class FrameError(ValueError):
    """A frame was rejected; ``reason`` is "crc", "length" or "type"."""

    def __init__(self, reason):
        super().__init__(reason)
        self.reason = reason


def encode(msg_type, seq, payload):
    """The frame on the wire: 0x00, COBS(type, seq, payload, CRC), 0x00."""
    body = struct.pack(HEADER_FORMAT, msg_type, seq & 0xFFFF) + bytes(payload)
    crc = crc16(body)
    return b"\x00" + cobs_encode(body + bytes((crc >> 8, crc & 0xFF))) + b"\x00"


def parse(encoded):
    """(type, seq, payload) of one frame between delimiters, or FrameError: "length" for
    a COBS code byte pointing past the frame, fewer bytes than a header and a CRC, or a
    payload size its type does not have; "crc" for a checksum that does not match;
    "type" for an unknown type."""
    raw = cobs_decode(encoded)
    if len(raw) < 5:
        raise FrameError("length")
    body = raw[:-2]
    if crc16(body) != (raw[-2] << 8 | raw[-1]):
        raise FrameError("crc")
    msg_type, seq = struct.unpack_from(HEADER_FORMAT, body, 0)
    limits = PAYLOAD_BYTES.get(msg_type)
    if limits is None:
        raise FrameError("type")
    payload = body[3:]
    if not limits[0] <= len(payload) <= limits[1]:
        raise FrameError("length")
    return msg_type, seq, payload


class Decoder:
    """Frames out of a byte stream that arrives in pieces of any size.

    ``feed(data)`` returns the frames completed by ``data`` as (type, seq, payload). Bytes
    are gathered up to each 0x00; an empty gathering (two delimiters in a row) is no
    frame; one longer than MAX_ENCODED_BYTES, or one ``parse`` refuses, is counted in
    ``rejected`` by reason and dropped, and decoding goes on after the next 0x00.
    """

    def __init__(self):
        self.buf = bytearray()
        self.overlong = False  # the gathering passed MAX_ENCODED_BYTES
        self.frames = 0  # frames accepted
        self.rejected = {"crc": 0, "length": 0, "type": 0}

    def feed(self, data):
        out = []
        start = 0
        while True:
            end = data.find(b"\x00", start)
            self._gather(data[start:] if end < 0 else data[start:end])
            if end < 0:
                return out
            self._finish(out)
            start = end + 1

    def rejected_total(self):
        r = self.rejected
        return r["crc"] + r["length"] + r["type"]

    def _gather(self, piece):
        if len(self.buf) + len(piece) > MAX_ENCODED_BYTES:
            self.overlong = True
            self.buf = bytearray()
        elif not self.overlong:
            self.buf.extend(piece)

    def _finish(self, out):
        if self.overlong:
            self.rejected["length"] += 1
        elif self.buf:
            try:
                out.append(parse(self.buf))
                self.frames += 1
            except FrameError as e:
                self.rejected[e.reason] += 1
        self.buf = bytearray()
        self.overlong = False


class Link:
    """Frames through ``port``, which offers machine.UART's any(), read(n) and write(b).

    ``send`` numbers each frame with the next seq unless given one (a retransmission);
    ``receive`` returns the frames that arrived since the last call. ``sent`` counts
    frames sent; the decoder counts those received and rejected.
    """

    def __init__(self, port):
        self.port = port
        self.decoder = Decoder()
        self.seq = 0  # seq of the next new frame
        self.sent = 0

    def send(self, msg_type, payload, seq=None):
        if seq is None:
            seq = self.seq
            self.seq = (self.seq + 1) & 0xFFFF
        self.port.write(encode(msg_type, seq, payload))
        self.sent += 1
        return seq

    def receive(self):
        n = self.port.any()
        data = self.port.read(n) if n else None
        return self.decoder.feed(data) if data else []


def seq_newer(seq, last):
    """True if ``seq`` comes after ``last`` (None: nothing yet) on the 16-bit wrap-around
    counter: at most half the counter ahead."""
    return last is None or 0 < ((seq - last) & 0xFFFF) < 0x8000


# ------------------------------------------------------------------------ payloads
def pack_sensors(k, raw):
    """SENSORS: sample index k and the w raw counts (integers 0 .. 65535)."""
    return struct.pack(SENSORS_FORMAT, k, *raw)


def unpack_sensors(payload):
    """(k, raw (w,) tuple of ints) of a SENSORS payload."""
    values = struct.unpack(SENSORS_FORMAT, payload)
    return values[0], values[1:]


def pack_command(answers, u_rad):
    """COMMAND: the seq of the SENSORS frame answered, and u (m,) [rad] as float64."""
    return struct.pack(COMMAND_FORMAT, answers, float(u_rad[0]), float(u_rad[1]))


def unpack_command(payload):
    """(answers, (u1, u2) [rad]) of a COMMAND payload."""
    answers, u1, u2 = struct.unpack(COMMAND_FORMAT, payload)
    return answers, (u1, u2)


def pack_telemetry(k, u_rad, y_hat_mm, loop_us, flags, rejected):
    """TELEMETRY: k, u (m,) [rad] and y_hat (n,) [mm] as float32 (for watching, not
    control), loop time [us], FLAG_* bits, frames the board rejected (mod 2**16)."""
    return struct.pack(TELEMETRY_FORMAT, k, float(u_rad[0]), float(u_rad[1]),
                       float(y_hat_mm[0]), float(y_hat_mm[1]), float(y_hat_mm[2]),
                       min(max(loop_us, 0), 0xFFFFFFFF), flags, rejected & 0xFFFF)


def unpack_telemetry(payload):
    """(k, u (m,), y_hat (n,), loop_us, flags, rejected) of a TELEMETRY payload."""
    v = struct.unpack(TELEMETRY_FORMAT, payload)
    return v[0], v[1:3], v[3:6], v[6], v[7], v[8]


def pack_chunk(offset, total, data):
    """REFERENCE / WEIGHTS chunk: bytes offset .. offset+len(data) of ``total`` bytes."""
    return struct.pack(CHUNK_FORMAT, offset, total) + bytes(data)


def unpack_chunk(payload):
    """(offset, total, data) of a chunk payload."""
    offset, total = struct.unpack_from(CHUNK_FORMAT, payload, 0)
    return offset, total, payload[struct.calcsize(CHUNK_FORMAT):]


def pack_start(u0_rad, y0_mm, max_raw, N, mode):
    """START: start pose u0 (m,) [rad], position there y0 (n,) [mm], calibration maxima
    (w,) [counts], horizon N and derivative mode (ASCII name)."""
    values = [float(v) for v in u0_rad] + [float(v) for v in y0_mm]
    values += [float(v) for v in max_raw]
    return struct.pack(START_FORMAT, *(values + [N])) + mode.encode()


def unpack_start(payload):
    """(u0 (m,), y0 (n,), max_raw (w,), N, mode) of a START payload."""
    v = struct.unpack_from(START_FORMAT, payload, 0)
    mode = unpack_text(payload[struct.calcsize(START_FORMAT):])
    return v[0:2], v[2:5], v[5:16], v[16], mode


def pack_ack(answers):
    return struct.pack(ACK_FORMAT, answers)


def unpack_ack(payload):
    return struct.unpack(ACK_FORMAT, payload)[0]


def pack_error(code, answers, text):
    """ERROR: ERROR_* code, the seq of the refused frame, a message (cut to TEXT_BYTES)."""
    return struct.pack(ERROR_FORMAT, code, answers) + text.encode()[:TEXT_BYTES]


def unpack_error(payload):
    """(code, answers, text) of an ERROR payload."""
    code, answers = struct.unpack_from(ERROR_FORMAT, payload, 0)
    return code, answers, unpack_text(payload[struct.calcsize(ERROR_FORMAT):])


def pack_text(text):
    """STOP: a reason, cut to TEXT_BYTES."""
    return text.encode()[:TEXT_BYTES]


def unpack_text(data):
    """ASCII text of a payload; a byte outside ASCII becomes "?"."""
    return "".join(chr(b) if b < 128 else "?" for b in data)


def pack_torque(on):
    return struct.pack(TORQUE_FORMAT, 1 if on else 0)


def unpack_torque(payload):
    return struct.unpack(TORQUE_FORMAT, payload)[0] == 1


class Upload:
    """The receiving end of a chunked upload (REFERENCE or WEIGHTS), sent stop and wait.

    ``add(seq, payload)`` returns True when the chunk is taken or is a retransmission of
    the last one taken (same seq): the board ACKs both. Offset 0 starts a new upload into
    a buffer of ``total`` bytes; a chunk not at the next offset, of another total, past
    the total or of a total above ``max_bytes`` is refused (False: the board sends ERROR).
    ``complete()`` once every byte arrived; ``data`` holds them.
    """

    def __init__(self, max_bytes):
        self.max_bytes = max_bytes
        self.data = None  # bytearray (total,) of the upload under way
        self.received = 0  # bytes taken so far
        self.last_seq = None

    def add(self, seq, payload):
        offset, total, chunk = unpack_chunk(payload)
        if seq == self.last_seq:
            return True
        if offset == 0 and total <= self.max_bytes:
            self.data = bytearray(total)
            self.received = 0
        if (self.data is None or total != len(self.data) or offset != self.received
                or offset + len(chunk) > total):
            return False
        self.data[offset:offset + len(chunk)] = chunk
        self.received += len(chunk)
        self.last_seq = seq
        return True

    def complete(self):
        return self.data is not None and self.received == len(self.data)
