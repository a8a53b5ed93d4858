"""``controller run`` start-up: one instance only, and every check that needs no bus
before the bus is opened (a second instance used to reset and configure the nodes of
a producing cell)."""

from __future__ import annotations

import argparse
import fcntl
import os
import shutil
import socket
import stat
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from controller.ops import daemon

ROOT = Path(__file__).resolve().parents[2]


class BusTouchedError(Exception):
    pass


@pytest.fixture
def bus_calls(monkeypatch: pytest.MonkeyPatch) -> Iterator[list[Any]]:
    """Replaces the scan process, which opens the bus: any attempt to start it is
    recorded and fails the start-up."""
    calls: list[Any] = []

    def start_scan(self: daemon.Daemon) -> None:
        calls.append(self.cell.bus)
        raise BusTouchedError("the bus was opened")

    monkeypatch.setattr(daemon.Daemon, "start_scan", start_scan)
    yield calls


def project(tmp_path: Path, edits: dict[str, str] | None = None) -> Path:
    cfg = tmp_path / "config"
    shutil.copytree(ROOT / "config" / "eds", cfg / "eds")
    text = (ROOT / "config" / "cell-one-gantry.yaml").read_text()
    for old, new in (edits or {}).items():
        assert old in text
        text = text.replace(old, new)
    (cfg / "cell.yaml").write_text(text)
    return cfg / "cell.yaml"


def args_for(
    tmp_path: Path, cell: Path, *extra: str, recipe: Path | None = None
) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    daemon.configure(parser)
    return parser.parse_args(
        [
            "--cell",
            str(cell),
            "--recipe",
            str(recipe or ROOT / "config" / "recipes" / "potato.yaml"),
            "--socket",
            str(tmp_path / "run" / "control.sock"),
            "--records",
            str(tmp_path / "records" / "production.sqlite"),
            "--bus-interface",
            "virtual",
            "--bus-channel",
            f"startup-{os.getpid()}",
            "--duration",
            "0.1",
            *extra,
        ]
    )


def test_second_instance_exits_before_the_bus(
    tmp_path: Path, bus_calls: list[Any], capsys: pytest.CaptureFixture[str]
) -> None:
    cell = project(tmp_path)
    lock = tmp_path / "run" / "controller.lock"
    lock.parent.mkdir(parents=True)
    # Another controller: a process holding the lock, its pid in the file.
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import fcntl, os, sys, time\n"
            f"fd = os.open({str(lock)!r}, os.O_RDWR | os.O_CREAT)\n"
            "fcntl.flock(fd, fcntl.LOCK_EX)\n"
            "os.write(fd, str(os.getpid()).encode())\n"
            "print('held', flush=True)\n"
            "time.sleep(60)\n",
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert holder.stdout is not None and holder.stdout.readline() == "held\n"
        code = daemon.run(args_for(tmp_path, cell))
    finally:
        holder.kill()
        holder.wait()
    err = capsys.readouterr().err
    assert code == 2
    assert err == f"controller: another controller holds {lock} (pid {holder.pid})\n"
    assert bus_calls == []
    assert not (tmp_path / "records").exists()  # not even the records were touched


def test_the_lock_path_is_a_cell_file_option(
    tmp_path: Path, bus_calls: list[Any], capsys: pytest.CaptureFixture[str]
) -> None:
    lock = tmp_path / "locks" / "cell.lock"
    cell = project(tmp_path, {'lock_path: ""': f"lock_path: {lock}"})
    lock.parent.mkdir()
    fd = os.open(lock, os.O_RDWR | os.O_CREAT)
    fcntl.flock(fd, fcntl.LOCK_EX)
    os.write(fd, b"4242\n")
    try:
        code = daemon.run(args_for(tmp_path, cell))
    finally:
        os.close(fd)
    assert code == 2
    assert capsys.readouterr().err == f"controller: another controller holds {lock} (pid 4242)\n"
    assert bus_calls == []


def test_the_lock_is_released_and_taken_again(
    tmp_path: Path, bus_calls: list[Any], capsys: pytest.CaptureFixture[str]
) -> None:
    cell = project(tmp_path)
    # The first start gets past every check, to the bus (replaced here: it fails).
    with pytest.raises(BusTouchedError):
        daemon.run(args_for(tmp_path, cell))
    assert len(bus_calls) == 1
    lock = tmp_path / "run" / "controller.lock"
    assert lock.read_text() == f"{os.getpid()}\n"
    assert stat.S_IMODE(lock.parent.stat().st_mode) == 0o750  # made as the socket folder
    with pytest.raises(BusTouchedError):
        daemon.run(args_for(tmp_path, cell))  # released at exit: no "another controller"
    assert len(bus_calls) == 2


def test_missing_socket_group(
    tmp_path: Path, bus_calls: list[Any], capsys: pytest.CaptureFixture[str]
) -> None:
    cell = project(tmp_path, {'socket_group: ""': "socket_group: no-such-group-zq"})
    assert daemon.run(args_for(tmp_path, cell)) == 2
    err = capsys.readouterr().err
    assert err == (
        f"controller: {tmp_path / 'run' / 'control.sock'}: socket group 'no-such-group-zq'"
        " does not exist\n"
    )
    assert bus_calls == []


def test_socket_folder_not_creatable(
    tmp_path: Path, bus_calls: list[Any], capsys: pytest.CaptureFixture[str]
) -> None:
    cell = project(
        tmp_path,
        {'lock_path: ""': f"lock_path: {tmp_path / 'x.lock'}"},
    )
    blocker = tmp_path / "file"
    blocker.write_text("")
    args = args_for(tmp_path, cell)
    args.socket = str(blocker / "run" / "control.sock")
    assert daemon.run(args) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"controller: {blocker / 'run'}: cannot create the socket directory: ")
    assert bus_calls == []


def test_another_controller_on_the_socket(
    tmp_path: Path, bus_calls: list[Any], capsys: pytest.CaptureFixture[str]
) -> None:
    cell = project(
        tmp_path,
        {'lock_path: ""': f"lock_path: {tmp_path / 'x.lock'}"},
    )
    path = tmp_path / "run" / "control.sock"
    path.parent.mkdir()
    listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    listener.bind(str(path))
    listener.listen(1)
    try:
        assert daemon.run(args_for(tmp_path, cell)) == 2
    finally:
        listener.close()
    assert capsys.readouterr().err == f"controller: {path}: another controller is listening on it\n"
    assert bus_calls == []


def test_metrics_port_in_use(
    tmp_path: Path, bus_calls: list[Any], capsys: pytest.CaptureFixture[str]
) -> None:
    busy = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    busy.bind(("127.0.0.1", 0))
    busy.listen(1)
    port = busy.getsockname()[1]
    cell = project(tmp_path, {"metrics_port: 0": f"metrics_port: {port}"})
    try:
        assert daemon.run(args_for(tmp_path, cell)) == 2
    finally:
        busy.close()
    err = capsys.readouterr().err
    assert err.startswith(
        f"controller: ops.metrics_port = {port}: cannot listen on 127.0.0.1:{port}: "
    )
    assert bus_calls == []


def test_records_database_not_openable(
    tmp_path: Path, bus_calls: list[Any], capsys: pytest.CaptureFixture[str]
) -> None:
    cell = project(tmp_path)
    args = args_for(tmp_path, cell)
    (tmp_path / "a-directory.sqlite").mkdir()
    args.records = str(tmp_path / "a-directory.sqlite")
    assert daemon.run(args) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"controller: {tmp_path / 'a-directory.sqlite'}: ")
    assert "Traceback" not in err
    assert bus_calls == []


def test_model_that_does_not_load(
    tmp_path: Path, bus_calls: list[Any], capsys: pytest.CaptureFixture[str]
) -> None:
    cell = project(tmp_path)
    recipe = tmp_path / "potato.yaml"
    text = (ROOT / "config" / "recipes" / "potato.yaml").read_text()
    pin = text.split("model_sha256: ", 1)[1][:64]
    wrong = ("1" if pin[0] == "0" else "0") + pin[1:]
    recipe.write_text(text.replace(pin, wrong))
    assert daemon.run(args_for(tmp_path, cell, recipe=recipe)) == 2
    err = capsys.readouterr().err
    assert f"{recipe}: vision.model_sha256 = " in err
    assert "differs from the pinned" in err
    assert bus_calls == []


def test_mqtt_credentials_not_readable(
    tmp_path: Path, bus_calls: list[Any], capsys: pytest.CaptureFixture[str]
) -> None:
    cell = project(tmp_path)
    with cell.open("a") as f:
        f.write("\nmqtt:\n  host: 127.0.0.1\n  credentials_file: config/mqtt.cred\n")
    assert daemon.run(args_for(tmp_path, cell)) == 2
    err = capsys.readouterr().err
    assert "mqtt.credentials_file = config/mqtt.cred: cannot read the credentials" in err, err
    assert "Traceback" not in err
    assert bus_calls == []
