"""GigE Vision / USB3 Vision cameras through Aravis 0.8 (PyGObject).

Needs PyGObject (the ``cameras`` extra: ``pip install -e '.[cameras]'``) and
Aravis's introspection data (Debian: ``apt-get install gir1.2-aravis-0.8``). They are
imported on first use, so the rest of the product runs without them;
:func:`load_aravis` raises :class:`BackendUnavailableError` saying what to install.

:func:`discover` lists the cameras Aravis finds; :class:`AravisSource` is a
:class:`~drivers.cameras.interface.FrameSource` for one of them, to wrap in a
:class:`~drivers.cameras.interface.Camera`::

    cam = Camera(AravisSource("192.168.7.21"))
    cam.configure(CameraSettings(exposure_us=800, gain_db=0, trigger=TriggerMode.LINE))
    cam.start()

GigE Vision frame ids (16 bit, 0 skipped) are unwrapped into
:attr:`~drivers.cameras.interface.RawFrame.sequence`. A buffer Aravis could not
complete (missing packets after the resend requests, a timeout) becomes a
:class:`~drivers.cameras.interface.FailedFrame`; lost packets, resends and failures
are in :meth:`AravisSource.statistics`. When no buffer came for ``liveness_s`` the
source reads the camera's control-channel register once: a camera that does not
answer (within Aravis's GVCP retries, 5 x 500 ms) or whose control we lost raises
:class:`~drivers.cameras.interface.CameraDisconnectedError`.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, replace
from types import ModuleType
from typing import Any, Final

from drivers.cameras.interface import (
    BackendUnavailableError,
    CameraConfigError,
    CameraDisconnectedError,
    CameraError,
    CameraNotFoundError,
    CameraSettings,
    FailedFrame,
    PixelFormat,
    RawFrame,
    TriggerMode,
    to_image,
)

ARAVIS_API: Final = "0.8"
GVBS_CONTROL_CHANNEL_PRIVILEGE: Final = 0x0A00
"""Bootstrap register: bit 0 exclusive, bit 1 control access of this application."""
GV_FRAME_ID_MAX: Final = 0xFFFF
INSTALL_HINT: Final = (
    "the Aravis backend needs PyGObject and Aravis 0.8's introspection data: "
    "apt-get install gir1.2-aravis-0.8 libgirepository1.0-dev libcairo2-dev "
    "and pip install -e '.[cameras]'"
)

_modules: tuple[ModuleType, ModuleType] | None = None


def load_aravis() -> tuple[ModuleType, ModuleType]:
    """``(Aravis, GLib)`` from PyGObject, imported once.

    Raises:
        BackendUnavailableError: PyGObject or Aravis 0.8 is missing.
    """
    global _modules
    if _modules is None:
        try:
            import gi

            gi.require_version("Aravis", ARAVIS_API)
            from gi.repository import Aravis, GLib
        except (ImportError, ValueError) as exc:
            raise BackendUnavailableError("aravis", f"{INSTALL_HINT} ({exc})") from exc
        _modules = (Aravis, GLib)
    return _modules


@dataclass(frozen=True)
class CameraInfo:
    """One camera Aravis found (``device_id`` is what :class:`AravisSource` takes; so
    is ``address``)."""

    device_id: str
    address: str
    protocol: str
    vendor: str
    model: str
    serial: str


def discover() -> list[CameraInfo]:
    """The cameras Aravis finds on every interface (GigE Vision discovery broadcasts
    on each network interface; about one second)."""
    aravis, _ = load_aravis()
    aravis.update_device_list()
    return [
        CameraInfo(
            device_id=aravis.get_device_id(i) or "",
            address=aravis.get_device_address(i) or "",
            protocol=aravis.get_device_protocol(i) or "",
            vendor=aravis.get_device_vendor(i) or "",
            model=aravis.get_device_model(i) or "",
            serial=aravis.get_device_serial_nbr(i) or "",
        )
        for i in range(aravis.get_n_devices())
    ]


def unwrap_frame_id(last: int, raw: int) -> int:
    """Frame ids between ``last`` and ``raw``: GigE Vision 1.x block ids count
    1..65535 and skip 0; larger (64-bit) ids do not wrap. Negative: ``raw`` is older."""
    if last > GV_FRAME_ID_MAX or raw > GV_FRAME_ID_MAX or last == 0 or raw == 0:
        return raw - last
    delta = (raw - last) % GV_FRAME_ID_MAX
    return delta - GV_FRAME_ID_MAX if delta > GV_FRAME_ID_MAX // 2 else delta


class AravisSource:
    """One GigE Vision / USB3 Vision camera as a :class:`FrameSource`.

    ``camera_id``: an Aravis device id (``Vendor-Serial``, see :func:`discover`) or the
    camera's IP address. ``packet_resend``: ask the camera to resend missing GVSP
    packets; ``packet_timeout_ms`` / ``frame_retention_ms``: how long Aravis waits
    for a missing packet / for a whole frame before it gives the buffer up.

    Raises:
        BackendUnavailableError: Aravis is not installed.
        CameraNotFoundError: no camera answers to ``camera_id``.
    """

    def __init__(
        self,
        camera_id: str,
        *,
        n_buffers: int = 8,
        packet_resend: bool = True,
        packet_timeout_ms: int = 20,
        frame_retention_ms: int = 100,
        liveness_s: float = 0.5,
    ) -> None:
        self._aravis, self._glib = load_aravis()
        self._id = camera_id
        self.n_buffers = n_buffers
        self.packet_resend = packet_resend
        self.packet_timeout_ms = packet_timeout_ms
        self.frame_retention_ms = frame_retention_ms
        self.liveness_s = liveness_s
        try:
            self._cam: Any = self._aravis.Camera.new(camera_id)
        except self._glib.Error as exc:
            found = [f"{c.device_id} at {c.address}" for c in discover()]
            raise CameraNotFoundError(camera_id, exc.message, found) from exc
        self._dev: Any = self._cam.get_device()
        self._control_lost = threading.Event()
        self._dev.connect("control-lost", lambda *_: self._control_lost.set())
        self._stream: Any = None
        self._settings: CameraSettings | None = None
        self._last_raw: int | None = None
        self._sequence = 0
        self._last_seen = time.monotonic()
        self._closed = False
        self._dead = False

    # -- FrameSource ------------------------------------------------------------------------

    @property
    def camera_id(self) -> str:
        return self._id

    @property
    def is_gige(self) -> bool:
        return bool(self._cam.is_gv_device())

    def describe(self) -> dict[str, str]:
        """Vendor, model, serial and the GenICam pixel format now set."""
        return self._call(
            "describe",
            lambda: {
                "vendor": self._cam.get_vendor_name() or "",
                "model": self._cam.get_model_name() or "",
                "serial": self._cam.get_device_serial_number() or "",
                "pixel_format": self._cam.get_pixel_format_as_string() or "",
            },
        )

    def configure(self, settings: CameraSettings) -> CameraSettings:
        cam = self._cam
        self._call("pixel format", lambda: self._set_pixel_format(settings.pixel_format))
        lo, hi = self._call("exposure bounds", cam.get_exposure_time_bounds)
        if not lo <= settings.exposure_us <= hi:
            raise CameraConfigError(
                self._id, f"exposure {settings.exposure_us} us outside [{lo}, {hi}] us"
            )
        lo, hi = self._call("gain bounds", cam.get_gain_bounds)
        if not lo <= settings.gain_db <= hi:
            raise CameraConfigError(self._id, f"gain {settings.gain_db} dB outside [{lo}, {hi}]")
        if self._call("exposure auto", cam.is_exposure_auto_available):
            self._call("exposure auto", lambda: cam.set_exposure_time_auto(self._aravis.Auto.OFF))
        if self._call("gain auto", cam.is_gain_auto_available):
            self._call("gain auto", lambda: cam.set_gain_auto(self._aravis.Auto.OFF))
        self._call("exposure", lambda: cam.set_exposure_time(settings.exposure_us))
        self._call("gain", lambda: cam.set_gain(settings.gain_db))
        self._call(
            "acquisition mode",
            lambda: cam.set_acquisition_mode(self._aravis.AcquisitionMode.CONTINUOUS),
        )
        if settings.trigger is TriggerMode.FREE_RUN:
            self._call("triggers off", cam.clear_triggers)
            if settings.frame_rate_hz is not None:
                rate = settings.frame_rate_hz
                self._call("frame rate", lambda: cam.set_frame_rate(rate))
        else:
            source = "Software" if settings.trigger is TriggerMode.SOFTWARE else settings.line
            available = self._call("trigger sources", cam.dup_available_trigger_sources) or []
            if source not in available:
                raise CameraConfigError(
                    self._id, f"trigger source {source!r} not among {list(available)}"
                )
            self._call("trigger", lambda: cam.set_trigger(source))
        applied = replace(
            settings,
            exposure_us=float(self._call("exposure", cam.get_exposure_time)),
            gain_db=float(self._call("gain", cam.get_gain)),
        )
        if settings.trigger is TriggerMode.FREE_RUN:
            applied = replace(applied, frame_rate_hz=float(self._call("rate", cam.get_frame_rate)))
        self._settings = applied
        return applied

    def start(self) -> None:
        if self._settings is None:
            raise CameraConfigError(self._id, "configure() before start()")
        self._stream = self._call("stream", lambda: self._cam.create_stream(None, None))
        if self._stream is None:
            raise CameraError(self._id, "Aravis could not create a stream")
        if self.is_gige:
            resend = self._aravis.GvStreamPacketResend
            self._stream.set_property(
                "packet-resend", resend.ALWAYS if self.packet_resend else resend.NEVER
            )
            self._stream.set_property("packet-timeout", self.packet_timeout_ms * 1000)
            self._stream.set_property("initial-packet-timeout", self.packet_timeout_ms * 1000)
            self._stream.set_property("frame-retention", self.frame_retention_ms * 1000)
        payload = self._call("payload", self._cam.get_payload)
        for _ in range(self.n_buffers):
            self._stream.push_buffer(self._aravis.Buffer.new_allocate(payload))
        self._last_raw = None
        self._last_seen = time.monotonic()
        self._call("start", self._cam.start_acquisition)

    def stop(self) -> None:
        if self._stream is not None and not self._dead:
            try:
                self._call("stop", self._cam.stop_acquisition)
            finally:
                self._stream = None

    def software_trigger(self) -> None:
        self._call("software trigger", self._cam.software_trigger)

    def read(self, timeout_s: float) -> RawFrame | FailedFrame | None:
        if self._stream is None:
            raise CameraError(self._id, "read() before start()")
        if self._control_lost.is_set():
            self._dead = True
            raise CameraDisconnectedError(self._id, "control of the camera lost (heartbeat)")
        buf = self._stream.timeout_pop_buffer(max(0, int(timeout_s * 1e6)))
        now = time.monotonic()
        if buf is None:
            if now - self._last_seen >= self.liveness_s:
                try:
                    self._check_alive()
                except CameraDisconnectedError:
                    self._dead = True
                    raise
                self._last_seen = time.monotonic()
            return None
        self._last_seen = now
        try:
            return self._decode(buf)
        finally:
            self._stream.push_buffer(buf)

    def statistics(self) -> dict[str, int]:
        """Aravis's stream counters (``n_completed_buffers``, ``n_failures``,
        ``n_missing_packets``, ``n_resend_requests``, ``n_resent_packets``, ...)."""
        stream = self._stream
        if stream is None or not hasattr(stream, "get_n_infos"):
            return {}
        return {
            stream.get_info_name(i): int(stream.get_info_uint64(i))
            for i in range(stream.get_n_infos())
            if stream.get_info_type(i).name == "guint64"
        }

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            self.stop()
        except CameraDisconnectedError:
            self._dead = True
        except CameraError:
            pass
        held = [self._stream, self._dev, self._cam]
        self._stream = self._dev = self._cam = None
        if self._dead:
            # Aravis's finalisers still talk to the camera (leave control, stream
            # registers), each write waiting out its GVCP retries: let a daemon thread
            # drop the last references so that close() returns at once.
            threading.Thread(target=_drop, args=(held,), daemon=True).start()

    # -- helpers ----------------------------------------------------------------------------

    def _decode(self, buf: Any) -> RawFrame | FailedFrame:
        sequence = self._advance(int(buf.get_frame_id()))
        status = buf.get_status()
        if status != self._aravis.BufferStatus.SUCCESS:
            return FailedFrame(sequence, status.value_nick)
        code = int(buf.get_image_pixel_format())
        fmt = self._format_of(code)
        if fmt is None:
            return FailedFrame(sequence, f"pixel format 0x{code:08x} not converted")
        try:
            image = to_image(
                buf.get_image_data(), buf.get_image_width(), buf.get_image_height(), fmt
            )
        except ValueError as exc:
            return FailedFrame(sequence, f"size-mismatch: {exc}")
        return RawFrame(image, fmt, sequence, int(buf.get_timestamp()))

    def _advance(self, raw: int) -> int:
        if self._last_raw is not None:
            self._sequence += unwrap_frame_id(self._last_raw, raw)
        self._last_raw = raw
        return self._sequence

    def _format_of(self, code: int) -> PixelFormat | None:
        for fmt in PixelFormat:
            if int(getattr(self._aravis, f"PIXEL_FORMAT_{_ARAVIS_NAMES[fmt]}")) == code:
                return fmt
        return None

    def _set_pixel_format(self, fmt: PixelFormat) -> None:
        available = self._cam.dup_available_pixel_formats_as_strings() or []
        if fmt.value not in available:
            raise CameraConfigError(
                self._id, f"pixel format {fmt.value} not among {list(available)}"
            )
        self._cam.set_pixel_format_from_string(fmt.value)

    def _check_alive(self) -> None:
        """One control-channel read; raises if the camera does not answer or we lost it."""
        if not self.is_gige:
            return
        try:
            value = self._dev.read_register(GVBS_CONTROL_CHANNEL_PRIVILEGE)
        except self._glib.Error as exc:
            raise CameraDisconnectedError(self._id, f"no answer: {exc.message}") from exc
        if int(value) & 0x3 == 0:
            raise CameraDisconnectedError(self._id, "control of the camera lost")

    def _call(self, what: str, fn: Any) -> Any:
        """Run an Aravis call; its GLib errors become typed camera errors."""
        if self._cam is None:
            raise CameraError(self._id, "closed")
        try:
            return fn()
        except self._glib.Error as exc:
            if exc.matches(self._aravis.device_error_quark(), self._aravis.DeviceError.TIMEOUT):
                self._dead = True
                raise CameraDisconnectedError(self._id, f"{what}: {exc.message}") from exc
            raise CameraConfigError(self._id, f"{what}: {exc.message}") from exc


def _drop(held: list[Any]) -> None:
    held.clear()


_ARAVIS_NAMES: Final = {
    PixelFormat.MONO8: "MONO_8",
    PixelFormat.RGB8: "RGB_8_PACKED",
    PixelFormat.BGR8: "BGR_8_PACKED",
    PixelFormat.BAYER_RG8: "BAYER_RG_8",
    PixelFormat.BAYER_GR8: "BAYER_GR_8",
    PixelFormat.BAYER_GB8: "BAYER_GB_8",
    PixelFormat.BAYER_BG8: "BAYER_BG_8",
}
