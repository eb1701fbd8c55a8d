"""Frames, CRC-16 and payloads of the wire protocol."""

from __future__ import annotations

import re

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from deadbeat.errors import RigError
from deadbeat.hardware import _protocol as P


def test_crc16_ccitt_false_check_value():
    # the catalogue's check value of CRC-16/CCITT-FALSE
    assert P.crc16(b"123456789") == 0x29B1


def test_frame_layout():
    f = P.encode_frame(P.MsgType.EXCHANGE, 0x12, b"\x01\x02")
    assert f[:2] == b"\xa5\x5a" and f[2:5] == bytes([0x02, 0x12, 2]) and f[5:7] == b"\x01\x02"
    assert int.from_bytes(f[7:], "big") == P.crc16(f[2:7])


@settings(max_examples=50, deadline=None)
@given(frames=st.lists(st.tuples(st.integers(0, 255), st.integers(0, 255),
                                 st.binary(max_size=40)), min_size=1, max_size=5),
       junk=st.binary(max_size=12), cut=st.integers(0, 400))
def test_decoder_round_trip_in_any_chunks_after_junk(frames, junk, cut):
    wire = junk.replace(b"\xa5", b"") + b"".join(P.encode_frame(*f) for f in frames)
    d = P.FrameDecoder()
    cut = min(cut, len(wire))
    got = d.feed(wire[:cut]) + d.feed(wire[cut:])
    assert [(g.type, g.seq, g.payload) for g in got] == [tuple(f) for f in frames]
    assert all(g.crc_ok for g in got)


def test_decoder_flags_a_bad_checksum():
    f = bytearray(P.encode_frame(P.MsgType.READ, 3, b"xyz"))
    f[6] ^= 0x01
    (g,) = P.FrameDecoder().feed(bytes(f))
    assert not g.crc_ok and g.crc_expected != g.crc_received


def test_payload_round_trips():
    h = P.Hello(1, 5000, 200)
    assert P.Hello.unpack(h.pack()) == h
    r = P.HelloReply(1, 1, 2, 12, 86400, -2048, 2047, 5000, 500, 50000, 2, 2441, "simrig")
    assert P.HelloReply.unpack(r.pack()) == r
    c = P.CountsReply.unpack(P.CountsReply.pack_values(7, 2, [4095, 0]), 2)
    assert c == P.CountsReply(7, 2, (4095, 0))
    s = P.StatusReply.unpack(P.StatusReply.pack_values(1, 2, 3, 4, [-5]), 1)
    assert s == P.StatusReply(1, 2, 3, 4, (-5,))
    assert P.unpack_command(P.pack_command([-2048])) == (-2048,)


def test_payload_errors():
    with pytest.raises(RigError, match=r"HELLO must start with b'DBRG'"):
        P.Hello.unpack(b"XXXX" + bytes(7))
    with pytest.raises(RigError, match="HELLO payload must be 11 bytes, got 3"):
        P.Hello.unpack(b"abc")
    with pytest.raises(RigError, match="a COUNTS reply for 2 counters must be 9 bytes, got 4"):
        P.CountsReply.unpack(b"abcd", 2)
    with pytest.raises(RigError, match="at most 255 bytes"):
        P.encode_frame(1, 1, bytes(256))
    assert P.MsgType.name(0x82) == "EXCHANGE reply" and P.MsgType.name(0x7F) == "ERROR"


def test_decoder_says_how_many_bytes_it_still_needs():
    f = P.encode_frame(P.MsgType.READ, 3, b"abcd")  # 2 + 3 + 4 + 2 = 11 bytes
    d = P.FrameDecoder()
    assert d.needed() == 7  # the shortest frame
    assert d.feed(f[:3]) == [] and d.needed() == 4
    assert d.feed(f[3:6]) == [] and d.needed() == 5  # the length byte is in: 11 - 6
    assert d.feed(f[6:10]) == [] and d.needed() == 1
    assert len(d.feed(f[10:])) == 1 and d.needed() == 7


def test_version_2_payloads_round_trip():
    r = P.HelloReply(2, 1, 2, 12, 86400, -2048, 2047, 5000, 500, 50000, 1, 2441, "simrig", 100)
    packed = r.pack()
    assert len(packed) == 29 + 2 + len("simrig")  # version 2 adds watchdog_ms u16
    assert P.HelloReply.unpack(packed) == r
    v1 = P.HelloReply(1, 1, 2, 12, 86400, -2048, 2047, 5000, 500, 50000, 1, 2441, "simrig")
    assert len(v1.pack()) == 29 + len("simrig") and P.HelloReply.unpack(v1.pack()) == v1
    with pytest.raises(RigError, match="HELLO reply must be at least 31 bytes, got 30"):
        P.HelloReply.unpack(packed[:30])
    wide = P.CountsReply.pack_values(7, 0, [2**32 - 6, 5], 32)
    assert P.CountsReply.unpack(wide, 2, 32) == P.CountsReply(7, 0, (2**32 - 6, 5))
    with pytest.raises(RigError, match="a COUNTS reply for 2 counters must be 13 bytes, got 9"):
        P.CountsReply.unpack(P.CountsReply.pack_values(7, 0, [1, 2]), 2, 32)
    assert (P.counts_width(1), P.counts_width(2)) == (16, 32)


def test_the_documented_example_frames_decode():
    from pathlib import Path

    doc = Path(__file__).parents[2] / "docs" / "rig-protocol.md"
    rows = re.findall(r"^\| ([^|]+) \| `((?:[0-9a-f]{2} ?)+)` \|$", doc.read_text(), re.M)
    assert len(rows) >= 6
    for what, hexes in rows:
        (frame,) = P.FrameDecoder().feed(bytes.fromhex(hexes))
        assert frame.crc_ok, what
        if what.startswith("HELLO,"):
            hello = P.Hello.unpack(frame.payload)
            assert f"version {hello.version}" in what and hello.dt_us == 5000
        if "its reply in version 2" in what:
            c = P.CountsReply.unpack(frame.payload, 2, 32)
            signed = [v - 2**32 if v >= 2**31 else v for v in c.raw]
            assert signed == [-6, -2]
