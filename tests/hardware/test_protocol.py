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


def test_version_3_hello_reply_carries_the_controller_hash():
    r = P.HelloReply(3, 1, 2, 12, 86400, -2048, 2047, 5000, 500, 50000, 5, 2441, "board", 100,
                     0x0123456789ABCDEF)
    packed = r.pack()
    assert len(packed) == 29 + 2 + 8 + len("board")
    assert P.HelloReply.unpack(packed) == r
    v2 = P.HelloReply(2, 1, 2, 12, 86400, -2048, 2047, 5000, 500, 50000, 1, 2441, "b", 100,
                      0x55)
    assert P.HelloReply.unpack(v2.pack()).controller_hash == 0  # not carried in version 2
    with pytest.raises(RigError, match="HELLO reply must be at least 39 bytes, got 31"):
        P.HelloReply.unpack(packed[:31])


@settings(max_examples=100, deadline=None)
@given(n=st.integers(1, 4), data=st.data())
def test_on_board_payloads_round_trip(n, data):
    i32 = st.integers(-(2**31), 2**31 - 1)
    target = tuple(data.draw(st.lists(i32, min_size=n, max_size=n)))
    travel = data.draw(st.none() | st.lists(st.tuples(i32, i32), min_size=n, max_size=n))
    arm = P.Arm(target, data.draw(st.integers(0, 2**32 - 1)), data.draw(st.integers(0, 65535)),
                data.draw(st.integers(0, 65535)), data.draw(st.integers(0, 65535)),
                None if travel is None else tuple(travel))
    assert P.Arm.unpack(arm.pack(), n) == arm
    counts = tuple(data.draw(st.lists(st.integers(0, 2**32 - 1), min_size=n, max_size=n)))
    s = P.SampleFrame(data.draw(st.integers(0, 2**32 - 1)), 7, 1, 0, 0, counts, (-1300, 5))
    assert P.SampleFrame.unpack(s.pack(), n, 2) == s
    assert P.Ack.unpack(P.Ack(9, True).pack()) == P.Ack(9, True)
    assert [P.signed32(c) for c in counts] == [c - 2**32 if c >= 2**31 else c for c in counts]


def test_on_board_payload_errors():
    with pytest.raises(RigError, match="ARM payload must be 19 bytes for 2 counters, got 3"):
        P.Arm.unpack(b"\x00ab", 2)
    with pytest.raises(RigError, match="ARM payload must be 35 bytes"):  # travel flag set
        P.Arm.unpack(b"\x01" + bytes(18), 2)
    with pytest.raises(RigError, match="a SAMPLE for 2 counters and 1 D/A channels must be 21"):
        P.SampleFrame.unpack(bytes(20), 2, 1)
    with pytest.raises(RigError, match="ACK payload must be 5 bytes, got 4"):
        P.Ack.unpack(bytes(4))
    assert P.MsgType.name(P.MsgType.SAMPLE) == "SAMPLE" and P.MsgType.name(0x88) == "ARM reply"


def test_the_documented_on_board_frames_say_what_the_table_says():
    from pathlib import Path

    doc = (Path(__file__).parents[2] / "docs" / "rig-protocol.md").read_text()
    rows = dict(re.findall(r"^\| ([^|]+) \| `((?:[0-9a-f]{2} ?)+)` \|$", doc, re.M))
    (arm,) = [P.FrameDecoder().feed(bytes.fromhex(v))[0] for k, v in rows.items()
              if k.startswith("ARM, seq 4")]
    assert P.Arm.unpack(arm.payload, 2) == P.Arm((3000, 1000), 600, 25, 2, 50, None)
    (sample,) = [P.FrameDecoder().feed(bytes.fromhex(v))[0] for k, v in rows.items()
                 if k.startswith("SAMPLE 0")]
    assert P.SampleFrame.unpack(sample.payload, 2, 1) == P.SampleFrame(0, 13, 0, 0, 0, (0, 0),
                                                                      (-1300,))
