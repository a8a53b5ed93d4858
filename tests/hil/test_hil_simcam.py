"""HIL: sim_hw's cameras across processes: the I/O module's trigger output on the bus
fires them, the frames come through ``Camera`` + ``SimCameraSource``.

sim_hw runs with ``--cameras sim`` (and, for this test only, ``--camera-dir``: the
ground-truth files tell the test where each exposure truly was; nothing of them goes
through the camera interface). The controller side (``simcam_side.py``) runs the belt at
0.5 m/s with nominal gaps (150-350 mm) and the cell's camera sequencer. The test
checks every frame's record and size, the lights in the images, the images against
``render_capture``'s for the exposures' true counts (within the render-ahead
tolerance), and prints latency and throughput.
"""

from __future__ import annotations

import json
import signal
import statistics
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from drivers.cameras.bundle import CaptureBundle
from sim_hw.cameras import render_object
from sim_hw.objects import DefectMix, ProductRange, generate_objects
from sim_hw.plant import place_objects
from sim_hw.scene.rig import CameraRig
from tests.hil.conftest import PYTHON, ROOT, HilNamespace

pytestmark = pytest.mark.hil
SIDE = str(ROOT / "tests/hil/simcam_side.py")
OBJECTS = 6
SEED = 3
GAP_MM = (150.0, 350.0)
SECONDS = 9.0
CPM = 100.0
BEAM_MM = 10.0
TOLERANCE_COUNTS = 50
MAX_LATENCY_S = 20.0
"""Frames may come this late and still pair: on 2 shared cores the renders fall behind
a 0.5 m/s belt (see the figures this test prints); the checks here are of content."""
MAX_MEAN_ABS_DN = 2.0
"""Bound on mean |frame - render_capture at the true counts| (DN): a render ahead at
most 50 counts (0.5 mm) off; measured 0.9 DN (pattern) and 1.7 DN (LED) at 50 counts."""


def wait_line(proc: Any, text: str, timeout_s: float) -> str:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        if text in line:
            return str(line)
    raise AssertionError(f"sim_hw did not print {text!r} within {timeout_s} s")


def test_frames_fired_by_the_io_trigger(hil: HilNamespace, tmp_path: Path) -> None:
    sockets, truth, images = tmp_path / "cams", tmp_path / "truth", tmp_path / "images"
    sim, _ = hil.start_sim(
        "--objects",
        str(OBJECTS),
        "--seed",
        str(SEED),
        "--gap-mm",
        *(str(g) for g in GAP_MM),
        "--cameras",
        "sim",
        "--camera-socket",
        str(sockets),
        # One render worker leaves a core to sim_hw's bus and to the controller side:
        # with two, both cores fill and this VM's host pauses it for ~100 ms at a time
        # (docs/reliability.md), and 4 of 10 runs lost objects or frames.
        "--camera-workers",
        "1",
        "--camera-tolerance-counts",
        str(TOLERANCE_COUNTS),
        "--camera-dir",
        str(truth),
        "--duration",
        "60",
    )
    wait_line(sim, "cameras ready", 60.0)
    side = hil.spawn(
        [
            PYTHON,
            SIDE,
            *hil.bus_args,
            "--camera-socket",
            str(sockets),
            "--seconds",
            str(SECONDS),
            "--images",
            str(images),
            "--max-latency-s",
            str(MAX_LATENCY_S),
        ],
        name="simcam_side",
    )
    events = list(hil.events(side, SECONDS + MAX_LATENCY_S + 30.0))
    assert side.wait(timeout=10) == 0, hil.stderr("simcam_side")
    hil.kill(sim, signal.SIGTERM)
    sim.wait(timeout=15)  # it stops its render workers within a few seconds
    sim_out = sim.stdout.read() if sim.stdout else ""
    summary_lines = [ln for ln in sim_out.splitlines() if ln.startswith("sim_hw: cameras {")]
    assert summary_lines, (sim_out, hil.stderr("sim_hw"))
    served = json.loads(summary_lines[0].split(" ", 2)[2])

    (tmp_path / "events.json").write_text(json.dumps({"side": events, "sim_hw": served}))
    frames = [e for e in events if e["event"] == "frame"]
    summary = next(e for e in events if e["event"] == "summary")
    assert not [e for e in events if e["event"] in ("lost", "camera_error")], events
    assert summary["captures"] >= OBJECTS - 1, summary
    assert summary["frames"] == 4 * summary["triggers"] == len(frames), summary
    # Every frame: the trigger record of its exposure, in order, the calibration's size.
    for cam in range(4):
        mine = [f for f in frames if f["camera"] == cam]
        assert [f["sequence"] for f in mine] == list(range(1, len(mine) + 1))
        assert [f["exposure_index"] for f in mine] == [0, 1, 2] * (len(mine) // 3)
        assert all(f["shape"] == [582, 752, 3] for f in mine)
        counts = [f["encoder_count"] for f in mine]
        assert counts == sorted(counts)
        stamps = [f["camera_timestamp_ns"] for f in mine]
        assert stamps == sorted(stamps)
    exposures = sorted(truth.glob("exp_*.json"))
    assert len(exposures) == summary["triggers"]

    # The lights show: pattern frames are grey, LED frames colour, and LED and relief
    # frames differ by the raking LED.
    objs = generate_objects(
        np.random.default_rng(SEED), OBJECTS, ProductRange(), DefectMix(), GAP_MM
    )
    placed = place_objects(objs, BEAM_MM)
    rig = CameraRig.from_calibration(ROOT / "config/calibration/sim_rig.yaml")
    docs = [json.loads(p.read_text()) for p in exposures[:3]]
    index = docs[0]["truth"]["object_index"]
    lead = [round((d["truth"]["belt_travel_mm"] - placed[index].d_mm) * CPM) for d in docs]
    want = render_object(placed[index].spec, index, *lead, CPM, rig, SEED, beam_height_mm=BEAM_MM)
    assert isinstance(want, CaptureBundle)
    errors = []
    for cam in range(4):
        pattern = np.load(images / f"o0_e0_c{cam}.npy")
        led = np.load(images / f"o0_e1_c{cam}.npy")
        relief = np.load(images / f"o0_e2_c{cam}.npy")
        assert np.array_equal(pattern[:, :, 0], pattern[:, :, 2])
        assert np.abs(led[:, :, 0].astype(int) - led[:, :, 2]).mean() > 2.0
        assert np.abs(led.astype(int) - relief).mean() > 1.0
        for got, ref in (
            (pattern[:, :, 0], want.pattern[cam]),
            (led, want.led[cam]),
            (relief, want.relief[cam]),
        ):
            err = float(np.abs(got.astype(int) - ref).mean())
            errors.append(err)
            assert err < MAX_MEAN_ABS_DN, (cam, err)
        # ... while the wrong exposure is far off.
        assert np.abs(led.astype(int) - want.led[(cam + 1) % 4]).mean() > 5.0

    latency = sorted(f["latency_ms"] for f in frames)
    span = summary["trigger_span_s"]
    figures = {
        "objects_imaged": summary["captures"],
        "frames": len(frames),
        "trigger_span_s": span,
        "frames_per_s": round(len(frames) / span, 1) if span else None,
        "objects_per_s": round(summary["captures"] / span, 2) if span else None,
        "latency_ms_p50": statistics.median(latency),
        "latency_ms_p95": latency[int(0.95 * (len(latency) - 1))],
        "latency_ms_max": latency[-1],
        "mean_abs_dn_vs_render_capture_max": round(max(errors), 3),
        "sim_hw": served,
    }
    print(json.dumps(figures))
    (tmp_path / "figures.json").write_text(json.dumps(figures, indent=1))
