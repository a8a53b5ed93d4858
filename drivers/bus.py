"""Opening the cell's CAN bus from its configuration, and recording traffic to a trace.

:func:`open_bus` opens ``socketcan`` (can0 / vcan0), python-can's ``virtual``,
``udp_multicast`` (only inside a private network namespace that holds nothing but
``lo``: multicast must never leave the machine) or ``lockstep`` (an endpoint of a
:class:`~drivers.lockstep.LockstepHub`). :class:`TraceRecorder` writes every frame
in the canutils ``.log`` format that ``can.LogReader`` reads, with timestamps from
the time it is given (virtual time in lockstep, so equal seeds give equal files).

On ``udp_multicast`` a socket hears only the group it joined (:func:`open_bus` clears
Linux's ``IP_MULTICAST_ALL``: python-can binds every bus to the same port on every
address, so without it each bus of a cell of several would hear the others' groups
too). Every datagram sent to the group comes back to every socket of the host, the
sender's own included (multicast loopback: the other processes on the same host
receive through it, so it cannot be switched off). :func:`open_bus` drops
those echoes of the bus's own frames (:class:`OwnEcho`), so a frame is seen once: as
sent by its sender, as received by the others, as on a CAN bus (socketcan does not
deliver a socket's own frames to it either).
"""

from __future__ import annotations

import logging
import socket
from collections import deque
from pathlib import Path
from types import TracebackType
from typing import IO, Any, Final, Protocol

import can
from mypy_extensions import mypyc_attr

from drivers.busload import frame_bits_worst
from drivers.config import BusInterface, BusSettings
from drivers.lockstep import Frame, LockstepBus, LockstepHub, is_plain
from drivers.units import NS_PER_S, NS_PER_US

CAN_ERR_FLAG: Final = 0x20000000
CAN_ERR_BUSERROR: Final = 0x00000080
LOOPBACK: Final = "lo"
TRACE_BATCH_LINES: Final = 2048
"""Trace lines formatted before they are written to the file together."""
HEX_CACHE_MAX: Final = 4096
"""Payload texts kept between batches (cleared beyond)."""
ECHO_PENDING_MAX: Final = 4096
"""Sent datagrams remembered until their echo comes back (the oldest are forgotten)."""
IP_MULTICAST_ALL: Final = 49
IPV6_MULTICAST_ALL: Final = 29
"""Linux socket options (``linux/in.h``, ``linux/in6.h``): 0 = receive only the groups
this socket joined."""

log = logging.getLogger(__name__)


@mypyc_attr(native_class=False)  # compiled: an exception stays a Python class
class BusOpenError(RuntimeError):
    """The bus cannot (or must not) be opened; the message names interface and cause."""


def network_interfaces() -> list[str]:
    """Names of the network interfaces of this process's network namespace (netlink)."""
    return [name for _, name in socket.if_nameindex()]


def in_private_netns() -> bool:
    """True when this network namespace holds only ``lo`` (a private namespace)."""
    return network_interfaces() == [LOOPBACK]


class OwnEcho:
    """Recognises the echoes of the datagrams one udp_multicast bus sent.

    Wraps the bus's socket (python-can's ``GeneralPurposeUdpMulticastBus``): every
    datagram sent is remembered; a datagram received that equals one remembered is its
    echo (loopback delivers them in the order sent, so the ones remembered before it
    were lost and are forgotten with it) and is not handed to the bus.
    """

    def __init__(self, inner: Any, limit: int = ECHO_PENDING_MAX) -> None:
        self.inner = inner
        self.limit = limit
        self.pending: deque[bytes] = deque()
        self.dropped = 0
        """Echoes dropped so far."""

    def send(self, data: bytes, timeout: float | None = None) -> None:
        self.inner.send(data, timeout)
        self.pending.append(bytes(data))
        if len(self.pending) > self.limit:
            self.pending.popleft()

    def is_echo(self, data: bytes) -> bool:
        """True (and forgotten) if ``data`` is the echo of a datagram sent here."""
        pending = self.pending
        if not pending:
            return False
        if pending[0] == data:
            pending.popleft()
            return True
        try:
            k = pending.index(data)
        except ValueError:
            return False
        for _ in range(k + 1):
            pending.popleft()
        return True

    def recv(self, timeout: float | None = None) -> Any:
        """The next datagram that is not an echo. Echoes are skipped without waiting
        again (a ``recv(0.0)`` must still return a frame queued behind an echo); None
        when only echoes were there (python-can's ``BusABC.recv`` then waits on for
        the time left, if any)."""
        result = self.inner.recv(timeout)
        while result and self.is_echo(result[0]):
            self.dropped += 1
            result = self.inner.recv(0.0)
        return result

    def fileno(self) -> int:
        return int(self.inner.fileno())

    def shutdown(self) -> None:
        self.inner.shutdown()


def _own_group_only(bus: can.BusABC) -> None:
    """The udp_multicast bus's socket receives its own group only (not every group some
    socket of the host joined on its port)."""
    inner = getattr(bus, "_multicast", None)
    sock = getattr(inner, "_socket", None)
    if not isinstance(sock, socket.socket):
        log.warning(
            "udp_multicast bus: python-can %s has no socket to restrict to its group: with"
            " several groups on one port each bus hears them all",
            can.__version__,
        )
        return
    try:
        if sock.family == socket.AF_INET6:
            sock.setsockopt(socket.IPPROTO_IPV6, IPV6_MULTICAST_ALL, 0)
        else:
            sock.setsockopt(socket.IPPROTO_IP, IP_MULTICAST_ALL, 0)
    except OSError as exc:
        log.warning("udp_multicast bus: cannot restrict the socket to its group: %s", exc)


def _drop_own_echoes(bus: can.BusABC) -> can.BusABC:
    inner = getattr(bus, "_multicast", None)
    if inner is None or not callable(getattr(inner, "recv", None)):
        log.warning(
            "udp_multicast bus: python-can %s has no socket to wrap: the bus's own frames"
            " come back to it as received",
            can.__version__,
        )
        return bus
    bus._multicast = OwnEcho(inner)  # type: ignore[attr-defined]
    return bus


def open_bus(
    bus: BusSettings,
    *,
    receive_own_messages: bool = False,
    hub: LockstepHub | None = None,
) -> can.BusABC:
    """Open the configured bus.

    Args:
        bus: interface, channel, bit rate, FD flag and extra python-can options.
        receive_own_messages: deliver frames sent on this bus back to it (on
            udp_multicast: keep the echoes python-can would deliver anyway; without it
            they are dropped).
        hub: the lockstep hub (required for ``interface: lockstep``).

    Raises:
        BusOpenError: udp_multicast outside a private network namespace, lockstep
            without a hub, or python-can failing to open the interface.
    """
    options = dict(bus.options)
    if bus.interface is BusInterface.LOCKSTEP:
        if hub is None:
            raise BusOpenError("lockstep bus: no LockstepHub given (open_bus(..., hub=hub))")
        return hub.connect(bus.channel, receive_own_messages=receive_own_messages)
    if bus.interface is BusInterface.UDP_MULTICAST:
        names = network_interfaces()
        if names != [LOOPBACK]:
            raise BusOpenError(
                f"udp_multicast bus {bus.channel}: refused outside a private network namespace"
                f" (this namespace has {', '.join(names)}; multicast would leave the machine)."
                " Run inside `unshare -n` with `ip link set lo up;"
                " ip route add 239.0.0.0/8 dev lo`."
            )
    multicast = bus.interface is BusInterface.UDP_MULTICAST
    # python-can's udp_multicast refuses receive_own_messages=True: it always delivers them.
    kwargs: dict[str, Any] = {"receive_own_messages": receive_own_messages and not multicast}
    if bus.interface is BusInterface.SOCKETCAN or multicast:
        kwargs["fd"] = bus.fd
    kwargs.update(options)
    try:
        opened = can.Bus(interface=str(bus.interface), channel=bus.channel, **kwargs)
    except (can.CanError, OSError, ValueError, ImportError) as exc:
        raise BusOpenError(f"{bus.interface} bus {bus.channel}: cannot open: {exc}") from exc
    if multicast:
        _own_group_only(opened)
    if multicast and not receive_own_messages:
        return _drop_own_echoes(opened)
    return opened


SendFailures = tuple[tuple[int, str], ...]
"""The frames of a batch that could not be sent: (index in the batch, why)."""


class FramePort(Protocol):
    """A bus as the CANopen master uses it: frames in and out in batches.

    A lockstep endpoint (:class:`~drivers.lockstep.LockstepBus`) is one itself; any
    other python-can bus becomes one through :class:`PolledPort`. Neither call blocks
    or raises: a failure comes back as text.
    """

    def recv_batch(self) -> tuple[list[Frame], str]:
        """Every frame received and not yet taken, oldest first, as :data:`Frame`
        tuples; and ``""``, or why receiving stopped (the frames before it are kept)."""
        ...

    def send_batch(self, frames: list[tuple[int, bytes]]) -> SendFailures:
        """Send classical 11-bit data frames ``(arbitration_id, data)`` in order."""
        ...


class PolledPort:
    """:class:`FramePort` of a python-can bus: ``recv(0)`` until it has nothing, one
    ``send`` per frame (each identifier's ``can.Message`` allocated once and reused:
    python-can copies or serialises what it sends)."""

    def __init__(self, bus: can.BusABC) -> None:
        self.bus = bus
        self._msgs: dict[int, can.Message] = {}

    def recv_batch(self) -> tuple[list[Frame], str]:
        frames: list[Frame] = []
        bus = self.bus
        while True:
            try:
                msg = bus.recv(0.0)
            except (can.CanError, OSError) as exc:
                return frames, f"receive failed: {exc}"
            if msg is None:
                return frames, ""
            data = bytes(msg.data) if msg.data is not None else b""
            t_ns = round(msg.timestamp * NS_PER_S)
            channel = str(msg.channel) if msg.channel is not None else ""
            full = None if is_plain(msg, data) else msg
            frames.append((t_ns, msg.arbitration_id, data, channel, full))

    def send_batch(self, frames: list[tuple[int, bytes]]) -> SendFailures:
        failed: list[tuple[int, str]] = []
        msgs = self._msgs
        bus = self.bus
        for i, (cob, data) in enumerate(frames):
            msg = msgs.get(cob)
            if msg is None or len(msg.data) != len(data):
                msg = msgs[cob] = can.Message(
                    arbitration_id=cob, data=bytearray(data), is_extended_id=False
                )
            else:
                msg.data[:] = data
            try:
                bus.send(msg)
            except (can.CanError, OSError) as exc:
                failed.append((i, f"send failed: {exc}"))
        return tuple(failed)


def frame_port(bus: can.BusABC) -> FramePort:
    """The bus as a :class:`FramePort`: a lockstep endpoint as it is, any other bus
    polled (:class:`PolledPort`)."""
    if isinstance(bus, LockstepBus):
        return bus
    return PolledPort(bus)


_Batch = tuple[str, list[Frame] | list[tuple[int, bytes]], bool, bool, bool, list[int]]
"""A lockstep batch in the trace: (time and channel prefix, frames, received, hub frames
or pairs, tallied, the tally slots of its channel)."""
_EXT: Final = 65
"""Tally slot offset of extended-identifier frames: slots 0..64 are standard frames by
data length (up to CAN FD's 64 bytes), 65..129 extended ones."""


class BusTally:
    """Worst-case bits of the frames a :class:`TraceRecorder` wrote from a start time on,
    and the time of the first and the last of them as the trace file gives it (s)."""

    def __init__(self, bits: int, t_first_s: float | None, t_last_s: float | None) -> None:
        self.bits = bits
        self.t_first_s = t_first_s
        self.t_last_s = t_last_s

    def load_pct(self, bitrate: int) -> float | None:
        """Bus load (%) at ``bitrate`` bit/s between the first and the last frame."""
        if self.t_first_s is None or self.t_last_s is None or self.t_last_s <= self.t_first_s:
            return None
        return 100.0 * self.bits / ((self.t_last_s - self.t_first_s) * bitrate)


def _slot(msg: can.Message) -> int:
    """The tally slot of a frame: as its trace line reads (error frames are written with
    an extended identifier and no data, remote frames without data)."""
    if msg.is_error_frame:
        return _EXT
    dlc = 0 if msg.is_remote_frame else len(msg.data)
    return dlc + _EXT if msg.is_extended_id else dlc


class TraceRecorder:
    """Writes frames to a canutils ``.log`` file (``(s.us) channel ID#DATA R|T``).

    Timestamps are ``(t_ns - start_ns)`` formatted from integers, so the file depends
    only on the frames and the times given, never on the wall clock.

    The batch calls (:meth:`record_frames`, :meth:`record_sent`) take the channel of
    their frames: one trace holds several buses, each line naming its bus, and the
    bits are tallied per channel (:meth:`tally`).

    Args:
        path: file to write (truncated).
        channel: channel name written on each line (unless a call names another).
        start_ns: time that becomes 0.000000 in the file.
    """

    def __init__(self, path: str | Path, channel: str = "can0", start_ns: int = 0) -> None:
        self.path = Path(path)
        self.channel = channel
        self.start_ns = start_ns
        self.frames = 0
        self._file: IO[str] | None = open(self.path, "w", encoding="ascii", buffering=1 << 16)  # noqa: SIM115
        self._last_t_ns = -1
        self._prefix = ""
        self._time_text = ""
        self._prefixes: dict[str, str] = {}
        """Prefixes of the other channels at the current time."""
        self._ids: dict[int, str] = {}
        self._hex: dict[bytes, str] = {}
        self._pending: list[str | _Batch] = []
        """Lines not yet handed to the file, in order: formatted, or lockstep batches that
        are formatted when the file is written (together, in one tight loop)."""
        self._pending_lines = 0
        self._tally_from_ns: int | None = None
        self._tally_now = False
        self._slots = [0] * (2 * _EXT)
        """Frames tallied per slot: data length (standard) or ``_EXT`` + length."""
        self._channel_slots: dict[str, list[int]] = {channel: self._slots}
        """The same per channel."""
        self._tally_first_ns: int | None = None
        self._tally_last_ns: int | None = None

    def tally_from(self, t_ns: int) -> None:
        """Tally the bus bits of every frame recorded at or after ``t_ns`` (see
        :meth:`tally`); frames recorded before stay out of it."""
        self._tally_from_ns = t_ns
        self._tally_now = self._last_t_ns >= t_ns

    def tally(self, channel: str | None = None) -> BusTally:
        """Worst-case bits (error frames as extended frames without data, remote frames
        as frames without data) of the frames tallied since :meth:`tally_from`; what
        :func:`drivers.busload.frame_bits_worst` gives for each line of the file
        (checked line by line in ``tests/unit/test_simulate_busload.py``). ``channel``:
        only the lines of that channel (None: all)."""
        self._spill()
        bits = 0
        if channel is None:
            tables = list(self._channel_slots.values())
        else:
            tables = [self._channel_slots.get(channel, [])]
        for table in tables:
            for slot, count in enumerate(table):
                if count:
                    bits += count * frame_bits_worst(slot % _EXT, extended=slot >= _EXT)
        return BusTally(
            bits, self._file_time(self._tally_first_ns), self._file_time(self._tally_last_ns)
        )

    def _file_time(self, t_ns: int | None) -> float | None:
        if t_ns is None:
            return None
        sec, usec = divmod((t_ns - self.start_ns) // NS_PER_US, 1_000_000)
        return float(f"{sec}.{usec:06d}")

    def _set_time(self, t_ns: int) -> None:
        self._last_t_ns = t_ns
        if self._tally_from_ns is not None and t_ns >= self._tally_from_ns:
            self._tally_now = True
        sec, usec = divmod((t_ns - self.start_ns) // NS_PER_US, 1_000_000)
        self._time_text = f"({sec}.{usec:06d}) "
        self._prefix = f"{self._time_text}{self.channel} "
        if self._prefixes:
            self._prefixes.clear()

    def _prefix_of(self, channel: str | None) -> str:
        """The line prefix (time and channel) of ``channel`` now (None: the trace's)."""
        if channel is None or channel == self.channel:
            return self._prefix
        prefix = self._prefixes.get(channel)
        if prefix is None:
            prefix = self._prefixes[channel] = f"{self._time_text}{channel} "
        return prefix

    def _slots_of(self, channel: str | None) -> list[int]:
        if channel is None:
            return self._slots
        slots = self._channel_slots.get(channel)
        if slots is None:
            slots = self._channel_slots[channel] = [0] * (2 * _EXT)
        return slots

    def _ident(self, key: int, extended: bool = False) -> str:
        ident = self._ids.get(key)
        if ident is None:
            arbitration_id = key & ~(1 << 31)
            ident = f"{arbitration_id:08X}#" if extended else f"{arbitration_id:03X}#"
            self._ids[key] = ident
        return ident

    def _message_line(self, prefix: str, msg: can.Message, rx: bool) -> str:
        if msg.is_error_frame:
            return f"{prefix}{CAN_ERR_FLAG | CAN_ERR_BUSERROR:08X}#\n"
        extended = bool(msg.is_extended_id)
        ident = self._ident(msg.arbitration_id | (1 << 31 if extended else 0), extended)
        data = "R" if msg.is_remote_frame else bytes(msg.data).hex().upper()
        return f"{prefix}{ident}{data}{' R' if rx else ' T'}\n"

    def record(self, msg: can.Message, t_ns: int, rx: bool) -> None:
        """Append one frame seen at ``t_ns`` (ns), received (``rx``) or sent."""
        if self._file is None:
            return
        if t_ns != self._last_t_ns:
            self._set_time(t_ns)
        self.frames += 1
        if self._tally_now:
            self._tally_message(msg, t_ns)
        self._append(self._message_line(self._prefix, msg, rx))

    def _tally_message(self, msg: can.Message, t_ns: int) -> None:
        self._slots[_slot(msg)] += 1
        self._tallied(t_ns)

    def _tallied(self, t_ns: int) -> None:
        if self._tally_first_ns is None:
            self._tally_first_ns = t_ns
        self._tally_last_ns = t_ns

    def record_data(self, arbitration_id: int, data: bytes, t_ns: int, rx: bool) -> None:
        """Fast path of :meth:`record` for a classical data frame with an 11-bit id."""
        if self._file is None:
            return
        if t_ns != self._last_t_ns:
            self._set_time(t_ns)
        self.frames += 1
        if self._tally_now:
            self._slots[len(data)] += 1
            self._tallied(t_ns)
        ident = self._ids.get(arbitration_id) or self._ident(arbitration_id)
        self._append(f"{self._prefix}{ident}{data.hex().upper()}{' R' if rx else ' T'}\n")

    def record_frames(
        self, frames: list[Frame], t_ns: int, rx: bool, channel: str | None = None
    ) -> None:
        """:meth:`record` for lockstep hub frames seen at ``t_ns`` (ns) on ``channel``
        (None: the trace's); ``frames`` is kept (not copied) until the lines are
        written: the caller must not change it."""
        if self._file is None:
            return
        if t_ns != self._last_t_ns:
            self._set_time(t_ns)
        n = len(frames)
        self.frames += n
        if self._tally_now and n:
            self._tallied(t_ns)
        self._pending.append(
            (
                self._prefix_of(channel),
                frames,
                rx,
                True,
                self._tally_now,
                self._slots_of(channel),
            )
        )
        self._pending_lines += n
        if self._pending_lines >= TRACE_BATCH_LINES:
            self._spill()

    def record_sent(
        self, sent: list[tuple[int, bytes]], t_ns: int, channel: str | None = None
    ) -> None:
        """:meth:`record_data` for classical data frames ``(id, data)`` sent at ``t_ns``
        on ``channel`` (None: the trace's)."""
        if self._file is None:
            return
        if t_ns != self._last_t_ns:
            self._set_time(t_ns)
        n = len(sent)
        self.frames += n
        if self._tally_now and n:
            self._tallied(t_ns)
        self._pending.append(
            (
                self._prefix_of(channel),
                sent.copy(),
                False,
                False,
                self._tally_now,
                self._slots_of(channel),
            )
        )
        self._pending_lines += n
        if self._pending_lines >= TRACE_BATCH_LINES:
            self._spill()

    def _append(self, line: str) -> None:
        self._pending.append(line)
        self._pending_lines += 1
        if self._pending_lines >= TRACE_BATCH_LINES:
            self._spill()

    def _spill(self) -> None:
        if self._file is not None and self._pending:
            self._file.write("".join(self._format_pending()))
        self._pending.clear()
        self._pending_lines = 0

    def _format_pending(self) -> list[str]:
        out: list[str] = []
        ids = self._ids
        # Payloads repeat (SYNC, heartbeats, statuswords, outputs, axes at rest): their
        # hex text is kept, up to a bound.
        hexes = self._hex
        if len(hexes) > HEX_CACHE_MAX:
            hexes.clear()
        for item in self._pending:
            if isinstance(item, str):
                out.append(item)
                continue
            prefix, batch, rx, hub_frames, tallied, slots = item
            end = " R\n" if rx else " T\n"
            if hub_frames:
                for _, arbitration_id, data, _, full in batch:  # type: ignore[misc]
                    if full is not None:
                        if tallied:
                            slots[_slot(full)] += 1
                        out.append(self._message_line(prefix, full, rx))
                        continue
                    if tallied:
                        slots[len(data)] += 1
                    ident = ids.get(arbitration_id) or self._ident(arbitration_id)
                    text = hexes.get(data)
                    if text is None:
                        text = hexes[data] = data.hex().upper()
                    out.append(f"{prefix}{ident}{text}{end}")
            else:
                for arbitration_id, data in batch:  # type: ignore[misc]
                    if tallied:
                        slots[len(data)] += 1
                    ident = ids.get(arbitration_id) or self._ident(arbitration_id)
                    text = hexes.get(data)
                    if text is None:
                        text = hexes[data] = data.hex().upper()
                    out.append(f"{prefix}{ident}{text}{end}")
        return out

    def spill(self) -> None:
        """Hand the pending lines to the file (its buffer; no flush). The pending
        batches hold the frames they will format: a caller about to run the garbage
        collector spills first, so that those die by reference count instead of being
        traversed by the collection."""
        self._spill()

    def flush(self) -> None:
        """Hand the pending lines to the file and flush it."""
        self._spill()
        if self._file is not None:
            self._file.flush()

    def close(self) -> None:
        """Write what is pending, flush and close the file (idempotent)."""
        if self._file is not None:
            self._spill()
            self._file.close()
            self._file = None

    def __enter__(self) -> TraceRecorder:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
