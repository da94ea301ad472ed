"""2-D keypoints lifted by depth, and the tracker's arms: bent elbows at the start, a lost arm
found again, recordings without colour."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from capture.arm_motions import ArmPose, arm_style_motion
from capture.calibration import kinect_like_calibration
from capture.frames import RGBDFrame
from capture.subjects import BodySubject
from capture.synthetic import SyntheticSource
from core.body.body import BodyModel
from core.body.skeleton import JOINT_INDEX
from core.tracking.fitter import PoseFitter
from core.tracking.gauss_newton import FitResult
from core.tracking.keypoints import (
    JOINT_DEPTH_M,
    KeypointLifter,
    Keypoints2D,
    LiftOptions,
    MediapipeDetector,
    keypoint_rays,
    keypoint_source,
    lift_keypoints,
    mediapipe_available,
)
from core.tracking.observation import Observation, keypoint_distances, make_observation, sided_keypoints
from core.tracking.options import PoseFitOptions
from core.tracking.pointcloud import PointCloud, person_cloud_and_floor
from core.tracking.pose_init import fit_pose_track

FOREARMS = [JOINT_INDEX[f"{side}_{part}"] for side in ("left", "right") for part in ("elbow", "wrist")]


@pytest.fixture(scope="module")
def body() -> BodyModel:
    return BodyModel.load()


def _plane_cloud(calibration, z_m: float, step_px: int = 2) -> PointCloud:
    """A depth-camera cloud of a fronto-parallel plane at ``z_m`` over the whole depth image."""
    u, v = np.meshgrid(np.arange(0, calibration.depth.width, step_px), np.arange(0, calibration.depth.height, step_px))
    pixels = np.stack([u.ravel(), v.ravel()], 1)
    points, valid = calibration.depth.unproject(pixels.astype(float), np.full(len(pixels), z_m))
    return PointCloud(points[valid].astype(np.float32), pixels[valid].astype(np.int32))


def test_a_keypoint_is_lifted_to_the_front_surface_at_its_pixel_and_moved_back_to_its_joint():
    calibration = kinect_like_calibration()
    wall = _plane_cloud(calibration, 2.0)
    forearm = wall.select(np.linalg.norm(wall.points[:, :2] - [0.1, -0.1], axis=1) < 0.05)
    forearm.points[:, 2] = 1.6  # a patch 40 cm in front of the wall, as a forearm before the torso
    forearm.points[:, :2] *= 1.6 / 2.0
    cloud = PointCloud(np.concatenate([wall.points, forearm.points]), np.concatenate([wall.pixels, forearm.pixels]))
    target = np.array([0.08, -0.08, 1.6])  # on the patch, depth-camera frame
    pixel, _ = calibration.color.project(calibration.depth_to_color(target[None]))
    wrist, elbow = JOINT_INDEX["left_wrist"], JOINT_INDEX["right_elbow"]
    off_person = calibration.color.project(calibration.depth_to_color(np.array([[5.0, 0.0, 2.0]])))[0]
    keypoints = Keypoints2D(pixels=np.concatenate([pixel, pixel, off_person]), confidence=np.array([0.9, 0.2, 0.9]),
                            joints=np.array([wrist, elbow, JOINT_INDEX["left_elbow"]]))

    lifted = lift_keypoints(keypoints, calibration, cloud)

    centre = -calibration.depth_to_color_R.T @ calibration.depth_to_color_t
    ray = (target - centre) / np.linalg.norm(target - centre)
    expected = target + JOINT_DEPTH_M["wrist"] * ray
    np.testing.assert_allclose(lifted[wrist], expected, atol=0.01)  # the patch, not the wall behind it
    assert np.isnan(lifted[elbow]).all()  # too unsure
    assert np.isnan(lifted[JOINT_INDEX["left_elbow"]]).all()  # no person points at its pixel
    known = np.isfinite(lifted).all(1)
    assert known.sum() == 1


def test_a_sure_keypoints_ray_runs_from_the_colour_camera_through_its_joint():
    calibration = kinect_like_calibration()
    wrist, elbow = np.array([0.1, -0.2, 1.8]), np.array([-0.2, 0.1, 2.2])  # depth-camera frame, metres
    pixels, _ = calibration.color.project(calibration.depth_to_color(np.stack([wrist, elbow])))
    joint_ids = np.array([JOINT_INDEX["left_wrist"], JOINT_INDEX["left_elbow"]])
    keypoints = Keypoints2D(pixels, np.array([0.9, 0.2]), joint_ids)

    rays = keypoint_rays(keypoints, calibration)

    joints = np.zeros((24, 3))
    joints[JOINT_INDEX["left_wrist"]] = wrist
    assert rays.angles(joints)[JOINT_INDEX["left_wrist"]] < 1e-4
    joints[JOINT_INDEX["left_wrist"]] = wrist + [0.05, 0.0, 0.0]  # 5 cm across the ray, ~1.8 m from the camera
    assert rays.angles(joints)[JOINT_INDEX["left_wrist"]] == pytest.approx(0.05 / 1.8, rel=0.1)
    assert np.isnan(rays.directions[JOINT_INDEX["left_elbow"]]).all()  # too unsure
    assert np.isfinite(rays.directions).all(1).sum() == 1


class TrueKeypoints:
    """A detector that reports the true forearm joints projected into the colour image (each
    ``error_px`` off in a seeded random direction): the tracker's use of keypoints, without the
    detector's own errors."""

    def __init__(self, source: SyntheticSource, subject: BodySubject, error_px: float = 3.0) -> None:
        self.source, self.subject, self.error_px = source, subject, error_px
        self.world_to_camera = source.ground_truth(0).world_to_camera
        self.frame = 0
        self.rng = np.random.default_rng(0)

    def __call__(self, color: np.ndarray) -> Keypoints2D:
        joints = self.subject.body_pose(self.frame).transformed(self.world_to_camera).joints[FOREARMS]
        calibration = self.source.calibration
        pixels, _ = calibration.color.project(calibration.depth_to_color(joints))
        angle = self.rng.uniform(0, 2 * np.pi, len(pixels))
        pixels = pixels + self.error_px * np.stack([np.cos(angle), np.sin(angle)], 1)
        return Keypoints2D(pixels, np.full(len(pixels), 0.9), np.array(FOREARMS))


class _IndexedLifter(KeypointLifter):
    """A lifter that tells the fake detector which frame it is looking at."""

    def __call__(self, frame: RGBDFrame, calibration, cloud):
        self.detector.frame = frame.index
        return super().__call__(frame, calibration, cloud)


def _bent_elbow_capture(frames: int, color: bool = True):
    subject = BodySubject(motion=arm_style_motion("elbows_forward", num_frames=frames), num_frames=frames,
                          phenotype={"weight": 0.7, "height": 0.4})
    source = SyntheticSource(subject, render_color=color)
    world_to_camera = source.ground_truth(0).world_to_camera
    truth = np.stack([subject.body_pose(index).transformed(world_to_camera).joints for index in range(frames)])
    return subject, source, truth


def _forearm_errors_mm(body: BodyModel, track, truth: np.ndarray) -> np.ndarray:
    with torch.no_grad():
        joints = body(torch.as_tensor(track.poses), torch.as_tensor(track.trans),
                      torch.as_tensor(track.phenotype)).joints.numpy()
    return 1000.0 * np.linalg.norm(joints[:, FOREARMS] - truth[:, FOREARMS], axis=-1)


def test_a_first_frame_with_bent_elbows_is_fitted_with_its_forearms_forwards(body):
    subject, source, truth = _bent_elbow_capture(1, color=False)
    track = fit_pose_track([(source.frame(0), source.calibration)], body=body)
    errors = _forearm_errors_mm(body, track, truth)
    assert errors.max() < 80.0, errors  # fitted from the A-pose alone: wrists ~250 mm off


def test_a_first_frame_reaching_to_the_camera_is_found_from_the_keypoints(body):
    """Arms raised towards the camera: no first-frame hypothesis is near, the keypoints' arm is."""
    motion = arm_style_motion("elbows_forward", num_frames=1)
    for side, sign in (("left", 1.0), ("right", np.array([1.0, -1.0, -1.0]))):
        shoulder, elbow = ArmPose(drop=0.35, flex=1.1, elbow=0.3).local()
        motion.poses[0, JOINT_INDEX[f"{side}_shoulder"]] = shoulder * sign
        motion.poses[0, JOINT_INDEX[f"{side}_elbow"]] = elbow * sign
    subject = BodySubject(motion=motion, num_frames=1, phenotype={"weight": 0.7, "height": 0.4})
    source = SyntheticSource(subject)
    truth = subject.body_pose(0).transformed(source.ground_truth(0).world_to_camera).joints[None]
    frames = [(source.frame(0), source.calibration)]
    with_keypoints = fit_pose_track(frames, body=body, keypoints=_IndexedLifter(TrueKeypoints(source, subject)))
    assert _forearm_errors_mm(body, with_keypoints, truth).max() < 70.0
    assert _forearm_errors_mm(body, fit_pose_track(frames, body=body), truth).max() > 100.0  # depth alone


def test_a_lost_arm_is_found_again_from_the_keypoints(body):
    """Frames tracked from a first frame whose arms were reset to a straight A-pose (a lost track)
    come back onto the bent forearms when keypoints are given, and stay lost without them."""
    frames = 4
    subject, source, truth = _bent_elbow_capture(frames)
    calibration, options = source.calibration, PoseFitOptions()
    size = (calibration.depth.width, calibration.depth.height)
    lifter = _IndexedLifter(TrueKeypoints(source, subject))

    def observations(with_keypoints: bool):
        result = []
        for index in range(frames):
            frame = source.frame(index)
            cloud, floor = person_cloud_and_floor(frame, calibration)
            points = lifter(frame, calibration, cloud).points if with_keypoints else None
            result.append(make_observation(cloud, options, image_size=size, keypoints=points, depth_mm=frame.depth,
                                           floor=floor))
        return result

    def tracked_errors(with_keypoints: bool, lost_arm_share: float) -> np.ndarray:
        seen = observations(with_keypoints)
        fitter = PoseFitter(body, PoseFitOptions(lost_arm_share=lost_arm_share))
        first = fitter.fit_first(seen[0])
        pose = first.pose.clone()
        for side, sign in (("left", -1.0), ("right", 1.0)):  # straight A-pose arms: the track lost
            pose[0, JOINT_INDEX[f"{side}_shoulder"]] = torch.tensor([0.0, 0.0, sign * 0.8])
            pose[0, JOINT_INDEX[f"{side}_elbow"]] = 0.0
        tracked = fitter.track(seen[1:], FitResult(pose, first.trans, first.residual_mm, first.thickness), None)
        with torch.no_grad():
            joints = body(tracked.pose, tracked.trans, fitter.phenotype).joints.numpy()
        return 1000.0 * np.linalg.norm(joints[:, FOREARMS] - truth[1:, FOREARMS], axis=-1)

    assert tracked_errors(True, 1.0)[-1].max() < 50.0  # found by the keypoints alone (stray points off)
    assert tracked_errors(False, 1.0)[-1].max() > 100.0  # without them nothing finds it


def test_a_recording_without_colour_still_tracks(body):
    subject, source, truth = _bent_elbow_capture(2, color=False)
    lifter = KeypointLifter(lambda color: pytest.fail("no colour image to detect in"))
    frames = [(source.frame(index), source.calibration) for index in range(2)]
    assert all(frame.color is None for frame, _ in frames)
    track = fit_pose_track(frames, body=body, keypoints=lifter)
    assert track.valid.all()
    assert _forearm_errors_mm(body, track, truth).mean() < 60.0


def test_detections_are_kept_per_frame_for_the_backward_pass():
    calls = []
    calibration = kinect_like_calibration()
    lifter = KeypointLifter(lambda color: calls.append(1) or None, LiftOptions())
    frame = RGBDFrame(np.zeros((576, 640), np.uint16), np.zeros((720, 1280, 3), np.uint8), index=7)
    assert lifter(frame, calibration, PointCloud.empty()) is None
    assert lifter(frame, calibration, PointCloud.empty()) is None
    assert len(calls) == 1


def test_keypoints_with_left_and_right_mistaken_are_swapped_back_only_when_clearly_better():
    joints = np.zeros((24, 3))
    joints[:, 2] = 2.0
    for side, x in (("left", 0.18), ("right", -0.18)):
        for part in ("shoulder", "hip", "elbow", "wrist"):
            joints[JOINT_INDEX[f"{side}_{part}"], 0] = x * (1.5 if part in ("elbow", "wrist") else 1.0)
    left, right = (np.array([JOINT_INDEX[f"{side}_{part}"] for part in ("shoulder", "hip", "elbow", "wrist")])
                   for side in ("left", "right"))
    mistaken = joints.copy()
    mistaken[left], mistaken[right] = joints[right], joints[left]

    def observed(keypoints: np.ndarray) -> Observation:
        return Observation(torch.zeros(1, 3), torch.zeros(1, 3), torch.zeros(1, 1, dtype=torch.bool), torch.ones(4),
                           1, 1.7, keypoints=torch.as_tensor(keypoints, dtype=torch.float32))

    np.testing.assert_allclose(sided_keypoints(observed(mistaken), joints).keypoints.numpy(), joints, atol=1e-6)
    np.testing.assert_allclose(sided_keypoints(observed(joints), joints).keypoints.numpy(), joints, atol=1e-6)
    side_on = joints.copy()
    side_on[:, 0] = 0.0  # seen in profile: both sides on one ray, nothing tells them apart
    np.testing.assert_allclose(sided_keypoints(observed(mistaken), side_on).keypoints.numpy(), mistaken, atol=1e-6)


@pytest.mark.skipif(not mediapipe_available(), reason="mediapipe (the optional keypoint detector) is not installed")
def test_mediapipe_finds_the_forearms_of_a_rendered_person():
    subject, source, truth = _bent_elbow_capture(1)
    frame = source.frame(0)
    cloud, _ = person_cloud_and_floor(frame, source.calibration)
    lifted = lift_keypoints(MediapipeDetector()(frame.color), source.calibration, cloud)
    errors = 1000.0 * keypoint_distances(truth[0], lifted)[FOREARMS]  # the wrists lie behind the hands
    assert np.isfinite(errors).all() and errors.max() < 40.0, errors  # left stays left
    assert isinstance(keypoint_source(), KeypointLifter)
    assert keypoint_source(enabled=False) is None
