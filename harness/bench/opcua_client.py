"""A plant's OPC UA client of the cell: reads the PackTags at 10 Hz, commands by
PackML's handshake (``bench opcua``, the HIL test of the PackTags).

    python -m harness.bench.opcua_client --endpoint URL --work DIR --cell NAME
        --user NAME --password-file FILE [--seconds S] [--probe]

It makes its own client certificate in ``DIR``, connects as the user over
Basic256Sha256 Sign&Encrypt and prints one JSON line per event on stdout:

* with ``--probe`` first: what an anonymous write and method call got, and a login
  with a wrong password (``{"probe": {...}}``);
* ``{"reading": true}`` once the 10 Hz reads run;
* with ``--seconds S``: reads for S seconds, then ends; without: one command per
  stdin line (JSON) until ``{"end": true}``, each answered by a line
  ``{"answer": CMDRESULT}``: ``{"cntrl": N}`` (CntrlCmd), ``{"speed": MM_S}``
  (MachSpeed), ``{"parameter": [ID, VALUE]}`` (one entry of Command.Parameter), each
  then ``CmdChangeRequest = true`` and the wait for ``CmdResult``;
* at the end ``{"tags": [...], "reads": [[t_s, values...], ...], "seconds": S}``.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import math
import sys
import time
from pathlib import Path
from typing import Any, Final

from asyncua import Client, ua
from asyncua.common.structures104 import load_custom_struct
from asyncua.crypto import cert_gen
from asyncua.crypto.security_policies import SecurityPolicyBasic256Sha256
from cryptography.x509.oid import ExtendedKeyUsageOID

from controller.ops.opcua import NAMESPACE

READ_PERIOD_S: Final = 0.1
REQUEST_TIMEOUT_S: Final = 30.0
"""A loaded 2-core machine answers slowly at times: a request that takes long is
waited for, not taken as a lost connection (asyncua's default is 4 s)."""
TAGS: Final = (
    ("Status", "StateCurrent"),
    ("Status", "UnitModeCurrent"),
    ("Status", "MachSpeed"),
    ("Status", "CurMachSpeed"),
    ("Status", "RecipeCurrent"),
    ("Status", "Parameter"),
    ("Admin", "ProdProcessedCount"),
    ("Admin", "ProdDefectiveCount"),
    ("Admin", "ProdDivertedCount"),
    ("Admin", "DefectsSeen"),
    ("Admin", "DefectsTreated"),
    ("Admin", "DefectsMissed"),
    ("Admin", "DefectsIgnored"),
    ("Admin", "DefectClass", "Name"),
    ("Admin", "DefectClass", "Treated"),
    ("Admin", "DefectClass", "Missed"),
    ("Admin", "DefectClass", "Ignored"),
    ("Admin", "AlarmExtent"),
    ("Admin", "Alarm", "ID"),
    ("Admin", "WarningExtent"),
    ("Admin", "Warning", "ID"),
    ("Admin", "OEE", "Availability"),
    ("Admin", "OEE", "Performance"),
    ("Admin", "OEE", "Quality"),
    ("Admin", "OEE", "OEE"),
)
"""What every 10 Hz read takes (one Read request)."""
CONNECT_TRIES: Final = 240
"""Every 0.5 s: the server builds its address space for seconds after the daemon starts."""


def _plain(value: Any) -> Any:
    """A read value as JSON: NaN as None, structures as [ID, Name, Unit, Value]."""
    if isinstance(value, float):
        return None if math.isnan(value) else value
    if isinstance(value, list):
        return [_plain(v) for v in value]
    if hasattr(value, "ID") and hasattr(value, "Value"):
        return [value.ID, value.Name, value.Unit, round(float(value.Value), 3)]
    return value


class PlantClient:
    def __init__(self, args: argparse.Namespace) -> None:
        self.args = args
        self.work = Path(args.work)
        self.password = Path(args.password_file).read_text().strip()
        self.reads: list[list[Any]] = []

    def say(self, item: dict[str, Any]) -> None:
        print(json.dumps(item), flush=True)

    async def tag(self, c: Client, *path: str) -> Any:
        idx = await c.get_namespace_index(NAMESPACE)
        return await c.nodes.objects.get_child([f"{idx}:{p}" for p in (self.args.cell, *path)])

    async def user_client(self, password: str) -> Client:
        key, cert = self.work / "client-key.pem", self.work / "client-cert.der"
        if not cert.exists():
            await cert_gen.setup_self_signed_certificate(
                key, cert, "urn:cell-controller:plant-client", "localhost",
                [ExtendedKeyUsageOID.CLIENT_AUTH], {"commonName": "plant client"},
            )  # fmt: skip
        c = Client(self.args.endpoint, timeout=REQUEST_TIMEOUT_S)
        c.application_uri = "urn:cell-controller:plant-client"
        c.set_user(self.args.user)
        c.set_password(password)
        await c.set_security(
            SecurityPolicyBasic256Sha256, str(cert), str(key),
            mode=ua.MessageSecurityMode.SignAndEncrypt,
        )  # fmt: skip
        return c

    async def wait_for_server(self) -> None:
        for _ in range(CONNECT_TRIES):
            anon = Client(self.args.endpoint, timeout=REQUEST_TIMEOUT_S)
            try:
                await anon.connect()
            except (TimeoutError, OSError, ua.UaError):
                await asyncio.sleep(0.5)
                continue
            await anon.disconnect()
            return
        raise RuntimeError(f"no OPC UA server on {self.args.endpoint}")

    async def probe(self) -> None:
        out: dict[str, str] = {}
        anon = Client(self.args.endpoint, timeout=REQUEST_TIMEOUT_S)
        async with anon:
            state = await self.tag(anon, "Status", "StateCurrent")
            speed = await self.tag(anon, "Command", "MachSpeed")
            command = await self.tag(anon, "Command")
            execute = await self.tag(anon, "Command", "Execute")
            for name, call in (
                ("anonymous_write_status", state.write_value(ua.Variant(6, ua.VariantType.Int32))),
                (
                    "anonymous_write_command",
                    speed.write_value(ua.Variant(300.0, ua.VariantType.Double)),
                ),
                (
                    "anonymous_call",
                    command.call_method(execute, ua.Variant(2, ua.VariantType.Int32)),
                ),
            ):
                try:
                    await call
                    out[name] = "accepted"
                except ua.UaStatusCodeError as exc:
                    out[name] = type(exc).__name__
        wrong = await self.user_client(self.password + "-wrong")
        try:
            await wrong.connect()
            out["wrong_password"] = "accepted"
            await wrong.disconnect()
        except ua.UaStatusCodeError as exc:
            out["wrong_password"] = type(exc).__name__
        self.say({"probe": out})

    async def run(self) -> int:
        await self.wait_for_server()
        if self.args.probe:
            await self.probe()
        c = await self.user_client(self.password)
        async with c:
            # Only the PackTags' structure (the whole type tree is hundreds of requests).
            idx = await c.get_namespace_index(NAMESPACE)
            await load_custom_struct(
                await c.nodes.base_structure_type.get_child(f"{idx}:PackMLDescriptorDataType")
            )
            nodes = [await self.tag(c, *t) for t in TAGS]
            stop = asyncio.Event()
            t0 = time.monotonic()

            async def poll() -> None:
                next_t = time.monotonic()
                while not stop.is_set():
                    values = await c.read_values(nodes)
                    self.reads.append(
                        [round(time.monotonic() - t0, 3), *[_plain(v) for v in values]]
                    )
                    next_t += READ_PERIOD_S
                    await asyncio.sleep(max(next_t - time.monotonic(), 0.0))

            poller = asyncio.create_task(poll())
            self.say({"reading": True})
            if self.args.seconds:
                await asyncio.sleep(self.args.seconds)
            else:
                await self.commands(c)
            stop.set()
            await poller
            seconds = time.monotonic() - t0
        self.say({"tags": [".".join(t) for t in TAGS], "reads": self.reads, "seconds": seconds})
        return 0

    async def commands(self, c: Client) -> None:
        loop = asyncio.get_running_loop()
        change = await self.tag(c, "Command", "CmdChangeRequest")
        result = await self.tag(c, "Command", "CmdResult")
        cntrl = await self.tag(c, "Command", "CntrlCmd")
        speed = await self.tag(c, "Command", "MachSpeed")
        params = await self.tag(c, "Command", "Parameter")
        while True:  # stdin read off the loop: the 10 Hz reads go on meanwhile
            line = await loop.run_in_executor(None, sys.stdin.readline)
            if not line:
                return
            cmd = json.loads(line)
            if cmd.get("end"):
                return
            if "cntrl" in cmd:
                await cntrl.write_value(ua.Variant(int(cmd["cntrl"]), ua.VariantType.Int32))
            elif "speed" in cmd:
                await speed.write_value(ua.Variant(float(cmd["speed"]), ua.VariantType.Double))
            elif "parameter" in cmd:
                pid, value = cmd["parameter"]
                entries = await params.read_value()
                for e in entries:
                    if pid == e.ID:
                        e.Value = float(value)
                await params.write_value(ua.Variant(entries, ua.VariantType.ExtensionObject))
            await change.write_value(ua.Variant(True, ua.VariantType.Boolean))
            answer = ""
            deadline = time.monotonic() + 30.0
            while time.monotonic() < deadline:
                if not await change.read_value():
                    answer = str(await result.read_value())
                    if answer:
                        break
                await asyncio.sleep(0.02)
            self.say({"answer": answer})


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m harness.bench.opcua_client")
    parser.add_argument("--endpoint", required=True)
    parser.add_argument("--work", required=True, help="folder for the client's certificate")
    parser.add_argument("--cell", required=True, help="the cell's name (its object)")
    parser.add_argument("--user", required=True)
    parser.add_argument("--password-file", required=True)
    parser.add_argument("--seconds", type=float, default=0.0, help="read this long, then end")
    parser.add_argument("--probe", action="store_true", help="anonymous and wrong-password tries")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.ERROR)  # asyncua's warnings about its own set-up
    return asyncio.run(PlantClient(args).run())


if __name__ == "__main__":
    raise SystemExit(main())
