"""The rig driver on a serial line (or the emulator's TCP socket), through pyserial.

``SerialRig("socket://127.0.0.1:5555")`` reaches the emulator,
``SerialRig("/dev/ttyUSB0")`` a board speaking the same protocol
(``docs/rig-protocol.md``). Every request carries a sequence number and a
CRC-16; a lost or garbled reply is retried with the same sequence number, which
the board answers from its cache without executing the request twice, so a
retry never applies a command twice or advances the plant twice. When the
retries run out, or the connection is lost, or the board reports an error, the
driver raises :class:`~deadbeat.errors.RigError` saying what happened.
"""

from __future__ import annotations

import time

import numpy as np
import serial

from ..errors import RigError
from . import _protocol as P
from ._rig import CounterUnwrapper, RigInfo, check_command

__all__ = ["SerialRig"]

#: Default time to wait for a reply beyond the sample period, s (covers a loaded host).
DEFAULT_TIMEOUT = 0.1
#: Default number of retries of a request whose reply is lost or garbled.
DEFAULT_RETRIES = 2


class SerialRig:
    """A rig on a serial port or TCP socket (any pyserial URL).

    Parameters
    ----------
    url : str
        ``socket://HOST:PORT`` (the emulator), ``/dev/ttyUSB0``, ``COM3``, or any
        URL ``serial.serial_for_url`` accepts.
    dt : float, optional
        Sample period to run at (default 5 ms); the board may refuse it.
    timeout : float, optional
        Wait for each reply, beyond one sample period, in s.
    retries : int, optional
        Retries of a request whose reply is lost or fails its checksum.
    watchdog : float, optional
        Silence after which the board commands 0, in s (default: the board's,
        20 sample periods and at least 100 ms).
    baudrate : int, optional
        For a real serial port.

    Raises
    ------
    RigError
        The port cannot be opened, the board does not answer the handshake or
        speaks another protocol version.

    Examples
    --------
    >>> from deadbeat.hardware import SerialRig
    >>> SerialRig("socket://127.0.0.1:1", timeout=0.05)  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    deadbeat.errors.RigError: cannot open the rig at socket://127.0.0.1:1: ...
    """

    def __init__(self, url: str, *, dt: float = 0.005, timeout: float = DEFAULT_TIMEOUT,
                 retries: int = DEFAULT_RETRIES, watchdog: float | None = None,
                 baudrate: int = 115200):
        if retries < 0:
            raise RigError(f"retries must be 0 or more, got {retries}")
        if not timeout > 0:
            raise RigError(f"timeout must be positive, got {timeout}")
        self.url = url
        self.timeout = float(timeout)
        self.retries = int(retries)
        self.retried = 0  # requests that needed a retry
        self.last_tick = 0
        self.last_status = 0
        self.ticks_missed = 0
        self._seq = 0
        self._closed = True
        self._decoder = P.FrameDecoder()
        try:
            self._port = serial.serial_for_url(url, baudrate=baudrate, timeout=self.timeout,
                                               write_timeout=1.0)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise RigError(f"cannot open the rig at {url}: {exc}") from None
        self._closed = False
        sock = getattr(self._port, "_socket", None)  # socket:// : no Nagle delay on small frames
        if sock is not None:
            try:
                import socket

                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            except OSError:
                pass
        self._dt = float(dt)
        try:
            self._handshake(dt, watchdog)
        except BaseException:
            self._port.close()
            self._closed = True
            raise

    # Transport ----------------------------------------------------------------------------

    def _next_seq(self) -> int:
        self._seq = (self._seq + 1) & 0xFF
        return self._seq

    def _request(self, msg_type: int, payload: bytes = b"", *, wait: float | None = None,
                 retries: int | None = None) -> P.Frame:
        """Send one request and return its reply, retrying a lost or garbled one."""
        name = P.MsgType.name(msg_type)
        seq = self._next_seq()
        frame = P.encode_frame(msg_type, seq, payload)
        wait = self.timeout + (self._dt if wait is None else wait)
        retries = self.retries if retries is None else retries
        problems: list[str] = []
        for attempt in range(retries + 1):
            if attempt:
                self.retried += 1
            try:
                self._port.write(frame)
            except (serial.SerialException, OSError) as exc:
                raise RigError(f"lost the rig at {self.url} sending {name} (seq {seq}): "
                               f"{exc}") from None
            reply = self._await(seq, name, wait, problems)
            if reply is not None:
                if reply.type == P.MsgType.ERROR:
                    code, message = P.unpack_error(reply.payload)
                    raise RigError(f"the rig refused {name} (seq {seq}): "
                                   f"{P.ErrorCode.NAMES.get(code, code)} error: {message}")
                if reply.type != msg_type | P.MsgType.REPLY:
                    raise RigError(f"the rig answered {name} (seq {seq}) with "
                                   f"{P.MsgType.name(reply.type)}")
                return reply
        tries = retries + 1
        raise RigError(f"no valid reply from the rig at {self.url} to {name} (seq {seq}) after "
                       f"{tries} attempt{'s' if tries > 1 else ''}: {'; '.join(problems)}")

    def _await(self, seq: int, name: str, wait: float, problems: list[str]) -> P.Frame | None:
        deadline = time.monotonic() + wait
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                problems.append(f"no reply within {wait * 1e3:.0f} ms (frame lost)")
                return None
            self._port.timeout = left
            try:
                data = self._port.read(self._decoder.needed())
            except (serial.SerialException, OSError) as exc:
                raise RigError(f"lost the rig at {self.url} waiting for the reply to {name} "
                               f"(seq {seq}): the connection closed ({exc})") from None
            if not data:
                continue
            for f in self._decoder.feed(data):
                if not f.crc_ok:
                    problems.append(f"bad CRC on the reply (computed 0x{f.crc_expected:04x}, "
                                    f"frame says 0x{f.crc_received:04x})")
                    return None
                if f.seq != seq:
                    continue  # a late reply to an earlier attempt: skip it
                return f

    def _handshake(self, dt: float, watchdog: float | None) -> None:
        hello = P.Hello(P.PROTOCOL_VERSION, round(dt * 1e6),
                        0 if watchdog is None else max(1, round(watchdog * 1e3)))
        reply = self._request(P.MsgType.HELLO, hello.pack(), wait=0.5)
        info = P.HelloReply.unpack(reply.payload)
        if info.version != P.PROTOCOL_VERSION:
            raise RigError(f"the rig at {self.url} speaks protocol version {info.version}, "
                           f"this host {P.PROTOCOL_VERSION}")
        channels = ("motor", "load") if info.n_counters == 2 else tuple(
            f"counter{i + 1}" for i in range(info.n_counters))
        dacs = ("dac",) if info.n_dac == 1 else tuple(f"dac{i + 1}" for i in range(info.n_dac))
        self._info = RigInfo(
            name=info.name, dac_channels=dacs, counter_channels=channels,
            counter_bits=info.counter_bits, counts_per_rev=info.counts_per_rev,
            dac_min=info.dac_min, dac_max=info.dac_max,
            volts_per_count=info.volts_per_count_uv / 1e6, dt=info.dt_us / 1e6,
            dt_min=info.dt_min_us / 1e6, dt_max=info.dt_max_us / 1e6,
            clocked=bool(info.flags & P.HelloReply.CLOCKED),
        )
        self._dt = self._info.dt
        self._unwrap = CounterUnwrapper(info.counter_bits, channels)
        self._unwrap.update(self._counts_reply(self._request(P.MsgType.READ, wait=0.0)).raw)

    def _counts_reply(self, reply: P.Frame) -> P.CountsReply:
        counts = P.CountsReply.unpack(reply.payload, len(self._info.counter_channels))
        if self.last_tick and counts.tick > self.last_tick + 1:
            self.ticks_missed += counts.tick - self.last_tick - 1
        self.last_tick = counts.tick
        self.last_status = counts.status
        return counts

    def _check_open(self) -> None:
        if self._closed:
            raise RigError(f"the rig at {self.url} is closed")

    # Rig protocol -------------------------------------------------------------------------

    def info(self) -> RigInfo:
        return self._info

    def read(self) -> np.ndarray:
        self._check_open()
        reply = self._request(P.MsgType.READ, wait=0.0)
        return self._unwrap.update(self._counts_reply(reply).raw)

    def exchange(self, dac) -> np.ndarray:
        self._check_open()
        command = check_command(dac, self._info)
        reply = self._request(P.MsgType.EXCHANGE, P.pack_command(command))
        return self._unwrap.update(self._counts_reply(reply).raw)

    def zero(self) -> None:
        self._check_open()
        self._request(P.MsgType.ZERO, wait=0.0)
        self._unwrap.reset(self._counts_reply(self._request(P.MsgType.READ, wait=0.0)).raw)

    def safe(self) -> None:
        """Command 0 (retried like any request)."""
        self._check_open()
        self._request(P.MsgType.SAFE, wait=0.0)

    def status(self) -> P.StatusReply:
        """The board's own account: command held, ticks, exchanges, watchdog trips."""
        self._check_open()
        reply = self._request(P.MsgType.STATUS, wait=0.0)
        return P.StatusReply.unpack(reply.payload, len(self._info.dac_channels))

    def close(self) -> None:
        """Command 0, say goodbye and close the port (quietly if the link is already gone)."""
        if self._closed:
            return
        try:
            self._request(P.MsgType.SAFE, wait=0.0, retries=1)
            self._request(P.MsgType.BYE, wait=0.0, retries=0)
        except RigError:
            pass
        finally:
            self._closed = True
            self._port.close()

    def __enter__(self) -> SerialRig:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "closed" if self._closed else "open"
        return f"SerialRig({self.url!r}, {state})"
