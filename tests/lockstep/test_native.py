"""The compiled build (``controller native build``): used only while it matches the
sources, and it runs the cell exactly as the sources do."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from controller.configuration.cell import load_cell
from controller.configuration.recipe import load_recipe
from drivers import native
from harness import native_build
from harness.simulate import LockstepRun

ROOT = Path(__file__).resolve().parents[2]


def _fake_build(tmp: Path) -> tuple[Path, Path]:
    """A source tree of three packages and a 'build' of it whose manifest matches."""
    root = tmp / "src"
    for pkg in native_build.PACKAGES:
        (root / pkg).mkdir(parents=True)
        (root / pkg / "__init__.py").write_text("")
    (root / "drivers" / "fast.py").write_text("from drivers import helper\n\nX = helper.Y\n")
    (root / "drivers" / "helper.py").write_text("Y = 1\n")
    (root / "sim_hw" / "other.py").write_text("Z = 1\n")
    build = tmp / "build"
    build.mkdir()
    suffix = native._ext_suffix()
    (build / f"{native.GROUP}__mypyc{suffix}").write_bytes(b"")
    (build / "drivers").mkdir()
    (build / "drivers" / f"fast{suffix}").write_bytes(b"")
    manifest = {
        "format": native.FORMAT,
        "interpreter": native.interpreter(),
        "modules": ["drivers/fast.py"],
        "sources": native_build.source_hashes(["drivers/fast.py"], root),
    }
    (build / native.MANIFEST).write_text(json.dumps(manifest))
    return root, build


def test_a_build_is_used_only_while_the_sources_it_depends_on_are_unchanged(
    tmp_path: Path,
) -> None:
    root, build = _fake_build(tmp_path)
    # the compiled module, what it imports, and the packages on the way
    assert native_build.source_files(["drivers/fast.py"], root) == [
        "drivers/__init__.py",
        "drivers/fast.py",
        "drivers/helper.py",
    ]
    assert native.check(build, root) == ""
    (root / "drivers" / "helper.py").write_text("Y = 2\n")
    assert "stale: drivers/helper.py changed" in native.check(build, root)
    (root / "drivers" / "helper.py").write_text("Y = 1\n")
    assert native.check(build, root) == ""
    (root / "sim_hw" / "other.py").write_text("Z = 2\n")  # nothing compiled imports it
    assert native.check(build, root) == ""
    (root / "drivers" / "__init__.py").unlink()
    assert "stale: drivers/__init__.py was removed" in native.check(build, root)


def test_a_missing_broken_or_foreign_build_is_refused_with_the_reason(tmp_path: Path) -> None:
    root, build = _fake_build(tmp_path)
    assert "not built" in native.check(tmp_path / "nowhere", root)
    (build / "drivers" / f"fast{native._ext_suffix()}").unlink()
    assert "fast" in native.check(build, root) and "missing" in native.check(build, root)
    man = json.loads((build / native.MANIFEST).read_text())
    man["interpreter"] = {"python": "2.7.18", "soabi": "x"}
    (build / native.MANIFEST).write_text(json.dumps(man))
    assert "another interpreter (2.7.18)" in native.check(build, root)
    man["interpreter"] = 3
    (build / native.MANIFEST).write_text(json.dumps(man))
    assert "unreadable manifest" in native.check(build, root)
    (build / native.MANIFEST).write_text("{not json")
    assert "unreadable manifest" in native.check(build, root)


def _short_run(out: Path) -> tuple[str, dict]:  # type: ignore[type-arg]
    cell = load_cell(ROOT / "config" / "cell-one-gantry.yaml")
    recipe = load_recipe(ROOT / "config" / "recipes" / "potato.yaml")
    res = LockstepRun(cell, recipe, 3, 5, out, gap_mm=(150.0, 300.0)).run()
    return res.trace_sha256, res.report


@pytest.mark.skipif(
    not native.status().active,
    reason=f"compiled modules not in use: {native.status().reason} (CI builds and requires them)",
)
def test_the_compiled_cell_gives_the_trace_and_report_of_the_sources(tmp_path: Path) -> None:
    import drivers.canopen.master as master

    assert not master.__file__.endswith(".py")  # the compiled module is the one imported
    sha, rep = _short_run(tmp_path / "native")
    code = (
        "import json, sys\n"
        "from pathlib import Path\n"
        "sys.path.insert(0, sys.argv[1])\n"
        "from tests.lockstep.test_native import _short_run\n"
        "import drivers.canopen.master as m\n"
        "assert m.__file__.endswith('.py'), m.__file__\n"
        "sha, rep = _short_run(Path(sys.argv[2]))\n"
        "print(json.dumps([sha, rep]))\n"
    )
    env = {**os.environ, native.ENV_MODE: "0"}
    proc = subprocess.run(
        [sys.executable, "-c", code, str(ROOT), str(tmp_path / "pure")],
        capture_output=True,
        text=True,
        env=env,
        timeout=600,
        check=True,
    )
    sha_pure, rep_pure = json.loads(proc.stdout.strip().splitlines()[-1])
    assert rep["compiled"] is True and rep_pure["compiled"] is False
    assert sha == sha_pure
    skip = ("wall_s", "realtime_factor", "plan_ms", "cycle", "compiled")
    assert {k: v for k, v in rep.items() if k not in skip} == {
        k: v for k, v in rep_pure.items() if k not in skip
    }
    assert rep["defects"]["true"] > 0


@pytest.mark.skipif(
    not native.status().active,
    reason=f"compiled modules not in use: {native.status().reason} (CI builds and requires them)",
)
def test_bench_lockstep_alternates_compiled_and_sources_and_compares_traces() -> None:
    args = ["--objects", "2", "--seed", "4", "--rounds", "1", "--json"]
    proc = subprocess.run(
        [sys.executable, "-m", "harness.cli", "bench", "lockstep", *args],
        capture_output=True,
        text=True,
        timeout=600,
        cwd=ROOT,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr
    res = json.loads(proc.stdout)
    assert [r["compiled"] for r in res["runs"]] == [True, False]
    assert res["same_trace"] is True
    assert res["compiled"]["median"] > 0 and res["sources"]["median"] > 0
    assert res["ratio_median"] == round(res["compiled"]["median"] / res["sources"]["median"], 2)


def test_native_build_takes_jobs_only_as_build_and_status_prints_why() -> None:
    from controller.cli import _build_parser
    from harness.cli import COMMANDS

    parser, _ = _build_parser(["native", "build"], COMMANDS)
    assert parser.parse_args(["native", "build", "--jobs", "3"]).jobs == 3
    parser, _ = _build_parser(["native", "status"], COMMANDS)
    with pytest.raises(SystemExit):
        parser.parse_args(["native", "status", "--jobs", "3"])
    proc = subprocess.run(
        [sys.executable, "-m", "harness.cli", "native", "status", "--json"],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=ROOT,
        env={**os.environ, native.ENV_MODE: "0"},
        check=True,
    )
    st = json.loads(proc.stdout)
    assert st["active"] is False and "CELL_NATIVE=0" in st["reason"]
