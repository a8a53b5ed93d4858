"""Calibration: the real shared chessboard pairs, and synthetic boards with known poses."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np
import pytest

from controller.vision import calibrate_cli
from controller.vision.calibration import board_on_belt_points, board_pose_in_machine
from drivers.cameras.model import Calibration, CalibrationError
from sim_hw.scene import CameraRig, render_board_view
from sim_hw.scene.board import write_calibration_set

REPO = Path(__file__).resolve().parents[2]
REAL_PAIRS = REPO / ".." / "shared" / "data" / "stereo-chessboard-9x6"


def _args(**kw: object) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    calibrate_cli.configure(p)
    argv: list[str] = []
    for k, v in kw.items():
        flag = "--" + k.replace("_", "-")
        if isinstance(v, list):
            for item in v:
                argv += [flag, str(item)]
        elif isinstance(v, tuple):
            argv += [flag, *[str(x) for x in v]]
        else:
            argv += [flag, str(v)]
    return p.parse_args(argv)


@pytest.mark.skipif(not REAL_PAIRS.is_dir(), reason=f"shared data absent: {REAL_PAIRS}")
def test_real_pairs_under_quarter_pixel(tmp_path: Path) -> None:
    out = tmp_path / "real.yaml"
    args = _args(pairs=[REAL_PAIRS], board="9x6", square_mm=25.0, out=out)
    summary = calibrate_cli.calibrate(args)
    rms = summary["modules"][0]["rms_px"]
    assert rms < 0.25
    calib = Calibration.load(out)
    assert len(calib.cameras) == 2
    assert calib.modules[0].rms_px == pytest.approx(rms)


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    c = (np.trace(a @ b.T) - 1.0) / 2.0
    return math.degrees(math.acos(float(np.clip(c, -1.0, 1.0))))


def test_synthetic_rig_recovered(tmp_path: Path) -> None:
    rig = CameraRig.default()
    write_calibration_set(
        rig.cameras, ((0, 1), (2, 3)), str(tmp_path / "set"), np.random.default_rng(5), pairs=5
    )
    out = tmp_path / "rig.yaml"
    args = _args(
        pairs=[tmp_path / "set" / "module0", tmp_path / "set" / "module1"],
        board="9x6",
        square_mm=25.0,
        out=out,
        belt=tmp_path / "set" / "belt",
        belt_origin_mm=(-50.0, -62.5),
        prior=REPO / "config" / "calibration" / "sim_rig.yaml",
    )
    summary = calibrate_cli.calibrate(args)
    for m in summary["modules"]:
        assert m["rms_px"] < 0.25
        assert m["baseline_mm"] == pytest.approx(52.0, abs=0.5)
    got = Calibration.load(out)
    for est, true in zip(got.cameras, rig.cameras, strict=True):
        assert np.linalg.norm(est.centre_m - true.centre_m) < 1.5
        assert _angle_deg(est.r, true.r) < 0.25
        assert est.k[0, 0] == pytest.approx(true.k[0, 0], rel=0.01)


def test_board_pose_known(tmp_path: Path) -> None:
    rig = CameraRig.default()
    cam = rig.cameras[2]
    img = render_board_view(
        cam, (9, 6), 25.0, np.eye(3), np.array([-40.0, -60.0, 0.0]), np.random.default_rng(1)
    )
    pts = board_on_belt_points((9, 6), 25.0, (-40.0, -60.0, 0.0))
    prior = cam.centre_m + np.array([30.0, -20.0, 25.0])
    r, t, rms = board_pose_in_machine(img, cam.k, cam.dist, (9, 6), pts, list(prior))
    assert rms < 0.5
    assert np.linalg.norm((-r.T @ t) - cam.centre_m) < 1.5
    assert _angle_deg(r, cam.r) < 0.25


def test_too_few_pairs(tmp_path: Path) -> None:
    (tmp_path / "empty").mkdir()
    args = _args(pairs=[tmp_path / "empty"], board="9x6", square_mm=25.0, out=tmp_path / "x.yaml")
    with pytest.raises(CalibrationError, match="no left\\*/right\\* image pairs"):
        calibrate_cli.calibrate(args)


def test_calibration_file_errors(tmp_path: Path) -> None:
    with pytest.raises(CalibrationError, match="not found"):
        Calibration.load(tmp_path / "none.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("%YAML:1.0\n---\ncamera_count: 1\n")
    with pytest.raises(CalibrationError, match="cam0 missing"):
        Calibration.load(bad)


def test_shipped_rig_file_matches_default() -> None:
    calib = Calibration.load(REPO / "config" / "calibration" / "sim_rig.yaml")
    rig = CameraRig.default()
    for a, b in zip(calib.cameras, rig.cameras, strict=True):
        np.testing.assert_allclose(a.k, b.k)
        np.testing.assert_allclose(a.r, b.r, atol=1e-12)
        np.testing.assert_allclose(a.t, b.t, atol=1e-9)
        assert a.size == (752, 582)
