"""``controller recipe check``: exit codes and the exact lines it prints."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from controller.cli import main

ROOT = Path(__file__).resolve().parents[2]
EDS_FILES = ("sim_axis.eds", "sim_belt_drive.eds", "sim_encoder.eds", "sim_io.eds")


@pytest.fixture
def project(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A project copy with dummy EDS files; the working directory is its root."""
    cfg = tmp_path / "config"
    (cfg / "eds").mkdir(parents=True)
    (cfg / "recipes").mkdir()
    shutil.copy(ROOT / "config" / "cell-one-gantry.yaml", cfg / "cell.yaml")
    for name in ("potato.yaml", "apple.yaml"):
        shutil.copy(ROOT / "config" / "recipes" / name, cfg / "recipes" / name)
    for eds in EDS_FILES:
        (cfg / "eds" / eds).write_text("[FileInfo]\n")
    monkeypatch.chdir(tmp_path)
    return tmp_path


def test_valid_recipes_print_ok(project: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["recipe", "check", "config/recipes/potato.yaml", "config/recipes/apple.yaml"])
    assert code == 0
    assert capsys.readouterr().out == (
        "config/recipes/potato.yaml: ok\nconfig/recipes/apple.yaml: ok\n"
    )


def test_invalid_recipe_prints_every_message(
    project: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    f = project / "config" / "recipes" / "potato.yaml"
    text = f.read_text().replace("speed_mm_s: 500", "speed_mm_s: -3")
    f.write_text(text.replace("method: complete", "method: fastest"))
    code = main(["recipe", "check", "config/recipes/potato.yaml", "config/recipes/apple.yaml"])
    assert code == 1
    assert capsys.readouterr().out == (
        "config/recipes/potato.yaml: belt.speed_mm_s = -3: must be > 0\n"
        "config/recipes/potato.yaml: planning.method = fastest: must be one of complete,"
        " greedy, three_move\n"
        "config/recipes/apple.yaml: ok\n"
    )


def test_recipe_against_the_cell(project: Path, capsys: pytest.CaptureFixture[str]) -> None:
    f = project / "config" / "recipes" / "potato.yaml"
    f.write_text(f.read_text().replace("speed_mm_s: 500", "speed_mm_s: 650"))
    assert main(["recipe", "check", "config/recipes/potato.yaml"]) == 1
    assert capsys.readouterr().out == (
        "config/recipes/potato.yaml: belt.speed_mm_s = 650.0: must be <="
        " belt.max_speed_mm_s = 600.0 of the cell\n"
    )


def test_other_cell_file(project: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cell = project / "config" / "slow_cell.yaml"
    cell.write_text(
        (project / "config" / "cell.yaml")
        .read_text()
        .replace("max_speed_mm_s: 600", "max_speed_mm_s: 400")
    )
    code = main(["recipe", "check", "config/recipes/potato.yaml", "--cell", str(cell)])
    assert code == 1
    assert "must be <= belt.max_speed_mm_s = 400.0 of the cell" in capsys.readouterr().out


def test_invalid_cell(project: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (project / "config" / "eds" / "sim_io.eds").unlink()
    assert main(["recipe", "check", "config/recipes/potato.yaml"]) == 2
    assert capsys.readouterr().out == (
        "config/cell.yaml: nodes[5].eds = config/eds/sim_io.eds: file not found\n"
        "config/cell.yaml: invalid cell, no recipe checked\n"
    )


def test_missing_and_empty_files(project: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (project / "empty.yaml").write_text("")
    assert main(["recipe", "check", "nope.yaml", "empty.yaml"]) == 1
    assert capsys.readouterr().out == "nope.yaml: file not found\nempty.yaml: the file is empty\n"


def test_as_a_process(project: Path) -> None:
    f = project / "config" / "recipes" / "potato.yaml"
    f.write_text(f.read_text().replace("speed_mm_s: 500", "speed_mm_s: -3"))
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.run(
        [sys.executable, "-m", "controller.cli", "recipe", "check", "config/recipes/potato.yaml"],
        cwd=project,
        env=env,
        capture_output=True,
        text=True,
        check=False,
    )
    assert proc.returncode == 1
    assert proc.stdout == "config/recipes/potato.yaml: belt.speed_mm_s = -3: must be > 0\n"
