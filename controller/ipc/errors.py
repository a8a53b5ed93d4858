"""Errors of the shared-memory transport.

They are raised at set-up time only (create, attach, wrong sizes) or by the
decoders on the side that is not the scan. The scan-side write and poll calls
return a status (``False``, ``-1``, ``None``) instead of raising.
"""

from __future__ import annotations


class IpcError(Exception):
    """Base class of the errors of :mod:`controller.ipc`."""


class LayoutMismatchError(IpcError):
    """A shared block was made by a build with another layout or record schema.

    The message names the block, what it holds and what this build expects, e.g.
    ``ring 'cell-events': layout version 2, this build reads version 1``.
    """


class RecordError(IpcError, ValueError):
    """A record does not decode: unknown tag, wrong size, bad value or checksum."""
