"""Orbbec Femto Bolt / Femto Mega, live, through pyorbbecsdk (the optional extra
``pina-studio[orbbec]``), and the detection of Orbbec's K4A wrapper behind pyk4a.

The Femto's depth camera has the Azure Kinect's modes (NFOV 640×576 / 320×288, WFOV
1024×1024 / 512×512), so a Femto source names them with k4a mode names and its frames record
to our k4a-layout ``.mkv`` and replay exactly as a Kinect's. pyorbbecsdk gives per stream
profile ``get_intrinsic()`` (``fx, fy, cx, cy, width, height`` in pixels),
``get_distortion()`` (``k1..k6, p1, p2``: the rational Brown–Conrady model that the Azure
Kinect uses too) and ``get_extrinsic_to(other)`` (``rot`` 3×3 row-major, ``transform`` in
**millimetres**, ``p_other = R p + t``); depth frames carry ``get_depth_scale()``, the
millimetres per raw unit (1 on a Femto).

Orbbec's K4A wrapper is a drop-in ``k4a`` library built on the Orbbec SDK: pyk4a then runs a
Femto as if it were an Azure Kinect (:class:`capture.kinect.KinectSource`).
:func:`k4a_backend` tells which library pyk4a loaded, so the source picker can name it.
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path
from types import ModuleType
from typing import cast

import cv2
import numpy as np

from capture.calibration import COLOR_RESOLUTIONS, DEPTH_MODES, Calibration, CameraIntrinsics
from capture.frames import CaptureError, RGBDFrame
from capture.source import LiveSource, import_sdk

INSTALL_HINT = "The Femto needs pyorbbecsdk: install with `pip install pina-studio[orbbec]`."
PLUG_IN_HINT = ("No Orbbec camera is connected: plug the Femto into its power supply and a USB 3 port, "
                "and close other programs that use it.")
UNPLUGGED = "The Femto stopped sending frames (unplugged or powered off?)."
ORBBEC_WRAPPER = "Orbbec K4A wrapper"
AZURE_SDK = "Azure Kinect SDK"


def _import_pyorbbecsdk() -> ModuleType:
    return import_sdk("pyorbbecsdk", INSTALL_HINT)


def orbbec_status() -> tuple[bool, str]:
    """Whether an Orbbec camera can be used through pyorbbecsdk, and one sentence why."""
    try:
        ob = _import_pyorbbecsdk()
        devices = ob.Context().query_devices()
        count = devices.get_count()
    except CaptureError as error:
        return False, str(error)
    except Exception as error:  # pyorbbecsdk raises OBError, a RuntimeError in some builds
        return False, f"The Orbbec SDK cannot list cameras ({error})."
    if count < 1:
        return False, PLUG_IN_HINT
    name = devices.get_device_by_index(0).get_device_info().get_name()
    return True, f"{name} is connected." if count == 1 else f"{count} Orbbec cameras are connected."


def k4a_backend(maps: str | None = None) -> str | None:
    """Which ``k4a`` library the running pyk4a uses: :data:`ORBBEC_WRAPPER` when the Orbbec
    SDK is loaded beside it (Linux: ``/proc/self/maps``; elsewhere an OrbbecSDK library in
    the k4a library's folder), :data:`AZURE_SDK` otherwise, None when none is loaded."""
    if maps is None:
        try:
            maps = Path("/proc/self/maps").read_text()
        except OSError:
            maps = ""
    libraries = {line.split()[-1] for line in maps.splitlines() if "/" in line}
    if not any("k4a" in Path(lib).name.lower() for lib in libraries):
        return _k4a_backend_by_folder()
    return ORBBEC_WRAPPER if any("orbbecsdk" in Path(lib).name.lower() for lib in libraries) else AZURE_SDK


def _k4a_backend_by_folder() -> str | None:
    """Windows/macOS: pyk4a's k4a library folder holds OrbbecSDK too when it is the wrapper."""
    import sys

    pyk4a = sys.modules.get("pyk4a")
    if pyk4a is None or not getattr(pyk4a, "__file__", None):
        return None
    folders = [Path(cast(str, pyk4a.__file__)).parent,
               *(Path(p) for p in os.environ.get("PATH", "").split(os.pathsep) if p)]
    for folder in folders:
        try:
            names = [name.lower() for name in os.listdir(folder)]
        except OSError:
            continue
        if any(name.startswith("k4a.") or name.startswith("libk4a.") for name in names):
            return ORBBEC_WRAPPER if any("orbbecsdk" in name for name in names) else AZURE_SDK
    return None


def orbbec_intrinsics(intrinsic, distortion) -> CameraIntrinsics:
    """pyorbbecsdk ``OBCameraIntrinsic`` + ``OBCameraDistortion`` → ours (rational Brown–Conrady)."""
    k = cast("tuple[float, float, float, float, float, float]",
             tuple(float(getattr(distortion, f"k{i}")) for i in range(1, 7)))
    return CameraIntrinsics(int(intrinsic.width), int(intrinsic.height), float(intrinsic.fx), float(intrinsic.fy),
                            float(intrinsic.cx), float(intrinsic.cy), k=k, p1=float(distortion.p1),
                            p2=float(distortion.p2))


def k4a_mode_names(depth: CameraIntrinsics, color: CameraIntrinsics, color_format: str = "MJPG") -> tuple[str, str]:
    """The k4a mode names of a Femto's image sizes; CaptureError for a size the Kinect lacks."""
    depth_mode = next((name for name, g in DEPTH_MODES.items() if g.size == (depth.width, depth.height)
                       and name != "PASSIVE_IR"), None)
    resolution = next((name for name, g in COLOR_RESOLUTIONS.items() if g.size == (color.width, color.height)), None)
    if depth_mode is None or resolution is None:
        raise CaptureError(f"The Femto runs {depth.width}x{depth.height} depth with {color.width}x{color.height} "
                           "colour, which is not an Azure Kinect mode; choose NFOV/WFOV depth and 720p-2160p colour.")
    return depth_mode, f"{color_format}_{resolution}"


def _color_to_rgb(ob: ModuleType, frame) -> np.ndarray | None:
    """A pyorbbecsdk colour frame → ``(H, W, 3)`` uint8 RGB; None if it cannot be decoded."""
    width, height = frame.get_width(), frame.get_height()
    data = np.frombuffer(bytes(frame.get_data()), np.uint8) if not isinstance(frame.get_data(), np.ndarray) \
        else np.asarray(frame.get_data(), np.uint8).ravel()
    fmt = frame.get_format()
    if fmt == ob.OBFormat.RGB and data.size == width * height * 3:
        return data.reshape(height, width, 3).copy()
    if fmt == ob.OBFormat.BGR and data.size == width * height * 3:
        return cv2.cvtColor(data.reshape(height, width, 3), cv2.COLOR_BGR2RGB)
    if fmt == ob.OBFormat.MJPG:
        bgr = cv2.imdecode(data, cv2.IMREAD_COLOR)
        return None if bgr is None else cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    if fmt == ob.OBFormat.YUYV and data.size == width * height * 2:
        return cv2.cvtColor(data.reshape(height, width, 2), cv2.COLOR_YUV2RGB_YUY2)
    return None


class OrbbecSource(LiveSource):
    """A :class:`capture.source.FrameSource` over a live Femto Bolt / Mega through pyorbbecsdk.

    Opens depth (Y16) and colour (MJPG, else RGB) at the given sizes and rate, with frame
    sync; reads both profiles' intrinsics and distortion and the depth → colour extrinsics.
    Iterating yields frames until :meth:`close`; a frameset without depth or decodable colour
    is skipped with a warning; when the camera stops delivering for ``timeout_ms`` twice in a
    row (``wait_for_frames`` returns None), CaptureError is raised after stopping the pipeline.
    """

    def __init__(self, depth_size: tuple[int, int] = (640, 576), color_size: tuple[int, int] = (1280, 720),
                 fps: int = 30, timeout_ms: int = 1000) -> None:
        ob = self._ob = _import_pyorbbecsdk()
        self.fps, self.timeout_ms, self._closed, self._misses = fps, timeout_ms, False, 0
        try:
            self._pipeline = ob.Pipeline()
        except Exception:
            raise CaptureError(PLUG_IN_HINT) from None
        try:
            depth_profile = self._profile(ob.OBSensorType.DEPTH_SENSOR, depth_size, (ob.OBFormat.Y16,))
            color_profile = self._profile(ob.OBSensorType.COLOR_SENSOR, color_size, (ob.OBFormat.MJPG, ob.OBFormat.RGB))
            config = ob.Config()
            config.enable_stream(depth_profile)
            config.enable_stream(color_profile)
            self._pipeline.enable_frame_sync()
            self._pipeline.start(config)
        except CaptureError:
            self._pipeline = None
            raise
        except Exception as error:
            self._pipeline = None
            raise CaptureError(f"Could not start the Femto ({error}). {PLUG_IN_HINT}") from None
        self.calibration = self._calibration(depth_profile, color_profile)

    def _profile(self, sensor, size: tuple[int, int], formats: tuple):
        profiles = self._pipeline.get_stream_profile_list(sensor)
        for fmt in formats:
            try:
                profile = profiles.get_video_stream_profile(size[0], size[1], fmt, self.fps)
            except Exception:  # OBError: no such profile
                profile = None
            if profile is not None:
                return profile
        raise CaptureError(f"The Femto has no {size[0]}x{size[1]} {sensor.name.split('_')[0].lower()} stream at "
                           f"{self.fps} fps.")

    def _calibration(self, depth_profile, color_profile) -> Calibration:
        try:
            depth = orbbec_intrinsics(depth_profile.get_intrinsic(), depth_profile.get_distortion())
            color = orbbec_intrinsics(color_profile.get_intrinsic(), color_profile.get_distortion())
            extrinsic = depth_profile.get_extrinsic_to(color_profile)
            R = np.asarray(extrinsic.rot, np.float64).reshape(3, 3)
            t = np.asarray(extrinsic.transform, np.float64).reshape(3) / 1000.0  # mm → m
            name = self._pipeline.get_device().get_device_info().get_name()
        except Exception as error:
            self.close()
            raise CaptureError(f"Could not read the Femto's calibration ({error}).") from None
        depth_mode, color_mode = k4a_mode_names(depth, color)  # recordings store MJPG colour
        return Calibration(depth, color, R, t, depth_mode, color_mode, sensor=str(name))

    def _next(self):
        frames = self._pipeline.wait_for_frames(self.timeout_ms)
        self._misses = 0 if frames is not None else self._misses + 1
        if self._misses >= 2:
            self.close()
            raise CaptureError(UNPLUGGED)
        return frames

    def _to_frame(self, frames, index: int) -> RGBDFrame | None:
        depth_frame, color_frame = frames.get_depth_frame(), frames.get_color_frame()
        color = None if color_frame is None else _color_to_rgb(self._ob, color_frame)
        if depth_frame is None or color is None:
            warnings.warn(f"Skipped Femto frameset {index}: its depth or colour image is missing or corrupt.",
                          RuntimeWarning, stacklevel=3)
            return None
        width, height = depth_frame.get_width(), depth_frame.get_height()
        raw = np.frombuffer(bytes(depth_frame.get_data()), np.uint16).reshape(height, width)
        scale_mm = float(depth_frame.get_depth_scale())
        depth = raw.copy() if scale_mm == 1.0 else np.clip(np.rint(raw * scale_mm), 0, 65535).astype(np.uint16)
        return RGBDFrame(depth=depth, color=color, timestamp_us=int(depth_frame.get_timestamp_us()), index=index,
                         color_timestamp_us=int(color_frame.get_timestamp_us()))

    def _release(self) -> None:
        if getattr(self, "_pipeline", None) is not None:
            try:
                self._pipeline.stop()
            except Exception:
                pass  # unplugged: nothing left to stop
            self._pipeline = None
