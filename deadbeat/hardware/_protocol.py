"""The rig wire protocol (``docs/rig-protocol.md``): framing, handshake, CRC-16, messages.

Every frame, in both directions::

    0xA5 0x5A | type (u8) | seq (u8) | len (u8) | payload (len bytes) | crc (u16, big-endian)

The CRC is CRC-16/CCITT-FALSE (polynomial 0x1021, initial value 0xFFFF, no
reflection, no final XOR; ``binascii.crc_hqx(data, 0xFFFF)``) over the bytes
from ``type`` to the end of the payload. All numbers are big-endian. A reply
carries the request's sequence number; a request that repeats the sequence
number and type of the previous one is a retry, and the board answers it with
the reply it already sent, without executing it again.
"""

from __future__ import annotations

import binascii
import struct
from dataclasses import dataclass

from ..errors import RigError

__all__ = [
    "PROTOCOL_VERSION",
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
    "MAX_PAYLOAD",
]

#: The protocol version this implementation speaks.
PROTOCOL_VERSION = 1
#: First bytes of a HELLO payload.
MAGIC = b"DBRG"
#: Start of every frame.
SYNC = b"\xa5\x5a"
#: Largest payload a frame can carry (``len`` is one byte).
MAX_PAYLOAD = 255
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
    REPLY = 0x80
    ERROR = 0x7F

    NAMES = {0x01: "HELLO", 0x02: "EXCHANGE", 0x03: "READ", 0x04: "ZERO", 0x05: "SAFE",
             0x06: "STATUS", 0x07: "BYE", 0x7F: "ERROR"}

    @classmethod
    def name(cls, t: int) -> str:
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

    NAMES = {1: "version", 2: "frame", 3: "command", 4: "not-ready", 5: "sample-time"}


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
    can say so.
    """

    def __init__(self) -> None:
        self._buf = bytearray()
        self.skipped = 0

    def needed(self) -> int:
        """Bytes still missing for the next frame, as far as the buffer tells (at least 1)."""
        buf = self._buf
        i = buf.find(SYNC)
        if i < 0:
            return 7 if not buf.endswith(SYNC[:1]) else 6
        have = len(buf) - i
        if have < 5:
            return 7 - have
        return max(1, 5 + buf[i + 4] + 2 - have)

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
                break
            body = bytes(buf[2 : 5 + length])
            got = int.from_bytes(buf[5 + length : end], "big")
            want = crc16(body)
            frames.append(Frame(body[0], body[1], body[3:], got == want, want, got))
            del buf[:end]
        return frames


# Payloads ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class Hello:
    """HELLO: ``magic[4] version:u8 dt_us:u32 watchdog_ms:u16``."""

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
    volts_per_count_uV:u32 name:utf-8`` (flags: bit 0 clocked, bit 1 lock-step).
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

    _S = struct.Struct(">BBBBIhhIIIBI")
    CLOCKED = 0x01
    LOCKSTEP = 0x02

    def pack(self) -> bytes:
        return self._S.pack(
            self.version, self.n_dac, self.n_counters, self.counter_bits, self.counts_per_rev,
            self.dac_min, self.dac_max, self.dt_us, self.dt_min_us, self.dt_max_us, self.flags,
            self.volts_per_count_uv,
        ) + self.name.encode("utf-8")[: MAX_PAYLOAD - self._S.size]

    @classmethod
    def unpack(cls, payload: bytes) -> HelloReply:
        if len(payload) < cls._S.size:
            raise RigError(
                f"HELLO reply must be at least {cls._S.size} bytes, got {len(payload)}"
            )
        fields = cls._S.unpack(payload[: cls._S.size])
        name = payload[cls._S.size :].decode("utf-8", errors="replace")
        return cls(*fields, name)


@dataclass(frozen=True)
class CountsReply:
    """EXCHANGE and READ reply: ``tick:u32 status:u8 counters:u16 * n``."""

    tick: int
    status: int
    raw: tuple[int, ...]

    @staticmethod
    def pack_values(tick: int, status: int, raw) -> bytes:
        return struct.pack(f">IB{len(raw)}H", tick & 0xFFFFFFFF, status, *raw)

    @classmethod
    def unpack(cls, payload: bytes, n: int) -> CountsReply:
        size = 5 + 2 * n
        if len(payload) != size:
            raise RigError(f"a COUNTS reply for {n} counters must be {size} bytes, "
                           f"got {len(payload)}")
        tick, status, *raw = struct.unpack(f">IB{n}H", payload)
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
