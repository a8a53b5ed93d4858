"""The import layering (docs/architecture.md), checked with import-linter.

``harness`` may import everything; ``controller`` and ``sim_hw`` import ``drivers``
and never each other; ``drivers`` imports neither. The contract is the one in
``pyproject.toml``; the second test shows it catches an upward import.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
LINT = Path(sys.executable).with_name("lint-imports")


def _lint(cwd: Path) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": str(cwd)}
    return subprocess.run(
        [str(LINT), "--no-cache"], cwd=cwd, env=env, capture_output=True, text=True, timeout=120
    )


def test_the_tree_keeps_the_layers() -> None:
    proc = _lint(ROOT)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "0 broken" in proc.stdout


def test_the_contract_catches_an_upward_import(tmp_path: Path) -> None:
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["importlinter"]
    for pkg in config["root_packages"]:
        (tmp_path / pkg).mkdir()
        (tmp_path / pkg / "__init__.py").write_text("")
    # the drivers reach up into the controller's configuration, sim_hw into vision
    (tmp_path / "controller" / "configuration.py").write_text("X = 1\n")
    (tmp_path / "controller" / "vision.py").write_text("import drivers.bus\n")
    upward = "def f():\n    from controller import configuration\n"
    (tmp_path / "drivers" / "bus.py").write_text(upward)
    (tmp_path / "sim_hw" / "render.py").write_text("from controller.vision import drivers\n")
    shutil.copy(ROOT / "pyproject.toml", tmp_path / "pyproject.toml")
    proc = _lint(tmp_path)
    assert proc.returncode != 0
    assert "BROKEN" in proc.stdout
    assert "drivers.bus -> controller.configuration" in proc.stdout
    assert "sim_hw.render -> controller.vision" in proc.stdout
