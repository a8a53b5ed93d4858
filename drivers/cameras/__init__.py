"""Cameras: one interface (:mod:`drivers.cameras.interface`) and its backends, and
the contracts of the camera devices: the camera model and calibration file
(:mod:`drivers.cameras.model`) and the capture bundle (:mod:`drivers.cameras.bundle`).

``aravis`` (:mod:`drivers.cameras.aravis`): GigE Vision / USB3 Vision through Aravis,
imported only when used (it needs PyGObject and Aravis's introspection data).
``sim`` (:mod:`drivers.cameras.simcam`): sim_hw's cameras over a Unix socket
(wire format: :mod:`drivers.cameras.simlink`).
"""

from drivers.cameras.interface import (
    BackendUnavailableError,
    Camera,
    CameraConfigError,
    CameraDisconnectedError,
    CameraError,
    CameraNotFoundError,
    CameraSettings,
    CameraStats,
    CameraTimeoutError,
    FailedFrame,
    Frame,
    FrameLostError,
    FrameSource,
    PixelFormat,
    RawFrame,
    TriggerMode,
    TriggerRecord,
    to_image,
)

__all__ = [
    "BackendUnavailableError",
    "Camera",
    "CameraConfigError",
    "CameraDisconnectedError",
    "CameraError",
    "CameraNotFoundError",
    "CameraSettings",
    "CameraStats",
    "CameraTimeoutError",
    "FailedFrame",
    "Frame",
    "FrameLostError",
    "FrameSource",
    "PixelFormat",
    "RawFrame",
    "TriggerMode",
    "TriggerRecord",
    "to_image",
]
