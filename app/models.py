"""Plain, Qt-free state of the window's capture and fit sides (napari's model/view split).

The Qt views in :mod:`app.views` display these objects and the window mutates them; they
hold no widgets and import no Qt, so their rules are tested without a display.
"""

from __future__ import annotations

import enum
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from capture.recording import DROP_GAP_PERIODS
from core.files import CANONICAL_MESH, CHECKPOINT, DRAFT_FOLDER, REFINED_POSES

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
    ORBBEC = "orbbec"
    REALSENSE = "realsense"
    RECORDING = "recording"

    @property
    def is_live(self) -> bool:
        """Live sources can be recorded; a recording can only be replayed."""
        return self in (SourceKind.SYNTHETIC, SourceKind.KINECT, SourceKind.ORBBEC, SourceKind.REALSENSE)

    @property
    def recording_suffix(self) -> str:
        """What a recording of this source is written as: a RealSense's modes are not k4a
        modes, so it records to a ``.bag``; every other source to a k4a ``.mkv``."""
        return ".bag" if self is SourceKind.REALSENSE else ".mkv"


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


# ---------------------------------------------------------------------- fit
FIT_STAGES = ("poses", "preprocess", "draft", "refine", "pretrain", "fit", "polish", "mesh", "texture")
"""The stages of :func:`core.pipeline.fit_recording` in the order they run (``done`` ends it)."""
DRAFT_STAGES = ("draft", "refine")
"""The stages only a fit with a draft runs (``FitConfig.draft_iterations`` > 0)."""
POLISH_STAGE = "polish"
"""The stage only a fit with a pose polish runs (``FitConfig.polish_iterations`` > 0, poses optimised)."""
FIT_STAGE_LABELS = {"preprocess": "Preprocess", "poses": "Poses", "draft": "Draft", "refine": "Refine poses",
                    "pretrain": "Pretrain", "fit": "Fit", "polish": "Polish poses", "mesh": "Mesh",
                    "texture": "Texture"}


def fit_stages(draft: bool, polish: bool = False) -> tuple[str, ...]:
    """The stages a fit runs, in order: :data:`FIT_STAGES` less the draft's and the polish where
    the fit runs none."""
    skipped = (() if draft else DRAFT_STAGES) + (() if polish else (POLISH_STAGE,))
    return tuple(stage for stage in FIT_STAGES if stage not in skipped)


def default_avatar_folder(recording: str | Path) -> Path:
    """Where a recording's avatar goes by default: ``NAME_avatar/`` beside ``NAME.mkv``."""
    recording = Path(recording)
    return recording.parent / f"{recording.stem}_avatar"


class FitFolderState(enum.Enum):
    """What an avatar folder holds, which decides the Fit button: Fit, Resume or Refit."""

    NEW = "Fit"              # no checkpoint: a fresh fit
    RESUMABLE = "Resume"     # an interrupted fit's checkpoint (or its draft's), newer than any finished mesh
    FINISHED = "Refit"       # a finished fit: its mesh is newer than the checkpoint; fit again from scratch


def fit_folder_state(avatar_folder: str | Path) -> FitFolderState:
    """Classify ``avatar_folder`` by its checkpoint and canonical mesh (file times)."""
    folder = Path(avatar_folder)
    checkpoint, mesh = folder / CHECKPOINT, folder / CANONICAL_MESH
    if not checkpoint.is_file():
        drafted = (folder / DRAFT_FOLDER / CHECKPOINT).is_file() or (folder / REFINED_POSES).is_file()
        return FitFolderState.RESUMABLE if drafted else FitFolderState.NEW
    if mesh.is_file() and mesh.stat().st_mtime_ns >= checkpoint.stat().st_mtime_ns:
        return FitFolderState.FINISHED
    return FitFolderState.RESUMABLE


def canonical_to_view(vertices: np.ndarray) -> np.ndarray:
    """Canonical-frame points (metres, y up, facing +z) in the viewport's camera convention
    (x right, y down, z forward, looking along +z): a half turn about x, so the avatar
    stands upright facing the viewer."""
    return np.asarray(vertices, dtype=np.float64) * np.array([1.0, -1.0, -1.0])


def format_duration(seconds: float) -> str:
    """``1:05`` (minutes:seconds) or ``1:02:05``; ``?`` for an unknown (NaN or negative) duration."""
    if not seconds >= 0:
        return "?"
    minutes, secs = divmod(int(round(seconds)), 60)
    hours, minutes = divmod(minutes, 60)
    return f"{hours}:{minutes:02d}:{secs:02d}" if hours else f"{minutes}:{secs:02d}"


@dataclass
class StageProgress:
    """One stage's bar: steps done of ``total`` and the estimated seconds left (NaN: unknown)."""

    done: int = 0
    total: int = 0
    eta_s: float = float("nan")
    started_at_s: float | None = None  # the run's elapsed seconds when the stage began

    @property
    def fraction(self) -> float:
        return 0.0 if self.total <= 0 else min(1.0, self.done / self.total)

    def label(self, name: str) -> str:
        """``Fit 120 / 600   ETA 2:10``; ``Fit done`` when complete; ``Fit`` before it starts."""
        title = FIT_STAGE_LABELS[name]
        if self.total > 0 and self.done >= self.total:
            return f"{title} done"
        if self.started_at_s is None:
            return title
        return f"{title} {self.done} / {self.total}   ETA {format_duration(self.eta_s)}"


@dataclass
class FitMonitor:
    """What the Fit panel shows, folded from :class:`core.fit.loop.FitProgress` reports.

    ``stages`` holds each stage's bar; ``losses`` each named loss term's curve as
    ``(step, value)`` pairs, ``step`` counting the training stages' iterations in the order
    they run (``stage_iterations``: :meth:`core.fit.config.FitConfig.stage_iterations`), so that the
    fit's and the polish's curves carry on after the pretraining's and a resumed fit continues
    its curves where the checkpoint left off. The ETA of the
    pretrain and fit stages is the fit's own (whole remaining training); preprocess and
    poses report none, so theirs is extrapolated from the stage's rate so far.
    """

    stage_iterations: dict[str, int] = field(default_factory=dict)
    names: tuple[str, ...] = FIT_STAGES  # the stages this fit runs (:func:`fit_stages`)
    stages: dict[str, StageProgress] = field(default_factory=dict)
    losses: dict[str, list[tuple[int, float]]] = field(default_factory=dict)
    current: str | None = None
    last_elapsed_s: float = 0.0  # the previous report's elapsed time: when the current stage began

    def __post_init__(self) -> None:
        self.stages = {name: self.stages.get(name, StageProgress()) for name in self.names}

    def add(self, progress) -> None:
        """Account for one ``FitProgress`` (stage, iteration, total, losses, elapsed_s, eta_s)."""
        if progress.stage == "done":
            self._complete_through(self.current)
            return
        stage = self.stages[progress.stage]
        if progress.stage != self.current:
            stage.started_at_s = self.last_elapsed_s if self.last_elapsed_s <= progress.elapsed_s else 0.0
        self.last_elapsed_s = progress.elapsed_s
        self._complete_through(self._previous_stage(progress.stage))
        self.current = progress.stage
        stage.done, stage.total = progress.iteration, max(progress.total, progress.iteration)
        stage.eta_s = progress.eta_s if progress.eta_s == progress.eta_s else self._extrapolated_eta(stage, progress)
        step = progress.iteration + self._iterations_before(progress.stage)
        for name, value in progress.losses.items():
            self.losses.setdefault(name, []).append((step, float(value)))

    def _iterations_before(self, stage: str) -> int:
        """The training iterations of the stages that run before ``stage`` (0 outside training)."""
        if stage not in self.stage_iterations:
            return 0
        names = list(self.stage_iterations)
        return sum(self.stage_iterations[name] for name in names[:names.index(stage)])

    def finish(self) -> None:
        """The fit returned its avatar: every bar is full."""
        self._complete_through(self.names[-1])

    @staticmethod
    def _extrapolated_eta(stage: StageProgress, progress) -> float:
        if progress.iteration <= 0 or stage.started_at_s is None:
            return float("nan")
        per_step = (progress.elapsed_s - stage.started_at_s) / progress.iteration
        return per_step * (stage.total - stage.done)

    def _complete_through(self, last: str | None) -> None:
        """Mark ``last`` and every stage before it complete (a later stage has begun)."""
        if last is None:
            return
        for name in self.names[: self.names.index(last) + 1]:
            stage = self.stages[name]
            stage.total = max(stage.total, 1)
            stage.done = stage.total
            stage.eta_s = 0.0

    def _previous_stage(self, stage: str) -> str | None:
        index = self.names.index(stage)
        return self.names[index - 1] if index > 0 else None


# ---------------------------------------------------------------------- fitted skeleton
@dataclass
class SkeletonTrack:
    """The fitted skeleton of a recording: joint positions per fitted frame.

    ``frame_indices`` (N,) ascending recording frame indices; ``joints`` (N, 24, 3) metres in
    the depth-camera frame (x right, y down, z forward), the body model posed by the
    recording's :class:`core.tracking.pose_init.PoseTrack`; ``parents`` (24,) each joint's parent
    (−1 for the root), :data:`core.body.skeleton.PARENTS`. Poses may be fitted on every k-th
    frame only; frames in between get the linear blend of their two neighbours.
    """

    frame_indices: np.ndarray
    joints: np.ndarray
    parents: tuple[int, ...]

    def joints_at(self, frame_index: int) -> np.ndarray | None:
        """(24, 3) joints at ``frame_index``, or None outside the fitted frames."""
        indices = self.frame_indices
        if len(indices) == 0 or not indices[0] <= frame_index <= indices[-1]:
            return None
        after = int(np.searchsorted(indices, frame_index))
        if indices[after] == frame_index:
            return self.joints[after]
        weight = (frame_index - indices[after - 1]) / (indices[after] - indices[after - 1])
        return (1.0 - weight) * self.joints[after - 1] + weight * self.joints[after]

    def bones(self) -> np.ndarray:
        """(24 − 1, 2) joint index pairs (child, parent), one per bone."""
        return np.array([(child, parent) for child, parent in enumerate(self.parents) if parent >= 0])


def color_pixels(joints: np.ndarray, calibration) -> tuple[np.ndarray, np.ndarray]:
    """Depth-camera joints ((J, 3) metres) → colour-image pixels ((J, 2), pixel centres at
    integers) and a (J,) mask of those in front of the colour camera and inside its image,
    through ``calibration`` (:class:`capture.calibration.Calibration`: extrinsics, then the
    colour camera's distortion model)."""
    return calibration.color.project(calibration.depth_to_color(np.asarray(joints, np.float64)))


# ---------------------------------------------------------------------- animate and export
EXPORT_KINDS = {"glb": ("glTF binary, rigged", ".glb"), "ply": ("PLY mesh", ".ply"), "obj": ("OBJ mesh", ".obj")}
"""What the Export panel writes: kind → (label, file suffix)."""


@dataclass
class AnimationClip:
    """A motion played on the avatar: the frames computed so far and the player's position.

    ``frames`` are :class:`core.export.animate.AnimationFrame` (vertices metres, canonical y-up
    world frame), appended as the worker yields them; ``total`` is the motion's frame
    count and ``fps`` its rate. Playing shows the frames in order and loops once all are
    in; until then it waits at the newest computed frame.
    """

    name: str
    fps: float
    total: int
    frames: list = field(default_factory=list)
    index: int = 0
    playing: bool = False

    @property
    def ready(self) -> int:
        """Frames computed so far."""
        return len(self.frames)

    @property
    def complete(self) -> bool:
        return self.ready >= self.total

    def current(self):
        """The frame at :attr:`index` (the newest computed one while it is not in yet), or None."""
        return self.frames[min(self.index, self.ready - 1)] if self.frames else None

    def seek(self, index: int) -> None:
        self.index = max(0, min(index, self.total - 1))

    def step(self) -> bool:
        """Advance one frame while playing; False when nothing changed (waiting for frames)."""
        if self.index + 1 < self.ready:
            self.index += 1
            return True
        if self.complete and self.total > 1:
            self.index = 0
            return True
        return False

    def label(self) -> str:
        """``walk: frame 3 / 120   45 computed`` (``all computed`` once complete)."""
        computed = "all computed" if self.complete else f"{self.ready} computed"
        return f"{self.name}: frame {self.index + 1} / {self.total}   {computed}"
