"""Frame sources and recording: Azure Kinect (pyk4a), k4a ``.mkv`` replay and writing,
the synthetic renderer, and calibration. No Qt here."""

from capture.calibration import Calibration, CameraIntrinsics
from capture.frames import CaptureError, RGBDFrame

__all__ = ["Calibration", "CameraIntrinsics", "CaptureError", "RGBDFrame"]
