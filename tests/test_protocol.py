"""rig.hal.protocol: frame layout, CRC seeding, versioning, and property-based fuzzing of the decoder."""

from __future__ import annotations

import struct
import zlib

import pytest
from cobs import cobs
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rig.hal import protocol as p

ALL_MESSAGES: list[p.Message] = [
    p.Hello(),
    p.Info("cartrig-emu", 1000.0, 43958.9, -6.0, 6.0, 50, 5000),
    p.Configure(500.0, 80),
    p.Arm(),
    p.Disarm(),
    p.SampleMsg(12345, -678, 0x21, 2.5),
    p.CommandMsg(-3.25),
    p.FaultMsg(p.FaultCode.WATCHDOG, 51),
    p.Heartbeat(),
]


def _independent_crc_ok(body: bytes) -> bool:
    """The CRC rule of docs/protocol.md section 2, computed here from the spec, not from the module."""
    version, type_code = body[0], body[1]
    layout = p.LAYOUTS[p.MsgType(type_code)]
    tag = "any" if layout.frozen else f"v{version}"
    seed = zlib.crc32(f"cartrig/{tag}/{p.MsgType(type_code).name}/<BBIIQ/{layout.payload_format}".encode())
    return zlib.crc32(body[:-4], seed) == struct.unpack("<I", body[-4:])[0]


@pytest.mark.parametrize("msg", ALL_MESSAGES, ids=lambda m: type(m).__name__)
def test_every_message_round_trips_and_fits_a_usb_packet(msg: p.Message) -> None:
    wire = p.encode_frame(msg, seq=4_000_000_000, ack=17, time_us=2**40 + 3)
    assert wire[0] == 0 and wire[-1] == 0 and 0 not in wire[1:-1]
    assert len(wire) <= p.MAX_WIRE_FRAME
    frames = p.FrameDecoder().feed(wire)
    assert len(frames) == 1
    frame = frames[0]
    assert (frame.seq, frame.ack, frame.time_us, frame.version) == (4_000_000_000, 17, 2**40 + 3, 1)
    assert type(frame.msg) is type(msg)
    if isinstance(msg, p.SampleMsg | p.CommandMsg | p.FaultMsg | p.Configure):
        assert frame.msg == msg  # values chosen exactly representable in float32
    assert _independent_crc_ok(cobs.decode(wire[1:-1]))


def test_documented_sizes() -> None:
    """The body sizes of docs/protocol.md section 3."""
    sizes = {t.name: lay.body_size for t, lay in p.LAYOUTS.items()}
    assert sizes == {
        "HELLO": 22,
        "INFO": 54,
        "CONFIGURE": 28,
        "ARM": 22,
        "DISARM": 22,
        "SAMPLE": 36,
        "COMMAND": 26,
        "FAULT": 27,
        "HEARTBEAT": 22,
    }
    assert max(len(p.encode_frame(m, 1)) for m in ALL_MESSAGES) == 57


def test_seed_depends_on_layout_so_other_firmware_fails_the_crc() -> None:
    seeds = {p.LAYOUTS[t].seed(1) for t in p.MsgType}
    assert len(seeds) == len(p.MsgType)  # every type has its own seed
    body = bytearray(p.encode_body(p.CommandMsg(1.0), 5, 4))
    # A device of another version that uses the same bytes: rejected, not misparsed.
    body[0] = 2
    dec = p.FrameDecoder()
    assert dec.feed(p.wrap_body(bytes(body))) == []
    assert dec.crc_errors == 1
    # A flipped type byte (COMMAND -> HEARTBEAT would change the length; SAMPLE <-> ... ): rejected.
    sample = bytearray(p.encode_body(p.SampleMsg(1, 2, 0, 0.0), 1))
    sample[1] = p.MsgType.SAMPLE ^ 0x01
    assert dec.feed(p.wrap_body(bytes(sample))) == []
    assert dec.crc_errors == 2


def test_hello_and_info_are_frozen_across_versions() -> None:
    """Any host can read any device's INFO, to learn its version (docs/protocol.md section 4)."""
    wire = p.encode_frame(p.Info("future", 1000.0, 1.0, -1.0, 1.0, 5, 10), 1, 2, version=7)
    frames = p.FrameDecoder().feed(wire)
    assert len(frames) == 1 and frames[0].version == 7 and frames[0].msg.firmware == "future"
    with pytest.raises(ValueError, match="version 7"):
        p.encode_body(p.SampleMsg(0, 0, 0, 0.0), 1, version=7)


def test_a_corrupted_value_field_is_rejected() -> None:
    """The emulator's corruption: a 1000 V command with the CRC left as it was."""
    body = bytearray(p.encode_body(p.CommandMsg(1.0), 9, 8))
    struct.pack_into("<f", body, p.HEADER.size, 1000.0)
    dec = p.FrameDecoder()
    assert dec.feed(p.wrap_body(bytes(body))) == []
    assert dec.crc_errors == 1 and dec.frames == 0


def test_values_the_layout_cannot_carry_are_refused() -> None:
    for bad in (float("nan"), float("inf"), 1e39):
        with pytest.raises(ValueError, match="voltage"):
            p.encode_body(p.CommandMsg(bad), 1)
    with pytest.raises(ValueError):
        p.encode_body(p.SampleMsg(2**31, 0, 0, 0.0), 1)


def test_receive_buffer_is_capped_and_resyncs() -> None:
    dec = p.FrameDecoder()
    valid = p.encode_frame(p.SampleMsg(1, 2, 0, 0.5), 3)
    assert dec.feed(b"\x01" * 10_000) == []
    assert dec.splitter.pending == 0 and dec.overflows == 1
    assert dec.feed(b"\x02" * 500 + valid) == [p.FrameDecoder().feed(valid)[0]]
    assert dec.overflows == 1  # still the same over-long chunk until the delimiter


def test_split_across_reads_and_empty_chunks() -> None:
    dec = p.FrameDecoder()
    wire = p.encode_frame(p.CommandMsg(2.0), 11, 10) * 3
    out = []
    for i in range(len(wire)):
        out += dec.feed(wire[i : i + 1])
    assert [f.seq for f in out] == [11, 11, 11]
    assert dec.crc_errors == dec.cobs_errors == 0


def test_seq_distance_wraps() -> None:
    assert p.seq_distance(2, 0xFFFFFFFF) == 3
    assert p.seq_distance(5, 5) == 0


# ---- property-based fuzzing ---------------------------------------------------------------------

_messages = st.one_of(
    st.builds(p.CommandMsg, st.floats(-6, 6, width=32)),
    st.builds(
        p.SampleMsg,
        st.integers(-(2**31), 2**31 - 1),
        st.integers(-(2**31), 2**31 - 1),
        st.integers(0, 0xFFFF),
        st.floats(-6, 6, width=32),
    ),
    st.builds(p.Configure, st.floats(1, 5000, width=32), st.integers(0, 0xFFFF)),
    st.builds(p.FaultMsg, st.integers(0, 255), st.integers(0, 2**32 - 1)),
    st.sampled_from([p.Hello(), p.Arm(), p.Disarm(), p.Heartbeat()]),
)
_frames = st.builds(
    lambda m, s, a, t: p.Frame(m, s, a, t),
    _messages,
    st.integers(0, 2**32 - 1),
    st.integers(0, 2**32 - 1),
    st.integers(0, 2**64 - 1),
)


def _wire(frame: p.Frame) -> bytes:
    return p.encode_frame(frame.msg, frame.seq, frame.ack, frame.time_us)


@settings(max_examples=400, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.binary(max_size=300), max_size=8))
def test_arbitrary_bytes_never_raise_and_every_frame_passes_its_crc(chunks: list[bytes]) -> None:
    dec = p.FrameDecoder()
    for chunk in chunks:
        for frame in dec.feed(chunk):
            body = p.encode_body(frame.msg, frame.seq, frame.ack, frame.time_us, frame.version)
            assert _independent_crc_ok(body)
    assert dec.splitter.pending <= p.MAX_CHUNK


@settings(max_examples=300, suppress_health_check=[HealthCheck.too_slow])
@given(
    st.lists(st.tuples(_frames, st.booleans(), st.integers(0, 60), st.integers(1, 255)), min_size=1, max_size=10),
    st.binary(max_size=80),
)
def test_damaged_streams_yield_only_frames_that_were_sent(
    items: list[tuple[p.Frame, bool, int, int]], garbage: bytes
) -> None:
    """Valid frames, some with one byte flipped, between garbage: only undamaged sent frames come out."""
    stream = bytearray(garbage)
    intact: list[p.Frame] = []
    for frame, damage, pos, xor in items:
        wire = bytearray(_wire(frame))
        if damage:
            i = 1 + pos % (len(wire) - 2)
            flipped = wire[i] ^ xor
            wire[i] = flipped if flipped else 0x01 ^ wire[i] or 0x02
        else:
            intact.append(frame)
        stream += wire
    out = p.FrameDecoder().feed(bytes(stream))
    for frame in out:
        body = p.encode_body(frame.msg, frame.seq, frame.ack, frame.time_us)
        assert _independent_crc_ok(body)
    sent = [_wire(f) for f, _d, _p, _x in items]
    assert all(_wire(f) in sent for f in out)
    for frame in intact:
        assert any(_wire(f) == _wire(frame) for f in out)


@settings(max_examples=400, suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(max_size=500), _frames)
def test_after_garbage_the_next_valid_frame_is_decoded(garbage: bytes, frame: p.Frame) -> None:
    dec = p.FrameDecoder()
    dec.feed(garbage)
    out = dec.feed(_wire(frame))
    assert len(out) == 1
    assert _wire(out[0]) == _wire(frame)


def test_decoder_marks_say_which_errors_came_before_each_frame() -> None:
    """The serial backend uses the marks to leave stale frames before a session's INFO out of its counters."""
    good = p.encode_frame(p.Heartbeat(), 1)
    bad = bytearray(p.encode_frame(p.Heartbeat(), 2))
    bad[3] ^= 0xFF  # the CRC no longer matches
    decoder = p.FrameDecoder()
    frames = decoder.feed(bytes(bad) + good + bytes(bad) + bytes(bad) + good)
    assert [f.seq for f in frames] == [1, 1]
    assert decoder.marks == [(1, 1, 0), (2, 3, 0)]
    assert decoder.crc_errors == 3
