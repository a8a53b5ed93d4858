"""``controller vision inspect`` as a user runs it: many bundles in one process, the
recipe's classes, treatments and search box, documented exit codes, one-line errors."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from drivers.cameras.bundle import save_bundle
from harness.training import two_exposure
from sim_hw.objects import DefectSpec
from sim_hw.scene import CameraRig, render_scene
from sim_hw.scene.appearance import Appearance
from tests.scenes import sample_tuber

ROOT = Path(__file__).resolve().parents[2]
CALIB = ROOT / "config" / "calibration" / "sim_rig.yaml"


def _unit(v: tuple[float, float, float]) -> tuple[float, float, float]:
    n = float(np.linalg.norm(v))
    return (v[0] / n, v[1] / n, v[2] / n)


@pytest.fixture(scope="module")
def bundles(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A folder of bundles: a spot and a bump (``a``), a defect-free object (``b``),
    the first again without its relief exposure (``c``), and ``mono`` apart."""
    root = tmp_path_factory.mktemp("bundles")
    rig = CameraRig.default()
    defects = (
        DefectSpec("dark_spot", (0.0, 0.0, 1.0), 5.0),
        DefectSpec("bump", _unit((-0.55, -0.2, 0.8)), 6.0, 2.4),
    )
    a, _ = render_scene(sample_tuber(defects), 1, rig, np.random.default_rng(4))
    b, _ = render_scene(sample_tuber(()), 2, rig, np.random.default_rng(5))
    save_bundle(a, root / "set" / "a")
    save_bundle(b, root / "set" / "b")
    save_bundle(two_exposure(a), root / "set" / "c")
    m, _ = render_scene(
        sample_tuber(defects[:1]),
        3,
        rig,
        np.random.default_rng(6),
        appearance=Appearance(mono=True),
    )
    save_bundle(m, root / "mono")
    return root


def _inspect(*args: str | Path) -> subprocess.CompletedProcess[str]:
    cmd = [str(Path(sys.executable).parent / "controller"), "vision", "inspect"]
    if "--calib" not in args:
        cmd += ["--calib", str(CALIB)]
    return subprocess.run(
        [*cmd, *map(str, args)], capture_output=True, text=True, cwd=ROOT, timeout=300
    )


def test_a_folder_of_bundles_in_one_process(bundles: Path) -> None:
    got = _inspect("--bundle", bundles / "set", "--json")
    assert got.returncode == 0, got.stderr
    doc = json.loads(got.stdout)
    objs = {Path(o["bundle"]).name: o for o in doc["objects"]}
    assert sorted(objs) == ["a", "b", "c"]
    assert all(o["status"] == "ok" for o in objs.values())
    # The potato recipe (named in meta.json) ignores bumps: no goal for the bump.
    assert [d["class"] for d in objs["a"]["defects"]] == ["dark_spot"]
    assert objs["b"]["defects"] == []
    # The two-exposure bundle: inspected (exit 0), its object measured.
    assert [d["class"] for d in objs["c"]["defects"]] == ["dark_spot"]
    assert objs["c"]["object"]["size_mm"][0] > 60.0
    s = doc["summary"]
    assert (s["bundles"], s["inspected"], s["exit_code"]) == (3, 3, 0)
    assert s["cpu_ms_p50"] > 0 and s["cpu_ms_p99"] >= s["cpu_ms_p50"]
    assert all(o["cpu_ms"] > 0 for o in objs.values())


def test_recipe_treatments_and_search_box(bundles: Path, tmp_path: Path) -> None:
    recipe = yaml.safe_load((ROOT / "config" / "recipes" / "potato.yaml").read_text())
    recipe["defects"]["bump"] = {"treatment": "mill"}
    recipe["vision"]["max_object_height_mm"] = 40.0
    recipe["product_size"]["height_mm"] = [20.0, 40.0]
    recipe["vision"]["model_file"] = str(ROOT / "config" / "models" / "potato_svm.skops")
    path = tmp_path / "potato_bumps.yaml"
    path.write_text(yaml.safe_dump(recipe, sort_keys=False))
    got = _inspect("--bundle", bundles / "set" / "a", "--recipe", path, "--json")
    assert got.returncode == 0, got.stderr
    doc = json.loads(got.stdout)
    assert sorted(d["class"] for d in doc["defects"]) == ["bump", "dark_spot"]
    bump = next(d for d in doc["defects"] if d["class"] == "bump")
    assert bump["treatment"] == "mill"
    assert any("search box's top" in w for w in doc["warnings"])


def test_recipe_pin_is_the_recipes(bundles: Path, tmp_path: Path) -> None:
    recipe = yaml.safe_load((ROOT / "config" / "recipes" / "potato.yaml").read_text())
    recipe["vision"]["model_sha256"] = "0" * 64
    path = tmp_path / "bad_pin.yaml"
    path.write_text(yaml.safe_dump(recipe, sort_keys=False))
    got = _inspect("--bundle", bundles / "set" / "a", "--recipe", path)
    assert got.returncode == 1
    assert "differs from the pinned 000" in got.stderr
    assert "Traceback" not in got.stderr


def test_mono_bundle_and_camera_kind_of_the_cell(bundles: Path) -> None:
    got = _inspect("--bundle", bundles / "mono", "--json")
    assert got.returncode == 0, got.stderr
    doc = json.loads(got.stdout)
    assert doc["summary"]["camera_kinds"] == ["mono", "mono"]
    assert [d["class"] for d in doc["defects"]] == ["dark_spot"]
    # The shipped cell file has colour cameras: the grey capture is refused.
    got = _inspect("--bundle", bundles / "mono", "--cell", ROOT / "config" / "cell.yaml")
    assert got.returncode == 1
    assert "cam0_led.png is grey (Mono8)" in got.stderr
    assert "cameras.module_kinds[0] = colour" in got.stderr


def test_swapped_calibration_is_one_line(bundles: Path, tmp_path: Path) -> None:
    text = CALIB.read_text()
    swapped = text.replace("module0:\n   left: 0\n   right: 1", "module0:\n   left: 1\n   right: 0")
    assert swapped != text
    path = tmp_path / "swapped.yaml"
    path.write_text(swapped)
    got = _inspect("--calib", path, "--bundle", bundles / "set" / "a")
    assert got.returncode == 1
    assert "Traceback" not in got.stderr
    assert got.stderr.count("\n") == 1
    assert "left and right" in got.stderr


def test_bad_bundle_among_good_ones(bundles: Path, tmp_path: Path) -> None:
    bad = tmp_path / "broken"
    bad.mkdir()
    (bad / "meta.json").write_text("{")
    got = _inspect("--bundle", bundles / "set" / "b", bad)
    assert got.returncode == 1
    assert "not valid JSON" in got.stderr and "Traceback" not in got.stderr
    assert "object 2: ok" in got.stdout
    missing = _inspect("--bundle", tmp_path / "nowhere")
    assert missing.returncode == 1 and "not found" in missing.stderr
