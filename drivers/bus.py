"""Opening the cell's CAN bus from its configuration, and recording traffic to a trace.

:func:`open_bus` opens ``socketcan`` (can0 / vcan0), python-can's ``virtual``,
``udp_multicast`` (only inside a private network namespace that holds nothing but
``lo``: multicast must never leave the machine) or ``lockstep`` (an endpoint of a
:class:`~drivers.lockstep.LockstepHub`). :class:`TraceRecorder` writes every frame
in the canutils ``.log`` format that ``can.LogReader`` reads, with timestamps from
the time it is given (virtual time in lockstep, so equal seeds give equal files).
"""

from __future__ import annotations

import socket
from pathlib import Path
from types import TracebackType
from typing import IO, Any, Final

import can

from controller.configuration.cell import BusConfig, BusInterface
from drivers.lockstep import Frame, LockstepHub

NS_PER_S: Final = 1_000_000_000
NS_PER_US: Final = 1_000
CAN_ERR_FLAG: Final = 0x20000000
CAN_ERR_BUSERROR: Final = 0x00000080
LOOPBACK: Final = "lo"
TRACE_BATCH_LINES: Final = 2048
"""Trace lines formatted before they are written to the file together."""


class BusOpenError(RuntimeError):
    """The bus cannot (or must not) be opened; the message names interface and cause."""


def network_interfaces() -> list[str]:
    """Names of the network interfaces of this process's network namespace (netlink)."""
    return [name for _, name in socket.if_nameindex()]


def in_private_netns() -> bool:
    """True when this network namespace holds only ``lo`` (a private namespace)."""
    return network_interfaces() == [LOOPBACK]


def open_bus(
    bus: BusConfig,
    *,
    receive_own_messages: bool = False,
    hub: LockstepHub | None = None,
) -> can.BusABC:
    """Open the configured bus.

    Args:
        bus: interface, channel, bit rate, FD flag and extra python-can options.
        receive_own_messages: deliver frames sent on this bus back to it.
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
    kwargs: dict[str, Any] = {"receive_own_messages": receive_own_messages}
    if bus.interface is BusInterface.SOCKETCAN or bus.interface is BusInterface.UDP_MULTICAST:
        kwargs["fd"] = bus.fd
    kwargs.update(options)
    try:
        return can.Bus(interface=str(bus.interface), channel=bus.channel, **kwargs)
    except (can.CanError, OSError, ValueError, ImportError) as exc:
        raise BusOpenError(f"{bus.interface} bus {bus.channel}: cannot open: {exc}") from exc


class TraceRecorder:
    """Writes frames to a canutils ``.log`` file (``(s.us) channel ID#DATA R|T``).

    Timestamps are ``(t_ns - start_ns)`` formatted from integers, so the file depends
    only on the frames and the times given, never on the wall clock.

    Args:
        path: file to write (truncated).
        channel: channel name written on each line.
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
        self._ids: dict[int, str] = {}
        self._lines: list[str] = []
        """Formatted lines not yet handed to the file (written in batches)."""

    def _set_time(self, t_ns: int) -> None:
        self._last_t_ns = t_ns
        sec, usec = divmod((t_ns - self.start_ns) // NS_PER_US, 1_000_000)
        self._prefix = f"({sec}.{usec:06d}) {self.channel} "

    def record(self, msg: can.Message, t_ns: int, rx: bool) -> None:
        """Append one frame seen at ``t_ns`` (ns), received (``rx``) or sent."""
        if self._file is None:
            return
        if msg.is_error_frame:
            if t_ns != self._last_t_ns:
                self._set_time(t_ns)
            self.frames += 1
            self._append(f"{self._prefix}{CAN_ERR_FLAG | CAN_ERR_BUSERROR:08X}#\n")
            return
        if not msg.is_extended_id and not msg.is_remote_frame:
            self.record_data(msg.arbitration_id, bytes(msg.data), t_ns, rx)
            return
        if t_ns != self._last_t_ns:
            self._set_time(t_ns)
        self.frames += 1
        key = msg.arbitration_id | (1 << 31 if msg.is_extended_id else 0)
        ident = self._ids.get(key)
        if ident is None:
            ident = (
                f"{msg.arbitration_id:08X}#" if msg.is_extended_id else f"{msg.arbitration_id:03X}#"
            )
            self._ids[key] = ident
        data = "R" if msg.is_remote_frame else msg.data.hex().upper()
        self._append(self._prefix + ident + data + (" R\n" if rx else " T\n"))

    def record_data(self, arbitration_id: int, data: bytes, t_ns: int, rx: bool) -> None:
        """Fast path of :meth:`record` for a classical data frame with an 11-bit id."""
        if self._file is None:
            return
        if t_ns != self._last_t_ns:
            self._set_time(t_ns)
        self.frames += 1
        ident = self._ids.get(arbitration_id)
        if ident is None:
            ident = self._ids[arbitration_id] = f"{arbitration_id:03X}#"
        lines = self._lines
        lines.append(f"{self._prefix}{ident}{data.hex().upper()}{' R' if rx else ' T'}\n")
        if len(lines) >= TRACE_BATCH_LINES:
            self._spill()

    def record_frames(self, frames: list[Frame], t_ns: int, rx: bool) -> None:
        """:meth:`record` for a batch of lockstep hub frames seen at ``t_ns`` (ns)."""
        if self._file is None:
            return
        if t_ns != self._last_t_ns:
            self._set_time(t_ns)
        prefix = self._prefix
        ids = self._ids
        lines = self._lines
        end = " R\n" if rx else " T\n"
        for _, arbitration_id, data, _, full in frames:
            if full is not None:
                self.record(full, t_ns, rx)
                continue
            self.frames += 1
            ident = ids.get(arbitration_id)
            if ident is None:
                ident = ids[arbitration_id] = f"{arbitration_id:03X}#"
            lines.append(f"{prefix}{ident}{data.hex().upper()}{end}")
        if len(lines) >= TRACE_BATCH_LINES:
            self._spill()

    def record_sent(self, sent: list[tuple[int, bytes]], t_ns: int) -> None:
        """:meth:`record_data` for a batch of classical data frames sent at ``t_ns`` (ns)."""
        if self._file is None:
            return
        if t_ns != self._last_t_ns:
            self._set_time(t_ns)
        prefix = self._prefix
        ids = self._ids
        lines = self._lines
        self.frames += len(sent)
        for arbitration_id, data in sent:
            ident = ids.get(arbitration_id)
            if ident is None:
                ident = ids[arbitration_id] = f"{arbitration_id:03X}#"
            lines.append(f"{prefix}{ident}{data.hex().upper()} T\n")
        if len(lines) >= TRACE_BATCH_LINES:
            self._spill()

    def _append(self, line: str) -> None:
        self._lines.append(line)
        if len(self._lines) >= TRACE_BATCH_LINES:
            self._spill()

    def _spill(self) -> None:
        if self._file is not None and self._lines:
            self._file.write("".join(self._lines))
        self._lines.clear()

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
