"""The link protocol (nlsoft_min/link.py, mirrored in micropython/nlsoft/link.py).

Known answers for CRC-16/CCITT-FALSE and COBS, round trips of every message type, the
decoder fed a stream cut into random pieces with garbage in between, every single-byte
corruption of a frame rejected, and the same checks under the real MicroPython
interpreter, which must decode CPython's bytes and encode the same bytes itself. The
size table of docs/protocol.md is recomputed from the formats.
"""

import json
import re
from pathlib import Path

import numpy as np
import pytest

from nlsoft_min import link, mpvm
from nlsoft_min.hil import BOARD_MAX_UPLOAD_BYTES
from nlsoft_min.trajectories import make

ROOT = Path(__file__).resolve().parent.parent
PORT_LINK = ROOT / "micropython" / "nlsoft" / "link.py"
# CRC-16/CCITT-FALSE: the catalogue's check value (CRC of "123456789"), and two by hand:
# the empty message leaves the initial value, "A" (0x41) works out to 0xB915.
CRC_CASES = [(b"123456789", 0x29B1), (b"", 0xFFFF), (b"A", 0xB915)]
# COBS, worked by hand from the rule (Cheshire and Baker): code byte = distance to the
# next zero; 0xFF = 254 bytes without one.
COBS_CASES = [
    (b"\x00", b"\x01\x01"),
    (b"\x00\x00", b"\x01\x01\x01"),
    (b"\x11\x22\x00\x33", b"\x03\x11\x22\x02\x33"),
    (b"\x11\x22\x33\x44", b"\x05\x11\x22\x33\x44"),
    (b"\x11\x00\x00\x00", b"\x02\x11\x01\x01\x01"),
    (bytes(range(1, 255)), b"\xff" + bytes(range(1, 255))),
    (bytes(range(0, 255)), b"\x01\xff" + bytes(range(1, 255))),
    (bytes(range(1, 256)), b"\xff" + bytes(range(1, 255)) + b"\x02\xff"),
    (bytes(range(2, 256)) + b"\x00", b"\xff" + bytes(range(2, 256)) + b"\x01\x01"),
    (bytes(range(3, 256)) + b"\x00\x01", b"\xfe" + bytes(range(3, 256)) + b"\x02\x01"),
]
BAUDS = (115200, 921600)
RATE_HZ = 120
BITS_PER_BYTE = 10  # 8N1: start, 8 data bits, stop


def sample_frames(rng, n):
    """n frames of every type with random contents: [(type, seq, payload)]."""
    makers = [
        lambda: link.pack_sensors(int(rng.integers(2**32)), rng.integers(0, 4096, 11).tolist()),
        lambda: link.pack_command(int(rng.integers(2**16)), rng.normal(size=2)),
        lambda: link.pack_telemetry(int(rng.integers(2**32)), rng.normal(size=2),
                                    rng.normal(size=3) * 10, int(rng.integers(10**5)),
                                    int(rng.integers(32)), int(rng.integers(2**16))),
        lambda: link.pack_chunk(192 * int(rng.integers(100)), 20000,
                                rng.integers(0, 256, int(rng.integers(1, 193))).astype(np.uint8)
                                .tobytes()),
        lambda: link.pack_start(rng.normal(size=2), rng.normal(size=3), rng.integers(1, 4096, 11),
                                12, "chain"),
        lambda: link.pack_ack(int(rng.integers(2**16))),
        lambda: link.pack_error(link.ERROR_UPLOAD, int(rng.integers(2**16)), "out of order"),
        lambda: link.pack_torque(bool(rng.integers(2))),
        lambda: link.pack_text("end of path"),
    ]
    types = [link.SENSORS, link.COMMAND, link.TELEMETRY, link.WEIGHTS, link.START, link.ACK,
             link.ERROR, link.TORQUE, link.STOP]
    out = []
    for i in range(n):
        j = int(rng.integers(len(makers)))
        out.append((types[j], i % 65536, makers[j]()))
    return out


# ------------------------------------------------------------------------ framing
@pytest.mark.parametrize("data, crc", CRC_CASES)
def test_crc16_ccitt_false_known_values(data, crc):
    assert link.crc16(data) == crc


@pytest.mark.parametrize("data, encoded", COBS_CASES)
def test_cobs_known_encodings(data, encoded):
    assert link.cobs_encode(data) == encoded
    assert link.cobs_decode(encoded) == data


def test_cobs_round_trips_random_data_without_zeros_out():
    rng = np.random.default_rng(0)
    for n in (0, 1, 2, 253, 254, 255, 507, 508, 509, 1000):
        for _ in range(20):
            # half zeros, half anything: both zero runs and long non-zero runs
            data = np.where(rng.random(n) < 0.3, 0, rng.integers(1, 256, n)).astype(np.uint8)
            if rng.random() < 0.3:
                data[:] = rng.integers(1, 256, n)
            enc = link.cobs_encode(data.tobytes())
            assert 0 not in enc
            assert len(enc) <= n + 1 + n // 254
            assert link.cobs_decode(enc) == data.tobytes()


def test_every_message_type_round_trips():
    u, y = (-1.2210196711820342, -0.8696845685634502), (8.9, -0.005, 8.01)
    assert link.unpack_sensors(link.pack_sensors(4_000_000_000, range(11))) == (
        4_000_000_000, tuple(range(11)))
    assert link.unpack_command(link.pack_command(65535, u)) == (65535, u)  # float64: exact
    k, ut, yt, us, flags, rej = link.unpack_telemetry(link.pack_telemetry(7, u, y, 1234, 9, 70000))
    assert (k, us, flags, rej) == (7, 1234, 9, 70000 - 65536)
    assert np.max(np.abs(np.array(ut + yt) - np.array(u + y))) < 1e-6  # float32
    assert link.unpack_chunk(link.pack_chunk(384, 999, b"abc")) == (384, 999, b"abc")
    u0, y0, mx, N, mode = link.unpack_start(link.pack_start(u, y, [4095.0] * 11, 12, "chain"))
    assert (u0, y0, mx, N, mode) == (u, y, (4095.0,) * 11, 12, "chain")
    assert link.unpack_ack(link.pack_ack(513)) == 513
    assert link.unpack_error(link.pack_error(3, 5, "x" * 99)) == (3, 5, "x" * link.TEXT_BYTES)
    assert link.unpack_torque(link.pack_torque(True)) and not link.unpack_torque(
        link.pack_torque(False))
    for msg_type, seq, payload in sample_frames(np.random.default_rng(1), 200):
        frame = link.encode(msg_type, seq, payload)
        assert frame[0] == 0 and frame[-1] == 0 and 0 not in frame[1:-1]
        assert len(frame) - 2 <= link.MAX_ENCODED_BYTES
        assert link.parse(frame[1:-1]) == (msg_type, seq, payload)


def test_decoder_takes_a_stream_in_random_pieces_and_rejects_only_garbage():
    rng = np.random.default_rng(2)
    frames = sample_frames(rng, 300)
    stream, garbage = bytearray(), 0
    for f in frames:
        if rng.random() < 0.1:  # garbage between frames: non-zero bytes, one piece each
            stream += rng.integers(1, 256, int(rng.integers(1, 40))).astype(np.uint8).tobytes()
            garbage += 1
        stream += link.encode(*f)
    cuts = np.sort(rng.choice(np.arange(1, len(stream)), 500, replace=False))
    dec = link.Decoder()
    got = []
    for piece in np.split(np.frombuffer(bytes(stream), np.uint8), cuts):
        got += dec.feed(piece.tobytes())
    assert got == frames
    assert dec.frames == len(frames) and dec.rejected_total() == garbage > 20


def test_every_single_byte_corruption_is_rejected():
    frame = link.encode(link.SENSORS, 77, link.pack_sensors(1234, [4095, 0, 17] + [512] * 8))
    body = frame[1:-1]
    reasons = {"crc": 0, "length": 0, "type": 0}
    for i in range(len(body)):
        for value in range(1, 256):  # a 0x00 would split the frame in two, not corrupt it
            if value == body[i]:
                continue
            with pytest.raises(link.FrameError) as e:
                link.parse(body[:i] + bytes([value]) + body[i + 1:])
            reasons[e.value.reason] += 1
    assert sum(reasons.values()) == len(body) * 254 and reasons["type"] == 0
    # a data byte changed fails the CRC; a COBS code byte changed mostly points past the
    # frame ("length"): this frame, full of zeros (0, 512 = 00 02), has 15 code bytes in 32
    assert reasons == {"crc": 4429, "length": 3699, "type": 0}, reasons


def test_decoder_counts_length_and_type_rejections():
    dec = link.Decoder()
    good = link.encode(link.ACK, 1, link.pack_ack(1))
    bad_type = link.encode(99, 2, b"")
    short = link.encode(link.COMMAND, 3, b"\x01\x02")  # a COMMAND needs 18 payload bytes
    overlong = b"\x00" + b"\x07" * (link.MAX_ENCODED_BYTES + 1) + b"\x00"
    assert dec.feed(bad_type + short + overlong + good) == [(link.ACK, 1, link.pack_ack(1))]
    assert dec.rejected == {"crc": 0, "length": 2, "type": 1}


def test_seq_newer_wraps_around():
    assert link.seq_newer(0, None) and link.seq_newer(1, 0) and link.seq_newer(0, 65535)
    assert link.seq_newer(32767, 0) and not link.seq_newer(32768, 0)
    assert not link.seq_newer(5, 5) and not link.seq_newer(4, 5)


def test_upload_takes_chunks_in_order_and_repeats_but_refuses_the_rest():
    up = link.Upload(max_bytes=10)
    assert up.add(1, link.pack_chunk(0, 7, b"abc")) and not up.complete()
    assert up.add(1, link.pack_chunk(0, 7, b"abc"))  # a retransmission: same seq
    assert not up.add(2, link.pack_chunk(6, 7, b"g"))  # a gap
    assert not up.add(2, link.pack_chunk(3, 8, b"def"))  # another total
    assert not up.add(2, link.pack_chunk(3, 7, b"defgh"))  # past the total
    assert up.add(2, link.pack_chunk(3, 7, b"defg")) and up.complete()
    assert bytes(up.data) == b"abcdefg"
    assert not up.add(3, link.pack_chunk(0, 11, b"x"))  # above max_bytes
    assert up.add(4, link.pack_chunk(0, 2, b"xy")) and bytes(up.data) == b"xy"  # a new upload


# ------------------------------------------------------------------------ sizes
def frame_bytes(msg_type):
    """Bytes on the wire of a frame of fixed size: 2 delimiters, COBS byte, header, CRC."""
    return len(link.encode(msg_type, 0, bytes(link.PAYLOAD_BYTES[msg_type][0])))


def test_the_size_table_in_docs_protocol_md_holds():
    up = frame_bytes(link.SENSORS)
    down = frame_bytes(link.COMMAND) + frame_bytes(link.TELEMETRY)
    assert (up, down) == (34, 65)
    text = (ROOT / "docs" / "protocol.md").read_text()
    for direction, n in (("host -> board", up), ("board -> host", down)):
        row = re.search(rf"^\| {direction} \|(.*)$", text, re.MULTILINE)
        assert row, f"no row '{direction}' in docs/protocol.md"
        cells = [c.strip() for c in row.group(1).split("|")]
        bits = n * BITS_PER_BYTE * RATE_HZ
        assert int(cells[0]) == n and int(cells[1].replace(",", "")) == bits, cells
        for cell, baud in zip(cells[2:4], BAUDS):
            assert cell == f"{100 * bits / baud:.1f} %", (cell, baud)


def test_the_upload_sentence_in_docs_protocol_md_holds():
    """Chunk and ACK sizes, chunks for the GRU's weights and the 20 s Eight, the largest
    path the board takes: recomputed from the formats, the files and config.py."""
    chunk = len(link.encode(link.WEIGHTS, 0, bytes(link.PAYLOAD_BYTES[link.WEIGHTS][1])))
    ack = frame_bytes(link.ACK)
    weights = (ROOT / "weights" / "gru.json").stat().st_size
    points = len(make("eight", np.zeros(3)).positions_mm)
    most = BOARD_MAX_UPLOAD_BYTES // 24  # points of 3 float64
    text = " ".join((ROOT / "docs" / "protocol.md").read_text().split())
    said = (f"An upload chunk is {chunk} bytes and its ACK {ack}: the GRU's weights "
            f"({weights:,} bytes) take {-(-weights // link.CHUNK_BYTES)} chunks, a 20 s Eight "
            f"({points:,} points of 3 float64, {24 * points:,} bytes) "
            f"{-(-24 * points // link.CHUNK_BYTES)}. The board takes uploads of up to "
            f"{BOARD_MAX_UPLOAD_BYTES:,} bytes (config.HIL_MAX_UPLOAD_BYTES), a path of "
            f"{most:,} points ({most / RATE_HZ:.1f} s at {RATE_HZ:g} Hz)")
    assert said in text, said

# ------------------------------------------------------------------------ MicroPython
MP_CHECK = """
import json, link
frames = json.loads(FRAMES)
stream = bytes(json.loads(STREAM))
dec = link.Decoder()
got = []
start = 0
for end in json.loads(CUTS) + [len(stream)]:
    got += dec.feed(stream[start:end])
    start = end
corrupt = link.Decoder()
for i, f in enumerate(frames):
    e = bytearray(link.encode(f[0], f[1], bytes(f[2])))
    j = 1 + i % (len(e) - 2)
    e[j] = 1 + e[j] % 255  # one byte of the body changed, never to or from 0x00
    corrupt.feed(bytes(e))
print(json.dumps({
    "crc": [link.crc16(bytes(d)) for d in json.loads(CRC_DATA)],
    "cobs": [list(link.cobs_encode(bytes(d))) for d in json.loads(COBS_DATA)],
    "cobs_back": [list(link.cobs_decode(link.cobs_encode(bytes(d))))
                  for d in json.loads(COBS_DATA)],
    "decoded": [[t, s, list(p)] for t, s, p in got],
    "rejected": dec.rejected, "accepted": dec.frames,
    "corrupt_rejected": corrupt.rejected, "corrupt_accepted": corrupt.frames,
    "encoded": [list(link.encode(f[0], f[1], bytes(f[2]))) for f in frames],
    "command": link.unpack_command(link.pack_command(3, [-1.2210196711820342, 0.1])),
    "start": link.unpack_start(link.pack_start([1.5, -2], [3, 4, 5], [4095] * 11, 12, "chain")),
}))
"""


def test_the_port_under_micropython_decodes_cpythons_bytes_and_encodes_the_same():
    assert PORT_LINK.read_text() == (ROOT / "nlsoft_min" / "link.py").read_text()
    rng = np.random.default_rng(3)
    frames = sample_frames(rng, 60)
    frames = [f for f in frames if f[0] != link.ERROR or rng.random() < 0.5]
    stream, garbage = bytearray(), 0
    for i, f in enumerate(frames):
        if i % 7 == 3:
            stream += b"\x13\x37\xff"
            garbage += 1
        stream += link.encode(*f)
    cuts = sorted(rng.choice(np.arange(1, len(stream)), 150, replace=False).tolist())
    cobs_data = [list(d) for d, _ in COBS_CASES]
    code = (MP_CHECK.replace("FRAMES", repr(json.dumps([[t, s, list(p)] for t, s, p in frames])))
            .replace("STREAM", repr(json.dumps(list(stream))))
            .replace("CUTS", repr(json.dumps(cuts)))
            .replace("CRC_DATA", repr(json.dumps([list(d) for d, _ in CRC_CASES])))
            .replace("COBS_DATA", repr(json.dumps(cobs_data))))
    out = json.loads(mpvm.run(code, {"/board/link.py": PORT_LINK.read_text()}).strip())
    assert out["crc"] == [crc for _, crc in CRC_CASES]
    assert out["cobs"] == [list(e) for _, e in COBS_CASES] and out["cobs_back"] == cobs_data
    assert out["decoded"] == [[t, s, list(p)] for t, s, p in frames]
    assert out["accepted"] == len(frames) and sum(out["rejected"].values()) == garbage
    assert out["corrupt_accepted"] == 0 and sum(out["corrupt_rejected"].values()) == len(frames)
    assert out["encoded"] == [list(link.encode(*f)) for f in frames]
    assert out["command"] == [3, [-1.2210196711820342, 0.1]]
    assert out["start"] == [[1.5, -2.0], [3.0, 4.0, 5.0], [4095.0] * 11, 12, "chain"]
