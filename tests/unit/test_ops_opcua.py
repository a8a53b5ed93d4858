"""The OPC UA server with a real asyncua client: PackTags from the snapshot, anonymous
read-only, commands by a user over Basic256Sha256 Sign&Encrypt only, wrong passwords
refused and reported."""

from __future__ import annotations

import asyncio
import math
import socket
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import pytest
from asyncua import Client, ua
from asyncua.crypto import cert_gen
from asyncua.crypto.security_policies import SecurityPolicyBasic256Sha256
from cryptography.x509.oid import ExtendedKeyUsageOID

from controller.ops.control import Command, CommandName
from controller.ops.opcua import (
    NAMESPACE,
    OpcUaServer,
    UsersFileError,
    check_password,
    divert_reasons,
    hash_password,
    load_users,
)

SNAPSHOT: dict[str, Any] = {
    "state": "WAIT",
    "packml_state": "Execute",
    "packml_state_number": 6,
    "unit_mode_number": 1,
    "recipe": "potato",
    "belt": {"v_mm_s": 199.5, "s_mm": 1000.0, "set_mm_s": 200.0, "range_mm_s": [50.0, 500.0]},
    "bundles": False,
    "oee": {
        "availability": 0.8,
        "performance": 0.875,
        "quality": None,
        "oee": None,
        "planned_s": 100.0,
        "run_s": 80.0,
        "processed": 0,
        "good": 0,
        "period_s": 3600.0,
    },
    "production": {
        "processed": 7,
        "defective": 2,
        "diverted": 3,
        "diverted_by_reason": {"missed": 2, "uninspected": 1, "too_long": 1},
    },
    "defect_classes": {
        "dent": {"treated": 1, "missed": 1, "ignored": 0},
        "dark_spot": {"treated": 5, "missed": 0, "ignored": 2},
    },
    "defects": {"seen": 9, "treated": 6, "missed": 1, "ignored": 2},
    "alarms": {
        "shown": [
            {
                "id": 1002,
                "code": "guard_open",
                "severity": "high",
                "state": "unack_active",
                "message": "guard door open",
                "raised_at_s": 1_766_000_100.0,
            },
            {
                "id": 2001,
                "code": "cycles_lost",
                "severity": "medium",
                "state": "unack_cleared",
                "message": "3 scan(s) did not run",
                "raised_at_s": 1_766_000_000.0,
            },
        ]
    },
}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class FakeCell:
    """The control socket's handler as the daemon's: Start is refused while Stopped."""

    def __init__(self) -> None:
        self.seen: list[Command] = []

    def __call__(self, command: Command) -> Mapping[str, Any]:
        self.seen.append(command)
        if command.name is CommandName.START:
            return {"ok": False, "error": "start refused in STOPPED: reset first"}
        if command.name is CommandName.RECIPE_LOAD and command.recipe == "broken":
            return {"ok": False, "error": "recipe refused", "errors": ["belt.speed_mm_s = -3"]}
        if command.name is CommandName.RECIPE_LOAD:
            return {"ok": True, "recipe": command.recipe, "applies": "from the next object"}
        if command.name is CommandName.MODE:
            return {"ok": True, "state": f"mode {command.mode}"}
        if command.name is CommandName.SPEED:
            assert command.mm_s is not None
            if command.mm_s > 500.0:
                return {"ok": False, "error": f"speed {command.mm_s:g} mm/s outside [50, 500]"}
            return {"ok": True, "state": "EXECUTE"}
        if command.name is CommandName.BUNDLES:
            return {"ok": True, "bundles": command.on}
        if command.name is CommandName.ACK:
            return {"ok": True, "acknowledged": [{"id": 2001, "state": "normal"}]}
        return {"ok": True, "state": "IDLE"}


@pytest.fixture
def server(tmp_path: Path) -> Iterator[tuple[OpcUaServer, FakeCell, list[str]]]:
    cell = FakeCell()
    refused: list[str] = []
    srv = OpcUaServer(
        "127.0.0.1",
        free_port(),
        "cell1",
        lambda: SNAPSHOT,
        cell,
        users={"operator": hash_password("s3cret", rounds=1000)},
        pki_dir=tmp_path / "pki",
        on_login_refused=refused.append,
    )
    srv.start()
    yield srv, cell, refused
    srv.stop()


async def client_cert(tmp: Path) -> tuple[Path, Path]:
    key, cert = tmp / "client-key.pem", tmp / "client-cert.der"
    await cert_gen.setup_self_signed_certificate(
        key, cert, "urn:test:client", "localhost",
        [ExtendedKeyUsageOID.CLIENT_AUTH], {"commonName": "test client"},
    )  # fmt: skip
    return key, cert


async def secure(url: str, tmp: Path, user: str, password: str) -> Client:
    key, cert = await client_cert(tmp)
    c = Client(url)
    c.application_uri = "urn:test:client"
    c.set_user(user)
    c.set_password(password)
    await c.set_security(
        SecurityPolicyBasic256Sha256,
        str(cert),
        str(key),
        mode=ua.MessageSecurityMode.SignAndEncrypt,
    )
    return c


async def node(c: Client, *path: str) -> Any:
    idx = await c.get_namespace_index(NAMESPACE)
    return await c.nodes.objects.get_child([f"{idx}:{p}" for p in ("cell1", *path)])


def test_anonymous_reads_the_packtags_and_may_not_write_or_command(
    server: tuple[OpcUaServer, FakeCell, list[str]],
) -> None:
    srv, cell, _ = server

    async def go() -> None:
        async with Client(srv.endpoint) as c:
            assert await (await node(c, "Status", "StateCurrent")).read_value() == 6
            assert await (await node(c, "Status", "UnitModeCurrent")).read_value() == 1
            assert await (await node(c, "Status", "MachSpeed")).read_value() == 200.0
            assert await (await node(c, "Status", "CurMachSpeed")).read_value() == 199.5
            name = await (await node(c, "Status", "StateCurrentName")).read_value()
            assert name == "Execute (WAIT)"
            assert await (await node(c, "Admin", "ProdProcessedCount")).read_value() == 7
            assert await (await node(c, "Admin", "ProdDefectiveCount")).read_value() == 2
            assert await (await node(c, "Admin", "AlarmExtent")).read_value() == 1
            assert await (await node(c, "Admin", "WarningExtent")).read_value() == 1
            assert await (await node(c, "Admin", "ProdDivertedCount")).read_value() == 3
            # per reason: the recipe's codes always, in their order, then any other
            reasons = await (await node(c, "Admin", "DivertReason", "Name")).read_value()
            assert reasons == ["uninspected", "missed", "too_long"]
            counts = await (await node(c, "Admin", "DivertReason", "Count")).read_value()
            assert counts == [1, 2, 1]
            names = await (await node(c, "Admin", "DefectClass", "Name")).read_value()
            assert names == ["dark_spot", "dent"]
            missed = await (await node(c, "Admin", "DefectClass", "Missed")).read_value()
            assert missed == [0, 1]
            assert await (await node(c, "Admin", "Alarm", "ID")).read_value() == [1002]
            assert await (await node(c, "Admin", "Alarm", "Value")).read_value() == [800]
            assert await (await node(c, "Admin", "Warning", "ID")).read_value() == [2001]
            assert await (await node(c, "Admin", "Warning", "Value")).read_value() == [500]
            msg = await (await node(c, "Admin", "Warning", "Message")).read_value()
            assert msg == ["3 scan(s) did not run"]
            when = await (await node(c, "Admin", "Warning", "DateTime")).read_value()
            assert when[0].timestamp() == 1_766_000_000.0
            # OEE: a term with nothing to divide by is NaN
            assert await (await node(c, "Admin", "OEE", "Availability")).read_value() == 0.8
            assert await (await node(c, "Admin", "OEE", "Performance")).read_value() == 0.875
            assert math.isnan(await (await node(c, "Admin", "OEE", "Quality")).read_value())
            assert await (await node(c, "Admin", "OEE", "Period")).read_value() == 3600.0
            # Status.Parameter: PackMLDescriptorDataType (ID, Name, Unit, Value)
            await c.load_data_type_definitions()
            params = await (await node(c, "Status", "Parameter")).read_value()
            assert [(p.ID, p.Name, p.Unit, p.Value) for p in params] == [
                (1, "BeltSpeedSetpoint", "mm/s", 200.0),
                (2, "CaptureBundles", "", 0.0),
                (3, "BeltSpeedMin", "mm/s", 50.0),
                (4, "BeltSpeedMax", "mm/s", 500.0),
            ]
            # the command values follow the status until a user writes them
            assert await (await node(c, "Command", "MachSpeed")).read_value() == 200.0
            assert await (await node(c, "Command", "RecipeName")).read_value() == "potato"
            for name in ("MachSpeed", "UnitMode", "Parameter", "CntrlCmd", "CmdChangeRequest"):
                with pytest.raises(ua.UaStatusCodeError, match="BadUserAccessDenied"):
                    value = await (await node(c, "Command", name)).read_data_value()
                    await (await node(c, "Command", name)).write_value(value.Value)
            state = await node(c, "Status", "StateCurrent")
            with pytest.raises(ua.UaStatusCodeError, match="BadUserAccessDenied"):
                await state.write_value(ua.Variant(2, ua.VariantType.Int32))
            cmd = await node(c, "Command")
            execute = await node(c, "Command", "Execute")
            with pytest.raises(ua.UaStatusCodeError, match="BadUserAccessDenied"):
                await cmd.call_method(execute, ua.Variant(1, ua.VariantType.Int32))

    asyncio.run(go())
    assert cell.seen == []


def test_a_user_commands_over_sign_and_encrypt_with_the_same_refusals(
    server: tuple[OpcUaServer, FakeCell, list[str]], tmp_path: Path
) -> None:
    srv, cell, refused = server

    async def go() -> None:
        c = await secure(srv.endpoint, tmp_path, "operator", "s3cret")
        async with c:
            cmd = await node(c, "Command")
            execute = await node(c, "Command", "Execute")
            i32 = ua.VariantType.Int32
            assert await cmd.call_method(execute, ua.Variant(1, i32)) == [True, "IDLE"]
            assert await cmd.call_method(execute, ua.Variant(2, i32)) == [
                False,
                "start refused in STOPPED: reset first",
            ]
            assert await cmd.call_method(execute, ua.Variant(10, i32)) == [
                False,
                "CntrlCmd 10 is not a command of this cell",
            ]
            admin = await node(c, "Admin")
            ack = await node(c, "Admin", "AcknowledgeAlarm")
            got = await admin.call_method(ack, ua.Variant("2001", ua.VariantType.String))
            assert got == [True, "2001 normal"]
            assert await (await node(c, "Command", "CntrlCmd")).read_value() == 1
            mode = await node(c, "Command", "SetUnitMode")
            assert await cmd.call_method(mode, ua.Variant(2, i32)) == [True, "mode maintenance"]
            assert await cmd.call_method(mode, ua.Variant(7, i32)) == [
                False,
                "UnitMode 7 is not a mode of this cell",
            ]
            load = await node(c, "Command", "LoadRecipe")
            s = ua.VariantType.String
            assert await cmd.call_method(load, ua.Variant("apple", s)) == [
                True,
                "recipe apple from the next object",
            ]
            assert await cmd.call_method(load, ua.Variant("broken", s)) == [
                False,
                "recipe refused: belt.speed_mm_s = -3",
            ]
            assert (await cmd.call_method(load, ua.Variant("../etc/x", s)))[0] is False
            # PackML's handshake: CntrlCmd, then CmdChangeRequest; the answer in CmdResult
            cntrl = await node(c, "Command", "CntrlCmd")
            change = await node(c, "Command", "CmdChangeRequest")
            result = await node(c, "Command", "CmdResult")
            await cntrl.write_value(ua.Variant(2, i32))
            await change.write_value(ua.Variant(True, ua.VariantType.Boolean))
            for _ in range(100):
                if await result.read_value():
                    break
                await asyncio.sleep(0.05)
            assert await result.read_value() == "refused: start refused in STOPPED: reset first"
            assert await change.read_value() is False
            state = await node(c, "Status", "StateCurrent")
            with pytest.raises(ua.UaStatusCodeError, match=r"BadNotWritable|BadUserAccessDenied"):
                await state.write_value(ua.Variant(6, i32))

    asyncio.run(go())
    assert [x.name for x in cell.seen] == [
        "reset", "start", "ack", "mode", "recipe_load", "recipe_load", "start",
    ]  # fmt: skip
    assert refused == []


def test_a_user_on_the_unencrypted_endpoint_may_not_command(
    server: tuple[OpcUaServer, FakeCell, list[str]],
) -> None:
    srv, cell, _ = server

    async def go() -> None:
        c = Client(srv.endpoint)
        c.set_user("operator")
        c.set_password("s3cret")
        async with c:
            cmd = await node(c, "Command")
            execute = await node(c, "Command", "Execute")
            with pytest.raises(ua.UaStatusCodeError, match="BadUserAccessDenied"):
                await cmd.call_method(execute, ua.Variant(1, ua.VariantType.Int32))

    asyncio.run(go())
    assert cell.seen == []


def test_a_wrong_password_is_refused_and_reported(
    server: tuple[OpcUaServer, FakeCell, list[str]], tmp_path: Path
) -> None:
    srv, _, refused = server

    async def go() -> None:
        c = await secure(srv.endpoint, tmp_path, "operator", "wrong")
        with pytest.raises(ua.UaStatusCodeError, match="BadUserAccessDenied"):
            await c.connect()

    asyncio.run(go())
    assert refused == ["operator"]


def test_users_file(tmp_path: Path) -> None:
    f = tmp_path / "users"
    f.write_text(f"# operators\noperator:{hash_password('pw', rounds=1000)}\n\n")
    users = load_users(f)
    assert check_password("pw", users["operator"]) and not check_password("px", users["operator"])
    f.write_text("operator:plain\n")
    with pytest.raises(UsersFileError, match=r"users:1: must be name:pbkdf2_sha256"):
        load_users(f)
    with pytest.raises(UsersFileError, match="cannot read"):
        load_users(tmp_path / "none")


def test_a_change_request_takes_the_values_written_since_the_last(
    server: tuple[OpcUaServer, FakeCell, list[str]], tmp_path: Path
) -> None:
    """PackML's Command tags: MachSpeed, UnitMode, RecipeName, Parameter and CntrlCmd
    written by a user are taken when CmdChangeRequest is set true (in that order), each
    as the cellctl command would be, with its refusal word for word."""
    srv, cell, _ = server

    async def go() -> None:
        c = await secure(srv.endpoint, tmp_path, "operator", "s3cret")
        async with c:
            await c.load_data_type_definitions()
            i32, dbl, b = ua.VariantType.Int32, ua.VariantType.Double, ua.VariantType.Boolean
            change = await node(c, "Command", "CmdChangeRequest")
            result = await node(c, "Command", "CmdResult")

            async def request() -> str:
                await change.write_value(ua.Variant(True, b))
                for _ in range(100):
                    if not await change.read_value():
                        got = str(await result.read_value())
                        if got:
                            return got
                    await asyncio.sleep(0.05)
                raise AssertionError("no answer in CmdResult")

            speed = await node(c, "Command", "MachSpeed")
            cntrl = await node(c, "Command", "CntrlCmd")
            await speed.write_value(ua.Variant(320.0, dbl))
            await cntrl.write_value(ua.Variant(1, i32))
            assert await request() == "ok: MachSpeed 320 mm/s (EXECUTE); ok: IDLE"
            # the same value written again is a new command
            await cntrl.write_value(ua.Variant(1, i32))
            assert await request() == "ok: IDLE"
            await speed.write_value(ua.Variant(900.0, dbl))
            assert await request() == "refused: speed 900 mm/s outside [50, 500]"
            for _ in range(50):  # refused: the command value follows the status again
                if await speed.read_value() == 200.0:
                    break
                await asyncio.sleep(0.05)
            assert await speed.read_value() == 200.0
            assert await request() == (
                "refused: no command value was written before CmdChangeRequest"
            )
            await (await node(c, "Command", "UnitMode")).write_value(ua.Variant(7, i32))
            await (await node(c, "Command", "RecipeName")).write_value(
                ua.Variant("broken", ua.VariantType.String)
            )
            assert await request() == (
                "refused: UnitMode 7 is not a mode of this cell; "
                "refused: recipe refused: belt.speed_mm_s = -3"
            )
            # Parameters: the entries that differ from Status.Parameter are taken
            params = await (await node(c, "Status", "Parameter")).read_value()
            by_id = {p.ID: p for p in params}
            by_id[1].Value = 250.0
            by_id[2].Value = 1.0
            by_id[3].Value = 10.0
            extra = ua.PackMLDescriptorDataType(9, "Nothing", "", 1.0)  # type: ignore[attr-defined]
            command_params = await node(c, "Command", "Parameter")
            await command_params.write_value(
                ua.Variant([*by_id.values(), extra], ua.VariantType.ExtensionObject)
            )
            assert await request() == (
                "ok: MachSpeed 250 mm/s (EXECUTE); ok: CaptureBundles on; "
                "refused: Parameter 3 BeltSpeedMin is read-only; "
                "refused: Parameter 9 is not a parameter of this cell"
            )
            method = await node(c, "Command", "SetMachSpeed")
            cmd = await node(c, "Command")
            assert await cmd.call_method(method, ua.Variant(300.0, dbl)) == [
                True,
                "MachSpeed 300 mm/s (EXECUTE)",
            ]
            assert await cmd.call_method(method, ua.Variant(600.0, dbl)) == [
                False,
                "speed 600 mm/s outside [50, 500]",
            ]

    asyncio.run(go())
    taken = [(x.name.value, x.mm_s, x.mode, x.recipe, x.on) for x in cell.seen]
    # who asked is recorded with the command: the user of the request, not of a method call
    assert [x.user for x in cell.seen] == [*["operator@opcua"] * 7, None, None]
    assert taken == [
        ("speed", 320.0, None, None, None),
        ("reset", None, None, None, None),
        ("reset", None, None, None, None),
        ("speed", 900.0, None, None, None),
        ("recipe_load", None, None, "broken", None),
        ("speed", 250.0, None, None, None),
        ("bundles", None, None, None, True),
        ("speed", 300.0, None, None, None),
        ("speed", 600.0, None, None, None),
    ]


def test_diverted_counts_per_reason_have_a_fixed_order_and_are_empty_when_unknown() -> None:
    assert divert_reasons({"diverted": 4}) == ([], [])  # no breakdown: no entries, no zeros
    assert divert_reasons({"diverted_by_reason": {}}) == (["uninspected", "missed"], [0, 0])
    assert divert_reasons({"diverted_by_reason": {"missed": 5}}) == (
        ["uninspected", "missed"], [0, 5]
    )  # fmt: skip
