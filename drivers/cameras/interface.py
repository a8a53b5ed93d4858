"""The camera interface: settings, trigger records, frames, errors.

A camera backend (Aravis for GigE Vision / USB3 Vision, :mod:`drivers.cameras.aravis`;
sim_hw's cameras; a test double) implements the small :class:`FrameSource` protocol:
configure, start, stop, a software trigger and a bounded :meth:`FrameSource.read` that
returns one received image (:class:`RawFrame`), one the camera started but could not
deliver (:class:`FailedFrame`, e.g. missing packets) or nothing (timeout).

:class:`Camera` is what the cell uses. It wraps a source and pairs the frames with
the caller's trigger bookkeeping: whoever fires the trigger (the I/O module's camera
output, or :meth:`Camera.trigger_software`) hands over a :class:`TriggerRecord`
(object id, exposure index, encoder count, timestamp) through :meth:`Camera.expect`;
frames are matched to the records in order. A record whose frame is missing (the
camera's frame counter skips it, or the backend reports it failed) or late (no frame
within ``max_latency_s`` of :meth:`Camera.expect`) is reported as :class:`FrameLostError`
in its turn; a frame that comes after its record was given up is dropped and counted
(:attr:`CameraStats.late_frames`), never paired with the next record.

Pairing relies on the camera's frame counter (:attr:`RawFrame.sequence`, unwrapped
by the backend): the first frame after :meth:`Camera.arm` / :meth:`Camera.start`
belongs to the oldest record, and every later frame's counter says how many records
to skip. A source without a counter (``sequence=None``) is paired strictly in order
and can then not tell a late frame from the next record's.

Images are numpy arrays: ``(height, width)`` uint8 for Mono8, ``(height, width, 3)``
uint8 in BGR order (OpenCV's, as in the capture bundles) for RGB8, BGR8 and the 8-bit
Bayer formats (demosaiced; :func:`to_image`).
"""

from __future__ import annotations

import enum
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from types import TracebackType
from typing import Protocol, runtime_checkable

import cv2
import numpy as np
from numpy.typing import NDArray

Image = NDArray[np.uint8]


# -- errors --------------------------------------------------------------------------------


class CameraError(Exception):
    """Any camera failure; ``camera_id`` names the camera (id, serial or address)."""

    def __init__(self, camera_id: str, message: str) -> None:
        super().__init__(f"camera {camera_id}: {message}")
        self.camera_id = camera_id


class BackendUnavailableError(CameraError):
    """The backend's libraries are not installed (the message says what to install)."""


class CameraNotFoundError(CameraError):
    """No camera answers to this id or address; ``found`` lists the ids that do."""

    def __init__(self, camera_id: str, detail: str, found: Sequence[str] = ()) -> None:
        seen = ", ".join(found) if found else "none"
        super().__init__(camera_id, f"not found ({detail}); cameras found: {seen}")
        self.found = tuple(found)


class CameraConfigError(CameraError):
    """The camera refused a setting (out of its bounds, unknown trigger line, ...)."""


class CameraTimeoutError(CameraError):
    """No frame (and no lost frame to report) within the caller's timeout."""

    def __init__(self, camera_id: str, timeout_s: float, pending: int) -> None:
        super().__init__(
            camera_id, f"no frame within {timeout_s:.3f} s ({pending} trigger(s) pending)"
        )
        self.timeout_s = timeout_s
        self.pending = pending


class CameraDisconnectedError(CameraError):
    """The camera stopped answering (cable, power, process gone); ``pending`` holds
    the trigger records that will get no frame."""

    def __init__(self, camera_id: str, detail: str, pending: Sequence[TriggerRecord] = ()) -> None:
        super().__init__(camera_id, f"disconnected: {detail}")
        self.detail = detail
        self.pending = tuple(pending)


class FrameLostError(CameraError):
    """The frame of ``trigger`` is missing or came too late; the camera goes on."""

    def __init__(self, camera_id: str, trigger: TriggerRecord, reason: str) -> None:
        super().__init__(
            camera_id,
            f"lost frame of object {trigger.object_id} exposure {trigger.exposure_index} "
            f"(encoder {trigger.encoder_count}): {reason}",
        )
        self.trigger = trigger
        self.reason = reason


# -- settings and records ------------------------------------------------------------------


class TriggerMode(enum.Enum):
    """What starts an exposure."""

    FREE_RUN = "free_run"
    """The camera's own frame rate (commissioning, throughput tests); no trigger records."""
    SOFTWARE = "software"
    """:meth:`Camera.trigger_software` (a command over the link)."""
    LINE = "line"
    """A rising edge on a hardware input (:attr:`CameraSettings.line`), e.g. the I/O
    module's camera trigger output."""


class PixelFormat(enum.Enum):
    """Pixel formats the interface converts (GenICam names)."""

    MONO8 = "Mono8"
    RGB8 = "RGB8"
    BGR8 = "BGR8"
    BAYER_RG8 = "BayerRG8"
    BAYER_GR8 = "BayerGR8"
    BAYER_GB8 = "BayerGB8"
    BAYER_BG8 = "BayerBG8"


@dataclass(frozen=True)
class CameraSettings:
    """Exposure (us), analog gain (dB), trigger and pixel format of one camera."""

    exposure_us: float
    gain_db: float = 0.0
    trigger: TriggerMode = TriggerMode.LINE
    line: str = "Line0"
    """The input line for :attr:`TriggerMode.LINE` (GenICam ``TriggerSource``)."""
    pixel_format: PixelFormat = PixelFormat.MONO8
    frame_rate_hz: float | None = None
    """Only for :attr:`TriggerMode.FREE_RUN`; ``None`` keeps the camera's."""


@dataclass(frozen=True)
class TriggerRecord:
    """The caller's record of one trigger it fired: which object and exposure (0
    pattern, 1 LED, 2 relief), the encoder count latched then, and its timestamp (ns,
    on the caller's time base; carried through untouched)."""

    object_id: int
    exposure_index: int
    encoder_count: int
    t_ns: int


@dataclass(frozen=True)
class RawFrame:
    """One image as a source delivers it.

    ``sequence``: the camera's frame counter, unwrapped (monotonic, +1 per exposure the
    camera started), or ``None`` if the source has none. ``camera_timestamp_ns``: the
    camera's own exposure timestamp (its clock), or 0.
    """

    image: Image
    pixel_format: PixelFormat
    sequence: int | None
    camera_timestamp_ns: int


@dataclass(frozen=True)
class FailedFrame:
    """An exposure the camera started but could not deliver (``reason``: e.g.
    ``missing-packets``, ``timeout``, ``size-mismatch``)."""

    sequence: int | None
    reason: str


@dataclass(frozen=True)
class Frame:
    """A received image with its trigger (``None`` in free run).

    ``received_ns`` is on the :class:`Camera`'s clock (``time.monotonic_ns`` unless
    given another); ``camera_timestamp_ns`` on the camera's.
    """

    camera_id: str
    image: Image
    pixel_format: PixelFormat
    trigger: TriggerRecord | None
    sequence: int | None
    camera_timestamp_ns: int
    received_ns: int

    @property
    def encoder_count(self) -> int | None:
        return None if self.trigger is None else self.trigger.encoder_count

    @property
    def exposure_index(self) -> int | None:
        return None if self.trigger is None else self.trigger.exposure_index

    @property
    def object_id(self) -> int | None:
        return None if self.trigger is None else self.trigger.object_id


@dataclass
class CameraStats:
    """Counters of one :class:`Camera` (``backend``: the source's own, e.g. Aravis's
    stream statistics)."""

    frames: int = 0
    lost_frames: int = 0
    late_frames: int = 0
    unexpected_frames: int = 0
    backend: dict[str, int] = field(default_factory=dict)


# -- the backend's side --------------------------------------------------------------------


@runtime_checkable
class FrameSource(Protocol):
    """What a camera backend implements (Aravis, sim_hw's cameras, a test double).

    Every call returns or raises within a bounded time; :meth:`read` raises
    :class:`CameraDisconnectedError` when the camera is gone.
    """

    @property
    def camera_id(self) -> str: ...

    def configure(self, settings: CameraSettings) -> CameraSettings:
        """Apply ``settings``; return them as the camera took them (e.g. rounded
        exposure). Raises :class:`CameraConfigError`."""
        ...

    def start(self) -> None:
        """Start acquisition (armed on the configured trigger)."""
        ...

    def stop(self) -> None: ...

    def software_trigger(self) -> None: ...

    def read(self, timeout_s: float) -> RawFrame | FailedFrame | None:
        """The next frame, or ``None`` after ``timeout_s``."""
        ...

    def statistics(self) -> dict[str, int]: ...

    def close(self) -> None: ...


# -- pixel conversion ----------------------------------------------------------------------

_BAYER_TO_BGR: dict[PixelFormat, int] = {
    PixelFormat.BAYER_RG8: cv2.COLOR_BayerRGGB2BGR,
    PixelFormat.BAYER_GR8: cv2.COLOR_BayerGRBG2BGR,
    PixelFormat.BAYER_GB8: cv2.COLOR_BayerGBRG2BGR,
    PixelFormat.BAYER_BG8: cv2.COLOR_BayerBGGR2BGR,
}


def to_image(data: bytes | memoryview, width: int, height: int, fmt: PixelFormat) -> Image:
    """Turn a frame's pixel data into an array (a copy; see the module docstring).

    Raises:
        ValueError: ``data`` is shorter than ``width x height`` of ``fmt``.
    """
    channels = 3 if fmt in (PixelFormat.RGB8, PixelFormat.BGR8) else 1
    need = width * height * channels
    raw = np.frombuffer(data, dtype=np.uint8)
    if raw.size < need:
        raise ValueError(f"{fmt.value} {width}x{height}: {raw.size} bytes, need {need}")
    flat = raw[:need]
    if fmt is PixelFormat.MONO8:
        return flat.reshape(height, width).copy()
    if fmt is PixelFormat.BGR8:
        return flat.reshape(height, width, 3).copy()
    if fmt is PixelFormat.RGB8:
        return np.ascontiguousarray(flat.reshape(height, width, 3)[:, :, ::-1])
    return np.asarray(cv2.cvtColor(flat.reshape(height, width), _BAYER_TO_BGR[fmt]), np.uint8)


# -- the cell's side -----------------------------------------------------------------------


@dataclass
class _Pending:
    trigger: TriggerRecord
    expected_ns: int


class Camera:
    """One camera: settings, arming, frames paired with trigger records.

    Not thread-safe: one thread calls it (the camera side's process). ``clock`` gives
    ns (default ``time.monotonic_ns``; a lockstep harness may pass its virtual clock).
    """

    def __init__(
        self,
        source: FrameSource,
        *,
        max_latency_s: float = 0.5,
        clock: Callable[[], int] = time.monotonic_ns,
    ) -> None:
        self.source = source
        self.max_latency_ns = int(max_latency_s * 1e9)
        self.clock = clock
        self.settings: CameraSettings | None = None
        self.stats = CameraStats()
        self._pending: deque[_Pending] = deque()
        self._ready: deque[Frame | FrameLostError] = deque()
        self._next_sequence: int | None = None
        self._running = False

    @property
    def camera_id(self) -> str:
        return self.source.camera_id

    @property
    def pending(self) -> int:
        """Trigger records still waiting for their frame."""
        return len(self._pending)

    def configure(self, settings: CameraSettings) -> CameraSettings:
        """Apply settings (acquisition stopped meanwhile); returns what the camera took."""
        was_running = self._running
        if was_running:
            self.stop()
        self.settings = self.source.configure(settings)
        if was_running:
            self.start()
        return self.settings

    def arm(self, line: str = "Line0") -> None:
        """Wait for rising edges on ``line``: switch the trigger to it and start."""
        base = self.settings or CameraSettings(exposure_us=1000.0)
        self.configure(replace(base, trigger=TriggerMode.LINE, line=line))
        self.start()

    def start(self) -> None:
        """Start acquisition; frame pairing starts afresh (no record pending)."""
        if self.settings is None:
            raise CameraConfigError(self.camera_id, "configure() before start()")
        self._pending.clear()
        self._ready.clear()
        self._next_sequence = None
        self.source.start()
        self._running = True

    def stop(self) -> None:
        if self._running:
            self._running = False
            self.source.stop()

    def close(self) -> None:
        self.stop()
        self.source.close()

    def __enter__(self) -> Camera:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def expect(self, trigger: TriggerRecord) -> None:
        """Record a trigger just fired (call it when the trigger output goes high)."""
        self._pending.append(_Pending(trigger, self.clock() + self.max_latency_ns))

    def trigger_software(self, trigger: TriggerRecord) -> None:
        """Fire a software trigger and record it."""
        self.expect(trigger)
        self.source.software_trigger()

    def statistics(self) -> CameraStats:
        self.stats.backend = self.source.statistics()
        return self.stats

    def wait_frame(self, timeout_s: float) -> Frame:
        """The next frame in trigger order.

        Raises:
            FrameLostError: the next record's frame is missing or late (the next call goes
                on with the record after it).
            CameraTimeoutError: nothing within ``timeout_s``.
            CameraDisconnectedError: the camera is gone (pending records attached).
        """
        deadline = self.clock() + int(timeout_s * 1e9)
        while True:
            if self._ready:
                item = self._ready.popleft()
                if isinstance(item, FrameLostError):
                    raise item
                return item
            now = self.clock()
            self._expire(now)
            if self._ready:
                continue
            if now >= deadline:
                raise CameraTimeoutError(self.camera_id, timeout_s, len(self._pending))
            wait_ns = deadline - now
            if self._pending:
                wait_ns = min(wait_ns, max(0, self._pending[0].expected_ns - now))
            try:
                got = self.source.read(wait_ns / 1e9)
            except CameraDisconnectedError as exc:
                self._running = False
                lost = tuple(p.trigger for p in self._pending)
                self._pending.clear()
                raise CameraDisconnectedError(self.camera_id, exc.detail, lost) from exc
            if got is not None:
                self._take(got, self.clock())

    def _lose(self, pending: _Pending, reason: str) -> None:
        self.stats.lost_frames += 1
        self._ready.append(FrameLostError(self.camera_id, pending.trigger, reason))

    def _expire(self, now: int) -> None:
        while self._pending and now >= self._pending[0].expected_ns:
            late = self._pending.popleft()
            if self._next_sequence is not None:
                self._next_sequence += 1  # its frame, if it still comes, is late
            self._lose(late, f"no frame within {self.max_latency_ns / 1e6:.0f} ms")

    def _take(self, got: RawFrame | FailedFrame, now: int) -> None:
        free_run = self.settings is not None and self.settings.trigger is TriggerMode.FREE_RUN
        seq = got.sequence
        if seq is not None and self._next_sequence is not None:
            if seq < self._next_sequence:
                self.stats.late_frames += 1
                return
            for missing in range(self._next_sequence, seq):
                if self._pending and not free_run:
                    self._lose(self._pending.popleft(), f"frame {missing} never arrived")
        if seq is not None:
            self._next_sequence = seq + 1
        if free_run:
            trigger = None
        elif self._pending:
            trigger = self._pending.popleft().trigger
        else:
            self.stats.unexpected_frames += 1
            return
        if isinstance(got, FailedFrame):
            if trigger is not None:
                self._lose(_Pending(trigger, now), f"frame {got.sequence}: {got.reason}")
            else:
                self.stats.lost_frames += 1
            return
        self.stats.frames += 1
        self._ready.append(
            Frame(
                self.camera_id,
                got.image,
                got.pixel_format,
                trigger,
                seq,
                got.camera_timestamp_ns,
                now,
            )
        )
