"""The compiled build of the cyclic hot path, used only while it matches the sources.

The modules that run every 2 ms cycle (CANopen master and frames, the cell logic and
its trajectory, the scheduler, and sim_hw's nodes and plant) are plain, fully typed
Python. ``controller native build`` (:mod:`harness.native_build`, which lists them)
compiles them to C extensions with mypyc (the compiler mypy ships) into
``build/native/`` beside the packages, and writes a manifest with the SHA-256 of every
source file the compiled code depends on: the compiled modules and every project
module they import, directly or not. This module is the loader: it reads the
manifest, so it names no module of the packages above it.
The compiled code does the same thing as the source: a lockstep run gives the same
``trace.log`` byte for byte (``tests/lockstep/test_native.py``).

At import, the packages that hold compiled modules put the build's directory in front
of their ``__path__`` (:func:`extend`), so the extensions are found before the
sources. That happens only if the manifest matches this interpreter and each of those
files is unchanged since the build; otherwise the sources run, with a warning that
names the changed file. Nothing is compiled next to the sources, so an edited file is
never shadowed by an old extension.

``CELL_NATIVE`` chooses: unset or ``auto`` uses the build when it is fresh; ``0``
never uses it; ``1`` requires it (an import fails with the reason otherwise, which is
what CI sets). ``CELL_NATIVE_DIR`` moves the build directory.
"""

from __future__ import annotations

import hashlib
import importlib.machinery
import importlib.util
import json
import os
import sys
import sysconfig
import warnings
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Final

ROOT: Final = Path(__file__).resolve().parent.parent
"""The folder that holds the ``controller``, ``drivers`` and ``sim_hw`` packages."""
GROUP: Final = "cellnative"
"""Name of the shared library of the compiled modules (``cellnative__mypyc``)."""
MANIFEST: Final = "manifest.json"
FORMAT: Final = 1
ENV_MODE: Final = "CELL_NATIVE"
ENV_DIR: Final = "CELL_NATIVE_DIR"


@dataclass(frozen=True)
class NativeStatus:
    """Whether this process runs the compiled modules, and why not if it does not."""

    active: bool
    reason: str
    """Empty when active; otherwise why the sources run (not built, stale, off, ...)."""
    directory: Path

    def as_dict(self) -> dict[str, object]:
        return {"active": self.active, "reason": self.reason, "directory": str(self.directory)}


def native_dir() -> Path:
    """Where the build is kept: ``$CELL_NATIVE_DIR``; else ``build/native`` in a source
    checkout (beside ``pyproject.toml``), or ``cell-native`` in the environment's prefix
    for an installed copy (``pip install .``)."""
    env = os.environ.get(ENV_DIR, "")
    if env:
        return Path(env)
    if (ROOT / "pyproject.toml").is_file():
        return ROOT / "build" / "native"
    return Path(sys.prefix) / "cell-native"


def file_hashes(files: Iterable[str], root: Path = ROOT) -> dict[str, str]:
    """SHA-256 of each file (relative to ``root``; empty for a file that is not there)."""
    out: dict[str, str] = {}
    for f in files:
        p = root / f
        out[f] = hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else ""
    return out


def interpreter() -> dict[str, str]:
    """The interpreter a build is for (its version and ABI tag)."""
    return {"python": sys.version, "soabi": str(sysconfig.get_config_var("SOABI"))}


def _ext_suffix() -> str:
    return importlib.machinery.EXTENSION_SUFFIXES[0]


def check(directory: Path, root: Path = ROOT) -> str:
    """Why the build in ``directory`` cannot be used for the sources in ``root``.

    Returns an empty string when it can: the manifest names this interpreter, every
    compiled module and the group library are there, and none of the files the build
    depends on (:func:`source_files` at build time) was changed or removed since.
    """
    path = directory / MANIFEST
    if not path.is_file():
        return f"not built ({directory} has no {MANIFEST}; run `controller native build`)"
    try:
        man = json.loads(path.read_text())
        fmt = man["format"]
        interp = dict(man["interpreter"])
        modules = [str(m) for m in man["modules"]]
        sources = dict(man["sources"])
    except (OSError, ValueError, KeyError, TypeError) as err:
        return f"{path}: unreadable manifest ({err}); run `controller native build`"
    if fmt != FORMAT:
        return f"{path}: manifest format {fmt}, this code reads {FORMAT}; rebuild"
    if interp != interpreter():
        return f"built for another interpreter ({interp.get('python', '?')}); rebuild"
    suffix = _ext_suffix()
    needed = [directory / f"{GROUP}__mypyc{suffix}"]
    needed += [directory / (m.removesuffix(".py") + suffix) for m in modules]
    for p in needed:
        if not p.is_file():
            return f"{p} is missing; rebuild"
    now = file_hashes(sources, root)
    for f in sorted(sources):
        if not now[f]:
            return f"stale: {f} was removed since the build; rebuild"
        if now[f] != sources[f]:
            return f"stale: {f} changed since the build; rebuild (`controller native build`)"
    return ""


_status: NativeStatus | None = None


def _load_group(directory: Path) -> None:
    name = f"{GROUP}__mypyc"
    if name in sys.modules:
        return
    spec = importlib.util.spec_from_file_location(name, directory / f"{name}{_ext_suffix()}")
    if spec is None or spec.loader is None:
        raise ImportError(f"cannot load {name} from {directory}")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)


def status() -> NativeStatus:
    """Decide once per process whether the compiled modules are used (see module doc).

    Raises:
        ImportError: ``CELL_NATIVE=1`` and the build cannot be used (the reason is in
            the message).
    """
    global _status
    if _status is not None:
        return _status
    directory = native_dir()
    mode = os.environ.get(ENV_MODE, "auto").strip().lower() or "auto"
    if mode not in ("auto", "0", "1"):
        raise ImportError(f"{ENV_MODE}={mode!r}: must be 0, 1 or auto")
    if mode == "0":
        _status = NativeStatus(False, f"switched off ({ENV_MODE}=0)", directory)
        return _status
    reason = check(directory)
    if not reason:
        try:
            _load_group(directory)
        except ImportError as err:
            reason = f"cannot load the build: {err}"
    if reason and mode == "1":
        raise ImportError(f"{ENV_MODE}=1 but the compiled modules cannot be used: {reason}")
    if reason and (directory / MANIFEST).is_file():
        warnings.warn(
            f"compiled modules not used, the sources run instead: {reason}",
            RuntimeWarning,
            stacklevel=2,
        )
    _status = NativeStatus(not reason, reason, directory)
    return _status


def extend(path: Iterable[str], name: str) -> list[str]:
    """A package's ``__path__`` with the build's folder for it in front, when active."""
    out = list(path)
    st = status()
    if st.active:
        d = st.directory.joinpath(*name.split("."))
        if d.is_dir():
            out.insert(0, str(d))
    return out


__all__ = [
    "NativeStatus",
    "check",
    "extend",
    "file_hashes",
    "interpreter",
    "native_dir",
    "status",
]
