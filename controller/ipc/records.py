"""Fixed-layout record codecs for what crosses between the scan and the others.

No pickle: every record is a ``struct`` layout (little-endian, standard sizes, no
padding) starting with a one-byte tag and a byte of flags. Each codec has a fixed
``size``, a ``pack_into(buf, offset, record) -> int`` that packs straight into a
ring slot or a latest-value block, and an ``unpack(buf) -> record``.
:func:`decode` dispatches on the tag.

=================  ====  =====================  =======================================
record             tag   direction              carried by
=================  ====  =====================  =======================================
StatusRecord       1     scan -> operations     latest-value block (every N scans)
CommandRecord      2     operations -> scan     command ring
CommandReply       3     scan -> operations     event ring (beside the events)
EventRecord        4     scan -> operations     event ring
CaptureRequest     5     scan -> vision/camera  capture ring
InspectionRecord   6     vision -> scan         inspection ring (+ surface arena)
recipe record      7     operations -> scan     recipe ring (:mod:`controller.ipc.recipe`)
=================  ====  =====================  =======================================

Text fields have fixed byte sizes (UTF-8). Longer text is cut at a character
boundary, ends with "…", and sets the record's truncation flag; the decoders
return ``text_truncated`` (or the like) so a reader can tell. Names that are
references (recipe names in commands) are never cut: encoding raises instead.

Code tables (``EVENT_KINDS``, ``EVENT_KEYS``, ``STATUS_COUNTERS``) are append-only:
a code, once given, keeps its meaning; adding an entry does not change the
layout. Changing a layout means bumping :data:`SCHEMA_VERSION`, which the rings
and blocks carry, so a process of an older build refuses to attach.

Which side may raise: ``pack_into`` raises only for values of the wrong type or
out of the field's range (a programming error); ``unpack``/``decode`` raise
:class:`~controller.ipc.errors.RecordError` for a record that is not what it
claims to be, which the scan side catches around its poll.
"""

from __future__ import annotations

import enum
import struct
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Final, Protocol

from controller.goals import DefectGoal, InspectionStatus, ObjectInspection, Treatment
from controller.ipc.arena import SurfaceRef
from controller.ipc.errors import RecordError

SCHEMA_VERSION: Final = 7
"""The record schema of this module; rings and blocks carry it (bump on any layout change)."""

TAG_STATUS: Final = 1
TAG_COMMAND: Final = 2
TAG_REPLY: Final = 3
TAG_EVENT: Final = 4
TAG_CAPTURE: Final = 5
TAG_INSPECTION: Final = 6
TAG_RECIPE: Final = 7

FLAG_TRUNCATED: Final = 0x01
"""A text field was cut to its size."""
ELLIPSIS: Final = "…"


# ---------------------------------------------------------------------------- text


def fit_text(text: str, size: int) -> tuple[bytes, bool]:
    """``text`` as UTF-8 in at most ``size`` bytes, and whether it was cut.

    A cut text ends at a character boundary with "…" (3 bytes) so that a reader
    sees that something is missing.
    """
    raw = text.encode("utf-8", "replace")
    if len(raw) <= size:
        return raw, False
    mark = ELLIPSIS.encode() if size >= len(ELLIPSIS.encode()) else b""
    keep = raw[: size - len(mark)].decode("utf-8", "ignore").encode()
    return keep + mark, True


def _text(raw: bytes) -> str:
    return raw.rstrip(b"\0").decode("utf-8", "replace")


def _name(text: str, size: int, what: str) -> bytes:
    raw = text.encode("utf-8")
    if len(raw) > size:
        raise ValueError(f"{what} {text!r}: {len(raw)} bytes, at most {size} fit a record")
    return raw


def _check(buf: Any, tag: int, st: struct.Struct, what: str) -> None:
    if len(buf) < st.size:
        raise RecordError(f"{what}: {len(buf)} bytes, its layout has {st.size}")
    if buf[0] != tag:
        raise RecordError(f"{what}: tag {buf[0]}, expected {tag}")


# ---------------------------------------------------------------------------- status


class PackMLState(enum.IntEnum):
    """PackML (ISA-TR88.00.02) state numbers, as in PackTags ``Status.StateCurrent``."""

    UNDEFINED = 0
    CLEARING = 1
    STOPPED = 2
    STARTING = 3
    IDLE = 4
    SUSPENDED = 5
    EXECUTE = 6
    STOPPING = 7
    ABORTING = 8
    ABORTED = 9
    HOLDING = 10
    HELD = 11
    UNHOLDING = 12
    SUSPENDING = 13
    UNSUSPENDING = 14
    RESETTING = 15
    COMPLETING = 16
    COMPLETE = 17


class UnitMode(enum.IntEnum):
    """PackML unit modes (``Status.UnitModeCurrent``)."""

    INVALID = 0
    PRODUCTION = 1
    MAINTENANCE = 2
    MANUAL = 3


STATUS_COUNTERS: Final[tuple[str, ...]] = (
    "objects",
    "uninspected",
    "treated",
    "missed",
    "ignored",
    "chatter",
    "too_close",
    "lost_scans",
    "diverted",
    "events_dropped",
    "captures_dropped",
    "commands",
    "faults",
    "setpoints_limited",
    "belt_speed_changes",
)
"""The cell counters the status carries, in slot order (append-only; at most 16).
Counters not named here are not carried."""
MAX_COUNTERS: Final = 16
SUBSTATE_BYTES: Final = 16
RECIPE_NAME_BYTES: Final = 32
FAULT_TEXT_BYTES: Final = 96
STATUS_HEALTHY: Final = 0x02
STATUS_BUNDLES: Final = 0x04
MAX_STATIONS: Final = 4
"""Tool stations the status carries (a cell with more is refused by its check)."""
STATION_TREATING: Final = 0x01


@dataclass(frozen=True)
class StationStatus:
    """One tool station in the status: its tool's actual position in the machine
    frame M (mm) and whether it is treating (jet or spindle on)."""

    x_mm: float = 0.0
    y_mm: float = 0.0
    z_mm: float = 0.0
    treating: bool = False


@dataclass(frozen=True)
class StatusRecord:
    """The scan's status snapshot (what ``cellctl status`` and the metrics show).

    Attributes:
        state: :class:`PackMLState` value; mode: :class:`UnitMode` value.
        substate: the cell's own state name inside it (``"APPROACH"``), <= 16 bytes.
        cycle: scans run; t_s: scan time (s); published_ns: the scan clock at
            publication (``time.monotonic_ns()``).
        belt_mm_s, belt_s_mm: belt velocity (mm/s) and travel (mm).
        belt_set_mm_s: production's belt speed setpoint (mm/s): the recipe's or the
            last ``SPEED`` command's; belt_target_mm_s: where the belt is going now
            (the setpoint, or the adaptive belt speed's choice below it).
        period_us, lost_cycles, overruns: the scan task's period and slips.
        exec_*_us, lateness_*_us: the scan task's execution time and lateness (us).
        healthy: the scheduler's health; bundles: capture bundles are saved.
        objects_in_cell, pending_defects: current figures.
        active_object, active_defect: what the tool works on (-1: nothing).
        recipe, pending_recipe: names (<= 32 bytes; "" for none);
            recipe_generation: the generation of the running recipe record.
        last_request_id: the last command the scan took.
        fault_code, fault_text: the active fault (0 / "" for none; text <= 96 bytes).
        counters: by name, see :data:`STATUS_COUNTERS` (others are not carried).
        stations: the tool stations, station 0 first (at most :data:`MAX_STATIONS`;
            packing more raises ``ValueError``).
        text_truncated: set by the decoder when a text was cut.
    """

    state: int = PackMLState.UNDEFINED
    mode: int = UnitMode.INVALID
    substate: str = ""
    cycle: int = 0
    t_s: float = 0.0
    published_ns: int = 0
    belt_mm_s: float = 0.0
    belt_s_mm: float = 0.0
    belt_set_mm_s: float = 0.0
    belt_target_mm_s: float = 0.0
    period_us: int = 0
    lost_cycles: int = 0
    overruns: int = 0
    exec_mean_us: float = 0.0
    exec_max_us: float = 0.0
    lateness_mean_us: float = 0.0
    lateness_p99_us: float = 0.0
    lateness_max_us: float = 0.0
    healthy: bool = False
    bundles: bool = False
    objects_in_cell: int = 0
    pending_defects: int = 0
    active_object: int = -1
    active_defect: int = -1
    recipe: str = ""
    pending_recipe: str = ""
    recipe_generation: int = 0
    last_request_id: int = 0
    fault_code: int = 0
    fault_text: str = ""
    counters: Mapping[str, int] = field(default_factory=dict)
    stations: tuple[StationStatus, ...] = ()
    text_truncated: bool = False


_NO_STATION: Final = (0.0, 0.0, 0.0, 0)


class StatusCodec:
    """:class:`StatusRecord` <-> 553 bytes."""

    tag = TAG_STATUS
    _st = struct.Struct(
        "<BBBB"  # tag, flags, state, mode
        f"{SUBSTATE_BYTES}s"
        "qdq"  # cycle, t_s, published_ns
        "dddd"  # belt: velocity, travel, setpoint, target
        "Iqq"  # period_us, lost_cycles, overruns
        "ddddd"  # exec mean/max, lateness mean/p99/max
        "HHqi"  # objects_in_cell, pending_defects, active_object, active_defect
        f"{RECIPE_NAME_BYTES}s{RECIPE_NAME_BYTES}sII"  # recipe, pending, generation, last id
        f"I{FAULT_TEXT_BYTES}s"  # fault code, text
        f"{MAX_COUNTERS}q"
        "B" + "dddB" * MAX_STATIONS  # stations in use  # per station: tool x, y, z (M, mm), flags
    )
    size = _st.size

    def pack_into(self, buf: Any, offset: int, r: StatusRecord) -> int:
        sub, t1 = fit_text(r.substate, SUBSTATE_BYTES)
        rec, t2 = fit_text(r.recipe, RECIPE_NAME_BYTES)
        pend, t3 = fit_text(r.pending_recipe, RECIPE_NAME_BYTES)
        fault, t4 = fit_text(r.fault_text, FAULT_TEXT_BYTES)
        flags = (
            (FLAG_TRUNCATED if t1 or t2 or t3 or t4 else 0)
            | (STATUS_HEALTHY if r.healthy else 0)
            | (STATUS_BUNDLES if r.bundles else 0)
        )
        c = r.counters
        if len(r.stations) > MAX_STATIONS:
            raise ValueError(
                f"status record: {len(r.stations)} stations, at most {MAX_STATIONS} fit"
            )
        stations: list[float | int] = []
        for s in r.stations:
            stations += (s.x_mm, s.y_mm, s.z_mm, STATION_TREATING if s.treating else 0)
        for _ in range(MAX_STATIONS - len(r.stations)):
            stations += _NO_STATION
        self._st.pack_into(
            buf,
            offset,
            TAG_STATUS,
            flags,
            int(r.state),
            int(r.mode),
            sub,
            r.cycle,
            r.t_s,
            r.published_ns,
            r.belt_mm_s,
            r.belt_s_mm,
            r.belt_set_mm_s,
            r.belt_target_mm_s,
            r.period_us,
            r.lost_cycles,
            r.overruns,
            r.exec_mean_us,
            r.exec_max_us,
            r.lateness_mean_us,
            r.lateness_p99_us,
            r.lateness_max_us,
            min(r.objects_in_cell, 0xFFFF),
            min(r.pending_defects, 0xFFFF),
            r.active_object,
            r.active_defect,
            rec,
            pend,
            r.recipe_generation,
            r.last_request_id,
            r.fault_code,
            fault,
            *[c.get(n, 0) for n in STATUS_COUNTERS],
            *_ZERO_COUNTERS,
            len(r.stations),
            *stations,
        )
        return self.size

    def unpack(self, buf: Any) -> StatusRecord:
        _check(buf, TAG_STATUS, self._st, "status record")
        v = self._st.unpack_from(buf, 0)
        flags = v[1]
        counters = dict(zip(STATUS_COUNTERS, v[30 : 30 + len(STATUS_COUNTERS)], strict=True))
        k = 30 + MAX_COUNTERS
        n_stations = v[k]
        if n_stations > MAX_STATIONS:
            raise RecordError(f"status record: {n_stations} stations, at most {MAX_STATIONS}")
        stations = tuple(
            StationStatus(v[j], v[j + 1], v[j + 2], bool(v[j + 3] & STATION_TREATING))
            for j in range(k + 1, k + 1 + 4 * n_stations, 4)
        )
        return StatusRecord(
            state=v[2],
            mode=v[3],
            substate=_text(v[4]),
            cycle=v[5],
            t_s=v[6],
            published_ns=v[7],
            belt_mm_s=v[8],
            belt_s_mm=v[9],
            belt_set_mm_s=v[10],
            belt_target_mm_s=v[11],
            period_us=v[12],
            lost_cycles=v[13],
            overruns=v[14],
            exec_mean_us=v[15],
            exec_max_us=v[16],
            lateness_mean_us=v[17],
            lateness_p99_us=v[18],
            lateness_max_us=v[19],
            healthy=bool(flags & STATUS_HEALTHY),
            bundles=bool(flags & STATUS_BUNDLES),
            objects_in_cell=v[20],
            pending_defects=v[21],
            active_object=v[22],
            active_defect=v[23],
            recipe=_text(v[24]),
            pending_recipe=_text(v[25]),
            recipe_generation=v[26],
            last_request_id=v[27],
            fault_code=v[28],
            fault_text=_text(v[29]),
            counters=counters,
            stations=stations,
            text_truncated=bool(flags & FLAG_TRUNCATED),
        )


_ZERO_COUNTERS: Final = (0,) * (MAX_COUNTERS - len(STATUS_COUNTERS))
assert len(STATUS_COUNTERS) <= MAX_COUNTERS


# ---------------------------------------------------------------------------- commands


class CommandCode(enum.IntEnum):
    """Commands into the scan: PackML command numbers, then the cell's own."""

    RESET = 1
    START = 2
    STOP = 3
    HOLD = 4
    UNHOLD = 5
    SUSPEND = 6
    UNSUSPEND = 7
    ABORT = 8
    CLEAR = 9
    SET_MODE = 32
    """``arg``: the :class:`UnitMode`."""
    RECIPE = 33
    """Switch to the recipe record ``recipe_generation`` named ``recipe`` (from the
    next object); the record itself travels on the recipe ring."""
    BUNDLES = 34
    """``arg``: 1 on, 0 off."""
    JOG = 35
    """Maintenance: ``arg`` the axis (0 x, 1 y, 2 z), ``value`` its target (axis mm)."""
    HOME = 36
    SPEED = 37
    """``value``: production's belt speed setpoint (mm/s); refused outside the
    recipe's and the cell's range."""
    SHUTDOWN = 40
    """The daemon ends: stop the cell, leave the drives and nodes in a defined state,
    end the scan process."""


@dataclass(frozen=True)
class CommandRecord:
    """One validated command from the operations process.

    Attributes:
        code: :class:`CommandCode` value (kept as an int: an unknown code decodes
            and is refused by the scan with a reply, not by an exception).
        request_id: echoed in the :class:`CommandReply`.
        arg: the mode for SET_MODE, 1/0 for BUNDLES, else 0.
        recipe: recipe name for RECIPE (<= 32 bytes, never cut).
        recipe_generation: the recipe record's generation for RECIPE.
        value: a number the command takes (JOG: the target, axis mm; SPEED: mm/s).
    """

    code: int
    request_id: int
    arg: int = 0
    recipe: str = ""
    recipe_generation: int = 0
    value: float = 0.0


class CommandCodec:
    """:class:`CommandRecord` <-> 56 bytes."""

    tag = TAG_COMMAND
    _st = struct.Struct(f"<BBHIIId{RECIPE_NAME_BYTES}s")
    size = _st.size

    def pack_into(self, buf: Any, offset: int, r: CommandRecord) -> int:
        """Raises ValueError: a recipe name longer than 32 bytes."""
        name = _name(r.recipe, RECIPE_NAME_BYTES, "recipe name")
        self._st.pack_into(
            buf,
            offset,
            TAG_COMMAND,
            0,
            r.code,
            r.request_id,
            r.arg,
            r.recipe_generation,
            r.value,
            name,
        )
        return self.size

    def unpack(self, buf: Any) -> CommandRecord:
        _check(buf, TAG_COMMAND, self._st, "command record")
        _tag, _flags, code, rid, arg, gen, value, name = self._st.unpack_from(buf, 0)
        return CommandRecord(code, rid, arg, _text(name), gen, value)


class ReplyResult(enum.IntEnum):
    OK = 0
    REFUSED = 1
    """Not allowed now (state, mode), or the referenced recipe is not there."""
    UNKNOWN = 2
    """An unknown command code."""
    BAD_RECORD = 3
    """The command record did not decode."""


REPLY_TEXT_BYTES: Final = 64


@dataclass(frozen=True)
class CommandReply:
    """The scan's answer to a :class:`CommandRecord` (on the event ring).

    Attributes:
        request_id, code: of the command answered.
        result: :class:`ReplyResult` value.
        state: the :class:`PackMLState` after the command was taken.
        text: why, for a refusal (<= 64 bytes, cut with "…").
    """

    request_id: int
    code: int
    result: int
    state: int = PackMLState.UNDEFINED
    text: str = ""
    text_truncated: bool = False


class ReplyCodec:
    """:class:`CommandReply` <-> 76 bytes."""

    tag = TAG_REPLY
    _st = struct.Struct(f"<BBHIBBH{REPLY_TEXT_BYTES}s")
    size = _st.size

    def pack_into(self, buf: Any, offset: int, r: CommandReply) -> int:
        text, cut = fit_text(r.text, REPLY_TEXT_BYTES)
        self._st.pack_into(
            buf,
            offset,
            TAG_REPLY,
            FLAG_TRUNCATED if cut else 0,
            r.code,
            r.request_id,
            int(r.result),
            int(r.state),
            0,
            text,
        )
        return self.size

    def unpack(self, buf: Any) -> CommandReply:
        _check(buf, TAG_REPLY, self._st, "command reply")
        _tag, flags, code, rid, result, state, _pad, text = self._st.unpack_from(buf, 0)
        return CommandReply(rid, code, result, state, _text(text), bool(flags & FLAG_TRUNCATED))


# ---------------------------------------------------------------------------- events

EVENT_KINDS: Final[tuple[str, ...]] = (
    "other",
    "transition",
    "fault",
    "triggered",
    "length",
    "chatter",
    "too_close",
    "barrier_stuck",
    "barrier_released",
    "captured",
    "uninspected",
    "goals_received",
    "entered_window",
    "left_window",
    "treatment_started",
    "defect_treated",
    "defect_missed",
    "defect_ignored",
    "diverted",
    "cycles_lost",
    "recipe_changed",
    "recipe_refused",
    "abort",
    "command",
    "mode_changed",
    "setpoint_limited",
    "trajectory_error",
)
"""Event kind codes (the index; append-only). Code 0, ``other``: a kind not in the
table travels as ``"kind: text"`` in the text and decodes back to ``kind``."""
EVENT_KEYS: Final[tuple[str, ...]] = (
    "",
    "s0_mm",
    "s0_counts",
    "length_mm",
    "latency_ms",
    "goals",
    "pattern_counts",
    "led_counts",
    "relief_counts",
    "x_mm",
    "y_mm",
    "z_mm",
    "seen",
    "treated",
    "missed",
    "ignored",
    "lost",
    "data_code",
    "recipe",
    "current",
    "flags",
    "defect_class",
    "treatment",
    "status",
    "code",
    "command",
    "ok",
    "source",
    "mode",
    "count",
    "estop",
)
"""Event data keys (the index; append-only; 0 = unused field). Numbers (int, float,
bool) go to the numeric fields, strings to the string fields; a key not in the
table, a value of another type, or more fields than there is room for are left
out and set the record's ``fields_dropped`` flag."""
REASON_CODES: Final[tuple[str, ...]] = (
    "",
    "outside_limits",
    "left_window",
    "no_trajectory",
    "infeasible",
    "object_left",
    "plan_late",
    "planner_full",
    "no_path",
    "approach_too_slow",
    "window_ended",
    "cycles_lost",
    "interrupted_by_abort",
    "interrupted_by_stop",
    "interrupted_by_hold",
    "cell_stopped",
    "too_close",
    "not_production",
    "not_capturing",
    "vision",
    "no_result",
    "belt_lost",
)
"""The reason codes an event carries (the index; append-only; 0 = none): the values of
:class:`~controller.cell.events.MissReason` and
:class:`~controller.cell.events.UninspectedReason`. A reason not in the table crosses
as none (a unit test keeps the table complete)."""
EVENT_NUMBERS: Final = 8
EVENT_STRINGS: Final = 3
EVENT_STRING_BYTES: Final = 32
EVENT_TEXT_BYTES: Final = 80
FLAG_FIELDS_DROPPED: Final = 0x02
_KIND_CODE: Final = {k: i for i, k in enumerate(EVENT_KINDS)}
_KEY_CODE: Final = {k: i for i, k in enumerate(EVENT_KEYS) if k}
_REASON_CODE: Final = {k: i for i, k in enumerate(REASON_CODES) if k}
_MAX_EXACT_INT: Final = 1 << 53


class EventLike(Protocol):
    """What :class:`EventCodec` packs: :class:`controller.cell.controller.CellEvent`
    has these fields, so the scan packs its events without converting them."""

    @property
    def kind(self) -> str: ...
    @property
    def t_s(self) -> float: ...
    @property
    def s_mm(self) -> float: ...
    @property
    def object_id(self) -> int: ...
    @property
    def defect_id(self) -> int: ...
    @property
    def text(self) -> str: ...
    @property
    def data(self) -> tuple[tuple[str, Any], ...]: ...


@dataclass(frozen=True)
class EventRecord:
    """A decoded cell event: the fields of ``CellEvent`` plus the codec's flags.

    ``data`` holds the carried fields sorted by key; integers come back as int
    (up to 2**53), other numbers as float, bools as int.
    """

    kind: str
    t_s: float
    s_mm: float
    object_id: int = 0
    defect_id: int = -1
    text: str = ""
    data: tuple[tuple[str, Any], ...] = ()
    text_truncated: bool = False
    fields_dropped: bool = False
    reason: str = ""
    """The event's reason code (``CellEvent.reason``: a miss or an uninspected
    object), ``""`` for none."""


class EventCodec:
    """An :class:`EventLike` -> :class:`EventRecord`, 286 bytes.

    The event's ``reason`` (when it has one, see :data:`REASON_CODES`) travels as a
    code beside its kind.
    """

    tag = TAG_EVENT
    _st = struct.Struct(
        "<BBHH"  # tag, flags, kind code, reason code
        "ddqi"  # t_s, s_mm, object_id, defect_id
        f"{EVENT_NUMBERS}BB{EVENT_NUMBERS}d"  # numeric keys, is-int bits, values
        f"{EVENT_STRINGS}B"  # string keys
        + f"{EVENT_STRING_BYTES}s" * EVENT_STRINGS
        + f"{EVENT_TEXT_BYTES}s"
    )
    size = _st.size

    def pack_into(self, buf: Any, offset: int, ev: EventLike) -> int:
        kind = ev.kind
        code = _KIND_CODE.get(kind, 0)
        why = getattr(ev, "reason", None)
        reason_code = _REASON_CODE.get(str(why), 0) if why else 0
        text_in = ev.text if code else f"{kind}: {ev.text}"
        text, cut = fit_text(text_in, EVENT_TEXT_BYTES)
        num_keys = [0] * EVENT_NUMBERS
        num_vals = [0.0] * EVENT_NUMBERS
        int_bits = 0
        str_keys = [0] * EVENT_STRINGS
        str_vals = [b""] * EVENT_STRINGS
        n_num = n_str = 0
        dropped = False
        for key, value in ev.data:
            k = _KEY_CODE.get(key, 0)
            if k == 0:
                dropped = True
            elif isinstance(value, str):
                if n_str == EVENT_STRINGS:
                    dropped = True
                    continue
                raw, c = fit_text(value, EVENT_STRING_BYTES)
                cut = cut or c
                str_keys[n_str] = k
                str_vals[n_str] = raw
                n_str += 1
            elif isinstance(value, (int, float)):
                if n_num == EVENT_NUMBERS:
                    dropped = True
                    continue
                num_keys[n_num] = k
                num_vals[n_num] = float(value)
                if isinstance(value, int) and -_MAX_EXACT_INT <= value <= _MAX_EXACT_INT:
                    int_bits |= 1 << n_num
                n_num += 1
            else:
                dropped = True
        flags = (FLAG_TRUNCATED if cut else 0) | (FLAG_FIELDS_DROPPED if dropped else 0)
        self._st.pack_into(
            buf,
            offset,
            TAG_EVENT,
            flags,
            code,
            reason_code,
            ev.t_s,
            ev.s_mm,
            ev.object_id,
            ev.defect_id,
            *num_keys,
            int_bits,
            *num_vals,
            *str_keys,
            *str_vals,
            text,
        )
        return self.size

    def unpack(self, buf: Any) -> EventRecord:
        _check(buf, TAG_EVENT, self._st, "event record")
        v = self._st.unpack_from(buf, 0)
        flags, code, reason_code = v[1], v[2], v[3]
        i = 8
        num_keys = v[i : i + EVENT_NUMBERS]
        int_bits = v[i + EVENT_NUMBERS]
        num_vals = v[i + EVENT_NUMBERS + 1 : i + 2 * EVENT_NUMBERS + 1]
        i += 2 * EVENT_NUMBERS + 1
        str_keys = v[i : i + EVENT_STRINGS]
        str_vals = v[i + EVENT_STRINGS : i + 2 * EVENT_STRINGS]
        text = _text(v[i + 2 * EVENT_STRINGS])
        items: list[tuple[str, Any]] = []
        for j, (k, x) in enumerate(zip(num_keys, num_vals, strict=True)):
            if 0 < k < len(EVENT_KEYS):
                items.append((EVENT_KEYS[k], int(x) if int_bits >> j & 1 else x))
        for k, raw in zip(str_keys, str_vals, strict=True):
            if 0 < k < len(EVENT_KEYS):
                items.append((EVENT_KEYS[k], _text(raw)))
        items.sort(key=lambda kv: kv[0])
        if 0 < code < len(EVENT_KINDS):
            kind = EVENT_KINDS[code]
        else:
            kind, sep, rest = text.partition(": ")
            text = rest if sep else text
            kind = kind if sep else "other"
        return EventRecord(
            kind,
            v[4],
            v[5],
            v[6],
            v[7],
            text,
            tuple(items),
            bool(flags & FLAG_TRUNCATED),
            bool(flags & FLAG_FIELDS_DROPPED),
            REASON_CODES[reason_code] if 0 < reason_code < len(REASON_CODES) else "",
        )


# ---------------------------------------------------------------------------- captures


@dataclass(frozen=True)
class ExposureRecord:
    """One exposure: predicted belt travel (mm), encoder count, time (s)."""

    s_mm: float
    counts: int
    t_s: float


class ExposureLike(Protocol):
    @property
    def s_mm(self) -> float: ...
    @property
    def counts(self) -> int: ...
    @property
    def t_s(self) -> float: ...


class CaptureLike(Protocol):
    """What :class:`CaptureCodec` packs (``controller.cell.sequencer.CaptureRecord``)."""

    @property
    def object_id(self) -> int: ...
    @property
    def s0_mm(self) -> float: ...
    @property
    def s0_counts(self) -> int: ...
    @property
    def pattern(self) -> ExposureLike: ...
    @property
    def led(self) -> ExposureLike: ...
    @property
    def relief(self) -> ExposureLike: ...
    @property
    def belt_velocity_mm_s(self) -> float: ...
    @property
    def recipe(self) -> str: ...


@dataclass(frozen=True)
class CaptureRequest:
    """A decoded capture: the fields of ``CaptureRecord`` (the bundle's meta.json)."""

    object_id: int
    s0_mm: float
    s0_counts: int
    pattern: ExposureRecord
    led: ExposureRecord
    relief: ExposureRecord
    belt_velocity_mm_s: float
    recipe: str
    text_truncated: bool = False


class CaptureCodec:
    """A :class:`CaptureLike` -> :class:`CaptureRequest`, 140 bytes."""

    tag = TAG_CAPTURE
    _st = struct.Struct(f"<BBHqdq{'dqd' * 3}d{RECIPE_NAME_BYTES}s")
    size = _st.size

    def pack_into(self, buf: Any, offset: int, r: CaptureLike) -> int:
        name, cut = fit_text(r.recipe, RECIPE_NAME_BYTES)
        p, led, rel = r.pattern, r.led, r.relief
        self._st.pack_into(
            buf,
            offset,
            TAG_CAPTURE,
            FLAG_TRUNCATED if cut else 0,
            3,
            r.object_id,
            r.s0_mm,
            r.s0_counts,
            p.s_mm,
            p.counts,
            p.t_s,
            led.s_mm,
            led.counts,
            led.t_s,
            rel.s_mm,
            rel.counts,
            rel.t_s,
            r.belt_velocity_mm_s,
            name,
        )
        return self.size

    def unpack(self, buf: Any) -> CaptureRequest:
        _check(buf, TAG_CAPTURE, self._st, "capture request")
        v = self._st.unpack_from(buf, 0)
        return CaptureRequest(
            object_id=v[3],
            s0_mm=v[4],
            s0_counts=v[5],
            pattern=ExposureRecord(v[6], v[7], v[8]),
            led=ExposureRecord(v[9], v[10], v[11]),
            relief=ExposureRecord(v[12], v[13], v[14]),
            belt_velocity_mm_s=v[15],
            recipe=_text(v[16]),
            text_truncated=bool(v[1] & FLAG_TRUNCATED),
        )


# ---------------------------------------------------------------------------- inspections

MAX_GOALS: Final = 16
"""Goals an inspection record carries; more are left out and counted in
``goals_dropped`` (the cell treats an object with dropped goals like one with
missed defects)."""
CLASS_NAME_BYTES: Final = 16
REASON_BYTES: Final = 64
SOURCE_BYTES: Final = 16
NO_SLAB: Final = 0xFFFF
_TREATMENT_CODE: Final = {Treatment.WATER_JET: 1, Treatment.MILL: 2, Treatment.IGNORE: 3}
_TREATMENT_OF: Final = {v: k for k, v in _TREATMENT_CODE.items()}
_STATUS_CODE: Final = {InspectionStatus.OK: 1, InspectionStatus.UNINSPECTED: 2}
_STATUS_OF: Final = {v: k for k, v in _STATUS_CODE.items()}


@dataclass(frozen=True)
class InspectionMessage:
    """A decoded inspection record.

    Attributes:
        inspection: the result, with ``surface_mm=None`` (the points stay in the
            surface arena until the reader takes them with ``SurfaceReader.get``).
        surface: where the surface lies in the arena, or ``None``.
        goals_dropped: goals beyond :data:`MAX_GOALS` the producer left out.
        text_truncated: reason, source or a class name was cut.
    """

    inspection: ObjectInspection
    surface: SurfaceRef | None = None
    goals_dropped: int = 0
    text_truncated: bool = False


class InspectionCodec:
    """:class:`InspectionMessage` <-> at most 2536 bytes (fewer goals, fewer bytes).

    Each goal carries its defect class by name (<= 16 bytes) rather than by a
    code: the producer may classify under a newer recipe than the scan runs, and a
    name cannot silently mean another class. Vectors are float64, so a goal crosses
    bit for bit (a lockstep run gives the same result through the ring).
    """

    tag = TAG_INSPECTION
    _head = struct.Struct(
        f"<BBBBHHqd3d3d{REASON_BYTES}s{SOURCE_BYTES}sIIQ"
    )  # tag, flags, status, n_goals, goals_dropped, slab, object_id, latency_ms,
    # centroid, size, reason, source, surface points, pad, surface seq
    _goal = struct.Struct(f"<HBB{CLASS_NAME_BYTES}s12d4d")
    size = _head.size + MAX_GOALS * _goal.size

    def pack_into(self, buf: Any, offset: int, msg: InspectionMessage) -> int:
        """Pack ``msg.inspection`` and ``msg.surface`` (its other fields are ignored:
        the codec counts the goals it leaves out itself)."""
        insp, surface = msg.inspection, msg.surface
        goals: Sequence[DefectGoal] = insp.goals
        n = min(len(goals), MAX_GOALS)
        cut = False
        pos = offset + self._head.size
        for g in goals[:n]:
            name, c = fit_text(g.defect_class, CLASS_NAME_BYTES)
            cut = cut or c
            self._goal.pack_into(
                buf,
                pos,
                g.defect_id,
                _TREATMENT_CODE[g.treatment],
                0,
                name,
                *g.surface_mm,
                *g.normal,
                *g.goal_mm,
                *g.approach_dir,
                g.radius_mm,
                g.area_mm2,
                g.score,
                g.uncertainty_mm,
            )
            pos += self._goal.size
        reason, c1 = fit_text(insp.reason, REASON_BYTES)
        source, c2 = fit_text(insp.source, SOURCE_BYTES)
        self._head.pack_into(
            buf,
            offset,
            TAG_INSPECTION,
            FLAG_TRUNCATED if cut or c1 or c2 else 0,
            _STATUS_CODE[insp.status],
            n,
            min(len(goals) - n, 0xFFFF),
            NO_SLAB if surface is None else surface.slab,
            insp.object_id,
            insp.latency_ms,
            *insp.centroid_mm,
            *insp.size_mm,
            reason,
            source,
            0 if surface is None else surface.points,
            0,
            0 if surface is None else surface.seq,
        )
        return pos - offset

    def unpack(self, buf: Any) -> InspectionMessage:
        _check(buf, TAG_INSPECTION, self._head, "inspection record")
        v = self._head.unpack_from(buf, 0)
        flags, status, n, dropped, slab, oid, latency = v[1:8]
        if status not in _STATUS_OF:
            raise RecordError(f"inspection record: status code {status} is not known")
        if n > MAX_GOALS or len(buf) < self._head.size + n * self._goal.size:
            raise RecordError(f"inspection record: {n} goals do not fit {len(buf)} bytes")
        goals = []
        pos = self._head.size
        for _ in range(n):
            g = self._goal.unpack_from(buf, pos)
            pos += self._goal.size
            if g[1] not in _TREATMENT_OF:
                raise RecordError(f"inspection record: treatment code {g[1]} is not known")
            goals.append(
                DefectGoal(
                    defect_id=g[0],
                    defect_class=_text(g[3]),
                    treatment=_TREATMENT_OF[g[1]],
                    surface_mm=(g[4], g[5], g[6]),
                    normal=(g[7], g[8], g[9]),
                    goal_mm=(g[10], g[11], g[12]),
                    approach_dir=(g[13], g[14], g[15]),
                    radius_mm=g[16],
                    area_mm2=g[17],
                    score=g[18],
                    uncertainty_mm=g[19],
                )
            )
        insp = ObjectInspection(
            object_id=oid,
            status=_STATUS_OF[status],
            goals=tuple(goals),
            reason=_text(v[14]),
            source=_text(v[15]),
            latency_ms=latency,
            centroid_mm=(v[8], v[9], v[10]),
            size_mm=(v[11], v[12], v[13]),
        )
        ref = None if slab == NO_SLAB else SurfaceRef(slab, v[16], v[18])
        return InspectionMessage(insp, ref, dropped, bool(flags & FLAG_TRUNCATED))


# ---------------------------------------------------------------------------- dispatch

STATUS: Final = StatusCodec()
COMMAND: Final = CommandCodec()
REPLY: Final = ReplyCodec()
EVENT: Final = EventCodec()
CAPTURE: Final = CaptureCodec()
INSPECTION: Final = InspectionCodec()

_BY_TAG: Final[dict[int, Any]] = {
    c.tag: c for c in (STATUS, COMMAND, REPLY, EVENT, CAPTURE, INSPECTION)
}


def decode(payload: Any) -> Any:
    """Decode any record of this module by its tag (the recipe record has its own,
    :func:`controller.ipc.recipe.decode_recipe`).

    Raises:
        RecordError: empty payload, unknown tag, or a record that does not decode.
    """
    if len(payload) == 0:
        raise RecordError("empty record")
    codec = _BY_TAG.get(payload[0])
    if codec is None:
        raise RecordError(f"record tag {payload[0]} is not known")
    return codec.unpack(payload)
