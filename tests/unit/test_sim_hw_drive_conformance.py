"""sim_hw's CiA 402 drive as a conformant device: quick stop option codes, a defined
quick stop without a quick stop deceleration, the CiA 301 PDO mapping procedure and
the error-reset EMCY."""

from __future__ import annotations

import struct
from pathlib import Path

import pytest

from drivers.canopen import objects as o
from drivers.canopen.cia402 import DriveState
from drivers.canopen.eds import Eds
from drivers.canopen.sdo import download_request, parse_response
from drivers.units import NS_PER_S
from sim_hw.__main__ import third_party_eds_path
from sim_hw.devices import AxisDrive, DriveDynamics

ROOT = Path(__file__).resolve().parents[2]
SIM_AXIS_EDS = ROOT / "config/eds/sim_axis.eds"
NODE_ID = 1
DT_S = 0.001
DYNAMICS = DriveDynamics(40.0, 1_875_000.0, 25_000_000.0)
"""The x axis of the cell in counts (sim_hw.plant: 1.25 x the planner's limits)."""


class Bus:
    """What a node sends: (COB-ID, data) in order."""

    def __init__(self) -> None:
        self.frames: list[tuple[int, bytes]] = []

    def __call__(self, cob: int, data: bytes) -> None:
        self.frames.append((cob, bytes(data)))

    def take(self) -> list[tuple[int, bytes]]:
        out, self.frames = self.frames, []
        return out


def drive(eds: Path = SIM_AXIS_EDS) -> tuple[AxisDrive, Bus]:
    bus = Bus()
    d = AxisDrive("axis_x", NODE_ID, Eds(eds, NODE_ID), bus, DYNAMICS)
    d.power_on(0)
    bus.take()
    return d, bus


def sdo_write(d: AxisDrive, bus: Bus, index: int, sub: int, value: int) -> int:
    """Download ``value`` (coded as the EDS says); returns the abort code (0: done)."""
    info = d.eds.info(index, sub)
    assert info is not None and info.struct_code is not None
    bus.take()
    d.handle_sdo(download_request(index, sub, struct.pack("<" + info.struct_code, value)))
    (frame,) = [data for cob, data in bus.take() if cob == o.SDO_TX_BASE + NODE_ID]
    resp = parse_response(frame)
    assert resp is not None
    return 0 if resp.kind == "download" else resp.abort_code


def enable(d: AxisDrive) -> None:
    for cw in (o.CW_SHUTDOWN, o.CW_SWITCH_ON, o.CW_ENABLE_OPERATION):
        d.set_value(o.CONTROLWORD, 0, cw)
    assert d.sm.state is DriveState.OPERATION_ENABLED


def run(d: AxisDrive, seconds: float, t0_ns: int = 0) -> int:
    t = t0_ns
    for _ in range(round(seconds / DT_S)):
        t += round(DT_S * NS_PER_S)
        d.advance(t, DT_S)
    return t


def quick_stop_from(d: AxisDrive, velocity: float) -> None:
    d.velocity = velocity
    d.set_value(o.CONTROLWORD, 0, o.CW_QUICK_STOP)
    assert d.sm.state is DriveState.QUICK_STOP_ACTIVE


# --- 1. quick stop option code 0x605A ------------------------------------------------------


@pytest.mark.parametrize("code", [0, 3, 4, 7, 8, 9, -1, 0x7FFF])
def test_unimplemented_quick_stop_option_codes_are_refused(code: int) -> None:
    d, bus = drive()
    assert sdo_write(d, bus, o.QUICK_STOP_OPTION_CODE, 0, code) == o.SdoAbort.VALUE_RANGE
    assert d.get_int(o.QUICK_STOP_OPTION_CODE) == 2  # unchanged


@pytest.mark.parametrize("code", [5, 6])
def test_quick_stop_option_5_and_6_stay_in_quick_stop_active(code: int) -> None:
    d, bus = drive()
    assert sdo_write(d, bus, o.QUICK_STOP_OPTION_CODE, 0, code) == 0
    enable(d)
    quick_stop_from(d, 50_000.0)
    run(d, 0.5)
    assert d.velocity == 0.0
    assert d.sm.state is DriveState.QUICK_STOP_ACTIVE
    assert d.statusword() & 0x6F == 0x07
    # 16: enable operation leaves QUICK STOP ACTIVE for OPERATION ENABLED.
    d.set_value(o.CONTROLWORD, 0, o.CW_ENABLE_OPERATION)
    assert d.sm.state is DriveState.OPERATION_ENABLED
    # 12: disable voltage ends it in SWITCH ON DISABLED.
    quick_stop_from(d, 0.0)
    d.set_value(o.CONTROLWORD, 0, o.CW_DISABLE_VOLTAGE)
    assert d.sm.state is DriveState.SWITCH_ON_DISABLED


@pytest.mark.parametrize("code", [1, 2])
def test_quick_stop_option_1_and_2_end_switch_on_disabled(code: int) -> None:
    d, bus = drive()
    assert sdo_write(d, bus, o.QUICK_STOP_OPTION_CODE, 0, code) == 0
    enable(d)
    quick_stop_from(d, 50_000.0)
    d.set_value(o.CONTROLWORD, 0, o.CW_ENABLE_OPERATION)
    assert d.sm.state is DriveState.QUICK_STOP_ACTIVE  # no transition 16 for 1-4
    run(d, 0.5)
    assert d.velocity == 0.0 and d.sm.state is DriveState.SWITCH_ON_DISABLED


def test_slow_down_ramp_codes_stop_on_the_profile_deceleration() -> None:
    stops = {}
    for code in (5, 6):
        d, bus = drive()
        assert sdo_write(d, bus, o.PROFILE_DECELERATION, 0, 100_000) == 0
        assert sdo_write(d, bus, o.QUICK_STOP_DECELERATION, 0, 1_000_000) == 0
        assert sdo_write(d, bus, o.QUICK_STOP_OPTION_CODE, 0, code) == 0
        enable(d)
        quick_stop_from(d, 50_000.0)
        run(d, 0.1)
        stops[code] = d.velocity
    assert stops[6] == 0.0  # 0.05 s at 1e6 counts/s^2
    assert stops[5] == pytest.approx(40_000.0, abs=200.0)  # 0.1 s at 1e5 counts/s^2


# --- 2. a quick stop without a quick stop deceleration ---------------------------------------


def _eds_without_quick_stop_deceleration(tmp_path: Path) -> Path:
    text = SIM_AXIS_EDS.read_text()
    block = "ParameterName=Quick stop deceleration\nObjectType=0x7\nDataType=0x0007\n"
    assert block + "AccessType=rw\nDefaultValue=1000000\n" in text
    p = tmp_path / "no_6085_default.eds"
    p.write_text(
        text.replace(block + "AccessType=rw\nDefaultValue=1000000\n", block + "AccessType=rw\n")
    )
    return p


def _stops_within(d: AxisDrive, seconds: float) -> None:
    enable(d)
    quick_stop_from(d, 20_000.0)  # 20 mm/s
    run(d, seconds)
    assert d.velocity == 0.0
    assert d.sm.state is DriveState.SWITCH_ON_DISABLED


def test_quick_stop_without_deceleration_uses_the_motor_limit(tmp_path: Path) -> None:
    d, _ = drive(_eds_without_quick_stop_deceleration(tmp_path))
    assert d.get_int(o.QUICK_STOP_DECELERATION) == 0
    assert d.qs_decel == DYNAMICS.max_acceleration
    _stops_within(d, 0.01)  # 20 mm/s at 25 m/s^2: 0.8 ms


def test_quick_stop_deceleration_written_0_still_stops(tmp_path: Path) -> None:
    d, bus = drive()
    assert sdo_write(d, bus, o.QUICK_STOP_DECELERATION, 0, 0) == 0
    _stops_within(d, 0.01)


def test_third_party_eds_drive_quick_stops() -> None:
    eds = third_party_eds_path(ROOT)
    if not eds.is_file():
        pytest.skip(f"{eds} absent (../shared not mounted)")
    d, _ = drive(eds)
    _stops_within(d, 0.3)


# --- 3. the CiA 301 PDO mapping procedure --------------------------------------------------

RPDO1_COMM, RPDO1_MAP = o.RPDO_COMM_BASE, o.RPDO_MAP_BASE
TPDO1_COMM, TPDO1_MAP = o.TPDO_COMM_BASE, o.TPDO_MAP_BASE
CONTROLWORD_ENTRY = (o.CONTROLWORD << 16) | 16
TARGET_ENTRY = (o.TARGET_POSITION << 16) | 32
STATUSWORD_ENTRY = (o.STATUSWORD << 16) | 16


@pytest.mark.parametrize(
    ("comm", "mapping"),
    [(RPDO1_COMM, RPDO1_MAP), (TPDO1_COMM, TPDO1_MAP)],
    ids=["rpdo1", "tpdo1"],
)
def test_mapping_refused_while_the_pdo_is_valid(comm: int, mapping: int) -> None:
    d, bus = drive()
    cob = d.get_int(comm, o.PDO_COMM_COB_ID) & o.COB_ID_MASK_11BIT
    assert sdo_write(d, bus, comm, o.PDO_COMM_COB_ID, cob) == 0  # valid
    assert d.get_int(mapping, 0) != 0
    before = d.get_int(mapping, 1)
    assert sdo_write(d, bus, mapping, 1, TARGET_ENTRY) == o.SdoAbort.VALUE_RANGE
    assert sdo_write(d, bus, mapping, 0, 0) == o.SdoAbort.VALUE_RANGE
    assert d.get_int(mapping, 1) == before


def test_mapping_entry_refused_while_sub0_is_not_0() -> None:
    d, bus = drive()
    cob = d.get_int(RPDO1_COMM, o.PDO_COMM_COB_ID) & o.COB_ID_MASK_11BIT
    assert sdo_write(d, bus, RPDO1_COMM, o.PDO_COMM_COB_ID, cob | o.PDO_COB_ID_INVALID) == 0
    assert d.get_int(RPDO1_MAP, 0) != 0
    assert sdo_write(d, bus, RPDO1_MAP, 1, TARGET_ENTRY) == o.SdoAbort.VALUE_RANGE


def test_mapping_procedure_of_cia301_is_accepted_and_used() -> None:
    d, bus = drive()
    cob = o.RPDO_BASES[0] + NODE_ID
    steps = [
        (RPDO1_COMM, o.PDO_COMM_COB_ID, cob | o.PDO_COB_ID_INVALID),
        (RPDO1_MAP, 0, 0),
        (RPDO1_MAP, 1, CONTROLWORD_ENTRY),
        (RPDO1_MAP, 2, TARGET_ENTRY),
        (RPDO1_MAP, 0, 2),
        (RPDO1_COMM, o.PDO_COMM_TRANSMISSION_TYPE, 1),
        (RPDO1_COMM, o.PDO_COMM_COB_ID, cob),
    ]
    for index, sub, value in steps:
        assert sdo_write(d, bus, index, sub, value) == 0, (hex(index), sub)
    # Writing a value a sub-index already has changes nothing: accepted while valid.
    assert sdo_write(d, bus, RPDO1_MAP, 0, 2) == 0
    assert d.rpdo_cob_ids() == [cob]
    d.handle_nmt(bytes([o.NmtCommand.START, NODE_ID]), 0)
    d.handle_rpdo(cob, struct.pack("<Hi", o.CW_SHUTDOWN, 1234))
    d.handle_sync(0)
    assert d.sm.state is DriveState.READY_TO_SWITCH_ON
    assert d.get_int(o.TARGET_POSITION) == 1234


# --- 4. the error-reset EMCY -------------------------------------------------------------


def emcys(bus: Bus) -> list[bytes]:
    return [data for cob, data in bus.take() if cob == o.EMCY_BASE + NODE_ID]


def test_fault_reset_sends_the_error_reset_emcy() -> None:
    d, bus = drive()
    enable(d)
    d.trip(o.EMCY_OVERCURRENT_OUTPUT)
    run(d, 0.01)
    assert d.sm.state is DriveState.FAULT
    (fault,) = emcys(bus)
    assert fault[:3] == bytes([0x10, 0x23, 0x03])  # 0x2310, register generic + current
    d.set_value(o.CONTROLWORD, 0, 0)
    d.set_value(o.CONTROLWORD, 0, o.CW_FAULT_RESET)
    assert d.sm.state is DriveState.SWITCH_ON_DISABLED
    assert emcys(bus) == [bytes(8)]  # error code 0x0000, error register 0
    assert d.get_int(o.ERROR_REGISTER) == 0
    # No second one: the next controlwords change no fault.
    d.set_value(o.CONTROLWORD, 0, 0)
    d.set_value(o.CONTROLWORD, 0, o.CW_FAULT_RESET)
    assert emcys(bus) == []


def test_no_error_reset_emcy_while_the_fault_cause_persists() -> None:
    d, bus = drive()
    d.trip(o.EMCY_OVERCURRENT_OUTPUT, persistent=True)
    run(d, 0.01)
    emcys(bus)
    d.set_value(o.CONTROLWORD, 0, o.CW_FAULT_RESET)
    assert d.sm.state is DriveState.FAULT and emcys(bus) == []
