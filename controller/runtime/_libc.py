"""The few libc calls the runtime needs that the ``os`` module does not offer.

Loaded lazily through ``ctypes`` with ``use_errno=True`` so callers can report
the errno of a refused call. On a system without a usable libc every accessor
returns ``None`` and the callers fall back or report the step as not applied.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
from collections.abc import Callable
from typing import Any

# <time.h> / <linux/time.h>
CLOCK_MONOTONIC = 1
TIMER_ABSTIME = 1

# <sys/mman.h>
MCL_CURRENT = 1
MCL_FUTURE = 2

# <linux/prctl.h>
PR_SET_TIMERSLACK = 29
PR_GET_TIMERSLACK = 30


class Timespec(ctypes.Structure):
    """``struct timespec``: seconds and nanoseconds."""

    _fields_ = (("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long))


@functools.cache
def libc() -> ctypes.CDLL | None:
    """The C library, or ``None`` if it cannot be loaded."""
    name = ctypes.util.find_library("c") or "libc.so.6"
    try:
        return ctypes.CDLL(name, use_errno=True)
    except OSError:
        return None


@functools.cache
def clock_nanosleep() -> Callable[[int, int, Any, Any], int] | None:
    """``int clock_nanosleep(clockid, flags, const timespec *req, timespec *rem)``.

    Returns the errno value directly (0 on success), as POSIX specifies. The
    call releases the interpreter lock while it sleeps (a ``CDLL`` function).
    """
    lib = libc()
    if lib is None or not hasattr(lib, "clock_nanosleep"):
        return None
    fn = lib.clock_nanosleep
    fn.argtypes = (ctypes.c_int, ctypes.c_int, ctypes.POINTER(Timespec), ctypes.c_void_p)
    fn.restype = ctypes.c_int
    typed: Callable[[int, int, Any, Any], int] = fn
    return typed


def errno_text(err: int) -> str:
    """``"EPERM (Operation not permitted)"`` for an errno value."""
    import errno
    import os

    return f"{errno.errorcode.get(err, str(err))} ({os.strerror(err)})"


# <malloc.h> (glibc)
M_TRIM_THRESHOLD = -1
M_MMAP_THRESHOLD = -3
KEEP_HEAP_MMAP_THRESHOLD = 32 * 1024 * 1024
"""glibc's largest mmap threshold on 64-bit: blocks below it come from the heap."""
KEEP_HEAP_TRIM_THRESHOLD = 256 * 1024 * 1024


def keep_heap() -> bool:
    """glibc: serve large blocks (images, point arrays) from the heap and keep freed
    memory for reuse instead of handing it back to the kernel.

    By default every block over 128 KiB is a fresh ``mmap`` whose pages the kernel must
    fault in and zero, until glibc's adaptive threshold has risen past the sizes in use;
    a process that allocates the same large arrays for every object pays that on its
    first objects. Fixing the thresholds up front removes the warm-up; the price is a
    resident size that stays at its peak. ``True`` when both settings were taken.
    """
    lib = libc()
    if lib is None or not hasattr(lib, "mallopt"):
        return False
    fn = lib.mallopt
    fn.argtypes = (ctypes.c_int, ctypes.c_int)
    fn.restype = ctypes.c_int
    a = fn(M_MMAP_THRESHOLD, KEEP_HEAP_MMAP_THRESHOLD)
    b = fn(M_TRIM_THRESHOLD, KEEP_HEAP_TRIM_THRESHOLD)
    return a == 1 and b == 1
