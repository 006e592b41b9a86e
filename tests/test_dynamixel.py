"""The Dynamixel Protocol 1.0 codec (nlsoft_min/dynamixel.py) and its MicroPython port.

Three references: the example packets of ROBOTIS' e-Manual ("Protocol 1.0" page, copied
here byte for byte); ROBOTIS' own SDK (``dynamixel-sdk`` from PyPI, a test requirement),
which talks over a real pseudo-terminal to simulated RX-64s built on our codec, in both
directions; and nlsoft_min itself, which the port must match under the real MicroPython
interpreter (nlsoft_min.mpvm) for the same seeded calls.
"""

import json
import math
import os
import random
import select
import threading
import tty
from pathlib import Path

import pytest
from dynamixel_sdk import GroupSyncWrite, PacketHandler, PortHandler, port_handler
from dynamixel_sdk import protocol1_packet_handler as sdk_p1
from dynamixel_sdk.robotis_def import COMM_RX_CORRUPT, COMM_SUCCESS

from nlsoft_min import dynamixel as dxl
from nlsoft_min import mpvm

ROOT = Path(__file__).resolve().parent.parent
BOARD = mpvm.board_files(ROOT / "micropython" / "nlsoft", "/board/nlsoft")
SEED = 2024
SERVO_IDS = (1, 2)  # micropython/config.py's SERVO_IDS
TABLE_BYTES = 50  # RX-64 control table: addresses 0 .. 49 (Punch, 48-49, is the last)
BAUD = 57600  # [bit/s] the RX-64's factory baud rate (e-Manual, RX-64, Baud Rate 34)
# The SDK allows a status packet 2 * LATENCY_TIMER + 2 ms to arrive, LATENCY_TIMER = 16 ms
# (an FTDI adapter's USB latency). Our simulated servos are threads of this process: give
# them 0.5 s, so that a busy machine's scheduling cannot fail a test.
SDK_LATENCY_MS = 250  # [ms] in place of the SDK's 16 ms
WAIT_S = 5.0  # [s] the longest any step here waits for bytes before it fails


def hexes(text):
    return bytes.fromhex(text.replace(" ", ""))


# ------------------------------------------------------------------------ e-Manual examples
# (what our codec builds, the e-Manual's bytes) from its Protocol 1.0 page.
MANUAL_INSTRUCTIONS = {
    "checksum example: WRITE 0x64 0xAA to address 12 of ID 1":
        (dxl.write_packet(1, 0x0C, [0x64, 0xAA]), "FF FF 01 05 03 0C 64 AA DC"),
    "PING ID 1": (dxl.ping_packet(1), "FF FF 01 02 01 FB"),
    "READ Present Temperature (43, 1 byte) of ID 1":
        (dxl.read_packet(1, 43, 1), "FF FF 01 04 02 2B 01 CC"),
    "WRITE ID (3) = 1 by broadcast": (dxl.write_packet(dxl.BROADCAST_ID, 3, [1]),
                                      "FF FF FE 04 03 03 01 F6"),
    "SYNC_WRITE Goal Position and Moving Speed of IDs 0 and 1":
        (dxl.sync_write_packet(dxl.GOAL_POSITION[0], 4,
                               [(0, dxl.encode_value(0x010, 2) + dxl.encode_value(0x150, 2)),
                                (1, dxl.encode_value(0x220, 2) + dxl.encode_value(0x360, 2))]),
         "FF FF FE 0E 83 1E 04 00 10 00 50 01 01 20 02 60 03 67"),
}
# (status packet, ID, error names, parameters) from the same page.
MANUAL_STATUS = {
    "PING answer": ("FF FF 01 02 00 FC", 1, [], b""),
    "READ answer: 32 degC": ("FF FF 01 03 00 20 DB", 1, [], b"\x20"),
    "Error example: overload and overheating": ("FF FF 01 02 24 D8", 1,
                                                ["overheating", "overload"], b""),
    "Factory Reset answer of ID 0": ("FF FF 00 02 00 FD", 0, [], b""),
    "Bulk Read answer of ID 2": ("FF FF 02 04 00 00 80 79", 2, [], b"\x00\x80"),
}


@pytest.mark.parametrize("case", MANUAL_INSTRUCTIONS)
def test_instruction_packets_are_the_e_manuals(case):
    ours, manual = MANUAL_INSTRUCTIONS[case]
    assert ours.hex(" ") == hexes(manual).hex(" ")
    parsed = dxl.parse_instruction(hexes(manual))
    assert dxl.packet(parsed.servo_id, parsed.instr, parsed.params) == hexes(manual)


def test_sync_write_register_is_sync_write_packet():
    assert dxl.sync_write_register(dxl.GOAL_POSITION, [1, 2], [171, 683]) == \
        dxl.sync_write_packet(30, 2, [(1, b"\xab\x00"), (2, b"\xab\x02")])
    params = dxl.parse_instruction(MANUAL_INSTRUCTIONS[
        "SYNC_WRITE Goal Position and Moving Speed of IDs 0 and 1"][0]).params
    assert dxl.sync_write_items(params) == (30, 4, [(0, hexes("10 00 50 01")),
                                                    (1, hexes("20 02 60 03"))])


@pytest.mark.parametrize("case", MANUAL_STATUS)
def test_status_packets_of_the_e_manual_parse(case):
    text, servo_id, names, params = MANUAL_STATUS[case]
    status = dxl.parse_status(hexes(text))
    assert (status.servo_id, status.errors(), status.params) == (servo_id, names, params)
    assert dxl.status_packet(servo_id, status.error, params) == hexes(text)


# ------------------------------------------------------------------------ error bits, checks
def test_error_bits_are_named_bit_0_first_as_robotis_numbers_them():
    sdk_bits = {"input voltage": sdk_p1.ERRBIT_VOLTAGE, "angle limit": sdk_p1.ERRBIT_ANGLE,
                "overheating": sdk_p1.ERRBIT_OVERHEAT, "range": sdk_p1.ERRBIT_RANGE,
                "checksum": sdk_p1.ERRBIT_CHECKSUM, "overload": sdk_p1.ERRBIT_OVERLOAD,
                "instruction": sdk_p1.ERRBIT_INSTRUCTION}
    assert {name: 1 << bit for bit, name in enumerate(dxl.ERROR_BITS)} == sdk_bits
    for name, mask in sdk_bits.items():
        assert dxl.error_names(mask) == [name]
    assert dxl.error_names(0) == []
    assert dxl.error_names(0x7F) == list(dxl.ERROR_BITS)
    assert dxl.Status(1, 0x24, b"").errors() == ["overheating", "overload"]
    with pytest.raises(ValueError, match="bit 7"):
        dxl.error_names(0x80)
    with pytest.raises(ValueError, match="bit 7"):
        dxl.status_packet(1, 0x80)
    with pytest.raises(ValueError, match="bit 7"):  # a good checksum, but bit 7 set
        dxl.parse_status(dxl.packet(1, 0x80, b""))


def test_a_bad_checksum_is_rejected():
    good = hexes("FF FF 01 03 00 20 DB")
    for bit in range(8):
        bad = good[:-1] + bytes([good[-1] ^ 1 << bit])
        with pytest.raises(dxl.ChecksumError, match="expected 0xdb"):
            dxl.parse_status(bad)
    with pytest.raises(dxl.ChecksumError):  # a flipped data bit
        dxl.parse_status(hexes("FF FF 01 03 00 21 DB"))
    assert issubclass(dxl.ChecksumError, ValueError)


@pytest.mark.parametrize("bad, message", [
    ("FF FE 01 02 00 FC", "header"), ("FF FF 01 02 00", "header"),
    ("FF FF 01 03 00 FC", "LEN 3"), ("FF FF FF 02 00 FE", "ID 255"),
    ("FF FF FE 02 00 FF", "broadcast")])
def test_malformed_status_packets_are_rejected(bad, message):
    with pytest.raises(ValueError, match=message):
        dxl.parse_status(hexes(bad))


def test_builders_reject_what_protocol_1_cannot_say():
    with pytest.raises(ValueError, match="never answered"):
        dxl.read_packet(dxl.BROADCAST_ID, 36, 2)
    with pytest.raises(ValueError, match="never answered"):
        dxl.ping_packet(dxl.BROADCAST_ID)
    with pytest.raises(ValueError, match="outside 0 .. 254"):
        dxl.write_packet(255, 30, [0, 0])
    with pytest.raises(ValueError, match="at most 253"):
        dxl.write_packet(1, 0, bytes(253))
    with pytest.raises(ValueError, match="expected 2"):
        dxl.sync_write_packet(30, 2, [(1, b"\x00")])
    with pytest.raises(ValueError, match="no servo"):
        dxl.sync_write_packet(30, 2, [])
    with pytest.raises(ValueError, match="2 servo IDs but 1 values"):
        dxl.sync_write_register(dxl.GOAL_POSITION, [1, 2], [512])
    with pytest.raises(ValueError, match="does not fit"):
        dxl.write_register(1, dxl.GOAL_POSITION, 65536)
    with pytest.raises(ValueError, match="does not fit"):
        dxl.encode_value(-1, 1)
    assert dxl.encode_value(700, 2) == b"\xbc\x02" and dxl.decode_value(b"\xbc\x02") == 700


# ------------------------------------------------------------------------ ticks
def test_ticks_follow_config_py_and_clip_to_the_limits():
    config_formula = [math.floor(512 + u * 1024 / math.radians(300) + 0.5)
                      for u in (0.0, 0.3, -1.1, 2.0)]
    assert [dxl.u_to_ticks(u) for u in (0.0, 0.3, -1.1, 2.0)] == config_formula
    # config.py: the controller's -100 .. 50 deg map to 171 .. 683 ticks
    assert dxl.u_to_ticks(math.radians(-100)) == 171
    assert dxl.u_to_ticks(math.radians(50)) == 683
    assert dxl.u_to_ticks(math.radians(-100), lo=150, hi=700) == 171
    assert dxl.u_to_ticks(-10.0, lo=150, hi=700) == 150  # clipped
    assert dxl.u_to_ticks(10.0, lo=150, hi=700) == 700
    assert (dxl.u_to_ticks(0.1), dxl.u_to_ticks(0.1, sign=-1)) == (532, 492)  # 19.5 ticks
    assert dxl.u_to_ticks(0.0, zero_ticks=400) == 400
    assert dxl.deg_to_ticks(150.0) == 512 and dxl.deg_to_ticks(300.0) == 1023
    assert dxl.deg_to_ticks(-5.0) == 0 and dxl.deg_to_ticks(400.0) == 1023
    assert dxl.deg_to_ticks(200.0, lo=100, hi=600) == 600
    assert dxl.ticks_to_deg(1023) == pytest.approx(300.0 * 1023 / 1024)  # 300/1024 a tick
    assert dxl.ticks_to_deg(512) == 150.0  # the centre, exactly
    rng = random.Random(SEED)
    for _ in range(200):  # the inverse to within half a tick, inside the range
        u_rad = rng.uniform(-2.5, 2.5)  # 500 -+ 489 ticks: inside 0 .. 1023
        back = dxl.ticks_to_u(dxl.u_to_ticks(u_rad, 500, -1), 500, -1)
        assert abs(back - u_rad) <= 0.5 / dxl.TICKS_PER_RAD + 1e-12
    assert dxl.round_half_up(2.5) == 3 and dxl.round_half_up(-2.5) == -2
    for bad in (math.nan, math.inf):
        with pytest.raises(ValueError, match="not a finite"):
            dxl.u_to_ticks(bad)
    with pytest.raises(ValueError, match="tick limits"):
        dxl.clip_ticks(5, 700, 150)
    with pytest.raises(ValueError, match="tick limits"):
        dxl.u_to_ticks(0.0, hi=1024)


# ------------------------------------------------------------------------ the stream decoder
def noisy_stream(rng, n_packets):
    """(stream bytes, the status packets in it as (ID, error, params)) with, between the
    packets: garbage without 0xFF, lone 0xFF bytes, 0xFF 0xFF 0xFF runs, false headers
    (ID 0xFF, LEN < 2), packets with a bad checksum, packets with Error bit 7 set, and
    false headers whose LEN swallows the packets after them (they must still come out).
    It ends in 259 zero bytes, the longest frame a false header can claim, so that no
    packet is left waiting for the rest of one."""
    stream, expected = b"", []
    for _ in range(n_packets):
        kind = rng.choice(["garbage", "ff", "fff", "false header", "bad checksum", "bit 7",
                           "long false header", "none"])
        if kind == "garbage":
            stream += bytes(rng.randrange(0xFF) for _ in range(rng.randrange(1, 9)))
        elif kind == "ff":
            stream += b"\xff" + bytes([rng.randrange(0xFF)])
        elif kind == "fff":
            stream += b"\xff\xff\xff"
        elif kind == "false header":
            stream += rng.choice([b"\xff\xff\xff\x00", b"\xff\xff\x01\x01", b"\xff\xff\x01\x00"])
        elif kind == "bad checksum":
            bad = dxl.status_packet(rng.randrange(254), 0, bytes([rng.randrange(0xFF)]))
            stream += bad[:-1] + bytes([bad[-1] ^ 0x5A])
        elif kind == "bit 7":
            stream += dxl.packet(3, 0x80 | rng.randrange(0x80), b"")
        elif kind == "long false header":
            stream += b"\xff\xff\x07\x14"  # LEN 20: 24 bytes, whose checksum fails
        servo_id, error = rng.randrange(254), rng.randrange(0x80)
        params = bytes(rng.randrange(0xFF) for _ in range(rng.randrange(4)))
        stream += dxl.status_packet(servo_id, error, params)
        expected.append((servo_id, error, params.hex()))
    return stream + bytes(259), expected


def random_pieces(rng, stream):
    cuts = sorted(rng.sample(range(1, len(stream)), len(stream) // 5))
    return [stream[a:b] for a, b in zip([0] + cuts, cuts + [len(stream)])]


def decode(pieces):
    decoder = dxl.StreamDecoder()
    got = []
    for piece in pieces:
        got += [(s.servo_id, s.error, s.params.hex()) for s in decoder.feed(piece)]
    return got, decoder


def test_stream_decoder_finds_every_packet_in_pieces_and_garbage():
    rng = random.Random(SEED)
    stream, expected = noisy_stream(rng, 300)
    for pieces in ([stream], [stream[i:i + 1] for i in range(len(stream))],
                   random_pieces(rng, stream)):
        got, decoder = decode(pieces)
        assert got == expected
        assert decoder.bad_checksums > 0 and decoder.invalid > 0
        packet_bytes = sum(6 + len(params) // 2 for _, _, params in got)
        assert packet_bytes + decoder.skipped_bytes + len(decoder.buf) == len(stream)
    counts = [(d.bad_checksums, d.invalid, d.skipped_bytes) for d in
              (decode([stream])[1], decode(random_pieces(rng, stream))[1])]
    assert counts[0] == counts[1]  # the same, however the stream is cut


def test_stream_decoder_counts_a_bad_checksum_and_resyncs_inside_it():
    good = dxl.status_packet(2, 0, b"\x10\x02")
    bad = good[:-1] + bytes([good[-1] ^ 1])
    decoder = dxl.StreamDecoder()
    assert decoder.feed(b"\x00\x13" + bad[:4]) == []
    out = decoder.feed(bad[4:] + b"\xff" + good[:3])
    assert out == [] and decoder.bad_checksums == 1
    out = decoder.feed(good[3:])
    assert [(s.servo_id, s.value()) for s in out] == [(2, 0x0210)]
    assert decoder.skipped_bytes == 2 + len(bad) + 1 and decoder.buf == b""


def test_stream_decoder_parses_instructions_for_a_servo():
    decoder = dxl.StreamDecoder(dxl.parse_instruction)
    stream = dxl.ping_packet(1) + b"\x00" + dxl.sync_write_register(dxl.GOAL_POSITION, [1, 2],
                                                                    [100, 900])
    got = [(i.servo_id, i.instr, i.params) for i in decoder.feed(stream)]
    assert got == [(1, dxl.INSTR_PING, b""),
                   (dxl.BROADCAST_ID, dxl.INSTR_SYNC_WRITE, hexes("1E 02 01 64 00 02 84 03"))]


# ------------------------------------------------------------------------ ROBOTIS' SDK
class SimulatedServos(threading.Thread):
    """RX-64s at the far end of a pty: our StreamDecoder parses the instruction packets,
    our status_packet answers them (the e-Manual's rules: no answer to a broadcast, an
    answer to everything else, including PING). A servo's position follows its goal at
    once. ``received`` collects every byte that arrived, for ``take``."""

    def __init__(self, fd, servo_ids):
        super().__init__(daemon=True)
        self.fd = fd
        self.tables = {i: bytearray(TABLE_BYTES) for i in servo_ids}
        for table in self.tables.values():
            table[0:2] = dxl.encode_value(dxl.RX64_MODEL_NUMBER, 2)
        self.error = dict.fromkeys(servo_ids, 0)  # the Error byte each servo answers with
        self.corrupt_checksums = False
        self.decoder = dxl.StreamDecoder(dxl.parse_instruction)
        self.received = b""
        self.arrived = threading.Condition()
        self.stopping = threading.Event()

    def run(self):
        while not self.stopping.is_set():
            if not select.select([self.fd], [], [], 0.02)[0]:
                continue
            try:
                chunk = os.read(self.fd, 1024)
            except OSError:  # the SDK's end was closed
                return
            with self.arrived:
                self.received += chunk
                self.arrived.notify_all()
            for instruction in self.decoder.feed(chunk):
                reply = self.answer(instruction)
                if reply:
                    os.write(self.fd, reply)

    def take(self, n_bytes):
        """The bytes received since the last take, once at least n_bytes have arrived."""
        with self.arrived:
            assert self.arrived.wait_for(lambda: len(self.received) >= n_bytes, WAIT_S), \
                f"{len(self.received)} of {n_bytes} bytes arrived: {self.received.hex(' ')}"
            out, self.received = self.received, b""
        return out

    def store(self, servo_id, address, data):
        if servo_id in self.tables:
            table = self.tables[servo_id]
            table[address:address + len(data)] = data
            if address == dxl.GOAL_POSITION[0]:
                table[36:38] = table[30:32]  # Present Position follows at once

    def answer(self, instruction):
        servo_id, params = instruction.servo_id, instruction.params
        if instruction.instr == dxl.INSTR_SYNC_WRITE:
            address, _, items = dxl.sync_write_items(params)
            for item_id, data in items:
                self.store(item_id, address, data)
            return b""
        if servo_id == dxl.BROADCAST_ID:
            for each in self.tables:
                self.store(each, params[0], params[1:])
            return b""
        if servo_id not in self.tables:
            return b""
        error, data = self.error[servo_id], b""
        if instruction.instr == dxl.INSTR_READ:
            data = bytes(self.tables[servo_id][params[0]:params[0] + params[1]])
        elif instruction.instr == dxl.INSTR_WRITE:
            self.store(servo_id, params[0], params[1:])
        elif instruction.instr != dxl.INSTR_PING:
            error |= 1 << dxl.ERROR_BITS.index("instruction")
        reply = dxl.status_packet(servo_id, error, data)
        if self.corrupt_checksums:
            reply = reply[:-1] + bytes([reply[-1] ^ 0xFF])
        return reply


@pytest.fixture
def sdk_bus(monkeypatch):
    """(PortHandler, Protocol 1.0 PacketHandler, SimulatedServos) joined by a pty."""
    monkeypatch.setattr(port_handler, "LATENCY_TIMER", SDK_LATENCY_MS)
    master, slave = os.openpty()
    tty.setraw(slave)
    servos = SimulatedServos(master, SERVO_IDS)
    servos.start()
    port = PortHandler(os.ttyname(slave))
    assert port.openPort() and port.setBaudRate(BAUD)
    yield port, PacketHandler(1.0), servos
    port.closePort()
    servos.stopping.set()
    servos.join(WAIT_S)
    os.close(master)
    os.close(slave)
    assert not servos.is_alive()


def test_sdk_ping_is_our_ping_and_read_and_accepts_our_answers(sdk_bus):
    port, sdk, servos = sdk_bus
    assert sdk.ping(port, 2) == (dxl.RX64_MODEL_NUMBER, COMM_SUCCESS, 0)
    ours = dxl.ping_packet(2) + dxl.read_register(2, dxl.MODEL_NUMBER)  # the SDK reads it
    assert servos.take(len(ours)).hex(" ") == ours.hex(" ")


def sdk_call(rng, port, sdk):
    """One random SDK call: (what it returned, what it should return, our packet)."""
    servo_id = rng.choice(SERVO_IDS)
    kind = rng.choice(["torque", "goal", "speed", "read position", "read byte", "read block",
                       "sync goal", "broadcast torque", "write block"])
    if kind == "torque":
        on = rng.randrange(2)
        return (sdk.write1ByteTxRx(port, servo_id, dxl.TORQUE_ENABLE[0], on), (COMM_SUCCESS, 0),
                dxl.write_register(servo_id, dxl.TORQUE_ENABLE, on))
    if kind in ("goal", "speed"):
        register = dxl.GOAL_POSITION if kind == "goal" else dxl.MOVING_SPEED
        value = rng.randrange(dxl.TICKS_MAX + 1)
        return (sdk.write2ByteTxRx(port, servo_id, register[0], value), (COMM_SUCCESS, 0),
                dxl.write_register(servo_id, register, value))
    if kind == "read position":
        return None, ("read", servo_id, 36, 2), dxl.read_register(servo_id,
                                                                   dxl.PRESENT_POSITION)
    if kind == "read byte":
        address = rng.randrange(TABLE_BYTES)
        return None, ("read", servo_id, address, 1), dxl.read_packet(servo_id, address, 1)
    if kind == "read block":
        address = rng.randrange(TABLE_BYTES - 1)
        n_bytes = rng.randrange(1, TABLE_BYTES - address + 1)
        return (None, ("read", servo_id, address, n_bytes),
                dxl.read_packet(servo_id, address, n_bytes))
    if kind == "sync goal":
        goals = [rng.randrange(dxl.TICKS_MAX + 1) for _ in SERVO_IDS]
        group = GroupSyncWrite(port, sdk, dxl.GOAL_POSITION[0], 2)
        for i, goal in zip(SERVO_IDS, goals):
            assert group.addParam(i, list(dxl.encode_value(goal, 2)))
        return (group.txPacket(), COMM_SUCCESS,
                dxl.sync_write_register(dxl.GOAL_POSITION, list(SERVO_IDS), goals))
    if kind == "broadcast torque":
        return (sdk.write1ByteTxOnly(port, dxl.BROADCAST_ID, dxl.TORQUE_ENABLE[0], 1),
                COMM_SUCCESS, dxl.write_register(dxl.BROADCAST_ID, dxl.TORQUE_ENABLE, 1))
    address = rng.randrange(24, TABLE_BYTES - 4)  # "write block": 1 .. 4 RAM bytes
    data = [rng.randrange(256) for _ in range(rng.randrange(1, 5))]
    return (sdk.writeTxRx(port, servo_id, address, len(data), data), (COMM_SUCCESS, 0),
            dxl.write_packet(servo_id, address, data))


def test_sdk_and_our_codec_agree_byte_for_byte_on_seeded_calls(sdk_bus):
    port, sdk, servos = sdk_bus
    rng = random.Random(SEED)
    for step in range(120):
        returned, expected, ours = sdk_call(rng, port, sdk)
        if returned is None:  # a read: the SDK's data must be the simulated table's
            _, servo_id, address, n_bytes = expected
            returned = sdk.readTxRx(port, servo_id, address, n_bytes)
            expected = (list(servos.tables[servo_id][address:address + n_bytes]),
                        COMM_SUCCESS, 0)
        sent = servos.take(len(ours))
        assert sent.hex(" ") == ours.hex(" "), f"step {step}"
        assert returned == expected, f"step {step}: {dxl.parse_instruction(ours).instr}"
    assert servos.decoder.bad_checksums == servos.decoder.invalid == 0


def test_sdk_reads_our_error_bits_and_rejects_our_bad_checksums(sdk_bus):
    port, sdk, servos = sdk_bus
    servos.error[1] = 0x24  # overheating and overload, the e-Manual's example
    result, error = sdk.write2ByteTxRx(port, 1, dxl.GOAL_POSITION[0], 300)
    assert (result, error) == (COMM_SUCCESS, 0x24)
    assert dxl.error_names(error) == ["overheating", "overload"]
    assert sdk.getRxPacketError(error) == "[RxPacketError] Overheat error!"  # its first bit
    servos.take(len(dxl.write_register(1, dxl.GOAL_POSITION, 300)))
    servos.corrupt_checksums = True
    _, result, _ = sdk.read2ByteTxRx(port, 2, dxl.PRESENT_POSITION[0])
    assert result == COMM_RX_CORRUPT  # so the SDK does check what our checksum() computes


# ------------------------------------------------------------------ the port, under MicroPython
MP_CALLS = r"""
import json
from nlsoft import dynamixel as dxl
out = []
for name, args in json.loads(CALLS):
    r = getattr(dxl, name)(*args)
    out.append(r.hex() if isinstance(r, bytes) else r)
print(json.dumps(out))
"""


def seeded_calls(rng, n_calls):
    """[(function name, arguments)] of random builder and conversion calls, in JSON types."""
    calls = []
    for _ in range(n_calls):
        servo_id = rng.randrange(254)
        register = list(rng.choice([dxl.MODEL_NUMBER, dxl.TORQUE_ENABLE, dxl.GOAL_POSITION,
                                    dxl.MOVING_SPEED, dxl.PRESENT_POSITION]))
        data = [rng.randrange(256) for _ in range(rng.randrange(1, 6))]
        ids = rng.sample(range(254), rng.randrange(1, 5))
        calls += [
            ("ping_packet", [servo_id]),
            ("read_packet", [servo_id, rng.randrange(256), rng.randrange(1, 256)]),
            ("read_register", [servo_id, register]),
            ("write_packet", [rng.randrange(255), rng.randrange(256), data]),
            ("write_register", [servo_id, register, rng.randrange(1 << 8 * register[1])]),
            ("sync_write_packet", [rng.randrange(256), len(data), [[i, data] for i in ids]]),
            ("sync_write_register", [register, ids,
                                     [rng.randrange(1 << 8 * register[1]) for _ in ids]]),
            ("status_packet", [servo_id, rng.randrange(128), data]),
            ("u_to_ticks", [rng.uniform(-3.0, 3.0), rng.randrange(300, 700),
                            rng.choice([-1, 1]), rng.randrange(0, 200), rng.randrange(800, 1024)]),
            ("deg_to_ticks", [rng.uniform(-20.0, 320.0)]),
            ("ticks_to_u", [rng.randrange(1024), rng.randrange(300, 700), rng.choice([-1, 1])]),
            ("ticks_to_deg", [rng.randrange(1024)]),
            ("error_names", [rng.randrange(128)]),
        ]
    return calls


def test_the_port_builds_the_same_packets_under_micropython():
    calls = seeded_calls(random.Random(SEED), 40)
    ours = []
    for name, args in calls:
        r = getattr(dxl, name)(*args)
        ours.append(r.hex() if isinstance(r, bytes) else r)
    code = f"CALLS = {json.dumps(json.dumps(calls))}\n" + MP_CALLS
    theirs = json.loads(mpvm.run(code, BOARD).strip().splitlines()[-1])
    assert len(theirs) == len(ours)
    for (name, args), a, b in zip(calls, ours, theirs):
        if isinstance(a, float):
            assert b == pytest.approx(a, rel=1e-12, abs=1e-12), (name, args)
        else:
            assert b == a, (name, args)


MP_DECODE = r"""
import json
from nlsoft import dynamixel as dxl
decoder = dxl.StreamDecoder()
got = []
for piece in json.loads(PIECES):
    got += [[s.servo_id, s.error, s.params.hex()] for s in decoder.feed(bytes.fromhex(piece))]
print(json.dumps([got, decoder.bad_checksums, decoder.invalid, decoder.skipped_bytes,
                  decoder.buf.hex()]))
"""


def test_the_port_decodes_a_stream_in_random_pieces_under_micropython():
    rng = random.Random(SEED + 1)
    stream, expected = noisy_stream(rng, 150)
    pieces = random_pieces(rng, stream)
    got, decoder = decode(pieces)
    assert got == expected
    code = f"PIECES = {json.dumps(json.dumps([p.hex() for p in pieces]))}\n" + MP_DECODE
    theirs = json.loads(mpvm.run(code, BOARD).strip().splitlines()[-1])
    assert theirs == [[list(g) for g in expected], decoder.bad_checksums, decoder.invalid,
                      decoder.skipped_bytes, decoder.buf.hex()]
