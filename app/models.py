"""Plain, Qt-free state of the capture side of the window (napari's model/view split).

The Qt views in :mod:`app.views` display these objects and the window mutates them; they
hold no widgets and import no Qt, so their rules are tested without a display.
"""

from __future__ import annotations

import enum
import time
from dataclasses import dataclass, field
from pathlib import Path

from capture.recording import DROP_GAP_PERIODS

MAX_RECENT_FILES = 8
RECORD_FPS_CHOICES = (5, 15, 30)

CAPTURE_GUIDE = (
    "1. Stand 1.5-2.5 m from the camera, the whole body in view, in an A-pose facing it "
    "(arms 45° down and away from the body).\n"
    "2. When the countdown ends, turn slowly on the spot: one full turn in the recording.\n"
    "3. While turning, move your arms and legs a little: bend elbows and knees, lift the arms."
)
"""What the person being captured does; shown beside the Record button."""


class SourceKind(enum.Enum):
    """Where the frames on screen come from."""

    NONE = "none"
    SYNTHETIC = "synthetic"
    KINECT = "kinect"
    RECORDING = "recording"

    @property
    def is_live(self) -> bool:
        """Live sources can be recorded; a recording can only be replayed."""
        return self in (SourceKind.SYNTHETIC, SourceKind.KINECT)


def add_recent(recent: list[str], path: str | Path, limit: int = MAX_RECENT_FILES) -> list[str]:
    """``recent`` with ``path`` moved to the front (absolute, without duplicates), at most
    ``limit`` long."""
    entry = str(Path(path).resolve())
    return [entry] + [p for p in recent if p != entry][: limit - 1]


@dataclass
class RecordingInfo:
    """What the replay bar needs to know about an opened ``.mkv``."""

    path: Path
    frame_count: int
    fps: int
    duration_s: float
    depth_mode: str
    color_mode: str | None


@dataclass
class ReplayState:
    """Position and play state of a recording being replayed (frames 0-based)."""

    frame_count: int = 0
    fps: int = 30
    index: int = 0
    playing: bool = False

    def clamp(self, index: int) -> int:
        """``index`` limited to the recording's frames."""
        return max(0, min(index, self.frame_count - 1))

    def label(self) -> str:
        """The frame counter text: ``frame 12 / 90  0.40 s``."""
        if self.frame_count == 0:
            return "no recording"
        return f"frame {self.index + 1} / {self.frame_count}   {self.index / max(self.fps, 1):.2f} s"


@dataclass
class RecordingProgress:
    """Live figures of a recording in progress, from each written frame's device time (µs).

    ``dropped`` counts frames missing between consecutive timestamps by the same rule as
    :func:`capture.recording.record` (a gap over ``DROP_GAP_PERIODS`` periods); the
    summary that ``record`` returns at the end is authoritative.
    """

    fps: int
    target_s: float
    frames: int = 0
    dropped: int = 0
    first_us: int | None = None
    last_us: int | None = None

    def add(self, timestamp_us: int, frames_written: int) -> None:
        """Account for one frame written at device time ``timestamp_us``."""
        period_us = 1e6 / max(self.fps, 1)
        if self.last_us is not None:
            gap = timestamp_us - self.last_us
            if gap > DROP_GAP_PERIODS * period_us:
                self.dropped += round(gap / period_us) - 1
        else:
            self.first_us = timestamp_us
        self.last_us = timestamp_us
        self.frames = frames_written

    @property
    def elapsed_s(self) -> float:
        """Recorded device time so far (seconds), each frame lasting one period."""
        if self.first_us is None or self.last_us is None:
            return 0.0
        return (self.last_us - self.first_us) / 1e6 + 1.0 / max(self.fps, 1)

    def label(self) -> str:
        """``1.20 / 3.00 s   36 frames   0 dropped``."""
        return f"{self.elapsed_s:.2f} / {self.target_s:.2f} s   {self.frames} frames   {self.dropped} dropped"


@dataclass
class Countdown:
    """Seconds left before a recording starts; ``tick()`` once a second."""

    remaining: int

    def tick(self) -> bool:
        """One second passed; True when the countdown is over."""
        self.remaining = max(0, self.remaining - 1)
        return self.remaining == 0


@dataclass
class RateMeter:
    """Frames per second over a sliding window of recent display times (``time.perf_counter``)."""

    window_s: float = 2.0
    times: list[float] = field(default_factory=list)

    def tick(self, now: float | None = None) -> None:
        now = time.perf_counter() if now is None else now
        self.times.append(now)
        while self.times and now - self.times[0] > self.window_s:
            self.times.pop(0)

    @property
    def fps(self) -> float:
        if len(self.times) < 2:
            return 0.0
        return (len(self.times) - 1) / (self.times[-1] - self.times[0])
