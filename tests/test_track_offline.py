"""Offline arm tracking: each arm from the pass that explains the depth, hidden arms slerped in time."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from fit_fixtures import routine_observations
from scipy.spatial.transform import Rotation

from core.body.body import BodyModel
from core.body.joints import JOINT_INDEX, NUM_JOINTS
from core.tracking.fitter import PoseFitter
from core.tracking.gauss_newton import FitResult
from core.tracking.observation import KeypointRays, Observation
from core.tracking.offline import ARM_JOINTS, combine_passes, halfway_seen, interpolate_hidden_arms
from core.tracking.options import PoseFitOptions

CLIP_FRAMES = 4
WRONG_RAISE_RAD = 1.4  # the forward pass's left arm raised this much above the A-pose: lost


@pytest.fixture(scope="module")
def body() -> BodyModel:
    return BodyModel.load()


@pytest.fixture(scope="module")
def clip() -> tuple[list[Observation], np.ndarray]:
    """4 frames of the capture routine (facing the camera, arms in an A-pose) as fit observations,
    and their true joints (4, 24, 3) in the camera frame."""
    return routine_observations(CLIP_FRAMES)


def _left_wrist_error_mm(body: BodyModel, fitter: PoseFitter, fit: FitResult, truth: np.ndarray) -> float:
    with torch.no_grad():
        joints = body(fit.pose, fit.trans, fitter.phenotype).joints[0].numpy()
    wrist = JOINT_INDEX["left_wrist"]
    return 1000.0 * float(np.linalg.norm(joints[wrist] - truth[wrist]))


def test_an_arm_the_forward_pass_lost_is_taken_from_the_backward_pass(body, clip):
    """Each frame's forward fit has its left arm raised off the body (lost), the backward fit has it
    right: the combined frame takes the backward pass's arm, not the halfway one."""
    observations, true_joints = clip
    fitter = PoseFitter(body, PoseFitOptions())
    first = fitter.fit_first(observations[0])
    right = fitter.track(observations[1:], first, None)
    for row, observation in enumerate(observations[1:]):
        backward = FitResult(right.pose[row:row + 1], right.trans[row:row + 1], right.residual_mm[row:row + 1],
                             right.thickness[row:row + 1])
        pose = backward.pose.clone()
        pose[0, JOINT_INDEX["left_shoulder"], 2] -= WRONG_RAISE_RAD
        forward = dataclasses.replace(backward, pose=pose)
        truth = true_joints[row + 1]
        combined = combine_passes(fitter, observation, forward, backward)
        seen = halfway_seen(fitter, observation, forward, backward)
        assert _left_wrist_error_mm(body, fitter, combined, truth) < 30.0  # ~10 mm: the backward arm
        assert _left_wrist_error_mm(body, fitter, fitter.midway(observation, forward, backward), truth) > 150.0
        combined = combine_passes(fitter, observation, backward, forward)
        assert _left_wrist_error_mm(body, fitter, combined, truth) < 30.0
        assert seen.shape == (2,) and (seen > 0.5).all()  # both arms in view, facing the camera


def _rays_at(joints: np.ndarray, side: str) -> KeypointRays:
    """Rays from the camera's centre through the ``side`` arm's elbow and wrist of ``joints`` (24, 3)."""
    directions = np.full((NUM_JOINTS, 3), np.nan)
    for part in ("elbow", "wrist"):
        joint = JOINT_INDEX[f"{side}_{part}"]
        directions[joint] = joints[joint] / np.linalg.norm(joints[joint])
    return KeypointRays(np.zeros(3), directions)


def test_sure_keypoints_choose_between_the_passes_arms(body, clip):
    """Where the detector is sure of an arm's elbow or wrist, the pass whose arm lies nearest its rays
    wins, even against the depth: rays through the forward pass's raised arm take that arm."""
    observations, true_joints = clip
    fitter = PoseFitter(body, PoseFitOptions())
    first = fitter.fit_first(observations[0])
    backward = fitter.track(observations[1:2], first, None)
    pose = backward.pose.clone()
    pose[0, JOINT_INDEX["left_shoulder"], 2] -= WRONG_RAISE_RAD
    forward = dataclasses.replace(backward, pose=pose)
    with torch.no_grad():
        raised = body(forward.pose, forward.trans, fitter.phenotype).joints[0].numpy()
    truth = true_joints[1]
    for rays, error_mm in ((_rays_at(truth, "left"), lambda error: error < 30.0),
                           (_rays_at(raised, "left"), lambda error: error > 150.0)):
        observation = dataclasses.replace(observations[1], keypoint_rays=rays)
        combined = combine_passes(fitter, observation, forward, backward)
        assert error_mm(_left_wrist_error_mm(body, fitter, combined, truth))


def _arm_poses(angles: list[float]) -> np.ndarray:
    """(N, 24, 3) poses: every joint turned 0.1 rad about z, the left elbow by each angle about y."""
    poses = np.zeros((len(angles), NUM_JOINTS, 3))
    poses[:, :, 2] = 0.1
    poses[:, JOINT_INDEX["left_elbow"]] = [[0.0, angle, 0.0] for angle in angles]
    return poses


def test_a_hidden_arm_between_two_seen_frames_is_slerped_between_them():
    poses = _arm_poses([0.2, 2.0, -1.0, 0.5, 1.0, 3.0])  # frames 1..3 hidden: the tracker's guesses
    seen = np.ones((6, 2), bool)
    seen[1:4, 0] = False  # the left arm (ARM_SIDES order)
    result = interpolate_hidden_arms(poses, seen, max_gap=3)
    elbow = JOINT_INDEX["left_elbow"]
    np.testing.assert_allclose(result[1:4, elbow, 1], [0.4, 0.6, 0.8], atol=1e-9)  # 0.2 → 1.0 over four frames
    expected_shoulder = Rotation.from_rotvec(poses[0, JOINT_INDEX["left_shoulder"]])
    np.testing.assert_allclose(result[2, JOINT_INDEX["left_shoulder"]], expected_shoulder.as_rotvec(), atol=1e-9)
    others = np.ones(NUM_JOINTS, bool)
    others[ARM_JOINTS["left"]] = False
    np.testing.assert_array_equal(result[:, others], poses[:, others])  # the right arm and the body as tracked
    np.testing.assert_array_equal(result[[0, 4, 5]], poses[[0, 4, 5]])
    assert poses[2, elbow, 1] == -1.0  # a copy


def test_hidden_runs_at_the_ends_or_longer_than_the_gap_are_left_as_tracked():
    poses = _arm_poses([2.0, 0.2, -1.0, 0.5, 1.0, 3.0])
    seen = np.ones((6, 2), bool)
    seen[0, 0] = False  # before the first seen frame: nothing brackets it
    seen[2:5, 0] = False  # three frames, more than the gap
    seen[5, 1] = False  # after the last seen frame of the right arm
    np.testing.assert_array_equal(interpolate_hidden_arms(poses, seen, max_gap=2), poses)
    assert not np.allclose(interpolate_hidden_arms(poses, seen, max_gap=3), poses)
