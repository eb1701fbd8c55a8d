"""The rig wire protocol (``docs/rig-protocol.md``): framing, handshake, CRC-16, messages.

Every frame, in both directions::

    0xA5 0x5A | type (u8) | seq (u8) | len (u8) | payload (len bytes) | crc (u16, big-endian)

The CRC is CRC-16/CCITT-FALSE (polynomial 0x1021, initial value 0xFFFF, no
reflection, no final XOR; ``binascii.crc_hqx(data, 0xFFFF)``) over the bytes
from ``type`` to the end of the payload. All numbers are big-endian. A reply
carries the request's sequence number; a request that repeats the sequence
number and type of the previous one is a retry, and the board answers it with
the reply it already sent, without executing it again.

Three versions: 1 carries the board's raw 12-bit counters, 2 carries 32-bit
counts that the board extends at every sample tick, so that a host that reads
late never loses a wrap, and says in HELLO which watchdog time it armed; 3 (the
present one) adds the on-board move (ARM, SAMPLE, ACK: the board runs the
exported controller in its sample interrupt and streams the samples back) and
the hash of the board's controller in the HELLO reply. A board answers a HELLO
in the version the host asked for, or ERROR 1 when it does not speak it; the
host then tries the older version.
"""

from __future__ import annotations

import binascii
import struct
from dataclasses import dataclass

from ..errors import RigError

__all__ = [
    "PROTOCOL_VERSION",
    "PROTOCOL_VERSIONS",
    "WIDE_COUNTER_BITS",
    "MIN_FRAME",
    "MAX_WATCHDOG_MS",
    "MAGIC",
    "SYNC",
    "Frame",
    "FrameDecoder",
    "encode_frame",
    "crc16",
    "MsgType",
    "Status",
    "ErrorCode",
    "Hello",
    "HelloReply",
    "CountsReply",
    "StatusReply",
    "counts_width",
    "MAX_PAYLOAD",
    "ON_BOARD_VERSION",
    "Arm",
    "Ack",
    "SampleFrame",
    "End",
    "SAMPLE_HISTORY",
    "signed32",
]

#: The newest protocol version this implementation speaks (host and emulator).
PROTOCOL_VERSION = 3
#: Every version it speaks, newest first: a host offers them in this order.
PROTOCOL_VERSIONS = (3, 2, 1)
#: The version that brought the on-board move (ARM, SAMPLE, ACK, the controller's hash).
ON_BOARD_VERSION = 3
#: Width of the counts in a version-2 COUNTS reply: the board extends its hardware counters
#: at every tick, so 2**31 counts (24,855 revolutions at 86,400 counts) pass before a wrap.
WIDE_COUNTER_BITS = 32
#: First bytes of a HELLO payload.
MAGIC = b"DBRG"
#: Start of every frame.
SYNC = b"\xa5\x5a"
#: Largest payload a frame can carry (``len`` is one byte).
MAX_PAYLOAD = 255
#: The longest watchdog a HELLO can ask for, ms (``watchdog_ms`` is a u16).
MAX_WATCHDOG_MS = 0xFFFF
#: The shortest frame: sync, type, seq, len and CRC with no payload.
MIN_FRAME = 7
_HEADER = struct.Struct(">BBB")  # type, seq, len


class MsgType:
    """Frame types. Replies are ``0x80 | request``; ``ERROR`` answers any request."""

    HELLO = 0x01
    EXCHANGE = 0x02
    READ = 0x03
    ZERO = 0x04
    SAFE = 0x05
    STATUS = 0x06
    BYE = 0x07
    ARM = 0x08  # version 3: arm an on-board move
    ACK = 0x09  # version 3: samples received (not answered)
    REPLY = 0x80
    ERROR = 0x7F
    SAMPLE = 0x90  # version 3: one sample of an on-board move, sent by the board unasked

    NAMES = {0x01: "HELLO", 0x02: "EXCHANGE", 0x03: "READ", 0x04: "ZERO", 0x05: "SAFE",
             0x06: "STATUS", 0x07: "BYE", 0x08: "ARM", 0x09: "ACK", 0x7F: "ERROR"}

    @classmethod
    def name(cls, t: int) -> str:
        if t == cls.SAMPLE:
            return "SAMPLE"
        base = cls.NAMES.get(t & 0x7F if t != cls.ERROR else t, f"0x{t:02x}")
        return f"{base} reply" if t & 0x80 else base


class Status:
    """Bits of the status byte in COUNTS and STATUS replies."""

    WATCHDOG = 0x01  # the watchdog commanded 0 since the last report
    LATE = 0x02  # a sample tick passed with no command from the host (clocked boards)
    SAFE = 0x04  # the command now held is 0 because of SAFE, the watchdog or a reset


class ErrorCode:
    """Codes of an ERROR reply."""

    VERSION = 1  # the board does not speak the host's protocol version
    FRAME = 2  # unknown type or wrong payload length
    COMMAND = 3  # command outside the DAC range
    NOT_READY = 4  # a request before HELLO
    SAMPLE_TIME = 5  # sample period outside the board's range
    BUSY = 6  # another host holds the board (the emulator on TCP); try again later
    ON_BOARD = 7  # version 3: no on-board controller, or an on-board move is running

    NAMES = {1: "version", 2: "frame", 3: "command", 4: "not-ready", 5: "sample-time",
             6: "busy", 7: "on-board"}


class End:
    """How an on-board move ended (a SAMPLE's ``end`` byte; 0 while it runs)."""

    RUNNING = 0
    SETTLED = 1  # settled for settle_samples in a row
    DONE = 2  # max_samples ran
    TRAVEL = 3  # a counter left the travel limit (detail: which)
    WATCHDOG = 4  # the host fell silent
    SAFE = 5  # the host sent SAFE, BYE or HELLO
    CONTROLLER = 6  # the controller's step failed (detail: its return code)
    BEHIND = 7  # the host acknowledged too few samples to keep up

#: Samples of an on-board move a board keeps to send again (ACK with resend).
SAMPLE_HISTORY = 64


def crc16(data: bytes) -> int:
    """CRC-16/CCITT-FALSE of ``data``.

    Examples
    --------
    >>> hex(crc16(b"123456789"))
    '0x29b1'
    """
    return binascii.crc_hqx(data, 0xFFFF)


def encode_frame(msg_type: int, seq: int, payload: bytes = b"") -> bytes:
    """One frame on the wire."""
    if len(payload) > MAX_PAYLOAD:
        raise RigError(f"a frame payload holds at most {MAX_PAYLOAD} bytes, got {len(payload)}")
    body = _HEADER.pack(msg_type, seq & 0xFF, len(payload)) + payload
    return SYNC + body + crc16(body).to_bytes(2, "big")


@dataclass(frozen=True)
class Frame:
    """A decoded frame (``crc_ok`` false when the checksum did not match)."""

    type: int
    seq: int
    payload: bytes
    crc_ok: bool = True
    crc_expected: int = 0
    crc_received: int = 0


class FrameDecoder:
    """Incremental decoder: ``feed(bytes)`` returns the complete frames found so far.

    Bytes before a sync pattern are skipped (``skipped`` counts them). A frame
    whose checksum fails is returned with ``crc_ok=False``, so that the caller
    can say so, and the decoder resynchronizes at the next byte after that
    frame's sync: a false header (an ``A5 5A`` in line noise) swallows none of
    the frames behind it. While a header waits for more bytes than have come,
    a complete frame with a valid checksum that starts after it marks it as
    false (``false_headers`` counts them) and decoding goes on from there, so
    that a false header claiming 255 payload bytes does not hold back the
    frames that follow it.

    Examples
    --------
    >>> d = FrameDecoder()
    >>> noise = b"\\xa5\\x5a\\x02\\x09\\xff"  # a false header claiming 255 bytes
    >>> frames = d.feed(noise + encode_frame(MsgType.READ, 7) + encode_frame(MsgType.READ, 8))
    >>> [(f.seq, f.crc_ok) for f in frames], d.false_headers
    ([(7, True), (8, True)], 1)
    """

    def __init__(self) -> None:
        self._buf = bytearray()
        self.skipped = 0
        self.false_headers = 0

    def needed(self, expect: tuple[frozenset, int] | None = None) -> int:
        """Bytes to read next so as not to wait past the end of any frame that may be coming.

        The fewest bytes that complete a header or a frame at any sync pattern in the
        buffer, or that make up the shortest frame; at least 1. With ``expect``
        (the frame types and the sequence number of the reply awaited), a first
        header that matches them is taken as real and its frame read whole.
        """
        buf = self._buf
        i = buf.find(SYNC)
        if expect is not None and i >= 0 and len(buf) - i >= 5 and (
                buf[i + 2] in expect[0] and buf[i + 3] == expect[1]):
            return max(1, 5 + buf[i + 4] + 2 - (len(buf) - i))
        best = MIN_FRAME - 1 if buf.endswith(SYNC[:1]) else MIN_FRAME
        while i >= 0:
            have = len(buf) - i
            missing = MIN_FRAME - have if have < 5 else 5 + buf[i + 4] + 2 - have
            if missing > 0:
                best = min(best, missing)
            i = buf.find(SYNC, i + 1)
        return max(1, best)

    def _valid_frame_after(self, start: int) -> int | None:
        """Where the first complete frame with a valid checksum after ``start`` begins."""
        buf = self._buf
        j = buf.find(SYNC, start + 1)
        while j >= 0 and len(buf) - j >= MIN_FRAME:
            end = j + 5 + buf[j + 4] + 2
            if end <= len(buf) and crc16(bytes(buf[j + 2 : end - 2])) == int.from_bytes(
                buf[end - 2 : end], "big"
            ):
                return j
            j = buf.find(SYNC, j + 1)
        return None

    def feed(self, data: bytes) -> list[Frame]:
        self._buf.extend(data)
        frames: list[Frame] = []
        buf = self._buf
        while True:
            i = buf.find(SYNC)
            if i < 0:
                keep = 1 if buf.endswith(SYNC[:1]) else 0
                self.skipped += len(buf) - keep
                del buf[: len(buf) - keep]
                break
            if i:
                self.skipped += i
                del buf[:i]
            if len(buf) < 5:
                break
            length = buf[4]
            end = 5 + length + 2
            if len(buf) < end:
                later = self._valid_frame_after(0)
                if later is None:
                    break  # wait for the rest of this frame
                self.false_headers += 1
                self.skipped += later
                del buf[:later]
                continue
            body = bytes(buf[2 : 5 + length])
            got = int.from_bytes(buf[5 + length : end], "big")
            want = crc16(body)
            frames.append(Frame(body[0], body[1], body[3:], got == want, want, got))
            if got == want:
                del buf[:end]
            else:  # resynchronize at the next byte: this header may be line noise
                self.skipped += 1
                del buf[:1]
        return frames


# Payloads ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class Hello:
    """HELLO: ``magic[4] version:u8 dt_us:u32 watchdog_ms:u16`` (the same in versions 1 and 2)."""

    version: int
    dt_us: int
    watchdog_ms: int

    _S = struct.Struct(">4sBIH")

    def pack(self) -> bytes:
        return self._S.pack(MAGIC, self.version, self.dt_us, self.watchdog_ms)

    @classmethod
    def unpack(cls, payload: bytes) -> Hello:
        if len(payload) != cls._S.size:
            raise RigError(f"HELLO payload must be {cls._S.size} bytes, got {len(payload)}")
        magic, version, dt_us, wd = cls._S.unpack(payload)
        if magic != MAGIC:
            raise RigError(f"HELLO must start with {MAGIC!r}, got {magic!r}")
        return cls(version, dt_us, wd)


@dataclass(frozen=True)
class HelloReply:
    """HELLO reply: the board's description.

    ``version:u8 n_dac:u8 n_counters:u8 counter_bits:u8 counts_per_rev:u32
    dac_min:i16 dac_max:i16 dt_us:u32 dt_min_us:u32 dt_max_us:u32 flags:u8
    volts_per_count_uV:u32``, from version 2 then ``watchdog_ms:u16`` (the watchdog
    time the board armed), in version 3 then ``controller_hash:u64`` (0: no on-board
    controller), then ``name:utf-8`` (flags: bit 0 clocked, bit 1 lock-step, bit 2
    on-board controller). ``counter_bits`` is the width of the board's hardware
    counters in every version; from version 2 they are sent extended to
    :data:`WIDE_COUNTER_BITS`.
    """

    version: int
    n_dac: int
    n_counters: int
    counter_bits: int
    counts_per_rev: int
    dac_min: int
    dac_max: int
    dt_us: int
    dt_min_us: int
    dt_max_us: int
    flags: int
    volts_per_count_uv: int
    name: str
    watchdog_ms: int = 0  # from version 2; 0: not said (version 1)
    controller_hash: int = 0  # version 3; 0: no on-board controller (or not said)

    _S = struct.Struct(">BBBBIhhIIIBI")
    _S2 = struct.Struct(">H")  # version 2: watchdog_ms
    _S3 = struct.Struct(">Q")  # version 3: controller_hash
    CLOCKED = 0x01
    LOCKSTEP = 0x02
    ON_BOARD = 0x04

    def pack(self) -> bytes:
        head = self._S.pack(
            self.version, self.n_dac, self.n_counters, self.counter_bits, self.counts_per_rev,
            self.dac_min, self.dac_max, self.dt_us, self.dt_min_us, self.dt_max_us, self.flags,
            self.volts_per_count_uv,
        )
        if self.version >= 2:
            head += self._S2.pack(min(self.watchdog_ms, 0xFFFF))
        if self.version >= 3:
            head += self._S3.pack(self.controller_hash)
        return head + self.name.encode("utf-8")[: MAX_PAYLOAD - len(head)]

    @classmethod
    def unpack(cls, payload: bytes) -> HelloReply:
        version = payload[0] if payload[:1] else 0
        base = cls._S.size
        size = base + (cls._S2.size if version >= 2 else 0) + (cls._S3.size if version >= 3
                                                                 else 0)
        if len(payload) < size:
            raise RigError(f"HELLO reply must be at least {size} bytes, got {len(payload)}")
        fields = cls._S.unpack(payload[:base])
        watchdog = cls._S2.unpack(payload[base : base + 2])[0] if version >= 2 else 0
        digest = cls._S3.unpack(payload[base + 2 : base + 10])[0] if version >= 3 else 0
        name = payload[size:].decode("utf-8", errors="replace")
        return cls(*fields, name, watchdog, digest)


@dataclass(frozen=True)
class CountsReply:
    """EXCHANGE and READ reply: ``tick:u32 status:u8`` then one counter per channel.

    The counters are ``u16`` raw hardware values in version 1 and ``u32`` counts
    extended by the board (modulo 2**32) in version 2: ``width`` is 16 or 32.
    """

    tick: int
    status: int
    raw: tuple[int, ...]

    @staticmethod
    def pack_values(tick: int, status: int, raw, width: int = 16) -> bytes:
        code = "H" if width == 16 else "I"
        return struct.pack(f">IB{len(raw)}{code}", tick & 0xFFFFFFFF, status, *raw)

    @classmethod
    def unpack(cls, payload: bytes, n: int, width: int = 16) -> CountsReply:
        size = 5 + width // 8 * n
        if len(payload) != size:
            raise RigError(f"a COUNTS reply for {n} counters must be {size} bytes, "
                           f"got {len(payload)}")
        code = "H" if width == 16 else "I"
        tick, status, *raw = struct.unpack(f">IB{n}{code}", payload)
        return cls(tick, status, tuple(raw))


@dataclass(frozen=True)
class StatusReply:
    """STATUS reply: ``tick:u32 exchanges:u32 watchdog_trips:u16 status:u8 command:i16 * n``."""

    tick: int
    exchanges: int
    watchdog_trips: int
    status: int
    command: tuple[int, ...]

    @staticmethod
    def pack_values(tick, exchanges, trips, status, command) -> bytes:
        return struct.pack(f">IIHB{len(command)}h", tick & 0xFFFFFFFF, exchanges & 0xFFFFFFFF,
                           min(trips, 0xFFFF), status, *command)

    @classmethod
    def unpack(cls, payload: bytes, n: int) -> StatusReply:
        size = 11 + 2 * n
        if len(payload) != size:
            raise RigError(f"a STATUS reply for {n} channel(s) must be {size} bytes, "
                           f"got {len(payload)}")
        tick, exchanges, trips, status, *cmd = struct.unpack(f">IIHB{n}h", payload)
        return cls(tick, exchanges, trips, status, tuple(cmd))


def counts_width(version: int) -> int:
    """Bits per counter in the COUNTS replies of a protocol version (16 in 1, 32 from 2)."""
    return 16 if version < 2 else WIDE_COUNTER_BITS


def pack_command(dac) -> bytes:
    """An EXCHANGE payload: one i16 per D/A channel."""
    values = [int(v) for v in dac]
    return struct.pack(f">{len(values)}h", *values)


def unpack_command(payload: bytes) -> tuple[int, ...]:
    if len(payload) % 2:
        raise RigError(f"an EXCHANGE payload holds i16 values, got {len(payload)} bytes")
    return struct.unpack(f">{len(payload) // 2}h", payload)


def pack_error(code: int, message: str) -> bytes:
    return bytes([code]) + message.encode("utf-8")[: MAX_PAYLOAD - 1]


def unpack_error(payload: bytes) -> tuple[int, str]:
    if not payload:
        return 0, "(no message)"
    return payload[0], payload[1:].decode("utf-8", errors="replace")


def signed32(value: int) -> int:
    """A u32 on the wire read as the signed count it carries (two's complement)."""
    value &= 0xFFFFFFFF
    return value - (1 << 32) if value >= 1 << 31 else value


@dataclass(frozen=True)
class Arm:
    """ARM (version 3): arm an on-board move.

    ``flags:u8 max_samples:u32 tol:u16 rate_tol:u16 settle_samples:u16 target:i32 * n``
    and, with flags bit 0, the travel limit ``low:i32 * n high:i32 * n``. The board
    answers ``tick:u32`` (its tick at arming) and streams SAMPLE frames from the next
    tick (sample 0: the counts then; a lock-step board: the counts at arming).
    """

    target: tuple[int, ...]
    max_samples: int
    tol: int
    rate_tol: int
    settle_samples: int
    travel: tuple[tuple[int, int], ...] | None = None

    _HEAD = struct.Struct(">BIHHH")
    TRAVEL = 0x01

    def pack(self) -> bytes:
        n = len(self.target)
        flags = self.TRAVEL if self.travel is not None else 0
        out = self._HEAD.pack(flags, self.max_samples, self.tol, self.rate_tol,
                              self.settle_samples) + struct.pack(f">{n}i", *self.target)
        if self.travel is not None:
            out += struct.pack(f">{n}i", *(lo for lo, _ in self.travel))
            out += struct.pack(f">{n}i", *(hi for _, hi in self.travel))
        return out

    @classmethod
    def unpack(cls, payload: bytes, n: int) -> Arm:
        flags = payload[0] if payload else 0
        size = cls._HEAD.size + 4 * n * (3 if flags & cls.TRAVEL else 1)
        if len(payload) != size:
            raise RigError(f"ARM payload must be {size} bytes for {n} counters, got "
                           f"{len(payload)}")
        flags, max_samples, tol, rate_tol, settle = cls._HEAD.unpack(payload[: cls._HEAD.size])
        values = struct.unpack(f">{(size - cls._HEAD.size) // 4}i", payload[cls._HEAD.size :])
        travel = None
        if flags & cls.TRAVEL:
            travel = tuple(zip(values[n : 2 * n], values[2 * n :], strict=True))
        return cls(tuple(values[:n]), max_samples, tol, rate_tol, settle, travel)


@dataclass(frozen=True)
class Ack:
    """ACK (version 3, not answered): ``next:u32 flags:u8``.

    The host has every sample before ``next``; with flags bit 0 it asks for the
    samples from ``next`` on again (a frame lost or garbled on the line).
    """

    next: int
    resend: bool = False

    _S = struct.Struct(">IB")

    def pack(self) -> bytes:
        return self._S.pack(self.next & 0xFFFFFFFF, 1 if self.resend else 0)

    @classmethod
    def unpack(cls, payload: bytes) -> Ack:
        if len(payload) != cls._S.size:
            raise RigError(f"ACK payload must be {cls._S.size} bytes, got {len(payload)}")
        nxt, flags = cls._S.unpack(payload)
        return cls(nxt, bool(flags & 1))


@dataclass(frozen=True)
class SampleFrame:
    """SAMPLE (version 3, board to host; its seq is the sample number modulo 256).

    ``sample:u32 tick:u32 status:u8 end:u8 detail:u8 counts:u32 * n command:i16 * m``:
    the counts latched at the tick (extended, modulo 2**32) and the command the board
    holds from then on (0 in the last sample, whose ``end`` says why the move ended).
    """

    sample: int
    tick: int
    status: int
    end: int
    detail: int
    counts: tuple[int, ...]
    command: tuple[int, ...]

    _HEAD = struct.Struct(">IIBBB")

    def pack(self) -> bytes:
        return self._HEAD.pack(self.sample & 0xFFFFFFFF, self.tick & 0xFFFFFFFF, self.status,
                               self.end, self.detail) + struct.pack(
            f">{len(self.counts)}I{len(self.command)}h",
            *(c & 0xFFFFFFFF for c in self.counts), *self.command)

    @classmethod
    def unpack(cls, payload: bytes, n: int, m: int) -> SampleFrame:
        size = cls._HEAD.size + 4 * n + 2 * m
        if len(payload) != size:
            raise RigError(f"a SAMPLE for {n} counters and {m} D/A channels must be {size} "
                           f"bytes, got {len(payload)}")
        sample, tick, status, end, detail = cls._HEAD.unpack(payload[: cls._HEAD.size])
        rest = struct.unpack(f">{n}I{m}h", payload[cls._HEAD.size :])
        return cls(sample, tick, status, end, detail, tuple(rest[:n]), tuple(rest[n:]))
