"""Live Azure Kinect capture through pyk4a (the optional extra ``pina-studio[kinect]``).

pyk4a wraps Microsoft's Azure Kinect Sensor SDK, which must be installed separately; this
module imports pyk4a only when a device is used, so everything else works without it.

What comes out is the project's own types: :class:`KinectSource` yields
:class:`~capture.frames.RGBDFrame` (RGB colour, uint16 depth in mm, IR, device timestamps
in µs) with the device's own factory calibration, parsed by
:meth:`Calibration.from_k4a_json` exactly as a recording's ``calibration.json`` is.
Modes are named as in k4arecorder files and our calibration tables (``NFOV_UNBINNED``,
``MJPG_720P``) and mapped to pyk4a's enums here.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from types import ModuleType

import cv2
import numpy as np

from capture.calibration import COLOR_FORMATS, DEPTH_MODES, Calibration, color_resolution_of
from capture.frames import CaptureError, RGBDFrame
from capture.source import LiveSource, import_sdk

INSTALL_HINT = ("The Azure Kinect needs pyk4a: install with `pip install pina-studio[kinect]` "
                "and Microsoft's Azure Kinect SDK.")
PLUG_IN_HINT = ("No Azure Kinect is connected: plug it into its power supply and a USB 3 port, "
                "and close other programs that use it.")
UNPLUGGED = "The Azure Kinect stopped sending frames (unplugged or powered off?)."

# The SDK's limits: these modes deliver at most 15 frames/s.
_MODES_UP_TO_15_FPS = {"WFOV_UNBINNED", "3072P"}
_FPS = (5, 15, 30)
_IMAGE_FORMATS = {"MJPG": "COLOR_MJPG", "NV12": "COLOR_NV12", "YUY2": "COLOR_YUY2", "BGRA": "COLOR_BGRA32"}


def _import_pyk4a() -> ModuleType:
    """pyk4a, or CaptureError with what to install (it also fails to import without the SDK)."""
    return import_sdk("pyk4a", INSTALL_HINT)


def kinect_status() -> tuple[bool, str]:
    """Whether an Azure Kinect can be used now, and one sentence saying so or what to do."""
    try:
        pyk4a = _import_pyk4a()
    except CaptureError as error:
        return False, str(error)
    count = pyk4a.connected_device_count()
    if count < 1:
        return False, PLUG_IN_HINT
    if k4a_device_name() != "Azure Kinect":
        return True, f"{count} Femto{'s are' if count > 1 else ' is'} connected through Orbbec's K4A wrapper."
    return True, f"{count} Azure Kinect{'s are' if count > 1 else ' is'} connected."


def k4a_device_name() -> str:
    """What pyk4a drives: ``Azure Kinect``, or ``Femto (Orbbec K4A wrapper)`` when the k4a
    library it loaded is Orbbec's wrapper (:func:`capture.orbbec.k4a_backend`). We never call
    the k4a transformation functions (which fail through the wrapper): points, registration
    and undistortion come from the raw calibration, the same code for both."""
    from capture.orbbec import ORBBEC_WRAPPER, k4a_backend

    return "Femto (Orbbec K4A wrapper)" if k4a_backend() == ORBBEC_WRAPPER else "Azure Kinect"


def kinect_config(pyk4a: ModuleType, depth_mode: str, color_mode: str, fps: int):
    """Our mode names → a ``pyk4a.Config`` (synchronised colour + depth captures).

    ``color_mode`` is ``FORMAT_RESOLUTION`` as in k4arecorder files, e.g. ``MJPG_720P``
    or ``BGRA_1080P``. Raises CaptureError for a mode or rate the device cannot do.
    """
    if depth_mode not in DEPTH_MODES or depth_mode == "PASSIVE_IR":
        raise CaptureError(f"Unknown Azure Kinect depth mode {depth_mode!r}; use one of "
                           f"{', '.join(m for m in DEPTH_MODES if m != 'PASSIVE_IR')}.")
    resolution = color_resolution_of(color_mode)
    color_format = color_mode.rsplit("_", 1)[0]
    if color_format not in COLOR_FORMATS:
        raise CaptureError(f"Unknown Azure Kinect colour format in {color_mode!r}; use one of "
                           f"{', '.join(COLOR_FORMATS)}.")
    if fps not in _FPS:
        raise CaptureError(f"The Azure Kinect runs at 5, 15 or 30 frames/s, not {fps}.")
    if fps > 15 and _MODES_UP_TO_15_FPS & {depth_mode, resolution}:
        raise CaptureError(f"The Azure Kinect runs {depth_mode} with {color_mode} at 15 frames/s at most, not {fps}.")
    return pyk4a.Config(
        color_resolution=getattr(pyk4a.ColorResolution, f"RES_{resolution}"),
        color_format=getattr(pyk4a.ImageFormat, _IMAGE_FORMATS[color_format]),
        depth_mode=getattr(pyk4a.DepthMode, depth_mode),
        camera_fps=getattr(pyk4a.FPS, f"FPS_{fps}"),
        synchronized_images_only=True,
    )


def _open_device(pyk4a: ModuleType, config, device_id: int):
    """Open and start device ``device_id``; CaptureError saying to plug it in if that fails."""
    device = pyk4a.PyK4A(config=config, device_id=device_id)
    try:
        device.start()
    except pyk4a.K4AException:
        raise CaptureError(f"Could not open Azure Kinect {device_id}. {PLUG_IN_HINT}") from None
    return device


def _stop_device(pyk4a: ModuleType, device) -> None:
    """Stop and close the device; an already-unplugged device cannot be stopped, which is fine."""
    try:
        if device.is_running:
            device.stop()
        elif device.opened:
            device.close()
    except pyk4a.K4AException:
        pass


def color_to_rgb(image: np.ndarray, color_format: str, size: tuple[int, int]) -> np.ndarray | None:
    """A colour image as pyk4a delivers it → ``(H, W, 3)`` uint8 RGB; ``None`` if undecodable.

    pyk4a gives MJPG as the JPEG's bytes (1-D uint8), BGRA as ``(H, W, 4)``, NV12 as
    ``(H * 3/2, W)`` and YUY2 as ``H × W × 2`` bytes. ``size`` is ``(W, H)``.
    """
    width, height = size
    if color_format == "MJPG":
        bgr = cv2.imdecode(np.frombuffer(image, np.uint8), cv2.IMREAD_COLOR)
        return None if bgr is None else cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    if color_format == "BGRA":
        return cv2.cvtColor(image, cv2.COLOR_BGRA2RGB)
    if color_format == "NV12":
        return cv2.cvtColor(image.reshape(height * 3 // 2, width), cv2.COLOR_YUV2RGB_NV12)
    return cv2.cvtColor(image.reshape(height, width, 2), cv2.COLOR_YUV2RGB_YUY2)


class KinectSource(LiveSource):
    """A :class:`capture.source.FrameSource` over a live Azure Kinect.

    Opens device ``device_id`` in the given modes and frame rate (5, 15 or 30) and reads
    its factory calibration. Iterating yields frames until :meth:`close`; a capture whose
    colour cannot be decoded is skipped with a warning. If the device stops delivering
    (unplugged, powered off: pyk4a raises ``K4AException`` or times out after
    ``timeout_ms``), the device is released and CaptureError is raised, so that a
    recorder can close its file with every frame so far.
    """

    def __init__(self, device_id: int = 0, depth_mode: str = "NFOV_UNBINNED", color_mode: str = "MJPG_720P",
                 fps: int = 30, timeout_ms: int = 1000) -> None:
        self._pyk4a = _import_pyk4a()
        config = kinect_config(self._pyk4a, depth_mode, color_mode, fps)
        self.fps = fps
        self.device_id = device_id
        self.timeout_ms = timeout_ms
        self._color_format = color_mode.rsplit("_", 1)[0]
        self._device = _open_device(self._pyk4a, config, device_id)
        try:
            self.calibration = replace(Calibration.from_k4a_json(self._device.calibration_raw, depth_mode, color_mode),
                                       sensor=k4a_device_name())
        except (CaptureError, self._pyk4a.K4AException) as error:
            self.close()
            raise CaptureError(f"Could not read the calibration of Azure Kinect {device_id} ({error}).") from None
        self._closed = False

    def _next(self):
        try:
            return self._device.get_capture(timeout=self.timeout_ms)
        except self._pyk4a.K4AException:
            self.close()
            raise CaptureError(UNPLUGGED) from None

    def _to_frame(self, capture, index: int) -> RGBDFrame | None:
        """One pyk4a capture → an RGBDFrame, or None (with a warning) if it is incomplete."""
        depth, raw_color = capture.depth, capture.color
        color = None
        if raw_color is not None:
            size = (self.calibration.color.width, self.calibration.color.height)
            color = color_to_rgb(raw_color, self._color_format, size)
        if depth is None or color is None:
            warnings.warn(f"Skipped Azure Kinect capture {index}: its depth or colour image is missing or corrupt.",
                          RuntimeWarning, stacklevel=3)
            return None
        return RGBDFrame(depth=np.ascontiguousarray(depth, np.uint16), color=color,
                         ir=None if capture.ir is None else np.ascontiguousarray(capture.ir, np.uint16),
                         timestamp_us=int(capture.depth_timestamp_usec), index=index,
                         color_timestamp_us=int(capture.color_timestamp_usec))

    def _release(self) -> None:
        if getattr(self, "_device", None) is not None:
            _stop_device(self._pyk4a, self._device)
            self._device = None


def record_with_sdk(path: str | Path, seconds: float, device_id: int = 0, depth_mode: str = "NFOV_UNBINNED",
                    color_mode: str = "MJPG_720P", fps: int = 30, timeout_ms: int = 1000,
                    on_capture: Callable[[int], None] | None = None) -> int:
    """Record ``seconds`` from a live device with the SDK's own recorder (k4arecorder's
    layout, written by Microsoft's code) through ``pyk4a.PyK4ARecord``.

    Returns the number of captures written. Whatever stops the recording (Ctrl-C, the
    device unplugged, an error), the file is flushed and closed with every capture so
    far; an unplugged device then raises CaptureError. ``on_capture(n)`` is called after
    each capture (progress).
    """
    pyk4a = _import_pyk4a()
    if not hasattr(pyk4a, "PyK4ARecord"):
        raise CaptureError("This pyk4a has no SDK recorder (PyK4ARecord): upgrade it with "
                           "`pip install -U pyk4a`, or record with `pina-studio record --source kinect`.")
    config = kinect_config(pyk4a, depth_mode, color_mode, fps)
    device = _open_device(pyk4a, config, device_id)
    written = 0
    try:
        record = pyk4a.PyK4ARecord(path=Path(path), config=config, device=device)
        try:
            record.create()
        except pyk4a.K4AException:
            raise CaptureError(f"Could not create the recording {path}; check that its folder exists "
                               "and is writable.") from None
        try:
            for _ in range(max(1, round(seconds * fps))):
                try:
                    capture = device.get_capture(timeout=timeout_ms)
                except pyk4a.K4AException:
                    raise CaptureError(f"{UNPLUGGED} {path} keeps the {written} captures recorded.") from None
                record.write_capture(capture)
                written += 1
                if on_capture is not None:
                    on_capture(written)
        finally:
            if record.created:
                record.flush()
                record.close()
    finally:
        _stop_device(pyk4a, device)
    return written
