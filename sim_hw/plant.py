"""The simulated plant: every field device of the cell on its bus, with the physics of
the belt, the objects on it and the gantry axes.

A cell of several buses has one plant on all of them: each node sends on its own bus
and hears only the frames of its bus (a SYNC on one bus steps only that bus's nodes).

:class:`SimPlant` runs two ways:

* lockstep, in the controller's process and thread: ``plant.step(now_ns)`` takes the
  frames queued on its bus endpoint, processes each at its timestamp (advancing the
  physics to it first) and advances to ``now_ns``. Deterministic: no threads, no
  wall clock, seeded objects.
* real time (``python -m sim_hw``): :mod:`sim_hw.runner` feeds frames with
  :meth:`SimPlant.handle_frame` as they arrive and calls :meth:`SimPlant.advance_to`.

Frames (machine frame M, mm): X along the belt downstream, origin under the light
barrier. Belt travel ``s`` (mm) is the true distance the belt moved since start. Object
i's belt frame B is M shifted by ``s - D_i`` along X, where ``D_i`` is the travel at
which its leading edge (at beam height) reaches the barrier.

Fault injection (method calls here; through the control socket in real time) drives
every fault of the faults issue: :meth:`trip_drive_fault`, :meth:`silence_node`,
:meth:`drop_tpdos`, :meth:`delay_tpdos`, :meth:`freeze_encoder`, :meth:`jump_encoder`,
:meth:`stick_light_barrier`, :meth:`chatter_light_barrier`, :meth:`open_estop`,
:meth:`open_guard`, :meth:`send_error_frames`, :meth:`power_cycle_node`.
"""

from __future__ import annotations

import bisect
import contextlib
import functools
from collections.abc import Callable, Collection, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

import can
import numpy as np

from drivers.canopen import objects as o
from drivers.canopen.cia402 import DriveState
from drivers.canopen.eds import Eds
from drivers.config import NodeRole
from drivers.lockstep import LockstepBus
from drivers.units import NS_PER_S, NS_PER_US, counts_to_mm, mm_to_counts
from sim_hw.devices import AxisDrive, BeltDrive, DriveDynamics, Encoder, IoModule
from sim_hw.machine import PlantSettings
from sim_hw.node import SimNode
from sim_hw.objects import TuberSpec

MAX_STEP_NS: Final = 2_000_000
"""Longest physics step (ns)."""
DRIVE_MARGIN: Final = 1.25
"""The drives can do this much more than the planner's limits."""
BANDWIDTH_HZ: Final = 40.0


@dataclass(frozen=True)
class ExposureEvent:
    """One camera exposure (rising edge of the camera trigger output).

    Attributes:
        index: 0, 1, ... in order.
        t_ns: exposure start (trigger applied at SYNC + camera trigger delay), plant time.
        laser: laser projector output at that instant.
        led: the camera modules' LED output at that instant.
        raking: the raking LED output at that instant.
        belt_travel_mm: true belt travel at the exposure.
        encoder_count: the 32-bit encoder count at the exposure.
    """

    index: int
    t_ns: int
    laser: bool
    led: bool
    raking: bool
    belt_travel_mm: float
    encoder_count: int


@dataclass(frozen=True)
class PlacedObject:
    """An object on the belt: its spec and where its belt frame B is.

    ``d_mm``: belt travel at which the leading edge at beam height reaches the barrier
    (B coincides with M then). ``beam_length_mm``: length of its slice at beam height.
    """

    spec: TuberSpec
    d_mm: float
    beam_length_mm: float
    centre_b: tuple[float, float, float]

    def __reduce__(self) -> tuple[Any, tuple[Any, ...]]:
        # Pickled by its constructor: a compiled frozen dataclass cannot take its
        # fields back one by one (sim_hw's exposure-file process gets these).
        return (PlacedObject, (self.spec, self.d_mm, self.beam_length_mm, self.centre_b))


def place_objects(objects: Sequence[TuberSpec], beam_height_mm: float) -> list[PlacedObject]:
    """Put objects on the belt in order, each ``gap_before_mm`` behind the previous one
    (the first: its leading edge ``gap_before_mm`` upstream of the barrier at start)."""
    placed: list[PlacedObject] = []
    prev_trail_rel = 0.0  # trailing edge of the previous object, relative to its D
    prev_d = 0.0
    for i, spec in enumerate(objects):
        centre = spec.centre_b(beam_height_mm)
        lo, hi = spec.extent_body_in_b()
        lead_rel = float(centre[0] + hi[0])  # leading edge x in B (>= 0)
        trail_rel = float(centre[0] + lo[0])
        d = (
            spec.gap_before_mm + lead_rel
            if i == 0
            else prev_d - prev_trail_rel + spec.gap_before_mm + lead_rel
        )
        z_rel = beam_height_mm - float(centre[2])
        length = spec.length_at_height(z_rel)
        placed.append(
            PlacedObject(spec, d, length, (float(centre[0]), float(centre[1]), float(centre[2])))
        )
        prev_d, prev_trail_rel = d, trail_rel
    return placed


class SimPlant:
    """Every device of ``cell`` on ``bus``.

    Args:
        cell: the machine.
        bus: the plant's bus endpoint (a lockstep endpoint, or python-can bus in the
            separate process), or one per bus of the cell in the order of its
            ``all_buses``.
        objects: tubers in belt order (from :func:`sim_hw.objects.generate_objects`).
        axis_eds: per node name, an EDS to load instead of the cell's (e.g. the
            third-party drive description).
        encoder_initial_count: encoder count at belt travel 0 (to test the wrap).
        start_ns: plant time at construction.
        boot_delay_ns: devices power on (send boot-up) this long after start.
        omit_nodes: node names of the cell the plant does not play (another device,
            e.g. a third-party drive, answers for them on the bus). The physics that
            depends on an omitted node stands still (an omitted belt drive: no belt
            travel; an omitted axis: no position of it in :meth:`status`).

    Raises:
        ValueError: ``omit_nodes`` names a node the cell does not have.
    """

    def __init__(
        self,
        cell: PlantSettings,
        bus: can.BusABC | Sequence[can.BusABC],
        *,
        objects: Sequence[TuberSpec] = (),
        axis_eds: dict[str, Path] | None = None,
        encoder_initial_count: int = 0,
        start_ns: int = 0,
        boot_delay_ns: int = 0,
        omit_nodes: Collection[str] = (),
    ) -> None:
        unknown = sorted(set(omit_nodes) - {n.name for n in cell.nodes})
        if unknown:
            raise ValueError(
                f"cannot omit {', '.join(unknown)}: not a node of the cell"
                f" (nodes: {', '.join(n.name for n in cell.nodes)})"
            )
        self.omitted = frozenset(omit_nodes)
        """Node names the plant does not play."""
        self.cell = cell
        buses = [bus] if isinstance(bus, can.BusABC) else list(bus)
        if len(buses) != len(cell.all_buses):
            raise ValueError(
                f"the cell has {len(cell.all_buses)} buses, the plant was given {len(buses)}"
            )
        self.buses = buses
        """Every bus, in the order of the cell's ``all_buses``."""
        self.bus = buses[0]
        self.t_ns = start_ns
        self._boot_at_ns = start_ns + boot_delay_ns
        self._booted = False
        self._lockstep = all(isinstance(b, LockstepBus) for b in buses)
        bus_names = [b.name for b in cell.all_buses]
        self.node_bus: dict[str, int] = {
            n.name: bus_names.index(n.bus) if n.bus in bus_names and n.bus else 0
            for n in cell.nodes
        }
        """Node name -> the position of its bus in :attr:`buses`."""
        senders = [self._sender(k) for k in range(len(buses))]
        self.frames_tx = 0
        self.frames_rx = 0
        self.frames_rx_bus = [0] * len(buses)
        """Frames received on each bus."""
        self.nodes: dict[str, SimNode] = {}
        self.axes: dict[str, AxisDrive] = {}
        self.travel_mm = 0.0
        self.encoder_initial_count = encoder_initial_count
        overrides = axis_eds or {}
        axis_of_node = {a.node: (name, a) for name, a in cell.axes.items()}
        self.belt_drive: BeltDrive | None = None
        self.encoder: Encoder | None = None
        self.io: IoModule | None = None
        for n in cell.nodes:
            if n.name in self.omitted:
                continue
            eds = Eds(overrides.get(n.name, cell.resolve(n.eds)), n.node_id)
            send = senders[self.node_bus[n.name]]
            node: SimNode
            if n.role is NodeRole.AXIS:
                axis_name, acfg = axis_of_node[n.name]
                cpm = acfg.counts_per_mm
                dyn = DriveDynamics(
                    BANDWIDTH_HZ,
                    acfg.max_velocity_mm_s * cpm * DRIVE_MARGIN,
                    acfg.max_acceleration_mm_s2 * cpm * DRIVE_MARGIN,
                )
                drive = AxisDrive(n.name, n.node_id, eds, send, dyn, acfg.park_mm * cpm)
                self.axes[axis_name] = drive
                node = drive
            elif n.role is NodeRole.BELT_DRIVE:
                self.belt_drive = BeltDrive(n.name, n.node_id, eds, send)
                node = self.belt_drive
            elif n.role is NodeRole.ENCODER:
                self.encoder = Encoder(n.name, n.node_id, eds, send, self._true_count)
                node = self.encoder
            else:
                self.io = IoModule(n.name, n.node_id, eds, send, self._inputs, self._on_outputs)
                node = self.io
            self.nodes[n.name] = node
        self._node_list = list(self.nodes.values())
        self._axis_list = list(self.axes.values())
        self.stations = tuple(cell.tool_stations)
        """The tool stations, upstream first."""
        self._station_axes = [
            tuple(
                (self.axes[n], cell.axes[n].counts_per_mm, cell.axes[n].offset_mm)
                for n in (st.axes.x, st.axes.y, st.axes.z)
                if n in self.axes
            )
            for st in self.stations
        ]
        """Per station: (drive, counts per mm, offset mm) of its axes x, y, z."""
        self._tool_axes = self._station_axes[0]
        self._head_bits = [(st.water_jet, st.spindle) for st in self.stations]
        self.heads_on_ns = [0 for _ in self.stations]
        """Per station: how long its water jet or spindle was on (ns, finished spells)."""
        self._heads_since = [-1 for _ in self.stations]
        if self._lockstep:
            fast = [b.sender() for b in buses if isinstance(b, LockstepBus)]
            for name, node in self.nodes.items():
                node._send_frame = fast[self.node_bus[name]]
        self._routes: dict[int, list[Callable[[bytes, int], None]]] = {}
        """The handlers of each COB-ID on the first bus."""
        self._bus_routes: list[dict[int, list[Callable[[bytes, int], None]]]] = [{} for _ in buses]
        """The same per bus."""
        self._routes_dirty = True
        for node in self._node_list:
            node.on_routes_changed = self._mark_routes
        # Objects and I/O.
        self.placed = place_objects(objects, cell.layout.light_barrier_height_mm)
        self._d_sorted = [p.d_mm for p in self.placed]
        self.estop_ok = True
        self.guard_closed = True
        self.wired_inputs = 0
        """Other input bits set by hand (push buttons, a downstream-blocked signal)."""
        self.barrier_stuck: bool | None = None
        self.barrier_chatter_ns = 0
        self.outputs = 0
        self._jet_bit = self.stations[0].water_jet
        self._spindle_bit = self.stations[0].spindle
        self.exposures: list[ExposureEvent] = []
        self.on_exposure: list[Callable[[ExposureEvent], None]] = []
        self.on_outputs_changed: list[Callable[[int, int], None]] = []
        """Callbacks ``(t_ns, output_byte)`` on every change of the outputs."""
        self.jet_on_ns = 0
        """Total time the water jet was on (ns)."""
        self._diverter_x = cell.layout.diverter_x_mm
        self._diverter_bit = cell.io.outputs.diverter
        self._next_at_diverter = 0
        self.diverted: list[int] = []
        """Indices of the objects the diverter pushed off (its gate was open as the
        object's centre passed it): the truth for sorting."""
        self._jet_since: int | None = None

    # --- bus ------------------------------------------------------------------------------

    def _sender(self, k: int) -> Callable[[int, bytes], None]:
        """What the nodes of bus ``k`` send with (``send(cob_id, data)``)."""
        bus = self.buses[k]

        def send(cob_id: int, data: bytes) -> None:
            self.frames_tx += 1
            if isinstance(bus, LockstepBus):
                bus.send_data(cob_id, data)
                return
            with contextlib.suppress(can.CanError, OSError):
                bus.send(can.Message(arbitration_id=cob_id, data=data, is_extended_id=False))

        return send

    def _send(self, cob_id: int, data: bytes) -> None:
        """Send on the first bus."""
        self._sender(0)(cob_id, data)

    def _mark_routes(self) -> None:
        self._routes_dirty = True

    def _rebuild_routes(self) -> None:
        per_bus: list[dict[int, list[Callable[[bytes, int], None]]]] = [{} for _ in self.buses]
        node_bus = self.node_bus
        for name, node in self.nodes.items():
            routes = per_bus[node_bus[name]]

            def add(
                cob: int,
                fn: Callable[[bytes, int], None],
                routes: dict[int, list[Callable[[bytes, int], None]]] = routes,
            ) -> None:
                routes.setdefault(cob, []).append(fn)

            add(o.NMT_COB_ID, node.handle_nmt)
            add(node.sync_cob_id, self._sync_handler(node))
            add(o.SDO_RX_BASE + node.node_id, self._sdo_handler(node))
            for cob in node.rpdo_cob_ids():
                add(cob, self._rpdo_handler(node, cob))
            for nid in node.consumed_nodes():
                add(o.HEARTBEAT_BASE + nid, self._hb_handler(node, nid))
        self._bus_routes = per_bus
        self._routes = per_bus[0]
        self._routes_dirty = False

    @staticmethod
    def _sync_handler(node: SimNode) -> Callable[[bytes, int], None]:
        return node.sync_frame

    @staticmethod
    def _sdo_handler(node: SimNode) -> Callable[[bytes, int], None]:
        return lambda data, t: node.handle_sdo(data)

    @staticmethod
    def _rpdo_handler(node: SimNode, cob: int) -> Callable[[bytes, int], None]:
        return functools.partial(node.handle_rpdo, cob)

    @staticmethod
    def _hb_handler(node: SimNode, nid: int) -> Callable[[bytes, int], None]:
        return lambda data, t: node.handle_heartbeat(nid, data, t)

    def handle_frame(self, msg: can.Message, t_ns: int, bus: int = 0) -> None:
        """Process one received frame of bus ``bus`` at plant time ``t_ns`` (>= the
        plant's time)."""
        if msg.is_error_frame or msg.is_remote_frame:
            self.frames_rx += 1
            return
        self.handle_data(
            msg.arbitration_id,
            msg.data if type(msg.data) is bytes else bytes(msg.data),
            t_ns,
            bus,
        )

    def handle_data(self, cob_id: int, data: bytes, t_ns: int, bus: int = 0) -> None:
        """Process one received classical data frame of bus ``bus`` at plant time ``t_ns``."""
        self.frames_rx += 1
        self.frames_rx_bus[bus] += 1
        if self._routes_dirty:
            self._rebuild_routes()
        handlers = self._bus_routes[bus].get(cob_id)
        if handlers is None:
            return
        for h in handlers:
            h(data, t_ns)

    def step(self, now_ns: int) -> None:
        """Lockstep: process the frames received so far at their times, advance to
        ``now_ns``. With several buses, bus after bus up to each frame's time: the
        frames of all buses are taken in the order of their times."""
        if len(self.buses) == 1:
            self._step_bus(0, now_ns)
        elif self._lockstep:
            self._step_merged(now_ns)
        else:
            for k in range(len(self.buses)):
                self._step_bus(k, now_ns)
        self.advance_to(now_ns)

    def _step_merged(self, now_ns: int) -> None:
        """The lockstep queues of several buses, oldest frame first (ties: the first
        bus first)."""
        queues = [b.queue for b in self.buses if isinstance(b, LockstepBus)]
        while True:
            k = -1
            t_min = 0
            for j, q in enumerate(queues):
                if q and (k < 0 or q[0][0] < t_min):
                    k, t_min = j, q[0][0]
            if k < 0:
                return
            t, cob, data, _, full = queues[k].popleft()
            if t < self.t_ns:
                t = self.t_ns
            if t > now_ns:
                t = now_ns
            if t > self.t_ns:
                self.advance_to(t)
            if full is None:
                self.handle_data(cob, data, t, k)
            else:
                self.handle_frame(full, t, k)

    def _step_bus(self, k: int, now_ns: int) -> None:
        bus = self.buses[k]
        if isinstance(bus, LockstepBus):
            queue = bus.queue
            while queue:
                t, cob, data, _, full = queue.popleft()
                if t < self.t_ns:
                    t = self.t_ns
                if t > now_ns:
                    t = now_ns
                if t > self.t_ns:
                    self.advance_to(t)
                if full is None:
                    # handle_data() inlined.
                    self.frames_rx += 1
                    self.frames_rx_bus[k] += 1
                    if self._routes_dirty:
                        self._rebuild_routes()
                    handlers = self._bus_routes[k].get(cob)
                    if handlers is not None:
                        for h in handlers:
                            h(data, t)
                else:
                    self.handle_frame(full, t, k)
        else:
            while True:
                received = bus.recv(0.0)
                if received is None:
                    break
                self.advance_to(now_ns)
                self.handle_frame(received, now_ns, k)

    def advance_to(self, t_ns: int) -> None:
        """Physics and timers up to ``t_ns`` (steps of at most 2 ms)."""
        if not self._booted and t_ns >= self._boot_at_ns:
            self._booted = True
            for node in self._node_list:
                node.power_on(max(self.t_ns, self._boot_at_ns))
        if t_ns <= self.t_ns:
            return
        axes = self._axis_list
        bd = self.belt_drive
        belt_cpm = self.cell.belt.drive_counts_per_mm
        while self.t_ns < t_ns:
            t_next = self.t_ns + MAX_STEP_NS
            if t_next > t_ns:
                t_next = t_ns
            dt = (t_next - self.t_ns) / NS_PER_S
            self.t_ns = t_next
            for axis in axes:
                axis.advance(t_next, dt)
            if bd is not None:
                v0 = bd.velocity
                bd.advance(t_next, dt)
                self.travel_mm += 0.5 * (v0 + bd.velocity) * dt / belt_cpm
        if self._booted:
            t = self.t_ns
            for node in self._node_list:
                if t >= node.tick_due_ns:  # else the node's tick() would do nothing
                    node.tick(t)
        if self._diverter_x is not None:
            self._at_diverter(self._diverter_x)

    def _at_diverter(self, x_mm: float) -> None:
        """Objects whose centre reached the diverter: pushed off if its gate is open."""
        placed = self.placed
        k = self._next_at_diverter
        while k < len(placed) and self.object_centre_m(k)[0] >= x_mm:
            bit = self._diverter_bit
            if bit is not None and self.outputs >> bit & 1:
                self.diverted.append(k)
            k += 1
        self._next_at_diverter = k

    # --- physics accessors --------------------------------------------------------------------

    @property
    def beam_height_mm(self) -> float:
        """Height of the light barrier's beam above the belt (mm)."""
        return self.cell.layout.light_barrier_height_mm

    @property
    def belt_travel_mm(self) -> float:
        """True belt travel since start (mm)."""
        return self.travel_mm

    @property
    def belt_velocity_mm_s(self) -> float:
        """True belt velocity (mm/s)."""
        bd = self.belt_drive
        return (
            counts_to_mm(bd.velocity, self.cell.belt.drive_counts_per_mm) if bd is not None else 0.0
        )

    def _true_count(self) -> int:
        return self.encoder_initial_count + mm_to_counts(
            self.travel_mm, self.cell.belt.encoder_counts_per_mm
        )

    @property
    def encoder_count(self) -> int:
        """The 32-bit count the encoder would send now."""
        return self.encoder.raw_count() if self.encoder is not None else 0

    def axis_position_mm(self, axis: str) -> float:
        """Actual position of an axis (axis coordinates, mm)."""
        return counts_to_mm(self.axes[axis].position, self.cell.axes[axis].counts_per_mm)

    def axis_state(self, axis: str) -> DriveState:
        return self.axes[axis].sm.state

    def tool_position_m(self) -> tuple[float, float, float]:
        """Actual tool position in the machine frame M (axis + offset, mm)."""
        (dx, cx, ox), (dy, cy, oy), (dz, cz, oz) = self._tool_axes
        return (dx.position / cx + ox, dy.position / cy + oy, dz.position / cz + oz)

    def station_tool_m(self, k: int) -> tuple[float, float, float]:
        """Actual tool position of station ``k`` in M (axis + offset, mm)."""
        (dx, cx, ox), (dy, cy, oy), (dz, cz, oz) = self._station_axes[k]
        return (dx.position / cx + ox, dy.position / cy + oy, dz.position / cz + oz)

    def station_heads(self, k: int) -> tuple[bool, bool]:
        """(water jet on, spindle on) of station ``k``."""
        jet, spindle = self._head_bits[k]
        v = self.outputs
        return (bool(v >> jet & 1), bool(v >> spindle & 1))

    def object_shift_mm(self, index: int) -> float:
        """X shift from object ``index``'s belt frame B to M now (p_M = p_B + shift X)."""
        return self.travel_mm - self.placed[index].d_mm

    def object_centre_m(self, index: int) -> tuple[float, float, float]:
        """True centre of object ``index`` in M now (mm)."""
        p = self.placed[index]
        return (p.centre_b[0] + self.object_shift_mm(index), p.centre_b[1], p.centre_b[2])

    def objects_in_range(self, x_min_mm: float, x_max_mm: float) -> list[int]:
        """Indices of objects whose B origin is within [x_min, x_max] of M now."""
        s = self.travel_mm
        lo = bisect.bisect_left(self._d_sorted, s - x_max_mm)
        hi = bisect.bisect_right(self._d_sorted, s - x_min_mm)
        return list(range(lo, hi))

    def points_inside_objects_m(self, points_m: np.ndarray) -> np.ndarray:
        """True where machine-frame points (N, 3, mm) are inside any object now."""
        pts = np.asarray(points_m, dtype=np.float64).reshape(-1, 3)
        inside = np.zeros(len(pts), dtype=bool)
        beam = self.cell.layout.light_barrier_height_mm
        for i in self.objects_in_range(
            float(pts[:, 0].min()) - 200.0, float(pts[:, 0].max()) + 200.0
        ):
            b = pts.copy()
            b[:, 0] -= self.object_shift_mm(i)
            inside |= self.placed[i].spec.inside_b(b, beam)
        return inside

    @property
    def light_barrier_blocked(self) -> bool:
        """True beam state (before stick/chatter injection)."""
        s = self.travel_mm
        k = bisect.bisect_right(self._d_sorted, s) - 1
        if k < 0:
            return False
        p = self.placed[k]
        return s <= p.d_mm + p.beam_length_mm

    def _barrier_reported(self) -> bool:
        if self.barrier_stuck is not None:
            return self.barrier_stuck
        blocked = self.light_barrier_blocked
        if self.barrier_chatter_ns > 0:
            return ((self.t_ns // self.barrier_chatter_ns) % 2 == 0) != blocked
        return blocked

    def _inputs(self) -> int:
        ins = self.cell.io.inputs
        if self.barrier_stuck is None and self.barrier_chatter_ns <= 0:
            # _barrier_reported() without injected faults: the true beam state, inlined.
            s = self.travel_mm
            k = bisect.bisect_right(self._d_sorted, s) - 1
            if k < 0:
                reported = False
            else:
                p = self.placed[k]
                reported = s <= p.d_mm + p.beam_length_mm
        else:
            reported = self._barrier_reported()
        beam = reported == ins.light_barrier_active_high
        return (
            (int(beam) << ins.light_barrier)
            | (int(self.estop_ok) << ins.estop_ok)
            | (int(self.guard_closed) << ins.guard_closed)
            | self.wired_inputs
        )

    def _bit(self, value: int, bit: int) -> bool:
        return bool(value >> bit & 1)

    def _on_outputs(self, value: int) -> None:
        outs = self.cell.io.outputs
        before = self.outputs
        self.outputs = value
        t = self.t_ns
        for k, (jb, sb) in enumerate(self._head_bits):
            on = self._bit(value, jb) or self._bit(value, sb)
            since = self._heads_since[k]
            if on and since < 0:
                self._heads_since[k] = t
            elif not on and since >= 0:
                self.heads_on_ns[k] += t - since
                self._heads_since[k] = -1
        jet = any(self._bit(value, b) for b, _ in self._head_bits)
        if jet and self._jet_since is None:
            self._jet_since = t
        elif not jet and self._jet_since is not None:
            self.jet_on_ns += t - self._jet_since
            self._jet_since = None
        for cb in self.on_outputs_changed:
            cb(t, value)
        if self._bit(value, outs.camera_trigger) and not self._bit(before, outs.camera_trigger):
            delay_ns = self.cell.cameras.trigger_delay_us * NS_PER_US
            travel = self.travel_mm + self.belt_velocity_mm_s * delay_ns / NS_PER_S
            count = self.encoder_initial_count + mm_to_counts(
                travel, self.cell.belt.encoder_counts_per_mm
            )
            if self.encoder is not None:
                if self.encoder.frozen_at is not None:
                    count = self.encoder.frozen_at
                else:
                    count = (count + self.encoder.offset) % o.ENCODER_COUNT_MODULUS
            ev = ExposureEvent(
                len(self.exposures),
                t + delay_ns,
                self._bit(value, outs.laser),
                self._bit(value, outs.led),
                self._bit(value, outs.raking_led),
                travel,
                count,
            )
            self.exposures.append(ev)
            for on_exposure in self.on_exposure:
                on_exposure(ev)

    @property
    def laser(self) -> bool:
        return self._bit(self.outputs, self.cell.io.outputs.laser)

    @property
    def led(self) -> bool:
        """The camera modules' LEDs."""
        return self._bit(self.outputs, self.cell.io.outputs.led)

    @property
    def raking_led(self) -> bool:
        """The raking LED bar upstream of the camera modules."""
        return self._bit(self.outputs, self.cell.io.outputs.raking_led)

    @property
    def water_jet(self) -> bool:
        return bool(self.outputs >> self._jet_bit & 1)

    @property
    def spindle(self) -> bool:
        return bool(self.outputs >> self._spindle_bit & 1)

    @property
    def camera_trigger(self) -> bool:
        return self._bit(self.outputs, self.cell.io.outputs.camera_trigger)

    # --- fault injection ----------------------------------------------------------------------

    def _drive(self, node: str) -> AxisDrive | BeltDrive:
        n = self.nodes[node]
        if not isinstance(n, AxisDrive | BeltDrive):
            raise ValueError(f"{node} is not a drive")
        return n

    def trip_drive_fault(
        self, node: str, code: int = o.EMCY_OVERCURRENT_OUTPUT, persistent: bool = False
    ) -> None:
        """Drive fault with an EMCY ``code``; ``persistent`` blocks the reset until
        :meth:`clear_drive_fault`."""
        self._drive(node).trip(code, persistent)

    def clear_drive_fault(self, node: str) -> None:
        """Remove a persistent fault cause (the master may then reset the fault)."""
        self._drive(node).clear_fault_cause()

    def silence_node(self, node: str, silent: bool = True) -> None:
        """Stop (or resume) everything a node sends: heartbeat, TPDOs, SDO, EMCY."""
        self.nodes[node].silent = silent

    def drop_tpdos(self, node: str, count: int) -> None:
        """Drop the node's next ``count`` synchronous TPDOs."""
        self.nodes[node].drop_tpdos = count

    def delay_tpdos(self, node: str, cycles: int) -> None:
        """Send the node's TPDOs ``cycles`` SYNCs late (0: on time again)."""
        self.nodes[node].delay_tpdo_cycles = cycles

    def freeze_encoder(self, frozen: bool = True) -> None:
        """Hold the encoder count where it is (or release it)."""
        if self.encoder is not None:
            self.encoder.frozen_at = self.encoder.raw_count() if frozen else None

    def jump_encoder(self, counts: int) -> None:
        """Add ``counts`` to the encoder's reported count from now on."""
        if self.encoder is not None:
            self.encoder.offset += counts

    def stick_light_barrier(self, state: bool | None) -> None:
        """Report the beam as always blocked (True) / clear (False); None: real."""
        self.barrier_stuck = state

    def chatter_light_barrier(self, half_period_ms: float) -> None:
        """Toggle the reported beam every ``half_period_ms`` (0: off)."""
        self.barrier_chatter_ns = int(half_period_ms * 1_000_000)

    def open_estop(self, opened: bool = True) -> None:
        """Open (or close) the e-stop chain input."""
        self.estop_ok = not opened

    def open_guard(self, opened: bool = True) -> None:
        """Open (or close) the guard door input."""
        self.guard_closed = not opened

    def set_input(self, bit: int, on: bool) -> None:
        """Set (or clear) input bit ``bit`` of the I/O module (0..7): a push button or
        a signal from the line that the cell file wires there."""
        if not 0 <= bit <= 7:
            raise ValueError(f"input bit {bit} is not 0..7")
        if on:
            self.wired_inputs |= 1 << bit
        else:
            self.wired_inputs &= ~(1 << bit)

    def send_error_frames(self, count: int = 1, bus: int = 0) -> None:
        """Put ``count`` error frames on bus ``bus`` (its position in :attr:`buses`) now."""
        target = self.buses[bus]
        for _ in range(count):
            self.frames_tx += 1
            with contextlib.suppress(can.CanError, OSError):
                target.send(can.Message(is_error_frame=True, arbitration_id=0, data=b""))

    def power_cycle_node(self, node: str) -> None:
        """Reset a node as if it lost power: defaults, boot-up, PRE-OPERATIONAL."""
        n = self.nodes[node]
        n.handle_nmt(bytes([o.NmtCommand.RESET_NODE, n.node_id]), self.t_ns)

    def status(self) -> dict[str, object]:
        """A summary for the control channel and tests."""
        return {
            "t_ns": self.t_ns,
            "belt_travel_mm": round(self.travel_mm, 3),
            "belt_velocity_mm_s": round(self.belt_velocity_mm_s, 3),
            "encoder_count": self.encoder_count,
            "axes": {
                name: {
                    "state": d.sm.state.value,
                    "position_mm": round(self.axis_position_mm(name), 4),
                    "velocity_mm_s": round(d.velocity / self.cell.axes[name].counts_per_mm, 3),
                    "nmt": int(d.nmt_state),
                }
                for name, d in self.axes.items()
            },
            "belt_drive": self.belt_drive.sm.state.value if self.belt_drive else None,
            "outputs": self.outputs,
            "stations": [
                {"name": st.name, "heads_on_s": round(self.heads_on_ns[k] / 1e9, 3)}
                for k, st in enumerate(self.stations)
            ],
            "exposures": len(self.exposures),
            "frames_tx": self.frames_tx,
            "frames_rx": self.frames_rx,
            "frames_rx_per_bus": list(self.frames_rx_bus),
        }
