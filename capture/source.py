"""The one interface every frame source implements (Kinect, ``.mkv`` replay, synthetic)."""

from __future__ import annotations

from typing import Iterator, Protocol, runtime_checkable

from capture.calibration import Calibration
from capture.frames import RGBDFrame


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

    def __enter__(self) -> "FrameSource": ...

    def __exit__(self, *exc: object) -> None: ...
