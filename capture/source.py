"""The one contract every frame source keeps, and the one way to open a recording.

Every source, live or recorded, from any sensor, gives the rest of the program the same
two things, so that the pose tracker, the preprocessing and the fit never ask which camera
took the frames:

* a :class:`~capture.calibration.Calibration`: the depth camera's pixel intrinsics with its
  distortion model (Brown–Conrady, rational 6KT, inverse Brown–Conrady or none), the colour
  camera's, the depth → colour extrinsics (metres) and the sensor's name;
* :class:`~capture.frames.RGBDFrame` s whose depth is uint16 **millimetres** in depth-camera
  pixels (0 = no measurement) and whose colour is uint8 RGB in colour-camera pixels, with
  device timestamps in µs. The sensor's own depth scale (RealSense: its ``depth_units``;
  TUM PNGs: 1/5000 m; Open3D folders: 1/1000 m) is applied by the source, which reports it
  as ``depth_scale_m`` (metres per raw depth unit) for ``info``.

A *recording* (:class:`Recording`) is a source that also knows its length and seeks:
``frame_count``, ``frame(i)`` and ``duration_s``. :func:`open_recording` opens any of them
from a path: a k4a ``.mkv`` (Azure Kinect, Femto through Orbbec's K4A wrapper, ours), a
RealSense ``.bag``, or an RGB-D image folder (TUM, Open3D/Redwood, ``pina_rgbd.json``).
"""

from __future__ import annotations

import importlib
import os
from collections.abc import Iterator
from pathlib import Path
from types import ModuleType
from typing import Protocol, runtime_checkable

from capture.calibration import Calibration
from capture.frames import CaptureError, RGBDFrame, plural

RECORDING_SUFFIXES = (".mkv", ".bag")
"""File suffixes :func:`open_recording` reads (besides folders)."""


@runtime_checkable
class FrameSource(Protocol):
    """A stream of RGB-D frames with the calibration of the camera that took them.

    ``fps`` is the nominal frame rate; iterating yields frames in time order and ends
    when the source is exhausted (live sources: when closed). Sources are context
    managers; ``close()`` releases files and devices and is safe to call twice.
    """

    calibration: Calibration
    fps: int

    def __iter__(self) -> Iterator[RGBDFrame]: ...

    def close(self) -> None: ...

    def __enter__(self) -> FrameSource: ...

    def __exit__(self, *exc: object) -> None: ...


@runtime_checkable
class Recording(FrameSource, Protocol):
    """A recorded source: a known number of frames that can be read in any order.

    ``path`` is the file or folder; ``frame(i)`` the frame at position ``i`` (0-based,
    CaptureError outside); ``duration_s`` the time from the first frame to the last plus
    one period; ``depth_mode``/``color_mode`` as in :class:`Calibration` (``color_mode``
    None without colour); ``kind`` a few words naming the format (``info`` prints it).
    """

    path: Path
    depth_mode: str
    color_mode: str | None

    @property
    def frame_count(self) -> int: ...

    @property
    def duration_s(self) -> float: ...

    def frame(self, index: int) -> RGBDFrame: ...

    def __enter__(self) -> Recording: ...


def import_sdk(name: str, install_hint: str) -> ModuleType:
    """A camera SDK's Python module, or CaptureError with ``install_hint`` (the module is absent,
    or its native library was not found)."""
    try:
        return importlib.import_module(name)
    except ImportError:
        raise CaptureError(install_hint) from None


class LiveSource:
    """The shared half of a live camera (:mod:`capture.kinect`, :mod:`capture.orbbec`,
    :mod:`capture.realsense`): frames until :meth:`close`, ``close`` safe to call twice, the
    context manager.

    Subclasses implement :meth:`_next` (the camera's next frame set; it closes the source and
    raises CaptureError when the camera stopped), :meth:`_to_frame` and :meth:`_release`.
    """

    _closed = False

    def __iter__(self) -> Iterator[RGBDFrame]:
        index = 0
        while not self._closed:
            raw = self._next()
            frame = None if raw is None else self._to_frame(raw, index)
            if frame is not None:
                yield frame
                index += 1

    def _next(self) -> object | None:
        """The camera's next frame set, or None for a wait that timed out once (try again)."""
        raise NotImplementedError

    def _to_frame(self, raw, index: int) -> RGBDFrame | None:
        """One frame set → an RGBDFrame, or None (with a warning) when it is incomplete."""
        raise NotImplementedError

    def _release(self) -> None:
        """Stop the camera and drop its handle; nothing to do when it is already released."""
        raise NotImplementedError

    def close(self) -> None:
        """Stop the camera and release it; safe to call twice."""
        self._release()
        self._closed = True

    def __enter__(self):
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class IndexedRecording:
    """The shared half of a recording whose frames are addressed by index: iteration, the
    context manager, ``duration_s`` from the timestamps (µs) of :meth:`_timestamps_us`.

    Subclasses set ``path``, ``calibration``, ``fps``, ``depth_mode``, ``color_mode``,
    ``kind``, ``depth_scale_m`` and implement ``frame_count``, ``frame`` and ``_timestamps_us``.
    """

    path: Path
    calibration: Calibration
    fps: int
    kind: str = "recording"
    depth_scale_m: float = 0.001
    truncation = None
    tags: dict[str, str] = {}

    @property
    def frame_count(self) -> int:
        raise NotImplementedError

    def frame(self, index: int) -> RGBDFrame:
        raise NotImplementedError

    def _timestamps_us(self) -> list[int]:
        raise NotImplementedError

    @property
    def duration_s(self) -> float:
        times = self._timestamps_us()
        return 0.0 if not times else (times[-1] - times[0]) / 1e6 + 1.0 / max(self.fps, 1)

    def _check_index(self, index: int) -> None:
        if not 0 <= index < self.frame_count:
            raise CaptureError(f"{self.path} has {plural(self.frame_count, 'frame')}; there is no frame {index}.")

    def __iter__(self) -> Iterator[RGBDFrame]:
        for index in range(self.frame_count):
            yield self.frame(index)

    def close(self) -> None:
        """Nothing stays open between frames; safe to call twice."""

    def __enter__(self):
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def open_recording(path: str | os.PathLike) -> Recording:
    """Open a recording of any supported kind for replay, by what ``path`` is.

    ``.mkv``: k4a layout (:class:`capture.mkv_reader.MkvReader`); ``.bag``: a RealSense
    recording (:class:`capture.realsense_bag.BagRecording`); a folder: RGB-D images
    (:func:`capture.rgbd_folder.open_folder`). Raises CaptureError, one sentence, for
    anything else or a file that cannot be read.
    """
    path = recording_path(path)
    if not path.exists():
        raise CaptureError(f"{path} does not exist; give a .mkv, a .bag or an RGB-D image folder.")
    if path.is_dir():
        from capture.rgbd_folder import open_folder

        return open_folder(path)
    if path.suffix.lower() == ".bag":
        from capture.realsense_bag import BagRecording

        return BagRecording(path)
    from capture.mkv_reader import MkvReader

    return MkvReader(path)


RGBD_FOLDER_MARKS = ("depth.txt", "pina_rgbd.json", "depth")  # what makes a folder an RGB-D sequence: TUM, ours, Open3D
_FOLDER_FILES = ("depth.txt", "rgb.txt", "pina_rgbd.json", "camera_intrinsic.json")  # named for their folder


def recording_path(path: str | os.PathLike) -> Path:
    """The path :func:`open_recording` reads for ``path``: an RGB-D folder's for one of its
    index files (``depth.txt``, ``pina_rgbd.json``, ...), else ``path`` itself."""
    path = Path(path)
    if path.suffix.lower() != ".mkv" and path.name.lower() in _FOLDER_FILES:
        return path.parent
    return path


def is_rgbd_folder(path: str | os.PathLike) -> bool:
    """Whether ``path`` is a folder that :func:`open_recording` reads as RGB-D images (it has
    one of :data:`RGBD_FOLDER_MARKS`; whether its images are whole is checked when it is opened)."""
    path = Path(path)
    return path.is_dir() and any((path / mark).exists() for mark in RGBD_FOLDER_MARKS)


def recordings_in(folder: str | os.PathLike) -> list[Path]:
    """The recordings directly in ``folder``, sorted by name: its ``.mkv`` and ``.bag`` files
    and its RGB-D image subfolders (deeper folders are not searched)."""
    return sorted(path for path in Path(folder).iterdir()
                  if (path.is_file() and path.suffix.lower() in RECORDING_SUFFIXES) or is_rgbd_folder(path))


def recording_stamp(path: str | os.PathLike) -> tuple[int, int]:
    """``(size in bytes, newest mtime in ns)`` of a recording, so caches derived from it
    (poses, FrameSets) notice a change: the file's own, or for a folder the total over
    every file in it and the newest of their times."""
    path = Path(path)
    if not path.is_dir():
        info = path.stat()
        return info.st_size, info.st_mtime_ns
    size, newest = 0, path.stat().st_mtime_ns
    for root, _dirs, files in os.walk(path):
        for name in files:
            info = os.stat(os.path.join(root, name))
            size, newest = size + info.st_size, max(newest, info.st_mtime_ns)
    return size, newest
