"""The rig emulator: a simulated rig served over TCP with the rig wire protocol.

``deadbeat rig emulate --listen 127.0.0.1:PORT`` runs :func:`serve`. A host
reaches it with ``SerialRig("socket://127.0.0.1:PORT")``, exactly as it would a
board on ``/dev/ttyUSB0``. Two modes:

- lock-step: every EXCHANGE advances the plant exactly one sample under the new
  command and is answered at once (deterministic tests);
- wall-clock: the plant runs in real time on the board's own sample clock; an
  EXCHANGE's command takes effect when it arrives and the reply carries the
  counters latched at the next tick.

One host holds the board at a time: the first to complete HELLO. Other
connections are served side by side in the same loop, but may only say HELLO:
while the holder is active they are answered ERROR 6 (busy); a holder silent
for :data:`IDLE_TIMEOUT` loses the board to a host that asks for it, and a
connection that sends no HELLO within :data:`HELLO_TIMEOUT` is closed, so an
idle client never blocks the others. The watchdog commands 0 when the holder
is silent for longer than it asked for in HELLO, and losing its connection
commands 0. Protocol versions 1 (raw 12-bit counters) and 2 (32-bit counts
extended at every tick) and 3 (version 2 and the on-board move) are spoken, or
only the older ones with ``protocol=1`` or ``2`` (an older board, for tests).
Given an :class:`~deadbeat.hardware.OnBoardController`, the emulator runs it
on-board as a board exported with ``export-c --board`` runs its C: armed by ARM,
one step at every tick, every sample streamed back. Faults can be injected for
tests: drop an EXCHANGE, garble a reply's checksum, close the connection mid-move.
"""

from __future__ import annotations

import ipaddress
import json
import os
import select
import socket
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from ..errors import RigError
from . import _protocol as P
from ._simrig import SimPlant, SimRigConfig

__all__ = ["Fault", "parse_fault", "parse_listen", "Emulator", "serve"]

#: Watchdog when HELLO asks for 0: this many sample periods, at least 100 ms.
DEFAULT_WATCHDOG_PERIODS = 20
#: Longest silence simulated when a new host connects in wall-clock mode (the rig is at
#: rest long before: friction stops it within a second at command 0).
MAX_CATCH_UP = 5.0
#: In wall-clock mode, the last stretch before a tick is waited for by polling, since
#: ``select`` oversleeps by tens of microseconds.
SPIN_BEFORE_TICK = 3e-4
#: A connection must say HELLO within this long, s (a host does at once); one that sends
#: nothing, or is refused and then stays silent, is closed after it.
HELLO_TIMEOUT = 2.0
#: A host that holds the board and has sent nothing for this long loses it to another host
#: that asks for it, s. Ten times the default watchdog: by then the watchdog has commanded 0,
#: and a working host (which exchanges every sample) is never that silent mid-move.
IDLE_TIMEOUT = 1.0
#: Connections served at once (the holder and hosts asking for the board); more are closed.
MAX_CONNECTIONS = 8


@dataclass(frozen=True)
class Fault:
    """An injected fault: ``kind`` at the ``at``-th EXCHANGE frame (1-based), ``count`` times.

    ``drop`` discards that many EXCHANGE frames (not executed, not answered);
    ``crc`` garbles the checksum of that many replies (the command is executed);
    ``close`` closes the connection instead of executing the ``at``-th EXCHANGE.
    """

    kind: str
    at: int
    count: int = 1

    def hits(self, n: int) -> bool:
        return self.at <= n < self.at + self.count


def parse_fault(text: str) -> Fault:
    """``KIND:AT[:COUNT]`` (``drop:20``, ``crc:15:3``, ``close:30``) to a :class:`Fault`.

    Raises
    ------
    ValueError
        Unknown kind or non-positive numbers.
    """
    parts = text.split(":")
    kinds = ("drop", "crc", "close")
    if len(parts) not in (2, 3) or parts[0] not in kinds:
        raise ValueError(
            f"--fault must be KIND:AT[:COUNT] with KIND one of {', '.join(kinds)}, got '{text}'"
        )
    try:
        numbers = [int(p) for p in parts[1:]]
    except ValueError:
        raise ValueError(f"--fault AT and COUNT must be whole numbers, got '{text}'") from None
    if any(n < 1 for n in numbers):
        raise ValueError(f"--fault AT and COUNT must be at least 1, got '{text}'")
    return Fault(parts[0], *numbers)


def parse_listen(text: str, *, allow_remote: bool = False) -> tuple[str, int]:
    """``HOST:PORT`` to an address; a host that is not loopback is refused.

    Raises
    ------
    ValueError
        Malformed, or not a loopback address and ``allow_remote`` is false.
    """
    host, sep, port_text = text.rpartition(":")
    if not sep or not host:
        raise ValueError(f"--listen must be HOST:PORT (for example 127.0.0.1:5555), got '{text}'")
    host = host.strip("[]")
    try:
        port = int(port_text)
    except ValueError:
        raise ValueError(f"--listen port must be a number in 0..65535, got '{port_text}'") from None
    if not 0 <= port <= 65535:
        raise ValueError(f"--listen port must be a number in 0..65535, got {port}")
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except socket.gaierror:
        raise ValueError(f"--listen host '{host}' does not resolve") from None
    addresses = {info[4][0] for info in infos}
    if not allow_remote and not all(ipaddress.ip_address(a).is_loopback for a in addresses):
        raise ValueError(
            f"refusing to listen on {host} ({', '.join(sorted(addresses))}): the emulator "
            "listens on loopback only (127.0.0.1 or ::1) unless --allow-remote is given"
        )
    return host, port


class _EventLog:
    def __init__(self, path: str | os.PathLike | None):
        self._fh = open(path, "a", encoding="utf-8") if path else None
        self._t0 = time.monotonic()

    def __call__(self, event: str, **data: Any) -> None:
        if self._fh is None:
            return
        record = {"t": round(time.monotonic() - self._t0, 6), "event": event, **data}
        self._fh.write(json.dumps(record) + "\n")
        self._fh.flush()

    def close(self) -> None:
        if self._fh is not None:
            self._fh.close()


class _Closed(Exception):
    """The connection ends (host closed, BYE, or an injected close)."""


class Emulator:
    """The board: a :class:`SimPlant` behind the wire protocol, serving several connections.

    Parameters
    ----------
    config : SimRigConfig
    lockstep : bool
        Advance the plant one sample per EXCHANGE (else in real time).
    faults : sequence of Fault
        Injected faults, counted per connection.
    events : path-like, optional
        Append one JSON line per event (connections, handshakes, commands of 0 and
        why, faults) to this file.
    reset_on_connect : bool, optional
        Every host that takes the board finds a fresh plant (at rest, counters 0): a
        power-cycled rig, for deterministic tests. Default: the rig keeps its state.
    protocol : int, optional
        The newest protocol version spoken (default :data:`PROTOCOL_VERSION`; 1: an
        older board that sends raw 12-bit counters).
    on_board : OnBoardController, optional
        The controller an on-board move runs (protocol version 3); its hash is in the
        HELLO reply. Default: none (ARM is refused).
    """

    def __init__(self, config: SimRigConfig, *, lockstep: bool = False,
                 faults: Sequence[Fault] = (), events: str | os.PathLike | None = None,
                 reset_on_connect: bool = False, protocol: int = P.PROTOCOL_VERSION,
                 on_board=None):
        if protocol not in P.PROTOCOL_VERSIONS:
            raise ValueError(f"--protocol must be one of "
                             f"{', '.join(map(str, sorted(P.PROTOCOL_VERSIONS)))}, got {protocol}")
        self.config = config
        self.reset_on_connect = reset_on_connect
        self.plant = SimPlant(config)
        self.lockstep = lockstep
        self.faults = tuple(faults)
        self.event = _EventLog(events)
        self.versions = tuple(sorted(v for v in P.PROTOCOL_VERSIONS if v <= protocol))
        self.on_board = on_board
        self.watchdog_trips = 0
        self.exchanges_total = 0
        self.owner: _Session | None = None
        self.sessions: list[_Session] = []
        self._origin = self.plant.encoder_counts()  # the encoder counts at the last ZERO
        self._last_wall = time.monotonic()

    # Plant time and counters --------------------------------------------------------------

    def _catch_up(self, now: float) -> None:
        """Wall-clock mode: run the plant up to wall time ``now`` under the held command."""
        if self.lockstep:
            return
        elapsed = min(now - self._last_wall, MAX_CATCH_UP)
        if elapsed > 0:
            self.plant.advance(elapsed)
            self._last_wall = now

    def _command_zero(self, reason: str) -> None:
        if any(self.plant.command):
            self._catch_up(time.monotonic())
            self.plant.apply([0])
        self.event("dac-zero", reason=reason)

    def reset_plant(self) -> None:
        self.plant.reset()
        self._origin = self.plant.encoder_counts()

    def zero(self) -> None:
        self.plant.zero()
        self._origin = self.plant.encoder_counts()

    def counters(self, version: int) -> list[int]:
        """Latch the counters as a COUNTS reply of ``version`` carries them.

        Version 1: the raw hardware counters. Version 2: the counts since the last ZERO
        modulo 2**32, with the same read noise and glitches, as a board that extends
        its hardware counters at every tick sends them (the plant's exact counts stand
        for that extension, so a descheduled emulator never loses a wrap either).
        """
        raw = self.plant.raw()
        if version < 2:
            return raw.tolist()
        span = 1 << self.config.counter_bits
        exact = self.plant.encoder_counts() - self._origin
        noise = (raw - exact + span // 2) % span - span // 2
        return ((exact + noise) % (1 << P.WIDE_COUNTER_BITS)).tolist()

    # Connections --------------------------------------------------------------------------

    def serve_forever(self, srv: socket.socket,
                      should_stop: Callable[[], bool] | None = None) -> None:
        """Serve every connection to the listening socket ``srv`` until ``should_stop()``."""
        while not (should_stop and should_stop()):
            now = time.monotonic()
            timeout = min([0.2, *(s.timeout(now) for s in self.sessions)])
            owner = self.owner
            if owner is not None and self.lockstep and owner.move_due():
                self._guard(owner, owner.run_lockstep_samples)
                timeout = 0.0
            readable, _, _ = select.select([srv, *(s.conn for s in self.sessions)], [], [],
                                           max(0.0, timeout))
            owner = self.owner
            if owner is not None and owner.ready and not self.lockstep:
                now = time.monotonic()
                while now >= owner.next_tick:
                    self._guard(owner, owner.on_tick)
                    now = time.monotonic()
            for sock in readable:
                if sock is srv:
                    self._accept(srv)
                    continue
                session = next((s for s in self.sessions if s.conn is sock), None)
                if session is not None:
                    self._guard(session, session.on_readable)
            self._housekeeping(time.monotonic())

    def _guard(self, session: _Session, action: Callable[[], None]) -> None:
        try:
            action()
        except _Closed as exc:
            self.drop(session, str(exc))
        except OSError as exc:
            self.drop(session, f"socket error: {exc}")

    def _accept(self, srv: socket.socket) -> None:
        conn, peer = srv.accept()
        if len(self.sessions) >= MAX_CONNECTIONS:
            self.event("refused", peer=str(peer), why=f"{MAX_CONNECTIONS} connections open")
            conn.close()
            return
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        conn.setblocking(False)
        self.sessions.append(_Session(self, conn, peer))
        self.event("connect", peer=str(peer))

    def drop(self, session: _Session, why: str) -> None:
        """Close one connection; if it held the board, the command is 0 afterwards."""
        if session not in self.sessions:
            return
        self.sessions.remove(session)
        self.event("disconnect", peer=str(session.peer), why=why)
        if session is self.owner:
            self.owner = None
            self._command_zero("connection closed")
        try:
            session.conn.close()
        except OSError:
            pass

    def _housekeeping(self, now: float) -> None:
        owner = self.owner
        if owner is not None:
            owner.check_watchdog(now)
        for s in list(self.sessions):
            if s is not owner and now - s.last_heard > HELLO_TIMEOUT:
                self.drop(s, f"no HELLO within {HELLO_TIMEOUT:g} s" if not s.said_hello
                          else f"silent for {HELLO_TIMEOUT:g} s without holding the board")

    def claim(self, session: _Session, f: P.Frame) -> bool:
        """Whether ``session`` may take the board with this HELLO (else it was told why)."""
        owner = self.owner
        if owner is None or owner is session:
            return True
        now = time.monotonic()
        silent = now - owner.last_heard
        if silent > IDLE_TIMEOUT:
            self.drop(owner, f"silent for {silent:.1f} s while another host asked for the board")
            return True
        session.error(f, P.ErrorCode.BUSY,
                      f"another host holds the board (connected {now - owner.connected:.1f} s "
                      f"ago, last heard {silent * 1e3:.0f} ms ago); try again when it leaves")
        return False

    def close(self) -> None:
        for s in list(self.sessions):
            self.drop(s, "emulator stopped")
        self._command_zero("emulator stopped")
        self.event.close()


class _Session:
    def __init__(self, emu: Emulator, conn: socket.socket, peer: Any = None):
        self.emu = emu
        self.conn = conn
        self.peer = peer
        self.decoder = P.FrameDecoder()
        self.ready = False
        self.said_hello = False
        self.version = P.PROTOCOL_VERSION
        self.dt = emu.config.dt
        self.watchdog = 0.1
        self.connected = self.last_heard = self.last_frame = time.monotonic()
        self.tick = 0
        self.next_tick = 0.0
        self.status = 0
        self.exchanges = 0  # EXCHANGE frames received on this connection (for faults)
        self.cache: tuple[int, int, bytes] | None = None  # (type, seq, reply frame)
        self.pending: tuple[int, bool] | None = None  # (seq, garble) awaiting the next tick
        self.running = False
        self.move: _Move | None = None  # an armed on-board move
        self.history: dict[int, bytes] = {}  # its last samples, as sent
        self._ended: _Move | None = None  # the move that ended (its samples may be asked for)

    # Transport ----------------------------------------------------------------------------

    def send(self, frame: bytes) -> None:
        view = memoryview(frame)
        deadline = time.monotonic() + 1.0
        while view:
            try:
                n = self.conn.send(view)
                view = view[n:]
            except BlockingIOError:
                if time.monotonic() > deadline:
                    raise _Closed("host not reading") from None
                select.select([], [self.conn], [], 0.01)

    def reply(self, req: P.Frame, rtype: int, payload: bytes = b"", *, garble=False) -> None:
        frame = P.encode_frame(rtype, req.seq, payload)
        self.cache = (req.type, req.seq, frame)
        if garble:
            frame = frame[:-1] + bytes([frame[-1] ^ 0xFF])
            self.emu.event("fault", kind="crc", seq=req.seq)
        self.send(frame)

    def error(self, req: P.Frame, code: int, message: str) -> None:
        self.emu.event("error", code=P.ErrorCode.NAMES.get(code, code), message=message)
        self.reply(req, P.MsgType.ERROR, P.pack_error(code, message))

    # Timing -------------------------------------------------------------------------------

    def holds_board(self) -> bool:
        return self.emu.owner is self

    def timeout(self, now: float) -> float:
        """How long the server may sleep before this connection needs attention, s."""
        if not (self.ready and self.holds_board()):
            return self.last_heard + HELLO_TIMEOUT - now
        wait = self.last_frame + self.watchdog - now
        if not self.emu.lockstep:
            tick = self.next_tick - now
            wait = min(wait, 0.0 if tick < SPIN_BEFORE_TICK else tick - SPIN_BEFORE_TICK)
        return wait

    def check_watchdog(self, now: float) -> None:
        emu = self.emu
        if self.ready and now - self.last_frame > self.watchdog and (
                any(emu.plant.command) or self.move is not None):
            emu.watchdog_trips += 1
            self.status |= P.Status.WATCHDOG | P.Status.SAFE
            self.running = False
            if self.move is not None:
                emu._catch_up(now)
                self.end_move(P.End.WATCHDOG)
            emu._command_zero(f"watchdog: host silent for more than {self.watchdog:g} s")

    def on_readable(self) -> None:
        try:
            data = self.conn.recv(4096)
        except BlockingIOError:
            return
        except ConnectionError as exc:
            raise _Closed(f"connection error: {exc}") from None
        if data == b"":
            raise _Closed("host closed the connection")
        for frame in self.decoder.feed(data):
            self.on_frame(frame)

    def on_tick(self) -> None:
        emu = self.emu
        emu._catch_up(self.next_tick)
        self.tick += 1
        self.next_tick += self.dt
        if self.move is not None:
            self.move_sample()
        elif self.pending is not None:
            seq, garble = self.pending
            self.pending = None
            req = P.Frame(P.MsgType.EXCHANGE, seq, b"")
            payload = P.CountsReply.pack_values(self.tick, self.status,
                                                emu.counters(self.version),
                                                P.counts_width(self.version))
            self.status = 0
            self.reply(req, P.MsgType.EXCHANGE | P.MsgType.REPLY, payload, garble=garble)
        elif self.running:
            self.status |= P.Status.LATE

    # Requests -----------------------------------------------------------------------------

    def on_frame(self, f: P.Frame) -> None:
        emu = self.emu
        if not f.crc_ok:
            emu.event("bad-crc-request", type=P.MsgType.name(f.type), seq=f.seq)
            return
        self.last_heard = time.monotonic()
        T = P.MsgType
        if f.type == T.HELLO:
            self.said_hello = True
            if emu.claim(self, f):
                self.on_hello(f)
            return
        if not self.holds_board():
            if emu.owner is not None:
                self.error(f, P.ErrorCode.BUSY, "another host holds the board")
            else:
                self.error(f, P.ErrorCode.NOT_READY, "send HELLO first")
            return
        self.last_frame = self.last_heard
        if f.type == T.EXCHANGE:
            self.exchanges += 1
            for fault in emu.faults:
                if fault.kind == "drop" and fault.hits(self.exchanges):
                    emu.event("fault", kind="drop", seq=f.seq, exchange=self.exchanges)
                    return
                if fault.kind == "close" and fault.at == self.exchanges:
                    emu.event("fault", kind="close", seq=f.seq, exchange=self.exchanges)
                    raise _Closed("fault injection: closed mid-move")
        if f.type == T.ACK and self.version >= P.ON_BOARD_VERSION:
            self.on_ack(f)  # not answered, not cached
            return
        # A retry of the last request: answer again, do not execute again.
        if self.cache is not None and self.cache[0] == f.type and self.cache[1] == f.seq:
            garble = f.type == T.EXCHANGE and any(
                x.kind == "crc" and x.hits(self.exchanges) for x in emu.faults
            )
            frame = self.cache[2]
            if garble:
                frame = frame[:-1] + bytes([frame[-1] ^ 0xFF])
                emu.event("fault", kind="crc", seq=f.seq)
            self.send(frame)
            return
        if self.pending is not None and f.type == T.EXCHANGE and f.seq == self.pending[0]:
            return  # already applied, the reply goes out at the tick
        handler = {
            T.EXCHANGE: self.on_exchange, T.READ: self.on_read, T.ZERO: self.on_zero,
            T.SAFE: self.on_safe, T.STATUS: self.on_status, T.BYE: self.on_bye,
        }.get(f.type)
        if f.type == T.ARM and self.version >= P.ON_BOARD_VERSION:
            handler = self.on_arm
        if self.move is not None and f.type in (T.EXCHANGE, T.ZERO):
            self.error(f, P.ErrorCode.ON_BOARD, "an on-board move is running (SAFE stops it)")
            return
        if handler is None:
            self.error(f, P.ErrorCode.FRAME, f"unknown frame type 0x{f.type:02x}")
            return
        handler(f)

    def on_hello(self, f: P.Frame) -> None:
        emu, cfg = self.emu, self.emu.config
        try:
            hello = P.Hello.unpack(f.payload)
        except RigError as exc:
            self.error(f, P.ErrorCode.FRAME, str(exc))
            return
        if hello.version not in emu.versions:
            names = list(map(str, emu.versions))
            spoken = (f"version {names[0]}" if len(names) == 1 else
                      "versions " + ", ".join(names[:-1]) + " and " + names[-1])
            self.error(f, P.ErrorCode.VERSION,
                       f"the board speaks protocol {spoken}, the host asked for {hello.version}")
            return
        dt = hello.dt_us * 1e-6 if hello.dt_us else cfg.dt
        if not cfg.dt_min - 1e-12 <= dt <= cfg.dt_max + 1e-12:
            self.error(f, P.ErrorCode.SAMPLE_TIME,
                       f"sample period {dt * 1e3:g} ms is outside the board's "
                       f"{cfg.dt_min * 1e3:g}..{cfg.dt_max * 1e3:g} ms")
            return
        if emu.owner is not self:
            emu._catch_up(time.monotonic())
            emu.owner = self
            if emu.reset_on_connect:
                emu.reset_plant()
        self.version = hello.version
        self.dt = dt
        self.watchdog = (hello.watchdog_ms * 1e-3 if hello.watchdog_ms
                         else max(0.1, DEFAULT_WATCHDOG_PERIODS * dt))
        if self.move is not None:
            emu._catch_up(time.monotonic())
            self.end_move(P.End.SAFE)
        emu._command_zero("hello")
        self.ready = True
        self.last_frame = time.monotonic()
        self.tick = 0
        self.status = 0
        self.running = False
        self.pending = None
        self.cache = None
        self.next_tick = time.monotonic() + dt
        flags = P.HelloReply.LOCKSTEP if emu.lockstep else P.HelloReply.CLOCKED
        board = emu.on_board if hello.version >= P.ON_BOARD_VERSION else None
        if board is not None:
            flags |= P.HelloReply.ON_BOARD
        reply = P.HelloReply(
            hello.version, 1, 2, cfg.counter_bits, cfg.counts_per_rev, cfg.dac_min,
            cfg.dac_max, round(dt * 1e6), round(cfg.dt_min * 1e6), round(cfg.dt_max * 1e6), flags,
            round(2.0 * cfg.dac_volts / (1 << cfg.dac_bits) * 1e6),
            cfg.name if board is None else f"{cfg.name}: {board.description}",
            round(self.watchdog * 1e3), 0 if board is None else board.hash,
        )
        emu.event("hello", dt=dt, watchdog=self.watchdog, version=hello.version,
                  mode="lockstep" if emu.lockstep else "wall-clock")
        self.reply(f, P.MsgType.HELLO | P.MsgType.REPLY, reply.pack())

    def _counts(self) -> bytes:
        return P.CountsReply.pack_values(self.tick, self.status,
                                         self.emu.counters(self.version),
                                         P.counts_width(self.version))

    def on_exchange(self, f: P.Frame) -> None:
        emu, cfg = self.emu, self.emu.config
        try:
            command = P.unpack_command(f.payload)
        except RigError as exc:
            self.error(f, P.ErrorCode.FRAME, str(exc))
            return
        if len(command) != 1:
            self.error(f, P.ErrorCode.FRAME, f"EXCHANGE needs 1 command, got {len(command)}")
            return
        if not cfg.dac_min <= command[0] <= cfg.dac_max:
            self.error(f, P.ErrorCode.COMMAND,
                       f"command {command[0]} outside {cfg.dac_min}..{cfg.dac_max}")
            return
        emu.exchanges_total += 1
        garble = any(x.kind == "crc" and x.hits(self.exchanges) for x in emu.faults)
        self.running = True
        if emu.lockstep:
            emu.plant.apply(command)
            emu.plant.advance(self.dt)
            self.tick += 1
            payload = self._counts()
            self.status = 0
            self.reply(f, P.MsgType.EXCHANGE | P.MsgType.REPLY, payload, garble=garble)
        else:
            emu._catch_up(time.monotonic())
            emu.plant.apply(command)
            self.pending = (f.seq, garble)

    def on_read(self, f: P.Frame) -> None:
        self.emu._catch_up(time.monotonic())
        self.reply(f, P.MsgType.READ | P.MsgType.REPLY, self._counts())

    def on_zero(self, f: P.Frame) -> None:
        self.emu._catch_up(time.monotonic())
        self.emu.zero()
        self.emu.event("zero")
        self.reply(f, P.MsgType.ZERO | P.MsgType.REPLY)

    def on_safe(self, f: P.Frame) -> None:
        self.running = False
        self.pending = None
        self.status |= P.Status.SAFE
        if self.move is not None:
            self.emu._catch_up(time.monotonic())
            self.end_move(P.End.SAFE)
        self.emu._command_zero("host SAFE")
        self.reply(f, P.MsgType.SAFE | P.MsgType.REPLY)

    def on_status(self, f: P.Frame) -> None:
        emu = self.emu
        payload = P.StatusReply.pack_values(self.tick, emu.exchanges_total, emu.watchdog_trips,
                                            self.status, emu.plant.command.tolist())
        self.reply(f, P.MsgType.STATUS | P.MsgType.REPLY, payload)

    def on_bye(self, f: P.Frame) -> None:
        if self.move is not None:
            self.emu._catch_up(time.monotonic())
            self.end_move(P.End.SAFE)
        self.emu._command_zero("host BYE")
        self.reply(f, P.MsgType.BYE | P.MsgType.REPLY)
        raise _Closed("host said BYE")

    # The on-board move (version 3) ------------------------------------------------------

    def on_arm(self, f: P.Frame) -> None:
        emu = self.emu
        board = emu.on_board
        if board is None:
            self.error(f, P.ErrorCode.ON_BOARD, "this board has no on-board controller")
            return
        if self.move is not None:
            self.error(f, P.ErrorCode.ON_BOARD, "an on-board move is already running")
            return
        try:
            arm = P.Arm.unpack(f.payload, 2)
        except RigError as exc:
            self.error(f, P.ErrorCode.FRAME, str(exc))
            return
        if abs(self.dt - board.dt) > 1e-9:
            self.error(f, P.ErrorCode.SAMPLE_TIME,
                       f"the on-board controller was designed for a sample period of "
                       f"{board.dt * 1e3:g} ms; the board runs at {self.dt * 1e3:g} ms")
            return
        self.running = False
        self.pending = None
        self.status = 0
        self.history = {}
        self.move = _Move(arm, board.begin(arm.target))
        emu.event("arm", max_samples=arm.max_samples)
        self.reply(f, P.MsgType.ARM | P.MsgType.REPLY, self.tick.to_bytes(4, "big"))

    def on_ack(self, f: P.Frame) -> None:
        try:
            ack = P.Ack.unpack(f.payload)
        except RigError as exc:
            self.error(f, P.ErrorCode.FRAME, str(exc))
            return
        mv = self.last_move
        if mv is None:
            return
        if mv.acked < ack.next <= mv.produced:
            mv.acked = ack.next
        if ack.resend:
            for k in range(ack.next, mv.produced):
                frame = self.history.get(k)
                if frame is not None:
                    self.send(frame)

    @property
    def last_move(self) -> _Move | None:
        return self.move if self.move is not None else getattr(self, "_ended", None)

    def move_due(self) -> bool:
        mv = self.move
        return mv is not None and mv.produced - mv.acked < P.SAMPLE_HISTORY

    def run_lockstep_samples(self) -> None:
        """Lock-step: the next samples of the move, back to back, as far as the host allows."""
        emu = self.emu
        for _ in range(8):
            if not self.move_due():
                return
            if self.move.k > 0:  # sample 0: the counts at arming
                emu.plant.advance(self.dt)
                self.tick += 1
            self.move_sample()

    def _record(self, end: int, detail: int = 0) -> None:
        mv = self.move
        wide = self.emu.counters(P.ON_BOARD_VERSION)
        frame = P.encode_frame(P.MsgType.SAMPLE, mv.k & 0xFF, P.SampleFrame(
            mv.k, self.tick, self.status, end, detail, tuple(wide),
            tuple(int(v) for v in self.emu.plant.command)).pack())
        self.status = 0
        self.history[mv.k] = frame
        self.history.pop(mv.k - P.SAMPLE_HISTORY, None)
        mv.produced = mv.k + 1
        self.send(frame)

    def end_move(self, end: int, detail: int = 0) -> None:
        """The move ends at sample k (the counts now): command 0 and say why."""
        mv = self.move
        if mv is None:
            return
        self.emu.plant.apply([0])
        self._record(end, detail)
        self._ended = mv
        self.move = None
        self.emu.event("move-end", end=_END_NAMES.get(end, end), samples=mv.k + 1)

    def move_sample(self) -> None:
        """One sample of the move on the counts latched now, as the C core runs it."""
        mv = self.move
        emu = self.emu
        if not emu.lockstep and mv.produced - mv.acked >= P.SAMPLE_HISTORY:
            self.end_move(P.End.BEHIND)
            emu._command_zero("on-board move ended: host behind")
            return
        x = [P.signed32(v) for v in emu.counters(P.ON_BOARD_VERSION)]
        if mv.k == 0:
            mv.prev = list(x)
        arm = mv.arm
        if arm.travel is not None:
            for i, (lo, hi) in enumerate(arm.travel):
                if not lo <= x[i] <= hi:
                    self.end_move(P.End.TRAVEL, i)
                    emu._command_zero("on-board move ended: travel-limit")
                    return
        if mv.k >= arm.max_samples:
            self.end_move(P.End.DONE)
            emu._command_zero("on-board move ended: done")
            return
        try:
            u = [int(v) for v in mv.controller.step(x)]
        except Exception as exc:  # noqa: BLE001 (reported to the host as the C's failure)
            emu.event("fault", kind="controller", message=str(exc))
            self.end_move(P.End.CONTROLLER, 1)
            emu._command_zero("on-board move ended: controller")
            return
        settled = all(abs(x[i] - arm.target[i]) <= arm.tol and abs(x[i] - mv.prev[i])
                      <= arm.rate_tol for i in range(len(x)))
        mv.prev = list(x)
        mv.calm = mv.calm + 1 if settled else 0
        if arm.settle_samples and mv.calm >= arm.settle_samples:
            self.end_move(P.End.SETTLED)
            emu._command_zero("on-board move ended: settled")
            return
        emu.plant.apply(u)
        self._record(P.End.RUNNING)
        mv.k += 1


_END_NAMES = {0: "running", 1: "settled", 2: "done", 3: "travel-limit", 4: "watchdog",
              5: "host SAFE", 6: "controller", 7: "host behind"}


@dataclass
class _Move:
    """An armed on-board move: its ARM, its controller, where it is."""

    arm: P.Arm
    controller: Any
    k: int = 0
    produced: int = 0
    acked: int = 0
    calm: int = 0
    prev: list | None = None


def serve(address: tuple[str, int], config: SimRigConfig, *, lockstep: bool = False,
          faults: Sequence[Fault] = (), events: str | os.PathLike | None = None,
          reset_on_connect: bool = False, on_ready: Callable[[tuple[str, int]], None] | None = None,
          should_stop: Callable[[], bool] | None = None,
          protocol: int = P.PROTOCOL_VERSION, on_board=None) -> None:
    """Listen on ``address`` and serve hosts until stopped.

    Parameters
    ----------
    address : (host, port)
        Port 0 picks a free port; ``on_ready`` gets the bound address.
    config, lockstep, faults, events, reset_on_connect, protocol, on_board
        See :class:`Emulator`.
    on_ready : callable, optional
        Called once with the bound ``(host, port)``, when connections are accepted.
    should_stop : callable, optional
        Polled at least every 0.2 s; true ends the server.
    """
    host, port = address
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    emu = Emulator(config, lockstep=lockstep, faults=faults, events=events,
                   reset_on_connect=reset_on_connect, protocol=protocol, on_board=on_board)
    with socket.socket(family, socket.SOCK_STREAM) as srv:
        srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        srv.bind((host, port))
        srv.listen(MAX_CONNECTIONS)
        bound = srv.getsockname()[:2]
        emu.event("listen", host=bound[0], port=bound[1],
                  mode="lockstep" if lockstep else "wall-clock", protocol=max(emu.versions))
        if on_ready is not None:
            on_ready((bound[0], bound[1]))
        try:
            emu.serve_forever(srv, should_stop)
        finally:
            emu.close()


def run_emulator(listen: str, *, config: str | os.PathLike | None = None, lockstep: bool = False,
                 allow_remote: bool = False, faults: Sequence[str] = (),
                 events: str | os.PathLike | None = None, reset_on_connect: bool = False,
                 protocol: int = P.PROTOCOL_VERSION, model: str | None = None,
                 controller: str | None = None, umax: float | None = None,
                 mode: str = "robust", out=None) -> None:
    """What ``deadbeat rig emulate`` does: check the arguments, announce, serve until stopped.

    Prints ``listening on HOST:PORT (...)`` (one line, flushed) once connections are
    accepted; ends on SIGINT or SIGTERM with the command at 0. With ``model`` and
    ``controller`` (a built-in name or a discrete-model JSON file; deadbeat or
    saturating, with ``umax`` and ``mode`` as ``export-c`` takes them) it runs that
    controller on-board (protocol version 3).

    Raises
    ------
    ValueError
        A bad ``--listen`` (or one that is not loopback without ``allow_remote``),
        ``--fault``, ``--protocol``, ``--model`` or ``--controller``; a bad rig
        configuration file.
    """
    import signal
    import sys

    from ._simrig import load_simrig_config

    address = parse_listen(listen, allow_remote=allow_remote)
    parsed = [parse_fault(f) for f in faults]
    if protocol not in P.PROTOCOL_VERSIONS:
        raise ValueError(f"--protocol must be one of "
                         f"{', '.join(map(str, sorted(P.PROTOCOL_VERSIONS)))}, got {protocol}")
    cfg = load_simrig_config(config)
    out = sys.stdout if out is None else out
    on_board = _on_board(model, controller, umax, mode, cfg)

    def on_term(signum, frame):  # noqa: ARG001
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, on_term)

    def ready(bound):
        how = "lock-step" if lockstep else "wall-clock"
        board = "" if on_board is None else (f", controller {on_board.hash:016x}: "
                                             f"{on_board.description}")
        out.write(f"listening on {bound[0]}:{bound[1]} ({how}, dt {cfg.dt * 1e3:g} ms, "
                  f"protocol {protocol}{board})\n")
        out.flush()

    try:
        serve(address, cfg, lockstep=lockstep, faults=parsed, events=events,
              reset_on_connect=reset_on_connect, on_ready=ready, protocol=protocol,
              on_board=on_board)
    except KeyboardInterrupt:
        pass


def _on_board(model, controller, umax, mode, cfg):
    """The on-board controller the emulator runs (None without --model and --controller)."""
    if model is None and controller is None:
        return None
    if model is None or controller is None:
        raise ValueError("--model and --controller go together: the controller the emulator "
                         "runs on-board, designed on that model")
    from ..models import load_model
    from ._onboard import BOARD_CONTROLLERS, OnBoardController

    if controller not in BOARD_CONTROLLERS:
        raise ValueError(f"--controller must be one of {', '.join(BOARD_CONTROLLERS)}, got "
                         f"'{controller}'")
    if mode not in ("robust", "time-optimal"):
        raise ValueError(f"--mode must be robust or time-optimal, got '{mode}'")
    if umax is not None and not (umax > 0):
        raise ValueError(f"--umax must be a positive number of DAC counts, got {umax}")
    m = load_model(model)
    if (m.n, m.m) != (4, 1):
        raise ValueError(f"--model must have 4 states [motor, load, motor_diff, load_diff] and "
                         f"1 input for the simulated rig, got {m.n} states and {m.m} inputs")
    return OnBoardController(m, controller=controller, umax=umax, mode=mode,
                             dac_range=(cfg.dac_min, cfg.dac_max))
