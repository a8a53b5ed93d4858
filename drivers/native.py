"""The compiled build of the cyclic hot path, used only while it matches the sources.

The modules that run every 2 ms cycle (CANopen master and frames, the cell logic and
its trajectory, the scheduler, and sim_hw's nodes and plant) are plain, fully typed
Python. ``controller native build`` compiles them to C extensions with mypyc (the
compiler mypy ships) into ``build/native/`` beside the packages, and writes a manifest
with the SHA-256 of every source file the compiled code depends on: the compiled
modules and every project module they import, directly or not.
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

import ast
import hashlib
import importlib.machinery
import importlib.util
import json
import os
import shutil
import subprocess
import sys
import sysconfig
import tempfile
import warnings
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Final

ROOT: Final = Path(__file__).resolve().parent.parent
"""The folder that holds the ``controller``, ``drivers`` and ``sim_hw`` packages."""
PACKAGES: Final = ("controller", "drivers", "harness", "sim_hw")
GROUP: Final = "cellnative"
"""Name of the shared library of the compiled modules (``cellnative__mypyc``)."""
MANIFEST: Final = "manifest.json"
FORMAT: Final = 1
ENV_MODE: Final = "CELL_NATIVE"
ENV_DIR: Final = "CELL_NATIVE_DIR"

MODULES: Final = (
    "controller/cell/approach.py",
    "controller/cell/controller.py",
    "controller/cell/events.py",
    "controller/cell/fieldbus_adapter.py",
    "controller/cell/intake.py",
    "controller/cell/io.py",
    "controller/cell/scan.py",
    "controller/cell/selection.py",
    "controller/cell/sequencer.py",
    "controller/cell/sorting.py",
    "controller/cell/statemachine.py",
    "controller/cell/tracking.py",
    "controller/cell/treating.py",
    "controller/frames.py",
    "controller/motion/trajectory.py",
    "controller/motion/treatment.py",
    "controller/runtime/scheduler.py",
    "controller/runtime/stats.py",
    "drivers/bus.py",
    "drivers/busload.py",
    "drivers/canopen/channels.py",
    "drivers/canopen/cia402.py",
    "drivers/canopen/emcy.py",
    "drivers/canopen/image.py",
    "drivers/canopen/layout.py",
    "drivers/canopen/link.py",
    "drivers/canopen/master.py",
    "drivers/canopen/objects.py",
    "drivers/canopen/sdo.py",
    "drivers/canopen/startup.py",
    "drivers/canopen/supervision.py",
    "drivers/lockstep.py",
    "drivers/units.py",
    "harness/lockstep.py",
    "harness/simulate.py",
    "sim_hw/cia402_device.py",
    "sim_hw/devices.py",
    "sim_hw/node.py",
    "sim_hw/objects.py",
    "sim_hw/plant.py",
)
"""Source files compiled, relative to :data:`ROOT` (the modules of the cycle)."""


class NativeBuildError(RuntimeError):
    """The compiled build could not be made or is required and cannot be used."""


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


def _module_file(name: str, root: Path) -> str | None:
    """The source file of project module ``name`` (relative to ``root``), if it is one."""
    parts = name.split(".")
    if parts[0] not in PACKAGES:
        return None
    base = root.joinpath(*parts)
    for cand in (base.with_suffix(".py"), base / "__init__.py"):
        if cand.is_file():
            return cand.relative_to(root).as_posix()
    return None


def _imports(path: Path, name: str) -> set[str]:
    """Modules ``path`` (module ``name``) imports anywhere in its body, absolute names."""
    tree = ast.parse(path.read_bytes(), str(path))
    is_pkg = path.name == "__init__.py"
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                pkg = name.split(".")
                if not is_pkg:
                    pkg = pkg[:-1]
                pkg = pkg[: len(pkg) - (node.level - 1)]
                base = ".".join([*pkg, base] if base else pkg)
            out.add(base)
            out.update(f"{base}.{a.name}" for a in node.names)  # names may be submodules
    return out


def source_files(modules: Iterable[str] = MODULES, root: Path = ROOT) -> list[str]:
    """The compiled modules and every project module they import, directly or not,
    with the packages on the way (relative to ``root``, sorted): the files whose
    change can change what the compiled code does."""
    todo = [m.removesuffix(".py").replace("/", ".") for m in modules]
    seen: set[str] = set()
    files: set[str] = set()
    while todo:
        name = todo.pop()
        if name in seen:
            continue
        seen.add(name)
        parts = name.split(".")
        todo.extend(".".join(parts[:i]) for i in range(1, len(parts)))  # parent packages
        f = _module_file(name, root)
        if f is None:
            continue
        files.add(f)
        todo.extend(_imports(root / f, name) - seen)
    return sorted(files)


def _hashes(files: Iterable[str], root: Path) -> dict[str, str]:
    out: dict[str, str] = {}
    for f in files:
        p = root / f
        out[f] = hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else ""
    return out


def source_hashes(modules: Iterable[str] = MODULES, root: Path = ROOT) -> dict[str, str]:
    """SHA-256 of each file of :func:`source_files`."""
    return _hashes(source_files(modules, root), root)


def _interpreter() -> dict[str, str]:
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
    if interp != _interpreter():
        return f"built for another interpreter ({interp.get('python', '?')}); rebuild"
    suffix = _ext_suffix()
    needed = [directory / f"{GROUP}__mypyc{suffix}"]
    needed += [directory / (m.removesuffix(".py") + suffix) for m in modules]
    for p in needed:
        if not p.is_file():
            return f"{p} is missing; rebuild"
    now = _hashes(sources, root)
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


_SETUP: Final = """
import sys
from setuptools import setup
from mypyc.build import mypycify
modules, out, temp, jobs = sys.argv[1].split(","), sys.argv[2], sys.argv[3], sys.argv[4]
# the packages' own mypy settings may not be at hand (an installed copy has no pyproject)
exts = mypycify(["--ignore-missing-imports", *modules], opt_level="3", debug_level="0",
                group_name="{group}", target_dir=temp + "/c", multi_file=True)
setup(name="{group}", ext_modules=exts, script_args=[
    "-q", "build_ext", "--build-lib", out, "--build-temp", temp + "/o", "-j", jobs])
"""


def build(directory: Path | None = None, jobs: int = 2, root: Path = ROOT) -> Path:
    """Compile :data:`MODULES` with mypyc into ``directory`` and write the manifest.

    The build goes to a temporary folder first and replaces ``directory`` only when it
    succeeded, so a failed build leaves the previous one (or none) in place. Needs mypy
    (the ``dev`` extra) and a C compiler with the Python headers.

    Raises:
        NativeBuildError: mypy is missing or the compiler failed (its output is in the
            message).
    """
    directory = directory or native_dir()
    if importlib.util.find_spec("mypyc") is None:
        raise NativeBuildError("mypyc is not installed: pip install -e '.[dev]' brings mypy")
    hashes = source_hashes(MODULES, root)
    directory.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=directory.parent, prefix=".native-") as tmp:
        out = Path(tmp) / "out"
        cmd = [
            sys.executable,
            "-c",
            _SETUP.format(group=GROUP),
            ",".join(MODULES),
            str(out),
            str(Path(tmp) / "work"),
            str(max(1, jobs)),
        ]
        proc = subprocess.run(cmd, cwd=root, capture_output=True, text=True, check=False)
        if proc.returncode != 0:
            tail = "\n".join((proc.stdout + proc.stderr).strip().splitlines()[-30:])
            raise NativeBuildError(f"mypyc build failed (exit {proc.returncode}):\n{tail}")
        if source_hashes(MODULES, root) != hashes:
            raise NativeBuildError("sources changed during the build; build again")
        manifest = {
            "format": FORMAT,
            "interpreter": _interpreter(),
            "modules": list(MODULES),
            "sources": hashes,
        }
        (out / MANIFEST).write_text(json.dumps(manifest, indent=1, sort_keys=True) + "\n")
        if directory.exists():
            shutil.rmtree(directory)
        out.rename(directory)
    return directory


__all__ = [
    "MODULES",
    "NativeBuildError",
    "NativeStatus",
    "build",
    "check",
    "extend",
    "native_dir",
    "source_hashes",
    "status",
]
