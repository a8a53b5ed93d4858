"""``controller native build|status``: the compiled build of the cycle's modules.

The loader is :mod:`drivers.native` (imported by every package that holds compiled
modules). This module is the build: the list of the modules of the 2 ms cycle, which
spans the packages (so it lives in the harness, the one layer that knows them all),
and the mypyc step. ``build`` compiles with mypyc into ``build/native/`` (about two
minutes on two cores) and prints where; ``status`` prints whether this process would
run the compiled modules, and why not.
"""

from __future__ import annotations

import argparse
import ast
import importlib.util
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterable
from pathlib import Path
from typing import Final

from drivers import native
from drivers.native import FORMAT, GROUP, MANIFEST, ROOT

MODULES: Final = (
    "controller/cell/approach.py",
    "controller/cell/belt_speed.py",
    "controller/cell/capacity.py",
    "controller/cell/controller.py",
    "controller/cell/events.py",
    "controller/cell/fieldbus_adapter.py",
    "controller/cell/intake.py",
    "controller/cell/io.py",
    "controller/cell/scan.py",
    "controller/cell/selection.py",
    "controller/cell/sequencer.py",
    "controller/cell/sorting.py",
    "controller/cell/station.py",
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


PACKAGES: Final = ("controller", "drivers", "harness", "sim_hw")
"""The project's packages: what counts as a project module the build depends on."""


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


def source_files(modules: Iterable[str], root: Path = ROOT) -> list[str]:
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


def source_hashes(modules: Iterable[str], root: Path = ROOT) -> dict[str, str]:
    """SHA-256 of each file of :func:`source_files`."""
    return native.file_hashes(source_files(modules, root), root)


class NativeBuildError(RuntimeError):
    """The compiled build could not be made or is required and cannot be used."""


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
    directory = directory or native.native_dir()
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
            "interpreter": native.interpreter(),
            "modules": list(MODULES),
            "sources": hashes,
        }
        (out / MANIFEST).write_text(json.dumps(manifest, indent=1, sort_keys=True) + "\n")
        if directory.exists():
            shutil.rmtree(directory)
        out.rename(directory)
    return directory


def configure(parser: argparse.ArgumentParser) -> None:
    if parser.prog.endswith(" build"):
        parser.add_argument(
            "--jobs", type=int, default=os.cpu_count() or 1, help="parallel compiler jobs"
        )
    parser.add_argument("--json", action="store_true", help="print the status as JSON")


def run(args: argparse.Namespace) -> int:
    if args.subcommand == "build":
        t0 = time.monotonic()
        try:
            d = build(jobs=args.jobs)
        except NativeBuildError as err:
            print(f"controller native build: {err}", file=sys.stderr)
            return 1
        print(f"compiled {len(MODULES)} modules into {d} in {time.monotonic() - t0:.0f} s")
        reason = native.check(d)
        if reason:
            print(f"controller native build: the build is not usable: {reason}", file=sys.stderr)
            return 1
        return 0
    st = native.status()
    if args.json:
        print(json.dumps(st.as_dict(), indent=2))
    else:
        print(f"compiled modules {'in use' if st.active else 'not in use'}: {st.directory}")
        if st.reason:
            print(f"  {st.reason}")
    return 0
