"""Pose initialisation: per-frame body poses and one shared body shape from a recording.

Output convention (:class:`PoseTrack`): per frame a ``pose`` (24, 3) axis-angle (radians,
:mod:`core.body.skeleton` joint order) whose joint 0 is the global orientation **in the
depth-camera frame** (metres, x right, y down, z forward) and a ``trans`` (3,) metres, the
pelvis position in that frame, so that ``BodyModel.forward(pose, trans, phenotype)`` puts
the body where the camera saw it; ``phenotype`` (6,) is shared by all frames.

How (see :mod:`core.tracking` for the energy): the first frame with a person is expected to
show them facing the camera, upright (the capture routine); its root comes from the points, the
phenotype from the person's stature (the highest point above the floor), then root and pose are
fitted from an A-pose and each arm from a few other hypotheses (bent elbows, hands at the hips;
the keypoints' arm), the lowest cost winning (optionally the phenotype too,
``PoseFitOptions.shape_iterations``).
Later frames are tracked one after the other (Gauss–Newton from a constant-velocity
prediction), handed over in batches of ``batch_frames`` for progress reports; then the clip is
tracked again backwards from its last frame and each frame's pose taken halfway between the two
passes, whose lags behind the motion cancel (``PoseFitOptions.backward_pass``). Frames
that cannot be fitted — no person or too few points, a residual far above the clip's median,
the body half out of view — are flagged and their poses interpolated from valid neighbours.

Results are saved next to the recording (``F.mkv`` → ``F.poses.npz``) with the recording's
size and modification time and reused while those match.

Keypoints: ``keypoints=`` takes a callable ``(frame, calibration, cloud) -> (24, 3) metres in the
depth-camera frame, NaN where unknown, or None``; recordings use the colour frames' 2-D keypoints
lifted by depth by default (:mod:`core.tracking.keypoints`). They join the fit as a robust term and tell
when an arm is lost.
"""

from __future__ import annotations

import dataclasses
import enum
import os
from collections.abc import Callable, Iterable, Iterator, Sequence
from pathlib import Path

import numpy as np
import torch
from scipy.spatial.transform import Rotation, Slerp
from threadpoolctl import threadpool_limits

from capture.calibration import Calibration
from capture.frames import CaptureError, RGBDFrame, plural
from core.body.body import BodyModel
from core.body.skeleton import NUM_JOINTS
from core.files import write_atomic
from core.tracking.clothing import CLOTHING_PARAMS
from core.tracking.fitter import PoseFitter
from core.tracking.gauss_newton import FitResult, FrameState
from core.tracking.keypoints import LiftedKeypoints, keypoint_source
from core.tracking.observation import Observation, make_observation
from core.tracking.offline import arm_seen, combine_passes, halfway_seen, hidden_arms_interpolated
from core.tracking.options import PoseFitOptions
from core.tracking.pointcloud import PointCloud, person_cloud_and_floor

POSES_VERSION = 17  # 2: gravity prior and floor contact; 3: hidden body points, stature phenotype; 4: arm recovery;
# 5: per-axis joint prior (knee hinges, thigh twist); 6: clothing thickness per body part;
# 7: lost arms found at 0.6 % stray points; 8: the clothing thickness expected to change 2 mm a frame, not 1 cm;
# 9: a backward pass, each pose halfway between the two; 10: each frame's points subsampled by its own seed;
# 11: 2,000 observed points a frame, not 1,000; 12: the stature read as the camera sees the body (its visible top);
# 13: the clothing thickness of the long limb bones changes along them (core.tracking.clothing.TAPERED_JOINTS);
# 14: the colour frames' 2-D keypoints and first-frame arm hypotheses;
# 15: each arm from the better pass (core.tracking.offline)
# 16: a stereo camera's (RealSense D400) person points smoothed in disparity (core.tracking.depth_filter)
# 17: the sure 2-D keypoints judge between the two passes' arms (core.tracking.offline)
KeypointSource = Callable[[RGBDFrame, Calibration, PointCloud], "np.ndarray | LiftedKeypoints | None"]
"""Optional 3-D keypoints of a frame: (24, 3) metres, depth-camera frame, NaN where unknown, or
with the colour camera's rays through them (:class:`core.tracking.keypoints.LiftedKeypoints`)."""


class PoseInitError(CaptureError):
    """A recording whose poses cannot be fitted (no person, no usable first frame)."""


class FrameStatus(enum.IntEnum):
    """Why a frame's pose is (not) a fit of its own."""

    FITTED = 0
    NO_PERSON = 1       # no person in view or fewer points than the fit needs
    BAD_FIT = 2         # residual far above the clip's median
    OUT_OF_VIEW = 3     # the fitted body is largely outside the depth image


@dataclasses.dataclass
class PoseTrack:
    """Per-frame poses of one recording (see the module docstring for the frames).

    Attributes:
        poses: (N, 24, 3) float32 axis-angle; joint 0 the global orientation, camera frame.
        trans: (N, 3) float32 metres, pelvis position in the depth-camera frame.
        phenotype: (6,) float32 Anny phenotype shared by all frames.
        status: (N,) uint8 :class:`FrameStatus` per frame; non-fitted frames are interpolated.
        residual_mm: (N,) float32 mean distance of a frame's points to the fitted body (mm,
            each point capped at 100 mm); NaN where the frame was not fitted.
        frame_indices: (N,) int64 recording frame index of each entry.
        thickness: (N, :data:`core.tracking.clothing.CLOTHING_PARAMS`) float32 metres, the clothing unknowns
            as the tracker estimated them: the thickness over each joint's body part, then the tapers
            along the long limb bones (:func:`core.tracking.clothing.clothing_basis`); NaN where the frame was
            not fitted.
    """

    poses: np.ndarray
    trans: np.ndarray
    phenotype: np.ndarray
    status: np.ndarray
    residual_mm: np.ndarray
    frame_indices: np.ndarray
    thickness: np.ndarray

    def __len__(self) -> int:
        return len(self.poses)

    @property
    def valid(self) -> np.ndarray:
        """(N,) bool: frames whose pose is a fit of their own (not interpolated)."""
        return self.status == FrameStatus.FITTED

    @property
    def clothing_m(self) -> np.ndarray:
        """(CLOTHING_PARAMS,) float32 metres: the clothing unknowns for the whole clip (the median
        over the fitted frames; a garment keeps its thickness); zeros when none."""
        values = self.thickness[self.valid]
        return np.median(values, 0).astype(np.float32) if len(values) else np.zeros(CLOTHING_PARAMS, np.float32)

    @property
    def mean_residual_mm(self) -> float:
        """Mean residual over the fitted frames (mm); NaN when none was fitted."""
        values = self.residual_mm[self.valid]
        return float(values.mean()) if len(values) else float("nan")

    def save(self, path: str | os.PathLike, recording: Path | None = None) -> None:
        """Write an ``.npz`` (atomically: a crash leaves the previous file); with ``recording``,
        its size and mtime so that :func:`load_cached` can tell whether the recording changed since."""
        stamp = _file_stamp(recording) if recording is not None else (-1, -1)
        arrays = {field.name: getattr(self, field.name) for field in dataclasses.fields(self)}
        write_atomic(path, lambda file: np.savez_compressed(
            file, version=np.int64(POSES_VERSION), recording_size=np.int64(stamp[0]),
            recording_mtime_ns=np.int64(stamp[1]), **arrays))

    @classmethod
    def load(cls, path: str | os.PathLike) -> PoseTrack:
        """Read a file written by :meth:`save`; a CaptureError names a broken or foreign file."""
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as data:
                if int(data["version"]) != POSES_VERSION:
                    raise PoseInitError(f"{path} holds poses of format version {int(data['version'])}, "
                                        f"not {POSES_VERSION}; delete it to refit.")
                track = cls(**{field.name: data[field.name] for field in dataclasses.fields(cls)})
        except (OSError, ValueError, KeyError) as error:
            raise PoseInitError(f"{path} is not a readable poses file ({error}); delete it to refit.") from error
        count = len(track.poses)
        if (track.poses.shape != (count, NUM_JOINTS, 3) or track.trans.shape != (count, 3)
                or track.phenotype.shape != (6,) or track.thickness.shape != (count, CLOTHING_PARAMS)):
            raise PoseInitError(f"{path} holds poses of the wrong shapes; delete it to refit.")
        return track


def poses_path(recording: str | os.PathLike) -> Path:
    """Where the poses of ``F.mkv`` are saved: ``F.poses.npz`` beside it."""
    recording = Path(recording)
    return recording.with_name(recording.stem + ".poses.npz")


def load_cached(recording: str | os.PathLike, frames: range | None = None) -> PoseTrack | None:
    """The saved poses of a recording if they are current (same format version, recording
    size and mtime, same frames), else None."""
    recording = Path(recording)
    path = poses_path(recording)
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as data:
            stamp = (int(data["recording_size"]), int(data["recording_mtime_ns"]))
            current = int(data["version"]) == POSES_VERSION and stamp == _file_stamp(recording)
    except (OSError, ValueError, KeyError):
        return None
    if not current:
        return None
    track = PoseTrack.load(path)
    if frames is not None and not np.array_equal(track.frame_indices, np.asarray(frames)):
        return None
    return track


def _file_stamp(path: Path) -> tuple[int, int]:
    from capture.source import recording_stamp

    return recording_stamp(path)


# ---------------------------------------------------------------------------- fitting
def fit_recording_poses(path: str | os.PathLike, *, device: str | torch.device = "cpu", frames: range | None = None,
                        progress: Callable[[int, int], None] | None = None,
                        should_stop: Callable[[], bool] | None = None, reuse: bool = True,
                        options: PoseFitOptions | None = None, keypoints: KeypointSource | None = None,
                        detect_keypoints: bool = True) -> PoseTrack:
    """Fit (or reuse) the poses of a recording and save them as ``F.poses.npz`` beside it
    (any recording :func:`capture.source.open_recording` reads: ``.mkv``, ``.bag``, a folder).

    ``frames``: which frames (default all); ``progress(done, total)`` after each batch;
    ``should_stop()`` polled between batches: True ends early and returns the frames done so
    far, unsaved. With ``reuse`` current saved poses are loaded instead of refitting.
    ``keypoints``: the 3-D keypoint source; without one and with ``detect_keypoints``, the colour
    frames' 2-D keypoints lifted by depth (:func:`core.tracking.keypoints.keypoint_source`, where installed).
    Raises :class:`PoseInitError` (a CaptureError) when no frame can be fitted.
    """
    from capture.source import open_recording

    path = Path(path)
    if not path.exists():
        raise PoseInitError(f"{path} does not exist; give the path of a .mkv or .bag recording or an RGB-D folder.")
    with open_recording(path) as reader:
        selected = _checked_frames(frames, reader.frame_count, path)
        if reuse and (cached := load_cached(path, selected)) is not None:
            return cached
        if keypoints is None and detect_keypoints:
            keypoints = keypoint_source()
        track = fit_pose_track(_RecordingFrames(reader, selected), count=len(selected), device=device,
                               progress=progress, should_stop=should_stop, options=options, keypoints=keypoints,
                               name=str(path))
    if len(track) == len(selected) and not (should_stop is not None and should_stop()):
        track.save(poses_path(path), recording=path)
    return track


def recording_observations(path: str | os.PathLike, frame_indices: Sequence[int] | np.ndarray, *,
                           device: str | torch.device = "cpu",
                           options: PoseFitOptions | None = None) -> list[Observation | None]:
    """The pose fit's observations of the given frames of a k4a recording (None where a frame
    shows no person), each frame's points subsampled as the tracker's forward pass did."""
    from capture.source import open_recording

    options = options or PoseFitOptions()
    with open_recording(Path(path)) as reader:
        return [_observe((reader.frame(int(index)), reader.calibration), int(index), options, torch.device(device),
                         None, None)[0] for index in frame_indices]


class _RecordingFrames(Sequence):
    """The ``(frame, calibration)`` pairs of the selected frames of an open recording: read in one
    sweep when iterated, by seeking when indexed (the backward pass of :func:`fit_pose_track`)."""

    def __init__(self, reader, selected: range) -> None:
        self.reader, self.selected = reader, selected

    def __len__(self) -> int:
        return len(self.selected)

    def __getitem__(self, position: int) -> tuple[RGBDFrame, Calibration]:  # type: ignore[override]  # no slices
        return self.reader.frame(self.selected[position]), self.reader.calibration

    def __iter__(self) -> Iterator[tuple[RGBDFrame, Calibration]]:
        wanted = set(self.selected)
        return ((frame, self.reader.calibration) for frame in self.reader if frame.index in wanted)


def _checked_frames(frames: range | None, frame_count: int, path: Path) -> range:
    selected = range(frame_count) if frames is None else frames
    if len(selected) == 0 or selected.start < 0 or selected[-1] >= frame_count:
        raise PoseInitError(f"{path} has {plural(frame_count, 'frame')}; frames {selected.start}..{selected.stop - 1} "
                            f"are not a non-empty range inside it.")
    return selected


def fit_pose_track(frames: Iterable[PointCloud | tuple[RGBDFrame, Calibration]], *, count: int | None = None,
                   device: str | torch.device = "cpu", progress: Callable[[int, int], None] | None = None,
                   should_stop: Callable[[], bool] | None = None, options: PoseFitOptions | None = None,
                   keypoints: KeypointSource | None = None, body: BodyModel | None = None,
                   image_size: tuple[int, int] | None = None, name: str = "the frames") -> PoseTrack:
    """Fit poses to a stream of person clouds or ``(frame, calibration)`` pairs (no file needed).

    ``count`` (for progress) is the number of frames expected; ``image_size`` ``(w, h)`` of the
    depth image, for bare clouds (taken from the calibration otherwise), enables the
    out-of-view check. ``name`` is used in error messages. See :func:`fit_recording_poses`.
    The backward pass (``options.backward_pass``) needs ``frames`` to be a Sequence (read again,
    backwards, by index); other iterables are tracked forward only. ``progress(done, total)``
    counts the frames of both passes.

    NumPy's BLAS runs single-threaded meanwhile: the tracker's products (99 unknowns, ~10³ rows)
    gain nothing from threads, and idle-spinning BLAS threads on a busy 2-core CPU made each
    frame ~2.5× slower (``docs/experiments/defaults.md#blas-threads``).
    """
    with threadpool_limits(limits=1, user_api="blas"):
        return _fit_pose_track(frames, count, device, progress, should_stop, options, keypoints, body, image_size, name)


def _fit_pose_track(frames: Iterable[PointCloud | tuple[RGBDFrame, Calibration]], count: int | None,
                    device: str | torch.device, progress: Callable[[int, int], None] | None,
                    should_stop: Callable[[], bool] | None, options: PoseFitOptions | None,
                    keypoints: KeypointSource | None, body: BodyModel | None, image_size: tuple[int, int] | None,
                    name: str) -> PoseTrack:
    """:func:`fit_pose_track` itself."""
    options = options or PoseFitOptions()
    fitter = PoseFitter(body or BodyModel.load(device), options)
    tracker = _Tracker(fitter, name)
    backward = options.backward_pass and isinstance(frames, Sequence)
    passes = 2 if backward else 1
    indices: list[int] = []

    def report(done: int) -> None:
        if progress is not None:
            progress(done, passes * (count or len(indices)))

    def stopped() -> bool:
        return should_stop is not None and should_stop()

    for position, item in enumerate(frames):
        observation, size, index = _observe(item, position, options, fitter.device, image_size, keypoints)
        indices.append(index)
        tracker.add(position, observation, size)
        if tracker.ready():
            tracker.flush()
            report(len(indices))
        if stopped():
            break
    tracker.flush()
    report(len(indices))
    if backward and tracker.fits and not stopped():
        position = tracker.turn_back()  # the frames from here on count as done in this pass
        assert isinstance(frames, Sequence)  # backward only for a Sequence
        while position > 0 and not stopped():
            position -= 1
            observation, size, _ = _observe(frames[position], position, options, fitter.device, image_size,
                                            keypoints)
            tracker.add(position, observation, size)
            if tracker.ready():
                tracker.flush()
                report(2 * len(indices) - position)
        tracker.flush()
        report(2 * len(indices) - position)
    return tracker.result(np.asarray(indices, np.int64))


def _observe(item: PointCloud | tuple[RGBDFrame, Calibration], position: int, options: PoseFitOptions,
             device: torch.device, image_size: tuple[int, int] | None,
             keypoints: KeypointSource | None) -> tuple[Observation | None, tuple[int, int] | None, int]:
    """The observation of one stream item, its depth image size and its frame index. Its points
    are subsampled with a stream seeded by ``options.seed`` and the frame's position, so that both
    passes of the tracker see the same points of a frame."""
    if isinstance(item, PointCloud):
        cloud, index, size, points_3d, depth_mm, floor, rays = item, position, image_size, None, None, None, None
    else:
        frame, calibration = item
        cloud, floor = person_cloud_and_floor(frame, calibration)
        index, size, depth_mm = frame.index, (calibration.depth.width, calibration.depth.height), frame.depth
        found = keypoints(frame, calibration, cloud) if keypoints is not None else None
        points_3d, rays = (found.points, found.rays) if isinstance(found, LiftedKeypoints) else (found, None)
    rng = np.random.default_rng([options.seed, position])
    return make_observation(cloud, options, device, size, points_3d, rng, depth_mm, floor, rays), size, index


class _Tracker:
    """Collects observations into batches, fits them in order and assembles the track.

    Forward, from the first frame with a person on; then, after :meth:`turn_back`, backward from
    the last fitted frame to the first, each frame's backward fit combined halfway with its
    forward one, arm by arm the better pass where one explains the depth better
    (:func:`core.tracking.offline.combine_passes`); with ``interpolated_arm_gap``, arms the camera does not
    see are slerped between the frames where it does (:func:`core.tracking.offline.hidden_arms_interpolated`;
    their seen shares are computed only then). Tracking smooths towards
    the frames before, so a moving limb's fit lags behind it; the backward pass lags the other way, and halfway the lags
    cancel (see ``PoseFitOptions.backward_pass``)."""

    def __init__(self, fitter: PoseFitter, name: str) -> None:
        self.fitter, self.name = fitter, name
        self.pending: list[tuple[int, Observation]] = []
        self.sizes: dict[int, tuple[int, int] | None] = {}
        self.pinholes: dict[int, np.ndarray] = {}
        self.fits: dict[int, FitResult] = {}
        self.last: FitResult | None = None
        self.before_last: FitResult | None = None
        self._forward: dict[int, FitResult] | None = None  # the forward pass's fits, once turned back
        # (2,) each frame's arms' seen shares (core.tracking.offline.arm_seen)
        self.arm_seen: dict[int, np.ndarray] = {}

    def add(self, position: int, observation: Observation | None, image_size: tuple[int, int] | None) -> None:
        """Queue the observation of the frame at ``position`` in the clip (None: nothing to fit)."""
        self.sizes[position] = image_size
        if observation is not None:
            self.pending.append((position, observation))
            self.pinholes[position] = observation.pinhole.cpu().numpy()

    def ready(self) -> bool:
        return len(self.pending) >= (1 if self.last is None else self.fitter.options.batch_frames)

    def flush(self) -> None:
        """Fit what is pending: the first observation alone (shape and start), then batches."""
        while self.pending:
            if self.last is None:
                position, observation = self.pending.pop(0)
                result = self.fitter.fit_first(observation)
                self._store([(position, observation)], result)
                continue
            batch, self.pending = (self.pending[: self.fitter.options.batch_frames],
                                   self.pending[self.fitter.options.batch_frames:])
            result = self.fitter.track([o for _, o in batch], self.last, self.before_last)
            self._store(batch, result)

    def turn_back(self) -> int:
        """Start the backward pass from the last frame fitted; returns its position."""
        self.flush()
        start = max(self.fits)
        self._forward = dict(self.fits)
        self.last, self.before_last = self.fits[start], None
        return start

    def _store(self, batch: list[tuple[int, Observation]], result: FitResult) -> None:
        self.before_last, self.last = self.last, result
        for row, (position, observation) in enumerate(batch):
            fit = _row(result, row)
            if self._forward is not None and position in self._forward:
                forward = self._forward[position]
                if self._interpolates:
                    self.arm_seen[position] = halfway_seen(self.fitter, observation, forward, fit)
                fit = combine_passes(self.fitter, observation, forward, fit)
            elif self._interpolates:
                self.arm_seen[position] = arm_seen(self.fitter, FrameState.of(fit, 0), observation)
            self.fits[position] = fit

    @property
    def _interpolates(self) -> bool:
        """Whether hidden arms are slerped (:func:`core.tracking.offline.hidden_arms_interpolated`)."""
        return self.fitter.options.interpolated_arm_gap > 0

    def result(self, indices: np.ndarray) -> PoseTrack:
        """The track: fitted frames, flagged frames interpolated from their valid neighbours."""
        count = len(indices)
        if not self.fits:
            raise PoseInitError(f"No frame of {self.name} shows a person the pose fit can use "
                                f"(each needs {self.fitter.options.min_points} person points).")
        poses = np.zeros((count, NUM_JOINTS, 3), np.float32)
        trans = np.zeros((count, 3), np.float32)
        residual = np.full(count, np.nan, np.float32)
        thickness = np.full((count, CLOTHING_PARAMS), np.nan, np.float32)
        status = np.full(count, FrameStatus.NO_PERSON, np.uint8)
        for position, fit in self.fits.items():
            poses[position], trans[position] = fit.pose[0].cpu().numpy(), fit.trans[0].cpu().numpy()
            residual[position] = float(fit.residual_mm[0])
            thickness[position] = 0.0 if fit.thickness is None else fit.thickness[0].cpu().numpy()
            status[position] = FrameStatus.FITTED
        status[_bad_fits(residual, status)] = FrameStatus.BAD_FIT
        status[self._out_of_view(poses, trans, status)] = FrameStatus.OUT_OF_VIEW
        if not (status == FrameStatus.FITTED).any():
            raise PoseInitError(f"No frame of {self.name} could be fitted with the body in view.")
        if self._interpolates:
            fitted = np.flatnonzero(status == FrameStatus.FITTED)
            seen = np.stack([self.arm_seen[int(position)] for position in fitted])
            poses[fitted] = hidden_arms_interpolated(poses[fitted], seen, self.fitter)
        poses, trans = interpolate_invalid(poses, trans, status == FrameStatus.FITTED)
        phenotype = self.fitter.phenotype.cpu().numpy().astype(np.float32)
        return PoseTrack(poses, trans, phenotype, status, residual, indices, thickness)

    def _out_of_view(self, poses: np.ndarray, trans: np.ndarray, status: np.ndarray) -> np.ndarray:
        """(N,) bool: fitted frames with more than a quarter of the body's joints outside the image."""
        flagged = np.zeros(len(poses), bool)
        rows = [row for row in np.flatnonzero(status == FrameStatus.FITTED).tolist() if self.sizes.get(row) is not None]
        if not rows:
            return flagged
        fitter = self.fitter
        with torch.no_grad():  # the joints alone: posing every frame's mesh at once took GBs on long captures
            _, posed_joints = fitter.body.skinning_transforms(torch.as_tensor(poses[rows], device=fitter.device),
                                                              torch.as_tensor(trans[rows], device=fitter.device),
                                                              fitter.body.bind_shape(fitter.phenotype).joints)
        joints = posed_joints.cpu().numpy()
        for row, row_joints in zip(rows, joints):
            pinhole = self.pinholes[row]
            size = self.sizes[row]
            assert size is not None  # rows hold only frames with a size
            width, height = size
            z = np.maximum(row_joints[:, 2], 1e-3)
            u = pinhole[0] * row_joints[:, 0] / z + pinhole[2]
            v = pinhole[1] * row_joints[:, 1] / z + pinhole[3]
            outside = (u < 0) | (u >= width) | (v < 0) | (v >= height) | (row_joints[:, 2] <= 0)
            flagged[row] = outside.mean() > 0.25
        return flagged


def _row(result: FitResult, row: int) -> FitResult:
    """Frame ``row`` of a fit of several frames, as a one-frame :class:`FitResult`."""
    pick = slice(row, row + 1)
    return FitResult(result.pose[pick], result.trans[pick], result.residual_mm[pick],
                     None if result.thickness is None else result.thickness[pick])


def _bad_fits(residual: np.ndarray, status: np.ndarray) -> np.ndarray:
    """(N,) bool: fitted frames whose residual exceeds 2.5× the clip's median and the median + 15 mm."""
    fitted = status == FrameStatus.FITTED
    if fitted.sum() < 3:
        return np.zeros(len(residual), bool)
    median = float(np.median(residual[fitted]))
    return fitted & (residual > max(2.5 * median, median + 15.0))


def interpolate_invalid(poses: np.ndarray, trans: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Poses (N, 24, 3) and trans (N, 3) with invalid frames replaced: rotations slerped and
    translations interpolated linearly between the nearest valid frames, held beyond the ends."""
    if valid.all():
        return poses, trans
    known = np.flatnonzero(valid)
    times = np.arange(len(poses), dtype=np.float64)
    clamped = np.clip(times, known[0], known[-1])
    poses, trans = poses.copy(), trans.copy()
    for axis in range(3):
        trans[:, axis] = np.interp(clamped, known, trans[known, axis])
    if len(known) == 1:
        poses[:] = poses[known[0]]
        return poses, trans
    for joint in range(NUM_JOINTS):
        slerp = Slerp(known.astype(np.float64), Rotation.from_rotvec(poses[known, joint].astype(np.float64)))
        poses[:, joint] = slerp(clamped).as_rotvec()
    return poses, trans
