"""The OPC UA server: PackTags after OPC 30050 (PackML), served by the operations process.

It runs in a thread of the operations process (its own asyncio loop), never in the
scan process: it reads the snapshot the operations loop publishes (the same one
``cellctl status`` and the metrics read) and sends commands through the same
:class:`~controller.ops.control.CellHandler` as the control socket, so a command has
the same result and the same refusal, word for word, as with ``cellctl``.

Address space (namespace :data:`NAMESPACE`, under ``Objects/<cell name>``)::

    Status/StateCurrent         Int32    PackML state number (Stopped 2, Execute 6, ...)
    Status/StateCurrentName     String   its name, and the cell's own state in brackets
    Status/UnitModeCurrent      Int32    1 production, 2 maintenance, 3 manual
    Status/MachSpeed            Double   the belt speed setpoint, mm/s
    Status/CurMachSpeed         Double   the belt speed now (measured), mm/s
    Status/Parameter            PackMLDescriptorDataType[]  (ID, Name, Unit, Value):
                                         :data:`PARAMETERS`
    Status/RecipeCurrent        String
    Admin/ProdProcessedCount    Int32    objects that left the cell (done + uninspected)
    Admin/ProdDefectiveCount    Int32    of those, uninspected or with a missed defect
    Admin/DefectsSeen, DefectsTreated, DefectsMissed, DefectsIgnored   Int32
    Admin/ProdDivertedCount     Int32    objects the diverter pushed off the line
    Admin/DivertReason/Name, Count   arrays: the diverted objects per reason, one entry
                                         per code of :data:`DIVERT_REASONS` in that order
                                         (then any other code, sorted); empty while the
                                         snapshot has no ``production.diverted_by_reason``
    Admin/DefectClass/Name, Treated, Missed, Ignored   arrays, one entry per class
    Admin/AlarmExtent           Int32    alarms shown (active or unacknowledged)
    Admin/Alarm/ID, Value, Message, Category, State, DateTime   arrays, one entry per
                                         alarm (Value: OPC UA severity 1-1000,
                                         Category: the alarm's code)
    Admin/WarningExtent, Admin/Warning/...   the same for the warnings (2001-2999)
    Admin/OEE/Availability, Performance, Quality, OEE   Double (0-1; NaN: nothing to
                                         divide by), PlannedTime, RunTime, Period (s)
    Admin/AcknowledgeAlarm(ID: String) -> (Ok: Boolean, Text: String)
    Command/UnitMode            Int32    | what a user wrote of these since the last
    Command/RecipeName          String   | request is taken when CmdChangeRequest is
    Command/MachSpeed           Double   | set true, in this order (CntrlCmd: PackML
    Command/Parameter           PackMLDescriptorDataType[]  | numbers); unwritten,
    Command/CntrlCmd            Int32    | they follow Status
    Command/CmdChangeRequest    Boolean  written true by a user: the values are taken,
                                         CmdResult is emptied, the request is false
                                         again, and CmdResult says how
    Command/CmdResult           String   ``ok: TEXT`` or ``refused: REASON`` per value
                                         taken, joined by ``; ``
    Command/Execute(CntrlCmd: Int32) -> (Ok: Boolean, Text: String)
    Command/SetUnitMode(UnitMode: Int32) -> (Ok, Text)    1 production, 2 maintenance, 3 manual
    Command/LoadRecipe(Name: String) -> (Ok, Text)        as ``cellctl recipe load NAME``
    Command/SetMachSpeed(MachSpeed: Double) -> (Ok, Text) as ``cellctl speed MM_S``

Security. Anonymous clients read and subscribe only: a write or a method call is
refused (``BadUserAccessDenied``) on every endpoint; only the command variables
are writable at all. Commands and acknowledgements
need a user of the users' file (``ops.opcua_users``: ``name:pbkdf2_sha256$rounds$salt$hash``
lines, :func:`hash_password`) on the Basic256Sha256 Sign&Encrypt endpoint, whose
certificate the server generates on its first start (``ops.opcua_pki_dir``); the
unencrypted endpoint takes no command from anyone. A wrong password is refused and
reported through ``on_login_refused`` (the daemon records it).
"""

from __future__ import annotations

import asyncio
import contextlib
import contextvars
import dataclasses
import hashlib
import hmac
import logging
import math
import os
import secrets
import socket
import threading
import time
from collections.abc import Callable, Mapping
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Final

from asyncua import Server, ua
from asyncua.common.callback import CallbackType, ServerItemCallback
from asyncua.common.structures104 import load_custom_struct, new_struct, new_struct_field
from asyncua.crypto import cert_gen
from asyncua.crypto.permission_rules import USER_TYPES, SimpleRoleRuleset, User, UserRole
from asyncua.crypto.security_policies import SecurityPolicyNone
from asyncua.server.user_managers import UserManager
from cryptography.x509.oid import ExtendedKeyUsageOID

from controller.configuration.recipe import DivertWhen
from controller.ops.control import RECIPE_NAME_RE, Command, CommandName

log = logging.getLogger("controller.opcua")

NAMESPACE: Final = "urn:cell-controller:packtags"
UPDATE_S: Final = 0.1
"""How often the variables follow the snapshot (the status block is published every
housekeeping cycle, 100 ms by default)."""
CNTRL_CMD: Final[dict[int, CommandName]] = {
    1: CommandName.RESET,
    2: CommandName.START,
    3: CommandName.STOP,
    4: CommandName.HOLD,
    5: CommandName.UNHOLD,
    8: CommandName.ABORT,
    9: CommandName.CLEAR,
}
"""PackML CntrlCmd numbers (OPC 30050) and the cellctl command each one is."""
UNIT_MODES: Final[dict[int, str]] = {1: "production", 2: "maintenance", 3: "manual"}
"""PackML unit mode numbers (``UnitModeCurrent``) and cellctl's names."""
PBKDF2_ROUNDS: Final = 200_000
PARAMETERS: Final[tuple[tuple[int, str, str, bool], ...]] = (
    (1, "BeltSpeedSetpoint", "mm/s", True),
    (2, "CaptureBundles", "", True),
    (3, "BeltSpeedMin", "mm/s", False),
    (4, "BeltSpeedMax", "mm/s", False),
)
"""``Status.Parameter`` / ``Command.Parameter``: (ID, Name, Unit, writable). 1: the
belt speed setpoint (as ``MachSpeed``, ``cellctl speed``); 2: capture bundles, 1 on
0 off (``cellctl bundles``); 3, 4: the setpoint's range under the running recipe."""
DIVERT_REASONS: Final[tuple[str, ...]] = tuple(w.value for w in DivertWhen)
"""``Admin.DivertReason.Name``: the recipe's ``sorting.divert`` codes, always all of them
and in this order, so that an index means the same reason on every cell."""
WARNING_IDS: Final = range(2000, 3000)
"""Alarm numbers that are warnings (``Admin.Warning``); the others are ``Admin.Alarm``."""

_BY: contextvars.ContextVar[str | None] = contextvars.ContextVar("opcua_user", default=None)
"""The user whose change request is being taken (recorded with its commands)."""
_WRITE: Final = ua.NodeId(ua.Int32(ua.ObjectIds.WriteRequest_Encoding_DefaultBinary))
_CALL: Final = ua.NodeId(ua.Int32(ua.ObjectIds.CallRequest_Encoding_DefaultBinary))
_READ_ONLY: Final = frozenset(ua.NodeId(ua.Int32(t)) for t in USER_TYPES) - {_WRITE, _CALL}
_WITH_CALLS: Final = _READ_ONLY | {_CALL, _WRITE}

Handler = Callable[[Command], Mapping[str, Any]]


def hash_password(password: str, rounds: int = PBKDF2_ROUNDS) -> str:
    """The users' file form of ``password``: ``pbkdf2_sha256$ROUNDS$SALT$HASH`` (hex)."""
    salt = secrets.token_bytes(16)
    digest = hashlib.pbkdf2_hmac("sha256", password.encode(), salt, rounds)
    return f"pbkdf2_sha256${rounds}${salt.hex()}${digest.hex()}"


def check_password(password: str, stored: str) -> bool:
    try:
        scheme, rounds, salt, digest = stored.split("$")
        if scheme != "pbkdf2_sha256":
            return False
        got = hashlib.pbkdf2_hmac("sha256", password.encode(), bytes.fromhex(salt), int(rounds))
    except ValueError:
        return False
    return hmac.compare_digest(got.hex(), digest)


class UsersFileError(ValueError):
    """The users' file cannot be read or has a bad line."""


def load_users(path: str | Path) -> dict[str, str]:
    """``name:hash`` lines (``#`` comments, blank lines) -> {name: hash}."""
    users: dict[str, str] = {}
    try:
        text = Path(path).read_text()
    except OSError as exc:
        raise UsersFileError(f"{path}: cannot read the OPC UA users: {exc.strerror}") from None
    for n, line in enumerate(text.splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        name, sep, stored = line.partition(":")
        if not sep or not name or not stored.startswith("pbkdf2_sha256$"):
            raise UsersFileError(f"{path}:{n}: must be name:pbkdf2_sha256$rounds$salt$hash")
        users[name] = stored
    return users


class _Users(UserManager):
    """Anonymous: read only; a user of the file with the right password: commands."""

    def __init__(self, users: Mapping[str, str], refused: Callable[[str], None]) -> None:
        self.users = dict(users)
        self.refused = refused

    def get_user(
        self, iserver: Any, username: str | None = None, password: str | None = None,
        certificate: Any = None,
    ) -> User | None:  # fmt: skip
        if username is None:
            return User(role=UserRole.Anonymous)
        stored = self.users.get(username)
        if stored is None or password is None or not check_password(password, stored):
            self.refused(username)
            return None
        return User(role=UserRole.User, name=username)


class _Rules(SimpleRoleRuleset):
    """Who may do what on one endpoint: anonymous clients read only; users call the
    command methods and write the two command variables (every other variable is not
    writable) where ``commands`` (the encrypted endpoint)."""

    def __init__(self, commands: bool) -> None:
        super().__init__()
        self.commands = commands

    def check_validity(self, user: User, action_type_id: ua.NodeId, body: Any) -> bool:
        if user.role is UserRole.User and self.commands:
            return action_type_id in _WITH_CALLS
        return action_type_id in _READ_ONLY


class OpcUaServer:
    """The PackTags server in its own thread.

    Args:
        host, port: where to listen (``ops.opcua_host``, ``ops.opcua_port``).
        name: the cell's name (the object under ``Objects``).
        source: the latest snapshot (``SnapshotBox.latest``).
        handler: the control socket's handler (the same commands, the same refusals).
        users: {name: password hash}; empty: anonymous read-only, no encrypted endpoint.
        pki_dir: where the certificate and key are kept (made on the first start).
        on_login_refused: called with the user name of a refused login.
    """

    def __init__(
        self,
        host: str,
        port: int,
        name: str,
        source: Callable[[], Mapping[str, Any]],
        handler: Handler,
        users: Mapping[str, str] | None = None,
        pki_dir: str | Path | None = None,
        on_login_refused: Callable[[str], None] | None = None,
    ) -> None:
        self.host = host
        self.port = port
        self.name = name
        self.source = source
        self.handler = handler
        self.users = dict(users or {})
        self.pki_dir = Path(pki_dir) if pki_dir else None
        self.on_login_refused = on_login_refused
        self.endpoint = f"opc.tcp://{_url_host(host)}:{port}/cell-controller/"
        # asyncua says a lot at INFO (every connection, every listen); the journal gets
        # its warnings and errors, and this module's own lines.
        quiet = logging.getLogger("asyncua")
        if quiet.getEffectiveLevel() < logging.WARNING:
            quiet.setLevel(logging.WARNING)
        self._thread: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._started = threading.Event()
        self._error: BaseException | None = None
        self._nodes: dict[str, Any] = {}
        self._command_task: asyncio.Task[None] | None = None
        self._last: dict[str, Any] = {}
        self._written: set[str] = set()
        """Command values a client wrote since the last change request."""
        self._taking = False
        self._request_user: str | None = None
        self._command_keys: dict[Any, str] = {}
        self._descriptor: Any = None
        self.updates = 0

    # -- life cycle (the operations loop's thread) -----------------------------------

    def start(self, wait: bool = True, timeout_s: float = 120.0) -> None:
        """Start serving; with ``wait``, until it serves (raise ``RuntimeError`` when it
        cannot). Without, return at once: building the address space takes seconds
        (asyncua's standard nodes), which the caller's loop must not wait for; a failure
        is then logged from the server's thread."""
        self._thread = threading.Thread(target=self._run, name="opcua", daemon=True)
        self._thread.start()
        if not wait:
            return
        if not self._started.wait(timeout_s):
            raise RuntimeError(f"the OPC UA server did not start within {timeout_s} s")
        if self._error is not None:
            raise RuntimeError(f"OPC UA server on {self.endpoint}: {self._error}")

    @property
    def serving(self) -> bool:
        return self._started.is_set() and self._error is None

    def stop(self, timeout_s: float = 3.0) -> None:
        loop, stop = self._loop, self._stop
        if loop is not None and stop is not None:
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(stop.set)
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None

    # -- the server thread -------------------------------------------------------------

    def _run(self) -> None:
        try:
            asyncio.run(self._serve())
        except BaseException as exc:  # said by start(wait=True), and logged
            log.error("OPC UA server on %s failed: %s", self.endpoint, exc)
            if not self._started.is_set():
                self._error = exc
                self._started.set()

    async def _serve(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        refused = self.on_login_refused or (lambda name: None)
        server = Server(user_manager=_Users(self.users, refused))
        await server.init()
        server.set_endpoint(self.endpoint)
        server.set_server_name(f"cell-controller {self.name}")
        uri = f"urn:cell-controller:{self.name}"
        await server.set_application_uri(uri)
        policies = [ua.SecurityPolicyType.NoSecurity]
        if self.users:
            await self._certificate(server, uri)
            policies.append(ua.SecurityPolicyType.Basic256Sha256_SignAndEncrypt)
        server.set_security_policy(policies, permission_ruleset=_Rules(commands=True))
        tokens: list[type] = [ua.AnonymousIdentityToken]
        if self.users:
            tokens.append(ua.UserNameIdentityToken)
        server.set_identity_tokens(tokens)
        idx = await server.register_namespace(NAMESPACE)
        await self._build(server, idx)
        await self._update()
        async with server:
            # The unencrypted endpoint takes no command from anyone (asyncua 2.1 keeps
            # one factory per endpoint; its ruleset is asked on every request).
            for factory in server._policies:
                if factory.cls is SecurityPolicyNone:
                    factory.permission_ruleset = _Rules(commands=False)
            log.info("OPC UA serving on %s", self.endpoint)
            self._started.set()
            while not self._stop.is_set():
                try:
                    await self._update()
                except Exception:
                    log.exception("OPC UA update failed")
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(self._stop.wait(), UPDATE_S)

    async def _certificate(self, server: Server, uri: str) -> None:
        pki = self.pki_dir or Path(".")
        pki.mkdir(parents=True, exist_ok=True, mode=0o700)
        key, cert = pki / "opcua-server-key.pem", pki / "opcua-server-cert.der"
        await cert_gen.setup_self_signed_certificate(
            key,
            cert,
            uri,
            socket.gethostname(),
            [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH],
            {"commonName": f"cell-controller {self.name}"},
        )
        with contextlib.suppress(OSError):
            os.chmod(key, 0o600)
        await server.load_certificate(str(cert))
        await server.load_private_key(str(key))

    async def _build(self, server: Server, idx: int) -> None:
        descriptor, _ = await new_struct(
            server,
            idx,
            "PackMLDescriptorDataType",
            [
                new_struct_field("ID", ua.VariantType.Int32),
                new_struct_field("Name", ua.VariantType.String),
                new_struct_field("Unit", ua.VariantType.String),
                new_struct_field("Value", ua.VariantType.Float),
            ],
        )
        self._descriptor = await load_custom_struct(descriptor)
        cell = await server.nodes.objects.add_object(idx, self.name)
        status = await cell.add_object(idx, "Status")
        admin = await cell.add_object(idx, "Admin")
        alarm = await admin.add_object(idx, "Alarm")
        warning = await admin.add_object(idx, "Warning")
        classes = await admin.add_object(idx, "DefectClass")
        diverts = await admin.add_object(idx, "DivertReason")
        oee = await admin.add_object(idx, "OEE")
        command = await cell.add_object(idx, "Command")
        vt = ua.VariantType
        spec: list[tuple[Any, str, Any, ua.VariantType]] = [
            (status, "StateCurrent", 0, vt.Int32),
            (status, "StateCurrentName", "", vt.String),
            (status, "UnitModeCurrent", 0, vt.Int32),
            (status, "MachSpeed", 0.0, vt.Double),
            (status, "CurMachSpeed", 0.0, vt.Double),
            (status, "RecipeCurrent", "", vt.String),
            (admin, "ProdProcessedCount", 0, vt.Int32),
            (admin, "ProdDefectiveCount", 0, vt.Int32),
            (admin, "DefectsSeen", 0, vt.Int32),
            (admin, "DefectsTreated", 0, vt.Int32),
            (admin, "DefectsMissed", 0, vt.Int32),
            (admin, "DefectsIgnored", 0, vt.Int32),
            (admin, "ProdDivertedCount", 0, vt.Int32),
            (admin, "AlarmExtent", 0, vt.Int32),
            (admin, "WarningExtent", 0, vt.Int32),
            (classes, "Name", [], vt.String),
            (classes, "Treated", [], vt.Int32),
            (classes, "Missed", [], vt.Int32),
            (classes, "Ignored", [], vt.Int32),
            (diverts, "Name", [], vt.String),
            (diverts, "Count", [], vt.Int32),
            (oee, "Availability", math.nan, vt.Double),
            (oee, "Performance", math.nan, vt.Double),
            (oee, "Quality", math.nan, vt.Double),
            (oee, "OEE", math.nan, vt.Double),
            (oee, "PlannedTime", 0.0, vt.Double),
            (oee, "RunTime", 0.0, vt.Double),
            (oee, "Period", 0.0, vt.Double),
            (command, "UnitMode", 0, vt.Int32),
            (command, "RecipeName", "", vt.String),
            (command, "MachSpeed", 0.0, vt.Double),
            (command, "CntrlCmd", 0, vt.Int32),
            (command, "CmdChangeRequest", False, vt.Boolean),
            (command, "CmdResult", "", vt.String),
        ]
        for group in (alarm, warning):
            spec += [
                (group, "ID", [], vt.Int32),
                (group, "Value", [], vt.Int32),
                (group, "Message", [], vt.String),
                (group, "Category", [], vt.String),
                (group, "State", [], vt.String),
                (group, "DateTime", [], vt.DateTime),
            ]
        prefix = {
            alarm: "Alarm.",
            warning: "Warning.",
            classes: "DefectClass.",
            diverts: "DivertReason.",
            oee: "OEE.",
            command: "Command.",
        }
        for parent, name, value, kind in spec:
            key = prefix.get(parent, "") + name
            self._nodes[key] = await parent.add_variable(idx, name, ua.Variant(value, kind))
        for parent, key in ((status, "Parameter"), (command, "Command.Parameter")):
            self._nodes[key] = await parent.add_variable(
                idx,
                "Parameter",
                ua.Variant(self._parameters({}), vt.ExtensionObject),
                datatype=descriptor.nodeid,
            )
        # PackML's handshake: a user writes the command values, then CmdChangeRequest
        for name in (*COMMAND_VALUES, "CmdChangeRequest"):
            await self._nodes[f"Command.{name}"].set_writable()
        self._command_keys = {self._nodes[f"Command.{k}"].nodeid: k for k in COMMAND_VALUES}
        server.subscribe_server_callback(CallbackType.PostWrite, self._written_by_client)
        i32, text, ok, dbl = vt.Int32, vt.String, vt.Boolean, vt.Double
        await command.add_method(idx, "Execute", self._execute, [i32], [ok, text])
        await command.add_method(idx, "SetUnitMode", self._unit_mode, [i32], [ok, text])
        await command.add_method(idx, "LoadRecipe", self._load_recipe, [text], [ok, text])
        await command.add_method(idx, "SetMachSpeed", self._mach_speed, [dbl], [ok, text])
        await admin.add_method(idx, "AcknowledgeAlarm", self._acknowledge, [text], [ok, text])

    def _parameters(self, snap: Mapping[str, Any]) -> list[Any]:
        """``Status.Parameter`` of a snapshot: :data:`PARAMETERS` with their values."""
        belt = snap.get("belt") or {}
        lo, hi = ([*list(belt.get("range_mm_s") or []), 0.0, 0.0])[:2]
        values = {
            1: float(belt.get("set_mm_s", 0.0)),
            2: 1.0 if snap.get("bundles") else 0.0,
            3: float(lo),
            4: float(hi),
        }
        return [self._descriptor(i, name, unit, values[i]) for i, name, unit, _ in PARAMETERS]

    async def _set(self, key: str, value: Any, kind: ua.VariantType) -> None:
        last = self._last.get(key, self)
        if last == value or (isinstance(value, float) and math.isnan(value) and last != last):
            return
        self._last[key] = value
        await self._nodes[key].write_value(ua.Variant(value, kind))

    async def _update(self) -> None:
        await self._handshake()
        snap = self.source() or {}
        vt = ua.VariantType
        self.updates += 1
        if not snap:
            return
        defects = snap.get("defects", {})
        belt = snap.get("belt", {})
        await self._set("StateCurrent", int(snap.get("packml_state_number", 0)), vt.Int32)
        await self._set(
            "StateCurrentName",
            f"{snap.get('packml_state', '')} ({snap.get('state', '')})",
            vt.String,
        )
        mode = int(snap.get("unit_mode_number", 0))
        speed = float(belt.get("set_mm_s", 0.0))
        recipe = str(snap.get("recipe", ""))
        await self._set("UnitModeCurrent", mode, vt.Int32)
        await self._set("MachSpeed", speed, vt.Double)
        await self._set("CurMachSpeed", float(belt.get("v_mm_s", 0.0)), vt.Double)
        await self._set("RecipeCurrent", recipe, vt.String)
        parameters = self._parameters(snap)
        await self._set("Parameter", parameters, vt.ExtensionObject)
        # The command values follow the status until a user writes them.
        for key, value, kind in (
            ("UnitMode", mode, vt.Int32),
            ("MachSpeed", speed, vt.Double),
            ("RecipeName", recipe, vt.String),
            ("Parameter", parameters, vt.ExtensionObject),
        ):
            if key not in self._written and not self._taking:
                await self._set(f"Command.{key}", value, kind)
        production = snap.get("production", {})
        await self._set("ProdProcessedCount", int(production.get("processed", 0)), vt.Int32)
        await self._set("ProdDefectiveCount", int(production.get("defective", 0)), vt.Int32)
        await self._set("ProdDivertedCount", int(production.get("diverted", 0)), vt.Int32)
        names, counts = divert_reasons(production)
        await self._set("DivertReason.Name", names, vt.String)
        await self._set("DivertReason.Count", counts, vt.Int32)
        per_class = dict(snap.get("defect_classes") or {})
        names = sorted(per_class)
        await self._set("DefectClass.Name", names, vt.String)
        for key in ("Treated", "Missed", "Ignored"):
            values = [int(per_class[n].get(key.lower(), 0)) for n in names]
            await self._set(f"DefectClass.{key}", values, vt.Int32)
        for key, name in (
            ("seen", "DefectsSeen"),
            ("treated", "DefectsTreated"),
            ("missed", "DefectsMissed"),
            ("ignored", "DefectsIgnored"),
        ):
            await self._set(name, int(defects.get(key, 0)), vt.Int32)
        shown = list((snap.get("alarms") or {}).get("shown", []))
        warnings = [a for a in shown if int(a["id"]) in WARNING_IDS]
        alarms = [a for a in shown if int(a["id"]) not in WARNING_IDS]
        for group, items in (("Alarm", alarms), ("Warning", warnings)):
            await self._set(f"{group}Extent", len(items), vt.Int32)
            await self._set(f"{group}.ID", [int(a["id"]) for a in items], vt.Int32)
            await self._set(f"{group}.Value", [_severity(a) for a in items], vt.Int32)
            await self._set(f"{group}.Message", [str(a["message"]) for a in items], vt.String)
            await self._set(f"{group}.Category", [str(a["code"]) for a in items], vt.String)
            await self._set(f"{group}.State", [str(a["state"]) for a in items], vt.String)
            times = [datetime.fromtimestamp(float(a["raised_at_s"]), UTC) for a in items]
            await self._set(f"{group}.DateTime", times, vt.DateTime)
        oee = snap.get("oee") or {}
        for key, name in (
            ("availability", "Availability"),
            ("performance", "Performance"),
            ("quality", "Quality"),
            ("oee", "OEE"),
            ("planned_s", "PlannedTime"),
            ("run_s", "RunTime"),
            ("period_s", "Period"),
        ):
            term = oee.get(key)
            await self._set(f"OEE.{name}", math.nan if term is None else float(term), vt.Double)

    # -- commands (a user on the encrypted endpoint) -------------------------------------

    def _written_by_client(self, event: ServerItemCallback, dispatcher: Any) -> None:
        """After every write: which command values a client wrote (even the value they
        had), so that a change request takes exactly those."""
        if not event.is_external:
            return
        results = list(event.response_params or [])
        request = self._nodes["Command.CmdChangeRequest"].nodeid
        for i, wv in enumerate(event.request_params.NodesToWrite):
            if i < len(results) and not results[i].is_good():
                continue
            key = self._command_keys.get(wv.NodeId)
            if key is not None:
                self._written.add(key)
            elif wv.NodeId == request:
                self._request_user = getattr(event.user, "name", None)

    async def _handshake(self) -> None:
        """A ``CmdChangeRequest`` written true: the command values a user wrote since
        the last request are taken (in a task, the variables go on following the
        snapshot) in the order UnitMode, RecipeName, MachSpeed, Parameter, CntrlCmd;
        the request is set back to false and the answers put in ``CmdResult``."""
        if self._command_task is not None and not self._command_task.done():
            return
        if not await self._nodes["Command.CmdChangeRequest"].read_value():
            return
        written, self._written = self._written, set()
        values = {k: await self._nodes[f"Command.{k}"].read_value() for k in written}
        self._taking = True
        # CmdResult empty first, then the request false: a client that sees the request
        # false reads either nothing yet or this request's answer.
        await self._nodes["Command.CmdResult"].write_value(ua.Variant("", ua.VariantType.String))
        change = self._nodes["Command.CmdChangeRequest"]
        await change.write_value(ua.Variant(False, ua.VariantType.Boolean))

        user = self._request_user

        async def run() -> None:
            _BY.set(user)
            try:
                answers = await self._take(values)
            finally:
                self._taking = False
                for k in values:  # what a user wrote goes: the value follows Status again
                    self._last.pop(f"Command.{k}", None)
            if not answers:
                answers = [(False, "no command value was written before CmdChangeRequest")]
            result = "; ".join(f"{'ok' if ok else 'refused'}: {text}" for ok, text in answers)
            answer = ua.Variant(result, ua.VariantType.String)
            await self._nodes["Command.CmdResult"].write_value(answer)

        self._command_task = asyncio.create_task(run())

    async def _take(self, values: Mapping[str, Any]) -> list[tuple[bool, str]]:
        answers: list[tuple[bool, str]] = []
        if "UnitMode" in values:
            answers.append(await self._set_mode(int(values["UnitMode"])))
        if "RecipeName" in values:
            answers.append(await self._recipe(str(values["RecipeName"] or "")))
        if "MachSpeed" in values:
            answers.append(await self._speed(float(values["MachSpeed"])))
        if "Parameter" in values:
            answers.extend(await self._set_parameters(values["Parameter"] or []))
        if "CntrlCmd" in values:
            answers.append(await self._command(int(values["CntrlCmd"])))
        return answers

    async def _set_parameters(self, entries: list[Any]) -> list[tuple[bool, str]]:
        """The ``Command.Parameter`` entries whose value differs from the status's."""
        now = {p.ID: p.Value for p in self._parameters(self.source() or {})}
        known = {i: (name, writable) for i, name, _, writable in PARAMETERS}
        answers: list[tuple[bool, str]] = []
        for entry in entries:
            pid, value = int(getattr(entry, "ID", -1)), float(getattr(entry, "Value", 0.0))
            if pid not in known:
                answers.append((False, f"Parameter {pid} is not a parameter of this cell"))
                continue
            if math.isclose(value, now[pid], rel_tol=1e-6, abs_tol=1e-6):
                continue
            name, writable = known[pid]
            if not writable:
                answers.append((False, f"Parameter {pid} {name} is read-only"))
            elif pid == 1:
                answers.append(await self._speed(value))
            else:
                reply = await self._ask(Command(CommandName.BUNDLES, on=value != 0.0))
                ok = bool(reply.get("ok"))
                answers.append((ok, f"{name} {'on' if value else 'off'}" if ok else _text(reply)))
        return answers

    async def _command(self, number: int) -> tuple[bool, str]:
        name = CNTRL_CMD.get(number)
        if name is None:
            return False, f"CntrlCmd {number} is not a command of this cell"
        reply = await self._ask(Command(name))
        return bool(reply.get("ok")), _text(reply)

    async def _set_mode(self, number: int) -> tuple[bool, str]:
        name = UNIT_MODES.get(number)
        if name is None:
            return False, f"UnitMode {number} is not a mode of this cell"
        reply = await self._ask(Command(CommandName.MODE, mode=name))
        return bool(reply.get("ok")), _text(reply)

    async def _speed(self, mm_s: float) -> tuple[bool, str]:
        if not math.isfinite(mm_s):
            return False, "MachSpeed must be a finite number (mm/s)"
        reply = await self._ask(Command(CommandName.SPEED, mm_s=mm_s))
        if reply.get("ok"):
            return True, f"MachSpeed {mm_s:g} mm/s ({_text(reply)})"
        return False, _text(reply)

    async def _recipe(self, recipe: str) -> tuple[bool, str]:
        if not RECIPE_NAME_RE.match(recipe) or ".." in recipe:
            return False, "recipe name must be 1-64 letters, digits, '_', '.' or '-'"
        reply = await self._ask(Command(CommandName.RECIPE_LOAD, recipe=recipe))
        if not reply.get("ok") and reply.get("errors"):
            return False, f"{reply.get('error')}: " + "; ".join(reply["errors"])
        return bool(reply.get("ok")), _text(reply)

    async def _execute(self, parent: Any, cmd: ua.Variant) -> list[ua.Variant]:
        number = int(cmd.Value)
        ok, text = await self._command(number)
        if ok:
            cntrl = self._nodes["Command.CntrlCmd"]
            await cntrl.write_value(ua.Variant(number, ua.VariantType.Int32))
        return _answer(ok, text)

    async def _unit_mode(self, parent: Any, mode: ua.Variant) -> list[ua.Variant]:
        return _answer(*await self._set_mode(int(mode.Value)))

    async def _load_recipe(self, parent: Any, name: ua.Variant) -> list[ua.Variant]:
        return _answer(*await self._recipe(str(name.Value or "")))

    async def _mach_speed(self, parent: Any, mm_s: ua.Variant) -> list[ua.Variant]:
        return _answer(*await self._speed(float(mm_s.Value)))

    async def _acknowledge(self, parent: Any, which: ua.Variant) -> list[ua.Variant]:
        alarm = str(which.Value or "").strip().lower()
        if not alarm or len(alarm) > 32 or not all(c.isalnum() or c == "_" for c in alarm):
            return _answer(False, "ack needs an alarm number, code or 'all'")
        reply = await self._ask(Command(CommandName.ACK, alarm=alarm))
        return _answer(bool(reply.get("ok")), _text(reply))

    async def _ask(self, command: Command) -> Mapping[str, Any]:
        loop = asyncio.get_running_loop()
        t0 = time.monotonic()
        user = _BY.get()
        if user:  # recorded with the command: "start by operator@opcua: accepted"
            command = dataclasses.replace(command, user=f"{user[:24]}@opcua")
        reply = await loop.run_in_executor(None, self.handler, command)
        log.info(
            "OPC UA command %s: %s (%.3f s)", command.name, reply.get("ok"), time.monotonic() - t0
        )
        return reply


COMMAND_VALUES: Final = ("UnitMode", "RecipeName", "MachSpeed", "Parameter", "CntrlCmd")
"""The ``Command`` values a change request takes, in this order."""


def divert_reasons(production: Mapping[str, Any]) -> tuple[list[str], list[int]]:
    """``Admin.DivertReason``'s names and counts from the snapshot's ``production``
    block: every code of :data:`DIVERT_REASONS` (0 when none), then any other code
    given, sorted; both empty when the block has no ``diverted_by_reason``."""
    given = production.get("diverted_by_reason")
    if not isinstance(given, Mapping):
        return [], []
    names = [*DIVERT_REASONS, *sorted(str(k) for k in given if k not in DIVERT_REASONS)]
    return names, [int(given.get(n, 0)) for n in names]


def _severity(alarm: Mapping[str, Any]) -> int:
    return {"high": 800, "medium": 500, "low": 200}.get(str(alarm.get("severity")), 0)


def _text(reply: Mapping[str, Any]) -> str:
    if reply.get("ok"):
        if "state" in reply:
            return str(reply["state"])
        if "recipe" in reply:
            return f"recipe {reply['recipe']} {reply.get('applies', '')}".strip()
        acked = reply.get("acknowledged")
        if isinstance(acked, list):
            return ", ".join(f"{a.get('id')} {a.get('state')}" for a in acked)
        return "ok"
    return str(reply.get("error", "refused"))


def _answer(ok: bool, text: str) -> list[ua.Variant]:
    return [ua.Variant(ok, ua.VariantType.Boolean), ua.Variant(text, ua.VariantType.String)]


def _url_host(host: str) -> str:
    return f"[{host}]" if ":" in host else host


def main(argv: list[str] | None = None) -> int:
    """``python -m controller.ops.opcua hash``: a users' file line for a password read
    from stdin (``name:`` is prefixed with ``--user NAME``)."""
    import argparse
    import getpass
    import sys

    parser = argparse.ArgumentParser(prog="python -m controller.ops.opcua")
    sub = parser.add_subparsers(dest="command", required=True)
    h = sub.add_parser("hash", help="print a users' file line for a password")
    h.add_argument("--user", required=True)
    args = parser.parse_args(argv)
    if args.command == "hash":
        password = getpass.getpass() if sys.stdin.isatty() else sys.stdin.readline().rstrip("\n")
        print(f"{args.user}:{hash_password(password)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
