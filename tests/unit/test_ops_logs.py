"""Structured log lines: one line per event, key=value or JSON, journald priorities."""

from __future__ import annotations

import io
import json
import logging
from collections.abc import Iterator

import pytest

from controller.ops.logs import log_event, setup_logging


@pytest.fixture(autouse=True)
def restore_root() -> Iterator[None]:
    root = logging.getLogger()
    handlers, level = list(root.handlers), root.level
    yield
    for h in list(root.handlers):
        root.removeHandler(h)
    for h in handlers:
        root.addHandler(h)
    root.setLevel(level)


def test_key_value_lines() -> None:
    out = io.StringIO()
    setup_logging("debug", stream=out, journald=False)
    log = logging.getLogger("controller.cell")
    log_event(log, logging.INFO, "state change", frm="idle", to="running", objects=3)
    log.warning('odd "value" = %s', "x y")
    line1, line2 = out.getvalue().splitlines()
    assert line1.startswith("ts=")
    assert line1.endswith(
        'level=info logger=controller.cell event="state change" frm=idle to=running objects=3'
    )
    assert 'level=warning logger=controller.cell event="odd \\"value\\" = x y"' in line2


def test_a_traceback_stays_on_one_line() -> None:
    out = io.StringIO()
    setup_logging("info", stream=out, journald=False)
    try:
        raise ValueError("bad\nthing")
    except ValueError:
        logging.getLogger("x").exception("it failed")
    lines = out.getvalue().splitlines()
    assert len(lines) == 1
    assert 'event="it failed"' in lines[0]
    assert "Traceback (most recent call last):\\n" in lines[0]
    assert "ValueError: bad\\nthing" in lines[0]


def test_json_lines_and_level_filter() -> None:
    out = io.StringIO()
    setup_logging("WARNING", fmt="json", stream=out, journald=False)
    log = logging.getLogger("controller.ops")
    log.info("hidden")
    log_event(log, logging.ERROR, "disk full", path="/var/lib/x", dropped=4)
    (line,) = out.getvalue().splitlines()
    data = json.loads(line)
    assert {k: data[k] for k in ("level", "logger", "event", "path", "dropped")} == {
        "level": "error",
        "logger": "controller.ops",
        "event": "disk full",
        "path": "/var/lib/x",
        "dropped": 4,
    }


def test_journald_prefixes_priority_and_drops_the_timestamp(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setenv("JOURNAL_STREAM", "8:12345")
    out = io.StringIO()
    setup_logging("debug", stream=out)
    log = logging.getLogger("c")
    log.debug("d")
    log.info("i")
    log.warning("w")
    log.error("e")
    log.critical("c")
    assert out.getvalue().splitlines() == [
        "<7>level=debug logger=c event=d",
        "<6>level=info logger=c event=i",
        "<4>level=warning logger=c event=w",
        "<3>level=error logger=c event=e",
        "<2>level=critical logger=c event=c",
    ]


def test_bad_level_or_format() -> None:
    with pytest.raises(ValueError, match="log level 'loud'"):
        setup_logging("loud")
    with pytest.raises(ValueError, match="log format 'xml'"):
        setup_logging("info", fmt="xml")
