"""The rig driver on a serial line (or the emulator's TCP socket), through pyserial.

``SerialRig("socket://127.0.0.1:5555")`` reaches the emulator,
``SerialRig("/dev/ttyUSB0")`` a board speaking the same protocol
(``docs/rig-protocol.md``). Every request carries a sequence number and a
CRC-16; a lost or garbled reply is retried with the same sequence number, which
the board answers from its cache without executing the request twice, so a
retry never applies a command twice or advances the plant twice. When the
retries run out, or the connection is lost, or the board reports an error, the
driver raises :class:`~deadbeat.errors.RigError` saying what happened.

The driver offers protocol version 3 first (version 2's 32-bit counts extended
by the board at every tick, and the on-board move: :meth:`SerialRig.arm` and
:meth:`SerialRig.receive_samples`), then 2, and falls back to version 1 for an
older board (raw 12-bit counters, unwrapped here with the tick numbers the board
sends and the rig's top speed, so that a late sample is never a wrong count).
"""

from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import replace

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
#: How long the handshake keeps asking a board that answers BUSY (the emulator serving
#: another host), s. Longer than the emulator's idle timeout (1 s), so that a host that
#: connected and went silent is displaced rather than waited for.
DEFAULT_BUSY_WAIT = 3.0
#: Pause between two HELLOs to a busy board, s.
BUSY_RETRY_INTERVAL = 0.1


class _Refused(RigError):
    """The board answered a request with ERROR (``code`` says which)."""

    def __init__(self, message: str, code: int):
        super().__init__(message)
        self.code = code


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
    protocol : int, optional
        Speak only this protocol version (1 or 2); default: the newest the board
        speaks.
    top_speed : float, optional
        The fastest the rig's counters can change, counts/s, for a version-1 board
        (raw narrow counters): a reply that comes several sample periods after the
        last is unwrapped within ``top_speed`` times the time between them.
        Default: the old contract, 3/8 of the counter range per sample period.
    busy_wait : float, optional
        How long the handshake keeps asking a board that says another host holds
        it, s.

    Attributes
    ----------
    protocol : int
        The version spoken.
    ticks_missed : int
        Board ticks that passed without an exchange (the host was late).
    watchdog_trips : int
        Replies in which the board reported that its watchdog commanded 0.
    retried : int
        Requests that needed a retry.

    Raises
    ------
    RigError
        The port cannot be opened, the board does not answer the handshake,
        speaks none of this host's protocol versions, or is held by another host.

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
                 baudrate: int = 115200, protocol: int | None = None,
                 top_speed: float | None = None, busy_wait: float = DEFAULT_BUSY_WAIT):
        if retries < 0:
            raise RigError(f"retries must be 0 or more, got {retries}")
        if not timeout > 0:
            raise RigError(f"timeout must be positive, got {timeout}")
        if protocol is not None and protocol not in P.PROTOCOL_VERSIONS:
            raise RigError(f"protocol must be one of {', '.join(map(str, P.PROTOCOL_VERSIONS))}, "
                           f"got {protocol}")
        if watchdog is not None and not 0 < watchdog <= P.MAX_WATCHDOG_MS / 1e3:
            raise RigError(f"watchdog must be in 0..{P.MAX_WATCHDOG_MS / 1e3:g} s (HELLO carries "
                           f"milliseconds in 16 bits), got {watchdog}")
        if top_speed is not None and not (top_speed > 0 and math.isfinite(top_speed)):
            raise RigError(f"top_speed must be a positive number of counts per second, got "
                           f"{top_speed}")
        self.url = url
        self.timeout = float(timeout)
        self.retries = int(retries)
        self.retried = 0  # requests that needed a retry
        self.last_tick = 0
        self.last_status = 0
        self.ticks_missed = 0
        self.watchdog_trips = 0
        self.protocol = P.PROTOCOL_VERSION
        self._top_speed = top_speed
        self._busy_wait = float(busy_wait)
        self._latched_tick: int | None = None
        self._stream: deque[P.Frame] = deque()  # SAMPLE frames read while awaiting a reply
        self._before_reply = 0  # of them, how many came before the last reply
        self._next_sample = 0
        self._early: dict[int, P.SampleFrame] = {}
        self._last_ack = 0.0
        self._acked = 0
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
            self._handshake(dt, watchdog, (protocol,) if protocol else P.PROTOCOL_VERSIONS)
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
            reply = self._await(seq, name, wait, problems,
                                (frozenset((msg_type | P.MsgType.REPLY, P.MsgType.ERROR)), seq))
            if reply is not None:
                if reply.type == P.MsgType.ERROR:
                    code, message = P.unpack_error(reply.payload)
                    raise _Refused(f"the rig refused {name} (seq {seq}): "
                                   f"{P.ErrorCode.NAMES.get(code, code)} error: {message}", code)
                if reply.type != msg_type | P.MsgType.REPLY:
                    raise RigError(f"the rig answered {name} (seq {seq}) with "
                                   f"{P.MsgType.name(reply.type)}")
                return reply
        tries = retries + 1
        raise RigError(f"no valid reply from the rig at {self.url} to {name} (seq {seq}) after "
                       f"{tries} attempt{'s' if tries > 1 else ''}: {'; '.join(problems)}")

    def _await(self, seq: int, name: str, wait: float, problems: list[str],
               expect: tuple[frozenset, int]) -> P.Frame | None:
        deadline = time.monotonic() + wait
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                problems.append(f"no reply within {wait * 1e3:.0f} ms (frame lost)")
                return None
            self._port.timeout = left
            try:
                data = self._port.read(self._decoder.needed(expect))
            except (serial.SerialException, OSError) as exc:
                raise RigError(f"lost the rig at {self.url} waiting for the reply to {name} "
                               f"(seq {seq}): the connection closed ({exc})") from None
            if not data:
                continue
            garbled = False
            frames = self._decoder.feed(data)
            for i, f in enumerate(frames):
                if f.crc_ok and f.type == P.MsgType.SAMPLE:
                    self._stream.append(f)  # an on-board move's stream: not a reply
                    continue
                if not f.crc_ok:
                    garbled = True
                    problems.append(f"bad CRC on the reply (computed 0x{f.crc_expected:04x}, "
                                    f"frame says 0x{f.crc_received:04x})")
                elif f.seq == seq:
                    # samples that came with the reply came after it (one link, in order)
                    self._before_reply = len(self._stream)
                    self._stream.extend(g for g in frames[i + 1 :]
                                        if g.crc_ok and g.type == P.MsgType.SAMPLE)
                    return f  # (frames with another seq: late replies to earlier attempts)
            if garbled:
                return None  # retry now: the board answers a retry from its cache

    def _handshake(self, dt: float, watchdog: float | None, versions) -> None:
        refusals: list[str] = []
        for version in versions:
            try:
                reply = self._hello(version, dt, watchdog)
            except _Refused as exc:
                if exc.code != P.ErrorCode.VERSION:
                    raise
                refusals.append(str(exc))
                continue
            break
        else:
            spoken = " or ".join(map(str, versions))
            raise RigError(f"the rig at {self.url} speaks none of this host's protocol versions "
                           f"({spoken}): {'; '.join(refusals)}")
        info = P.HelloReply.unpack(reply.payload)
        if info.version != version:
            raise RigError(f"the rig at {self.url} answered a HELLO for protocol version "
                           f"{version} in version {info.version}")
        self.protocol = version
        channels = ("motor", "load") if info.n_counters == 2 else tuple(
            f"counter{i + 1}" for i in range(info.n_counters))
        dacs = ("dac",) if info.n_dac == 1 else tuple(f"dac{i + 1}" for i in range(info.n_dac))
        board_watchdog = info.watchdog_ms / 1e3 if info.watchdog_ms else (
            None if watchdog is None else max(1, round(watchdog * 1e3)) / 1e3)
        self._info = RigInfo(
            name=info.name, dac_channels=dacs, counter_channels=channels,
            counter_bits=info.counter_bits, counts_per_rev=info.counts_per_rev,
            dac_min=info.dac_min, dac_max=info.dac_max,
            volts_per_count=info.volts_per_count_uv / 1e6, dt=info.dt_us / 1e6,
            dt_min=info.dt_min_us / 1e6, dt_max=info.dt_max_us / 1e6,
            clocked=bool(info.flags & P.HelloReply.CLOCKED), watchdog=board_watchdog,
        )
        self._dt = self._info.dt
        if version >= P.ON_BOARD_VERSION and info.flags & P.HelloReply.ON_BOARD and (
                info.controller_hash):
            self._info = replace(self._info, controller_hash=info.controller_hash)
        self._width = P.counts_width(version)
        if version >= 2:
            self._unwrap = CounterUnwrapper(P.WIDE_COUNTER_BITS, channels)
        else:
            self._unwrap = CounterUnwrapper(info.counter_bits, channels,
                                            max_step=self._narrow_step(info.counter_bits))
        self._unwrap.update(self._counts_reply(self._request(P.MsgType.READ, wait=0.0),
                                               read=True)[0])

    def _hello(self, version: int, dt: float, watchdog: float | None) -> P.Frame:
        """HELLO in ``version``; a board that says another host holds it is asked again."""
        hello = P.Hello(version, round(dt * 1e6),
                        0 if watchdog is None else max(1, round(watchdog * 1e3)))
        deadline = time.monotonic() + self._busy_wait
        while True:
            try:
                return self._request(P.MsgType.HELLO, hello.pack(), wait=0.5)
            except _Refused as exc:
                if exc.code != P.ErrorCode.BUSY or time.monotonic() >= deadline:
                    raise
            time.sleep(BUSY_RETRY_INTERVAL)

    def _narrow_step(self, bits: int) -> int | None:
        """The change a raw counter is trusted to make per sample period (version 1)."""
        if self._top_speed is None:
            return None  # the old contract: 3/8 of the range per period
        step = math.ceil(self._top_speed * self._dt)
        half = 1 << (bits - 1)
        if step >= half:
            raise RigError(
                f"at a top speed of {self._top_speed:g} counts/s the rig's {bits}-bit counters "
                f"move {step} counts in a {self._dt * 1e3:g} ms period, half their range or "
                "more: they cannot be unwrapped at this sample period (use a shorter one, or a "
                "board that speaks protocol version 2)")
        return step

    def _counts_reply(self, reply: P.Frame, *, read: bool = False) -> tuple[tuple, float]:
        """The raw counters of a COUNTS reply and the sample periods since the last reading.

        An EXCHANGE reply is latched at its tick; a READ between the tick it names and
        the next, so a READ adds one period to the bound.
        """
        counts = P.CountsReply.unpack(reply.payload, len(self._info.counter_channels),
                                      self._width)
        if self.last_tick and counts.tick > self.last_tick + 1:
            self.ticks_missed += counts.tick - self.last_tick - 1
        self.last_tick = counts.tick
        self.last_status = counts.status
        if not read and counts.status & P.Status.WATCHDOG:
            self.watchdog_trips += 1  # (READ reports the bit without clearing it)
        previous, self._latched_tick = self._latched_tick, counts.tick
        periods = 1.0 if previous is None else float(
            ((counts.tick - previous) & 0xFFFFFFFF) + (1 if read else 0))
        return counts.raw, max(1.0, periods)

    def _unwrapped(self, reply: P.Frame, *, read: bool = False) -> np.ndarray:
        raw, periods = self._counts_reply(reply, read=read)
        if self.protocol >= 2:
            # The board extended its counters at every tick: whatever the host's delay, the
            # 32-bit difference is the change (3/8 of 2**32 is hours of motion at any speed).
            periods = 1.0
        try:
            return self._unwrap.update(raw, periods=periods)
        except RigError as exc:
            why = []
            if self.last_status & P.Status.WATCHDOG:
                why.append("the board reports that its watchdog commanded 0 since the last "
                           "reply: the host was silent too long")
            if self._top_speed is None:
                why.append("this board speaks protocol 1 (raw counters): the rig's top speed "
                           "(top_speed, --top-speed) bounds a late sample's change, or a "
                           "protocol-2 board sends counts that never wrap")
            raise RigError(f"{exc} ({'; '.join(why)})" if why else str(exc)) from None

    def _check_open(self) -> None:
        if self._closed:
            raise RigError(f"the rig at {self.url} is closed")

    # Rig protocol -------------------------------------------------------------------------

    def info(self) -> RigInfo:
        return self._info

    def read(self) -> np.ndarray:
        self._check_open()
        return self._unwrapped(self._request(P.MsgType.READ, wait=0.0), read=True)

    def exchange(self, dac) -> np.ndarray:
        self._check_open()
        command = check_command(dac, self._info)
        return self._unwrapped(self._request(P.MsgType.EXCHANGE, P.pack_command(command)))

    def zero(self) -> None:
        self._check_open()
        self._request(P.MsgType.ZERO, wait=0.0)
        raw, _ = self._counts_reply(self._request(P.MsgType.READ, wait=0.0), read=True)
        self._unwrap.reset(raw)

    def safe(self) -> None:
        """Command 0 (retried like any request)."""
        self._check_open()
        self._request(P.MsgType.SAFE, wait=0.0)

    def status(self) -> P.StatusReply:
        """The board's own account: command held, ticks, exchanges, watchdog trips."""
        self._check_open()
        reply = self._request(P.MsgType.STATUS, wait=0.0)
        return P.StatusReply.unpack(reply.payload, len(self._info.dac_channels))

    # The on-board move (protocol version 3) ----------------------------------------------

    def arm(self, target, *, max_samples: int, tol: float, rate_tol: float,
            settle_samples: int, travel=None) -> int:
        """Arm an on-board move to ``target``; the board's tick at arming.

        The board then runs its controller at every tick and streams the samples
        (:meth:`receive_samples`). ``tol``, ``rate_tol`` (counts) are compared with whole
        counts, so their integer parts are sent; ``travel`` is one ``(low, high)`` per
        counter, sent as the whole counts within it.

        Raises
        ------
        RigError
            The board speaks an older protocol or runs no controller, the target is not
            whole counts within 32 bits, or the board refused (a move already running,
            another sample period than its controller's).
        """
        self._check_open()
        info = self._info
        if self.protocol < P.ON_BOARD_VERSION or not info.controller_hash:
            raise RigError(f"the rig at {self.url} runs no on-board controller (it speaks "
                           f"protocol version {self.protocol}; an on-board move needs version "
                           f"{P.ON_BOARD_VERSION} and a board exported with "
                           "'deadbeat export-c ... --board')")
        t = np.asarray(target, dtype=float).reshape(-1)
        n = len(info.counter_channels)
        if t.shape != (n,) or not np.all(np.isfinite(t)) or np.any(t != np.round(t)) or np.any(
                np.abs(t) >= 2**31):
            raise RigError(f"an on-board move's target must be {n} whole counts within 32 "
                           f"bits, got {np.asarray(target).tolist()}")
        if not 0 <= max_samples < 2**32 or not 0 <= settle_samples <= 0xFFFF:
            raise RigError(f"max_samples must be in 0..2^32-1 and settle_samples in 0..65535, "
                           f"got {max_samples} and {settle_samples}")
        bounds = None
        if travel is not None:
            lim = np.asarray(travel, dtype=float).reshape(n, 2)
            lo = np.clip(np.ceil(lim[:, 0]), -2**31, 2**31 - 1).astype(int)
            hi = np.clip(np.floor(lim[:, 1]), -2**31, 2**31 - 1).astype(int)
            bounds = tuple(zip(lo.tolist(), hi.tolist(), strict=True))
        frame = P.Arm(tuple(int(v) for v in t), int(max_samples),
                      min(0xFFFF, max(0, int(math.floor(tol)))),
                      min(0xFFFF, max(0, int(math.floor(rate_tol)))), int(settle_samples),
                      bounds)
        self._stream.clear()
        self._early.clear()
        self._next_sample = self._acked = 0
        self._last_ack = time.monotonic()
        reply = self._request(P.MsgType.ARM, frame.pack(), wait=0.0)
        for _ in range(self._before_reply):  # samples of an earlier move, still on the line
            self._stream.popleft()
        if len(reply.payload) != 4:
            raise RigError(f"the ARM reply must carry the tick (4 bytes), got "
                           f"{len(reply.payload)}")
        return int.from_bytes(reply.payload, "big")

    def _ack(self, resend: bool = False) -> None:
        frame = P.encode_frame(P.MsgType.ACK, self._next_seq(),
                               P.Ack(self._next_sample, resend).pack())
        try:
            self._port.write(frame)
        except (serial.SerialException, OSError) as exc:
            raise RigError(f"lost the rig at {self.url} acknowledging sample "
                           f"{self._next_sample}: {exc}") from None
        self._acked = self._next_sample
        self._last_ack = time.monotonic()

    def receive_samples(self, wait: float) -> list:
        """The next samples of an on-board move, in order, waiting at most ``wait`` s.

        Acknowledges them (every few samples or milliseconds: that also feeds the
        board's watchdog) and asks again for any the line lost. Returns an empty list
        when none came in time (it has then asked for them again).

        Raises
        ------
        RigError
            The link failed, or a sample is malformed.
        """
        from ._onboard import ACK_EVERY, ACK_INTERVAL, OnBoardSample

        self._check_open()
        info = self._info
        n, m = len(info.counter_channels), len(info.dac_channels)
        out: list[OnBoardSample] = []
        deadline = time.monotonic() + wait
        asked = False

        def take(f: P.Frame) -> None:
            s = P.SampleFrame.unpack(f.payload, n, m)
            if s.sample >= self._next_sample:
                self._early.setdefault(s.sample, s)

        while True:
            while self._stream:
                take(self._stream.popleft())
            while self._next_sample in self._early:
                s = self._early.pop(self._next_sample)
                counts = self._unwrap.update(s.counts)
                out.append(OnBoardSample(s.sample, s.tick, s.status, s.end, s.detail, counts,
                                         np.asarray(s.command, dtype=np.int64)))
                self._next_sample += 1
                if s.end:
                    self._early.clear()
                    self._ack()
                    return out
            now = time.monotonic()
            if self._early and not asked:  # a gap: a frame was lost or garbled
                self._ack(resend=True)
                asked = True
            elif self._next_sample - self._acked >= ACK_EVERY or (
                    now - self._last_ack >= ACK_INTERVAL):
                self._ack()
            if out and not self._early:
                return out
            left = deadline - now
            if left <= 0:
                if not out:
                    self._ack(resend=True)  # nothing came: ask again from the next one
                return out
            self._port.timeout = min(left, ACK_INTERVAL)
            try:
                data = self._port.read(self._decoder.needed())
            except (serial.SerialException, OSError) as exc:
                raise RigError(f"lost the rig at {self.url} waiting for sample "
                               f"{self._next_sample} of the on-board move: the connection "
                               f"closed ({exc})") from None
            for f in self._decoder.feed(data) if data else ():
                if f.crc_ok and f.type == P.MsgType.SAMPLE:
                    take(f)
                elif f.crc_ok and f.type == P.MsgType.ERROR:
                    code, message = P.unpack_error(f.payload)
                    raise RigError(f"the rig reported during the on-board move: "
                                   f"{P.ErrorCode.NAMES.get(code, code)} error: {message}")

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
