"""Structured log lines on stdout for journald: one line per event.

Each record becomes one line of ``key=value`` pairs (or one JSON object with
``fmt="json"``)::

    ts=2026-05-09T07:35:25.123Z level=info logger=cell event="state change" from=idle to=run

Values with spaces, quotes or ``=`` are double-quoted, and newlines (tracebacks)
are escaped, so an event never spans lines. Extra fields are passed as
``logger.info("state change", extra={"fields": {"from": "idle", "to": "running"}})``
or with :func:`log_event`.

Under systemd (``$JOURNAL_STREAM`` is set when stdout is the journal) each line is
prefixed with its syslog priority (``<3>`` error, ``<4>`` warning, ``<6>`` info,
``<7>`` debug) so that journald files it at the right level, and the timestamp is
left out (journald adds its own).
"""

from __future__ import annotations

import datetime
import json
import logging
import os
import sys
from collections.abc import Mapping
from typing import Any, TextIO

_PRIORITY = {
    logging.CRITICAL: 2,
    logging.ERROR: 3,
    logging.WARNING: 4,
    logging.INFO: 6,
    logging.DEBUG: 7,
}


def _priority(levelno: int) -> int:
    for level in (logging.CRITICAL, logging.ERROR, logging.WARNING, logging.INFO):
        if levelno >= level:
            return _PRIORITY[level]
    return 7


def _quote(value: Any) -> str:
    text = value if isinstance(value, str) else json.dumps(value, default=str)
    text = text.replace("\\", "\\\\").replace("\n", "\\n").replace("\r", "\\r")
    if text == "" or any(c in text for c in ' "=\t'):
        return '"' + text.replace('"', '\\"') + '"'
    return text


class StructuredFormatter(logging.Formatter):
    """Formats a record as one ``key=value`` (``fmt="kv"``) or JSON line."""

    def __init__(self, fmt: str = "kv", *, journald: bool = False, timestamps: bool = True):
        super().__init__()
        if fmt not in ("kv", "json"):
            raise ValueError(f"log format {fmt!r}: must be kv or json")
        self.fmt = fmt
        self.journald = journald
        self.timestamps = timestamps

    def fields_of(self, record: logging.LogRecord) -> dict[str, Any]:
        out: dict[str, Any] = {}
        if self.timestamps:
            ts = datetime.datetime.fromtimestamp(record.created, tz=datetime.UTC)
            out["ts"] = ts.strftime("%Y-%m-%dT%H:%M:%S.") + f"{ts.microsecond // 1000:03d}Z"
        out["level"] = record.levelname.lower()
        out["logger"] = record.name
        out["event"] = record.getMessage()
        extra = getattr(record, "fields", None)
        if isinstance(extra, Mapping):
            for k, v in extra.items():
                key = str(k).replace(" ", "_").replace("=", "_") or "_"
                if key in out:
                    key = f"field_{key}"
                out[key] = v
        if record.exc_info:
            out["exc"] = self.formatException(record.exc_info)
        elif record.exc_text:
            out["exc"] = record.exc_text
        return out

    def format(self, record: logging.LogRecord) -> str:
        fields = self.fields_of(record)
        if self.fmt == "json":
            line = json.dumps(fields, default=str, separators=(",", ":"))
        else:
            line = " ".join(f"{k}={_quote(v)}" for k, v in fields.items())
        if self.journald:
            line = f"<{_priority(record.levelno)}>{line}"
        return line


def setup_logging(
    level: str | int = "INFO",
    *,
    fmt: str = "kv",
    stream: TextIO | None = None,
    journald: bool | None = None,
) -> logging.Handler:
    """Send every log record to ``stream`` (stdout) as structured lines.

    Replaces the root logger's handlers; ``level`` is a name (``"debug"``) or a
    number. ``journald`` (default: whether ``$JOURNAL_STREAM`` is set) adds syslog
    priority prefixes and drops timestamps. Returns the installed handler.
    Raises ``ValueError`` for an unknown level or format.
    """
    if isinstance(level, str):
        lvl = logging.getLevelName(level.upper())
        if not isinstance(lvl, int):
            raise ValueError(f"log level {level!r}: must be debug, info, warning or error")
    else:
        lvl = level
    under_journal = bool(os.environ.get("JOURNAL_STREAM")) if journald is None else journald
    handler = logging.StreamHandler(stream if stream is not None else sys.stdout)
    handler.setFormatter(
        StructuredFormatter(fmt, journald=under_journal, timestamps=not under_journal)
    )
    root = logging.getLogger()
    for h in list(root.handlers):
        root.removeHandler(h)
    root.addHandler(handler)
    root.setLevel(lvl)
    logging.captureWarnings(True)
    return handler


def log_event(logger: logging.Logger, level: int, event: str, **fields: Any) -> None:
    """Log ``event`` with ``fields`` as key=value pairs: ``log_event(log, INFO,
    "recipe change", old="potato", new="apple")``."""
    if logger.isEnabledFor(level):
        logger.log(level, event, extra={"fields": fields})
