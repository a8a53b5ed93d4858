"""``controller vision calibrate``: stereo modules from chessboard pairs, camera poses in
the machine frame M from a board lying on the belt.

Usage::

    controller vision calibrate --pairs DIR [--pairs DIR2] --board 9x6 --square-mm S
        --out FILE [--belt DIR --belt-origin-mm X Y [--belt-yaw-deg A]
        --belt-board 9x6 --belt-square-mm S] [--prior FILE]

* ``--pairs`` once per stereo module (module k = cameras 2k, 2k+1): ``left*.png`` /
  ``right*.png`` (or .jpg) with the same number.
* ``--belt DIR`` holds ``cam{i}_belt.png``: one view per camera of a board lying flat
  on the belt with its first inner corner at ``--belt-origin-mm X Y`` (z = 0) and its
  x axis turned ``--belt-yaw-deg`` from M's X. Each module's left camera gets its pose
  from that view (solvePnP with the module's intrinsics); the right camera follows
  through the stereo extrinsics. Without ``--belt`` the poses are in the module's
  left-camera frame (the file says so in the camera names).
* ``--prior FILE``: a rough calibration (e.g. the design drawing's poses) to tell which
  way round the belt board's corners were found. A plain chessboard lying on the belt
  looks the same turned by 180 degrees; without a prior the camera is assumed on the
  side the board's x axis points away from... which is a guess: give ``--prior``.

Prints per module the stereo RMS reprojection error (px) and per camera the belt-view
RMS; writes the calibration file (OpenCV FileStorage YAML, see
:mod:`controller.vision.calibration`). Exit code 0 on success, 1 on a calibration error.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from controller.vision.calibration import (
    board_on_belt_points,
    board_pose_in_machine,
    calibrate_stereo_pairs,
    list_pairs,
)
from drivers.cameras.model import Calibration, CalibrationError, CameraModel, StereoModule


def _board(text: str) -> tuple[int, int]:
    try:
        a, b = text.lower().split("x")
        cols, rows = int(a), int(b)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"board {text!r}: expected COLSxROWS, e.g. 9x6") from exc
    if cols < 2 or rows < 2:
        raise argparse.ArgumentTypeError(f"board {text!r}: needs at least 2x2 inner corners")
    return cols, rows


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--pairs", action="append", required=True, type=Path, metavar="DIR")
    parser.add_argument("--board", type=_board, default=(9, 6), help="inner corners COLSxROWS")
    parser.add_argument("--square-mm", type=float, required=True)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--belt", type=Path, default=None, metavar="DIR")
    parser.add_argument("--belt-board", type=_board, default=None)
    parser.add_argument("--belt-square-mm", type=float, default=None)
    parser.add_argument("--belt-origin-mm", type=float, nargs=2, default=None, metavar=("X", "Y"))
    parser.add_argument("--belt-yaw-deg", type=float, default=0.0)
    parser.add_argument("--prior", type=Path, default=None, help="rough calibration file")
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")


def run(args: argparse.Namespace) -> int:
    try:
        summary = calibrate(args)
    except CalibrationError as exc:
        print(f"calibrate: {exc}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        for m in summary["modules"]:
            print(
                f"module {m['module']}: stereo RMS {m['rms_px']:.3f} px "
                f"(left {m['rms_left_px']:.3f}, right {m['rms_right_px']:.3f}), "
                f"{m['pairs_used']} pairs, baseline {m['baseline_mm']:.2f} mm"
            )
        for c in summary["belt"]:
            print(f"cam{c['camera']}: belt view RMS {c['rms_px']:.3f} px")
        print(f"wrote {summary['out']}")
    return 0


def calibrate(args: argparse.Namespace) -> dict[str, Any]:
    """Do the work of the command; returns the summary printed."""
    prior = Calibration.load(args.prior) if args.prior is not None else None
    if args.belt is not None and args.belt_origin_mm is None:
        raise CalibrationError("--belt needs --belt-origin-mm X Y")
    cams: list[CameraModel] = []
    mods: list[StereoModule] = []
    mod_summary: list[dict[str, Any]] = []
    belt_summary: list[dict[str, Any]] = []
    for m, folder in enumerate(args.pairs):
        files = list_pairs(folder)
        imgs = []
        for lf, rf in files:
            li = cv2.imread(str(lf), cv2.IMREAD_GRAYSCALE)
            ri = cv2.imread(str(rf), cv2.IMREAD_GRAYSCALE)
            if li is None or ri is None:
                raise CalibrationError(f"{lf if li is None else rf}: unreadable image")
            imgs.append((np.asarray(li, np.uint8), np.asarray(ri, np.uint8)))
        res = calibrate_stereo_pairs(imgs, args.board, args.square_mm, [f.name for f, _ in files])
        r_left = np.eye(3)
        t_left = np.zeros(3)
        frame = "module"
        if args.belt is not None:
            board = args.belt_board or args.board
            sq = args.belt_square_mm or args.square_mm
            pts = board_on_belt_points(
                board, sq, (args.belt_origin_mm[0], args.belt_origin_mm[1], 0.0), args.belt_yaw_deg
            )
            for role, k, d in (
                ("left", res.k_left, res.dist_left),
                ("right", res.k_right, res.dist_right),
            ):
                ci = 2 * m + (0 if role == "left" else 1)
                p = args.belt / f"cam{ci}_belt.png"
                raw = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
                if raw is None:
                    raise CalibrationError(f"{p}: missing or unreadable belt view")
                img = np.asarray(raw, np.uint8)
                prior_c = (
                    [float(v) for v in prior.cameras[ci].centre_m] if prior is not None else None
                )
                try:
                    r, t, rms = board_pose_in_machine(img, k, d, board, pts, prior_c)
                except CalibrationError as exc:
                    raise CalibrationError(f"{p}: {exc}") from exc
                belt_summary.append({"camera": ci, "rms_px": rms})
                if role == "left":
                    r_left, t_left = r, t
            frame = "machine"
        r_right = res.r @ r_left
        t_right = res.r @ t_left + res.t
        for role, k, d, r, t in (
            ("left", res.k_left, res.dist_left, r_left, t_left),
            ("right", res.k_right, res.dist_right, r_right, t_right),
        ):
            name = f"m{m}_{role}" if frame == "machine" else f"m{m}_{role}_module_frame"
            cams.append(CameraModel(name, m, role, res.size, k, d, r, t))
        mods.append(StereoModule(len(cams) - 2, len(cams) - 1, res.rms_px))
        mod_summary.append(
            {
                "module": m,
                "rms_px": res.rms_px,
                "rms_left_px": res.rms_left_px,
                "rms_right_px": res.rms_right_px,
                "pairs_used": res.pairs_used,
                "pairs_rejected": list(res.pairs_rejected),
                "baseline_mm": float(np.linalg.norm(res.t)),
                "frame": frame,
            }
        )
    calib = Calibration(tuple(cams), tuple(mods))
    calib.save(args.out)
    return {"modules": mod_summary, "belt": belt_summary, "out": str(args.out)}
