"""Record any frame source to an Azure Kinect ``.mkv`` (or a RealSense ``.bag``), safely.

:func:`record` streams frames from a :class:`~capture.source.FrameSource` into an
:class:`~capture.mkv_writer.MkvWriter` (MJPG colour, the source's calibration), one frame
in memory at a time. Whatever ends the recording, the file is closed properly and keeps
every frame written: the time limit, the frame limit, ``should_stop()``, the source
running dry, Ctrl-C (``KeyboardInterrupt``) or an exception from the source such as an
unplugged device; the last two are re-raised after the file is closed.

Colour: the writer makes a ``COLOR`` track when the first frame has colour; a source
without colour gives a depth(+IR)-only recording, which replays with ``color=None``.
IR is recorded whenever the first frame carries it (as k4arecorder does).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from capture.frames import CaptureError, RGBDFrame
from capture.mkv_writer import MkvWriter
from capture.source import FrameSource

SENSOR_TAG = "PINA_SENSOR"
"""Global tag naming a recording's camera when it is not an Azure Kinect (e.g. ``Femto Bolt``)."""
DROP_GAP_PERIODS = 1.5
"""A gap between consecutive timestamps longer than this many frame periods means frames
were dropped; ``round(gap / period) - 1`` of them."""


@dataclass
class RecordingSummary:
    """What :func:`record` wrote: ``frames`` written, ``dropped`` (from timestamp gaps),
    ``duration_s`` from the first to the last frame's timestamp plus one period."""

    path: Path
    frames: int
    dropped: int
    duration_s: float


class _DropCounter:
    """Counts frames missing between consecutive device timestamps (µs)."""

    def __init__(self, fps: int) -> None:
        self.period_us = 1e6 / max(fps, 1)
        self.first_us: int | None = None
        self.last_us: int | None = None
        self.dropped = 0

    def add(self, timestamp_us: int) -> None:
        if self.last_us is not None:
            gap = timestamp_us - self.last_us
            if gap > DROP_GAP_PERIODS * self.period_us:
                self.dropped += round(gap / self.period_us) - 1
        else:
            self.first_us = timestamp_us
        self.last_us = timestamp_us

    def reached(self, timestamp_us: int, seconds: float) -> bool:
        """True when a frame at ``timestamp_us`` would make the recording longer than
        ``seconds`` (half a period of slack for timestamp jitter: 1 s at 30 fps = 30 frames)."""
        return self.first_us is not None and timestamp_us - self.first_us >= seconds * 1e6 - self.period_us / 2

    def duration_s(self) -> float:
        if self.first_us is None or self.last_us is None:
            return 0.0
        return (self.last_us - self.first_us + self.period_us) / 1e6


def record(source: FrameSource, path: str | os.PathLike, *, seconds: float | None = None,
           max_frames: int | None = None, on_frame: Callable[[RGBDFrame, int], None] | None = None,
           should_stop: Callable[[], bool] | None = None) -> RecordingSummary:
    """Record ``source`` to ``path`` until a limit, a stop request or its end.

    Args:
        path: a ``.mkv`` (k4a layout; the source's modes must be k4a modes: Azure Kinect,
            Femto) or a ``.bag`` (RealSense layout; any sensor whose distortion is
            Brown-Conrady or none).
        seconds: recording length in device time (``round(seconds * fps)`` frames when
            none are dropped).
        max_frames: stop after this many frames.
        on_frame: called as ``on_frame(frame, frames_written)`` after each frame is
            written (progress bars, live previews).
        should_stop: polled before each frame; True ends the recording cleanly.

    The source's ``tags`` (when it has them, e.g. a replayed recording) are carried over.
    The source is not closed here: whoever opened it closes it.
    """
    drops = _DropCounter(source.fps)
    written = [0]

    def frames():
        for frame in source:
            if should_stop is not None and should_stop():
                return
            if seconds is not None and drops.reached(frame.timestamp_us, seconds):
                return
            yield frame
            written[0] += 1
            drops.add(frame.timestamp_us)
            if on_frame is not None:
                on_frame(frame, written[0])
            if max_frames is not None and written[0] >= max_frames:
                return

    if Path(path).suffix.lower() == ".bag":
        from capture.realsense_bag import write_realsense_bag

        write_realsense_bag(path, source.calibration, frames(), fps=source.fps, device_name=source.calibration.sensor)
        return RecordingSummary(Path(path), written[0], drops.dropped, drops.duration_s())
    if not source.calibration.is_k4a:
        raise CaptureError(f"A {source.calibration.sensor} records {source.calibration.depth_mode} depth, which is "
                           f"not an Azure Kinect mode; record it to a .bag instead of {Path(path).name}.")
    tags = dict(getattr(source, "tags", None) or {})
    if source.calibration.sensor != "Azure Kinect":  # a Femto: replay names it again (k4a tools ignore the tag)
        tags[SENSOR_TAG] = source.calibration.sensor
    writer = MkvWriter(path, source.calibration, source.fps, color_format="MJPG", write_ir=True, tags=tags or None)
    try:
        for frame in frames():
            writer.write(frame)
    finally:
        writer.close()
    return RecordingSummary(Path(path), writer.frames_written, drops.dropped, drops.duration_s())
