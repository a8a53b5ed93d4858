"""The Aravis camera backend against Aravis's simulated GigE Vision camera.

``arv-fake-gv-camera-0.8 -i 127.0.0.1`` (Debian's ``aravis-tools``) and the camera
side (``tests/hil/camera_side.py``) run inside the HIL fixture's private network
namespace, which holds only ``lo``: discovery, GVCP and GVSP never leave it. Each
scenario is bounded (a few seconds, at most a few hundred 512 x 512 frames).

The fake camera has no input line: armed on ``Line0`` it never exposes, so the line
trigger is tested as "armed, no frame: a timeout, and the trigger's frame lost". It
drops GVSP packets at ``--gvsp-lost-ratio`` (per thousand) and does not answer resend
requests, so every frame with a dropped packet fails and is reported lost.
"""

from __future__ import annotations

import itertools
import shutil
import subprocess
import time
from typing import Any

import pytest

from tests.hil.conftest import PYTHON, ROOT, HilNamespace

pytestmark = [pytest.mark.hil, pytest.mark.timeout(90)]

FAKE_CAMERA = "arv-fake-gv-camera-0.8"
ADDRESS = "127.0.0.1"
CAMERA_SIDE = ROOT / "tests/hil/camera_side.py"


def _aravis_missing() -> str | None:
    if shutil.which(FAKE_CAMERA) is None:
        return f"needs {FAKE_CAMERA} (apt-get install aravis-tools)"
    probe = subprocess.run(
        [PYTHON, "-c", "from drivers.cameras.aravis import load_aravis; load_aravis()"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=False,
        timeout=30,
    )
    if probe.returncode != 0:
        return f"Aravis backend unavailable: {probe.stderr.strip().splitlines()[-1:]}"
    return None


@pytest.fixture
def cam_ns(hil: HilNamespace) -> HilNamespace:
    reason = _aravis_missing()
    if reason:
        pytest.skip(reason)
    return hil


def start_camera(hil: HilNamespace, *extra: str) -> subprocess.Popen[str]:
    return hil.spawn([FAKE_CAMERA, "-i", ADDRESS, *extra], name="fake_camera", rt_priority=None)


def run_side(
    hil: HilNamespace, scenario: str, *extra: str, timeout_s: float = 30.0
) -> list[dict[str, Any]]:
    proc = hil.spawn(
        [PYTHON, str(CAMERA_SIDE), "--camera", ADDRESS, "--scenario", scenario, *extra],
        name="camera_side",
        rt_priority=None,
    )
    events = list(hil.events(proc, timeout_s))
    proc.wait(timeout=5)
    assert events and events[-1]["event"] == "done", (events, hil.stderr("camera_side"))
    return events


def of(events: list[dict[str, Any]], kind: str) -> list[dict[str, Any]]:
    return [e for e in events if e["event"] == kind]


def test_discovery_and_missing_camera(cam_ns: HilNamespace) -> None:
    start_camera(cam_ns)
    events = run_side(cam_ns, "discover")
    (found,) = of(events, "found")
    assert [(c["device_id"], c["address"], c["protocol"]) for c in found["cameras"]] == [
        ("Aravis-Fake-GV01", ADDRESS, "GigEVision")
    ]
    opened = of(events, "opened")
    assert [o["camera_id"] for o in opened] == ["Aravis-Fake-GV01", ADDRESS]
    assert all(o["info"]["serial"] == "GV01" for o in opened)
    missing = {e["camera_id"]: e for e in of(events, "not_found")}
    for cid in ("Nobody-NOCAM1", "127.0.0.9"):
        assert f"camera {cid}: not found" in missing[cid]["message"]
        assert "cameras found: Aravis-Fake-GV01 at 127.0.0.1" in missing[cid]["message"]
        assert missing[cid]["s"] < 5.0


def test_configuration(cam_ns: HilNamespace) -> None:
    start_camera(cam_ns)
    events = run_side(cam_ns, "configure")
    (conf,) = of(events, "configured")
    assert conf["exposure_us"] == conf["camera_exposure_us"] == 2500.0
    # The fake camera's gain register is an integer: 3.5 dB is taken as 3 and said so.
    assert conf["gain_db"] == conf["camera_gain_db"] == 3.0
    assert (conf["trigger_mode"], conf["trigger_source"]) == ("On", "Software")
    (line,) = of(events, "line_configured")
    assert (line["trigger_mode"], line["trigger_source"]) == ("On", "Line0")
    refused = [e["message"] for e in of(events, "refused")]
    assert len(refused) == 3
    assert "exposure 1000000000.0 us outside" in refused[0]
    assert "gain 99.0 dB outside" in refused[1]
    assert "trigger source 'Line7' not among ['Line0', 'Software']" in refused[2]
    shapes = {e["pixel_format"]: (e["shape"], e["encoder_count"]) for e in of(events, "format")}
    assert shapes == {
        "Mono8": ([512, 512], 50000),
        "RGB8": ([512, 512, 3], 50163),
        "BayerRG8": ([512, 512, 3], 50326),
    }


def test_software_trigger_frames_carry_their_records(cam_ns: HilNamespace) -> None:
    start_camera(cam_ns)
    n = 12
    events = run_side(cam_ns, "software", "--frames", str(n))
    frames = of(events, "frame")
    assert [f["encoder_count"] for f in frames] == [50_000 + 163 * i for i in range(n)]
    assert [f["exposure_index"] for f in frames] == [i % 3 for i in range(n)]
    assert [f["object_id"] for f in frames] == [100 + i // 3 for i in range(n)]
    seqs = [f["sequence"] for f in frames]
    assert seqs == list(range(seqs[0], seqs[0] + n))
    for key in ("camera_timestamp_ns", "received_ns", "trigger_t_ns"):
        stamps = [f[key] for f in frames]
        assert all(b > a for a, b in itertools.pairwise(stamps)), key
    assert all(f["shape"] == [512, 512] and f["dtype"] == "uint8" for f in frames)
    (rate,) = of(events, "rate")
    assert rate["stats"]["n_completed_buffers"] == n
    assert rate["stats"]["n_failures"] == 0


def test_line_trigger_armed_without_edge_times_out(cam_ns: HilNamespace) -> None:
    start_camera(cam_ns)
    events = run_side(cam_ns, "line")
    first, second = of(events, "timeout")
    assert "no frame within 0.500 s (0 trigger(s) pending)" in first["message"]
    assert 0.45 < first["s"] < 1.5
    (lost,) = of(events, "lost")
    assert "lost frame of object 100 exposure 0 (encoder 50000)" in lost["message"]
    assert lost["reason"] == "no frame within 300 ms"
    assert 0.25 < lost["s"] < 1.0
    assert "0 trigger(s) pending" in second["message"]


def test_free_run_acquisition_rate_and_timestamps(cam_ns: HilNamespace) -> None:
    start_camera(cam_ns)
    events = run_side(cam_ns, "freerun", "--seconds", "1.0", "--rate", "100")
    (run,) = of(events, "freerun")
    assert run["frame_rate_hz"] == 100.0
    assert run["monotonic"] and run["consecutive"]
    # Frame ids start at 65400 on the fake camera and wrap (0 skipped) after 135
    # frames: the unwrapped sequence still counts up by one.
    assert run["frames"] >= 60, run
    assert run["last_sequence"] - run["first_sequence"] == run["frames"] - 1
    assert 8.0 < run["mean_interval_ms"] < 15.0
    assert run["stats"]["n_failures"] == 0 and run["stats"]["n_missing_packets"] == 0


def test_lost_packets_become_lost_frames(cam_ns: HilNamespace) -> None:
    # 2 per thousand of ~190 packets per frame: about a third of the frames fail.
    start_camera(cam_ns, "--gvsp-lost-ratio", "2")
    n = 30
    events = run_side(cam_ns, "lossy", "--frames", str(n))
    (run,) = of(events, "lossy")
    assert run["frames"] + run["lost"] == n
    assert run["lost"] > 0 and run["frames"] > 0, run
    assert run["camera_lost"] == run["lost"]
    stats = run["stats"]
    assert stats["n_missing_packets"] > 0
    assert stats["n_resend_requests"] > 0 and stats["n_resent_packets"] == 0
    assert stats["n_completed_buffers"] == run["frames"]
    assert stats["n_failures"] == run["lost"]


def test_camera_killed_mid_stream_is_a_clear_error(cam_ns: HilNamespace) -> None:
    camera = start_camera(cam_ns)
    proc = cam_ns.spawn(
        [PYTHON, str(CAMERA_SIDE), "--camera", ADDRESS, "--scenario", "disconnect", "--seconds=15"],
        name="camera_side",
        rt_priority=None,
    )
    events: list[dict[str, Any]] = []
    killed_at = 0.0
    for ev in cam_ns.events(proc, 25.0):
        events.append(ev)
        if ev["event"] == "streaming":
            cam_ns.kill(camera)
            killed_at = time.monotonic()
    ended = time.monotonic()
    proc.wait(timeout=5)
    assert killed_at, (events, cam_ns.stderr("camera_side"))
    (gone,) = of(events, "disconnected")
    assert "camera 127.0.0.1: disconnected: no answer" in gone["message"]
    # liveness 0.3 s, then one register read through Aravis's GVCP retries (2.5 s)
    assert gone["after_last_frame_s"] < 4.5
    assert ended - killed_at < 6.0
    assert events[-1]["event"] == "done"
