"""Intel RealSense (D400 series): calibration from librealsense's terms, and the live camera
through pyrealsense2 (the optional extra ``pina-studio[realsense]``).

librealsense describes a stream by ``rs2_intrinsics`` (``width, height, ppx, ppy, fx, fy``
in pixels, pixel centres at integers, ``model``, ``coeffs = [k1, k2, p1, p2, k3]``) and the
step between two streams by ``rs2_extrinsics`` (``rotation`` 9 floats **column-major**,
``translation`` metres; ``p_to = R p_from + t``). :func:`~capture.realsense_format.realsense_intrinsics` and
:func:`~capture.realsense_format.realsense_calibration` turn those into our :class:`~capture.calibration.Calibration`;
the ``.bag`` reader (:mod:`capture.realsense_bag`) and the live source share them.

Distortion models: ``Brown Conrady`` (D400 depth and infrared, usually all zeros) maps to our
forward Brown–Conrady; ``Inverse Brown Conrady`` (D400 colour) keeps its coefficients with
:attr:`CameraIntrinsics.inverse_brown_conrady`; ``Modified Brown Conrady`` is librealsense's
forward model with the tangential terms taken after the radial scaling, close to Brown–Conrady
for the small coefficients it is used with, so it is read as Brown–Conrady; ``None`` is a
pinhole. Depth arrives as ``depth_units`` metres per unit (D435: 0.001, D405: 0.0001) and is
converted to the frames' millimetres.
"""

from __future__ import annotations

import warnings
from types import ModuleType

import numpy as np

from capture.calibration import CameraIntrinsics
from capture.frames import CaptureError, RGBDFrame
from capture.realsense_format import color_to_rgb, column_major_rotation, realsense_calibration, realsense_intrinsics
from capture.rgbd_folder import to_millimetres
from capture.source import LiveSource, import_sdk

INSTALL_HINT = "The RealSense needs pyrealsense2: install with `pip install pina-studio[realsense]`."
PLUG_IN_HINT = "No RealSense camera is connected: plug it into a USB 3 port and close other programs that use it."
UNPLUGGED = "The RealSense stopped sending frames (unplugged?)."


# ------------------------------------------------------------------------ live camera
def _import_pyrealsense2() -> ModuleType:
    return import_sdk("pyrealsense2", INSTALL_HINT)


def realsense_status() -> tuple[bool, str]:
    """Whether a RealSense can be used now, and one sentence saying so or what to do."""
    try:
        rs = _import_pyrealsense2()
        devices = list(rs.context().query_devices())
    except CaptureError as error:
        return False, str(error)
    except RuntimeError as error:
        return False, f"librealsense cannot list cameras ({error})."
    if not devices:
        return False, PLUG_IN_HINT
    name = devices[0].get_info(rs.camera_info.name)
    return True, f"{name} is connected." if len(devices) == 1 else f"{len(devices)} RealSense cameras are connected."


def _intrinsics_of(profile) -> CameraIntrinsics:
    i = profile.as_video_stream_profile().get_intrinsics()
    return realsense_intrinsics(i.width, i.height, i.fx, i.fy, i.ppx, i.ppy, i.model, i.coeffs)


class RealSenseSource(LiveSource):
    """A :class:`capture.source.FrameSource` over a live RealSense through pyrealsense2.

    Starts a pipeline with depth (z16) and colour (rgb8) at the given sizes and rate, reads
    the depth scale, both streams' intrinsics and the depth → colour extrinsics from the
    stream profiles. Iterating yields frames until :meth:`close`; when the camera stops
    delivering (``wait_for_frames`` raises), the pipeline is stopped and CaptureError
    raised, so a recorder closes its file with every frame so far.
    """

    def __init__(self, depth_size: tuple[int, int] = (848, 480), color_size: tuple[int, int] = (1280, 720),
                 fps: int = 30, timeout_ms: int = 1000) -> None:
        rs = self._rs = _import_pyrealsense2()
        config = rs.config()
        config.enable_stream(rs.stream.depth, depth_size[0], depth_size[1], rs.format.z16, fps)
        config.enable_stream(rs.stream.color, color_size[0], color_size[1], rs.format.rgb8, fps)
        self.fps, self.timeout_ms, self._closed = fps, timeout_ms, False
        self._pipeline = rs.pipeline()
        try:
            profile = self._pipeline.start(config)
        except RuntimeError as error:
            self._pipeline = None
            raise CaptureError(f"Could not start the RealSense at {depth_size[0]}x{depth_size[1]} depth, "
                               f"{color_size[0]}x{color_size[1]} colour, {fps} fps ({error}). {PLUG_IN_HINT}") from None
        try:
            device = profile.get_device()
            self.depth_scale_m = float(device.first_depth_sensor().get_depth_scale())
            depth_profile, color_profile = profile.get_stream(rs.stream.depth), profile.get_stream(rs.stream.color)
            extrinsics = depth_profile.get_extrinsics_to(color_profile)
            self.calibration = realsense_calibration(
                _intrinsics_of(depth_profile), _intrinsics_of(color_profile),
                column_major_rotation(extrinsics.rotation), np.asarray(extrinsics.translation, np.float64),
                sensor=str(device.get_info(rs.camera_info.name)))
        except (RuntimeError, CaptureError) as error:
            self.close()
            raise CaptureError(f"Could not read the RealSense calibration ({error}).") from None

    def _next(self):
        try:
            return self._pipeline.wait_for_frames(self.timeout_ms)
        except RuntimeError:
            self.close()
            raise CaptureError(UNPLUGGED) from None

    def _to_frame(self, frames, index: int) -> RGBDFrame | None:
        """One frameset → an RGBDFrame (depth in mm, RGB colour, µs), or None with a warning."""
        depth, color = frames.get_depth_frame(), frames.get_color_frame()
        if not depth or not color:
            warnings.warn(f"Skipped RealSense frameset {index}: its depth or colour frame is missing.",
                          RuntimeWarning, stacklevel=3)
            return None
        cam = self.calibration.color
        rgb = color_to_rgb(np.asanyarray(color.get_data()), "rgb8", cam.width, cam.height)
        return RGBDFrame(depth=to_millimetres(np.asanyarray(depth.get_data()), self.depth_scale_m), color=rgb,
                         timestamp_us=int(round(depth.get_timestamp() * 1000)), index=index,
                         color_timestamp_us=int(round(color.get_timestamp() * 1000)))

    def _release(self) -> None:
        if getattr(self, "_pipeline", None) is not None:
            try:
                self._pipeline.stop()
            except RuntimeError:
                pass  # already stopped or unplugged
            self._pipeline = None
