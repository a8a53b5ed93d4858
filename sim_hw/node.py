"""A simulated CANopen slave (CiA 301): object dictionary from an EDS, NMT, SDO server,
heartbeat producer and consumer, EMCY, and PDOs on SYNC as the master mapped them.

A device (drive, encoder, I/O) subclasses :class:`SimNode` and provides live
objects (``self.live[(index, sub)] = getter``) and reacts to writes
(:meth:`SimNode.on_write`), to SYNC (:meth:`SimNode.on_sync`) and to the loss of a
consumed heartbeat (:meth:`SimNode.on_heartbeat_lost`). The node never reads a clock:
every entry point takes the plant's time ``t_ns``.
"""

from __future__ import annotations

import struct
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import ClassVar, Final

from drivers.canopen import objects as o
from drivers.canopen.eds import STRUCT_BITS, VISIBLE_STRING, Eds
from drivers.canopen.emcy import encode_emcy
from drivers.canopen.sdo import (
    SdoCommand,
    abort_frame,
    download_response,
    parse_request,
    upload_response,
    upload_segment,
)
from drivers.units import NS_PER_MS

COMM_AREA_END: Final = 0x2000
"""Objects below this index are the communication profile (reset by reset communication)."""
Value = int | float | str | bytes
Send = Callable[[int, bytes], None]
_OPERATIONAL: Final = o.NmtState.OPERATIONAL
_SYNC_EVERY: Final = o.TRANSMISSION_SYNC_EVERY
_SYNC_MAX: Final = o.TRANSMISSION_SYNC_MAX


def _sampler(codec: struct.Struct, getters: tuple[Callable[[], Value], ...]) -> Callable[[], bytes]:
    """A function that samples the mapped objects and packs them (one call per PDO)."""
    pack = codec.pack
    if len(getters) == 1:
        (g0,) = getters
        return lambda: pack(g0())
    if len(getters) == 2:
        g0, g1 = getters
        return lambda: pack(g0(), g1())
    return lambda: pack(*[g() for g in getters])


@dataclass(slots=True)
class _TxPdo:
    cob_id: int
    transmission_type: int
    codec: struct.Struct
    getters: tuple[Callable[[], Value], ...]
    count: int = 0
    sample: Callable[[], bytes] = bytes


@dataclass(slots=True)
class _RxPdo:
    cob_id: int
    transmission_type: int
    codec: struct.Struct
    entries: tuple[tuple[int, int], ...]
    pending: bytes | None = None
    device_only: bool = False
    """Every mapped object is outside the communication area (plain store + on_write)."""
    hooked: tuple[bool, ...] = ()
    """Per entry: the device's :meth:`SimNode.on_write` wants to see writes of it."""
    store: Callable[[bytes], None] | None = None
    """For a device-only RPDO: stores the unpacked values in mapping order, each followed
    by ``on_write`` where hooked (see :func:`_storer`)."""


def _storer(node: SimNode, pdo: _RxPdo) -> Callable[[bytes], None]:
    """The store of a device-only RPDO's data, unrolled for the usual one or two entries."""
    values = node.values
    unpack = pdo.codec.unpack
    pairs = tuple(zip(pdo.entries, pdo.hooked, strict=True))
    if len(pairs) == 1:
        ((k0, h0),) = pairs

        def store1(data: bytes) -> None:
            (v0,) = unpack(data)
            values[k0] = v0
            if h0:
                node.on_write(k0[0], k0[1], v0)

        return store1
    if len(pairs) == 2:
        (k0, h0), (k1, h1) = pairs

        def store2(data: bytes) -> None:
            v0, v1 = unpack(data)
            values[k0] = v0
            if h0:
                node.on_write(k0[0], k0[1], v0)
            values[k1] = v1
            if h1:
                node.on_write(k1[0], k1[1], v1)

        return store2

    def store(data: bytes) -> None:
        for (key, hooked), value in zip(pairs, unpack(data), strict=True):
            values[key] = value
            if hooked:
                node.on_write(key[0], key[1], value)

    return store


@dataclass(slots=True)
class _Consumer:
    node_id: int
    time_ns: int
    last_ns: int = -1
    armed: bool = False


def _defined_in(cls: type, name: str) -> type:
    return next(k for k in cls.__mro__ if name in k.__dict__)


def _write_hooks(cls: type[SimNode]) -> frozenset[int] | None:
    """``cls.write_hooks`` if it was declared with (or below) the ``on_write`` it describes;
    None (every write is passed on) if a subclass overrides ``on_write`` without it."""
    if issubclass(_defined_in(cls, "write_hooks"), _defined_in(cls, "on_write")):
        return cls.write_hooks
    return None


class SimNode:
    """One simulated slave on the bus.

    Args:
        name: the node name of the cell file.
        node_id: CANopen node id (1-127).
        eds: its object dictionary (defaults become the initial values).
        send: ``send(cob_id, data)`` puts a frame on the bus.
    """

    write_hooks: ClassVar[frozenset[int] | None] = None
    """Indices whose writes :meth:`on_write` reacts to (None: any); PDO writes of other
    objects are stored without calling it."""

    def __init__(self, name: str, node_id: int, eds: Eds, send: Send) -> None:
        self.name = name
        self.node_id = node_id
        self.eds = eds
        self._send_frame = send
        self.live: dict[tuple[int, int], Callable[[], Value]] = {}
        self.values: dict[tuple[int, int], Value] = {}
        self.nmt_state = o.NmtState.BOOT_UP
        self.powered = False
        # Fault injection.
        self.silent = False
        self.drop_tpdos = 0
        self.delay_tpdo_cycles = 0
        self._delayed: deque[tuple[int, int, bytes]] = deque()
        self._sync_count = 0
        self._tpdos: list[_TxPdo] = []
        self._sync_tpdos: list[_TxPdo] = []
        self._rpdos: dict[int, _RxPdo] = {}
        self._sync_rpdos: list[_RxPdo] = []
        self._consumers: dict[int, _Consumer] = {}
        self._pdo_dirty = True
        self._segment: bytes = b""
        self._segment_toggle = 0
        self._next_hb_ns = 0
        self.tick_due_ns = 0
        """:meth:`tick` has nothing to do before this time (ns): callers may skip it until
        then. Anything that can make it act earlier sets it back to 0."""
        self.tick_every_step = False
        """Keep :attr:`tick_due_ns` at 0, so callers tick every step (checks the skip)."""
        self.on_routes_changed: Callable[[], None] = lambda: None
        """Called when the COB-IDs this node listens to change (the plant rebuilds routes)."""
        self._hb_period_ns = 0
        self._reacts_to_sync = type(self).on_sync is not SimNode.on_sync
        """The device overrides :meth:`on_sync` (else the call is skipped)."""
        self._write_hooks = _write_hooks(type(self))
        self._load_defaults(comm_only=False)

    # --- dictionary -------------------------------------------------------------------

    def _load_defaults(self, comm_only: bool) -> None:
        for info in self.eds.variables():
            if comm_only and not o.DEVICE_TYPE <= info.index < COMM_AREA_END:
                continue
            default = info.default
            if default is None:
                default = "" if info.data_type == VISIBLE_STRING else 0
            self.values[(info.index, info.sub)] = default
        self._config_changed()
        self._hb_period_ns = self.get_int(o.PRODUCER_HEARTBEAT_TIME) * NS_PER_MS
        self.tick_due_ns = 0

    def _config_changed(self) -> None:
        self._pdo_dirty = True
        self.tick_due_ns = 0
        self.on_routes_changed()

    def get(self, index: int, sub: int = 0) -> Value:
        """Current value of ``index:sub`` (live objects are read from the device)."""
        getter = self.live.get((index, sub))
        if getter is not None:
            return getter()
        return self.values.get((index, sub), 0)

    def get_int(self, index: int, sub: int = 0) -> int:
        v = self.get(index, sub)
        return int(v) if isinstance(v, int | float) else 0

    def set_value(self, index: int, sub: int, value: Value) -> None:
        """Store a value (from SDO or RPDO) and let the device react."""
        self.values[(index, sub)] = value
        if index < COMM_AREA_END:
            if o.RPDO_COMM_BASE <= index < o.TPDO_MAP_BASE + len(o.TPDO_BASES) or index in (
                o.CONSUMER_HEARTBEAT_TIME,
                o.COB_ID_SYNC,
            ):
                self._config_changed()
            elif index == o.PRODUCER_HEARTBEAT_TIME:
                self._hb_period_ns = int(value) * NS_PER_MS
                self.tick_due_ns = 0
        self.on_write(index, sub, value)

    # --- device hooks -------------------------------------------------------------------

    def on_write(self, index: int, sub: int, value: Value) -> None:
        """A value was written by SDO or RPDO."""

    def on_sync(self, t_ns: int) -> None:
        """SYNC received (after the synchronous RPDOs were applied)."""

    def on_heartbeat_lost(self, node_id: int, t_ns: int) -> None:
        """A consumed heartbeat exceeded its consumer time."""

    def check_write(self, index: int, sub: int, value: int) -> int:
        """SDO abort code refusing the download of ``value`` to a device object, else 0."""
        return 0

    def on_reset(self) -> None:
        """NMT reset node: the application restarts."""

    def advance(self, t_ns: int, dt_s: float) -> None:
        """Physics of the device over ``dt_s`` ending at ``t_ns``."""

    # --- bus output ---------------------------------------------------------------------

    def send(self, cob_id: int, data: bytes) -> None:
        if not self.silent and self.powered:
            self._send_frame(cob_id, data)

    def emcy(self, code: int, register: int = o.ERROR_REGISTER_GENERIC, extra: bytes = b"") -> None:
        """Send an EMCY frame (also while stopped, as CiA 301 allows)."""
        self.values[(o.ERROR_REGISTER, 0)] = register
        cob = self.get_int(o.COB_ID_EMCY) & o.COB_ID_MASK_11BIT
        if not self.get_int(o.COB_ID_EMCY) & o.PDO_COB_ID_INVALID:
            self.send(cob, encode_emcy(code, register, extra))

    # --- NMT and boot -------------------------------------------------------------------

    def power_on(self, t_ns: int) -> None:
        """Boot: send the boot-up message and enter PRE-OPERATIONAL."""
        self.powered = True
        self._boot(t_ns)

    def _boot(self, t_ns: int) -> None:
        self.nmt_state = o.NmtState.PRE_OPERATIONAL
        self._consumers.clear()
        self._config_changed()
        self.send(o.HEARTBEAT_BASE + self.node_id, bytes([o.NmtState.BOOT_UP]))
        self._next_hb_ns = t_ns
        self.tick_due_ns = 0

    def handle_nmt(self, data: bytes, t_ns: int) -> None:
        if len(data) < 2 or data[1] not in (0, self.node_id) or not self.powered:
            return
        cmd = data[0]
        if cmd == o.NmtCommand.START:
            self.nmt_state = o.NmtState.OPERATIONAL
            self._rebuild()
        elif cmd == o.NmtCommand.STOP:
            self.nmt_state = o.NmtState.STOPPED
        elif cmd == o.NmtCommand.PRE_OPERATIONAL:
            self.nmt_state = o.NmtState.PRE_OPERATIONAL
        elif cmd == o.NmtCommand.RESET_NODE:
            self._load_defaults(comm_only=False)
            self.on_reset()
            self._boot(t_ns)
        elif cmd == o.NmtCommand.RESET_COMMUNICATION:
            self._load_defaults(comm_only=True)
            self._boot(t_ns)

    # --- SDO server ---------------------------------------------------------------------

    def handle_sdo(self, data: bytes) -> None:
        if self.nmt_state == o.NmtState.STOPPED or self.silent:
            return
        req = parse_request(data)
        tx = o.SDO_TX_BASE + self.node_id
        if req is None:
            return
        if req.command is SdoCommand.UPLOAD_SEGMENT:
            if not self._segment:
                self.send(tx, abort_frame(0, 0, o.SdoAbort.INVALID_COMMAND))
                return
            frame, self._segment = upload_segment(self._segment, req.toggle)
            self.send(tx, frame)
            return
        info = self.eds.info(req.index, req.sub)
        if info is None:
            code = o.SdoAbort.NO_SUBINDEX if self.eds.has(req.index) else o.SdoAbort.NO_OBJECT
            self.send(tx, abort_frame(req.index, req.sub, code))
            return
        if req.command is SdoCommand.INITIATE_UPLOAD:
            if info.access == "wo":
                self.send(tx, abort_frame(req.index, req.sub, o.SdoAbort.WRITE_ONLY))
                return
            value = self.get(req.index, req.sub)
            raw = self._encode(info.struct_code, value)
            frame, rest = upload_response(req.index, req.sub, raw)
            self._segment = rest
            self.send(tx, frame)
            return
        if req.command is SdoCommand.INITIATE_DOWNLOAD:
            if not info.writable:
                self.send(tx, abort_frame(req.index, req.sub, o.SdoAbort.READ_ONLY))
                return
            fmt = info.struct_code
            if fmt is None or len(req.data) != STRUCT_BITS[fmt] // 8:
                self.send(tx, abort_frame(req.index, req.sub, o.SdoAbort.LENGTH_MISMATCH))
                return
            (value,) = struct.unpack("<" + fmt, req.data)
            problem = self._check_write(req.index, req.sub, int(value))
            if problem:
                self.send(tx, abort_frame(req.index, req.sub, problem))
                return
            self.set_value(req.index, req.sub, value)
            self.send(tx, download_response(req.index, req.sub))
            return
        self.send(tx, abort_frame(req.index, req.sub, o.SdoAbort.INVALID_COMMAND))

    @staticmethod
    def _encode(code: str | None, value: Value) -> bytes:
        if code is None or isinstance(value, str | bytes):
            if isinstance(value, str):
                return value.encode()
            return value if isinstance(value, bytes) else str(value).encode()
        if code in "fd":
            return struct.pack("<" + code, float(value))
        v = int(value)
        bits = STRUCT_BITS[code]
        v &= (1 << bits) - 1
        if code.islower() and v >= 1 << (bits - 1):
            v -= 1 << bits
        return struct.pack("<" + code, v)

    def _check_write(self, index: int, sub: int, value: int) -> int:
        """SDO abort code for an invalid write (PDO mapping, device value), else 0."""
        if index >= COMM_AREA_END:
            return self.check_write(index, sub, value)
        is_map = o.RPDO_MAP_BASE <= index < o.RPDO_MAP_BASE + len(o.RPDO_BASES) or (
            o.TPDO_MAP_BASE <= index < o.TPDO_MAP_BASE + len(o.TPDO_BASES)
        )
        if not is_map:
            return 0
        # CiA 301 PDO mapping procedure: make the PDO invalid (bit 31 of its COB-ID),
        # write 0 to sub-index 0, write the entries, write their number to sub-index 0.
        # A mapping write that changes a value while the PDO is valid, or an entry
        # written while sub-index 0 is not 0, is refused with 0x06090030 (value range of
        # parameter exceeded; lely-core's PDO service answers the same). Writing the
        # value a sub-index already has changes nothing and is accepted.
        if self.get_int(index, sub) == value and (index, sub) in self.values:
            return 0
        comm = index - (o.RPDO_MAP_BASE - o.RPDO_COMM_BASE)
        if (comm, o.PDO_COMM_COB_ID) in self.values and not (
            self.get_int(comm, o.PDO_COMM_COB_ID) & o.PDO_COB_ID_INVALID
        ):
            return o.SdoAbort.VALUE_RANGE
        if sub != o.PDO_MAP_COUNT and self.get_int(index, o.PDO_MAP_COUNT) != 0:
            return o.SdoAbort.VALUE_RANGE
        if sub == o.PDO_MAP_COUNT:
            total = 0
            for k in range(1, value + 1):
                entry = self.get_int(index, k)
                info = self.eds.info(entry >> 16, (entry >> 8) & 0xFF)
                if info is None or not info.pdo_mappable:
                    return o.SdoAbort.CANNOT_MAP
                total += entry & 0xFF
            if total > o.CAN_MAX_DLC * 8:
                return o.SdoAbort.PDO_TOO_LONG
        return 0

    # --- PDOs ---------------------------------------------------------------------------

    def _getter(self, index: int, sub: int) -> Callable[[], Value]:
        live = self.live.get((index, sub))
        if live is not None:
            return live
        values = self.values
        return lambda: values.get((index, sub), 0)

    def _rebuild(self) -> None:
        self._tpdos = []
        self._rpdos = {}
        for n in range(len(o.TPDO_BASES)):
            comm = o.TPDO_COMM_BASE + n
            if (comm, o.PDO_COMM_COB_ID) in self.values:
                cob = self.get_int(comm, o.PDO_COMM_COB_ID)
                if not cob & o.PDO_COB_ID_INVALID:
                    entries = self._mapping(o.TPDO_MAP_BASE + n)
                    codes = "<" + "".join(self._code(i, s) for i, s in entries)
                    codec = struct.Struct(codes)
                    getters = tuple(self._getter(i, s) for i, s in entries)
                    self._tpdos.append(
                        _TxPdo(
                            cob & o.COB_ID_MASK_11BIT,
                            self.get_int(comm, o.PDO_COMM_TRANSMISSION_TYPE),
                            codec,
                            getters,
                            sample=_sampler(codec, getters),
                        )
                    )
            comm = o.RPDO_COMM_BASE + n
            if (comm, o.PDO_COMM_COB_ID) in self.values:
                cob = self.get_int(comm, o.PDO_COMM_COB_ID)
                if not cob & o.PDO_COB_ID_INVALID:
                    entries = self._mapping(o.RPDO_MAP_BASE + n)
                    codes = "<" + "".join(self._code(i, s) for i, s in entries)
                    hooks = self._write_hooks
                    rp = _RxPdo(
                        cob & o.COB_ID_MASK_11BIT,
                        self.get_int(comm, o.PDO_COMM_TRANSMISSION_TYPE),
                        struct.Struct(codes),
                        entries,
                        device_only=all(i >= COMM_AREA_END for i, _ in entries),
                        hooked=tuple(hooks is None or i in hooks for i, _ in entries),
                    )
                    if rp.device_only:
                        rp.store = _storer(self, rp)
                    self._rpdos[rp.cob_id] = rp
        self._sync_tpdos = [
            p for p in self._tpdos if _SYNC_EVERY <= p.transmission_type <= _SYNC_MAX
        ]
        self._sync_rpdos = [p for p in self._rpdos.values() if p.transmission_type <= _SYNC_MAX]
        self._consumers = {}
        for sub in range(1, 128):
            if (o.CONSUMER_HEARTBEAT_TIME, sub) not in self.values:
                break
            v = self.get_int(o.CONSUMER_HEARTBEAT_TIME, sub)
            nid = (v >> o.CONSUMER_HEARTBEAT_NODE_SHIFT) & o.NODE_ID_MASK
            ms = v & o.CONSUMER_HEARTBEAT_TIME_MASK
            if nid and ms:
                self._consumers[nid] = _Consumer(nid, ms * NS_PER_MS)
        self._pdo_dirty = False
        self.tick_due_ns = 0

    def _mapping(self, index: int) -> tuple[tuple[int, int], ...]:
        count = self.get_int(index, o.PDO_MAP_COUNT)
        out = []
        for k in range(1, count + 1):
            entry = self.get_int(index, k)
            out.append((entry >> 16, (entry >> 8) & 0xFF))
        return tuple(out)

    def _code(self, index: int, sub: int) -> str:
        info = self.eds.info(index, sub)
        code = info.struct_code if info is not None else None
        return code or "B"

    @property
    def sync_cob_id(self) -> int:
        return self.get_int(o.COB_ID_SYNC) & o.COB_ID_MASK_11BIT

    def rpdo_cob_ids(self) -> list[int]:
        if self._pdo_dirty:
            self._rebuild()
        return list(self._rpdos)

    def consumed_nodes(self) -> list[int]:
        if self._pdo_dirty:
            self._rebuild()
        return list(self._consumers)

    def handle_rpdo(self, cob_id: int, data: bytes, t_ns: int = 0) -> None:
        """An RPDO frame (``t_ns`` is unused: RPDOs act at SYNC or at once)."""
        if self.nmt_state != _OPERATIONAL:
            return
        if self._pdo_dirty:
            self._rebuild()
        pdo = self._rpdos.get(cob_id)
        if pdo is None:
            return
        if len(data) < pdo.codec.size:
            self.emcy(o.EMCY_PDO_LENGTH, o.ERROR_REGISTER_COMMUNICATION)
            return
        size = pdo.codec.size
        # Bytes of exactly the mapped length (the usual case) are kept as they are.
        if type(data) is not bytes or len(data) != size:
            data = bytes(data[:size])
        if pdo.transmission_type <= _SYNC_MAX:
            pdo.pending = data
        else:
            self._apply(pdo, data)

    def _apply(self, pdo: _RxPdo, data: bytes) -> None:
        if pdo.store is not None:
            # set_value without the communication-area checks (none of these is there),
            # and on_write only for the objects the device reacts to.
            pdo.store(data)
            return
        for (index, sub), value in zip(pdo.entries, pdo.codec.unpack(data), strict=True):
            self.set_value(index, sub, value)

    def handle_sync(self, t_ns: int) -> None:
        """SYNC: sample and send the synchronous TPDOs, apply the synchronous RPDOs."""
        self.sync_frame(b"", t_ns)

    def sync_frame(self, data: bytes, t_ns: int) -> None:
        """:meth:`handle_sync` with the signature of a frame handler ``(data, t_ns)``."""
        if self.nmt_state != _OPERATIONAL or not self.powered:
            return
        if self._pdo_dirty:
            self._rebuild()
        self._sync_count += 1
        for pdo in self._sync_tpdos:
            tt = pdo.transmission_type
            if tt != _SYNC_EVERY:
                pdo.count += 1
                if pdo.count < tt:
                    continue
                pdo.count = 0
            data = pdo.sample()
            if self.drop_tpdos > 0 or self.delay_tpdo_cycles > 0:
                self._send_tpdo(pdo.cob_id, data)
            elif not self.silent:
                self._send_frame(pdo.cob_id, data)
        if self._delayed:
            while self._delayed and self._delayed[0][0] <= self._sync_count:
                _, cob, data = self._delayed.popleft()
                self.send(cob, data)
        for rp in self._sync_rpdos:
            if rp.pending is not None:
                data, rp.pending = rp.pending, None
                if rp.store is not None:
                    rp.store(data)  # _apply() inlined (the device-only case)
                else:
                    self._apply(rp, data)
        if self._reacts_to_sync:
            self.on_sync(t_ns)

    def _send_tpdo(self, cob: int, data: bytes) -> None:
        if self.drop_tpdos > 0:
            self.drop_tpdos -= 1
            return
        if self.delay_tpdo_cycles > 0:
            self._delayed.append((self._sync_count + self.delay_tpdo_cycles, cob, data))
            return
        self.send(cob, data)

    # --- heartbeat ----------------------------------------------------------------------

    def handle_heartbeat(self, node_id: int, data: bytes, t_ns: int) -> None:
        c = self._consumers.get(node_id)
        if c is None or not data:
            return
        c.last_ns = t_ns
        c.armed = True
        self.tick_due_ns = 0

    def tick(self, t_ns: int) -> None:
        """Timers at ``t_ns``: heartbeat production and consumer supervision."""
        self._tick(t_ns)
        self.tick_due_ns = 0 if self.tick_every_step else self._next_tick_ns()

    def _tick(self, t_ns: int) -> None:
        if not self.powered:
            return
        period = self._hb_period_ns
        if period > 0:
            if t_ns >= self._next_hb_ns:
                self.send(o.HEARTBEAT_BASE + self.node_id, bytes([self.nmt_state]))
                self._next_hb_ns += period
                if self._next_hb_ns <= t_ns:
                    self._next_hb_ns = t_ns + period
        else:
            self._next_hb_ns = t_ns
        if not self._consumers:
            return
        if self._pdo_dirty:
            self._rebuild()
        for c in self._consumers.values():
            if c.armed and t_ns - c.last_ns > c.time_ns:
                c.armed = False
                self.emcy(
                    o.EMCY_HEARTBEAT_ERROR, o.ERROR_REGISTER_COMMUNICATION, bytes([c.node_id])
                )
                self.on_heartbeat_lost(c.node_id, t_ns)

    def _next_tick_ns(self) -> int:
        """The first time :meth:`tick` would act again, as things stand (0: any time)."""
        if not self.powered or self._hb_period_ns <= 0 or self._pdo_dirty:
            return 0
        due = self._next_hb_ns
        for c in self._consumers.values():
            # A consumer times out at the first t with t - last_ns > time_ns.
            if c.armed and c.last_ns + c.time_ns + 1 < due:
                due = c.last_ns + c.time_ns + 1
        return due
